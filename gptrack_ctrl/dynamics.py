r"""GP dynamics model: training pairs from rollouts, ``(x_k, u_k) -> x_{k+1} - x_k``.

The model is :math:`x_{k+1} = x_k + \Delta(P_x x_k, u_k) + w_k` with one GP per state (output ``a`` of the
:class:`~gptrack_ctrl.gp.GPModel`) and the GP noise variances as the dynamics noise ``w_k``
(``noise_var``). The GP sees the states ``state_inputs`` (all by default): a cart's position, on which the
dynamics do not depend, can be left out, so that what is learned in one place of the track holds in every
other. The propagation (``propagate.py``) uses :attr:`DynamicsModel.factors` with
:func:`gptrack_ctrl.gp.moments` on the joint Gaussian of ``(x, u)`` and then forms ``x' = x + Delta``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import control
import jax
import jax.numpy as jnp
import numpy as np

from . import _io
from ._checks import as_array, as_vector, state_indices
from ._numpy_api import float64
from .gp import DEFAULT_BUCKET, GPFactors, GPModel, predict_latent

__all__ = ["DynamicsModel", "training_pairs"]


def _as_list(name: str, value: object) -> list[object]:
    if isinstance(value, np.ndarray) and value.ndim == 2:
        return [value]
    if isinstance(value, Sequence) or isinstance(value, np.ndarray):
        return list(value)
    raise TypeError(f"{name} must be a list of arrays (one per rollout) or a single 2-D array")


def training_pairs(states_list: object, inputs_list: object) -> tuple[np.ndarray, np.ndarray]:
    """Stack rollouts into GP training pairs.

    Parameters
    ----------
    states_list : list of array_like [T_i + 1, n] (or one array)
        State sequences ``x_0 .. x_T`` of each rollout.
    inputs_list : list of array_like [T_i, m] (or one array)
        Input sequences ``u_0 .. u_{T-1}`` (a 1-D array is taken as ``m = 1``).

    Returns
    -------
    X : ndarray [sum T_i, n + m]
        ``(x_k, u_k)``.
    Y : ndarray [sum T_i, n]
        ``x_{k+1} - x_k``.
    """
    states = _as_list("states_list", states_list)
    inputs = _as_list("inputs_list", inputs_list)
    if len(states) != len(inputs) or not states:
        raise ValueError(f"states_list and inputs_list need the same, non-zero number of rollouts, got "
                         f"{len(states)} and {len(inputs)}")
    Xs, Ys = [], []
    n = m = None
    for i, (xs, us) in enumerate(zip(states, inputs)):
        xs = as_array(f"states_list[{i}]", xs, (None, n))
        us = np.asarray(us, dtype=float)
        us = us[:, None] if us.ndim == 1 else us
        us = as_array(f"inputs_list[{i}]", us, (xs.shape[0] - 1, m))
        n, m = xs.shape[1], us.shape[1]
        Xs.append(np.column_stack([xs[:-1], us]))
        Ys.append(xs[1:] - xs[:-1])
    return np.concatenate(Xs), np.concatenate(Ys)


class DynamicsModel:
    """GP model of the one-step state change of a plant with ``n`` states and ``m`` inputs.

    Parameters
    ----------
    gp : GPModel
        Trained on inputs ``(x, u)`` [n + m] and targets ``x' - x`` [n].
    n, m : int
        State and input dimensions (``gp.E == n``).
    state_inputs : sequence of int, optional
        Indices of the states the GP sees (all ``n`` when omitted); ``gp.D == len(state_inputs) + m``.

    Attributes
    ----------
    n, m : int
    gp : GPModel
    noise_var : ndarray [n]
        Dynamics noise variance of ``x'`` per state (the GP noise variances).
    """

    def __init__(self, gp: GPModel, n: int, m: int, state_inputs: Sequence[int] | None = None) -> None:
        if not isinstance(gp, GPModel):
            raise TypeError(f"gp must be a GPModel, got {type(gp).__name__}")
        self.state_inputs = _state_inputs(state_inputs, int(n))
        d = len(self.state_inputs) + m
        if gp.E != n or gp.D != d:
            raise ValueError(f"gp must map {len(self.state_inputs)} states + {m} inputs = {d} inputs to [n] = "
                             f"{n} outputs, got D={gp.D}, E={gp.E}")
        self.gp, self.n, self.m = gp, int(n), int(m)

    @classmethod
    def fit(cls, states_list: object, inputs_list: object, *, restarts: int = 2,
            rng: np.random.Generator | None = None, maxiter: int = 300, verbose: bool = False,
            bucket: int = DEFAULT_BUCKET, init: DynamicsModel | None = None,
            state_inputs: Sequence[int] | None = None, inducing: int | None = None,
            optimize_inducing: bool = False) -> DynamicsModel:
        """Build the training pairs of the rollouts and train the GP (see :meth:`GPModel.fit`).

        Parameters
        ----------
        states_list : list of array_like [T_i + 1, n]
        inputs_list : list of array_like [T_i, m]
        restarts, rng, maxiter, verbose, bucket
            Passed to :meth:`GPModel.fit`.
        init : DynamicsModel, optional
            Warm start from a previous model's hyperparameters.
        state_inputs : sequence of int, optional
            Indices of the states the GP sees (all by default).
        inducing : int, optional
            Train the FITC sparse GP with this many inducing inputs drawn from the pairs (exact GP when
            omitted, or when there are no more pairs than that).
        optimize_inducing : bool
            Optimise those inducing inputs with the hyperparameters (see :meth:`GPModel.fit`).
        """
        X, Y = training_pairs(states_list, inputs_list)
        n = Y.shape[1]
        m = X.shape[1] - n
        columns = _gp_columns(_state_inputs(state_inputs, n), n, m)
        sparse = inducing is not None and len(X) > inducing
        gp = GPModel.fit(X[:, columns], Y, restarts=restarts, rng=rng, maxiter=maxiter, verbose=verbose,
                         bucket=bucket, init=None if init is None else init.gp,
                         inducing=inducing if sparse else None, optimize_inducing=optimize_inducing and sparse)
        return cls(gp, n, m, state_inputs)

    from_rollouts = fit

    @property
    def noise_var(self) -> np.ndarray:
        """Dynamics noise variances [n] (GP noise variances)."""
        return self.gp.noise_var

    @property
    def input_map(self) -> np.ndarray:
        """Selection matrix ``P`` [gp.D, n + m] with ``gp input = P (x, u)``."""
        return np.eye(self.n + self.m)[_gp_columns(self.state_inputs, self.n, self.m)]

    @property
    def factors(self) -> GPFactors:
        """Padded :class:`~gptrack_ctrl.gp.GPFactors` for :func:`gptrack_ctrl.gp.moments`."""
        return self.gp.factors

    def predict(self, x: object, u: object) -> tuple[np.ndarray, np.ndarray]:
        """Predicted next state for deterministic ``(x, u)``.

        Parameters
        ----------
        x : array_like [n] or [N*, n]
        u : array_like [m] or [N*, m]

        Returns
        -------
        mean : ndarray, like ``x``
            ``x + E[Delta]``.
        var : ndarray, like ``x``
            Latent variance of ``Delta`` plus the dynamics noise variance.
        """
        single = np.ndim(x) == 1
        x = as_array("x", np.atleast_2d(np.asarray(x, dtype=float)), (None, self.n))
        u = as_array("u", np.atleast_2d(np.asarray(u, dtype=float)), (x.shape[0], self.m))
        mu, var = self.gp.predict(np.column_stack([x[:, self.state_inputs], u]))
        mean, var = x + mu, var + self.noise_var
        return (mean[0], var[0]) if single else (mean, var)

    def mean_step(self, x: object, u: object) -> np.ndarray:
        r"""The GP mean next state :math:`x + \mu(P (x, u))` [n] for one state ``x`` [n] and input ``u`` [m].

        The learner's own transition model, with no plant: e.g. the ``step`` of an
        :class:`~gptrack_ctrl.estimate.UnscentedObserver` for a learned tracker.
        """
        return self.predict(as_vector("x", x, self.n), as_vector("u", u, self.m))[0]

    def linearize(self, x_eq: object = None, u_eq: object = None, dt: float | bool = True) -> control.StateSpace:
        r"""Discrete linear model of the GP mean dynamics about ``(x_eq, u_eq)`` (upright, zero input by default).

        :math:`x' \approx x_{eq} + \mu(x_{eq}, u_{eq}) + A (x - x_{eq}) + B (u - u_{eq})` with
        :math:`A = I + \partial\mu/\partial x` and :math:`B = \partial\mu/\partial u`, the exact Jacobians of
        the posterior mean :math:`\mu` of ``x' - x`` (JAX). This is the learner's own linearisation: it uses the
        data, never the plant.

        Parameters
        ----------
        x_eq : array_like [n], optional
        u_eq : array_like [m], optional
        dt : float or True
            Sample period for the returned system (``True``: discrete, unspecified).

        Returns
        -------
        control.StateSpace
            ``(A, B, I, 0)``, discrete.
        """
        x_eq = np.zeros(self.n) if x_eq is None else as_vector("x_eq", x_eq, self.n)
        u_eq = np.zeros(self.m) if u_eq is None else as_vector("u_eq", u_eq, self.m)
        P = self.input_map
        with float64():
            factors = self.gp.factors
            J = jax.jacobian(lambda z: predict_latent(factors, z[None])[0][0])(jnp.asarray(P @ np.r_[x_eq, u_eq]))
            J = np.asarray(J) @ P                                    # [n, n + m]
        A, B = np.eye(self.n) + J[:, :self.n], J[:, self.n:]
        return control.ss(A, B, np.eye(self.n), np.zeros((self.n, self.m)), dt)

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz`` + JSON metadata, no pickle)."""
        return _io.save(path, *self._saved())

    def _saved(self) -> tuple[str, dict[str, np.ndarray], dict[str, object]]:
        meta = {**self.gp._meta(), "n": self.n, "m": self.m, "state_inputs": self.state_inputs.tolist()}
        return "DynamicsModel", self.gp._arrays(), meta

    @classmethod
    def load(cls, path: str | Path) -> DynamicsModel:
        """Read a model written by :meth:`save`."""
        return _io.load_as(cls, path, "DynamicsModel")

    @classmethod
    def _from_saved(cls, path: Path, data: dict[str, np.ndarray], meta: dict[str, object]) -> DynamicsModel:
        _io.require(path, data, meta, ("X", "Y", "lengthscales", "signal_std", "noise_std"), ("bucket", "n", "m"))
        return cls(GPModel._from_arrays(data, meta), int(meta["n"]), int(meta["m"]), meta.get("state_inputs"))

    def __repr__(self) -> str:
        return f"DynamicsModel(n={self.n}, m={self.m}, state_inputs={self.state_inputs.tolist()}, N={self.gp.N})"


def _state_inputs(state_inputs: Sequence[int] | None, n: int) -> np.ndarray:
    """Checked, sorted state indices fed to the GP (all ``n`` states when ``None``)."""
    if state_inputs is None:
        return np.arange(n)
    idx = np.asarray(state_inputs)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"state_inputs must be a non-empty sequence of state indices, got {state_inputs!r}")
    return state_indices("state_inputs", idx, n)


def _gp_columns(state_inputs: np.ndarray, n: int, m: int) -> np.ndarray:
    """Columns of ``(x, u)`` [n + m] that the GP sees: the chosen states, then every input."""
    return np.concatenate([state_inputs, n + np.arange(m)])
