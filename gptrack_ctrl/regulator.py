r"""The GP self-tuning regulator (Hall, Rasmussen & Maciejowski 2011) and the controller it produces.

Learning loop (DESIGN §4): random-input interaction -> fit the GP dynamics model -> optimise the policy on the
analytic expected H-step cost (warm-started from the last policy) -> run it on the true plant against a
freshly sampled reference -> add the data -> repeat.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ._checks import as_vector, check_rng, positive_int
from .costs import TipTrackingCost, tracking_cost
from .dynamics import DynamicsModel
from .gp import GPOptimizationWarning
from .lq import design_lq_tracker
from .optimize import OptimizationResult, PolicyOptimizationWarning, optimize_policy
from .plants import CartPole, DoubleCartPole, Plant
from .policies import LinearPolicy, QuadraticPolicy, policy_from_dict
from .reference import LinearReference, augmented_state
from .simulate import TipCost, Trajectory, simulate

_FORMAT_VERSION = 1

#: the paper's protocol per plant (DESIGN §5): prediction horizon in s, default policy
PAPER_SETTINGS: dict[type, dict[str, Any]] = {
    CartPole: {"horizon": 3.0, "policy": "linear"},
    DoubleCartPole: {"horizon": 5.0, "policy": "quadratic"},
}


class LearnedTracker:
    """A learned sin-squashed policy on the augmented state, used like :class:`~gptrack_ctrl.lq.LQTracker`.

    Parameters
    ----------
    policy : LinearPolicy or QuadraticPolicy
        Policy on ``x_tr = [x; r_k; ...; r_{k+Hr-1}]``.
    n, p, Hr : int
        State, reference and preview dimensions (``policy.q == n + p*Hr``).
    """

    def __init__(self, policy: LinearPolicy | QuadraticPolicy, *, n: int, p: int, Hr: int) -> None:
        self.n, self.p, self.Hr = positive_int("n", n), positive_int("p", p), positive_int("Hr", Hr)
        if policy.q != n + p * Hr:
            raise ValueError(f"policy acts on q = {policy.q} variables, expected n + p*Hr = {n + p * Hr}")
        self.policy = policy
        self.m = policy.m
        self.u_max = np.asarray(policy.u_max, dtype=float)

    def action(self, x_tr: object) -> np.ndarray:
        """Input ``u`` [m] for the augmented state ``x_tr`` [n + p*Hr]."""
        return np.asarray(self.policy(as_vector("x_tr", x_tr, self.n + self.p * self.Hr)), dtype=float)

    def __call__(self, x: object, preview: object) -> np.ndarray:
        """Input ``u`` [m] for state ``x`` [n] and preview [Hr, p] (current sample first, or flat [Hr*p])."""
        return self.action(augmented_state(x, preview, self.n, self.p, self.Hr))

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz`` appended if missing): arrays + JSON metadata, no pickle."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        arrays = {name: arr for name, arr in self.policy.to_dict().items() if name != "kind"}
        meta = {"kind": "LearnedTracker", "format": _FORMAT_VERSION, "policy": self.policy.kind,
                "n": self.n, "p": self.p, "Hr": self.Hr}
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> LearnedTracker:
        """Read a tracker written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as npz:
            meta = json.loads(str(npz["meta"])) if "meta" in npz.files else {}
            if meta.get("kind") != "LearnedTracker" or meta.get("format") != _FORMAT_VERSION:
                raise ValueError(f"{path}: not a LearnedTracker file of format {_FORMAT_VERSION}")
            data = {name: np.array(npz[name]) for name in npz.files if name != "meta"}
        data["kind"] = meta["policy"]
        policy = policy_from_dict(data)
        return cls(policy, n=meta["n"], p=meta["p"], Hr=meta["Hr"])

    def __repr__(self) -> str:
        return f"LearnedTracker({type(self.policy).__name__}, n={self.n}, p={self.p}, Hr={self.Hr})"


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
        Expected average stage cost of the optimised policy under the model (``V / H``); NaN at iteration 0.
    realised_cost : float
        Average stage cost of the rollout on the true plant, scored like :func:`~gptrack_ctrl.simulate.evaluate`
        (:class:`~gptrack_ctrl.simulate.TipCost`).
    gp_seconds, policy_seconds : float
        Time spent in GP training and policy optimisation.
    fallback : bool
        The GP fit or the policy search failed and the previous policy was kept.
    """

    iteration: int
    n_data: int
    predicted_cost: float
    realised_cost: float
    gp_seconds: float
    policy_seconds: float
    fallback: bool = False


class SelfTuningRegulator:
    """GP self-tuning regulator: learns a reference tracker from a few seconds of interaction.

    Constructed with only ``(plant, reference, Hr)`` and fitted with only ``rng`` it follows the paper's
    protocol for that plant (DESIGN §5): 6 s of uniform random inputs, then per iteration a GP fit, a policy
    search on the expected cost over ``horizon`` seconds, and a 3 s rollout against a freshly sampled
    reference; 8 iterations give the paper's 30 s budget on the cart-pole.

    Parameters
    ----------
    plant : Plant
        The true plant (only its ``step``, ``dt``, ``u_max``, ``tracking_output`` are used for learning).
    reference : LinearReference
    Hr : int
        Preview samples.
    policy : {"linear", "quadratic"}, optional
        Policy structure; the paper's choice for the plant by default.
    horizon : float, optional
        Prediction horizon in seconds (``round(horizon / dt)`` steps); the paper's by default.
    cost : {"tip", "quadratic-form"} or cost object, optional
        Learning cost on the augmented state. ``"tip"`` (default): the saturating cost of the exact Euclidean
        tip-to-reference distance (:class:`~gptrack_ctrl.costs.TipTrackingCost`), the quantity the
        evaluation scores. ``"quadratic-form"``: the paper's ``1 - exp(-x_tr^T Q_tr x_tr / (2 sigma_c^2))``
        with ``Q = c^T c``, which a fallen pole can satisfy (see the README). Or any cost with
        ``dim``/``jax_expected``/``cache_key``.
    sigma_c : float
        Width of the named costs (m).
    initial_seconds : float
        Length of the random-input interaction.
    rollout_seconds : float
        Length of each learning rollout.
    warm_start : {None, "lq"}
        ``"lq"`` starts the policy search from the small-signal equivalent of an LQ tracker designed on the
        plant's linearisation (uses the plant model); ``None`` from a small random policy.
    x0_std : float
        Std of the initial state (about upright), for the rollouts and the initial belief.
    gp_restarts, opt_maxiter, opt_restarts : int
        GP training restarts, L-BFGS-B iterations and restarts of the policy search.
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
    fit_seconds : float
        Wall time of the last :meth:`fit`.
    """

    def __init__(self, plant: Plant, reference: LinearReference, Hr: int, *, policy: str | None = None,
                 horizon: float | None = None, cost: Any = "tip", sigma_c: float = 0.25,
                 initial_seconds: float = 6.0, rollout_seconds: float = 3.0, warm_start: str | None = None,
                 x0_std: float = 0.1, gp_restarts: int = 1, opt_maxiter: int = 100, opt_restarts: int = 0,
                 progress: bool = True) -> None:
        if not isinstance(plant, Plant):
            raise TypeError(f"plant must be a Plant, got {type(plant).__name__}")
        if not isinstance(reference, LinearReference):
            raise TypeError(f"reference must be a LinearReference, got {type(reference).__name__}")
        if reference.n != plant.n:
            raise ValueError(f"reference.S maps to {reference.n} states, the plant has n = {plant.n}")
        paper = PAPER_SETTINGS.get(type(plant), {"horizon": 3.0, "policy": "linear"})
        policy = paper["policy"] if policy is None else policy
        if policy not in ("linear", "quadratic"):
            raise ValueError(f"policy must be 'linear' or 'quadratic', got {policy!r}")
        if warm_start not in (None, "lq"):
            raise ValueError(f"warm_start must be None or 'lq', got {warm_start!r}")
        horizon = paper["horizon"] if horizon is None else horizon
        for name, val in (("horizon", horizon), ("initial_seconds", initial_seconds),
                          ("rollout_seconds", rollout_seconds), ("x0_std", x0_std)):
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
            cost = TipTrackingCost.for_plant(plant, C_r, sigma_c) if cost == "tip" else \
                tracking_cost(np.outer(c, c), C_r, sigma_c)
        self.cost = cost
        self._score = TipCost(plant, reference.S, sigma_c)  # realised cost: what evaluate() scores
        if self.cost.dim != self.q:
            raise ValueError(f"cost acts on {self.cost.dim} variables, the augmented state has q = {self.q}")
        self.initial_steps = max(1, round(initial_seconds / plant.dt))
        self.rollout_steps = max(1, round(rollout_seconds / plant.dt))
        self.x0_std = float(x0_std)
        self.gp_restarts = positive_int("gp_restarts", gp_restarts, minimum=0)
        self.opt_maxiter = positive_int("opt_maxiter", opt_maxiter)
        self.opt_restarts = positive_int("opt_restarts", opt_restarts, minimum=0)
        self.progress = bool(progress)
        self.fit_seconds = float("nan")
        self.history: list[IterationRecord] = []
        self.rollouts: list[Trajectory] = []
        self.model: DynamicsModel | None = None
        self._policy: LinearPolicy | QuadraticPolicy | None = None

    # ------------------------------------------------------------------ beliefs and policies
    def initial_belief(self) -> tuple[np.ndarray, np.ndarray]:
        """Initial belief over ``x_tr``: ``x ~ N(0, x0_std^2 I)``, preview from the reference's law."""
        mean_r, cov_r = self.reference.preview_moments(self.Hr)
        n = self.plant.n
        mean, cov = np.zeros(self.q), np.zeros((self.q, self.q))
        mean[n:], cov[n:, n:] = mean_r, cov_r
        cov[:n, :n] = self.x0_std**2 * np.eye(n)
        return mean, cov

    def _initial_policy(self, rng: np.random.Generator) -> LinearPolicy | QuadraticPolicy:
        u_max = np.full(self.plant.m, self.plant.u_max)
        if self.warm_start == "lq":
            c = self.plant.tracking_output
            lq = design_lq_tracker(self.plant.linearize(), self.Hr, Q=np.outer(c, c), R=1e-2 * np.eye(self.plant.m),
                                   reference=self.reference, horizon=self.H, u_max=u_max)
            linear = LinearPolicy.from_lq(lq)
        else:
            linear = LinearPolicy.random(self.q, self.plant.m, u_max, rng, 0.1)
        return linear if self.policy_kind == "linear" else QuadraticPolicy.from_linear(linear)

    @property
    def controller(self) -> LearnedTracker:
        """The current learned tracker (after :meth:`fit`)."""
        if self._policy is None:
            raise RuntimeError("call fit() first")
        return LearnedTracker(self._policy, n=self.plant.n, p=self.reference.p, Hr=self.Hr)

    # ------------------------------------------------------------------ interaction
    def _rollout(self, ctrl: Any, T: int, rng: np.random.Generator) -> Trajectory:
        r = self.reference.sample(T + ctrl.Hr - 1, rng)  # T steps for a controller previewing ctrl.Hr samples
        x0 = self.x0_std * rng.standard_normal(self.plant.n)
        return simulate(self.plant, ctrl, r, x0, rng, cost=self._score)

    def _fit_model(self, rng: np.random.Generator) -> DynamicsModel:
        states = [t.x for t in self.rollouts]
        inputs = [t.u for t in self.rollouts]
        return DynamicsModel.fit(states, inputs, restarts=self.gp_restarts, rng=rng)

    def fit(self, iterations: int = 8, rng: np.random.Generator | None = None) -> SelfTuningRegulator:
        """Run the learning loop.

        Parameters
        ----------
        iterations : int
            Policy-search/rollout iterations after the random-input interaction (paper: 8).
        rng : numpy.random.Generator
            The only source of randomness: the same seed gives the same controller.

        Returns
        -------
        self
        """
        iterations = positive_int("iterations", iterations, minimum=0)
        rng = check_rng("rng", rng)
        self.history, self.rollouts = [], []
        random_inputs = _RandomInputs(self.plant, rng)
        t0 = time.perf_counter()
        traj = self._rollout(random_inputs, self.initial_steps, rng)
        self.rollouts.append(traj)
        self.history.append(IterationRecord(0, 0, float("nan"), traj.average_cost, 0.0, 0.0))
        self._policy = self._initial_policy(rng)
        mean0, cov0 = self.initial_belief()
        bar = tqdm(range(1, iterations + 1), desc="self-tuning", disable=not self.progress)
        for it in bar:
            n_data = sum(t.T for t in self.rollouts)
            fallback = False
            t_gp = time.perf_counter()
            try:
                self.model = self._fit_model(rng)
            except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
                if self.model is None:
                    raise
                warnings.warn(f"iteration {it}: GP fit failed ({exc}); keeping the previous model",
                              GPOptimizationWarning, stacklevel=2)
                fallback = True
            t_gp = time.perf_counter() - t_gp
            result = self._improve(mean0, cov0, rng)
            predicted = float("nan")
            if result is None:
                fallback = True
            else:
                self._policy, predicted = result.policy, result.value / self.H
            traj = self._rollout(self.controller, self.rollout_steps, rng)
            self.rollouts.append(traj)
            self.history.append(IterationRecord(it, n_data, predicted, traj.average_cost, t_gp,
                                                0.0 if result is None else result.seconds, fallback))
            bar.set_postfix(data=n_data + traj.T, predicted=f"{predicted:.3f}", realised=f"{traj.average_cost:.3f}")
        self.fit_seconds = time.perf_counter() - t0
        return self

    def _improve(self, mean0: np.ndarray, cov0: np.ndarray, rng: np.random.Generator) -> OptimizationResult | None:
        try:
            return optimize_policy(self._policy, self.model, self.reference, self.cost, mean0, cov0, self.H,
                                   maxiter=self.opt_maxiter, restarts=self.opt_restarts, rng=rng,
                                   progress=self.progress)
        except FloatingPointError as exc:
            warnings.warn(f"policy search failed ({exc}); keeping the last good policy",
                          PolicyOptimizationWarning, stacklevel=3)
            return None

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


class _RandomInputs:
    """Uniform random inputs in ``[-u_max, u_max]`` (the paper's initial interaction)."""

    def __init__(self, plant: Plant, rng: np.random.Generator) -> None:
        self.plant, self.rng, self.Hr = plant, rng, 1

    def __call__(self, x: np.ndarray, preview: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-self.plant.u_max, self.plant.u_max, self.plant.m)


def load(path: str | Path) -> LearnedTracker:
    """Read a :class:`LearnedTracker` written by :meth:`LearnedTracker.save`."""
    return LearnedTracker.load(path)
