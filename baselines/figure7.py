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


def summarise(records: list[dict], seconds: float, n_eval: int, out: Path) -> None:
    """Write ``figure7.md``/``figure7.json``/``figure7.png`` from per-(Hr, controller) records."""
    Hrs = sorted({r["Hr"] for r in records})
    groups = list(dict.fromkeys(r["controller"].split(" s")[0] for r in records))
    learned_names = list(dict.fromkeys(r["controller"] for r in records if r["controller"] != "LQ"))
    curves: dict[str, tuple[list[float], list[float]]] = {g: ([], []) for g in groups}
    points: dict[str, list[list[float]]] = {g: [] for g in groups}
    rows = []
    for Hr in Hrs:
        at = {r["controller"]: r for r in records if r["Hr"] == Hr}
        for g in groups:
            sel = [r for name, r in at.items() if name.split(" s")[0] == g]
            means = np.array([r["mean"] for r in sel])
            # error bar: standard error over the references (one controller) or over the seeds
            spread = sel[0]["stderr"] if len(sel) == 1 else np.std(means, ddof=1) / np.sqrt(len(sel))
            curves[g][0].append(float(means.mean()))
            curves[g][1].append(float(spread))
            points[g].append(means.tolist())
        rows.append(f"| {Hr} | {at['LQ']['R']:.2g} | {at['LQ']['mean']:.4f} | "
                    + " | ".join(f"{at[n]['mean']:.4f}" for n in learned_names) + " |")
    header = "| Hr | best R | LQ | " + " | ".join(learned_names) + " |"
    md = "\n".join([header, "|" + "---|" * (3 + len(learned_names))] + rows)
    print(f"\naverage stage cost (exact tip cost, sigma_c = 0.25) over {n_eval} references of {seconds:g} s\n\n{md}")
    (out / "figure7.md").write_text(md + "\n")
    (out / "figure7.json").write_text(json.dumps({"seconds": seconds, "n_eval": n_eval, "records": records},
                                                 indent=2))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    plot_preview_sweep(Hrs, curves, ax, points)
    n_seeds = max(len(p) for p in points[groups[-1]])
    ax.set_title("Cart-pole tracking (Hall et al. 2011, Fig. 7)" + (f"; dots: {n_seeds} seeds" if n_seeds > 1 else ""))
    print(f"wrote {save_figure(fig, out / 'figure7.png')}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--Hr", type=int, nargs="+", default=list(range(1, 8)))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--policies", nargs="+", default=["linear"], choices=["linear", "quadratic"])
    parser.add_argument("--cost", choices=["tip", "quadratic-form"], default="tip",
                        help="learning cost (default: exact tip distance; 'quadratic-form' is the paper's Q_tr)")
    parser.add_argument("--warm-start", choices=["none", "lq"], default="none",
                        help="start the policy search from the small-signal LQ policy (uses the plant model)")
    parser.add_argument("--n-eval", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--eval-seed", type=int, default=12345)
    parser.add_argument("--out", default="results/figure7")
    parser.add_argument("--replot", action="store_true", help="only redraw from OUT/figure7.json")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        saved = json.loads((out / "figure7.json").read_text())
        summarise(saved["records"], saved["seconds"], saved["n_eval"], out)
        return

    plant, reference, _ = paper_problem("cartpole")
    T = round(args.seconds / plant.dt)
    records = []
    for Hr in args.Hr:
        t0 = time.perf_counter()
        lq, sweep = tune_lq_tracker(plant, reference, Hr, horizon=round(3.0 / plant.dt), n_trajectories=args.n_eval,
                                    T=T, rng=np.random.default_rng(args.eval_seed), pad_Hr=max(args.Hr))
        controllers: dict[str, object] = {"LQ": lq}
        fit_s: dict[str, float] = {}
        for kind in args.policies:
            for seed in args.seeds:
                stc = SelfTuningRegulator(plant, reference, Hr, policy=kind, cost=args.cost, progress=False,
                                          warm_start=None if args.warm_start == "none" else args.warm_start)
                stc.fit(rng=np.random.default_rng(seed))
                controllers[f"{kind} s{seed}"] = stc.controller
                fit_s[f"{kind} s{seed}"] = stc.fit_seconds
        table = evaluate(controllers, plant, reference, args.n_eval, T, np.random.default_rng(args.eval_seed + 1))
        for name, mean, se in zip(table.names, table.mean, table.stderr):
            records.append({"Hr": Hr, "controller": name, "mean": float(mean), "stderr": float(se),
                            "R": sweep.best_R if name == "LQ" else None, "fit_s": fit_s.get(name)})
        print(f"Hr = {Hr} done in {time.perf_counter() - t0:.0f} s: " + ", ".join(
            f"{n} {m:.4f}" for n, m in zip(table.names, table.mean)), flush=True)
    summarise(records, args.seconds, args.n_eval, out)


if __name__ == "__main__":
    main()
