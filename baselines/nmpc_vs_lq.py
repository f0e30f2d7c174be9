"""NMPC with preview on the known cart-pole beside the best receding-horizon LQ tracker.

The LQ tracker is Figure 7's "LQ H=20" line at its swept best input weight (``R = 10^-2.75 = 1.78e-3`` at
``Hr = 3``); the NMPC trackers use the same ``Q = c^T c``, ``R``, preview and horizon (20 steps = 3 s) on the
nonlinear model with the hard bound ``|u| <= u_max``. ``cost="quadratic"`` minimises the LQ objective,
``cost="tip"`` the evaluation's saturating tip cost (with the input weight ``R`` and multiples of it, since the
tip cost is ``d^2 / (2 sigma_c^2) = 8 d^2`` near the reference where the quadratic one is ``d^2``). Every
controller is evaluated with Figure 7's protocol (``figure7._evaluate_both``): ``--n-eval`` references of
``--seconds`` starting at rest (seed ``eval_seed + 1``), then references whose first sample is drawn from the
stationary law (large initial steps, ``eval_seed + 2``), on the same references, initial states and noise.
Writes ``OUT/nmpc_vs_lq.md`` (printed) and ``OUT/nmpc_vs_lq.json``.

    python baselines/nmpc_vs_lq.py                              # Hr = 3, both NMPC costs, 20 references of 30 s
    python baselines/nmpc_vs_lq.py --costs quadratic --terminal   # + the LQ inf value as terminal cost
    python baselines/nmpc_vs_lq.py --costs quadratic --n-eval 2 --seconds 3 --out /tmp/nmpc   # smoke test
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from arguments import nonnegative_int, positive_float, positive_int
from threadpoolctl import threadpool_limits

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.nmpc import COSTS, NMPCSolverWarning, design_nmpc_tracker
from gptrack_ctrl.simulate import EvaluationTable, evaluate

BEST_R_HR3 = 10**-2.75  # the Figure 7 sweep's best weight for LQ H=20 at Hr = 3 (quarter-decade grid)


def _rows(table: EvaluationTable, base: str) -> list[str]:
    """Markdown rows: mean ± se, ratio of means to ``base``, median per-reference ratio, falls."""
    i0 = table.names.index(base)
    rows = []
    for i, name in enumerate(table.names):
        ratio = table.mean[i] / table.mean[i0]
        per_ref = np.median(table.costs[i] / table.costs[i0])
        rows.append(f"| {name} | {table.mean[i]:.4f} ± {table.stderr[i]:.4f} | {ratio:.3f} | {per_ref:.3f} | "
                    f"{table.falls[i]}/{table.costs.shape[1]} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--Hr", type=positive_int, default=3, help="preview length (3)")
    ap.add_argument("--R", type=positive_float, default=BEST_R_HR3,
                    help="input weight (1.78e-3, best LQ H=20 at Hr = 3)")
    ap.add_argument("--horizon", type=positive_int, default=20, help="LQ and NMPC horizon in steps (20 = 3 s)")
    ap.add_argument("--costs", nargs="+", default=list(COSTS), choices=COSTS, help="NMPC objectives (both)")
    ap.add_argument("--tip-R-scales", type=positive_float, nargs="+", default=[1.0, 2.0],
                    help="input weights of the tip-cost NMPC as multiples of R (1 2)")
    ap.add_argument("--substeps", type=positive_int, default=3,
                    help="RK4 substeps of the NMPC prediction model (3; the plant integrates with 75)")
    ap.add_argument("--n-eval", type=positive_int, default=20, help="evaluation references (20)")
    ap.add_argument("--seconds", type=positive_float, default=30.0, help="length of each reference in s (30)")
    ap.add_argument("--eval-seed", type=nonnegative_int, default=12345, help="Figure 7's evaluation seed (12345)")
    ap.add_argument("--terminal", action="store_true",
                    help="add the quadratic NMPC with the infinite-horizon LQ value as terminal cost")
    ap.add_argument("--out", default="results/nmpc_vs_lq", help="output folder (results/nmpc_vs_lq)")
    args = ap.parse_args(argv)

    plant, reference, _ = paper_problem("cartpole")
    c = plant.tracking_output
    Q = np.outer(c, c)
    T = round(args.seconds / plant.dt)
    base = f"LQ H={args.horizon}"
    controllers: dict[str, object] = {
        base: design_lq_tracker(plant.linearize(), args.Hr, Q=Q, R=args.R, reference=reference,
                                horizon=args.horizon, u_max=plant.u_max)}
    for cost in args.costs:
        for scale in args.tip_R_scales if cost == "tip" else [1.0]:
            name = f"NMPC {cost}" + ("" if scale == 1.0 else f", {scale:g} R")
            controllers[name] = design_nmpc_tracker(plant, args.Hr, Q=Q, R=scale * args.R, reference=reference,
                                                    horizon=args.horizon, cost=cost, substeps=args.substeps)
    if args.terminal:
        lq_inf = design_lq_tracker(plant.linearize(), args.Hr, Q=Q, R=args.R, reference=reference, horizon=None,
                                   u_max=plant.u_max)
        controllers["NMPC quadratic, LQ inf terminal"] = design_nmpc_tracker(
            plant, args.Hr, Q=Q, R=args.R, reference=reference, horizon=args.horizon, substeps=args.substeps,
            terminal=lq_inf)
    t0 = time.perf_counter()
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore", NMPCSolverWarning)  # counted on each tracker and reported below
        rest = evaluate(controllers, plant, reference, args.n_eval, T, np.random.default_rng(args.eval_seed + 1),
                        progress=True)
        steps = evaluate(controllers, plant, reference.stationary(), args.n_eval, T,
                         np.random.default_rng(args.eval_seed + 2), progress=True)
    wall = time.perf_counter() - t0

    head = ["| controller | average stage cost | ratio to LQ | median per-reference ratio | falls |",
            "|---|---|---|---|---|"]
    nmpc = {k: v for k, v in controllers.items() if k != base}
    lines = [f"## NMPC beside LQ: cart-pole, Hr = {args.Hr}, R = {args.R:.3g}, horizon {args.horizon} steps, "
             f"{args.n_eval} references of {args.seconds:g} s", "",
             "References starting at rest:", "", *head, *_rows(rest, base), "",
             "Large initial steps (r_0 from the stationary law):", "", *head, *_rows(steps, base), "",
             "| NMPC | solves | failed solves | median solve ms | max solve ms |", "|---|---|---|---|---|"]
    for name, ctrl in nmpc.items():
        t = 1e3 * np.asarray(ctrl.solve_times)
        lines.append(f"| {name} | {t.size} | {ctrl.failures} | {np.median(t):.1f} | {t.max():.0f} |")
    lines += ["", f"Prediction model: {args.substeps} RK4 substeps per sample; evaluation wall time {wall:.0f} s."]
    md = "\n".join(lines) + "\n"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "nmpc_vs_lq.md").write_text(md)
    record = {"args": vars(args), "names": rest.names, "rest_costs": rest.costs.tolist(),
              "rest_falls": rest.falls.tolist(), "stationary_costs": steps.costs.tolist(),
              "stationary_falls": steps.falls.tolist(),
              "solve_ms": {k: (1e3 * np.asarray(v.solve_times)).tolist() for k, v in nmpc.items()},
              "failures": {k: v.failures for k, v in nmpc.items()}}
    (out / "nmpc_vs_lq.json").write_text(json.dumps(record))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
