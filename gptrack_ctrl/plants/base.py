r"""Plant base class: symbolic Lagrangian mechanics in CasADi, ZOH/RK4 discrete step, exact linearisation.

A plant describes a cart carrying one or more pendulum links by its generalised coordinates ``q``, the
kinetic energy :math:`T(q, \dot q)` and potential :math:`V(q)`, and the generalised forces
:math:`F(q, \dot q, u)`. Euler-Lagrange,

.. math:: \frac{d}{dt}\frac{\partial \mathcal L}{\partial \dot q} - \frac{\partial \mathcal L}{\partial q} = F,
          \qquad \mathcal L = T - V,

gives :math:`M(q)\ddot q = F + \partial_q \mathcal L - (\partial_q \partial_{\dot q}\mathcal L)\,\dot q` with
:math:`M = \partial^2_{\dot q} T`; CasADi forms these derivatives from the graph, once, at construction.
The state is ``[q_1, \dot q_1, q_2, \dot q_2, ...]``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import casadi as ca
import control
import numpy as np

from .._checks import as_array, as_vector, check_rng


class Plant(ABC):
    """A nonlinear continuous-time plant sampled with a zero-order-hold input.

    Parameters
    ----------
    dt : float
        Sample period in s.
    u_max : float
        Input bound; :meth:`step` clips the input to ``[-u_max, u_max]``.
    noise_std : float
        Standard deviation of the additive process noise per state and step (used only when :meth:`step` is
        given an ``rng``); also the default measurement noise of :func:`gptrack_ctrl.simulate`.
    max_substep : float, optional
        Largest RK4 substep in s (the integrator takes ``ceil(dt / max_substep)`` substeps); the class
        default keeps one step within ~1e-8 of a tight ODE solution and energy drift below 1e-6 over 5 s.

    Attributes
    ----------
    n, m : int
        State and input dimensions.
    ode : casadi.Function
        ``(x [n], u [m]) -> xdot [n]``.
    F : casadi.Function
        ``(x, u) -> x_next``, one sample period with RK4 substeps.
    """

    state_names: tuple[str, ...] = ()
    m: int = 1
    default_max_substep: float = 0.002

    def __init__(self, dt: float, u_max: float, noise_std: float, max_substep: float | None = None) -> None:
        max_substep = self.default_max_substep if max_substep is None else max_substep
        for name, val in (("dt", dt), ("u_max", u_max), ("max_substep", max_substep)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive, got {val}")
        if not (np.isfinite(noise_std) and noise_std >= 0):
            raise ValueError(f"noise_std must be non-negative, got {noise_std}")
        self.dt, self.u_max, self.noise_std = float(dt), float(u_max), float(noise_std)
        self.substeps = max(1, math.ceil(self.dt / max_substep - 1e-9))
        self.n = len(self.state_names)
        self._build()

    @property
    def angle_indices(self) -> np.ndarray:
        """Indices of the link angles in the state (``[2, 4, ...]``: each link's angle follows the cart)."""
        return np.arange(2, self.n, 2)

    def fell(self, states: object) -> bool:
        """True if any link angle of the state sequence [T, n] leaves ``|theta| <= pi/2`` (a dropped pole)."""
        x = np.asarray(states, dtype=float).reshape(-1, self.n)
        return bool(np.any(np.abs(x[:, self.angle_indices]) > np.pi / 2))

    # ------------------------------------------------------------------ mechanics, by subclasses
    @abstractmethod
    def _kinetic(self, q: ca.SX, qd: ca.SX) -> ca.SX:
        """Kinetic energy T(q, qd)."""

    @abstractmethod
    def _potential(self, q: ca.SX) -> ca.SX:
        """Potential energy V(q)."""

    @abstractmethod
    def _forces(self, q: ca.SX, qd: ca.SX, u: ca.SX) -> ca.SX:
        """Generalised forces F(q, qd, u)."""

    @property
    @abstractmethod
    def tracking_output(self) -> np.ndarray:
        """Row ``c`` [n] with ``c @ x`` approximately the tracked tip's x-position near upright."""

    @abstractmethod
    def tip(self, x: object) -> np.ndarray:
        """Tracked tip position ``(x, y)`` [2] (or [N, 2] for a batch of states [N, n])."""

    # ------------------------------------------------------------------ symbolic build
    def _build(self) -> None:
        x = ca.SX.sym("x", self.n)
        u = ca.SX.sym("u", self.m)
        q, qd = x[0::2], x[1::2]
        T, V = self._kinetic(q, qd), self._potential(q)
        L = T - V
        M = ca.hessian(T, qd)[0]
        dL_dqd = ca.gradient(L, qd)
        rhs = self._forces(q, qd, u) + ca.gradient(L, q) - ca.jacobian(dL_dqd, q) @ qd
        qdd = ca.solve(M, rhs)
        xdot = ca.SX.zeros(self.n)
        xdot[0::2] = qd
        xdot[1::2] = qdd
        self.ode = ca.Function("ode", [x, u], [ca.simplify(xdot)], ["x", "u"], ["xdot"])
        self._energy = ca.Function("energy", [x], [T + V])
        self._mass = ca.Function("mass", [x], [M])

        h = self.dt / self.substeps
        xk = x
        for _ in range(self.substeps):
            k1 = self.ode(xk, u)
            k2 = self.ode(xk + h / 2 * k1, u)
            k3 = self.ode(xk + h / 2 * k2, u)
            k4 = self.ode(xk + h * k3, u)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.F = ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])
        self._jac = ca.Function("F_jac", [x, u], [ca.jacobian(xk, x), ca.jacobian(xk, u)])

    # ------------------------------------------------------------------ numerics
    def _check_xu(self, x: object, u: object) -> tuple[np.ndarray, np.ndarray]:
        return as_vector("x", x, self.n), as_vector("u", u, self.m)

    def step(self, x: object, u: object, rng: np.random.Generator | None = None) -> np.ndarray:
        """One sample period of the true nonlinear dynamics (input clipped to ``±u_max``, ZOH).

        Parameters
        ----------
        x : array_like [n]
        u : array_like [m]
        rng : numpy.random.Generator, optional
            When given, adds process noise ``N(0, noise_std^2 I)``.

        Returns
        -------
        ndarray [n]
        """
        x, u = self._check_xu(x, u)
        x_next = np.asarray(self.F(x, np.clip(u, -self.u_max, self.u_max))).ravel()
        if rng is not None:
            x_next = x_next + self.noise_std * check_rng("rng", rng).standard_normal(self.n)
        return x_next

    def equilibrium(self) -> tuple[np.ndarray, np.ndarray]:
        """Upright equilibrium ``(x_eq [n], u_eq [m])`` (all zeros)."""
        return np.zeros(self.n), np.zeros(self.m)

    def linearize(self, x_eq: object = None, u_eq: object = None) -> control.StateSpace:
        """Exact linearisation of the discrete map about ``(x_eq, u_eq)`` (upright by default).

        The Jacobians ``A = dF/dx``, ``B = dF/du`` of the RK4 discrete map come from CasADi's graph, so they
        match :meth:`step` to machine precision.

        Returns
        -------
        control.StateSpace
            Discrete (``dt = self.dt``), ``C = I``, ``D = 0``.
        """
        x0, u0 = self.equilibrium()
        x_eq = x0 if x_eq is None else as_vector("x_eq", x_eq, self.n)
        u_eq = u0 if u_eq is None else as_vector("u_eq", u_eq, self.m)
        A, B = (np.asarray(J) for J in self._jac(x_eq, u_eq))
        return control.ss(A, B, np.eye(self.n), np.zeros((self.n, self.m)), self.dt)

    def energy(self, x: object) -> float:
        """Total mechanical energy ``T + V`` of state ``x`` [n] in J."""
        return float(self._energy(as_vector("x", x, self.n)))

    def mass_matrix(self, x: object) -> np.ndarray:
        """Generalised mass matrix ``M(q)`` at state ``x``."""
        return np.asarray(self._mass(as_vector("x", x, self.n)))

    def xdot(self, x: object, u: object) -> np.ndarray:
        """Continuous-time derivative ``f(x, u)`` [n] (input not clipped)."""
        x, u = self._check_xu(x, u)
        return np.asarray(self.ode(x, u)).ravel()

    def _states(self, x: object) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        return as_array("x", arr, (self.n,) if arr.ndim == 1 else (None, self.n))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n={self.n}, m={self.m}, dt={self.dt}, u_max={self.u_max})"
