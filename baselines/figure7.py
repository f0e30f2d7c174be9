"""Paper Figure 7: average stage cost against the preview horizon, learned trackers beside the best LQ trackers.

For every preview horizon ``Hr``, policy structure and seed a learned tracker is trained with the paper's budget
(6 s of random inputs + ``--iterations`` x 3 s); for every ``Hr`` the best-R LQ tracker is tuned on the true
plant, with the paper's receding horizon (20 steps = 3 s, "LQ H=20") and with the infinite horizon ("LQ inf").
Every controller is then evaluated on the same ``--n-eval`` references of ``--seconds`` (references starting at
rest; common random numbers across Hr, controllers and seeds), and again on references whose first sample is
drawn from the stationary law (``reference.stationary()``: large initial steps), counting dropped poles.

Each (Hr, policy, seed) fit and each (Hr, LQ law) tuning is one independent task run by
:mod:`gptrack_ctrl.sweep` on local processes (``--jobs``) or a Dask cluster (``--scheduler``). Every finished
task is appended to ``OUT/records.jsonl`` (a learned record keeps its policy: ``learned_controller`` rebuilds
the tracker, and ``baselines/fall_hazard.py`` runs it again); ``--resume`` skips the tasks already there. The
summary is ``OUT/figure7.json`` (records + arguments), ``OUT/figure7.md`` (printed) and ``OUT/figure7.png``.

    python baselines/figure7.py --jobs 2                   # the whole figure: Hr 1..7 x 2 policies x 5 seeds
    python baselines/figure7.py --jobs 2 --resume          # continue an interrupted sweep
    python baselines/figure7.py --Hr 1 3 7 --seeds 0 1 2 --policies linear
    python baselines/figure7.py --policies                 # LQ trackers only
    python baselines/figure7.py --policies --nmpc          # LQ trackers and NMPC (best LQ H=20 R) as a third line
    python baselines/figure7.py --policies --nmpc quadratic tip   # and the NMPC on the evaluation's own tip cost
    python baselines/figure7.py --learner-options '{"train_start": "rest"}' --out results/fig7_rest   # ablation
    python baselines/figure7.py --scheduler tcp://10.0.0.5:8786   # a Dask cluster (pip install "gptrack-ctrl[sweep]")
    python baselines/figure7.py --replot                   # redraw from OUT/figure7.json
    python baselines/figure7.py --Hr 1 --seeds 0 --iterations 1 --n-eval 2 --seconds 3 --out /tmp/fig7  # smoke test

Dask workers should run one thread each (``dask worker ADDRESS --nthreads 1``, started with
``OMP_NUM_THREADS=1``) and have ``gptrack_ctrl`` installed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from arguments import nonnegative_int, positive_float, positive_int
from threadpoolctl import threadpool_limits
from tqdm.auto import tqdm

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.compilation_cache import enable_compilation_cache
from gptrack_ctrl.lq import tune_lq_tracker
from gptrack_ctrl.nmpc import COSTS, NMPCSolverWarning, design_nmpc_tracker
from gptrack_ctrl.plots import _pyplot, plot_preview_sweep, save_figure
from gptrack_ctrl.policies import Policy, policy_from_dict
from gptrack_ctrl.regulator import POLICIES, LearnedTracker, SelfTuningRegulator
from gptrack_ctrl.simulate import evaluate
from gptrack_ctrl.sweep import make_executor, run_tasks

HORIZON_SECONDS = 3.0  # the paper's receding horizon: 20 steps of 0.15 s
LQ_NAMES = ("LQ H=20", "LQ inf")
NMPC_NAMES = {"quadratic": "NMPC H=20", "tip": "NMPC tip H=20"}
#: the figure's learned policies: the cart-pole learner's linear and quadratic nested saturations
FIGURE_POLICIES = ("nested-saturated", "nested-quadratic")
NMPC_SUBSTEPS = 3  # RK4 substeps of the NMPC prediction model (within 1e-4 of the plant's 75)
#: environment of the local worker processes: one thread each (they are spawned, so it applies before imports)
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: a worker that has compiled a few dozen JAX shapes reaches Linux's limit of memory maps per process
#: (vm.max_map_count, 65530 by default: XLA's CPU executables hold 1500-2000 maps per learner shape while JAX
#: caches them) and aborts when LLVM cannot map code (seen in a 54-fit ablation); a fresh worker starts at none
MAX_TASKS_PER_CHILD = 12
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


# ---------------------------------------------------------------------------------------------- work units
def _evaluate_both(name: str, controller: Any, plant: Any, reference: Any, n_eval: int, T: int,
                   eval_seed: int) -> dict[str, Any]:
    """Evaluation on at-rest references (seed ``eval_seed + 1``) and on stationary ones (``eval_seed + 2``):
    the mean, standard error and falls of each, and per run its cost and whether it fell."""
    table = evaluate({name: controller}, plant, reference, n_eval, T, np.random.default_rng(eval_seed + 1))
    steps = evaluate({name: controller}, plant, reference.stationary(), n_eval, T,
                     np.random.default_rng(eval_seed + 2))
    return {"mean": float(table.mean[0]), "stderr": float(table.stderr[0]), "falls": int(table.falls[0]),
            "costs": table.costs[0].tolist(), "fell": table.fell[0].tolist(),
            "stationary_mean": float(steps.mean[0]), "stationary_stderr": float(steps.stderr[0]),
            "stationary_falls": int(steps.falls[0]), "stationary_costs": steps.costs[0].tolist(),
            "stationary_fell": steps.fell[0].tolist()}


def lq_task(Hr: int, horizon: int | None, n_eval: int, seconds: float, eval_seed: int, Hr_max: int) -> dict:
    """Tune the best-R LQ tracker (receding ``horizon`` steps, or infinite for ``None``) and evaluate it.

    R is chosen on ``n_eval`` references drawn with ``eval_seed`` (padded to ``Hr_max``, so every Hr sees the
    same ones); the evaluation uses ``eval_seed + 1`` like :func:`learned_task`.
    """
    with threadpool_limits(1):
        t0 = time.perf_counter()
        plant, reference, _ = paper_problem("cartpole")
        T = round(seconds / plant.dt)
        tracker, sweep = tune_lq_tracker(plant, reference, Hr, horizon=horizon, n_trajectories=n_eval, T=T,
                                         rng=np.random.default_rng(eval_seed), pad_Hr=Hr_max)
        name = LQ_NAMES[0] if horizon is not None else LQ_NAMES[1]
        if horizon is not None and horizon != round(HORIZON_SECONDS / plant.dt):
            name = f"LQ H={horizon}"
        record = {"kind": "lq", "Hr": Hr, "controller": name, "horizon": horizon, "R": float(sweep.best_R)}
        record.update(_evaluate_both(name, tracker, plant, reference, n_eval, T, eval_seed))
        record["task_s"] = time.perf_counter() - t0
    return record


def nmpc_task(Hr: int, cost: str, n_eval: int, seconds: float, eval_seed: int, Hr_max: int) -> dict:
    """NMPC (objective ``cost``, the paper's horizon) with the input weight of the best LQ H=20 tracker, evaluated.

    The weight comes from the same sweep as :func:`lq_task`'s (``eval_seed``, padded to ``Hr_max``).
    ``cost="quadratic"`` is the LQ objective, ``cost="tip"`` the evaluation's own saturating tip cost.
    """
    with threadpool_limits(1):
        t0 = time.perf_counter()
        plant, reference, _ = paper_problem("cartpole")
        T = round(seconds / plant.dt)
        horizon = round(HORIZON_SECONDS / plant.dt)
        _, sweep = tune_lq_tracker(plant, reference, Hr, horizon=horizon, n_trajectories=n_eval, T=T,
                                   rng=np.random.default_rng(eval_seed), pad_Hr=Hr_max)
        c = plant.tracking_output
        ctrl = design_nmpc_tracker(plant, Hr, Q=np.outer(c, c), R=sweep.best_R, reference=reference, horizon=horizon,
                                   cost=cost, substeps=NMPC_SUBSTEPS)
        name = NMPC_NAMES[cost]
        record = {"kind": "lq", "Hr": Hr, "controller": name, "horizon": horizon, "R": float(sweep.best_R)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NMPCSolverWarning)  # counted on the tracker, kept in the record
            record.update(_evaluate_both(name, ctrl, plant, reference, n_eval, T, eval_seed))
        record.update(nmpc_failures=ctrl.failures, task_s=time.perf_counter() - t0)
    return record


def learned_task(Hr: int, policy: str, seed: int, iterations: int, n_eval: int, seconds: float, eval_seed: int,
                 options: dict) -> dict:
    """Fit a learned tracker (``SelfTuningRegulator(..., **options)``, seed ``seed``) and evaluate it."""
    with threadpool_limits(1):
        t0 = time.perf_counter()
        plant, reference, _ = paper_problem("cartpole")
        T = round(seconds / plant.dt)
        # one thread per task, as the sweep runs one task per core (the controller does not depend on it)
        stc = SelfTuningRegulator(plant, reference, Hr, policy=policy, progress=False,
                                  **{"search_workers": 1, **options})
        stc.fit(iterations=iterations, rng=np.random.default_rng(seed))
        record = {"kind": "learned", "Hr": Hr, "controller": policy, "seed": seed, "options": dict(options)}
        record.update(_evaluate_both(policy, stc.controller, plant, reference, n_eval, T, eval_seed))
        record.update(fit_s=float(stc.fit_seconds), history=stc.history_dicts(),
                      policy=policy_record(stc.controller.policy), task_s=time.perf_counter() - t0)
    return record


def policy_record(policy: Policy) -> dict[str, Any]:
    """A learned policy as JSON: ``policy.to_dict()`` with its arrays as lists (the floats round-trip exactly)."""
    return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in policy.to_dict().items()}


def learned_controller(record: dict) -> LearnedTracker:
    """The cart-pole tracker of a :func:`learned_task` record, rebuilt from its ``policy``."""
    plant, reference, _ = paper_problem("cartpole")
    return LearnedTracker(policy_from_dict(record["policy"]), n=plant.n, p=reference.p, Hr=record["Hr"], dt=plant.dt)


def run_record(fn: str, kwargs: dict) -> dict:
    """One task by name (``"lq_task"`` / ``"nmpc_task"`` / ``"learned_task"``), its record tagged with the task.

    Workers share JAX's persistent compilation cache, so each shape is compiled once for the whole sweep.
    """
    enable_compilation_cache()
    record = {"lq_task": lq_task, "nmpc_task": nmpc_task, "learned_task": learned_task}[fn](**kwargs)
    record["task"] = {"fn": fn, "kwargs": kwargs}
    return record


def build_tasks(args: argparse.Namespace, options: dict) -> list[dict]:
    """All tasks of the sweep, the long ones (learned, large Hr, quadratic) first for load balancing."""
    Hr_max = max(args.Hr)
    common = {"n_eval": args.n_eval, "seconds": args.seconds, "eval_seed": args.eval_seed}
    learned = [{"fn": "learned_task", "kwargs": {"Hr": Hr, "policy": policy, "seed": seed,
                                                 "iterations": args.iterations, **common, "options": options}}
               for Hr in sorted(args.Hr, reverse=True) for policy in sorted(args.policies, reverse=True)
               for seed in args.seeds]
    horizon = round(HORIZON_SECONDS / paper_problem("cartpole")[0].dt)
    lq = [{"fn": "lq_task", "kwargs": {"Hr": Hr, "horizon": h, **common, "Hr_max": Hr_max}}
          for Hr in sorted(args.Hr, reverse=True) for h in (horizon, None)]
    nmpc = [{"fn": "nmpc_task", "kwargs": {"Hr": Hr, "cost": cost, **common, "Hr_max": Hr_max}}
            for Hr in sorted(args.Hr, reverse=True) for cost in sorted(args.nmpc, reverse=True)]
    return learned + nmpc + lq


def _key(task: dict) -> str:
    return json.dumps(task, sort_keys=True)


def append_record(path: Path, record: dict) -> None:
    """Append one finished task's record to ``records.jsonl`` as one JSON line."""
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def record_line(label: str, record: dict) -> str:
    """One finished task's progress line: its label, then its costs and falls from rest and on large steps."""
    return (f"  {label}: cost {record['mean']:.4f}, falls {record['falls']}, large steps "
            f"{record['stationary_mean']:.4f} ({record['stationary_falls']} falls)")


def one_thread_workers() -> None:
    """Set the environment that spawned local workers inherit: one BLAS thread and one XLA thread each, as the
    sweep runs one task per core (settings already in the environment are kept)."""
    for k, v in WORKER_ENV.items():
        os.environ.setdefault(k, v)
    if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + XLA_ONE_THREAD).strip()


def load_records(path: Path) -> list[dict]:
    """The records of ``records.jsonl`` (a truncated last line from an interrupted run is ignored)."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            if line.strip():
                records.append(json.loads(line))
    return records


# ---------------------------------------------------------------------------------------------- summary
def _fmt(x: float | None, spec: str = ".4f") -> str:
    return "–" if x is None or not np.isfinite(x) else format(x, spec)


def summarise(records: list[dict], args: dict, out: Path) -> str:
    """Write ``figure7.json``, ``figure7.md`` (returned and printed) and ``figure7.png`` from the records."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "figure7.json").write_text(json.dumps({"args": args, "records": records}, indent=1))
    Hrs = sorted({r["Hr"] for r in records})
    found = {r["controller"] for r in records if r["kind"] == "lq"}
    lq_names = [n for n in LQ_NAMES if n in found] + sorted(found - set(LQ_NAMES))
    policies = [p for p in POLICIES if any(r["kind"] == "learned" and r["controller"] == p for r in records)]
    lq = {(r["Hr"], r["controller"]): r for r in records if r["kind"] == "lq"}
    learned = {(Hr, p): sorted((r for r in records if r["kind"] == "learned" and r["Hr"] == Hr
                                and r["controller"] == p), key=lambda r: r["seed"])
               for Hr in Hrs for p in policies}
    n_eval = args.get("n_eval")
    base = LQ_NAMES[0]

    def seed_stats(sel: list[dict]) -> tuple[float, float]:
        means = np.array([r["mean"] for r in sel])
        if len(sel) == 0:
            return float("nan"), float("nan")
        if len(sel) == 1:  # one seed: the standard error over the references
            return float(means[0]), float(sel[0]["stderr"])
        return float(means.mean()), float(means.std(ddof=1) / np.sqrt(len(means)))

    # (i) main table
    head = ["Hr", f"{base} best R", base, *[n for n in lq_names if n != base]]
    for p in policies:
        head += [f"{p} mean ± se", f"{p} median /{base}", f"{p} worst /{base}", f"{p} falls"]
    rows = []
    for Hr in Hrs:
        b = lq.get((Hr, base))
        row = [str(Hr), _fmt(b["R"], ".3g") if b else "–", _fmt(b["mean"]) if b else "–"]
        row += [_fmt(lq[(Hr, n)]["mean"]) if (Hr, n) in lq else "–" for n in lq_names if n != base]
        for p in policies:
            sel = learned[(Hr, p)]
            if not sel:
                row += ["–"] * 4
                continue
            m, se = seed_stats(sel)
            ratios = np.array([r["mean"] for r in sel]) / b["mean"] if b else np.array([np.nan])
            runs = sum(len(r["costs"]) for r in sel)
            row += [f"{m:.4f} ± {se:.4f}", _fmt(float(np.median(ratios)), ".2f"), _fmt(float(ratios.max()), ".2f"),
                    f"{sum(r['falls'] for r in sel)}/{runs}"]
        rows.append(row)
    seeds = sorted({r["seed"] for r in records if r["kind"] == "learned"})
    lines = [f"## Figure 7: average stage cost (tip cost, sigma_c = 0.25) over {n_eval} references of "
             f"{args.get('seconds')} s starting at rest", ""]
    if policies:
        lines += [f"Learned: {args.get('iterations')} iterations, seeds {seeds}, "
                  f"options {json.dumps(args.get('learner_options') or {})}; mean ± standard error over seeds "
                  f"(over references for a single seed); ratios are per seed to {base}; falls = rollouts with a "
                  "dropped pole.", ""]
    lines.append(_table(head, rows))

    # (ii) large initial steps
    head2 = ["Hr", *lq_names, *policies]
    rows2 = []
    for Hr in Hrs:
        row = [str(Hr)]
        for n in lq_names:
            r = lq.get((Hr, n))
            row.append(f"{r['stationary_falls']}/{len(r['stationary_costs'])} ({r['stationary_mean']:.3f})"
                       if r else "–")
        for p in policies:
            sel = learned[(Hr, p)]
            row.append(f"{sum(r['stationary_falls'] for r in sel)}/{sum(len(r['stationary_costs']) for r in sel)}"
                       f" ({np.mean([r['stationary_mean'] for r in sel]):.3f})" if sel else "–")
        rows2.append(row)
    lines += ["", "## Large initial steps: references with r_0 from the stationary law", "",
              "Falls / rollouts (mean average stage cost); learned summed over seeds.", "", _table(head2, rows2)]

    # (iii) fit time
    rows3 = []
    for p in policies:
        fit = np.array([r["fit_s"] for Hr in Hrs for r in learned[(Hr, p)]])
        rows3.append([p, str(fit.size), f"{np.median(fit):.0f}", f"{fit.max():.0f}"])
    if rows3:
        lines += ["", "## Fit time", "", _table(["policy", "fits", "median fit s", "max fit s"], rows3)]
    md = "\n".join(lines) + "\n"
    (out / "figure7.md").write_text(md)
    print(md)

    # figure
    curves: dict[str, tuple[list[float], list[float]]] = {}
    points: dict[str, list[list[float]]] = {}
    for n in lq_names:
        curves[n] = ([lq[(Hr, n)]["mean"] if (Hr, n) in lq else np.nan for Hr in Hrs],
                     [lq[(Hr, n)]["stderr"] if (Hr, n) in lq else np.nan for Hr in Hrs])
    for p in policies:
        stats = [seed_stats(learned[(Hr, p)]) for Hr in Hrs]
        curves[f"learned {p}"] = ([s[0] for s in stats], [s[1] for s in stats])
        points[f"learned {p}"] = [[r["mean"] for r in learned[(Hr, p)]] for Hr in Hrs]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    plot_preview_sweep(Hrs, curves, ax, points)
    ax.set_xticks(Hrs)
    ax.set_title("Cart-pole tracking (Hall et al. 2011, Fig. 7)"
                 + (f"; dots: {len(seeds)} seeds" if len(seeds) > 1 else ""))
    print(f"wrote {out / 'figure7.md'}, {out / 'figure7.json'}, {save_figure(fig, out / 'figure7.png')}")
    return md


def _table(head: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                     + ["| " + " | ".join(r) + " |" for r in rows])


# ---------------------------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--Hr", type=positive_int, nargs="+", default=list(range(1, 8)), help="preview horizons (1..7)")
    ap.add_argument("--policies", nargs="*", default=list(FIGURE_POLICIES), choices=POLICIES,
                    help="learned policy structures (default: the learner's linear and quadratic ones, "
                         f"{' and '.join(FIGURE_POLICIES)}; also the paper's sine ones and the clipped ones); "
                         "none: LQ only")
    ap.add_argument("--seeds", type=nonnegative_int, nargs="*", default=[0, 1, 2, 3, 4], help="learning seeds (0..4)")
    ap.add_argument("--iterations", type=nonnegative_int, default=8,
                    help="learning iterations after the random inputs (8)")
    ap.add_argument("--jobs", type=positive_int, default=2, help="local worker processes (2; 1 = in this process)")
    ap.add_argument("--scheduler", metavar="ADDRESS", default=None,
                    help="run on this Dask scheduler instead of local processes")
    ap.add_argument("--nmpc", nargs="*", choices=COSTS, default=None,
                    help="add NMPC with the best LQ H=20 weight: alone, the quadratic (LQ) objective as a third "
                         "line (about 1 min per Hr); with costs, a line for each ('tip': the evaluation's cost, "
                         "about 2-3 min per Hr)")
    ap.add_argument("--n-eval", type=positive_int, default=20, help="evaluation references (20)")
    ap.add_argument("--seconds", type=positive_float, default=30.0,
                    help="length of each evaluation reference in s (30)")
    ap.add_argument("--eval-seed", type=nonnegative_int, default=12345,
                    help="seed of the LQ tuning and evaluation references")
    ap.add_argument("--learner-options", metavar="JSON", default="{}",
                    help="JSON dict of keyword arguments for SelfTuningRegulator (ablations)")
    ap.add_argument("--out", default="results/figure7", help="output folder (results/figure7)")
    ap.add_argument("--resume", action="store_true",
                    help="skip the tasks already in OUT/records.jsonl (without it, an old file is moved to "
                    "records.jsonl.prev)")
    ap.add_argument("--replot", action="store_true", help="only redraw from OUT/figure7.json")
    return ap


def nmpc_costs(given: list[str] | None) -> list[str]:
    """The NMPC objectives ``--nmpc`` asks for: none without it, the LQ objective for a bare ``--nmpc``."""
    return [] if given is None else sorted(set(given or ["quadratic"]))


def learner_options(ap: argparse.ArgumentParser, text: str, reserved: tuple[str, ...] = ("policy", "progress")
                    ) -> dict:
    """``--learner-options``: a JSON object of ``SelfTuningRegulator`` keywords other than ``reserved`` (those the
    script sets itself); anything else is a usage error."""
    try:
        options = json.loads(text)
    except json.JSONDecodeError as exc:
        ap.error(f"--learner-options is not valid JSON: {exc}")
    if not isinstance(options, dict) or set(reserved) & set(options):
        ap.error("--learner-options must be a JSON object of SelfTuningRegulator keywords other than "
                 + " / ".join(reserved))
    return options


def check_learner(ap: argparse.ArgumentParser, problem: str, policies: list, options: dict,
                  Hr: int | None = None) -> None:
    """Build the learner of ``paper_problem(problem)`` once per policy (at ``Hr``, or the problem's own), so that a
    misspelt or rejected ``--learner-options`` entry is a usage error before any work starts."""
    plant, reference, forced_Hr = paper_problem(problem)
    for policy in policies:
        check_learner_on(ap, plant, reference, forced_Hr or Hr, options, policy)


def check_learner_on(ap: argparse.ArgumentParser, plant: Any, reference: Any, Hr: int, options: dict,
                     policy: str | None = None, where: str = "") -> None:
    """Build ``SelfTuningRegulator(plant, reference, Hr, policy=policy, **options)`` once; a rejected option is a
    usage error (``where`` says on what, e.g. " on the heavy pole plant")."""
    try:
        SelfTuningRegulator(plant, reference, Hr, policy=policy, progress=False, **options)
    except (TypeError, ValueError) as exc:
        ap.error(f"--learner-options rejected by SelfTuningRegulator{where}: {exc}")


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    args.nmpc = nmpc_costs(args.nmpc)
    out = Path(args.out)
    if args.replot:
        if not (out / "figure7.json").exists():
            ap.error(f"--replot needs {out / 'figure7.json'}, the summary of an earlier run")
        saved = json.loads((out / "figure7.json").read_text())
        summarise(saved["records"], saved["args"], out)
        return 0
    if args.policies and not args.seeds:
        ap.error("--seeds is empty but --policies asks for learned trackers")
    options = learner_options(ap, args.learner_options)
    check_learner(ap, "cartpole", args.policies, options, min(args.Hr))

    out.mkdir(parents=True, exist_ok=True)
    jsonl = out / "records.jsonl"
    tasks = build_tasks(args, options)
    wanted = {_key(t) for t in tasks}
    done = {_key(r["task"]): r for r in load_records(jsonl) if "task" in r} if args.resume else {}
    done = {k: r for k, r in done.items() if k in wanted}
    todo = [t for t in tasks if _key(t) not in done]
    if not args.resume and jsonl.exists() and jsonl.stat().st_size:
        jsonl.replace(jsonl.with_suffix(".jsonl.prev"))  # a fresh sweep; keep the previous records aside
    print(f"{len(tasks)} tasks ({len(done)} already in {jsonl}, {len(todo)} to run) on "
          + (f"Dask scheduler {args.scheduler}" if args.scheduler else f"{args.jobs} local process(es)"),
          flush=True)

    def save(i: int, record: dict) -> None:
        append_record(jsonl, record)
        r = record
        extra = f" seed {r['seed']}, fit {r['fit_s']:.0f} s" if r["kind"] == "learned" else f" R {r['R']:.3g}"
        tqdm.write(record_line(f"Hr {r['Hr']} {r['controller']}:{extra}", r))

    if args.scheduler is None and args.jobs > 1:
        one_thread_workers()
    t0 = time.perf_counter()
    new = []
    if todo:
        with make_executor(args.jobs, args.scheduler, max_tasks_per_child=MAX_TASKS_PER_CHILD) as ex:
            new = run_tasks(run_record, todo, ex, desc="figure 7", on_result=save)
    print(f"sweep took {time.perf_counter() - t0:.0f} s", flush=True)
    by_key = {**done, **{_key(r["task"]): r for r in new}}
    records = [by_key[_key(t)] for t in tasks]
    records.sort(key=lambda r: (r["Hr"], r["kind"] != "lq", r["controller"], r.get("seed", -1)))
    summarise(records, {**vars(args), "learner_options": options}, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
