"""The default learner on cart-poles it was not tuned on, beside the best LQ tracker of each.

The learner's settings (the nested saturation and its 1 N inner bound, the 4.5 s horizon, the two training
reference speeds, the start spread) were chosen on the paper's cart-pole (``CartPole()``: M = m = 0.5 kg,
l = 0.6 m, cart friction b = 0.1, process and measurement noise of std 0.01). This sweep changes one of these
at a time and runs the Figure 7 protocol on each plant: the paper's reference law for that plant (first-order,
a = 0.98, stationary std l, starting at rest), the best-R receding-horizon LQ tracker (H = 20 steps) tuned on
the plant, and the default learner ``SelfTuningRegulator(plant, reference, Hr).fit(rng=seed)``, every
controller on the same references of 30 s from rest and with large initial steps (the evaluation seeds of
``figure7.py``), falls counted.

Each (plant, Hr, seed) fit and each (plant, Hr) LQ tuning is one task on local processes (``--jobs``), appended
to ``OUT/records.jsonl`` as it finishes (``--resume`` skips those already there); the summary is
``OUT/other_plants.md`` (printed).

    python baselines/other_plants.py --jobs 2                            # 5 plants x Hr 1 4 7 x seeds 0 1 2
    python baselines/other_plants.py --plants "heavy pole" --Hr 4 --seeds 0 --out /tmp/op   # one fit
    python baselines/other_plants.py --Hr 1 --seeds 0 --iterations 1 --n-eval 2 --seconds 3 --out /tmp/op  # smoke
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from arguments import nonnegative_int, positive_float, positive_int
from figure7 import (
    HORIZON_SECONDS,
    MAX_TASKS_PER_CHILD,
    _evaluate_both,
    _fmt,
    _key,
    _table,
    append_record,
    check_learner_on,
    learner_options,
    load_records,
    one_thread_workers,
    policy_record,
    record_line,
)
from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

from gptrack_ctrl import CartPole, LinearReference, cart_position_map
from gptrack_ctrl.compilation_cache import enable_compilation_cache
from gptrack_ctrl.lq import tune_lq_tracker
from gptrack_ctrl.regulator import SelfTuningRegulator
from gptrack_ctrl.sweep import make_executor, run_tasks

#: the plants, each one setting away from the paper's cart-pole (keyword arguments of ``CartPole``)
PLANTS: dict[str, dict[str, float]] = {
    "paper": {},
    "heavy pole": {"m": 1.0},
    "long pole": {"l": 0.8},
    "short pole": {"l": 0.4},
    "cart friction": {"b": 0.5},
    "twice the noise": {"noise_std": 0.02},
}


def problem(params: dict[str, float]) -> tuple[CartPole, LinearReference]:
    """The cart-pole ``CartPole(**params)`` and the paper's reference law for it (stationary std ``l``)."""
    plant = CartPole(**params)
    return plant, LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n))


def lq_task(plant: str, Hr: int, n_eval: int, seconds: float, eval_seed: int, Hr_max: int) -> dict:
    """Tune the best-R LQ H=20 tracker on the plant (references of ``eval_seed``) and evaluate it."""
    with threadpool_limits(1):
        t0 = time.perf_counter()
        cartpole, reference = problem(PLANTS[plant])
        T = round(seconds / cartpole.dt)
        tracker, sweep = tune_lq_tracker(cartpole, reference, Hr, horizon=round(HORIZON_SECONDS / cartpole.dt),
                                         n_trajectories=n_eval, T=T, rng=np.random.default_rng(eval_seed),
                                         pad_Hr=Hr_max)
        record = {"kind": "lq", "plant": plant, "Hr": Hr, "R": float(sweep.best_R)}
        record.update(_evaluate_both("LQ H=20", tracker, cartpole, reference, n_eval, T, eval_seed))
        record["task_s"] = time.perf_counter() - t0
    return record


def learned_task(plant: str, Hr: int, seed: int, iterations: int, n_eval: int, seconds: float, eval_seed: int,
                 options: dict) -> dict:
    """Fit the default learner on the plant (``SelfTuningRegulator(..., **options)``, seed ``seed``) and evaluate
    it."""
    with threadpool_limits(1):
        t0 = time.perf_counter()
        cartpole, reference = problem(PLANTS[plant])
        T = round(seconds / cartpole.dt)
        stc = SelfTuningRegulator(cartpole, reference, Hr, progress=False, **{"search_workers": 1, **options})
        stc.fit(iterations=iterations, rng=np.random.default_rng(seed))
        record = {"kind": "learned", "plant": plant, "Hr": Hr, "seed": seed, "policy_kind": stc.policy_kind,
                  "options": dict(options)}
        record.update(_evaluate_both(stc.policy_kind, stc.controller, cartpole, reference, n_eval, T, eval_seed))
        record.update(fit_s=float(stc.fit_seconds), history=stc.history_dicts(),
                      policy=policy_record(stc.controller.policy), task_s=time.perf_counter() - t0)
    return record


def run_record(fn: str, kwargs: dict) -> dict:
    """One task by name, its record tagged with the task (workers share the persistent compilation cache)."""
    enable_compilation_cache()
    record = {"lq_task": lq_task, "learned_task": learned_task}[fn](**kwargs)
    record["task"] = {"fn": fn, "kwargs": kwargs}
    return record


def build_tasks(args: argparse.Namespace, options: dict) -> list[dict]:
    """Every fit (large Hr first, for load balancing), then every LQ tuning."""
    common = {"n_eval": args.n_eval, "seconds": args.seconds, "eval_seed": args.eval_seed}
    learned = [{"fn": "learned_task", "kwargs": {"plant": p, "Hr": Hr, "seed": seed, "iterations": args.iterations,
                                                 **common, "options": options}}
               for p in args.plants for Hr in sorted(args.Hr, reverse=True) for seed in args.seeds]
    lq = [{"fn": "lq_task", "kwargs": {"plant": p, "Hr": Hr, **common, "Hr_max": max(args.Hr)}}
          for p in args.plants for Hr in sorted(args.Hr, reverse=True)]
    return learned + lq


def summarise(records: list[dict], args: dict, out: Path) -> str:
    """Write ``other_plants.md`` (returned and printed): per plant and Hr the LQ tracker, the learned trackers'
    ratios to it per seed, and the falls from rest and on large initial steps."""
    lq = {(r["plant"], r["Hr"]): r for r in records if r["kind"] == "lq"}
    head = ["plant", "Hr", "LQ H=20: R, cost (falls)", "learned / LQ per seed", "median", "worst", "falls from rest",
            "where neither fell (median over seeds)", "large steps: falls LQ, learned"]
    rows = []
    for plant in dict.fromkeys(r["plant"] for r in records):
        for Hr in sorted({r["Hr"] for r in records if r["plant"] == plant}):
            b = lq.get((plant, Hr))
            sel = sorted((r for r in records if r["kind"] == "learned" and r["plant"] == plant and r["Hr"] == Hr),
                         key=lambda r: r["seed"])
            if b is None or not sel:
                continue
            ratios = np.array([r["mean"] for r in sel]) / b["mean"]
            clean = []
            for r in sel:  # per seed: median ratio over the references on which neither fell
                keep = ~(np.array(r["fell"]) | np.array(b["fell"]))
                clean.append(float(np.median(np.array(r["costs"])[keep] / np.array(b["costs"])[keep]))
                             if keep.any() else np.nan)
            runs = sum(len(r["costs"]) for r in sel)
            rows.append([plant, str(Hr), f"{b['R']:.3g}, {b['mean']:.4f} ({b['falls']}/{len(b['costs'])})",
                         ", ".join(f"{x:.2f}" for x in ratios), _fmt(float(np.median(ratios)), ".2f"),
                         _fmt(float(ratios.max()), ".2f"), f"{sum(r['falls'] for r in sel)}/{runs}",
                         _fmt(float(np.nanmedian(clean)), ".2f"),
                         f"{b['stationary_falls']}/{len(b['stationary_costs'])}, "
                         f"{sum(r['stationary_falls'] for r in sel)}/{runs}"])
    fits = np.array([r["fit_s"] for r in records if r["kind"] == "learned"])
    learner = "The learner with the options below" if args.get("learner_options") else "The default learner"
    md = "\n".join([
        f"## {learner} on other cart-poles: {args.get('n_eval')} references of {args.get('seconds')} s from rest", "",
        f"Plants: {json.dumps({p: PLANTS[p] for p in args.get('plants', [])})} (CartPole keywords); seeds "
        f"{args.get('seeds')}, {args.get('iterations')} iterations, learner options "
        f"{json.dumps(args.get('learner_options') or {})}. Ratios are of mean costs to the plant's best LQ H=20.",
        "", _table(head, rows), "",
        f"Fit time: median {np.median(fits):.0f} s, max {fits.max():.0f} s over {fits.size} fits." if fits.size
        else ""]) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "other_plants.md").write_text(md)
    print(md)
    return md


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", nargs="+", default=[p for p in PLANTS if p != "paper"], choices=list(PLANTS),
                    help="plants (default: all but the paper's, which Figure 7 covers)")
    ap.add_argument("--Hr", type=positive_int, nargs="+", default=[1, 4, 7], help="preview lengths (1 4 7)")
    ap.add_argument("--seeds", type=nonnegative_int, nargs="+", default=[0, 1, 2], help="fit seeds (0 1 2)")
    ap.add_argument("--iterations", type=nonnegative_int, default=8, help="learning iterations (8)")
    ap.add_argument("--n-eval", type=positive_int, default=20, help="evaluation references per set (20)")
    ap.add_argument("--seconds", type=positive_float, default=30.0, help="length of each evaluation run (30 s)")
    ap.add_argument("--eval-seed", type=nonnegative_int, default=12345, help="seed of the references (Figure 7's)")
    ap.add_argument("--learner-options", default="{}", help="JSON object of SelfTuningRegulator keywords")
    ap.add_argument("--jobs", type=positive_int, default=2, help="local worker processes (2)")
    ap.add_argument("--resume", action="store_true", help="skip the tasks already in OUT/records.jsonl")
    ap.add_argument("--out", type=Path, default=Path("results/other_plants"))
    args = ap.parse_args(argv)
    options = learner_options(ap, args.learner_options, ("progress", "search_workers"))
    for name in args.plants:  # a misspelt or rejected option is a usage error before any work starts
        check_learner_on(ap, *problem(PLANTS[name]), min(args.Hr), options, where=f" on the {name} plant")
    args.out.mkdir(parents=True, exist_ok=True)
    jsonl = args.out / "records.jsonl"
    tasks = build_tasks(args, options)
    done = {_key(r["task"]): r for r in load_records(jsonl) if "task" in r} if args.resume else {}
    todo = [t for t in tasks if _key(t) not in done]
    if not args.resume and jsonl.exists() and jsonl.stat().st_size:
        jsonl.replace(jsonl.with_suffix(".jsonl.prev"))
    print(f"{len(tasks)} tasks ({len(tasks) - len(todo)} already in {jsonl}) on {args.jobs} process(es)", flush=True)

    def save(_: int, record: dict) -> None:
        append_record(jsonl, record)
        r = record
        extra = f"seed {r['seed']}, fit {r['fit_s']:.0f} s" if r["kind"] == "learned" else f"LQ, R {r['R']:.3g}"
        tqdm.write(record_line(f"{r['plant']}, Hr {r['Hr']}, {extra}", r))

    if args.jobs > 1:
        one_thread_workers()
    t0 = time.perf_counter()
    if todo:
        with make_executor(args.jobs, max_tasks_per_child=MAX_TASKS_PER_CHILD) as ex:
            run_tasks(run_record, todo, ex, desc="other plants", on_result=save)
    print(f"sweep took {time.perf_counter() - t0:.0f} s", flush=True)
    wanted = {_key(t) for t in tasks}
    records = [r for r in load_records(jsonl) if "task" in r and _key(r["task"]) in wanted]
    summarise(records, {**vars(args), "learner_options": options}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
