r"""Reference governor: a tracker's preview moved toward the true one only as fast as its bounds allow.

A tracker tuned for small errors saturates, and can lose an unstable plant, when the reference starts fast
or far away. The scalar reference governor (Gilbert & Kolmanovsky) feeds the tracker a governed preview
:math:`v_k` in place of the true :math:`r_k`:

.. math::  v_k = \bar v_k + \kappa_k (r_k - \bar v_k), \qquad \bar v_k = A_r v_{k-1}, \quad v_{-1} = 0,

with the largest :math:`\kappa_k \in [0, 1]` for which the closed loop of a linear design model,
:math:`z_{j+1} = (A_{tr} - B_{tr} K) z_j` from :math:`z_0 = [x_k; v_k]`, keeps the input
:math:`|{-K z_j}| \le u_{max}` and the bounded states :math:`|z_j[i]| \le \beta_i` for ``horizon`` steps.
The prediction is linear in :math:`\kappa`, so the admissible set is an interval in closed form. When no
:math:`\kappa` meets every bound (the state alone breaks one), the one with the smallest worst relative
excess is taken. With :math:`\kappa = 1` the tracker sees the true preview: once it has caught up the
governor is inactive until the bounds would bind again.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _io
from ._checks import as_array, positive_int, positive_std
from .estimate import OutputFeedback
from .reference import augmented_state
from .simulate import reset_controller

if TYPE_CHECKING:
    from .lq import LQTracker

__all__ = ["ReferenceGovernor"]

_FALLBACK_GRID = np.linspace(0.0, 1.0, 101)


class ReferenceGovernor:
    """A tracker behind a scalar reference governor: itself a controller ``ctrl(x, preview) -> u``.

    Parameters
    ----------
    controller : callable
        ``controller(x [n], preview [Hr, p]) -> u [m]``, e.g. an :class:`~gptrack_ctrl.lq.LQTracker` or a
        :class:`~gptrack_ctrl.regulator.LearnedTracker`; it is applied to the governed preview. Its ``Hr``
        and ``dt`` are this controller's.
    A_tr : array_like [q, q]
        Design model of the augmented state ``z = [x; r_k; ...; r_{k+Hr-1}]``, ``q = n + p*Hr``; its lower
        right block ``A_r`` predicts the preview (the reference filter's mean).
    B_tr : array_like [q, m]
    K : array_like [m, q]
        Law of the prediction, ``u = -K z`` (the controller's small-signal law).
    n : int
        Plant state dimension.
    bounds : mapping int -> float, optional
        Bound on ``|x_i|`` of the prediction for state ``i``, e.g. ``{2: 0.15, 4: 0.15}`` for the link angles
        of a double cart-pole. Without bounds only the input is governed.
    u_max : float or array_like [m], optional
        Input bound of the prediction; the controller's ``u_max`` when omitted (none: no input bound).
    horizon : int
        Prediction length in steps.

    Attributes
    ----------
    controller, A_tr, B_tr, K, n, horizon, u_max
        As above (``u_max`` as an array [m], or ``None``).
    m, Hr, p, dt
        Input dimension, preview length, reference dimension and sample period (the controller's).
    bound_indices, bound_values : ndarray
        The bounded states and their bounds, in index order.
    kappas : list of float
        The :math:`\\kappa_k` of every step since the last :meth:`reset`.

    Examples
    --------
    >>> import numpy as np
    >>> from gptrack_ctrl import DoubleCartPole, LinearReference, design_lq_tracker
    >>> plant = DoubleCartPole()
    >>> ref = LinearReference.sinusoid(0.8, plant.dt, 0.6, [[1, 0], [0, 1], [0, 0], [0, 0], [0, 0], [0, 0]])
    >>> c = plant.tracking_output
    >>> lq = design_lq_tracker(plant.linearize(), 1, Q=np.outer(c, c), R=5.62e-3, reference=ref, horizon=100,
    ...                        u_max=plant.u_max)
    >>> ctrl = ReferenceGovernor.for_tracker(lq, {2: 0.15, 4: 0.15})
    >>> u = ctrl(np.zeros(6), [[0.0, 1.2]])   # a fast start: the tracker sees a slower one
    >>> 0.0 < ctrl.kappas[0] < 1.0
    True
    """

    def __init__(self, controller: Any, A_tr: object, B_tr: object, K: object, *, n: int,
                 bounds: Mapping[int, float] | None = None, u_max: object = None, horizon: int = 40) -> None:
        if not callable(controller):
            raise TypeError(f"controller must be callable as controller(x, preview) -> u, got "
                            f"{type(controller).__name__}")
        if isinstance(controller, OutputFeedback):
            raise TypeError("a governor predicts from the plant state, and an OutputFeedback is called with the "
                            "measurement: put the governor inside it, OutputFeedback(governor, observer)")
        self.controller = controller
        self.n = positive_int("n", n)
        if getattr(controller, "n", self.n) != self.n:
            raise ValueError(f"the controller acts on n = {controller.n} plant states, the governor got n = {self.n}")
        self.A_tr = as_array("A_tr", A_tr, (None, None))
        q = self.A_tr.shape[0]
        if self.A_tr.shape != (q, q) or q <= self.n:
            raise ValueError(f"A_tr must be square and larger than n = {self.n}, got shape {self.A_tr.shape}")
        self.B_tr = as_array("B_tr", B_tr, (q, None))
        self.m = self.B_tr.shape[1]
        self.K = as_array("K", np.atleast_2d(np.asarray(K, dtype=float)), (self.m, q))
        self.Hr = int(getattr(controller, "Hr", 1))
        if (q - self.n) % self.Hr:
            raise ValueError(f"the preview part of A_tr ({q - self.n} entries) is not Hr = {self.Hr} samples")
        self.p = (q - self.n) // self.Hr
        self.dt = getattr(controller, "dt", None)
        self.horizon = positive_int("horizon", horizon)
        bounds = {} if bounds is None else dict(bounds)
        self.bound_indices = np.array(sorted(bounds), dtype=int)
        if self.bound_indices.size and (self.bound_indices.min() < 0 or self.bound_indices.max() >= self.n):
            raise ValueError(f"bounds must be on states in [0, {self.n}), got indices {self.bound_indices.tolist()}")
        self.bound_values = positive_std("bounds", [bounds[i] for i in self.bound_indices],
                                         self.bound_indices.size) if bounds else np.zeros(0)
        u_max = getattr(controller, "u_max", None) if u_max is None else u_max
        self.u_max = None if u_max is None else positive_std("u_max", u_max, self.m)
        self._rows, self._limits = self._prediction()
        self.reset()

    @classmethod
    def for_tracker(cls, tracker: LQTracker, bounds: Mapping[int, float] | None = None, *, horizon: int = 40,
                    controller: Any = None) -> ReferenceGovernor:
        """The governor of an LQ tracker: its design model, gain and ``u_max`` predict.

        Parameters
        ----------
        tracker : LQTracker
        bounds, horizon
            As for the constructor.
        controller : callable, optional
            The law applied to the governed preview; ``tracker`` itself when omitted.
        """
        return cls(tracker if controller is None else controller, tracker.A_tr, tracker.B_tr, tracker.K,
                   n=tracker.n, bounds=bounds, u_max=tracker.u_max, horizon=horizon)

    def _prediction(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows ``C`` [rows, q] and limits [rows] with ``C z_0`` the bounded quantities over the horizon."""
        Phi = self.A_tr - self.B_tr @ self.K
        rows, limits, P = [], [], np.eye(self.A_tr.shape[0])
        for _ in range(self.horizon):
            if self.u_max is not None:
                rows.append(-self.K @ P)
                limits.append(self.u_max)
            rows.append(P[self.bound_indices])
            limits.append(self.bound_values)
            P = Phi @ P
        return np.vstack(rows), np.concatenate(limits)

    @property
    def kappa(self) -> float:
        """The last step's :math:`\\kappa` (NaN before the first step)."""
        return self.kappas[-1] if self.kappas else float("nan")

    def reset(self) -> None:
        """Start afresh: the governed preview from rest, and the controller's :meth:`reset` if it has one."""
        self._v: np.ndarray | None = None
        self.kappas: list[float] = []
        reset_controller(self.controller)

    def governed_preview(self, x: object, preview: object) -> np.ndarray:
        """The preview [Hr, p] the controller sees at state ``x`` [n] for the true ``preview`` [Hr, p].

        Advances the governor by one step (the next call predicts from this one's result).
        """
        z = augmented_state(x, preview, self.n, self.p, self.Hr)
        x, r = z[: self.n], z[self.n:]
        prior = np.zeros_like(r) if self._v is None else self.A_tr[self.n:, self.n:] @ self._v
        a = self._rows @ np.concatenate([x, prior])
        b = self._rows[:, self.n:] @ (r - prior)
        kappa = self._largest_kappa(a, b)
        self.kappas.append(kappa)
        self._v = prior + kappa * (r - prior)
        return self._v.reshape(self.Hr, self.p)

    def _largest_kappa(self, a: np.ndarray, b: np.ndarray) -> float:
        """Largest ``kappa`` in [0, 1] with ``|a + kappa b| <= limits``, else the least worst relative excess."""
        L = self._limits
        moves = np.abs(b) > 1e-12 * np.maximum(L, 1.0)
        ends = np.stack([(-L - a)[moves] / b[moves], (L - a)[moves] / b[moves]])
        lo = max(0.0, float(ends.min(axis=0).max(initial=0.0)))
        hi = min(1.0, float(ends.max(axis=0).min(initial=1.0)))
        if lo <= hi:  # rows that kappa cannot move are left out: no kappa changes them
            return hi
        excess = (np.abs(a[:, None] + b[:, None] * _FALLBACK_GRID) / L[:, None]).max(axis=0)
        return float(_FALLBACK_GRID[np.flatnonzero(excess <= excess.min() + 1e-12)[-1]])

    def __call__(self, x: object, preview: object) -> np.ndarray:
        """Input ``u`` [m]: the controller's at ``x`` [n] for the governed preview (:meth:`governed_preview`)."""
        return np.atleast_1d(np.asarray(self.controller(x, self.governed_preview(x, preview)), dtype=float))

    def __repr__(self) -> str:
        bounds = dict(zip(self.bound_indices.tolist(), self.bound_values.tolist()))
        return f"ReferenceGovernor({self.controller!r}, bounds={bounds}, horizon={self.horizon})"

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write the governor and its controller to ``path`` (``.npz`` + JSON metadata, no pickle)."""
        return _io.save(path, *self._saved())

    def _saved(self) -> tuple[str, dict[str, np.ndarray], dict[str, Any]]:
        c_arrays, c_meta = _io.nest("controller", self.controller)
        arrays = {"A_tr": self.A_tr, "B_tr": self.B_tr, "K": self.K, "bound_indices": self.bound_indices,
                  "bound_values": self.bound_values, **c_arrays}
        meta = {"controller": c_meta, "n": self.n, "horizon": self.horizon,
                "u_max": None if self.u_max is None else self.u_max.tolist()}
        return "ReferenceGovernor", arrays, meta

    @classmethod
    def load(cls, path: str | Path) -> ReferenceGovernor:
        """Read a governor written by :meth:`save` (``path`` with or without ``.npz``)."""
        return _io.load_as(cls, path, "ReferenceGovernor")

    @classmethod
    def _from_saved(cls, path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> ReferenceGovernor:
        _io.require(path, arrays, meta, ("A_tr", "B_tr", "K", "bound_indices", "bound_values"),
                    ("controller", "n", "horizon", "u_max"))
        controller = _io.unnest(path, "controller", arrays, meta)
        bounds = dict(zip(arrays["bound_indices"].tolist(), arrays["bound_values"].tolist()))
        return cls(controller, arrays["A_tr"], arrays["B_tr"], arrays["K"], n=meta["n"], bounds=bounds,
                   u_max=meta["u_max"], horizon=meta["horizon"])
