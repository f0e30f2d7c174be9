r"""State estimators for output feedback: trackers that see only the measured outputs.

The plant and its measurement are modelled as

.. math::
    x_{k+1} = f(x_k, u_k) + w_k, \qquad y_k = C_y x_k + v_k, \qquad
    w_k \sim N(0, Q), \quad v_k \sim N(0, R),

with :math:`Q = \mathrm{diag}(\sigma_w^2)` (``process_std``) and :math:`R = \mathrm{diag}(\sigma_v^2)`
(``measurement_std``). An observer keeps the Gaussian belief :math:`N(\hat x, P)` over the state. The
initial belief is :math:`N(0, \sigma_0^2 I)` (``x0_std = 0.1``), the learner's own belief about the start
state. Each sample period :class:`OutputFeedback` runs the current-estimator cycle:

1. update with :math:`y_k`: :math:`\hat x_{k|k} = \hat x_{k|k-1} + K_k (y_k - C_y \hat x_{k|k-1})`;
2. act on the estimate: :math:`u_k = \mathrm{sat}(\mathrm{ctrl}(\hat x_{k|k}, \text{preview}))`;
3. predict with the applied input: :math:`\hat x_{k+1|k} = f(\hat x_{k|k}, u_k)`.

:class:`KalmanObserver` is filterpy's ``KalmanFilter`` on a discrete linear model (e.g.
``plant.linearize()``); :class:`UnscentedObserver` is filterpy's ``UnscentedKalmanFilter`` on any transition
``step(x, u) -> x'``, such as a plant's ``step`` or a learned model's
:meth:`~gptrack_ctrl.dynamics.DynamicsModel.mean_step` (so that a learned loop uses no plant model).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import control
import numpy as np
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from . import _io
from ._checks import as_array, as_vector, is_sample_period, output_matrix, positive_std, state_indices
from .dynamics import DynamicsModel
from .simulate import reset_controller

__all__ = ["KalmanObserver", "OutputFeedback", "UnscentedObserver"]

Step = Callable[[np.ndarray, np.ndarray], np.ndarray]


class _Observer:
    """The Gaussian belief over the state, kept by a filterpy filter ``self.filter``; shared checks."""

    filter: Any
    dt: float | bool | None = None

    def __init__(self, C_y: object, n: int, measurement_std: object, process_std: object, x0_std: float) -> None:
        self.C_y = output_matrix("C_y", C_y, n)
        self.n, self.n_y = n, self.C_y.shape[0]
        self.measurement_std = positive_std("measurement_std", measurement_std, self.n_y)
        if process_std is None:
            if np.ndim(measurement_std) != 0:
                raise ValueError("process_std is required when measurement_std is a vector")
            process_std = measurement_std
        self.process_std = positive_std("process_std", process_std, n)
        self.x0_std = float(positive_std("x0_std", x0_std, 1)[0])

    @property
    def Q(self) -> np.ndarray:
        """Process noise covariance ``diag(process_std^2)`` [n, n]."""
        return np.diag(self.process_std**2)

    @property
    def R(self) -> np.ndarray:
        """Measurement noise covariance ``diag(measurement_std^2)`` [n_y, n_y]."""
        return np.diag(self.measurement_std**2)

    @property
    def x(self) -> np.ndarray:
        """The current state estimate [n]."""
        return np.array(self.filter.x, dtype=float).reshape(self.n)

    @property
    def P(self) -> np.ndarray:
        """The covariance [n, n] of the current estimate."""
        return np.array(self.filter.P, dtype=float)

    def reset(self, x0_mean: object = None) -> None:
        """Restart from the initial belief ``N(x0_mean, x0_std^2 I)`` (``x0_mean = 0`` when omitted)."""
        self.filter.x = np.zeros(self.n) if x0_mean is None else as_vector("x0_mean", x0_mean, self.n).copy()
        self.filter.P = self.x0_std**2 * np.eye(self.n)

    def update(self, y: object) -> np.ndarray:
        """Condition the belief on the measurement ``y`` [n_y]; returns the estimate ``x_{k|k}`` [n]."""
        self.filter.update(as_vector("y", y, self.n_y))
        self.filter.P = 0.5 * (self.filter.P + self.filter.P.T)
        return self.x

    def _noise_arrays(self) -> dict[str, np.ndarray]:
        return {"C_y": self.C_y, "measurement_std": self.measurement_std, "process_std": self.process_std}


class KalmanObserver(_Observer):
    r"""Kalman filter on a discrete linear model, :math:`x_{k+1} = A x_k + B u_k + w_k`, :math:`y_k = C_y x_k + v_k`.

    filterpy's ``KalmanFilter`` with ``F = A``, ``B``, ``H = C_y``, ``Q`` and ``R``: a time-varying gain
    :math:`K_k = P_{k|k-1} C_y^T (C_y P_{k|k-1} C_y^T + R)^{-1}` that converges to the steady-state gain of
    the filter Riccati equation. The model is the linear one about the point of ``sys`` (upright and
    zero input for ``plant.linearize()``).

    Parameters
    ----------
    sys : control.StateSpace
        Discrete linear model; only ``A`` [n, n] and ``B`` [n, m] are used.
    C_y : array_like [n_y, n]
        Measured outputs.
    measurement_std : float or array_like [n_y]
        Measurement noise std (positive).
    process_std : float or array_like [n], optional
        Process noise std per state and step; ``measurement_std`` (a scalar) when omitted.
    x0_std : float
        Std of the initial belief ``N(0, x0_std^2 I)``.

    Attributes
    ----------
    filter : filterpy.kalman.KalmanFilter
    A, B, C_y, Q, R, x, P, dt
        The model, the noise covariances, the current estimate and its covariance, and ``sys.dt``.

    Examples
    --------
    >>> import numpy as np
    >>> from gptrack_ctrl import CartPole
    >>> plant = CartPole()
    >>> kf = KalmanObserver(plant.linearize(), [[1, 0, 0, 0], [0, 0, 1, 0]], measurement_std=0.01)
    >>> kf.update([0.1, 0.0]).shape
    (4,)
    >>> kf.predict([0.0])
    """

    def __init__(self, sys: control.StateSpace, C_y: object, *, measurement_std: object,
                 process_std: object = None, x0_std: float = 0.1) -> None:
        if not isinstance(sys, control.StateSpace) or not control.isdtime(sys, strict=True):
            raise TypeError(f"sys must be a discrete-time control.StateSpace, got {type(sys).__name__}")
        n, m = sys.nstates, sys.ninputs
        super().__init__(C_y, n, measurement_std, process_std, x0_std)
        self.A, self.B = as_array("sys.A", sys.A, (n, n)), as_array("sys.B", sys.B, (n, m))
        self.m, self.dt = m, sys.dt
        self.filter = KalmanFilter(dim_x=n, dim_z=self.n_y, dim_u=m)
        self.filter.F, self.filter.B, self.filter.H = self.A.copy(), self.B.copy(), self.C_y.copy()
        self.filter.Q, self.filter.R = self.Q, self.R
        self.reset()

    def predict(self, u: object) -> None:
        """Propagate the belief one step with the applied input ``u`` [m]."""
        self.filter.predict(u=as_vector("u", u, self.m))

    def __repr__(self) -> str:
        return f"KalmanObserver(n={self.n}, n_y={self.n_y}, m={self.m})"

    def _saved(self) -> tuple[str, dict[str, np.ndarray], dict[str, Any]]:
        dt = self.dt if isinstance(self.dt, (bool, type(None))) else float(self.dt)
        return "KalmanObserver", {"A": self.A, "B": self.B, **self._noise_arrays()}, {"x0_std": self.x0_std, "dt": dt}

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz`` appended if missing): arrays + JSON metadata, no pickle."""
        return _io.save(path, *self._saved())

    @classmethod
    def load(cls, path: str | Path) -> KalmanObserver:
        """Read an observer written by :meth:`save`."""
        return _io.load_as(cls, path, "KalmanObserver")

    @classmethod
    def _from_saved(cls, path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> KalmanObserver:
        _io.require(path, arrays, meta, ("A", "B", "C_y", "measurement_std", "process_std"), ("x0_std", "dt"))
        A, B = arrays["A"], arrays["B"]
        sys = control.ss(A, B, np.eye(len(A)), np.zeros((len(A), B.shape[1])), meta["dt"])
        return cls(sys, arrays["C_y"], measurement_std=arrays["measurement_std"],
                   process_std=arrays["process_std"], x0_std=meta["x0_std"])


class UnscentedObserver(_Observer):
    r"""Unscented Kalman filter on any transition ``x_{k+1} = step(x_k, u_k) + w_k``, ``y_k = C_y x_k + v_k``.

    filterpy's ``UnscentedKalmanFilter`` with van der Merwe's scaled sigma points (``alpha``, ``beta``,
    ``kappa``; the defaults ``1, 2, 3 - n`` put the points at :math:`\pm\sqrt{3}` standard deviations, which
    matches the fourth moment of a Gaussian). The states listed in ``angles`` live on the circle: the mean of
    sigma points is :math:`c + \sum_i W_i\, \mathrm{wrap}(\chi_i - c)` about the central point :math:`c`
    (so the estimate stays on the branch of its angle), and every state or output residual is wrapped to
    :math:`[-\pi, \pi)`. An output row of ``C_y`` that selects one angle state is an angle.

    Parameters
    ----------
    step : callable
        ``step(x [n], u [m]) -> x' [n]``: e.g. ``plant.step`` (noise-free) or ``model.mean_step`` of a
        :class:`~gptrack_ctrl.dynamics.DynamicsModel`.
    C_y : array_like [n_y, n]
        Measured outputs.
    measurement_std : float or array_like [n_y]
    process_std : float or array_like [n], optional
        As for :class:`KalmanObserver`.
    x0_std : float
        Std of the initial belief ``N(0, x0_std^2 I)``.
    angles : sequence of int
        Indices of the angle states (e.g. ``plant.angle_indices``).
    alpha, beta : float
        Spread and prior-knowledge parameters of the sigma points.
    kappa : float, optional
        Secondary spread parameter; ``3 - n`` when omitted.

    Attributes
    ----------
    filter : filterpy.kalman.UnscentedKalmanFilter
    step, C_y, Q, R, x, P, angles
    """

    def __init__(self, step: Step, C_y: object, *, measurement_std: object, process_std: object = None,
                 x0_std: float = 0.1, angles: Sequence[int] = (), alpha: float = 1.0, beta: float = 2.0,
                 kappa: float | None = None) -> None:
        if not callable(step):
            raise TypeError(f"step must be callable as step(x, u) -> x', got {type(step).__name__}")
        C = as_array("C_y", C_y)
        n = C.shape[-1] if C.ndim in (1, 2) else 0
        super().__init__(C, n, measurement_std, process_std, x0_std)
        self.step, self.angles = step, state_indices("angles", angles, n)
        unit = (np.count_nonzero(self.C_y, axis=1) == 1) & np.isclose(self.C_y.max(axis=1), 1.0)
        self.output_angles = np.array([i for i in range(self.n_y)
                                       if unit[i] and int(np.argmax(self.C_y[i])) in self.angles], dtype=int)
        self.alpha, self.beta = float(alpha), float(beta)
        self.kappa = 3.0 - n if kappa is None else float(kappa)
        self.points = MerweScaledSigmaPoints(n, self.alpha, self.beta, self.kappa)
        circle = self.angles.size > 0
        self.filter = UnscentedKalmanFilter(
            n, self.n_y, None, lambda x: self.C_y @ x, lambda x, dt, u: self._transition(x, u),
            self.points, x_mean_fn=self._mean_x if circle else None, residual_x=self._residual_x if circle else None,
            z_mean_fn=self._mean_z if self.output_angles.size else None,
            residual_z=self._residual_z if self.output_angles.size else None)
        self.filter.Q, self.filter.R = self.Q, self.R
        self.reset()

    def _transition(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``step(x, u)`` of one sigma point, checked to be a next state [n]."""
        x_next = np.asarray(self.step(x, u), dtype=float)
        if x_next.shape != (self.n,):
            raise ValueError(f"step(x, u) must return the next state [{self.n}] for a state [{self.n}] (the "
                             f"observer's n, from C_y), got shape {list(x_next.shape)}")
        return x_next

    def reset(self, x0_mean: object = None) -> None:
        """Restart from the initial belief ``N(x0_mean, x0_std^2 I)`` (``x0_mean = 0`` when omitted)."""
        super().reset(x0_mean)
        self.filter.sigmas_f = self.points.sigma_points(self.filter.x, self.filter.P)  # the update's prior

    def predict(self, u: object) -> None:
        """Propagate the belief one step with the applied input ``u``."""
        self.filter.predict(u=np.atleast_1d(np.asarray(u, dtype=float)))

    # ------------------------------------------------------------------ angles on the circle
    @staticmethod
    def _circular_mean(sigmas: np.ndarray, Wm: np.ndarray, idx: np.ndarray) -> np.ndarray:
        mean = Wm @ sigmas
        centre = sigmas[0, idx]
        mean[idx] = centre + Wm @ _wrap(sigmas[:, idx] - centre)
        return mean

    def _mean_x(self, sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        return self._circular_mean(sigmas, Wm, self.angles)

    def _mean_z(self, sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        return self._circular_mean(sigmas, Wm, self.output_angles)

    def _residual_x(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = np.subtract(a, b)
        d[self.angles] = _wrap(d[self.angles])
        return d

    def _residual_z(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = np.subtract(a, b)
        d[self.output_angles] = _wrap(d[self.output_angles])
        return d

    def __repr__(self) -> str:
        return f"UnscentedObserver({getattr(self.step, '__qualname__', self.step)!r}, n={self.n}, n_y={self.n_y})"

    # ------------------------------------------------------------------ persistence
    def _model(self) -> DynamicsModel | None:
        """The DynamicsModel whose ``mean_step`` is the transition, if it is one."""
        owner = getattr(self.step, "__self__", None)
        is_mean_step = getattr(self.step, "__func__", None) is DynamicsModel.mean_step
        return owner if isinstance(owner, DynamicsModel) and is_mean_step else None

    def _saved(self) -> tuple[str, dict[str, np.ndarray], dict[str, Any]]:
        arrays = self._noise_arrays()
        meta: dict[str, Any] = {"x0_std": self.x0_std, "angles": self.angles.tolist(), "alpha": self.alpha,
                                "beta": self.beta, "kappa": self.kappa, "step": repr(self.step)}
        model = self._model()
        if model is not None:
            model_arrays, meta["model"] = _io.nest("model", model)
            arrays.update(model_arrays)
        return "UnscentedObserver", arrays, meta

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz`` appended if missing): arrays + JSON metadata, no pickle.

        A transition that is a :class:`~gptrack_ctrl.dynamics.DynamicsModel`'s ``mean_step`` is saved with
        its model. Any other ``step`` is code, which is not saved: give it back to :meth:`load`.
        """
        return _io.save(path, *self._saved())

    @classmethod
    def load(cls, path: str | Path, step: Step | None = None) -> UnscentedObserver:
        """Read an observer written by :meth:`save`; ``step`` is required unless a model was saved with it."""
        return _io.load_as(cls, path, "UnscentedObserver", step)

    @classmethod
    def _from_saved(cls, path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any],
                    step: Step | None = None) -> UnscentedObserver:
        _io.require(path, arrays, meta, ("C_y", "measurement_std", "process_std"),
                    ("x0_std", "angles", "alpha", "beta", "kappa", "step"))
        if step is None:
            if "model" not in meta:
                raise ValueError(f"{path}: the observer's transition {meta['step']} is code and was not saved; "
                                 "pass it back, e.g. load(path, step=plant.step)")
            step = _io.unnest(path, "model", arrays, meta).mean_step
        return cls(step, arrays["C_y"], measurement_std=arrays["measurement_std"],
                   process_std=arrays["process_std"], x0_std=meta["x0_std"], angles=meta["angles"],
                   alpha=meta["alpha"], beta=meta["beta"], kappa=meta["kappa"])


class OutputFeedback:
    """A state-feedback tracker on an observer's estimate: itself a controller ``ctrl(y, preview) -> u``.

    Each call updates the observer with the measurement ``y``, applies ``controller`` to the estimate
    ``x_{k|k}`` and the preview, clips the input to ``±u_max`` and predicts the observer forward with it.
    :func:`~gptrack_ctrl.simulate.simulate` calls :meth:`reset` before every rollout.

    Parameters
    ----------
    controller : LQTracker, LearnedTracker or any state-feedback controller
        ``controller(x [n], preview [Hr, p]) -> u [m]``; its ``Hr`` and ``dt`` are this controller's.
    observer : KalmanObserver or UnscentedObserver
        With the same state dimension ``n``.
    u_max : float or array_like [m], optional
        Input bound of the prediction; the controller's ``u_max`` when omitted (none: the input as computed).

    Examples
    --------
    >>> import numpy as np
    >>> from gptrack_ctrl import CartPole, LinearReference, cart_position_map, design_lq_tracker
    >>> plant = CartPole()
    >>> ref = LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n))
    >>> c = plant.tracking_output
    >>> lq = design_lq_tracker(plant.linearize(), 3, Q=np.outer(c, c), R=2e-3, reference=ref, horizon=20,
    ...                        u_max=plant.u_max)
    >>> C_y = [[1, 0, 0, 0], [0, 0, 1, 0]]                        # cart position and pole angle
    >>> ctrl = OutputFeedback(lq, KalmanObserver(plant.linearize(), C_y, measurement_std=0.01))
    >>> ctrl(np.array([0.0, 0.05]), np.zeros((3, 1))).shape
    (1,)
    """

    def __init__(self, controller: Any, observer: _Observer, *, u_max: object = None) -> None:
        if not callable(controller):
            raise TypeError(f"controller must be callable as controller(x, preview) -> u, got "
                            f"{type(controller).__name__}")
        if not isinstance(observer, _Observer):
            raise TypeError(f"observer must be a KalmanObserver or an UnscentedObserver, got {type(observer).__name__}")
        n = getattr(controller, "n", observer.n)
        if n != observer.n:
            raise ValueError(f"the controller acts on n = {n} states, the observer estimates n = {observer.n}")
        self.controller, self.observer = controller, observer
        self.Hr = int(getattr(controller, "Hr", 1))
        self.dt = getattr(controller, "dt", None)
        if (is_sample_period(self.dt) and is_sample_period(observer.dt)
                and not np.isclose(float(self.dt), float(observer.dt))):
            raise ValueError(f"the controller has dt = {self.dt} s, the observer's model dt = {observer.dt} s")
        u_max = getattr(controller, "u_max", None) if u_max is None else u_max
        self.u_max = None if u_max is None else positive_std("u_max", u_max, np.size(u_max))

    @property
    def estimate(self) -> np.ndarray:
        """The observer's current state estimate [n]."""
        return self.observer.x

    def reset(self, x0_mean: object = None) -> None:
        """Restart the observer from its initial belief (mean ``x0_mean``, 0 when omitted), and the controller."""
        self.observer.reset(x0_mean)
        reset_controller(self.controller)

    def __call__(self, y: object, preview: object) -> np.ndarray:
        """Input ``u`` [m] for the measurement ``y`` [n_y] and the preview [Hr, p]."""
        if np.shape(y) != (self.observer.n_y,) and np.size(y) == self.observer.n:
            raise ValueError(f"OutputFeedback got {self.observer.n} values, the plant state, where its observer "
                             f"takes the measurement y [{self.observer.n_y}]: run it with measurement=C_y "
                             "(simulate, evaluate)")
        x_hat = self.observer.update(y)
        u = np.atleast_1d(np.asarray(self.controller(x_hat, preview), dtype=float))
        if self.u_max is not None:
            u = np.clip(u, -self.u_max, self.u_max)
        self.observer.predict(u)
        return u

    def __repr__(self) -> str:
        return f"OutputFeedback({self.controller!r}, {self.observer!r})"

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write the controller and the observer to ``path`` (``.npz`` + JSON metadata, no pickle).

        The controller must save (an :class:`~gptrack_ctrl.lq.LQTracker` or a
        :class:`~gptrack_ctrl.regulator.LearnedTracker`); see :meth:`UnscentedObserver.save` for its step.
        """
        c_arrays, c_meta = _io.nest("controller", self.controller)
        o_arrays, o_meta = _io.nest("observer", self.observer)
        meta = {"controller": c_meta, "observer": o_meta,
                "u_max": None if self.u_max is None else self.u_max.tolist()}
        return _io.save(path, "OutputFeedback", {**c_arrays, **o_arrays}, meta)

    @classmethod
    def load(cls, path: str | Path, step: Step | None = None) -> OutputFeedback:
        """Read a controller written by :meth:`save`; ``step`` as for :meth:`UnscentedObserver.load`."""
        arrays, meta = _io.read(path, "OutputFeedback")
        path = _io.resolve(path)
        _io.require(path, arrays, meta, (), ("controller", "observer", "u_max"))
        controller = _io.unnest(path, "controller", arrays, meta)
        observer = _io.unnest(path, "observer", arrays, meta, **({} if step is None else {"step": step}))
        return cls(controller, observer, u_max=meta["u_max"])


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi
