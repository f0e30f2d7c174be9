r"""Cart-pole: a cart on a track carrying one uniform rod (Hall et al. 2011, Sec. IV-A).

State ``[x, xdot, theta, thetadot]``: cart position (m), its rate, pole angle from upright (rad, positive
tilts the tip toward +x), its rate. Input: horizontal force on the cart (N). Tip:
``(x + l sin theta, l cos theta)``.

With cart mass :math:`M`, rod mass :math:`m`, length :math:`l` (inertia :math:`m l^2/3` about the pivot)
and cart friction :math:`b`, the Lagrangian gives

.. math::
    (M + m)\ddot x + \tfrac12 m l \ddot\theta\cos\theta - \tfrac12 m l \dot\theta^2 \sin\theta = u - b\dot x,

    2 l \ddot\theta + 3 \ddot x \cos\theta - 3 g \sin\theta = 0,

which is the paper's eq. (21)-(22) written with :math:`\theta = 0` upright.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .lagrangian import LagrangianPlant


class CartPole(LagrangianPlant):
    """Cart-pole with the paper's constants (PILCO cart-pole).

    Parameters
    ----------
    M, m : float
        Cart and pole mass in kg.
    l : float
        Pole length in m.
    b : float
        Cart friction in N s/m.
    g : float
        Gravity in m/s^2.
    dt, u_max, noise_std : float
        See :class:`~gptrack_ctrl.plants.base.Plant`.

    Attributes
    ----------
    M, m_pole, l, b, g : float
        The constants; the pole mass is ``m_pole``, because ``m`` is the number of inputs (1) on every plant.
    """

    state_names = ("x", "xdot", "theta", "thetadot")

    def __init__(self, M: float = 0.5, m: float = 0.5, l: float = 0.6, b: float = 0.1, g: float = 9.82,
                 dt: float = 0.15, u_max: float = 10.0, noise_std: float = 0.01) -> None:
        for name, val in (("M", M), ("m", m), ("l", l), ("g", g)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive, got {val}")
        if not (np.isfinite(b) and b >= 0):
            raise ValueError(f"b must be non-negative, got {b}")
        self.M, self.m_pole, self.l, self.b, self.g = float(M), float(m), float(l), float(b), float(g)
        super().__init__(dt, u_max, noise_std)

    def _kinetic(self, q: ca.SX, qd: ca.SX) -> ca.SX:
        M, m, l = self.M, self.m_pole, self.l
        th, xd, thd = q[1], qd[0], qd[1]
        return 0.5 * (M + m) * xd**2 + 0.5 * m * l * ca.cos(th) * xd * thd + m * l**2 / 6 * thd**2

    def _potential(self, q: ca.SX) -> ca.SX:
        return self.m_pole * self.g * self.l / 2 * ca.cos(q[1])

    def _forces(self, q: ca.SX, qd: ca.SX, u: ca.SX) -> ca.SX:
        return ca.vertcat(u[0] - self.b * qd[0], 0)

    @property
    def tracking_output(self) -> np.ndarray:
        return np.array([1.0, 0.0, self.l, 0.0])

    def tip(self, x: object) -> np.ndarray:
        X = self._states(x)
        return np.stack([X[..., 0] + self.l * np.sin(X[..., 2]), self.l * np.cos(X[..., 2])], axis=-1)
