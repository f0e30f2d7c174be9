"""Paper Figure 8: the double cart-pole tracks a sinusoid, learned quadratic policy beside the LQ tracker.

Reference: sinusoid of 0.8 rad/s with amplitude ~ N(0, l^2) moving the cart; the preview is [position,
rate] (p = 2, Hr = 1). The LQ tracker is the receding-horizon law (the sinusoid has no infinite-horizon
solution) on the linearisation; the learned tracker follows the paper's protocol for the double cart-pole
(quadratic policy, H = 5 s, 6 s of random inputs + 3 s rollouts).

    python baselines/figure8.py                    # paper settings (long: N grows to ~600 GP points)
    python baselines/figure8.py --iterations 4 --horizon 2.0 --out results/figure8_small
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.lq import tune_lq_tracker
from gptrack_ctrl.plots import _pyplot, plot_learning_curve, save_figure
from gptrack_ctrl.regulator import SelfTuningRegulator
from gptrack_ctrl.simulate import ZeroController, evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--horizon", type=float, default=5.0, help="prediction horizon in s (paper: 5)")
    parser.add_argument("--policy", choices=["linear", "quadratic"], default="quadratic")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-eval", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--out", default="results/figure8")
    args = parser.parse_args()

    plant, reference, Hr = paper_problem("double")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    T = round(args.seconds / plant.dt)
    H = round(args.horizon / plant.dt)
    t0 = time.perf_counter()
    lq, sweep = tune_lq_tracker(plant, reference, Hr, R_grid=np.logspace(-4, 0, 9), horizon=100,
                                n_trajectories=args.n_eval, T=T, rng=np.random.default_rng(7))
    print(f"best LQ: R = {sweep.best_R:.3g}, cost {sweep.best_cost:.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    stc = SelfTuningRegulator(plant, reference, Hr, policy=args.policy, horizon=args.horizon)
    stc.fit(iterations=args.iterations, rng=np.random.default_rng(args.seed))
    print(stc.history_table(), flush=True)
    table = evaluate({f"learned {args.policy}": stc.controller, "LQ": lq, "zero": ZeroController(Hr=Hr)}, plant,
                     reference, args.n_eval, T, np.random.default_rng(8), keep_trajectories=True)
    print(f"\nDoubleCartPole, sinusoid 0.8 rad/s, H = {H} steps: average stage cost over {args.n_eval} references "
          f"of {args.seconds:g} s\n\n{table.to_markdown()}")
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 4.5))
    traj_l, traj_q = table.trajectories[f"learned {args.policy}"][0], table.trajectories["LQ"][0]
    ax1.plot(traj_l.time[:-1], traj_l.r[:, 0], "k", lw=2.5, label="reference")
    ax1.plot(traj_q.time, traj_q.x[:, 0], "--", label="LQ")
    ax1.plot(traj_l.time, traj_l.x[:, 0], label=f"learned {args.policy}")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("cart x-position (m)")
    ax1.set_title("Double cart-pole tracking a sinusoid (Hall et al. 2011, Fig. 8)")
    ax1.legend()
    ax1.grid(alpha=0.3)
    plot_learning_curve(stc.history, ax2, baseline=table["LQ"], baseline_label="LQ (evaluation)")
    print(f"wrote {save_figure(fig, out / 'figure8.png')}")
    (out / "figure8.md").write_text(table.to_markdown() + "\n\n" + stc.history_table() + "\n")
    (out / "figure8.json").write_text(json.dumps({"names": table.names, "mean": table.mean.tolist(),
                                                  "stderr": table.stderr.tolist(), "best_R": sweep.best_R,
                                                  "history": stc.history_dicts(),
                                                  "fit_seconds": stc.fit_seconds}, indent=2))


if __name__ == "__main__":
    main()
