"""The learner's policy class searched on the true plant: how far a known model takes a linear sine policy.

The learned tracker is a sine-squashed linear (or quadratic) policy ``u = u_max sin(K x_tr + b)`` on the
augmented state. For each preview horizon ``Hr`` this script searches that class *with the true plant and the
evaluation's own objective*: the average saturating tip cost of ``--n-train`` rollouts of ``--train-seconds``
from rest, with the evaluation's initial-state spread and noise held fixed (common random numbers). The
rollouts are one CasADi graph of the plant's own discrete map, so the gradient is exact; L-BFGS-B starts from
the best-R LQ tracker (``LinearPolicy.from_lq``; with ``--policies saturated``, the clipped linear class
``u = clip(K x_tr + b, -u_max, u_max)``, which holds that tracker itself; with ``nested-saturated``, the
nested saturation ``u = clip(K x_tr + clip(G x_tr[inner], ±c) + b, ±u_max)``, from that law split as the learner
splits it, with ``c = u_max / 2``). In the graph a dropped link is
absorbing at cost 1 (the evaluation scores a fall near 1 per step), so the objective equals the evaluation's on
rollouts without falls.

The policy found is then scored by :func:`gptrack_ctrl.simulate.evaluate` on the Figure 7 evaluation
references, beside the LQ tracker it started from. It is a local search from LQ, not a bound: a fall is a jump
of the objective that its gradient does not see. What it shows is how much better than LQ a policy of the class
can be made with a perfect model on a given number of references, and at what cost in falls on new ones.

``--angle-weight W`` adds ``W max(0, |angle| - margin)^2`` per link and step to the search's objective (not to
the evaluation's): a smooth warning of a near fall that the gradient does see, so that the search can trade
cost for a margin to falling.

    python baselines/policy_ceiling.py                       # Hr 1..7, linear policy
    python baselines/policy_ceiling.py --Hr 1 3 6 --policies linear quadratic
    python baselines/policy_ceiling.py --Hr 1 3 5 --n-train 80 --maxiter 150   # more training references
    python baselines/policy_ceiling.py --Hr 1 6 --policies saturated --n-train-steps 20   # and large steps
    python baselines/policy_ceiling.py --Hr 1 6 --policies nested-saturated --n-train-steps 20
    python baselines/policy_ceiling.py --Hr 1 3 5 --angle-weight 5 --angle-margin 0.6   # fall-aware search
    python baselines/policy_ceiling.py --Hr 1 --n-train 2 --train-seconds 3 --seconds 3 --n-eval 2 --out /tmp/c

It uses the Figure 7 protocol (cart-pole, first-order reference from rest, 20 evaluation references of 30 s
drawn with ``--eval-seed + 1``); the LQ R is tuned as in ``figure7.py`` (references of ``--eval-seed``), and
the search trains on those same tuning references (and, with more than ``--n-eval`` of them, on further ones
drawn the same way), never on the evaluation ones. ``--n-train-steps K`` adds K training rollouts whose first
reference sample is drawn from the stationary law (large initial steps, seed ``--eval-seed + 3``), so that
the search is also scored on the large-steps table's kind of reference. Each finished run is appended to
``OUT/records.jsonl`` and skipped when run again with the same settings; ``OUT/policy_ceiling_<n-train>.md``
(with ``_steps<K>`` and ``_angle<W>at<margin>`` when those are set) tabulates every run with the settings of
the last call.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from arguments import nonnegative_float, nonnegative_int, positive_float, positive_int
from figure7 import HORIZON_SECONDS, load_records
from scipy.optimize import minimize

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.lq import tune_lq_tracker
from gptrack_ctrl.nmpc import _tip_stage
from gptrack_ctrl.plants.base import Plant
from gptrack_ctrl.policies import (
    LinearPolicy,
    NestedSaturatedPolicy,
    Policy,
    QuadraticPolicy,
    SaturatedLinearPolicy,
    n_pairs,
    pairwise_indices,
)
from gptrack_ctrl.reference import LinearReference
from gptrack_ctrl.regulator import LearnedTracker, nested_inner
from gptrack_ctrl.simulate import evaluate


def draw_rollouts(plant: Plant, reference: LinearReference, n: int, T: int, Hr: int, rng: np.random.Generator,
                  x0_std: float = 0.1, Hr_max: int | None = None) -> list[dict[str, np.ndarray]]:
    """The references, initial states and noise that :func:`~gptrack_ctrl.simulate.evaluate` draws from ``rng``.

    Parameters
    ----------
    plant : Plant
    reference : LinearReference
    n, T, Hr : int
        Number of rollouts, steps per rollout and preview length.
    rng : numpy.random.Generator
        The generator ``evaluate`` would be given.
    x0_std : float
        Initial states ``x0 ~ N(0, x0_std^2 I)``.
    Hr_max : int, optional
        References are sampled for this preview (at least ``Hr``) and then cut, as ``evaluate`` samples them for
        the longest preview of the controllers it is given.

    Returns
    -------
    list of dict
        ``{"r": [T + Hr - 1, p], "x0": [n], "v": [T, n], "w": [T, n]}`` per rollout, with ``v`` the measurement
        noise and ``w`` the process noise in units of their std, drawn in the order :func:`simulate` draws them.
    """
    Hr_max = Hr if Hr_max is None else max(Hr, Hr_max)
    out = []
    for _ in range(n):
        ref_seed, seed = (int(s) for s in rng.integers(2**63 - 1, size=2))
        r = reference.sample(T + Hr_max - 1, np.random.default_rng(ref_seed))[: T + Hr - 1]
        x0 = x0_std * rng.standard_normal(plant.n)
        g = np.random.default_rng(seed)
        v, w = np.empty((T, plant.n)), np.empty((T, plant.n))
        for k in range(T):
            v[k], w[k] = g.standard_normal(plant.n), g.standard_normal(plant.n)
        out.append({"r": r, "x0": x0, "v": v, "w": w})
    return out


def policy_v(kind: str, theta: ca.MX, x_tr: ca.MX, q: int, inner: np.ndarray | None = None) -> ca.MX:
    """Pre-squash signal ``v`` of a one-input policy, symbolic in its flat parameters.

    Parameters
    ----------
    kind : {"linear", "quadratic", "saturated", "nested-saturated"}
    theta : casadi.MX
        Flat parameters in the policies' own order (:attr:`LinearPolicy.params`, :attr:`QuadraticPolicy.params`,
        :attr:`SaturatedLinearPolicy.params`, :attr:`NestedSaturatedPolicy.params`).
    x_tr : casadi.MX [q]
        Augmented state the policy sees.
    q : int
    inner : ndarray of int, optional
        The entries of ``x_tr`` the nested policy's ``G`` acts on (needed for that kind).

    Returns
    -------
    casadi.MX
        ``K x_tr (+ L z_tr) + b``, or ``K x_tr + clip(G x_tr[inner], ±c) + b`` for the nested policy.
    """
    K, rest = theta[:q], theta[q:]
    v = ca.dot(K, x_tr)
    if kind == "nested-saturated":
        k = len(inner)
        G, b, log_c = rest[:k], rest[k], rest[k + 1]
        c = ca.exp(log_c)
        w = ca.dot(G, ca.vertcat(*[x_tr[int(i)] for i in inner]))
        return v + ca.fmin(ca.fmax(w, -c), c) + b
    if kind == "quadratic":
        rows, cols = pairwise_indices(q)
        z = ca.vertcat(*[x_tr[int(i)] * x_tr[int(j)] for i, j in zip(rows, cols)])
        v = v + ca.dot(rest[: n_pairs(q)], z)
        rest = rest[n_pairs(q):]
    return v + rest[0]


def rollout_objective(plant: Plant, S: np.ndarray, kind: str, Hr: int, rollouts: list[dict[str, np.ndarray]],
                      angle_margin: float | None = None, angle_weight: float = 0.0) -> tuple[ca.Function, int]:
    """The search's objective over fixed rollouts, as one CasADi function with its exact gradient.

    Parameters
    ----------
    plant : Plant
        A one-input plant; its own discrete map ``plant.F`` and process noise ``plant.noise_std``.
    S : ndarray [n, p]
        The reference map; the stage cost is the evaluation's (the NMPC's symbolic tip cost of ``[x; r_k]``).
    kind : {"linear", "quadratic", "saturated", "nested-saturated"}
        The sine policies ``u = u_max sin(v)``, or the clipped ones ``u = clip(v, -u_max, u_max)``.
    Hr : int
    rollouts : list of dict
        From :func:`draw_rollouts`; the policy sees ``x + noise_std v`` and the preview, the plant adds
        ``noise_std w``.
    angle_margin : float, optional
        With ``angle_weight > 0``, each step also costs ``angle_weight * max(0, |angle| - angle_margin)^2`` per
        link angle: a smooth warning of a near fall, which the saturating cost alone hardly sees (a fallen step
        costs the penalty at ``pi/2``).
    angle_weight : float

    Returns
    -------
    f : casadi.Function
        ``theta -> (mean average stage cost (plus penalty), gradient)``.
    n_theta : int
        Number of policy parameters.
    """
    if plant.m != 1:
        raise ValueError(f"the search is written for one input, the plant has m = {plant.m}")
    n, p = plant.n, rollouts[0]["r"].shape[1]
    q = n + p * Hr
    inner = nested_inner(plant, q)
    n_theta = q + 1 + {"quadratic": n_pairs(q), "nested-saturated": len(inner) + 1}.get(kind, 0)
    sigma = plant.noise_std
    u_max = float(np.asarray(plant.u_max).ravel()[0])
    x, prev, v, w, theta = (ca.MX.sym(s, d) for s, d in (("x", n), ("prev", p * Hr), ("v", n), ("w", n),
                                                          ("theta", n_theta)))
    pre = policy_v(kind, theta, ca.vertcat(x + sigma * v, prev), q, inner)
    u = u_max * ca.sin(pre) if kind in ("linear", "quadratic") else ca.fmin(ca.fmax(pre, -u_max), u_max)
    c = _tip_stage(plant, np.asarray(S, dtype=float))(x, prev[:p])
    # A dropped link is absorbing, at cost 1: the evaluation counts the rollout as a fall whatever follows, and
    # the gradient through a spinning pole (chaotic over tens of steps) would only mislead the search.
    tilt = ca.fabs(x[list(plant.angle_indices)])
    fallen = ca.mmax(tilt) > np.pi / 2
    fallen_c = 1.0
    if angle_weight > 0:
        if angle_margin is None or not 0 < angle_margin < np.pi / 2:
            raise ValueError(f"angle_margin must lie in (0, pi/2), got {angle_margin}")
        c = c + angle_weight * ca.sumsqr(ca.fmax(tilt - angle_margin, 0))
        fallen_c = 1.0 + angle_weight * len(plant.angle_indices) * (np.pi / 2 - angle_margin) ** 2
    step = ca.Function("step", [x, prev, v, w, theta],
                       [ca.if_else(fallen, x, plant.F(x, u) + sigma * w), ca.if_else(fallen, fallen_c, c)])
    T = rollouts[0]["v"].shape[0]
    roll = step.mapaccum("roll", T)
    th = ca.MX.sym("theta", n_theta)
    total = 0
    for ro in rollouts:
        prev_k = np.stack([ro["r"][k:k + Hr].ravel() for k in range(T)], axis=1)
        _, C = roll(ca.DM(ro["x0"]), ca.DM(prev_k), ca.DM(ro["v"].T), ca.DM(ro["w"].T), ca.repmat(th, 1, T))
        total = total + ca.sum2(C)
    J = total / (len(rollouts) * T)
    return ca.Function("J", [th], [J, ca.gradient(J, th)]), n_theta


def as_policy(kind: str, theta: np.ndarray, q: int, u_max: float, inner: np.ndarray | None = None) -> Policy:
    """The package's policy object with flat parameters ``theta`` (``inner``: the nested policy's, see
    :func:`policy_v`)."""
    if kind == "linear":
        return LinearPolicy(theta[None, :q], theta[q:], u_max)
    if kind == "saturated":
        return SaturatedLinearPolicy(theta[None, :q], theta[q:], u_max)
    if kind == "nested-saturated":
        k = len(inner)
        return NestedSaturatedPolicy(theta[None, :q], theta[None, q:q + k], theta[q + k:q + k + 1],
                                     theta[q + k + 1:], u_max, inner=inner)
    return QuadraticPolicy(theta[None, :q], theta[None, q:q + n_pairs(q)], theta[q + n_pairs(q):], u_max)


def ceiling_task(Hr: int, kind: str, args: argparse.Namespace) -> dict[str, Any]:
    """Tune LQ, search the policy class on the true plant from it, evaluate both; the run's record."""
    t0 = time.perf_counter()
    plant, reference, _ = paper_problem("cartpole")
    T_eval = round(args.seconds / plant.dt)
    T_train = round(args.train_seconds / plant.dt)
    lq, sweep = tune_lq_tracker(plant, reference, Hr, horizon=round(HORIZON_SECONDS / plant.dt),
                                n_trajectories=args.n_eval, T=T_eval, rng=np.random.default_rng(args.eval_seed),
                                pad_Hr=args.Hr_max)
    start = LinearPolicy.from_lq(lq)
    q, u_max = start.q, float(np.asarray(plant.u_max).ravel()[0])
    inner = nested_inner(plant, q)
    theta0 = {"linear": start.params, "quadratic": QuadraticPolicy.from_linear(start).params,
              "saturated": SaturatedLinearPolicy.from_lq(lq).params,
              "nested-saturated": NestedSaturatedPolicy.from_linear(  # split as the learner splits it
                  SaturatedLinearPolicy.from_lq(lq), inner, args.nested_c).params,
              }[kind]
    rollouts = draw_rollouts(plant, reference, args.n_train, T_train, Hr, np.random.default_rng(args.eval_seed),
                             Hr_max=args.Hr_max)
    if args.n_train_steps:  # large initial steps too, from a seed the evaluations do not use
        rollouts += draw_rollouts(plant, reference.stationary(), args.n_train_steps, T_train, Hr,
                                  np.random.default_rng(args.eval_seed + 3), Hr_max=args.Hr_max)
    f, _ = rollout_objective(plant, reference.S, kind, Hr, rollouts, args.angle_margin, args.angle_weight)
    calls = []

    def fun(theta: np.ndarray) -> tuple[float, np.ndarray]:
        J, g = f(theta)
        calls.append(float(J))
        return float(J), np.asarray(g).ravel()

    J0 = fun(theta0)[0]
    res = minimize(fun, theta0, jac=True, method="L-BFGS-B", options={"maxiter": args.maxiter})
    best = LearnedTracker(as_policy(kind, res.x, q, u_max, inner), n=plant.n, p=reference.p, Hr=Hr, dt=plant.dt)
    table = evaluate({"LQ H=20": lq, "ceiling": best}, plant, reference, args.n_eval, T_eval,
                     np.random.default_rng(args.eval_seed + 1))
    steps = evaluate({"LQ H=20": lq, "ceiling": best}, plant, reference.stationary(), args.n_eval, T_eval,
                     np.random.default_rng(args.eval_seed + 2))
    record = {"Hr": Hr, "policy": kind, **settings(args), "R": float(sweep.best_R),
              "train_cost_lq": J0, "train_cost": float(res.fun),
              "iterations": int(res.nit), "evaluations": len(calls), "message": str(res.message),
              "theta": res.x.tolist(), "theta_lq": theta0.tolist(),
              "lq_mean": table["LQ H=20"], "ceiling_mean": table["ceiling"],
              "lq_falls": int(table.falls[0]), "ceiling_falls": int(table.falls[1]),
              "lq_costs": table.costs[0].tolist(), "ceiling_costs": table.costs[1].tolist(),
              "lq_fell": table.fell[0].tolist(), "ceiling_fell": table.fell[1].tolist(),
              "stationary_lq_mean": steps["LQ H=20"], "stationary_ceiling_mean": steps["ceiling"],
              "stationary_lq_falls": int(steps.falls[0]), "stationary_ceiling_falls": int(steps.falls[1]),
              "task_s": time.perf_counter() - t0}
    return record


def settings(args: argparse.Namespace) -> dict[str, Any]:
    """The settings that make a run: a record with other settings is not reused."""
    return {"n_train": args.n_train, "n_train_steps": args.n_train_steps, "train_seconds": args.train_seconds,
            "maxiter": args.maxiter, "n_eval": args.n_eval, "seconds": args.seconds, "eval_seed": args.eval_seed,
            "Hr_max": args.Hr_max, "angle_weight": args.angle_weight,
            "angle_margin": args.angle_margin if args.angle_weight else None, "nested_c": args.nested_c}


# Settings added after the first runs, with the value those runs had.
_EARLIER = {"angle_weight": 0.0, "angle_margin": None, "n_train_steps": 0, "nested_c": None}


def same_settings(record: dict[str, Any], mine: dict[str, Any]) -> bool:
    """Whether a record was made with the settings ``mine``."""
    return all(record.get(k, _EARLIER.get(k)) == v for k, v in mine.items())


def table_name(args: argparse.Namespace) -> str:
    """File name of the table of the runs made with these settings."""
    penalty = f"_angle{args.angle_weight:g}at{args.angle_margin:g}" if args.angle_weight else ""
    steps = f"_steps{args.n_train_steps}" if args.n_train_steps else ""
    inner = f"_c{args.nested_c:g}" if args.nested_c else ""
    return f"policy_ceiling_{args.n_train}{steps}{penalty}{inner}.md"


def summarise(records: list[dict[str, Any]], figure7: dict[tuple[int, str], list[float]]) -> str:
    """Markdown table: LQ, the searched policy, their ratio, and (when given) the learned fits' median ratio."""
    rows = ["| Hr | policy | LQ R | LQ H=20 (falls) | searched (falls) | searched/LQ | searched/LQ, runs where "
            "neither fell | learned median/LQ (Fig. 7) | large steps: LQ falls, searched falls | training rollouts | "
            "search stopped by |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(records, key=lambda r: (r["policy"], r["Hr"])):
        lq, ce = np.asarray(r["lq_costs"]), np.asarray(r["ceiling_costs"])
        ok = ~(np.asarray(r["lq_fell"]) | np.asarray(r["ceiling_fell"]))  # rollouts in which neither fell
        learned = figure7.get((r["Hr"], r["policy"]))
        rows.append(f"| {r['Hr']} | {r['policy']} | {r['R']:.3g} | {r['lq_mean']:.4f} ({r['lq_falls']}) | "
                    f"{r['ceiling_mean']:.4f} ({r['ceiling_falls']}) | {r['ceiling_mean'] / r['lq_mean']:.3f} | "
                    f"{ce[ok].mean() / lq[ok].mean():.3f} | "
                    f"{'-' if learned is None else f'{np.median(learned):.3f}'} | "
                    f"{r['stationary_lq_falls']}, {r['stationary_ceiling_falls']} | {r['n_train']}"
                    f"{' + ' + str(r['n_train_steps']) + ' steps' if r.get('n_train_steps') else ''} | "
                    f"{'iteration limit' if r['iterations'] >= r['maxiter'] else 'convergence'} |")
    return "\n".join(rows)


def figure7_ratios(path: Path) -> dict[tuple[int, str], list[float]]:
    """Learned/LQ H=20 ratios per (Hr, policy) from a ``figure7.py`` run (its output folder or its
    ``records.jsonl``), if there is one."""
    recs = load_records(path / "records.jsonl" if path.is_dir() else path)
    lq = {r["Hr"]: r["mean"] for r in recs if r.get("kind") == "lq" and r.get("controller") == "LQ H=20"}
    out: dict[tuple[int, str], list[float]] = {}
    for r in recs:
        if r.get("kind") == "learned" and not r.get("options") and r["Hr"] in lq:
            out.setdefault((r["Hr"], r["controller"]), []).append(r["mean"] / lq[r["Hr"]])
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the searches asked for (skipping finished ones) and write the table of every run like them."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--Hr", type=positive_int, nargs="+", default=list(range(1, 8)), help="preview horizons (1..7)")
    ap.add_argument("--policies", nargs="+", default=["linear"],
                    choices=["linear", "quadratic", "saturated", "nested-saturated"],
                    help="policy classes searched (linear; saturated: clipped at u_max, starts at the LQ law itself; "
                         "nested-saturated: that law split into a nested saturation)")
    ap.add_argument("--n-train", type=positive_int, default=20, help="training rollouts (20: the LQ tuning references)")
    ap.add_argument("--n-train-steps", type=nonnegative_int, default=0,
                    help="further training rollouts with large initial steps (r_0 from the stationary law; 0)")
    ap.add_argument("--train-seconds", type=positive_float, default=30.0, help="length of each training rollout (30 s)")
    ap.add_argument("--n-eval", type=positive_int, default=20, help="evaluation references (20)")
    ap.add_argument("--seconds", type=positive_float, default=30.0, help="length of each evaluation reference (30 s)")
    ap.add_argument("--eval-seed", type=nonnegative_int, default=12345,
                    help="seed of the LQ tuning and evaluation (12345)")
    ap.add_argument("--Hr-max", type=positive_int, default=7,
                    help="references padded to this preview, as in figure7.py")
    ap.add_argument("--maxiter", type=positive_int, default=200, help="L-BFGS-B iterations (200)")
    ap.add_argument("--angle-weight", type=nonnegative_float, default=0.0,
                    help="weight of the near-fall penalty max(0, |angle| - margin)^2 in the search (0: none)")
    ap.add_argument("--angle-margin", type=nonnegative_float, default=0.6,
                    help="angle (rad) where the penalty starts (0.6)")
    ap.add_argument("--nested-c", type=positive_float, default=None,
                    help="inner bound c of the nested policy's start (default u_max / 2)")
    ap.add_argument("--figure7", default="results/figure7",
                    help="a figure7.py output folder (or its records.jsonl) whose learned ratios are shown beside "
                         "the ceiling (results/figure7)")
    ap.add_argument("--out", default="results/policy_ceiling", help="output folder (results/policy_ceiling)")
    args = ap.parse_args(argv)
    if args.angle_weight < 0 or (args.angle_weight > 0 and not 0 < args.angle_margin < np.pi / 2):
        ap.error("need --angle-weight >= 0 and --angle-margin in (0, pi/2)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records_path = out / "records.jsonl"
    records = load_records(records_path)
    mine = settings(args)
    same = [r for r in records if same_settings(r, mine)]
    done = {(r["Hr"], r["policy"]) for r in same}
    for kind in args.policies:
        for Hr in args.Hr:
            if (Hr, kind) in done:
                continue
            rec = ceiling_task(Hr, kind, args)
            print(f"Hr = {Hr} {kind}: LQ {rec['lq_mean']:.4f} ({rec['lq_falls']} falls), searched "
                  f"{rec['ceiling_mean']:.4f} ({rec['ceiling_falls']} falls), ratio "
                  f"{rec['ceiling_mean'] / rec['lq_mean']:.3f}; train {rec['train_cost_lq']:.4f} -> "
                  f"{rec['train_cost']:.4f} in {rec['iterations']} iterations, {rec['task_s']:.0f} s", flush=True)
            same.append(rec)
            with records_path.open("a") as fh:
                fh.write(json.dumps(rec) + "\n")
    table = summarise(same, figure7_ratios(Path(args.figure7)))
    (out / table_name(args)).write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
