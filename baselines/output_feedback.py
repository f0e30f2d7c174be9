"""Output feedback: the trackers see only the measured positions and angles, through filterpy state estimators.

Cart-pole (Hr = 3, ``--plant cartpole``): the measurement is ``y = [x, theta] + v``, ``v ~ N(0, 0.01^2 I)``; the
protocol is Figure 7's (``baselines/figure7.py``): the best-R receding-horizon LQ tracker (H = 20 steps) tuned
on 20 references from seed ``--eval-seed``, every controller scored on the same 20 references of 30 s from
rest drawn from seed ``--eval-seed + 1``. Each pair is the same tracker with an observer, against itself with
the noisy full state (std 0.01 per state, today's default):

- LQ + ``KalmanObserver(plant.linearize())`` and LQ + ``UnscentedObserver(plant.step)``;
- the learned trackers of ``SelfTuningRegulator(CartPole(), ref, 3, input_weight=rho).fit(rng=seed)`` for
  every seed of ``--learned-seeds`` and every ``rho`` of ``--input-weights`` (0, the default learner, and
  0.0142, the learner fitted for output feedback), each + ``UnscentedObserver(model.mean_step)``: the learned
  loop uses its GP model and no plant model (the fits are cached in OUT);
- the LQ tracker re-tuned for output feedback: ``tune_lq_tracker(..., observer=..., avoid_falls=True)`` sweeps
  R with the observer in the loop on the tuning references, and keeps the cheapest weight that drops no pole
  there.

Every ratio is against the same tracker with the full state; the ``/ best LQ`` column divides by the best
full-state LQ tracker instead.

Double cart-pole (``--plant double``): ``y = [x, theta1, theta2] + v``, a protocol like Figure 8's (receding
horizon 100 steps, sinusoid references of 20 s, starts ``x0 ~ N(0, 0.01^2 I)``, which is also the observers'
initial belief) with its own grid and seeds: R on ``logspace(-4, 0, 9)`` tuned on seed 7, references from seed 8
(``baselines/figure8.py`` tunes on ``logspace(-3, -1, 9)`` and seed 808, evaluates on 809): LQ + KF and LQ + UKF,
and the LQ re-tuned with each observer on ``logspace(-2, 0, 5)``.

The Kalman filter is re-tuned together with its process-noise std (``KF_PROCESS_STDS``: the plant's 0.01 and
larger values, which stand for the error of the linear model when the pole swings); the best pair on the tuning
references wins.

    python baselines/output_feedback.py                    # cart-pole table (6 learned fits of ~2 min, cached)
    python baselines/output_feedback.py --plant double     # double cart-pole table
    python baselines/output_feedback.py --no-learned --n-eval 4 --seconds 6 --out /tmp/of   # smoke test

Writes ``OUT/output_feedback_{plant}.md`` (printed) and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from arguments import nonnegative_float, nonnegative_int, positive_float, positive_int

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.compilation_cache import enable_compilation_cache
from gptrack_ctrl.dynamics import DynamicsModel
from gptrack_ctrl.estimate import KalmanObserver, OutputFeedback, UnscentedObserver
from gptrack_ctrl.lq import tune_lq_tracker
from gptrack_ctrl.plants import Plant
from gptrack_ctrl.regulator import LearnedTracker, SelfTuningRegulator
from gptrack_ctrl.simulate import EvaluationTable, evaluate

MEASUREMENT_STD = 0.01
#: the process-noise stds the re-tuned Kalman filter chooses from: the plant's 0.01, and larger ones that stand for
#: the error of its linear model when the pole swings
KF_PROCESS_STDS = (0.01, 0.03, 0.1)
#: the cart-pole learners' input weights: the default (0), and one fitted for output feedback
INPUT_WEIGHTS = (0.0, 0.0142)
#: per plant: Hr, receding horizon, R grid, tuning and evaluation seeds (relative to --eval-seed), pad_Hr
PROTOCOL: dict[str, dict[str, Any]] = {
    "cartpole": {"Hr": 3, "horizon": 20, "R_grid": np.logspace(-4, 0, 17), "retune_grid": np.logspace(-3, -1, 9),
                 "seconds": 30.0, "pad_Hr": 7, "x0_std": 0.1},
    "double": {"Hr": 1, "horizon": 100, "R_grid": np.logspace(-4, 0, 9), "retune_grid": np.logspace(-2, 0, 5),
               "seconds": 20.0, "pad_Hr": None, "x0_std": 0.01},
}


def measured_outputs(plant: Plant) -> np.ndarray:
    """``C_y`` [1 + links, n]: the cart position and every link angle."""
    rows = [0, *plant.angle_indices.tolist()]
    return np.eye(plant.n)[rows]


def observer(plant: Plant, C_y: np.ndarray, kind: str, x0_std: float,
             process_std: float | None = None) -> KalmanObserver | UnscentedObserver:
    """A fresh ``"KF"`` (on ``plant.linearize()``) or ``"UKF"`` (on ``plant.step``) observer of the plant."""
    if kind == "KF":
        return KalmanObserver(plant.linearize(), C_y, measurement_std=MEASUREMENT_STD, process_std=process_std,
                              x0_std=x0_std)
    return UnscentedObserver(plant.step, C_y, measurement_std=MEASUREMENT_STD, process_std=process_std,
                             x0_std=x0_std, angles=plant.angle_indices)


def learned_tracker(plant: Plant, reference: Any, Hr: int, seed: int, input_weight: float,
                    out: Path) -> tuple[LearnedTracker, DynamicsModel, float]:
    """The learned tracker and its GP model of seed ``seed`` (read from OUT when saved there), and the fit time."""
    tag = f"seed{seed}" + (f"_iw{input_weight:g}" if input_weight else "")
    ctrl_path, model_path = out / f"learned_{tag}.npz", out / f"model_{tag}.npz"
    if ctrl_path.exists() and model_path.exists():
        return LearnedTracker.load(ctrl_path), DynamicsModel.load(model_path), float("nan")
    stc = SelfTuningRegulator(plant, reference, Hr, input_weight=input_weight, progress=False).fit(rng=seed)
    stc.controller.save(ctrl_path)
    stc.model.save(model_path)
    return stc.controller, stc.model, stc.fit_seconds


def row(name: str, full: EvaluationTable, full_name: str, of: EvaluationTable, of_name: str,
        best_lq: float) -> dict[str, Any]:
    """One pair: the output-feedback cost relative to the same tracker's full-state one and to the best LQ's."""
    i, j = full.names.index(full_name), of.names.index(of_name)
    return {"pair": name, "full_state": float(full.mean[i]), "output_feedback": float(of.mean[j]),
            "stderr": float(of.stderr[j]), "ratio": float(of.mean[j] / full.mean[i]),
            "median_ratio": float(np.median(of.costs[j] / full.costs[i])),
            "vs_best_lq": float(of.mean[j] / best_lq),
            "falls_full": int(full.falls[i]), "falls_output_feedback": int(of.falls[j]), "n": int(of.costs.shape[1])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plant", choices=tuple(PROTOCOL), default="cartpole")
    ap.add_argument("--n-eval", type=positive_int, default=20, help="evaluation references (20)")
    ap.add_argument("--seconds", type=positive_float, default=None,
                    help="reference length in s (30 cart-pole, 20 double)")
    ap.add_argument("--eval-seed", type=nonnegative_int, default=None,
                    help="tuning seed; the evaluation uses the next one (12345 cart-pole as Figure 7; 7 double)")
    ap.add_argument("--learned-seeds", type=nonnegative_int, nargs="+", default=[0, 1, 2],
                    help="seeds of the learned fits (0 1 2)")
    ap.add_argument("--input-weights", type=nonnegative_float, nargs="+", default=list(INPUT_WEIGHTS),
                    help=f"the learners' input weights rho (default {' '.join(map(str, INPUT_WEIGHTS))}: the "
                         "default learner, and one fitted for output feedback)")
    ap.add_argument("--no-learned", action="store_true", help="LQ pairs only")
    ap.add_argument("--no-retune", action="store_true", help="skip the LQ re-tuned for output feedback")
    ap.add_argument("--out", default="results/output_feedback", help="output folder (results/output_feedback)")
    args = ap.parse_args(argv)
    enable_compilation_cache()
    proto = PROTOCOL[args.plant]
    plant, reference, _ = paper_problem(args.plant)
    Hr, horizon = proto["Hr"], proto["horizon"]
    seconds = proto["seconds"] if args.seconds is None else args.seconds
    eval_seed = (12345 if args.plant == "cartpole" else 7) if args.eval_seed is None else args.eval_seed
    T, n_eval, x0_std = round(seconds / plant.dt), args.n_eval, proto["x0_std"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    C_y = measured_outputs(plant)
    t0 = time.perf_counter()

    def score(named: dict[str, Any], seed: int, measured: bool) -> EvaluationTable:
        return evaluate(named, plant, reference, n_eval, T, np.random.default_rng(seed), x0_std=x0_std,
                        measurement=C_y if measured else None, measurement_std=MEASUREMENT_STD if measured else None)

    lq, sweep = tune_lq_tracker(plant, reference, Hr, R_grid=proto["R_grid"], horizon=horizon, n_trajectories=n_eval,
                                T=T, rng=np.random.default_rng(eval_seed), pad_Hr=proto["pad_Hr"], x0_std=x0_std)
    print(f"best full-state LQ: R = {sweep.best_R:.3g} ({time.perf_counter() - t0:.0f} s)", flush=True)
    full_named: dict[str, Any] = {"LQ": lq}
    of_named: dict[str, Any] = {f"LQ + {k}": OutputFeedback(lq, observer(plant, C_y, k, x0_std)) for k in ("KF", "UKF")}
    fit_s: dict[str, float] = {}
    if args.plant == "cartpole" and not args.no_learned:
        for rho in args.input_weights:
            for seed in args.learned_seeds:
                learned, model, fit_s[f"{seed}, {rho:g}"] = learned_tracker(plant, reference, Hr, seed, rho, out)
                name = f"learned (seed {seed}" + (f", input weight {rho:g})" if rho else ")")
                full_named[name] = learned
                of_named[f"{name} + UKF(model.mean_step)"] = OutputFeedback(learned, UnscentedObserver(
                    model.mean_step, C_y, measurement_std=MEASUREMENT_STD, x0_std=x0_std, angles=plant.angle_indices))
    full = score(full_named, eval_seed + 1, measured=False)
    of = score(of_named, eval_seed + 1, measured=True)
    best_lq = full["LQ"]
    rows = [row(name, full, name.split(" + ")[0], of, name, best_lq) for name in of_named]
    print(f"evaluated ({time.perf_counter() - t0:.0f} s)", flush=True)

    retuned: dict[str, dict[str, Any]] = {}
    if proto["retune_grid"] is not None and not args.no_retune:
        for kind, process_stds in (("KF", KF_PROCESS_STDS), ("UKF", (None,))):
            tunings = [tune_lq_tracker(
                plant, reference, Hr, R_grid=proto["retune_grid"], horizon=horizon, n_trajectories=n_eval, T=T,
                rng=np.random.default_rng(eval_seed), pad_Hr=proto["pad_Hr"], x0_std=x0_std,
                observer=lambda kind=kind, ps=ps: observer(plant, C_y, kind, x0_std, ps),
                measurement_std=MEASUREMENT_STD, avoid_falls=True) for ps in process_stds]
            # the cheapest choice without a fall on the tuning references, as within each sweep
            (tuned, tuning), ps = min(zip(tunings, process_stds),
                                      key=lambda pair: (pair[0][1].falls[pair[0][1].best] > 0, pair[0][1].best_cost))
            retuned[kind] = {"R": tuning.best_R, "process_std": ps,
                             "tuning_costs": {str(p): t.best_cost for p, (_, t) in zip(process_stds, tunings)},
                             "tuning_falls": {str(p): int(t.falls[t.best]) for p, (_, t) in zip(process_stds, tunings)}}
            noise = "" if ps is None else f", process std {ps:g}"
            name = f"LQ re-tuned (R={tuning.best_R:.3g}{noise}) + {kind}"
            same = f"LQ R={tuning.best_R:.3g}"
            rows.append(row(name, score({same: tuned.controller}, eval_seed + 1, measured=False), same,
                            score({name: tuned}, eval_seed + 1, measured=True), name, best_lq))
            print(f"re-tuned with the {kind}: {name} ({time.perf_counter() - t0:.0f} s)", flush=True)

    links = len(plant.angle_indices)
    measured = "[x, theta]" if links == 1 else "[x, " + ", ".join(f"theta{i + 1}" for i in range(links)) + "]"
    lines = [f"## {type(plant).__name__}, Hr = {Hr}: output feedback from {measured} (noise std {MEASUREMENT_STD}), "
             f"{n_eval} references of {seconds:g} s" + (" from rest" if args.plant == "cartpole" else ""), "",
             f"Full state: the noisy state (std {plant.noise_std}). Best full-state LQ R = {sweep.best_R:.3g} "
             f"(receding horizon {horizon} steps, tuned on seed {eval_seed}). Ratio = mean cost with the observer "
             "/ mean cost of the same tracker with the full state; median of the per-reference ratios beside it; "
             "/ best LQ = mean cost with the observer / the best full-state LQ's.", "",
             "| pair | full state | output feedback ± se | ratio | median ratio | / best LQ | falls full | "
             "falls output feedback |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['pair']} | {r['full_state']:.4f} | {r['output_feedback']:.4f} ± {r['stderr']:.4f} | "
              f"{r['ratio']:.2f} | {r['median_ratio']:.2f} | {r['vs_best_lq']:.2f} | {r['falls_full']}/{r['n']} | "
              f"{r['falls_output_feedback']}/{r['n']} |" for r in rows]
    md = "\n".join(lines) + "\n"
    print(md)
    (out / f"output_feedback_{args.plant}.md").write_text(md)
    (out / f"output_feedback_{args.plant}.json").write_text(json.dumps(
        {"args": vars(args), "best_R": float(sweep.best_R), "retuned_R": retuned, "rows": rows,
         "learned_fit_s": fit_s, "seconds": time.perf_counter() - t0}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
