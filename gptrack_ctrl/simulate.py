"""Closed-loop rollouts on the true nonlinear plant and the evaluation of any controller.

A controller is anything with ``ctrl(x [n], preview [Hr, p]) -> u [m]``:
:class:`~gptrack_ctrl.lq.LQTracker`, :class:`~gptrack_ctrl.regulator.LearnedTracker`,
:class:`ZeroController` (the "do nothing" baseline), or a plain function (it previews ``Hr = 1`` sample).
A controller with a ``dt`` attribute (a sample period in s) runs only on a plant with the same ``dt``.

The stage cost is a function of ``[x; r_k]`` (state and current reference sample). The default,
:class:`TipCost`, is the saturating cost of the exact Euclidean distance ``d`` from the tracked tip to the
reference point (the tip position of the upright plant at state ``S r_k``; Hall et al. 2011, Fig. 6):
``c = 1 - exp(-d^2 / (2 sigma_c^2))`` with ``sigma_c = 0.25``. Near upright ``d`` is the tip x-error
``c_tip @ (x - S r_k)`` that the learned controller's quadratic-form cost uses; unlike that
approximation, a fallen pole is far from the reference point. It is the learning's
:class:`~gptrack_ctrl.costs.TipTrackingCost` with the current sample as the preview: one cost protocol and
one tip geometry for evaluating and learning.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import jax
import numpy as np
from tqdm.auto import tqdm

from ._checks import as_array, as_vector, is_sample_period, nonnegative_float, output_matrix, positive_int, seeded_rng
from .costs import StageCost, TipTrackingCost, tracking_cost
from .plants import Plant
from .reference import LinearReference, cart_position_map


class Controller(Protocol):
    """What :func:`simulate` needs of a controller."""

    Hr: int

    def __call__(self, x: np.ndarray, preview: np.ndarray) -> np.ndarray: ...


def reset_controller(ctrl: object) -> None:
    """Call ``ctrl.reset()`` if it has one: a controller with memory (an observer, a warm-started NMPC, a
    governor) starts afresh; a plain function has nothing to forget."""
    if callable(getattr(ctrl, "reset", None)):
        ctrl.reset()


class ZeroController:
    """Applies ``u = 0`` whatever it sees: the "doing nothing" baseline.

    Parameters
    ----------
    m : int
        Input dimension.
    Hr : int
        Preview length it pretends to use.
    """

    def __init__(self, m: int = 1, Hr: int = 1) -> None:
        self.m, self.Hr = positive_int("m", m), positive_int("Hr", Hr)

    def __call__(self, x: np.ndarray, preview: np.ndarray) -> np.ndarray:
        return np.zeros(self.m)

    def reset(self) -> None:
        """Nothing to forget. Here so that every controller of the package can be reset."""

    def __repr__(self) -> str:
        return f"ZeroController(m={self.m}, Hr={self.Hr})"


@dataclass
class Trajectory:
    """One closed-loop rollout.

    Attributes
    ----------
    x : ndarray [T+1, n]
        True states ``x_0 .. x_T``.
    u : ndarray [T, m]
        Applied (clipped) inputs.
    r : ndarray [T, p]
        Current reference samples ``r_0 .. r_{T-1}``.
    cost : ndarray [T]
        Stage cost ``c([x_k; r_k])``, ``k = 0 .. T-1``.
    dt : float
        Sample period.
    """

    x: np.ndarray
    u: np.ndarray
    r: np.ndarray
    cost: np.ndarray
    dt: float

    @property
    def T(self) -> int:
        """Number of steps."""
        return len(self.u)

    @property
    def average_cost(self) -> float:
        """Average stage cost over the rollout."""
        return float(np.mean(self.cost))

    @property
    def time(self) -> np.ndarray:
        """Sample times ``[T+1]`` in s."""
        return self.dt * np.arange(self.T + 1)


@jax.tree_util.register_pytree_node_class
class TipCost(TipTrackingCost):
    """The evaluation's stage cost on ``[x; r_k]``: the saturating cost of the tip-to-reference-point distance.

    The same cost and tip geometry as the learning's :class:`~gptrack_ctrl.costs.TipTrackingCost`, with the
    current reference sample as the preview (``C_r = S``).

    Parameters
    ----------
    plant : Plant
        A cart with links (its ``tracking_output`` gives the link lengths).
    S : array_like [n, p]
        Reference-to-state map; the reference point is the tip of the upright plant at state ``S r_k``.
    sigma_c : float
        Width in m.
    """

    def __init__(self, plant: Plant, S: object, sigma_c: float = 0.25) -> None:
        S = as_array("S", S, (plant.n, None))
        super().__init__(plant.tracking_output, S, sigma_c)
        self.plant_name, self.S, self.p = type(plant).__name__, S, S.shape[1]

    def __repr__(self) -> str:
        return f"TipCost({self.plant_name}, sigma_c={self.sigma_c})"


def default_cost(plant: Plant, S: np.ndarray, sigma_c: float = 0.25) -> StageCost:
    """The default evaluation cost on ``[x; r_k]``, width ``sigma_c = 0.25``.

    A plant with links: :class:`TipCost`. A plant without (from :meth:`Plant.from_ode`), whose tracked point
    is ``(c @ x, 0)``: the same saturating cost of that point's distance to the reference point ``c @ S r_k``,
    ``1 - exp(-(c @ (x - S r_k))^2 / (2 sigma_c^2))`` (:func:`~gptrack_ctrl.costs.tracking_cost`).
    """
    if len(plant.angle_indices):
        return TipCost(plant, S, sigma_c)
    c = plant.tracking_output
    return tracking_cost(np.outer(c, c), as_array("S", S, (plant.n, None)), sigma_c)


def simulate(plant: Plant, ctrl: Controller, reference_samples: object, x0: object,
             rng: np.random.Generator | None = None, *, cost: StageCost | None = None,
             S: object = None, measurement_std: float | None = None, measurement: object = None) -> Trajectory:
    """Run ``ctrl`` in closed loop on the true nonlinear plant.

    At step ``k`` the controller sees the measurement ``y_k = C_y x_k + v_k`` (by default the full state,
    ``C_y = I``; ``v_k ~ N(0, measurement_std^2 I)`` when ``rng`` is given, else 0) and the preview
    ``reference_samples[k : k + Hr]``; its output is clipped to ``±plant.u_max`` and applied for one sample
    period. A controller with a ``reset()`` method is reset before the first step: every controller of this
    package has one (a no-op for the static laws; a warm-started optimiser, an output-feedback controller with
    its state estimator and a reference governor forget their last run), and a plain function is called as is.

    Parameters
    ----------
    plant : Plant
    ctrl : Controller
        ``ctrl(x [n], preview [Hr, p]) -> u [m]``; its ``Hr`` attribute (1 without one) is the preview
        length, and its ``dt`` attribute, when it has one, must equal ``plant.dt``.
    reference_samples : array_like [T + Hr - 1, p]
        Reference trajectory; ``T`` is inferred from its length.
    x0 : array_like [n]
        Initial true state.
    rng : numpy.random.Generator or int, optional
        Source (or seed) of process noise (``plant.noise_std``) and measurement noise (``measurement_std``). Noise-free
        when omitted.
    cost : StageCost or callable, optional
        Stage cost of ``[x; r_k]`` (only ``cost(x)`` is used); default :func:`default_cost` with ``S``.
    S : array_like [n, p], optional
        Reference-to-state map used by the default cost; ``S = e_1`` (cart position) when omitted.
    measurement_std : float, optional
        Measurement noise std per measured output; ``plant.noise_std`` when omitted.
    measurement : array_like [n_y, n], optional
        Output matrix ``C_y`` of the measured outputs, e.g. ``[[1, 0, 0, 0], [0, 0, 1, 0]]`` for the cart
        position and pole angle of a cart-pole; the full state when omitted.

    Returns
    -------
    Trajectory
    """
    Hr = _check_controller("ctrl", ctrl, plant)
    ref = np.asarray(reference_samples, dtype=float)
    ref = as_array("reference_samples", ref[:, None] if ref.ndim == 1 else ref, (None, None))
    T = ref.shape[0] - Hr + 1
    if T < 1:
        raise ValueError(f"reference_samples must have at least Hr = {Hr} rows (shape [T + Hr - 1, p]), "
                         f"got {ref.shape[0]}")
    x = as_vector("x0", x0, plant.n)
    if rng is not None:
        rng = seeded_rng("rng", rng)
    C_y = None if measurement is None else output_matrix("measurement", measurement, plant.n)
    n_y = plant.n if C_y is None else C_y.shape[0]
    sigma_m = plant.noise_std if measurement_std is None else float(measurement_std)
    if not (np.isfinite(sigma_m) and sigma_m >= 0):
        raise ValueError(f"measurement_std must be non-negative, got {measurement_std}")
    if cost is None:
        cost = default_cost(plant, cart_position_map(plant.n, ref.shape[1]) if S is None
                            else as_array("S", S, (plant.n, ref.shape[1])))
    X, U, C = np.empty((T + 1, plant.n)), np.empty((T, plant.m)), np.empty(T)
    X[0] = x
    reset_controller(ctrl)  # a controller with memory starts each rollout afresh
    for k in range(T):
        y = X[k] if C_y is None else C_y @ X[k]
        if rng is not None:
            y = y + sigma_m * rng.standard_normal(n_y)
        u = np.asarray(ctrl(y, ref[k:k + Hr]), dtype=float)
        if u.size != plant.m:
            raise ValueError(f"the controller returned an input of shape {list(u.shape)} at step {k}; the "
                             f"plant expects u of shape [m] = [{plant.m}]")
        u = np.clip(u.reshape(plant.m), -plant.u_max, plant.u_max)
        if not np.all(np.isfinite(u)):
            raise FloatingPointError(f"controller returned a non-finite input {u} at step {k}")
        U[k] = u
        C[k] = float(cost(np.concatenate([X[k], ref[k]])))
        X[k + 1] = plant.step(X[k], u, rng)
    return Trajectory(X, U, ref[:T].copy(), C, plant.dt)


@dataclass
class EvaluationTable:
    """Average stage cost of several controllers on the same references, initial states and noise.

    Attributes
    ----------
    names : list of str
    costs : ndarray [n_controllers, n_trajectories * repeats]
        Average stage cost of each rollout; the ``repeats`` rollouts of one reference are adjacent.
    T : int
        Rollout length in steps.
    fell : ndarray [n_controllers, n_trajectories * repeats] of bool
        Whether a link angle left ``|theta| <= pi/2`` in that rollout (a dropped pole).
    repeats : int
        Rollouts per reference, each with its own noise (1: one rollout per reference).
    """

    names: list[str]
    costs: np.ndarray
    T: int
    fell: np.ndarray
    trajectories: dict[str, list[Trajectory]] = field(default_factory=dict, repr=False)
    repeats: int = 1

    @property
    def mean(self) -> np.ndarray:
        """Mean average stage cost per controller."""
        return self.costs.mean(axis=1)

    @property
    def stderr(self) -> np.ndarray:
        """Standard error of that mean per controller, over the references (each one's mean over its repeats)."""
        per_reference = self.costs.reshape(len(self.names), -1, self.repeats).mean(axis=2)
        n = per_reference.shape[1]
        return per_reference.std(axis=1, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(len(self.names))

    @property
    def falls(self) -> np.ndarray:
        """Number of rollouts with a dropped pole per controller."""
        return self.fell.sum(axis=1)

    @property
    def fall_rates(self) -> np.ndarray:
        """Fraction of each reference's ``repeats`` rollouts that dropped the pole [n_controllers, n_trajectories].

        Over repeated noise this is the chance of a fall on that reference, which one rollout per reference
        can only show as 0 or 1.
        """
        return self.fell.reshape(len(self.names), -1, self.repeats).mean(axis=2)

    def first_runs(self) -> EvaluationTable:
        """The table of the first rollout of every reference: the single evaluation (``repeats=1``) itself."""
        return EvaluationTable(self.names, self.costs[:, :: self.repeats], self.T, self.fell[:, :: self.repeats],
                               {name: runs[:: self.repeats] for name, runs in self.trajectories.items()})

    def __getitem__(self, name: str) -> float:
        return float(self.mean[self.names.index(name)])

    def to_markdown(self) -> str:
        """The table as Markdown: controller, mean average stage cost, standard error."""
        rows = ["| controller | average stage cost | std. error | falls |", "|---|---|---|---|"]
        n_runs = self.costs.shape[1]
        rows += [f"| {n} | {m:.4f} | {s:.4f} | {f}/{n_runs} |"
                 for n, m, s, f in zip(self.names, self.mean, self.stderr, self.falls)]
        return "\n".join(rows)

    def __str__(self) -> str:
        return self.to_markdown()


def evaluate(controllers: Mapping[str, Controller] | Sequence[Controller], plant: Plant,
             reference: LinearReference, n_trajectories: int, T: int, rng: np.random.Generator,
             cost: StageCost | None = None, *, x0_std: float = 0.1, keep_trajectories: bool = False,
             progress: bool = False, measurement: object = None,
             measurement_std: float | None = None, repeats: int = 1) -> EvaluationTable:
    """Evaluate controllers on the same sampled references, initial states and noise.

    Parameters
    ----------
    controllers : mapping name -> controller, or sequence of controllers
        A sequence is named by ``repr`` (a function by its name); repeated names get ``" #2"``, ``" #3"``, ...
    plant : Plant
    reference : LinearReference
    n_trajectories : int
        Number of sampled references (20 in the paper's Fig. 7).
    T : int
        Rollout length in steps (30 s on the cart-pole: ``round(30 / plant.dt)``).
    rng : numpy.random.Generator or int
        Draws a reference seed, an initial state ``x0 ~ N(0, x0_std^2 I)`` and a noise seed per rollout (an
        int seeds ``default_rng``);
        every controller replays the same noise, and the references do not depend on the controllers' Hr.
    cost : StageCost or callable, optional
        Stage cost of ``[x; r_k]`` (only ``cost(x)`` is used); default :func:`default_cost` with
        ``reference.S``.
    x0_std : float
        Standard deviation of every state's initial value about 0 (upright, cart at the origin).
    keep_trajectories : bool
        Keep every rollout in ``table.trajectories``.
    progress : bool
        Show a progress bar.
    measurement : array_like [n_y, n], optional
        Every controller sees ``y = C_y x + v`` in place of the noisy state (:func:`simulate`).
    measurement_std : float, optional
        Measurement noise std; ``plant.noise_std`` when omitted.
    repeats : int
        Rollouts per reference, from the same initial state: the first with the noise that a single
        evaluation uses (so it reproduces ``repeats=1``), the others with independent noise (children of
        that rollout's noise seed). A fall on one reference and noise draw says little about how likely it is;
        :attr:`EvaluationTable.fall_rates` estimates that chance per reference.

    Returns
    -------
    EvaluationTable
    """
    named = dict(controllers) if isinstance(controllers, Mapping) else _unique_names(controllers)
    if not named:
        raise ValueError("controllers must name at least one controller")
    n_trajectories, T = positive_int("n_trajectories", n_trajectories), positive_int("T", T)
    repeats = positive_int("repeats", repeats)
    rng = seeded_rng("rng", rng)
    x0_std = nonnegative_float("x0_std", x0_std)
    if reference.n != plant.n:
        raise ValueError(f"reference.S maps to {reference.n} states but the plant has n = {plant.n}")
    cost = default_cost(plant, reference.S) if cost is None else cost
    Hrs = {name: _check_controller(f"controllers[{name!r}]", c, plant) for name, c in named.items()}
    Hr_max = max(Hrs.values())
    costs = np.empty((len(named), n_trajectories * repeats))
    fell = np.zeros((len(named), n_trajectories * repeats), dtype=bool)
    kept: dict[str, list[Trajectory]] = {name: [] for name in named}
    for i in tqdm(range(n_trajectories), desc="evaluate", disable=not progress, leave=False):
        ref_seed, seed = (int(s) for s in rng.integers(2**63 - 1, size=2))
        r = reference.sample(T + Hr_max - 1, np.random.default_rng(ref_seed))  # prefix-stable in length
        x0 = x0_std * rng.standard_normal(plant.n)
        noise_seeds = [seed, *np.random.SeedSequence(seed).spawn(repeats - 1)]
        for k, noise_seed in enumerate(noise_seeds):
            for j, (name, c) in enumerate(named.items()):
                traj = simulate(plant, c, r[: T + Hrs[name] - 1], x0, np.random.default_rng(noise_seed), cost=cost,
                                measurement=measurement, measurement_std=measurement_std)
                costs[j, i * repeats + k] = traj.average_cost
                fell[j, i * repeats + k] = plant.fell(traj.x)
                if keep_trajectories:
                    kept[name].append(traj)
    return EvaluationTable(list(named), costs, T, fell, kept if keep_trajectories else {}, repeats)


def _check_controller(name: str, ctrl: object, plant: Plant) -> int:
    """The preview length of ``ctrl`` (1 without an ``Hr``); ``ValueError`` if it was made for another ``dt``."""
    if not callable(ctrl):
        raise TypeError(f"{name} must be callable as ctrl(x, preview) -> u, got {type(ctrl).__name__}")
    dt = getattr(ctrl, "dt", None)
    if is_sample_period(dt) and not np.isclose(float(dt), plant.dt, rtol=1e-9, atol=0.0):
        raise ValueError(f"{name} was designed for dt = {float(dt):g} s, the plant samples at dt = {plant.dt:g} s; "
                         "design it on a model with the plant's sample period")
    return positive_int(f"{name}.Hr", getattr(ctrl, "Hr", 1))


def _unique_names(controllers: Sequence[Controller]) -> dict[str, Controller]:
    """Name each controller by ``repr`` (a function by its ``__name__``), numbering repeated names."""
    named: dict[str, Controller] = {}
    for c in controllers:
        base = c.__name__ if inspect.isfunction(c) else repr(c)
        name, k = base, 1
        while name in named:
            k += 1
            name = f"{base} #{k}"
        named[name] = c
    return named


def tracking_error(traj: Trajectory, plant: Plant, S: Any = None) -> np.ndarray:
    """Tip-minus-reference-point x-distance ``c_tip @ x_k - c_tip @ S r_k`` [T] of a rollout."""
    S = cart_position_map(plant.n, traj.r.shape[1]) if S is None else np.asarray(S, dtype=float)
    c = plant.tracking_output
    return traj.x[:-1] @ c - traj.r @ (S.T @ c)
