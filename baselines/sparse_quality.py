"""How good a sparse GP is for learning: the cost each dynamics model predicts for a policy known to work.

On the double cart-pole, training pairs come from 8 random-input episodes of 0.75 s and ``--lq-rollouts`` rollouts
of 3 s of the best LQ tracker (R = 1e-2, receding horizon 100 steps), all from ``x0 ~ N(0, 0.03^2 I)``. Every
model is trained on the same pairs, and the expected average stage cost it predicts for that LQ tracker over
5 s (100 steps, the learner's objective and start belief) is printed beside its log marginal likelihood and fit
time. A model that is good enough for policy search predicts close to the true cost, printed first (Monte Carlo
on the true plant, ``--mc`` rollouts).

    python baselines/sparse_quality.py
    python baselines/sparse_quality.py --models exact random:100 optimised:100 --mc 50
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from arguments import nonnegative_int, positive_int

from gptrack_ctrl.cli import paper_problem
from gptrack_ctrl.compilation_cache import enable_compilation_cache
from gptrack_ctrl.dynamics import DynamicsModel, _gp_columns, _state_inputs, training_pairs
from gptrack_ctrl.gp import GPModel
from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.policies import LinearPolicy, QuadraticPolicy
from gptrack_ctrl.propagate import long_term_cost
from gptrack_ctrl.regulator import SelfTuningRegulator, _RandomInputs
from gptrack_ctrl.simulate import simulate

MODELS = ("exact", "random:100", "random:200", "upright:100", "recent:100", "optimised:100")


def model_kind(text: str) -> str:
    """``--models`` entry: ``exact`` or ``NAME:M`` with ``NAME`` one of random, upright, recent, optimised and a
    whole ``M >= 1`` (an argparse type, so a misspelt one stops the script before the data collection)."""
    name, _, M = text.partition(":")
    if text == "exact" or (name in ("random", "upright", "recent", "optimised") and M.isdigit() and int(M) >= 1):
        return text
    raise argparse.ArgumentTypeError(f"must be 'exact' or random|upright|recent|optimised:M with M >= 1, got {text!r}")


def fit_model(kind: str, X: np.ndarray, Y: np.ndarray) -> GPModel:
    """``exact``, or FITC with ``M`` inducing inputs: ``random:M`` (drawn from the data), ``upright:M`` (the
    ``M`` pairs with the smallest link angles), ``recent:M`` (the last ``M``), ``optimised:M`` (drawn, then
    optimised with the hyperparameters)."""
    rng = np.random.default_rng(1)
    if kind == "exact":
        return GPModel.fit(X, Y, restarts=1, rng=rng)
    name, M = kind.split(":")
    M = int(M)
    if name in ("random", "optimised"):
        return GPModel.fit(X, Y, restarts=1, rng=rng, inducing=M, optimize_inducing=name == "optimised")
    if name == "upright":
        return GPModel.fit(X, Y, restarts=1, rng=rng, inducing=X[np.argsort(np.abs(X[:, [1, 3]]).max(1))[:M]])
    if name == "recent":
        return GPModel.fit(X, Y, restarts=1, rng=rng, inducing=X[-M:])
    raise ValueError(f"unknown model {kind!r}: see model_kind")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=model_kind, nargs="+", default=list(MODELS),
                    help=f"dynamics models to compare (default {' '.join(MODELS)})")
    ap.add_argument("--lq-rollouts", type=nonnegative_int, default=6)
    ap.add_argument("--mc", type=positive_int, default=100, help="Monte Carlo rollouts of the true cost")
    args = ap.parse_args(argv)
    enable_compilation_cache()
    plant, reference, Hr = paper_problem("double")
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), Hr, Q=np.outer(c, c), R=1e-2, reference=reference, horizon=100,
                           u_max=plant.u_max)
    policy = QuadraticPolicy.from_linear(LinearPolicy.from_lq(lq))
    stc = SelfTuningRegulator(plant, reference, Hr, progress=False)          # its start belief and training law
    rng = np.random.default_rng(0)
    rollouts = [stc._rollout(_RandomInputs(plant, rng), 15, rng, i) for i in range(8)]
    rollouts += [stc._rollout(lq, 60, rng, 1) for _ in range(args.lq_rollouts)]
    X, Y = training_pairs([t.x for t in rollouts], [t.u for t in rollouts])
    state_inputs = _state_inputs(stc.state_inputs, plant.n)                 # the states the learner's GP sees
    X = X[:, _gp_columns(state_inputs, plant.n, plant.m)]
    mean0, cov0 = stc.initial_belief()
    H = stc.H
    true = [simulate(plant, lq, stc.train_references[0].sample(H + Hr, rng), stc.x0_std * rng.standard_normal(6),
                     rng, cost=stc._score).cost[:H].mean() for _ in range(args.mc)]
    print(f"{len(X)} training pairs; true expected average cost of the LQ tracker over {H} steps: "
          f"{np.mean(true):.3f} ± {np.std(true) / np.sqrt(args.mc):.3f} ({args.mc} rollouts)\n")
    print("| model | predicted cost | log marginal likelihood | fit (s) |\n|---|---|---|---|")
    for kind in args.models:
        t0 = time.perf_counter()
        gp = fit_model(kind, X, Y)
        seconds = time.perf_counter() - t0
        model = DynamicsModel(gp, plant.n, plant.m, state_inputs=state_inputs)
        value = long_term_cost(policy, model, reference, stc.cost, mean0, cov0, H) / H
        print(f"| {kind} | {value:.3f} | {gp.log_marginal_likelihood:.0f} | {seconds:.1f} |", flush=True)


if __name__ == "__main__":
    main()
