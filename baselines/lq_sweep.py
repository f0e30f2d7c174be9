"""Best-R LQ tracking baseline on the cart-pole for preview lengths Hr = 1..7.

For every preview length and both control laws (infinite horizon, and the paper's receding horizon of 3 s),
the input weight R is swept on a log grid; every tracker is designed on the exact linearisation with
``Q = c^T c`` (``c = plant.tracking_output``), clipped to ``u_max = 10 N``, and evaluated on the true
nonlinear cart-pole against the same 20 first-order references of 30 s (a = 0.98, stationary std = l = 0.6,
S = e_1), the same initial states and the same noise (common random numbers across R, Hr and law). The
cost is the average saturating cost of the Euclidean tip-to-reference distance (``TipCost``,
sigma_c = 0.25), the default of :func:`gptrack_ctrl.simulate.evaluate`.

Usage::

    python baselines/lq_sweep.py            # full size (20 references x 30 s, R on quarter decades)
    python baselines/lq_sweep.py --quick    # a smoke run in a few seconds
    python baselines/lq_sweep.py --jobs 2 --sweeps   # two processes; also print every R sweep
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from arguments import nonnegative_int, positive_float, positive_int

from gptrack_ctrl.lq import LQSweep, tune_lq_tracker
from gptrack_ctrl.plants import CartPole
from gptrack_ctrl.reference import LinearReference, cart_position_map


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny run: 3 references of 6 s, 5 weights")
    ap.add_argument("--seed", type=nonnegative_int, default=2011, help="seed of the references, x0 and noise")
    ap.add_argument("--n-trajectories", type=positive_int, default=None, help="references per evaluation (20)")
    ap.add_argument("--seconds", type=positive_float, default=None, help="length of each reference in s (30)")
    ap.add_argument("--horizon-seconds", type=positive_float, default=3.0, help="receding horizon in s (3)")
    ap.add_argument("--hr-max", type=positive_int, default=7, help="largest preview length (7)")
    ap.add_argument("--grid", type=float, nargs=3, metavar=("LOG10_MIN", "LOG10_MAX", "N"), default=None,
                    help="R grid numpy.logspace(min, max, N); default -4 0 17 (quarter decades)")
    ap.add_argument("--jobs", type=positive_int, default=1, help="worker processes (one sweep per task)")
    ap.add_argument("--sweeps", action="store_true", help="also print every R sweep")
    ap.add_argument("--progress", action="store_true", help="progress bars")
    return ap


def _sweep(task: tuple[int, int | None, np.ndarray, int, int, int, int, bool]) -> tuple[int, int | None, LQSweep]:
    Hr, horizon, grid, n_traj, T, seed, pad, progress = task
    plant = CartPole()
    reference = LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n))
    _, sweep = tune_lq_tracker(plant, reference, Hr, grid, horizon=horizon, n_trajectories=n_traj, T=T,
                               rng=np.random.default_rng(seed), pad_Hr=pad, progress=progress)
    sweep.trackers, sweep.table.trajectories = [], {}  # keep what crosses the process boundary small
    return Hr, horizon, sweep


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.grid is not None and not (args.grid[0] < args.grid[1] and args.grid[2] >= 1
                                      and float(args.grid[2]).is_integer()):
        ap.error(f"--grid needs LOG10_MIN < LOG10_MAX and a whole N >= 1, got {args.grid}")
    plant = CartPole()
    n_traj = args.n_trajectories or (3 if args.quick else 20)
    seconds = args.seconds or (6.0 if args.quick else 30.0)
    lo, hi, k = args.grid or ((-4.0, 0.0, 5) if args.quick else (-4.0, 0.0, 17))
    grid = np.logspace(lo, hi, int(k))
    T = round(seconds / plant.dt)
    H = round(args.horizon_seconds / plant.dt)
    hrs = list(range(1, args.hr_max + 1))
    laws: list[int | None] = [None, H]
    tasks = [(Hr, law, grid, n_traj, T, args.seed, args.hr_max, args.progress) for law in laws for Hr in hrs]

    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(_sweep, tasks))
    else:
        results = [_sweep(t) for t in tasks]
    wall = time.perf_counter() - t0
    sweeps = {(Hr, law): sw for Hr, law, sw in results}

    print(f"# Best-R LQ tracking on the cart-pole (dt = {plant.dt} s, u_max = {plant.u_max} N)\n")
    print(f"{n_traj} first-order references of {seconds:g} s (a = 0.98, std = l = {plant.l}, S = e_1), seed "
          f"{args.seed}; R on numpy.logspace({lo:g}, {hi:g}, {int(k)}); average saturating tip cost "
          f"(sigma_c = 0.25) on the nonlinear plant, mean ± standard error over the references; the same "
          f"references, initial states and noise in every cell.\n")
    print(f"| Hr | infinite horizon: best R | average stage cost | receding H = {H} ({args.horizon_seconds:g} s):"
          f" best R | average stage cost |")
    print("|---|---|---|---|---|")
    for Hr in hrs:
        a, b = sweeps[(Hr, None)], sweeps[(Hr, H)]
        print(f"| {Hr} | {a.best_R:.3g} | {a.best_cost:.4f} ± {a.stderr[a.best]:.4f} | {b.best_R:.3g} | "
              f"{b.best_cost:.4f} ± {b.stderr[b.best]:.4f} |")
    z = sweeps[(1, None)]
    print(f"\nZero input (doing nothing) on the same references: {z.zero_cost:.4f} ± {z.zero_stderr:.4f}.")
    edge = [f"Hr={Hr} {'inf' if law is None else f'H={law}'}" for (Hr, law), sw in sweeps.items()
            if sw.best in (0, len(grid) - 1)]
    if edge:
        print(f"\nWarning: best R on the edge of the grid for {', '.join(edge)}; widen --grid.")
    print(f"\nWall time {wall:.1f} s ({len(tasks)} sweeps x {len(grid)} weights x {n_traj} references, "
          f"jobs = {args.jobs}).")
    if args.sweeps:
        for key in sorted(sweeps, key=lambda kv: (kv[1] is not None, kv[0])):
            print("\n" + sweeps[key].to_markdown())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
