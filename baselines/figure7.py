"""Paper Figure 7: average stage cost against the preview horizon, learned trackers beside the best LQ tracker.

For every preview horizon ``Hr`` and seed, a learned tracker is trained with the paper's budget (6 s of random
inputs + 8 x 3 s) and the best-R receding-horizon LQ tracker is tuned on the true plant; all are evaluated on
the same 20 references of 30 s (common random numbers across Hr and controllers).

    python baselines/figure7.py                          # Hr = 1..7, seed 0, linear policy
    python baselines/figure7.py --Hr 1 3 7 --seeds 0 1 2 # the issue-6 table
    python baselines/figure7.py --policies linear quadratic --out results/fig7
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.lq import tune_lq_tracker
from gptrack_ctrl.plots import _pyplot, plot_preview_sweep, save_figure
from gptrack_ctrl.regulator import SelfTuningRegulator
from gptrack_ctrl.simulate import evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--Hr", type=int, nargs="+", default=list(range(1, 8)))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--policies", nargs="+", default=["linear"], choices=["linear", "quadratic"])
    parser.add_argument("--cost", choices=["tip", "quadratic-form"], default="tip",
                        help="learning cost (default: exact tip distance; 'quadratic-form' is the paper's Q_tr)")
    parser.add_argument("--n-eval", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--eval-seed", type=int, default=12345)
    parser.add_argument("--out", default="results/figure7")
    args = parser.parse_args()

    plant, reference, _ = paper_problem("cartpole")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    T = round(args.seconds / plant.dt)
    Hr_max = max(args.Hr)
    rows, records = [], []
    curves: dict[str, tuple[list[float], list[float]]] = {}
    for Hr in args.Hr:
        t0 = time.perf_counter()
        lq, sweep = tune_lq_tracker(plant, reference, Hr, horizon=round(3.0 / plant.dt), n_trajectories=args.n_eval,
                                    T=T, rng=np.random.default_rng(args.eval_seed), pad_Hr=Hr_max)
        controllers: dict[str, object] = {"LQ": lq}
        fit_s: dict[str, float] = {}
        for kind in args.policies:
            for seed in args.seeds:
                stc = SelfTuningRegulator(plant, reference, Hr, policy=kind, cost=args.cost, progress=False)
                stc.fit(rng=np.random.default_rng(seed))
                controllers[f"{kind} s{seed}"] = stc.controller
                fit_s[f"{kind} s{seed}"] = stc.fit_seconds
        table = evaluate(controllers, plant, reference, args.n_eval, T, np.random.default_rng(args.eval_seed + 1))
        for name, mean, se in zip(table.names, table.mean, table.stderr):
            records.append({"Hr": Hr, "controller": name, "mean": float(mean), "stderr": float(se),
                            "R": sweep.best_R if name == "LQ" else None, "fit_s": fit_s.get(name)})
            group = name.split(" s")[0]
            curves.setdefault(group, ([], []))
        for group in curves:
            sel = [i for i, n in enumerate(table.names) if n.split(" s")[0] == group]
            curves[group][0].append(float(np.mean(table.mean[sel])))
            curves[group][1].append(float(np.sqrt(np.sum(table.stderr[sel] ** 2)) / len(sel)))
        learned = {n: m for n, m in zip(table.names, table.mean) if n != "LQ"}
        rows.append(f"| {Hr} | {sweep.best_R:.2g} | {table['LQ']:.4f} | "
                    + " | ".join(f"{m:.4f}" for m in learned.values()) + " |")
        print(f"Hr = {Hr} done in {time.perf_counter() - t0:.0f} s: " + ", ".join(
            f"{n} {m:.4f}" for n, m in zip(table.names, table.mean)), flush=True)
    learned_names = [n for n in controllers if n != "LQ"]
    header = "| Hr | best R | LQ | " + " | ".join(learned_names) + " |"
    md = "\n".join([header, "|" + "---|" * (3 + len(learned_names))] + rows)
    print("\naverage stage cost (exact tip cost, sigma_c = 0.25) over "
          f"{args.n_eval} references of {args.seconds:g} s\n\n{md}")
    (out / "figure7.md").write_text(md + "\n")
    (out / "figure7.json").write_text(json.dumps(records, indent=2))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    plot_preview_sweep(args.Hr, curves, ax)
    ax.set_title("Cart-pole tracking (Hall et al. 2011, Fig. 7)")
    print(f"wrote {save_figure(fig, out / 'figure7.png')}")


if __name__ == "__main__":
    main()
