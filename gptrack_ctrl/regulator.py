r"""The GP self-tuning regulator (Hall, Rasmussen & Maciejowski 2011) and the controller it produces.

Learning loop: random-input interaction -> fit the GP dynamics model -> optimise the policy on the
analytic expected H-step cost (warm-started from the last policy) -> run it on the true plant against a
freshly sampled reference -> add the data -> repeat.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from . import _io
from ._checks import (
    as_nonnegative,
    as_rng,
    as_vector,
    is_sample_period,
    nonnegative_float,
    positive_int,
    positive_std,
    state_indices,
)
from .costs import TipTrackingCost, tracking_cost
from .dynamics import DynamicsModel
from .governor import ReferenceGovernor
from .gp import GPOptimizationWarning
from .lq import LQTracker, augmented_model, design_lq_tracker
from .optimize import OptimizationResult, PolicyOptimizationWarning, ensemble_costs, optimize_from_starts, stop_rule
from .plants import CartPole, DoubleCartPole, Plant
from .policies import (
    POLICY_TYPES,
    LinearPolicy,
    NestedQuadraticPolicy,
    NestedSaturatedPolicy,
    Policy,
    QuadraticPolicy,
    SaturatedLinearPolicy,
    SaturatedQuadraticPolicy,
    policy_from_dict,
)
from .propagate import long_term_cost
from .reference import LinearReference, augmented_state
from .simulate import Trajectory, default_cost, simulate

#: the learner's policy structures: the paper's two sine-squashed ones and their clipped forms
POLICIES = tuple(cls.kind for cls in POLICY_TYPES)
#: the quadratic kinds, built from a linear policy of their family
_QUADRATIC = {cls.kind: cls for cls in (QuadraticPolicy, SaturatedQuadraticPolicy)}
#: the kinds whose input is clipped at the bound (one input), built from a clipped linear policy
_CLIPPED = (SaturatedLinearPolicy.kind, SaturatedQuadraticPolicy.kind, NestedSaturatedPolicy.kind,
            NestedQuadraticPolicy.kind)
#: the nested kinds, split from a clipped linear policy at the learner's inner entries
_NESTED = {cls.kind: cls for cls in (NestedSaturatedPolicy, NestedQuadraticPolicy)}

#: per plant: the paper's prediction horizon (s), the policy (on the cart-pole a nested saturation of the
#: paper's linear policy: the sine image of even the best LQ gain drops the pole, the clipped LQ law does not,
#: and bounding the cart's part of the clipped law keeps some input for the pole after fast reference moves),
#: the states the GP sees (a cart's dynamics do not depend on where on the track it is, so its position is left
#: out), the spread of the start state about upright (on the double cart-pole 0.1 on every state starts the
#: belief where even the LQ tracker drops the links, and the expected cost of every policy saturates), and
#: settings that hold for one policy only ("per_policy": the nested cart-pole learners, linear and quadratic,
#: train over a 4.5 s horizon on two reference speeds at once, the class's and 1.5 times faster, with which
#: neither dropped the pole after a fast reference move where one speed, 1.25 times the class's, did, and their
#: searches end once they stall or, from the model-LQ start, once they are still above the current policy's cost
#: after 40 evaluations, which cuts the fit time to about 0.6 and moved no Figure 7 mean cost by more than 0.0004;
#: the clipped double cart-pole learners design the LQ law on the GP model instead of searching, over 60 s of
#: interaction on the exact GP: the search's policies dropped the links where LQ designs on the same models
#: held them, and with these settings three seeds gave 1.09-1.15 times the plant's best LQ tracker's cost,
#: with its one fall, where the search gave 1.9-3.8 times with 5-13 falls; their tracker sits behind a
#: reference governor that keeps the model's predicted link angles within 0.06 rad, the bound of the lowest
#: cost on references other than the evaluation's, which holds the fast starts that saturate the LQ law:
#: 0.78-0.84 times with no falls)
PAPER_SETTINGS: dict[type, dict[str, Any]] = {
    CartPole: {"horizon": 3.0, "policy": "nested-saturated", "state_inputs": (1, 2, 3), "x0_std": 0.1,
               "model_lq_R": (1e-3, 3e-3, 1e-2),
               "per_policy": dict.fromkeys(_NESTED, {"horizon": 4.5, "train_noise": (1.0, 1.5), "opt_stall": (30, 1e-4),
                                                     "opt_give_up": 40})},
    DoubleCartPole: {"horizon": 5.0, "policy": "saturated-quadratic", "state_inputs": (1, 2, 3, 4, 5), "x0_std": 0.03,
                     "per_policy": dict.fromkeys((SaturatedLinearPolicy.kind, SaturatedQuadraticPolicy.kind), {
                         "iterations": 18, "policy_search": False, "choose_by": "noisy-state",
                         "model_lq_R": (1e-3, 1.78e-3, 3.16e-3, 5.62e-3, 1e-2, 1.78e-2, 3.16e-2, 5.62e-2, 1e-1),
                         "gp_warm_start": True, "gp_restarts": 0, "sparse_above": None, "governor_angle": 0.06})},
}
#: the defaults on any other plant, and where a plant's settings leave one out
_GENERIC_SETTINGS: dict[str, Any] = {
    "horizon": 3.0, "policy": "linear", "x0_std": 0.1, "train_noise": 1.0, "state_inputs": None, "model_lq_R": (),
    "choose_by": "objective", "policy_search": True, "gp_restarts": 1, "gp_warm_start": False, "sparse_above": 600,
    "iterations": 8, "governor_angle": None, "opt_stall": None, "opt_give_up": None}


def _settings(plant: Plant, policy: str | None) -> tuple[str, dict[str, Any]]:
    """The policy kind and the learner's defaults for ``plant``: generic, then the plant's, then its policy's."""
    own = PAPER_SETTINGS.get(type(plant), {})
    policy = own.get("policy", _GENERIC_SETTINGS["policy"]) if policy is None else policy
    return policy, {**_GENERIC_SETTINGS, **own, **own.get("per_policy", {}).get(policy, {})}


class LearnedTracker:
    """A learned policy on the augmented state, used like :class:`~gptrack_ctrl.lq.LQTracker`.

    Parameters
    ----------
    policy : Policy
        Any of the policies of :mod:`gptrack_ctrl.policies`, on ``x_tr = [x; r_k; ...; r_{k+Hr-1}]``.
    n, p, Hr : int
        State, reference and preview dimensions (``policy.q == n + p*Hr``).
    dt : float
        Sample period in s of the plant it was learned on; :func:`~gptrack_ctrl.simulate.simulate` refuses a
        plant with another one.
    """

    def __init__(self, policy: Policy, *, n: int, p: int, Hr: int, dt: float) -> None:
        self.n, self.p, self.Hr = positive_int("n", n), positive_int("p", p), positive_int("Hr", Hr)
        if policy.q != n + p * Hr:
            raise ValueError(f"policy acts on q = {policy.q} variables, expected n + p*Hr = {n + p * Hr}")
        if not (is_sample_period(dt) and np.isfinite(dt)):
            raise ValueError(f"dt must be a positive sample period in s, got {dt!r}")
        self.dt = float(dt)
        self.policy = policy
        self.m = policy.m
        self.u_max = np.asarray(policy.u_max, dtype=float)

    def action(self, x_tr: object) -> np.ndarray:
        """Input ``u`` [m] for the augmented state ``x_tr`` [n + p*Hr]."""
        return np.asarray(self.policy(as_vector("x_tr", x_tr, self.n + self.p * self.Hr)), dtype=float)

    def __call__(self, x: object, preview: object) -> np.ndarray:
        """Input ``u`` [m] for state ``x`` [n] and preview [Hr, p] (current sample first, or flat [Hr*p])."""
        return self.action(augmented_state(x, preview, self.n, self.p, self.Hr))

    def reset(self) -> None:
        """Nothing to forget: the policy is static. Here so that every controller of the package can be reset."""

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz`` appended if missing): arrays + JSON metadata, no pickle."""
        return _io.save(path, *self._saved())

    def _saved(self) -> tuple[str, dict[str, np.ndarray], dict[str, Any]]:
        arrays = {name: arr for name, arr in self.policy.to_dict().items() if name != "kind"}
        meta = {"policy": self.policy.kind, "n": self.n, "p": self.p, "Hr": self.Hr, "dt": self.dt}
        return "LearnedTracker", arrays, meta

    @classmethod
    def load(cls, path: str | Path) -> LearnedTracker:
        """Read a tracker written by :meth:`save` (``path`` with or without ``.npz``)."""
        return _io.load_as(cls, path, "LearnedTracker")

    @classmethod
    def _from_saved(cls, path: Path, data: dict[str, np.ndarray], meta: dict[str, Any]) -> LearnedTracker:
        _io.require(path, data, meta, (), ("policy", "n", "p", "Hr", "dt"))
        try:
            policy = policy_from_dict({**data, "kind": meta["policy"]})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: the saved policy cannot be rebuilt ({exc})") from exc
        return cls(policy, n=meta["n"], p=meta["p"], Hr=meta["Hr"], dt=meta["dt"])

    def __repr__(self) -> str:
        return f"LearnedTracker({type(self.policy).__name__}, n={self.n}, p={self.p}, Hr={self.Hr}, dt={self.dt})"


@dataclass
class IterationRecord:
    """One entry of :attr:`SelfTuningRegulator.history`.

    Attributes
    ----------
    iteration : int
        0 for the random-input interaction, then 1, 2, ...
    n_data : int
        Training pairs available to the GP fitted in this iteration.
    predicted_cost : float
        Expected average stage cost of the optimised policy under the model (``V / H``; the robust cost with
        ``robust_pairs``); NaN at iteration 0.
    realised_cost : float
        Average stage cost of the rollout on the true plant, scored like :func:`~gptrack_ctrl.simulate.evaluate`
        (:func:`~gptrack_ctrl.simulate.default_cost`).
    gp_seconds, policy_seconds : float
        Wall time of the GP training and of the iteration's policy searches (those from several starts run side
        by side count once).
    fallback : bool
        The GP fit or the policy search failed and the previous policy was kept.
    chosen : str
        Where the iteration's policy came from: ``"search"``, or with ``choose_by="noisy-state"`` possibly
        ``"model-LQ R=..."`` (always that with ``policy_search=False``); empty at iteration 0 and where every
        search or design failed.
    """

    iteration: int
    n_data: int
    predicted_cost: float
    realised_cost: float
    gp_seconds: float
    policy_seconds: float
    fallback: bool = False
    chosen: str = "search"


class SelfTuningRegulator:
    """GP self-tuning regulator: learns a reference tracker from a few seconds of interaction.

    Constructed with only ``(plant, reference, Hr)`` and fitted with only ``rng`` it follows the paper's
    protocol for that plant: 6 s of uniform random inputs in ``±u_max``, then per iteration a GP fit, a policy
    search on the expected cost over ``horizon`` seconds, and a 3 s rollout on the true plant; 8 iterations give
    the paper's 30 s budget on the cart-pole (3 s horizon). On the double cart-pole (5 s horizon) the default
    learner is a self-tuning regulator in the classical sense: per iteration it fits the GP and designs the LQ
    tracker on the GP mean's linearisation for a grid of input weights, keeps the one with the lowest expected
    cost when the policy sees the state through the model's noise (``policy_search=False``,
    ``choose_by="noisy-state"``), and rolls it out; 18 iterations use the 60 s that the protocol allows there.

    Six choices make the learning reliable, each measured on the cart-pole (see the README):

    - on the cart-pole the policy is the paper's linear one clipped at ``±u_max``
      (:class:`~gptrack_ctrl.policies.SaturatedLinearPolicy`), the form of the LQ tracker, in place of its
      sine squashing: ``u_max sin(v)`` gives less input than ``v`` wherever ``v`` is not small, and the sine
      image of the best LQ gain drops the pole on about half of the references that the clipped LQ law holds;
    - by default there it is nested (``"nested-saturated"``): the cart's part of the law is clipped inside the
      outer clip, so that after a fast reference move it cannot take the whole input from the pole, and it is
      trained over 4.5 s on two reference speeds at once, the class's and 1.5 times faster
      (``train_noise=(1.0, 1.5)``);
    - the random inputs come as ``initial_episodes`` short episodes, each from near upright, so the first model
      knows the regime it must control (one 6 s run of random inputs spins the pole and leaves the cart tens of
      metres away);
    - the policy search starts from, and the rollouts track references drawn from, the reference's stationary
      law (``train_start="stationary"``): the training distribution then covers large tracking errors as well
      as small ones, and the policy found is one that keeps the pole up in long tracking runs;
    - the GP does not see the cart position (``state_inputs``): a cart's dynamics do not depend on where it is
      on the track;
    - on the cart-pole every policy search also starts from a clipped LQ tracker designed on the GP model's
      own linearisation (``model_lq_R``), and the lower result wins: a safety net for a search that starts
      where the expected cost is flat and saturated.

    Parameters
    ----------
    plant : Plant
        The true plant (only its ``step``, ``dt``, ``u_max``, ``tracking_output`` are used for learning).
    reference : LinearReference
        The reference class to track (its filter; its own initial law is what ``train_start="rest"`` uses).
    Hr : int
        Preview samples.
    policy : str, optional
        Policy structure, one of :data:`POLICIES` (``"linear"``, ``"quadratic"``, ``"saturated"``,
        ``"saturated-quadratic"``, ``"nested-saturated"``, ``"nested-quadratic"``); by default the plant's
        (``PAPER_SETTINGS``): the clipped quadratic policy on the double cart-pole (the paper's is the sine
        quadratic), which holds the LQ law that the learner designs there on its GP model, the nested saturated
        one on the cart-pole (the paper's is the sine linear).
        ``"linear"``/``"quadratic"``: the paper's sine-squashed policies. ``"saturated"``:
        ``u = clip(K x_tr + b, -u_max, u_max)`` (:class:`~gptrack_ctrl.policies.SaturatedLinearPolicy`), the
        form of the LQ tracker;
        ``"saturated-quadratic"``: the clipped quadratic policy. ``"nested-saturated"``:
        ``u = clip(K x_tr + clip(G x_tr[inner], ±c) + b, ±u_max)``
        (:class:`~gptrack_ctrl.policies.NestedSaturatedPolicy`), the inner clip on :attr:`nested_inner` (on a
        cart: its position and velocity, and the preview), ``c`` learned from ``nested_c``.
        ``"nested-quadratic"``: the same with the pairwise products ``L z_tr`` outside the inner clip
        (:class:`~gptrack_ctrl.policies.NestedQuadraticPolicy`), started from ``L = 0``. The clipped ones take
        one input.
    horizon : float, optional
        Prediction horizon in seconds (``round(horizon / dt)`` steps); by default the paper's (3 s on the
        cart-pole, 5 s on the double cart-pole), except for the nested policies on the cart-pole: 4.5 s, where
        the linear one was better than with 3 s at every preview length measured.
    cost : {"tip", "quadratic-form"} or cost object, optional
        Learning cost on the augmented state. ``"tip"`` (default): the saturating cost of the exact Euclidean
        tip-to-reference distance (:class:`~gptrack_ctrl.costs.TipTrackingCost`), the quantity the
        evaluation scores. ``"quadratic-form"``: the paper's ``1 - exp(-x_tr^T Q_tr x_tr / (2 sigma_c^2))``
        with ``Q = c^T c``, which a fallen pole can satisfy (see the README). Or any
        :class:`~gptrack_ctrl.costs.StageCost` that is a JAX pytree.
    sigma_c : float
        Width of the named costs (m).
    initial_seconds : float
        Total length of the random-input interaction.
    initial_episodes : int
        Number of episodes it is split into, each starting from ``x ~ N(0, x0_std^2 I)``.
    rollout_seconds : float
        Length of each learning rollout.
    warm_start : {None, "lq"}
        ``"lq"`` starts the policy search from an LQ tracker designed on the
        plant's linearisation (uses the plant model); ``None`` from a small random policy.
    x0_std : float, optional
        Std of the initial state (about upright), for the rollouts and the initial belief; 0.1 by default, 0.03
        on the double cart-pole.
    train_start : {"stationary", "rest", "mixture"} or sequence of them
        Law of the training references and of the preview in the start belief: the stationary law (default),
        the reference's own initial law, or an equal mixture of the two (rollouts alternate, and the expected
        cost is averaged over both start beliefs). One law applies to every ``train_noise`` factor; a sequence
        gives one law per factor (``["rest", "stationary"]`` with ``train_noise=(1.0, 1.5)``: the class's
        references from rest, the faster ones from the stationary law). References without a stationary law
        use their own.
    train_spread : float
        Scale of the standard deviation of the stationary law used for training, ``r_0 ~ N(0, s^2 Sigma)``.
    train_noise : float or sequence of float, optional
        Scale of the reference filter's noise input in training: the rollouts track, and the belief
        propagation predicts, references with ``B_f`` scaled by this factor (faster reference moves than the
        reference class's for values above 1). ``Sigma`` of ``train_spread`` stays the class's own, so a
        stationary-start training reference also widens over the rollout, towards ``train_noise^2 Sigma``.
        A sequence of factors is an equal mixture of reference speeds: one training law per factor (and per
        ``train_start`` law), the rollouts cycle through them, and the expected cost is the mean over the
        start beliefs, each propagated with its own filter noise.
        No effect on a noise-free filter (``B_f = 0``, the sinusoid). By default the plant's for the policy
        (``PAPER_SETTINGS``): on the cart-pole ``(1.0, 1.5)`` for the nested policies, the class's references
        and 1.5 times faster ones, with which they dropped no pole after fast reference moves where a single
        factor did; 1 (the class's filter) otherwise.
    state_inputs : "auto", None or sequence of int
        States the GP sees: ``"auto"`` leaves out a cart's position (all states for other plants), ``None``
        all states.
    model_lq_R : sequence of float, optional
        Input weights of extra policy-search starts: LQ trackers designed on the GP model's own linearisation
        (:meth:`model_lq_policies`); the best by expected cost is searched from beside the current policy, and
        the lower of the two results is kept. By default the plant's: ``(1e-3, 3e-3, 1e-2)`` on the cart-pole,
        where they rescue a search that starts in a region where the expected cost is flat and saturated
        (predicted near 0.8 in every iteration, the pole dropped every time), and change nothing otherwise;
        none on other plants. Empty: none.
    nested_c : float, optional
        Inner bound ``c`` that the nested policies start from (every start: the random one and the
        model-LQ ones); ``u_max / 10`` by default. It is then learned. From ``u_max / 2`` the inner clip is
        rarely active under the start belief, its gradient is near 0, and at long previews the search ends
        where the clipped linear policy does; from ``u_max / 10`` and ``u_max / 20`` the fits measured cost the
        same to 2 decimals.
    observation_noise : {"none", "model"}, float or array_like [n]
        Noise on the state that the policy sees in the belief propagation, ``u = pi(x + v, preview)``,
        ``v ~ N(0, diag(std^2))``, as the policy sees a noisy state on the plant: ``"model"`` takes the GP's
        noise standard deviations (pilco-matlab's propagation), a float or [n] array gives the standard
        deviations, ``"none"`` (default) the true state. It makes the search pay for the input noise that high
        gains on noisy measurements cause.
    input_weight : float
        ``rho >= 0``: the policy search minimises the expected cost plus ``rho E[u^T u]`` per step (the
        policy's input moments, with the noisy-state moments under ``observation_noise``), as the LQ
        objective weighs the input by ``R``. The saturating cost is ``d^2 / (2 sigma_c^2)`` for a small tip
        error ``d``, so ``rho = R / (2 sigma_c^2)`` weighs the input as an LQ tracker of weight ``R`` on the
        squared tip error does. The predicted cost of :attr:`history` is the state cost alone. 0 (default):
        no input term.
    model_ensemble : float
        ``eps >= 0``: the policy search minimises the mean expected cost over three models, the GP and the GP
        with its predicted increments of the ``ensemble_states`` scaled by ``1 - eps`` and ``1 + eps``
        (:attr:`delta_scales`). The moment-matched propagation treats the GP's uncertainty as independent
        from step to step, so a policy can sit where a small persistent error of the model, such as a few
        percent on the angular accelerations, makes a lightly damped loop unstable; it must now work on all
        three. The predicted cost of :attr:`history` is the GP's alone. 0 (default): the GP alone.
    ensemble_states : "auto" or sequence of int
        States whose increments the ensemble scales: ``"auto"``, the rates of the plant's angles (the state
        after each angle, ``[.., theta, thetadot, ..]`` as in the plants here).
    robust_pairs : int
        Perturbation-robust policy search: the objective is the mean expected cost over the nominal parameters
        and ``2 * robust_pairs`` multiplicative perturbations ``theta * (1 + eps)`` and ``theta * (1 - eps)``
        (:func:`~gptrack_ctrl.optimize.optimize_policy`, ``perturbations``). It penalises optima on the edge of
        a cliff of the expected cost. 0 (default): the nominal cost only.
    robust_mode : {"independent", "gain"}
        ``"independent"``: ``eps ~ N(0, robust_std^2 I)`` per parameter, drawn once per policy search.
        ``"gain"``: one common factor for all parameters, ``eps = robust_std * j / robust_pairs`` for
        ``j = 1 .. robust_pairs`` (loop gains scaled by up to ``1 ± robust_std``); the ratio of the gains on the
        state and on the preview, which sets the steady-state tracking error, is left as it is.
    robust_std : float
        Relative size of those perturbations.
    choose_by : {"objective", "noisy-state"}, optional
        How each iteration's policy is chosen; by default the plant's for the policy (``"noisy-state"`` for
        the clipped policies on the double cart-pole, ``"objective"`` otherwise). ``"objective"``: the lowest
        search result on the search objective. ``"noisy-state"``: the lowest expected cost when the policy sees
        the state through the GP's noise (``u = pi(x + v, preview)``, ``v ~ N(0, diag(model.noise_var))``, as
        with ``observation_noise="model"``), among the search results and every model-LQ design of
        ``model_lq_R``. The search itself is unchanged; a policy whose expected cost holds only for a
        noise-free state then loses to one that holds with the noise. Its :attr:`history` records which was
        chosen; the predicted cost is the chosen policy's on the search objective.
    policy_search : bool, optional
        ``False``: no gradient search; each iteration's policy is the best of the model-LQ designs of
        ``model_lq_R`` by ``choose_by``'s criterion (the expected cost, or the noisy-state cost), so the learned
        tracker is the LQ law designed on the GP model's own linearisation, its input weight chosen by the
        model. It needs ``model_lq_R`` and a clipped policy, which holds the LQ law itself. Then the GP can
        take more data than a search at that size could afford. ``True``: the search as above. By default the
        plant's for the policy: ``False`` for the clipped policies (``"saturated"``, ``"saturated-quadratic"``)
        on the double cart-pole, where the search's policies drop the links on the plant that LQ designs on
        the same model hold, ``True`` otherwise.
    final_search : bool
        After the last rollout, refit the GP on all the data and search the policy once more (no extra
        interaction); recorded as one more :attr:`history` entry without a rollout (realised cost NaN).
    gp_restarts : int, optional
        GP training restarts; by default the plant's for the policy (0 with the double cart-pole's model-LQ
        learner, whose training is warm-started; 1 otherwise).
    opt_maxiter, opt_restarts : int
        L-BFGS-B iterations and restarts of the policy search.
    opt_stall : "auto", (int, float) or None
        ``(w, tol)``: a search ends once its last ``w`` evaluations improved its best value by less than ``tol``
        relative (:func:`~gptrack_ctrl.optimize.optimize_policy`, ``stall``). ``None``: each search runs to
        ``opt_maxiter`` or to L-BFGS-B's own convergence. ``"auto"`` (default): the plant's for the policy,
        ``(30, 1e-4)`` for the nested policies on the cart-pole, whose searches from the current policy
        otherwise run on for tens of evaluations after they come within 1e-4 of their final value, ``None``
        otherwise.
    opt_give_up : "auto", int or None
        The search from the model-LQ start ends after this many evaluations if it has not yet come below the
        expected cost of the current policy, where the other search starts
        (:func:`~gptrack_ctrl.optimize.optimize_from_starts`, ``give_up_after``). ``None``: it runs its course.
        ``"auto"`` (default): the plant's for the policy, 40 for the nested policies on the cart-pole, where
        from the second iteration on that search starts well above the current policy's cost and ends above
        the other search, ``None`` otherwise.
    gp_warm_start : bool, optional
        Start each iteration's GP training from the previous model's hyperparameters (the ``gp_restarts``
        extra starts then perturb those) instead of pilco's start from the data. With a few rollouts more data
        the optimum moves little, so with ``gp_restarts=0`` the training takes a fraction of the time at large
        ``N``. ``False``: every model is trained afresh. By default the plant's for the policy (``True`` with
        the double cart-pole's model-LQ learner, ``False`` otherwise).
    search_workers : int, optional
        Threads for the policy searches of one iteration (one from the current policy, one from the model-LQ
        start), which run side by side: ``None`` (default) one per search up to the CPUs available, ``1`` one
        after the other. The learned controller does not depend on it. In a sweep of one process per core, 1.
        With ``opt_restarts`` each search draws its restarts from its own child of the fit's generator
        (``Generator.spawn``), so the fit's later draws do not depend on the restarts.
    sparse_above : "auto", int or None
        Above ``sparse_above`` training pairs the dynamics model is the FITC sparse GP with ``n_inducing``
        inducing inputs drawn from the data (``None``: always the exact GP). The propagation's cost then
        grows with ``n_inducing`` instead of ``N`` (timings in the README). ``"auto"`` (default): the plant's
        for the policy, 600 except with the double cart-pole's model-LQ learner, where it is ``None``: its
        60 s give up to 1140 pairs, it runs no search through the propagation, and on the double cart-pole a
        FITC model of 100-200 inducing inputs predicts a working LQ tracker to fall, where the exact GP on the
        same data predicts its cost well. 600 keeps both plants' 30 s budgets exact (200 pairs on the
        cart-pole, at most 540 on the double cart-pole), so the sparse model serves larger budgets only.
    n_inducing : int
        Inducing inputs of the sparse model.
    optimize_inducing : bool
        Optimise the inducing inputs jointly with the hyperparameters (FITC marginal likelihood) instead of
        holding the drawn ones fixed.
    governor_angle : "auto", float or None
        Put the learned tracker behind a reference governor on the GP model
        (:class:`~gptrack_ctrl.governor.ReferenceGovernor`): the preview it sees moves toward the true one only
        as fast as the closed loop of the model's linearisation, with the policy's small-signal law and over
        ``horizon``, keeps the input within ``u_max`` and every angle of the plant within ``±governor_angle``
        rad. A fast reference start then eases the tracker in instead of saturating it into a fall; once it
        has caught up the governor is inactive. The learning rollouts run the governed tracker too (on the
        iteration's model). ``None``: no governor. ``"auto"`` (default): the plant's for the policy, 0.06 rad
        with the double cart-pole's model-LQ learner, ``None`` otherwise.
    progress : bool
        Show progress bars.

    Attributes
    ----------
    history : list of IterationRecord
        Per iteration: predicted and realised cost, data size, GP and policy-search seconds.
    rollouts : list of Trajectory
        Every interaction with the true plant (the GP's training data).
    model : DynamicsModel
        The last fitted GP dynamics model.
    train_references : list of LinearReference
        The laws of the learning rollouts' references (``train_start``, ``train_spread``, ``train_noise``).
    model_reference : LinearReference
        The reference filter the belief propagation predicts the preview with: the class's, its noise scaled
        by ``train_noise`` (by its first factor; with several factors each start belief is propagated with
        its own training law's filter).
    default_iterations : int
        The iterations :meth:`fit` runs by default: 8 (30 s of interaction with the 3 s rollouts), 18 (60 s)
        with the double cart-pole's model-LQ learner.
    fit_seconds : float
        Wall time of the last :meth:`fit`.
    """

    def __init__(self, plant: Plant, reference: LinearReference, Hr: int, *, policy: str | None = None,
                 horizon: float | None = None, cost: Any = "tip", sigma_c: float = 0.25,
                 initial_seconds: float = 6.0, initial_episodes: int = 8, rollout_seconds: float = 3.0,
                 warm_start: str | None = None, x0_std: float | None = None,
                 train_start: str | Sequence[str] = "stationary", train_spread: float = 1.0,
                 train_noise: float | Sequence[float] | None = None,
                 state_inputs: Any = "auto", model_lq_R: Any = None, nested_c: float | None = None,
                 observation_noise: Any = "none",
                 input_weight: float = 0.0, model_ensemble: float = 0.0, ensemble_states: Any = "auto",
                 robust_pairs: int = 0,
                 robust_mode: str = "independent", robust_std: float = 0.15, choose_by: str | None = None,
                 policy_search: bool | None = None, final_search: bool = False,
                 gp_restarts: int | None = None, gp_warm_start: bool | None = None, opt_maxiter: int = 100,
                 opt_restarts: int = 0, opt_stall: tuple[int, float] | str | None = "auto",
                 opt_give_up: int | str | None = "auto", search_workers: int | None = None,
                 sparse_above: int | str | None = "auto", n_inducing: int = 100, optimize_inducing: bool = False,
                 governor_angle: float | str | None = "auto", progress: bool = True) -> None:
        if not isinstance(plant, Plant):
            raise TypeError(f"plant must be a Plant, got {type(plant).__name__}")
        if not isinstance(reference, LinearReference):
            raise TypeError(f"reference must be a LinearReference, got {type(reference).__name__}")
        if reference.n != plant.n:
            raise ValueError(f"reference.S maps to {reference.n} states, the plant has n = {plant.n}")
        policy, paper = _settings(plant, policy)

        def setting(name: str, given: Any) -> Any:
            return paper[name] if given is None else given

        def auto(name: str, given: Any, what: str) -> Any:
            """A setting whose ``None`` is a value: ``"auto"`` takes the plant's, another string is an error."""
            if not isinstance(given, str):
                return given
            if given != "auto":
                raise ValueError(f"{name} must be 'auto', None or {what}, got {given!r}")
            return paper[name]

        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
        if policy in _CLIPPED and plant.m != 1:
            raise ValueError(f"the {policy} policy takes one input, the plant has m = {plant.m}")
        if warm_start not in (None, "lq"):
            raise ValueError(f"warm_start must be None or 'lq', got {warm_start!r}")
        horizon, x0_std = setting("horizon", horizon), setting("x0_std", x0_std)
        for name, val in (("horizon", horizon), ("initial_seconds", initial_seconds),
                          ("rollout_seconds", rollout_seconds), ("x0_std", x0_std), ("sigma_c", sigma_c)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive, got {val}")
        self.plant, self.reference, self.Hr = plant, reference, positive_int("Hr", Hr)
        self.policy_kind, self.warm_start = policy, warm_start
        self.H = max(1, round(horizon / plant.dt))
        self.q = plant.n + reference.p * self.Hr
        c, C_r = plant.tracking_output, reference.augment(self.Hr).C_r
        if isinstance(cost, str):
            if cost not in ("tip", "quadratic-form"):
                raise ValueError(f"cost must be 'tip', 'quadratic-form' or a cost object, got {cost!r}")
            cost = _tip_cost(plant, C_r, sigma_c) if cost == "tip" else tracking_cost(np.outer(c, c), C_r, sigma_c)
        self.cost = cost
        self._score = default_cost(plant, reference.S, sigma_c)  # realised cost: what evaluate() scores
        if self.cost.dim != self.q:
            raise ValueError(f"cost acts on {self.cost.dim} variables, the augmented state has q = {self.q}")
        starts = (train_start,) if isinstance(train_start, str) else tuple(train_start)
        if not starts or any(start not in ("stationary", "rest", "mixture") for start in starts):
            raise ValueError("train_start must be 'stationary', 'rest' or 'mixture', or a sequence of them (one per "
                             f"train_noise factor), got {train_start!r}")
        if not (np.isfinite(train_spread) and train_spread > 0):
            raise ValueError(f"train_spread must be positive, got {train_spread}")
        train_noise = setting("train_noise", train_noise)
        noises = np.atleast_1d(np.asarray(train_noise, dtype=float))
        if noises.ndim != 1 or not noises.size or not np.all(np.isfinite(noises) & (noises > 0)):
            raise ValueError(f"train_noise must be a positive factor or a sequence of them, got {train_noise!r}")
        self.train_noise = float(noises[0]) if np.ndim(train_noise) == 0 else tuple(float(f) for f in noises)
        if len(starts) > 1 and len(starts) != noises.size:
            raise ValueError(f"a sequence of train_start laws needs one per train_noise factor: got {len(starts)} "
                             f"laws for {noises.size} factors")
        stationary = None if reference.stationary_cov() is None else reference.stationary(train_spread)
        if stationary is None:
            starts = ("rest",)  # no stationary law: the reference's own initial law is the training law
        self.train_start = starts[0] if isinstance(train_start, str) or stationary is None else starts
        laws = {"rest": [reference], "stationary": [stationary], "mixture": [reference, stationary]}
        per_factor = starts if len(starts) > 1 else starts * noises.size
        self.train_references = [ref.with_noise(f) for f, start in zip(noises, per_factor) for ref in laws[start]]
        self.model_reference = self.train_references[0]  # the filter the belief propagation predicts with
        # one filter per start belief when the training laws differ in their noise, else the one filter
        self._propagation_reference = self.train_references if np.unique(noises).size > 1 else \
            self.model_reference
        if isinstance(state_inputs, str):
            if state_inputs != "auto":
                raise ValueError(f"state_inputs must be 'auto', None or state indices, got {state_inputs!r}")
            state_inputs = paper["state_inputs"]
        self.state_inputs = state_inputs
        model_lq_R = setting("model_lq_R", model_lq_R)
        self.model_lq_R = np.asarray(model_lq_R, dtype=float).ravel()
        if np.any(~np.isfinite(self.model_lq_R)) or np.any(self.model_lq_R <= 0):
            raise ValueError(f"model_lq_R must be positive input weights, got {model_lq_R!r}")
        self.nested_c = 0.1 * float(np.ravel(plant.u_max)[0]) if nested_c is None else float(nested_c)
        if not (np.isfinite(self.nested_c) and self.nested_c > 0):
            raise ValueError(f"nested_c must be positive, got {nested_c!r}")
        if isinstance(observation_noise, str):
            if observation_noise not in ("model", "none"):
                raise ValueError(f"observation_noise must be 'model', 'none' or standard deviations, got "
                                 f"{observation_noise!r}")
        else:
            observation_noise = as_nonnegative("observation_noise", observation_noise, plant.n)
        self.observation_noise = observation_noise
        self.input_weight = nonnegative_float("input_weight", input_weight)
        self.model_ensemble = nonnegative_float("model_ensemble", model_ensemble)
        if self.model_ensemble >= 1:
            raise ValueError(f"model_ensemble must be in [0, 1), got {model_ensemble!r}")
        if isinstance(ensemble_states, str):
            if ensemble_states != "auto":
                raise ValueError(f"ensemble_states must be 'auto' or state indices, got {ensemble_states!r}")
            ensemble_states = angle_rates(plant)
        self.ensemble_states = state_indices("ensemble_states", ensemble_states, plant.n)
        if self.model_ensemble and not self.ensemble_states.size:
            raise ValueError("model_ensemble needs ensemble_states: a plant without angles needs explicit states")
        self.robust_pairs = positive_int("robust_pairs", robust_pairs, minimum=0)
        if not (np.isfinite(robust_std) and robust_std > 0):
            raise ValueError(f"robust_std must be positive, got {robust_std}")
        self.robust_std = float(robust_std)
        if robust_mode not in ("independent", "gain"):
            raise ValueError(f"robust_mode must be 'independent' or 'gain', got {robust_mode!r}")
        self.robust_mode = robust_mode
        choose_by = setting("choose_by", choose_by)
        if choose_by not in ("objective", "noisy-state"):
            raise ValueError(f"choose_by must be 'objective' or 'noisy-state', got {choose_by!r}")
        self.choose_by = choose_by
        self.policy_search = bool(setting("policy_search", policy_search))
        if not self.policy_search and (not self.model_lq_R.size or policy not in _CLIPPED):
            raise ValueError("policy_search=False chooses among the model-LQ designs: it needs model_lq_R and a "
                             f"clipped policy (one of {sorted(_CLIPPED)}), got model_lq_R={model_lq_R!r}, "
                             f"policy={policy!r}")
        self.final_search = bool(final_search)
        self.initial_episodes = positive_int("initial_episodes", initial_episodes)
        self.initial_steps = max(1, round(initial_seconds / plant.dt))
        if self.initial_episodes > self.initial_steps:
            raise ValueError(f"initial_episodes = {initial_episodes} exceeds the {self.initial_steps} steps of "
                             f"initial_seconds = {initial_seconds}")
        self.rollout_steps = max(1, round(rollout_seconds / plant.dt))
        self.x0_std = float(x0_std)
        self.gp_restarts = positive_int("gp_restarts", setting("gp_restarts", gp_restarts), minimum=0)
        self.gp_warm_start = bool(setting("gp_warm_start", gp_warm_start))
        self.opt_maxiter = positive_int("opt_maxiter", opt_maxiter)
        self.opt_restarts = positive_int("opt_restarts", opt_restarts, minimum=0)
        opt_stall = auto("opt_stall", opt_stall, "a pair (evaluations, relative tolerance)")
        opt_give_up = auto("opt_give_up", opt_give_up, "a number of evaluations")
        self.opt_stall = None if opt_stall is None else stop_rule("opt_stall", opt_stall, nonnegative_float)
        self.opt_give_up = None if opt_give_up is None else positive_int("opt_give_up", opt_give_up)
        self.search_workers = None if search_workers is None else positive_int("search_workers", search_workers)
        sparse_above = auto("sparse_above", sparse_above, "a number of pairs")
        self.sparse_above = None if sparse_above is None else positive_int("sparse_above", sparse_above)
        self.default_iterations = int(paper["iterations"])
        self.n_inducing = positive_int("n_inducing", n_inducing)
        self.optimize_inducing = bool(optimize_inducing)
        governor_angle = auto("governor_angle", governor_angle, "an angle in rad")
        self.governor_angle = None if governor_angle is None else float(positive_std("governor_angle",
                                                                                      governor_angle, 1)[0])
        self.progress = bool(progress)
        self.fit_seconds = float("nan")
        self.history: list[IterationRecord] = []
        self.rollouts: list[Trajectory] = []
        self.model: DynamicsModel | None = None
        self._policy: Policy | None = None

    # ------------------------------------------------------------------ beliefs and policies
    def initial_belief(self) -> tuple[np.ndarray, np.ndarray]:
        """Start belief(s) of the policy search over ``x_tr``.

        ``x ~ N(0, x0_std^2 I)`` and the preview from the law of each training reference: ``mean`` [q] and
        ``cov`` [q, q] for one, ``[B, q]`` and ``[B, q, q]`` for ``B`` training references (the ``"mixture"``'s
        rest and stationary laws, several ``train_noise`` speeds, or one ``train_start`` law per speed).
        """
        n, means, covs = self.plant.n, [], []
        for ref in self.train_references:
            mean_r, cov_r = ref.preview_moments(self.Hr)
            mean, cov = np.zeros(self.q), np.zeros((self.q, self.q))
            mean[n:], cov[n:, n:] = mean_r, cov_r
            cov[:n, :n] = self.x0_std**2 * np.eye(n)
            means.append(mean)
            covs.append(cov)
        return (means[0], covs[0]) if len(means) == 1 else (np.stack(means), np.stack(covs))

    def _initial_policy(self, rng: np.random.Generator) -> Policy:
        u_max = np.full(self.plant.m, self.plant.u_max)
        if self.warm_start == "lq":
            c = self.plant.tracking_output
            lq = design_lq_tracker(self.plant.linearize(), self.Hr, Q=np.outer(c, c), R=1e-2 * np.eye(self.plant.m),
                                   reference=self.reference, horizon=self.H, u_max=u_max)
            return self._from_lq(lq)
        return self._as_kind(self._linear_class.random(self.q, self.plant.m, u_max, rng, 0.1))

    @property
    def _linear_class(self) -> type[LinearPolicy] | type[SaturatedLinearPolicy]:
        """The linear member of the learner's policy family: clipped or sine-squashed."""
        return SaturatedLinearPolicy if self.policy_kind in _CLIPPED else LinearPolicy

    @property
    def nested_inner(self) -> np.ndarray:
        """Entries of ``x_tr`` inside the inner clip of the nested policies (:func:`nested_inner`)."""
        return nested_inner(self.plant, self.q)

    def _as_kind(self, linear: LinearPolicy | SaturatedLinearPolicy) -> Policy:
        """A linear policy of the learner's family as the learner's kind (the quadratic ones with ``L = 0``, the
        nested ones split at :attr:`nested_inner` with the inner bound at ``nested_c``)."""
        nested = _NESTED.get(self.policy_kind)
        if nested is not None:
            return nested.from_linear(linear, self.nested_inner, self.nested_c)
        quadratic = _QUADRATIC.get(self.policy_kind)
        return linear if quadratic is None else quadratic.from_linear(linear)

    def _from_lq(self, lq: LQTracker) -> Policy:
        """An LQ tracker as the learner's kind: the law itself for the clipped kinds, its small-signal image else."""
        return self._as_kind(self._linear_class.from_lq(lq))

    @property
    def controller(self) -> LearnedTracker | ReferenceGovernor:
        """The current learned tracker (after :meth:`fit`), behind its reference governor with ``governor_angle``.

        Each access builds a new tracker (with a governor, on a fresh linearisation of the GP model), so bind it
        to a name once rather than reading the property at every step of a loop.
        """
        if self._policy is None:
            raise RuntimeError("call fit() first")
        tracker = LearnedTracker(self._policy, n=self.plant.n, p=self.reference.p, Hr=self.Hr, dt=self.plant.dt)
        if self.governor_angle is None:
            return tracker
        sys = self.model.linearize(dt=self.plant.dt)
        A_tr, B_tr = augmented_model(sys.A, sys.B, self.reference.augment(self.Hr).A_r)
        bounds = dict.fromkeys(self.plant.angle_indices.tolist(), self.governor_angle)
        return ReferenceGovernor(tracker, A_tr, B_tr, -self._policy.small_signal_gain(), n=self.plant.n,
                                 bounds=bounds, u_max=self.plant.u_max, horizon=self.H)

    # ------------------------------------------------------------------ interaction
    def _rollout(self, ctrl: Any, T: int, rng: np.random.Generator, index: int = 0) -> Trajectory:
        """``T`` steps on the true plant against a reference of the training law number ``index`` (cyclic)."""
        reference = self.train_references[index % len(self.train_references)]
        r = reference.sample(T + ctrl.Hr - 1, rng)  # T steps for a controller previewing ctrl.Hr
        x0 = self.x0_std * rng.standard_normal(self.plant.n)
        return simulate(self.plant, ctrl, r, x0, rng, cost=self._score)

    def _fit_model(self, rng: np.random.Generator) -> DynamicsModel:
        states = [t.x for t in self.rollouts]
        inputs = [t.u for t in self.rollouts]
        n_pairs = sum(len(u) for u in inputs)
        sparse = self.sparse_above is not None and n_pairs > self.sparse_above
        init = self.model if self.gp_warm_start else None
        return DynamicsModel.fit(states, inputs, restarts=self.gp_restarts, rng=rng, init=init,
                                 state_inputs=self.state_inputs,
                                 inducing=self.n_inducing if sparse else None,
                                 optimize_inducing=self.optimize_inducing and sparse)

    def fit(self, iterations: int | None = None, rng: np.random.Generator | int | None = None
            ) -> SelfTuningRegulator:
        """Run the learning loop.

        Parameters
        ----------
        iterations : int, optional
            Policy-search (or design) and rollout iterations after the random-input interaction; by default
            :attr:`default_iterations` (the paper's 8, 30 s in all; 18 on the double cart-pole's model-LQ
            learner, 60 s).
        rng : numpy.random.Generator, int or None
            The only source of randomness: a Generator, an int seed (the same seed gives the same
            controller), or ``None`` for fresh OS entropy.

        Notes
        -----
        Iteration 0 of :attr:`history` records the random-input episodes (its realised cost is the average
        stage cost over all of them); :attr:`rollouts` holds the episodes first, then one rollout per iteration.

        Returns
        -------
        self
        """
        iterations = positive_int("iterations", self.default_iterations if iterations is None else iterations,
                                  minimum=0)
        rng = as_rng("rng", rng)
        self.history, self.rollouts, self.model = [], [], None
        random_inputs = _RandomInputs(self.plant, rng)
        t0 = time.perf_counter()
        lengths = np.diff(np.linspace(0, self.initial_steps, self.initial_episodes + 1).round().astype(int))
        self.rollouts = [self._rollout(random_inputs, int(T), rng, i) for i, T in enumerate(lengths)]
        realised = float(np.mean(np.concatenate([t.cost for t in self.rollouts])))
        self.history.append(IterationRecord(0, 0, float("nan"), realised, 0.0, 0.0, chosen=""))
        self._policy = self._initial_policy(rng)
        mean0, cov0 = self.initial_belief()
        bar = tqdm(range(1, iterations + 1), desc="self-tuning", disable=not self.progress)
        for it in bar:
            n_data = sum(t.T for t in self.rollouts)
            predicted, t_gp, result, fallback, chosen = self._model_and_policy(it, mean0, cov0, rng)
            traj = self._rollout(self.controller, self.rollout_steps, rng, it)
            self.rollouts.append(traj)
            self.history.append(IterationRecord(it, n_data, predicted, traj.average_cost, t_gp,
                                                0.0 if result is None else result.seconds, fallback, chosen))
            bar.set_postfix(data=n_data + traj.T, predicted=f"{predicted:.3f}", realised=f"{traj.average_cost:.3f}")
        if self.final_search and iterations > 0:
            it, n_data = iterations + 1, sum(t.T for t in self.rollouts)
            predicted, t_gp, result, fallback, chosen = self._model_and_policy(it, mean0, cov0, rng)
            self.history.append(IterationRecord(it, n_data, predicted, float("nan"), t_gp,
                                                0.0 if result is None else result.seconds, fallback, chosen))
        self.fit_seconds = time.perf_counter() - t0
        return self

    def _model_and_policy(self, it: int, mean0: np.ndarray, cov0: np.ndarray, rng: np.random.Generator
                          ) -> tuple[float, float, OptimizationResult | None, bool, str]:
        """Fit the GP on all rollouts and search the policy: ``(predicted cost, GP s, result, fallback,
        chosen)``."""
        fallback = False
        t_gp = time.perf_counter()
        try:
            self.model = self._fit_model(rng)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
            if self.model is None:
                raise
            warnings.warn(f"iteration {it}: GP fit failed ({exc}); keeping the previous model",
                          GPOptimizationWarning, stacklevel=3)
            fallback = True
        t_gp = time.perf_counter() - t_gp
        result, chosen = self._improve(mean0, cov0, rng)
        predicted = float("nan")
        if result is None:
            fallback = True
        else:
            self._policy, predicted = result.policy, result.value / self.H
            if self.input_weight or self.model_ensemble:  # the GP's state cost, comparable with the realised
                predicted = long_term_cost(self._policy, self.model, self._propagation_reference, self.cost, mean0,
                                           cov0, self.H, obs_noise_var=self.obs_noise_var) / self.H
        return predicted, t_gp, result, fallback, chosen

    def model_lq_policies(self) -> list[Policy]:
        """LQ trackers designed on the GP model's own linearisation, one per ``model_lq_R``, as policies of the
        learner's kind (the clipped kinds hold the LQ law itself, the sine ones its small-signal image).

        The LQ problem is the tracking problem of the cost, ``Q = c^T c`` on the tracking error, on
        :meth:`DynamicsModel.linearize` about upright: a start for the policy search that uses the data only.
        Weights whose design fails (the linearisation not stabilisable) are skipped.
        """
        return [policy for _, policy in self._model_lq_designs()]

    def _model_lq_designs(self) -> list[tuple[float, Policy]]:
        """:meth:`model_lq_policies` with the weight ``R`` of each."""
        if self.model is None or self.model_lq_R.size == 0:
            return []
        c = self.plant.tracking_output
        sys = self.model.linearize(dt=self.plant.dt)
        out = []
        for R in self.model_lq_R:
            try:
                lq = design_lq_tracker(sys, self.Hr, Q=np.outer(c, c), R=R * np.eye(self.plant.m),
                                       reference=self.reference, horizon=self.H, u_max=self.plant.u_max)
            except (ValueError, np.linalg.LinAlgError):
                continue
            out.append((float(R), self._from_lq(lq)))
        return out

    @property
    def obs_noise_var(self) -> np.ndarray | None:
        """Noise variance [n] on the state the policy sees in the belief propagation (``observation_noise``),
        or ``None``; the ``"model"`` setting needs a fitted model."""
        if isinstance(self.observation_noise, np.ndarray):
            return self.observation_noise**2
        if self.observation_noise == "none":
            return None
        if self.model is None:
            raise RuntimeError("observation_noise='model' needs the GP model: call fit() first")
        return np.asarray(self.model.noise_var, dtype=float)

    @property
    def delta_scales(self) -> np.ndarray | None:
        """The increment scales ``[3, n]`` of the model ensemble (rows: the GP, ``1 - eps`` and ``1 + eps`` on the
        ``ensemble_states``), or ``None`` without ``model_ensemble``."""
        if not self.model_ensemble:
            return None
        rows = np.ones((3, self.plant.n))
        rows[1, self.ensemble_states] -= self.model_ensemble
        rows[2, self.ensemble_states] += self.model_ensemble
        return rows

    def perturbations(self, n_params: int, rng: np.random.Generator) -> np.ndarray | None:
        """Relative parameter perturbations ``[2 * robust_pairs, n_params]`` of one robust policy search.

        Rows ``eps_1 .. eps_P`` then ``-eps_1 .. -eps_P`` (see ``robust_mode``); ``None`` without
        ``robust_pairs``. The ``"independent"`` mode draws from ``rng``.
        """
        if not self.robust_pairs:
            return None
        shape = (self.robust_pairs, positive_int("n_params", n_params))
        if self.robust_mode == "gain":
            levels = np.arange(1, self.robust_pairs + 1)[:, None] / self.robust_pairs
            eps = self.robust_std * levels * np.ones(shape)
        else:
            eps = self.robust_std * rng.standard_normal(shape)
        return np.vstack([eps, -eps])

    def _expected_cost(self, policy: Policy, mean0: np.ndarray, cov0: np.ndarray, obs_noise_var: object) -> float:
        """Expected H-step cost of ``policy`` as the search scores it (mean over the model ensemble, with the
        input weight), the policy seeing the state with ``obs_noise_var``; inf where the propagation fails."""
        try:
            return float(np.mean(ensemble_costs(policy, self.model, self._propagation_reference, self.cost, mean0,
                                                cov0, self.H, self.delta_scales, obs_noise_var=obs_noise_var,
                                                input_weight=self.input_weight)))
        except FloatingPointError:
            return np.inf

    def _noisy_state_cost(self, policy: Policy, mean0: np.ndarray, cov0: np.ndarray) -> float:
        """``choose_by="noisy-state"``'s criterion: :meth:`_expected_cost` with the policy seeing the state
        through the GP's noise variances."""
        return self._expected_cost(policy, mean0, cov0, np.asarray(self.model.noise_var, dtype=float))

    def _improve(self, mean0: np.ndarray, cov0: np.ndarray, rng: np.random.Generator
                 ) -> tuple[OptimizationResult | None, str]:
        """Policy search from the current policy and from the best model-LQ start; the lower cost wins (or,
        with ``choose_by="noisy-state"``, the lowest noisy-state cost among the results and the model-LQ
        designs; with ``policy_search=False`` only the designs, :meth:`_choose_design`). Returns the result and where
        its policy came from.

        The searches run side by side on ``search_workers`` threads; the result's ``seconds`` is the wall time of
        the scoring and the searches.
        With ``robust_pairs`` the perturbations of the robust objective are drawn here, once for all starts.
        """
        designs = self._model_lq_designs()
        t0 = time.perf_counter()
        if not self.policy_search:
            return self._choose_design(designs, mean0, cov0, t0)
        obs_noise_var = self.obs_noise_var
        candidates = [policy for _, policy in designs]
        values = [self._expected_cost(p, mean0, cov0, obs_noise_var) for p in candidates]
        perturbations = self.perturbations(self._policy.params.size, rng)
        starts = [self._policy]
        if candidates and np.isfinite(min(values)):
            starts.append(candidates[int(np.argmin(values))])
        results = optimize_from_starts(starts, self.model, self._propagation_reference, self.cost, mean0, cov0, self.H,
                                       workers=self.search_workers, rng=rng, maxiter=self.opt_maxiter,
                                       restarts=self.opt_restarts, stall=self.opt_stall,
                                       give_up_after=self.opt_give_up, perturbations=perturbations,
                                       obs_noise_var=obs_noise_var, input_weight=self.input_weight,
                                       delta_scales=self.delta_scales, progress=self.progress)
        good = []
        for result in results:
            if isinstance(result, FloatingPointError):
                warnings.warn(f"policy search failed ({result}); keeping the last good policy",
                              PolicyOptimizationWarning, stacklevel=3)
            else:
                good.append(result)
        if not good:
            return None, ""
        best, chosen = min(good, key=lambda r: r.value), "search"
        if self.choose_by == "noisy-state":
            pool = [(r.policy, r.value, "search") for r in good] + [
                (p, v, f"model-LQ R={R:.3g}") for (R, p), v in zip(designs, values) if np.isfinite(v)]
            scores = [self._noisy_state_cost(p, mean0, cov0) for p, _, _ in pool]
            if np.isfinite(min(scores)):
                policy, value, chosen = pool[int(np.argmin(scores))]
                best = replace(best, policy=policy, value=value)
        return replace(best, seconds=time.perf_counter() - t0), chosen

    def _choose_design(self, designs: list[tuple[float, Policy]], mean0: np.ndarray, cov0: np.ndarray, t0: float
                       ) -> tuple[OptimizationResult | None, str]:
        """Without the search: the model-LQ design with the lowest expected cost (``choose_by="objective"``) or
        noisy-state cost; ``None`` when no design could be made or scored.

        With the noisy-state criterion only the chosen design is also scored on the search objective (its
        predicted cost); should that propagation fail, the next design by the criterion is taken.
        """
        def objective(policy: Policy) -> float:
            return self._expected_cost(policy, mean0, cov0, self.obs_noise_var)

        if self.choose_by == "noisy-state":
            scores = [self._noisy_state_cost(p, mean0, cov0) for _, p in designs]
        else:
            scores = [objective(p) for _, p in designs]
        for k in np.argsort(scores, kind="stable"):
            if not np.isfinite(scores[k]):
                break
            R, policy = designs[k]
            value = scores[k] if self.choose_by == "objective" else objective(policy)
            if np.isfinite(value):
                return (OptimizationResult(policy, value, value, seconds=time.perf_counter() - t0),
                        f"model-LQ R={R:.3g}")
        return None, ""

    def history_table(self) -> str:
        """The learning history as Markdown."""
        rows = ["| iteration | data | predicted cost | realised cost | GP s | policy s |", "|---|---|---|---|---|---|"]
        for h in self.history:
            rows.append(f"| {h.iteration} | {h.n_data} | {h.predicted_cost:.4f} | {h.realised_cost:.4f} | "
                        f"{h.gp_seconds:.1f} | {h.policy_seconds:.1f} |")
        return "\n".join(rows)

    def history_dicts(self) -> list[dict[str, Any]]:
        """The history as a list of plain dicts."""
        return [asdict(h) for h in self.history]


def nested_inner(plant: Plant, q: int) -> np.ndarray:
    """Entries of the augmented state ``x_tr`` [q] that the learner puts inside the inner clip of a nested
    saturation: all but the plant's angles and their rates (the state after each angle), so on a cart its
    position and velocity, and the preview."""
    return np.setdiff1d(np.arange(q), np.concatenate([plant.angle_indices, angle_rates(plant)]))


def angle_rates(plant: Plant) -> np.ndarray:
    """Indices of the rates of the plant's angles: the state after each angle, as in the plants here."""
    return np.asarray(plant.angle_indices, dtype=int) + 1


def _tip_cost(plant: Plant, C_r: np.ndarray, sigma_c: float) -> TipTrackingCost:
    """The exact tip cost, which needs a cart carrying links; other plants are told of the alternative."""
    try:
        return TipTrackingCost.for_plant(plant, C_r, sigma_c)
    except ValueError as exc:
        raise ValueError(f"cost='tip' needs a cart carrying pendulum links ({exc}); for {plant!r} pass "
                         "cost='quadratic-form' (the saturating cost of the tracking output error c @ x - "
                         "c @ S r_k) or a cost object") from exc


class _RandomInputs:
    """Uniform random inputs in ``[-u_max, u_max]`` (the paper's initial interaction)."""

    def __init__(self, plant: Plant, rng: np.random.Generator) -> None:
        self.plant, self.rng, self.Hr = plant, rng, 1

    def __call__(self, x: np.ndarray, preview: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-self.plant.u_max, self.plant.u_max, self.plant.m)


def load(path: str | Path) -> LearnedTracker:
    """Read a :class:`LearnedTracker` written by :meth:`LearnedTracker.save`."""
    return LearnedTracker.load(path)
