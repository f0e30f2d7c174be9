"""Ablation of the learner: each variant changes one setting of a SelfTuningRegulator (sine linear or clipped policy).

Every variant is fitted for the same preview horizons and seeds and evaluated on the same references as
``baselines/figure7.py`` (whose tasks it reuses: a fit or LQ tuning already in the Figure 7 records is not run
again). The table gives, per variant and Hr, the learned/LQ cost ratio of each seed (LQ: the best-R
receding-horizon tracker), the falls on references from rest and on large initial steps, and the median wall
time of ``fit`` (its first fit of each shape in a worker includes the JAX compilation). Every finished task is
appended to ``OUT/records.jsonl``; the table is ``OUT/ablation.md`` (printed).

    python baselines/ablation.py --jobs 2                              # Hr 1 4 7, seeds 0 1 2, all variants
    python baselines/ablation.py --variants "one random run" --seeds 0
    python baselines/ablation.py --Hr 1 4 6 7 --variants "clipped policy" "clipped, horizon 6 s" \
        --figure7 results/figure7_saturated        # the clipped learner, reusing the Figure 7 fits of its policy
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from arguments import nonnegative_int, positive_int
from figure7 import MAX_TASKS_PER_CHILD, _key, build_tasks, load_records, run_record

from gptrack_ctrl.sweep import make_executor, run_tasks

#: one change each from the sine linear policy (the learner's cart-pole default until the clipped policy), then
#: one change each from the clipped one (the last two combine a start spread with faster references), then the
#: nested saturation from three inner bounds and with faster references (the cart-pole default), then one
#: change each from that default; the robust
#: policy searches also change the training law (they are meant to make a less conservative law safe), and the
#: final search is added to one of them
VARIANTS: dict[str, dict] = {
    "sine linear (the earlier default)": {"policy": "linear"},
    "one random run": {"initial_episodes": 1},
    "cart position in the GP": {"state_inputs": None},
    "train from rest": {"train_start": "rest"},
    "rest + stationary mixture": {"train_start": "mixture"},
    "stationary spread 0.5": {"train_spread": 0.5},
    "horizon 6 s": {"horizon": 6.0},
    "robust params ±15 % (random), spread 0.5": {"robust_pairs": 2, "train_spread": 0.5},
    "robust gain ±20 %, spread 0.5": {"robust_pairs": 2, "robust_mode": "gain", "robust_std": 0.2,
                                      "train_spread": 0.5},
    "robust gain ±20 %, from rest": {"robust_pairs": 2, "robust_mode": "gain", "robust_std": 0.2,
                                     "train_start": "rest"},
    "robust gain ±30 %, from rest": {"robust_pairs": 2, "robust_mode": "gain", "robust_std": 0.3,
                                     "train_start": "rest"},
    "robust gain ±20 %, from rest, final search": {"robust_pairs": 2, "robust_mode": "gain", "robust_std": 0.2,
                                                   "train_start": "rest", "final_search": True},
    # the clipped policies (a "policy" entry is the task's policy, not a learner option), then one change each
    "clipped policy": {"policy": "saturated"},
    "clipped quadratic policy": {"policy": "saturated-quadratic"},
    "clipped, horizon 6 s": {"policy": "saturated", "horizon": 6.0},
    "clipped, model-LQ starts": {"policy": "saturated", "model_lq_R": [1e-3, 3e-3, 1e-2]},
    "clipped, spread 0.5": {"policy": "saturated", "train_spread": 0.5},
    "clipped, spread 0.7": {"policy": "saturated", "train_spread": 0.7},
    "clipped, robust gain ±20 %, spread 0.5": {"policy": "saturated", "robust_pairs": 2, "robust_mode": "gain",
                                               "robust_std": 0.2, "train_spread": 0.5},
    "clipped, cost width 0.35": {"policy": "saturated", "sigma_c": 0.35},
    "clipped, cost width 0.18": {"policy": "saturated", "sigma_c": 0.18},
    "clipped, reference noise x1.25": {"policy": "saturated", "train_noise": 1.25},
    "clipped, reference noise x1.5": {"policy": "saturated", "train_noise": 1.5},
    "clipped, reference noise x2": {"policy": "saturated", "train_noise": 2.0},
    "clipped, spread 0.5, reference noise x2": {"policy": "saturated", "train_spread": 0.5, "train_noise": 2.0},
    "clipped, spread 0.7, reference noise x1.5": {"policy": "saturated", "train_spread": 0.7,
                                                  "train_noise": 1.5},
    "nested saturation, inner bound from 5 N": {"policy": "nested-saturated", "nested_c": 5.0, "train_noise": 1.0},
    "nested saturation, inner bound from 1 N": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.0},
    "nested saturation, inner bound from 0.5 N": {"policy": "nested-saturated", "nested_c": 0.5, "train_noise": 1.0},
    "nested saturation, inner bound from 1 N, reference noise x1.25": {"policy": "nested-saturated", "nested_c": 1.0,
                                                                        "train_noise": 1.25},
    # one change each from the nested default (its settings spelled out, so that the rows keep their meaning)
    "nested default, horizon 4.5 s": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.25,
                                      "horizon": 4.5},
    "nested default, cost width 0.18": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.25,
                                        "sigma_c": 0.18},
    "nested default (4.5 s), 50 search iterations": {"policy": "nested-saturated", "nested_c": 1.0,
                                                      "train_noise": 1.25, "horizon": 4.5, "opt_maxiter": 50},
    "nested default (4.5 s), final search": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.25,
                                              "horizon": 4.5, "final_search": True},
    "nested default, horizon 6 s": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.25,
                                    "horizon": 6.0},
    "nested default (4.5 s), reference noise x1.5": {"policy": "nested-saturated", "nested_c": 1.0,
                                                      "train_noise": 1.5, "horizon": 4.5},
    "nested default (4.5 s), spread 0.7": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.25,
                                            "horizon": 4.5, "train_spread": 0.7},
    "nested default (4.5 s), spread 0.85": {"policy": "nested-saturated", "nested_c": 1.0, "train_noise": 1.25,
                                             "horizon": 4.5, "train_spread": 0.85},
    "nested default (4.5 s), reference speeds x1 and x1.5": {"policy": "nested-saturated", "nested_c": 1.0,
                                                              "train_noise": [1.0, 1.5], "horizon": 4.5},
    "nested default (4.5 s), reference speeds x1.25 and x1.5": {"policy": "nested-saturated", "nested_c": 1.0,
                                                                 "train_noise": [1.25, 1.5], "horizon": 4.5},
    "nested default (4.5 s), reference speeds x1 and x2": {"policy": "nested-saturated", "nested_c": 1.0,
                                                            "train_noise": [1.0, 2.0], "horizon": 4.5},
    # one change each from the two-speed default
    "two-speed default, rest + stationary starts": {"policy": "nested-saturated", "nested_c": 1.0,
                                                    "train_noise": [1.0, 1.5], "horizon": 4.5,
                                                    "train_start": "mixture"},
    "two-speed default, rest at x1 + stationary at x1.5": {"policy": "nested-saturated", "nested_c": 1.0,
                                                           "train_noise": [1.0, 1.5], "horizon": 4.5,
                                                           "train_start": ["rest", "stationary"]},
    "two-speed default, searches to the end": {"policy": "nested-saturated", "nested_c": 1.0,
                                               "train_noise": [1.0, 1.5], "horizon": 4.5, "opt_stall": None,
                                               "opt_give_up": None},
    # one change each from the rest + stationary law
    "rest + stationary law, cost width 0.18": {"policy": "nested-saturated", "nested_c": 1.0,
                                               "train_noise": [1.0, 1.5], "horizon": 4.5,
                                               "train_start": ["rest", "stationary"], "sigma_c": 0.18},
    "rest + stationary law, horizon 6 s": {"policy": "nested-saturated", "nested_c": 1.0,
                                           "train_noise": [1.0, 1.5], "horizon": 6.0,
                                           "train_start": ["rest", "stationary"]},
}


def sweep_arguments(Hr: list[int], seeds: list[int], policy: str = "linear") -> argparse.Namespace:
    """The Figure 7 sweep's defaults for everything but Hr, seeds, the policy and the learner's options.

    Hr 7 is added when missing: the evaluation references are drawn for the largest Hr, so every variant sees
    the same ones as the Figure 7 records.
    """
    return argparse.Namespace(Hr=[*Hr, 7] if max(Hr) < 7 else list(Hr), seeds=list(seeds), policies=[policy],
                              iterations=8, n_eval=20, seconds=30.0, eval_seed=12345, nmpc=[])


def variant_tasks(name: str, Hr: list[int], seeds: list[int]) -> list[dict]:
    """The Figure 7 tasks of one variant: its ``policy`` (linear by default) and its other learner options."""
    options = dict(VARIANTS[name])
    policy = options.pop("policy", "linear")
    return build_tasks(sweep_arguments(Hr, seeds, policy), options)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--Hr", type=positive_int, nargs="+", default=[1, 4, 7])
    ap.add_argument("--seeds", type=nonnegative_int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--jobs", type=positive_int, default=2)
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None)
    ap.add_argument("--figure7", default="results/figure7", help="Figure 7 output folder whose records to reuse")
    ap.add_argument("--out", default="results/ablation")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "records.jsonl"
    done = {_key(r["task"]): r for path in (Path(args.figure7) / "records.jsonl", jsonl)
            for r in load_records(path) if "task" in r}
    per_variant = {name: variant_tasks(name, args.Hr, args.seeds) for name in args.variants}
    for name in per_variant:  # only the asked-for Hr (the padding Hr 7 is there for common references)
        per_variant[name] = [t for t in per_variant[name] if t["kwargs"]["Hr"] in args.Hr]
    todo = list({_key(t): t for tasks in per_variant.values() for t in tasks if _key(t) not in done}.values())
    print(f"{len(todo)} tasks to run", flush=True)

    def save(i: int, record: dict) -> None:
        with jsonl.open("a") as f:
            f.write(json.dumps(record) + "\n")

    if todo:
        with make_executor(args.jobs, args.scheduler, max_tasks_per_child=MAX_TASKS_PER_CHILD) as ex:
            for r in run_tasks(run_record, todo, ex, desc="ablation", on_result=save):
                done[_key(r["task"])] = r
    rows = ["| variant | options | " + " | ".join(f"Hr {h}: learned/LQ per seed" for h in args.Hr)
            + " | falls (rest) | falls (large steps) | median fit s |",
            "|---|---|" + "---|" * len(args.Hr) + "---|---|---|"]
    lq_by_Hr: dict[int, dict] = {}
    for name, tasks in per_variant.items():
        recs = [done[_key(t)] for t in tasks]
        lq_by_Hr.update({r["Hr"]: r for r in recs if r["kind"] == "lq" and r["horizon"] is not None})
        learned = sorted((r for r in recs if r["kind"] == "learned"), key=lambda r: r["seed"])
        cells = []
        for h in args.Hr:
            ratios = [r["mean"] / lq_by_Hr[h]["mean"] for r in learned if r["Hr"] == h]
            cells.append(", ".join(f"{x:.2f}" for x in ratios) + f" (median {np.median(ratios):.2f})")
        runs = sum(len(r["costs"]) for r in learned)
        falls = sum(r["falls"] for r in learned)
        steps = sum(r["stationary_falls"] for r in learned)
        fit_s = np.median([r["fit_s"] for r in learned])
        rows.append(f"| {name} | `{json.dumps(VARIANTS[name])}` | " + " | ".join(cells)
                    + f" | {falls}/{runs} | {steps}/{runs} | {fit_s:.0f} |")
    lq_rows = [f"Hr {h}: LQ H=20 {r['mean']:.4f} (R = {r['R']:.3g}, falls {r['falls']}/{len(r['costs'])}, "
               f"large steps {r['stationary_falls']}/{len(r['costs'])})" for h, r in sorted(lq_by_Hr.items())]
    md = "\n".join(rows) + "\n\n" + "; ".join(lq_rows) + "\n"
    (out / "ablation.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
