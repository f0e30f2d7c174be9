"""Paper Figure 8: the double cart-pole tracks a sinusoid, the learned tracker beside the best LQ tracker.

Protocol: ``DoubleCartPole()`` (dt = 0.05 s, u_max = 10 N); reference ``r(t) = A sin(0.8 t)`` with
``A ~ N(0, l^2)`` moving the cart, previewed as ``[position, rate]`` (p = 2, Hr = 1); the learned tracker is
``SelfTuningRegulator(DoubleCartPole(), reference, 1)`` fitted with only a seed (its defaults for this plant: the
clipped quadratic policy holding the LQ law designed on the GP model, 60 s of interaction);
the baseline is the best-R receding-horizon LQ tracker (horizon 5 s = 100 steps, R swept on the true plant).
Every controller runs on the same ``--n-eval`` references of ``--seconds`` s; a fall is
``|theta1| > pi/2`` or ``|theta2| > pi/2``. The evaluation start is ``x0 ~ N(0, x0_std^2 I)`` (``--x0-std``).

Each (policy, seed) fit is one task of :mod:`gptrack_ctrl.sweep` (``--jobs`` local processes). Outputs in
``--out``: ``figure8.json`` (every record), ``figure8.md`` (the tables) and ``figure8.png`` (cart position and
tip distance against time for the reference, LQ and learned on reference no. 0, the tip distance on the first
reference the best LQ tracker drops, and the learning histories). Beside them, LQ trackers for every R of the
sweep designed on the plant's linearisation and on each fit's GP model (data only), the best LQ tracker behind
the default learner's reference governor (its angle bound, on the plant's linearisation), and
each learned tracker without its governor. ``--repeats K`` also runs every one of these controllers K times
per reference with independent noise: a fall on one noise draw says little about how likely it is.
``--other-references S ...`` scores them on other reference sets too (those of ``--eval-seed S``).

    python baselines/figure8.py                                   # the default learner, seeds 0 1 2, full protocol
    python baselines/figure8.py --policies quadratic --seeds 0    # the paper's sine quadratic policy, searched
    python baselines/figure8.py --policies linear --seeds 0       # does the linear policy stabilise?
    python baselines/figure8.py --policies --nmpc                 # NMPC (best LQ R, LQ terminal cost) beside LQ
    python baselines/figure8.py --repeats 5                       # also the fall rates under repeated noise
    python baselines/figure8.py --repeats 5 --other-references 2027 4241   # ... and on two other reference sets
    python baselines/figure8.py --replot                          # redraw from OUT/figure8.json
    python baselines/figure8.py --seeds 0 --iterations 1 --n-eval 2 --seconds 2 --out /tmp/f8   # smoke test
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from arguments import nonnegative_int, positive_float, positive_int
from figure7 import check_learner, learner_options

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.compilation_cache import enable_compilation_cache
from gptrack_ctrl.governor import ReferenceGovernor
from gptrack_ctrl.lq import design_lq_tracker, tune_lq_tracker
from gptrack_ctrl.nmpc import NMPCSolverWarning, design_nmpc_tracker
from gptrack_ctrl.plots import _pyplot, save_figure
from gptrack_ctrl.regulator import POLICIES, SelfTuningRegulator
from gptrack_ctrl.simulate import EvaluationTable, TipCost, Trajectory, evaluate
from gptrack_ctrl.sweep import make_executor, run_tasks

LQ_HORIZON_SECONDS = 5.0
LQ_NAME, NMPC_NAME = "LQ H=100", "NMPC H=20"  # the NMPC record says which terminal cost it had
GOVERNED_NAME = "LQ H=100 + governor"
NMPC_HORIZON, NMPC_SUBSTEPS = 20, 3
R_GRID = np.logspace(-3, -1, 9)


def _trajectory_record(traj: Trajectory, plant: Any, S: np.ndarray) -> dict[str, list]:
    """Time, reference position, cart position and tip-to-reference distance of one rollout."""
    distance = TipCost(plant, S).distance(np.hstack([traj.x[:-1], traj.r[:, :S.shape[1]]]))
    return {"time": traj.time[:-1].tolist(), "r": traj.r[:, 0].tolist(), "x": traj.x[:-1, 0].tolist(),
            "tip_distance": distance.tolist()}


def _evaluate(name: str, controller: Any, plant: Any, reference: Any, n_eval: int, T: int, eval_seed: int,
              x0_std: float, repeats: int = 1, other_seeds: tuple[int, ...] = (),
              shown: int | str | None = None) -> dict[str, Any]:
    """One rollout per reference (the record); with ``repeats > 1`` also ``repeats`` per reference, and on the
    references of each of ``other_seeds`` (drawn as ``eval_seed`` draws its own) both again. The single
    evaluation is the first rollout of each reference's ``repeats``, so no rollout runs twice.

    The record keeps the rollout of reference no. 0 and, as ``"shown"``, that of reference no. ``shown`` (with
    ``"fall"``: the first this controller drops, if any).
    """
    repeated = evaluate({name: controller}, plant, reference, n_eval, T, np.random.default_rng(eval_seed + 1),
                        x0_std=x0_std, keep_trajectories=True, repeats=repeats)
    table = repeated.first_runs()
    record = {"mean": float(table.mean[0]), "stderr": float(table.stderr[0]), "falls": int(table.falls[0]),
              "costs": table.costs[0].tolist(), "fell": table.fell[0].tolist(),
              "trajectory": _trajectory_record(table.trajectories[name][0], plant, reference.S)}
    if shown == "fall":
        shown = int(np.flatnonzero(table.fell[0])[0]) if table.falls[0] else None
    if shown is not None:
        record["shown"] = {"index": shown,
                           **_trajectory_record(table.trajectories[name][shown], plant, reference.S)}
    if repeats > 1:
        record["repeated"] = _scores(repeated)
    if other_seeds:
        record["other_references"] = {}
        for seed in other_seeds:
            other = evaluate([controller], plant, reference, n_eval, T, np.random.default_rng(seed + 1),
                             x0_std=x0_std, repeats=repeats)
            record["other_references"][str(seed)] = {"single": _scores(other.first_runs()),
                                                     **({"repeated": _scores(other)} if repeats > 1 else {})}
    return record


def _scores(table: EvaluationTable) -> dict[str, Any]:
    """Mean cost, falls and per-reference fall rates of the one controller of ``table``."""
    return {"repeats": table.repeats, "mean": float(table.mean[0]), "falls": int(table.falls[0]),
            "runs": int(table.fell[0].size), "fall_rates": table.fall_rates[0].tolist()}


def shown_reference(base: dict) -> int | None:
    """The reference whose rollouts the plot shows beside no. 0: the first the best LQ tracker drops, if any."""
    return base[LQ_NAME].get("shown", {}).get("index")


def learner_governor_angle() -> float | None:
    """The angle bound of the default double cart-pole learner's reference governor (rad)."""
    plant, reference, Hr = paper_problem("double")
    return SelfTuningRegulator(plant, reference, Hr, progress=False).governor_angle


def baseline_task(n_eval: int, seconds: float, eval_seed: int, x0_std: float, nmpc: bool,
                  nmpc_tail: int = 80, repeats: int = 1, other_seeds: tuple[int, ...] = ()) -> dict:
    """Tune the best-R LQ tracker on the true plant, evaluate it, behind the default learner's reference
    governor (its angle bound, on the plant's linearisation) and NMPC with its R.

    With ``nmpc_tail > 0`` the NMPC's terminal cost is the value matrix of the ``nmpc_tail``-step LQ law
    (same Q, R, reference) on the linearisation: 20 nonlinear steps and an LQ tail.
    """
    plant, reference, Hr = paper_problem("double")
    T, H = round(seconds / plant.dt), round(LQ_HORIZON_SECONDS / plant.dt)
    t0 = time.perf_counter()
    lq, sweep = tune_lq_tracker(plant, reference, Hr, R_grid=R_GRID, horizon=H, n_trajectories=n_eval, T=T,
                                rng=np.random.default_rng(eval_seed), x0_std=x0_std)
    out = {"kind": "baseline", "best_R": sweep.best_R, "eval_seed": eval_seed,
           "sweep": {"R": sweep.R.tolist(), "mean": sweep.mean.tolist()},
           "seconds": time.perf_counter() - t0,
           LQ_NAME: _evaluate(LQ_NAME, lq, plant, reference, n_eval, T, eval_seed, x0_std, repeats, other_seeds,
                              shown="fall"),
           "lq_grid": lq_grid(plant.linearize(), plant, reference, Hr, n_eval, T, eval_seed, x0_std)}
    angle = learner_governor_angle()
    if angle is not None:
        governed = ReferenceGovernor.for_tracker(lq, dict.fromkeys(plant.angle_indices.tolist(), angle), horizon=H)
        out[GOVERNED_NAME] = _evaluate(GOVERNED_NAME, governed, plant, reference, n_eval, T, eval_seed, x0_std,
                                       repeats, other_seeds, shown_reference(out))
        out[GOVERNED_NAME]["governor_angle"] = angle
    if nmpc:
        c = plant.tracking_output
        Q = np.outer(c, c)
        tail = None if nmpc_tail <= 0 else design_lq_tracker(plant.linearize(), Hr, Q=Q, R=sweep.best_R,
                                                              reference=reference, horizon=nmpc_tail)
        ctrl = design_nmpc_tracker(plant, Hr, Q=Q, R=sweep.best_R, reference=reference, horizon=NMPC_HORIZON,
                                   u_max=plant.u_max, substeps=NMPC_SUBSTEPS, terminal=tail)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NMPCSolverWarning)
            out[NMPC_NAME] = _evaluate(NMPC_NAME, ctrl, plant, reference, n_eval, T, eval_seed, x0_std)
        out[NMPC_NAME]["solver_failures"] = int(ctrl.failures)
        out[NMPC_NAME]["terminal_lq_steps"] = max(nmpc_tail, 0)
        out[NMPC_NAME]["solve_ms_median"] = 1e3 * float(np.median(ctrl.solve_times))
    return out


def learned_task(policy: str, seed: int, iterations: int | None, n_eval: int, seconds: float, eval_seed: int,
                 x0_std: float, options: dict, repeats: int = 1, other_seeds: tuple[int, ...] = (),
                 shown: int | None = None) -> dict:
    """One fit of the self-tuning regulator on the double cart-pole, evaluated on the common references (and
    without its reference governor, if it has one)."""
    enable_compilation_cache()
    plant, reference, Hr = paper_problem("double")
    stc = SelfTuningRegulator(plant, reference, Hr, policy=policy, progress=False, **options)
    stc.fit(**({} if iterations is None else {"iterations": iterations}), rng=seed)
    name, T = f"learned {policy}", round(seconds / plant.dt)
    controller = stc.controller  # built on each access (the governor linearises the model)
    record = _evaluate(name, controller, plant, reference, n_eval, T, eval_seed, x0_std, repeats, other_seeds, shown)
    if isinstance(controller, ReferenceGovernor):
        record["governor_angle"] = stc.governor_angle
        record["without_governor"] = _evaluate(name, controller.controller, plant, reference, n_eval, T, eval_seed,
                                               x0_std, repeats, other_seeds, shown)
    return {"kind": "learned", "policy": policy, "seed": seed, "fit_seconds": stc.fit_seconds,
            "interaction_seconds": sum(t.T for t in stc.rollouts) * plant.dt, "history": stc.history_dicts(),
            "n_data": int(stc.history[-1].n_data),
            "model_lq": lq_grid(stc.model.linearize(dt=plant.dt), plant, reference, Hr, n_eval, T, eval_seed, x0_std),
            **record}


def lq_grid(linear_model: Any, plant: Any, reference: Any, Hr: int, n_eval: int, T: int, eval_seed: int,
            x0_std: float) -> dict[str, list]:
    """One LQ tracker per weight of ``R_GRID`` designed on ``linear_model``, on the common references.

    :func:`tune_lq_tracker`'s sweep (the LQ baseline's horizon, ``Q = c^T c``) on the evaluation references;
    ``linear_model`` is the plant's linearisation or a learned model's (a discrete ``control.StateSpace``).
    """
    _, sweep = tune_lq_tracker(plant, reference, Hr, R_grid=R_GRID, horizon=round(LQ_HORIZON_SECONDS / plant.dt),
                               n_trajectories=n_eval, T=T, rng=np.random.default_rng(eval_seed + 1), x0_std=x0_std,
                               model=linear_model)
    return {"R": sweep.R.tolist(), "mean": sweep.mean.tolist(), "falls": sweep.falls.tolist()}


def tables(records: list[dict]) -> str:
    """Markdown: the baseline, every learned fit (cost, falls, fit time), the summary per policy."""
    base = next(r for r in records if r["kind"] == "baseline")
    lq = base[LQ_NAME]
    rows = ["| controller | seed | average stage cost | std. error | falls | / LQ | fit (s) | interaction (s) |",
            "|---|---|---|---|---|---|---|---|",
            f"| {LQ_NAME} (R = {base['best_R']:.3g}) | - | {lq['mean']:.4f} | {lq['stderr']:.4f} | "
            f"{lq['falls']}/{len(lq['costs'])} | 1 | - | - |"]
    if GOVERNED_NAME in base:
        gv = base[GOVERNED_NAME]
        rows.append(f"| {GOVERNED_NAME} ({gv['governor_angle']:g} rad) | - | {gv['mean']:.4f} | {gv['stderr']:.4f} | "
                    f"{gv['falls']}/{len(gv['costs'])} | {gv['mean'] / lq['mean']:.2f} | - | - |")
    if NMPC_NAME in base:
        nm = base[NMPC_NAME]
        tail = nm.get("terminal_lq_steps", 0)
        name = f"{NMPC_NAME} + LQ tail {tail}" if tail else NMPC_NAME
        rows.append(f"| {name} | - | {nm['mean']:.4f} | {nm['stderr']:.4f} | {nm['falls']}/{len(nm['costs'])} | "
                    f"{nm['mean'] / lq['mean']:.2f} | - | - |")
    learned = sorted((r for r in records if r["kind"] == "learned"), key=lambda r: (r["policy"], r["seed"]))
    for r in learned:
        rows.append(f"| learned {r['policy']} | {r['seed']} | {r['mean']:.4f} | {r['stderr']:.4f} | "
                    f"{r['falls']}/{len(r['costs'])} | {r['mean'] / lq['mean']:.2f} | {r['fit_seconds']:.0f} | "
                    f"{r['interaction_seconds']:.0f} |")
        if "without_governor" in r:
            w = r["without_governor"]
            rows.append(f"| learned {r['policy']} without its governor | {r['seed']} | {w['mean']:.4f} | "
                        f"{w['stderr']:.4f} | {w['falls']}/{len(w['costs'])} | {w['mean'] / lq['mean']:.2f} | - | - |")
    rows += _robustness_table(base, learned)
    with_model_lq = [r for r in learned if "model_lq" in r]
    if with_model_lq and "lq_grid" in base:
        rows += ["", f"{LQ_NAME} trackers designed on a linear model, per R, on the same references: mean cost "
                 "(falls). The plant's linearisation, and each fit's GP model linearised about upright (data only).",
                 "", "| designed on | " + " | ".join(f"R = {R:.3g}" for R in base["lq_grid"]["R"]) + " |",
                 "|---|" + "---|" * len(base["lq_grid"]["R"])]
        for name, grid in [("the plant", base["lq_grid"])] + [
                (f"GP model of learned {r['policy']}, seed {r['seed']}", r["model_lq"]) for r in with_model_lq]:
            rows.append(f"| {name} | " + " | ".join(f"{m:.4f} ({f})" for m, f in zip(grid["mean"], grid["falls"]))
                        + " |")
    return "\n".join(rows)


def _robustness_table(base: dict, learned: list[dict]) -> list[str]:
    """Markdown rows of the repeated-noise and other-reference evaluations (empty without either)."""
    entries = [(f"{LQ_NAME} (R = {base['best_R']:.3g})", "-", base[LQ_NAME]),
               (GOVERNED_NAME, "-", base.get(GOVERNED_NAME))]
    for r in learned:
        entries += [(f"learned {r['policy']}", r["seed"], r), (f"learned {r['policy']} without its governor",
                                                                r["seed"], r.get("without_governor"))]
    entries = [e for e in entries if e[2]]
    first = entries[0][2]
    if "repeated" not in first and "other_references" not in first:
        return []
    eval_seed = base.get("eval_seed", "main")
    columns = ([(f"{eval_seed}, {first['repeated']['repeats']} runs", lambda rec: rec.get("repeated"))]
               if "repeated" in first else [])
    for seed, sets in first.get("other_references", {}).items():
        columns.append((f"{seed}, 1 run", lambda rec, seed=seed: rec["other_references"][seed]["single"]))
        if "repeated" in sets:
            columns.append((f"{seed}, {sets['repeated']['repeats']} runs",
                            lambda rec, seed=seed: rec["other_references"][seed]["repeated"]))
    rows = ["", "Mean cost (falls / runs) per reference set (by its `--eval-seed`): the evaluation's with independent "
            "noise per run, and other reference sets.", "",
            "| controller | seed | " + " | ".join(name for name, _ in columns) + " |",
            "|---|---|" + "---|" * len(columns)]
    for name, seed, rec in entries:
        cells = [get(rec) for _, get in columns]
        rows.append(f"| {name} | {seed} | " + " | ".join(f"{c['mean']:.4f} ({c['falls']}/{c['runs']})" for c in cells)
                    + " |")
    return rows


def plot(records: list[dict], path: Path) -> Path:
    """Fig. 8 style: cart position and tip distance on the first reference, the tip distance on the reference
    the best LQ tracker drops (if it drops one), and the learning histories."""
    plt = _pyplot()
    base = next(r for r in records if r["kind"] == "baseline")
    learned = sorted((r for r in records if r["kind"] == "learned"), key=lambda r: (r["policy"], r["seed"]))
    shown = "shown" in base[LQ_NAME]
    fig, axes = plt.subplots(1, 4 if shown else 3, figsize=(24 if shown else 18, 4.5))
    traj = base[LQ_NAME]["trajectory"]
    axes[0].plot(traj["time"], traj["r"], "k", lw=2.5, label="reference")
    lines = [(LQ_NAME, base[LQ_NAME], "--")]
    if NMPC_NAME in base:
        lines.append((NMPC_NAME, base[NMPC_NAME], ":"))
    if learned:
        lines.append((f"learned {learned[0]['policy']} (seed {learned[0]['seed']})", learned[0], "-"))
        if "without_governor" in learned[0]:
            lines.append(("the same without its governor", learned[0]["without_governor"], "-."))
    for label, rec, style in lines:
        axes[0].plot(rec["trajectory"]["time"], rec["trajectory"]["x"], style, label=label)
        axes[1].plot(rec["trajectory"]["time"], rec["trajectory"]["tip_distance"], style, label=label)
        if shown and "shown" in rec:
            axes[2].plot(rec["shown"]["time"], rec["shown"]["tip_distance"], style, label=label)
    axes[0].set(xlabel="time (s)", ylabel="cart x-position (m)",
                title="Double cart-pole tracking a sinusoid (Hall et al. 2011, Fig. 8)")
    axes[1].set(xlabel="time (s)", ylabel="tip-to-reference distance (m)", title="Tip distance, same reference")
    if shown:
        index = base[LQ_NAME]["shown"]["index"]
        axes[2].set(xlabel="time (s)", ylabel="tip-to-reference distance (m)",
                    title=f"Tip distance on reference no. {index}, which {LQ_NAME} drops")
    for ax in axes[1:-1]:
        ax.set_yscale("log")
    for ax in axes[:-1]:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    history = axes[-1]
    for r, color in zip(learned, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        it = [h["iteration"] for h in r["history"]]
        history.plot(it, [h["realised_cost"] for h in r["history"]], "o-", color=color,
                     label=f"{r['policy']} seed {r['seed']}: realised")
        history.plot(it, [h["predicted_cost"] for h in r["history"]], "s--", color=color, alpha=0.6,
                     label="predicted by the GP model")
    history.axhline(base[LQ_NAME]["mean"], color="k", ls=":", label=f"{LQ_NAME} (evaluation)")
    history.set(xlabel="iteration (0 = random inputs)", ylabel="average stage cost", ylim=(0, 1.05),
                title="Learning history (3 s rollouts)")
    history.legend(fontsize=7)
    return save_figure(fig, path)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="*", default=["saturated-quadratic"], choices=POLICIES,
                    help="learned policies (saturated-quadratic, the learner's default: clipped at u_max, the LQ "
                         "law designed on the GP model; quadratic: the paper's sine, by policy search)")
    ap.add_argument("--seeds", type=nonnegative_int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--iterations", type=nonnegative_int, default=None,
                    help="learning iterations (the learner's default)")
    ap.add_argument("--learner-options", metavar="JSON", default="{}",
                    help="extra SelfTuningRegulator keywords, e.g. '{\"n_inducing\": 200}'")
    ap.add_argument("--nmpc", action="store_true", help="also NMPC with the best LQ R (horizon 20 steps)")
    ap.add_argument("--nmpc-tail", type=nonnegative_int, default=80,
                    help="steps of the LQ law whose value matrix is the NMPC's terminal cost (80: with the 20 "
                         "NMPC steps, the LQ's 100; 0: no terminal cost)")
    ap.add_argument("--n-eval", type=positive_int, default=20, help="evaluation references (20)")
    ap.add_argument("--seconds", type=positive_float, default=20.0, help="length of each reference in s (20)")
    ap.add_argument("--x0-std", type=positive_float, default=0.01,
                    help="std of the evaluation start about upright (0.01)")
    ap.add_argument("--eval-seed", type=nonnegative_int, default=808,
                    help="seed of the LQ tuning and evaluation references")
    ap.add_argument("--repeats", type=positive_int, default=1,
                    help="also evaluate every controller this many times per reference with independent noise (1: no)")
    ap.add_argument("--other-references", type=nonnegative_int, nargs="*", default=[], metavar="EVAL_SEED",
                    help="also evaluate every controller on the reference sets of these evaluation seeds")
    ap.add_argument("--jobs", type=positive_int, default=1, help="local worker processes (1 = in this process)")
    ap.add_argument("--out", default="results/figure8")
    ap.add_argument("--replot", action="store_true", help="only redraw from OUT/figure8.json")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.replot:
        if not (out / "figure8.json").exists():
            ap.error(f"--replot needs {out / 'figure8.json'}, the summary of an earlier run")
        records = json.loads((out / "figure8.json").read_text())["records"]
    else:
        options = learner_options(ap, args.learner_options)
        check_learner(ap, "double", args.policies, options)
        out.mkdir(parents=True, exist_ok=True)
        common = {"n_eval": args.n_eval, "seconds": args.seconds, "eval_seed": args.eval_seed, "x0_std": args.x0_std,
                  "repeats": args.repeats, "other_seeds": tuple(args.other_references)}
        print("tuning the LQ baseline ...", flush=True)
        records = [baseline_task(**common, nmpc=args.nmpc, nmpc_tail=args.nmpc_tail)]
        tasks = [{"policy": p, "seed": s, "iterations": args.iterations, "options": options,
                  "shown": shown_reference(records[0]), **common}
                 for p in args.policies for s in args.seeds]
        with make_executor(jobs=args.jobs) as ex:
            records += run_tasks(learned_task, tasks, ex, desc="figure 8 fits")
        (out / "figure8.json").write_text(json.dumps({"arguments": vars(args), "records": records}, indent=1))
    text = tables(records)
    print(f"\nDoubleCartPole, sinusoid 0.8 rad/s: average stage cost over the evaluation references\n\n{text}")
    (out / "figure8.md").write_text(text + "\n")
    print(f"wrote {plot(records, out / 'figure8.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
