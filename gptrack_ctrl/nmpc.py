r"""Nonlinear MPC with preview on the known plant: the known-model reference beside LQ and learned.

At every step the tracker solves, by multiple shooting on the plant's own discrete map
:math:`x_{k+1} = F(x_k, u_k)` (:meth:`~gptrack_ctrl.plants.base.Plant.discretize`, ZOH with RK4 substeps),

.. math::
    \min_{u_0..u_{H-1},\; x_0..x_H} \; \sum_{k=0}^{H} \ell(x_k, r_k) + \sum_{k=0}^{H-1} u_k^T R u_k
    \quad \text{s.t.} \quad x_0 = x, \quad x_{k+1} = F(x_k, u_k), \quad |u_k| \le u_{max},

and applies :math:`u_0`. With a terminal weight :math:`P` (``terminal=``, e.g. the value matrix of an LQ
tracker) the last stage :math:`\ell(x_H, r_H)` is replaced by :math:`z_H^T P z_H`, with
:math:`z_H = [x_H; r_H; ...; r_{H+H_r-1}]` the augmented state at the end of the horizon: the LQ cost-to-go
of the linearisation, which lets a short horizon stabilise a plant that needs a long one.

The reference samples :math:`r_0 .. r_{H_r-1}` are the preview, used exactly; beyond it the reference is the
filter mean :math:`r_{k+1} = A_f r_k` (certainty equivalence, as in the LQ tracker). Two stage costs:

- ``cost="quadratic"``: the LQ objective :math:`\ell = (x_k - S r_k)^T Q (x_k - S r_k)`. On a linear plant with
  inactive input bounds this is the H-step problem of the receding-horizon LQ law (terminal weight
  :math:`P_H = Q_{tr}`), so both give the same input.
- ``cost="tip"``: the evaluation's own stage cost (:func:`gptrack_ctrl.simulate.default_cost`, the saturating
  cost of the tip-to-reference-point distance, ``sigma_c = 0.25``), which makes the tracker the known-model
  optimum of the metric itself. The saturating cost is flat far from the reference, so every step first solves
  the quadratic problem and starts the tip problem from its solution.

The NLP is built once with CasADi and solved by IPOPT, warm-started from the previous solution shifted by one
step (primal and multipliers). A failed solve never returns NaN: the tracker applies the previous plan shifted
by one step (the tip problem first falls back to the quadratic solution of the same step), counts the failure
in :attr:`NMPCTracker.failures` and warns with :class:`NMPCSolverWarning`.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import casadi as ca
import numpy as np

from ._checks import as_array, as_psd, as_vector, positive_int
from .costs import SaturatingCost, TipTrackingCost
from .lq import LQTracker, _check_R, _check_u_max
from .plants import Plant
from .reference import LinearReference
from .simulate import default_cost

__all__ = ["COSTS", "NMPCSolverWarning", "NMPCTracker", "design_nmpc_tracker"]

COSTS = ("quadratic", "tip")

#: IPOPT settings: silent, at most 200 iterations, and a warm start that trusts the shifted previous solution
#: (primal and multipliers)
IPOPT_OPTIONS: dict[str, Any] = {"print_level": 0, "sb": "yes", "tol": 1e-8, "max_iter": 200,
                                 "warm_start_init_point": "yes", "mu_init": 1e-6, "warm_start_bound_push": 1e-9,
                                 "warm_start_mult_bound_push": 1e-9}


class NMPCSolverWarning(UserWarning):
    """An NMPC solve failed and the tracker applied a fallback plan.

    Attributes
    ----------
    status : str
        IPOPT's return status.
    failures : int
        Failures of this tracker so far, this one included.
    fallback : str
        What the tracker applies instead.
    """

    def __init__(self, status: str, failures: int, fallback: str = "the previous plan shifted by one step") -> None:
        self.status, self.failures, self.fallback = str(status), int(failures), str(fallback)
        super().__init__(f"the NMPC solve failed ({self.status}); applying {self.fallback} "
                         f"({self.failures} failure(s) so far)")

    def __reduce__(self) -> tuple[type, tuple[str, int, str]]:
        return type(self), (self.status, self.failures, self.fallback)


class _ShootingNLP:
    """One multiple-shooting NLP ``min J(w; x0, r)`` with ``w = [x_0; u_0; x_1; u_1; ...; x_H]``, built once.

    ``r`` holds ``r_0 .. r_{H + n_tail}``: with a terminal weight ``P`` over ``[x_H; r_H; ...; r_{H+Hr-1}]`` the
    ``n_tail = Hr - 1`` samples after ``r_H`` enter it, and ``z_H^T P z_H`` replaces the stage cost at ``H``.
    """

    def __init__(self, F: ca.Function, stage: ca.Function, R: np.ndarray, n: int, m: int, p: int, H: int,
                 u_max: np.ndarray, options: dict[str, Any], P: np.ndarray | None = None, Hr: int = 1) -> None:
        self.n, self.m, self.H = n, m, H
        self.n_tail = 0 if P is None else Hr - 1
        w = ca.MX.sym("w", H * (n + m) + n)
        body = ca.reshape(w[: H * (n + m)], n + m, H)
        X, U = ca.horzcat(body[:n, :], w[H * (n + m):]), body[n:, :]
        x0 = ca.MX.sym("x0", n)
        r = ca.MX.sym("r", p, H + 1 + self.n_tail)
        J = ca.sum2(ca.sum1(U * ca.mtimes(ca.DM(R), U)))
        if P is None:
            J = J + ca.sum2(stage.map(H + 1)(X, r))
        else:
            z_H = ca.vertcat(X[:, H], ca.vec(r[:, H:]))
            J = J + ca.sum2(stage.map(H)(X[:, :H], r[:, :H])) + ca.bilin(ca.DM(P), z_H, z_H)
        gaps = F.map(H)(X[:, :-1], U) - X[:, 1:]
        nlp = {"x": w, "p": ca.veccat(x0, r), "f": J, "g": ca.veccat(X[:, 0] - x0, gaps)}
        # IPOPT backtracks from a trial point where the dynamics overflow: no need for CasADi's NaN warnings
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, {"expand": True, "print_time": False,
                                                        "show_eval_warnings": False,
                                                        "ipopt": {**IPOPT_OPTIONS, **options}})
        lb = np.concatenate([np.tile(np.r_[np.full(n, -np.inf), -u_max], H), np.full(n, -np.inf)])
        self.lbx, self.ubx = lb, np.where(np.isfinite(lb), -lb, np.inf)
        self.n_w, self.n_g = w.shape[0], n * (H + 1)

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States [H+1, n] and inputs [H, m] of a decision vector."""
        n, m, H = self.n, self.m, self.H
        body = w[: H * (n + m)].reshape(H, n + m)
        return np.vstack([body[:, :n], w[H * (n + m):]]), body[:, n:]

    def solve(self, x0: np.ndarray, r: np.ndarray, w0: np.ndarray, lam_x0: np.ndarray,
              lam_g0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Solve from ``w0`` (and multipliers); return ``w``, ``lam_x``, ``lam_g`` and IPOPT's stats."""
        sol = self.solver(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0, p=np.concatenate([x0, r.ravel()]),
                          lbx=self.lbx, ubx=self.ubx, lbg=0.0, ubg=0.0)
        out = [np.asarray(sol[k], dtype=float).ravel() for k in ("x", "lam_x", "lam_g")]
        return out[0], out[1], out[2], self.solver.stats()


class NMPCTracker:
    r"""Nonlinear MPC tracker with preview; built by :func:`design_nmpc_tracker`.

    Has the call of every controller, ``ctrl(x [n], preview [Hr, p]) -> u [m]``, and keeps the previous
    solution between calls for the warm start (:meth:`reset` forgets it, e.g. before a new rollout).

    Attributes
    ----------
    Hr, n, m, p : int
        Preview length, state, input and reference dimensions.
    horizon : int
        Prediction horizon ``H`` in steps.
    dt : float
        Sample period of the plant.
    Q : ndarray [n, n], R : ndarray [m, m]
        Tracking-error and input weights.
    u_max : ndarray [m]
        Hard input bound.
    cost : str
        ``"quadratic"`` or ``"tip"``.
    reference : LinearReference
        Predicts the reference beyond the preview by its filter mean.
    terminal : ndarray [n + p*Hr, n + p*Hr] or None
        Terminal weight on the augmented state at the end of the horizon, if any.
    failures : int
        Failed solves since construction (not cleared by :meth:`reset`).
    iterations : int
        IPOPT iterations of the last call (both problems for ``cost="tip"``).
    solve_times : list of float
        Wall time of the solver(s) in each call since construction, in s.
    """

    def __init__(self, quadratic: _ShootingNLP, tip: _ShootingNLP | None, *, Hr: int, p: int,
                 reference: LinearReference, Q: np.ndarray, R: np.ndarray, u_max: np.ndarray, dt: float,
                 terminal: np.ndarray | None = None) -> None:
        self._quadratic, self._tip = quadratic, tip
        self.Hr, self.n, self.m, self.p = Hr, quadratic.n, quadratic.m, p
        self.horizon, self.dt = quadratic.H, dt
        self.reference, self.Q, self.R, self.u_max, self.terminal = reference, Q, R, u_max, terminal
        self.cost = "quadratic" if tip is None else "tip"
        self.failures, self.iterations = 0, 0
        self.solve_times: list[float] = []
        self.reset()

    def reset(self) -> None:
        """Forget the previous solution: the next call starts cold (from zero inputs and the current state)."""
        self._warm: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray] | None] = {"quadratic": None, "tip": None}
        self._plan: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The plan applied at the last call: predicted states [H+1, n] and inputs [H, m] (``None`` after reset)."""
        return None if self._plan is None else (self._plan[0].copy(), self._plan[1].copy())

    def reference_trajectory(self, preview: object) -> np.ndarray:
        """Reference samples ``r_0 .. r_L`` [L+1, p]: the preview, then the filter mean ``r_{k+1} = A_f r_k``.

        ``L = H``, or ``H + Hr - 1`` with a terminal weight (whose augmented state holds ``r_H .. r_{H+Hr-1}``).
        """
        pv = np.asarray(preview, dtype=float)
        if pv.ndim == 1 and pv.size == self.Hr * self.p:
            pv = pv.reshape(self.Hr, self.p)
        pv = as_array("preview", pv, (self.Hr, self.p))
        L = self.horizon + self._quadratic.n_tail
        r = np.empty((L + 1, self.p))
        k = min(self.Hr, L + 1)
        r[:k] = pv[:k]
        for j in range(k, L + 1):
            r[j] = self.reference.A_f @ r[j - 1]
        return r

    def action(self, x_tr: object) -> np.ndarray:
        """Input for an augmented state ``x_tr = [x; r_k; ...; r_{k+Hr-1}]`` [n + p*Hr]."""
        x_tr = as_vector("x_tr", x_tr, self.n + self.p * self.Hr)
        return self(x_tr[: self.n], x_tr[self.n:])

    def __call__(self, x: object, preview: object) -> np.ndarray:
        """Solve the NLP from state ``x`` [n] with preview [Hr, p] (``r_k`` first) and return ``u_0`` [m]."""
        x = as_vector("x", x, self.n)
        r = self.reference_trajectory(preview)
        t0 = time.perf_counter()
        self.iterations = 0
        plan = self._solve("quadratic", self._quadratic, x, r, self._start("quadratic", x),
                           "the previous plan shifted by one step" if self._tip is None
                           else "the tip problem solved from its own shifted plan")
        if self._tip is not None:
            # from the quadratic solution (primal and multipliers), or the tip's own shifted plan without one
            start = self._start("tip", x) if plan is None else self._warm["quadratic"]
            fallback = "the previous plan shifted by one step" if plan is None else "this step's quadratic solution"
            plan = self._solve("tip", self._tip, x, r, start, fallback) or plan
        self.solve_times.append(time.perf_counter() - t0)
        if plan is None:
            plan = self._shifted_plan()
        self._plan = plan
        return plan[1][0].copy()

    # ------------------------------------------------------------------ internals
    def _start(self, key: str, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Initial guess: the previous solution shifted by one step, or ``x_0 = x`` and zeros without one."""
        nlp = self._quadratic if key == "quadratic" else self._tip
        warm = self._warm[key]
        if warm is None:
            w = np.zeros(nlp.n_w)
            w[: nlp.n] = x
            return w, np.zeros(nlp.n_w), np.zeros(nlp.n_g)
        w, lam_x, lam_g = _shift(warm[0], nlp.n + nlp.m), _shift(warm[1], nlp.n + nlp.m), _shift(warm[2], nlp.n)
        w[: nlp.n] = x
        return w, lam_x, lam_g

    def _solve(self, key: str, nlp: _ShootingNLP, x: np.ndarray, r: np.ndarray,
               start: tuple[np.ndarray, np.ndarray, np.ndarray],
               fallback: str = "the previous plan shifted by one step") -> tuple[np.ndarray, np.ndarray] | None:
        """One IPOPT solve; the plan on success, ``None`` (counted, warned) on failure."""
        w, lam_x, lam_g, stats = nlp.solve(x, r, *start)
        self.iterations += int(stats.get("iter_count", 0))
        if stats.get("success", False) and np.all(np.isfinite(w)):
            self._warm[key] = (w, lam_x, lam_g)
            X, U = nlp.split(w)
            return X, np.clip(U, -self.u_max, self.u_max)  # IPOPT relaxes the bounds by ~1e-8
        self._warm[key] = start  # already shifted: the next start shifts it once more
        self.failures += 1
        warnings.warn(NMPCSolverWarning(stats.get("return_status", "unknown"), self.failures, fallback),
                      stacklevel=3)
        return None

    def _shifted_plan(self) -> tuple[np.ndarray, np.ndarray]:
        """The previous plan one step on (last input and state held); zero inputs when there is none."""
        if self._plan is None:
            return np.zeros((self.horizon + 1, self.n)), np.zeros((self.horizon, self.m))
        X, U = self._plan
        return np.vstack([X[1:], X[-1:]]), np.vstack([U[1:], U[-1:]])

    def __repr__(self) -> str:
        R = f"R={self.R[0, 0]:.3g}" if self.m == 1 else f"diag(R)={np.diag(self.R).tolist()}"
        return (f"NMPCTracker(n={self.n}, m={self.m}, p={self.p}, Hr={self.Hr}, horizon={self.horizon}, "
                f"cost={self.cost!r}, {R}, terminal={self.terminal is not None}, failures={self.failures})")


def _shift(v: np.ndarray, block: int) -> np.ndarray:
    """A stage-major vector one stage on: drop the first ``block`` entries and repeat the last ``block``.

    For ``w = [x_0; u_0; ...; x_{H-1}; u_{H-1}; x_H]`` and ``block = n + m`` the tail is ``[u_{H-1}; x_H]``, so
    the shifted vector holds the last input and state.
    """
    return np.concatenate([v[block:], v[len(v) - block:]])


def _quadratic_stage(Q: np.ndarray, S: np.ndarray) -> ca.Function:
    """``(x [n], r [p]) -> (x - S r)^T Q (x - S r)``."""
    x, r = ca.SX.sym("x", Q.shape[0]), ca.SX.sym("r", S.shape[1])
    e = x - ca.mtimes(ca.DM(S), r)
    return ca.Function("quadratic_stage", [x, r], [ca.bilin(ca.DM(Q), e, e)])


def _tip_stage(plant: Plant, S: np.ndarray) -> ca.Function:
    """``(x [n], r [p]) -> c([x; r])`` for the evaluation's stage cost (:func:`~gptrack_ctrl.simulate.default_cost`).

    The tip cost is written from the same geometry (``e = G_x [x; r] + G_t t + g``, ``t = [sin th_i, cos th_i]``);
    the cost of a plant without links is the saturating quadratic form of its ``W``.
    """
    cost = default_cost(plant, S)
    x, r = ca.SX.sym("x", plant.n), ca.SX.sym("r", S.shape[1])
    z = ca.vertcat(x, r)
    if isinstance(cost, TipTrackingCost):
        t = ca.vertcat(*[f(x[i]) for i in cost.angles for f in (ca.sin, ca.cos)])
        e = ca.mtimes(ca.DM(np.asarray(cost.G_x)), z) + ca.mtimes(ca.DM(np.asarray(cost.G_t)), t) \
            + ca.DM(np.asarray(cost.g))
        W = np.asarray(cost.W)
    elif isinstance(cost, SaturatingCost):
        e, W = z - ca.DM(np.asarray(cost.target)), np.asarray(cost.W)
    else:  # default_cost returns one of the two
        raise TypeError(f"no symbolic form for the evaluation cost {cost!r}")
    return ca.Function("tip_stage", [x, r], [1.0 - ca.exp(-0.5 * ca.bilin(ca.DM(W), e, e))])


def design_nmpc_tracker(plant: Plant, Hr: int, *, Q: object, R: object, reference: LinearReference, horizon: int,
                        u_max: object = None, cost: str = "quadratic", substeps: int | None = None,
                        terminal: object = None, solver_options: dict[str, Any] | None = None) -> NMPCTracker:
    r"""Nonlinear MPC tracker with preview on the plant's symbolic model.

    Solves, at every step, the H-step problem

    .. math::
        \min \sum_{k=0}^{H} \ell(x_k, r_k) + \sum_{k=0}^{H-1} u_k^T R u_k \quad \text{s.t.} \quad
        x_0 = x,\; x_{k+1} = F(x_k, u_k),\; -u_{max} \le u_k \le u_{max},

    by multiple shooting (states and inputs are both decision variables, the dynamics are equality
    constraints) with IPOPT, and applies :math:`u_0`; :math:`r_0 .. r_{H_r-1}` is the preview and
    :math:`r_{k+1} = A_f r_k` beyond it. With ``terminal`` the stage at :math:`k = H` is replaced by
    :math:`z_H^T P z_H` on the augmented state :math:`z_H = [x_H; r_H; ...; r_{H+H_r-1}]`.

    Parameters
    ----------
    plant : Plant
        The known nonlinear model; :math:`F` is its ZOH RK4 map (:meth:`Plant.discretize`).
    Hr : int
        Preview length (>= 1), the current sample first.
    Q : array_like [n, n]
        Symmetric PSD tracking-error weight of ``cost="quadratic"`` (the tip: ``Q = c^T c``).
    R : array_like [m, m] or float
        Symmetric positive definite input weight (both costs).
    reference : LinearReference
        Reference class (``reference.n == plant.n``); its filter mean extends the preview.
    horizon : int
        Prediction horizon ``H`` in steps (>= 1).
    u_max : float or array_like [m], optional
        Hard input bound; default ``plant.u_max``.
    cost : {"quadratic", "tip"}
        ``"quadratic"``: :math:`\ell = (x_k - S r_k)^T Q (x_k - S r_k)`, the LQ tracker's objective.
        ``"tip"``: :math:`\ell` is the evaluation's saturating tip cost
        (:func:`~gptrack_ctrl.simulate.default_cost`), solved from the quadratic solution of the same step. Near
        the reference it is :math:`d^2 / (2\sigma_c^2) = 8 d^2` of the tip distance :math:`d`, where the
        quadratic cost is :math:`d^2`: the same ``R`` weighs the input 8 times less against tracking.
    substeps : int, optional
        RK4 substeps of the prediction model; default the plant's own (``plant.F``, exact). Fewer substeps
        make each solve cheaper: on the cart-pole 3 substeps (of 50 ms each) stay within 1e-4 of ``plant.F``.
    terminal : LQTracker or array_like [n + p*Hr, n + p*Hr], optional
        Terminal weight ``P``: an LQ tracker's value matrix :attr:`LQTracker.P` (the tracker itself may be
        passed; its ``Hr``, ``n`` and ``p`` must match) or a symmetric PSD matrix. With the ``P`` of a
        receding-horizon LQ tracker of horizon ``H_P`` designed with the same ``Q``, ``R`` and reference, the
        quadratic NMPC on a linear plant gives that law's input for horizon ``H + H_P``; on a nonlinear plant it
        is the linearisation's cost-to-go after ``H`` nonlinear steps. Both NLPs use it with ``cost="tip"``,
        unscaled: near the reference the tip stage is ``8 d^2`` where the quadratic one is ``d^2``, so there
        the terminal weight counts 8 times less against the stages than in the quadratic problem.
        Default: none (the stage cost at ``H``).
    solver_options : dict, optional
        IPOPT options overriding :data:`IPOPT_OPTIONS` (e.g. ``{"max_iter": 50}``).

    Returns
    -------
    NMPCTracker

    Raises
    ------
    TypeError
        If ``plant`` is not a ``Plant`` or ``reference`` not a ``LinearReference``.
    ValueError
        If ``Hr``/``horizon`` are not positive, ``Q``/``R``/``u_max`` have the wrong shape or sign,
        ``reference.n != plant.n``, ``cost`` is unknown, or ``terminal`` does not match
        ``[n + p*Hr, n + p*Hr]`` or is not symmetric PSD.

    Examples
    --------
    >>> import numpy as np
    >>> from gptrack_ctrl.plants import CartPole
    >>> from gptrack_ctrl.reference import LinearReference, cart_position_map
    >>> plant = CartPole()
    >>> c = plant.tracking_output
    >>> ref = LinearReference.first_order(0.98, 0.6, cart_position_map(plant.n))
    >>> ctrl = design_nmpc_tracker(plant, 3, Q=np.outer(c, c), R=2e-3, reference=ref, horizon=10, substeps=3)
    >>> u = ctrl(np.zeros(4), [[0.5], [0.5], [0.5]])
    >>> u.shape, bool(abs(u[0]) <= plant.u_max), ctrl.failures
    ((1,), True, 0)
    """
    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a Plant, got {type(plant).__name__}")
    if not isinstance(reference, LinearReference):
        raise TypeError(f"reference must be a LinearReference, got {type(reference).__name__}")
    Hr, horizon = positive_int("Hr", Hr), positive_int("horizon", horizon)
    n, m = plant.n, plant.m
    if reference.n != n:
        raise ValueError(f"reference.S must have shape [n, p] = [{n}, {reference.p}] to match plant.n = {n}, got "
                         f"reference.n = {reference.n}")
    if cost not in COSTS:
        raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
    Q = as_psd("Q", Q, n)
    R = _check_R(R, m)
    u_max = _check_u_max(plant.u_max if u_max is None else u_max, m)
    options = dict(solver_options or {})
    F = plant.discretize(substeps)
    S = np.asarray(reference.S, dtype=float)
    P = _check_terminal(terminal, Hr, n, reference.p)
    quadratic = _ShootingNLP(F, _quadratic_stage(Q, S), R, n, m, reference.p, horizon, u_max, options, P, Hr)
    tip = None if cost == "quadratic" else _ShootingNLP(F, _tip_stage(plant, S), R, n, m, reference.p, horizon,
                                                        u_max, options, P, Hr)
    return NMPCTracker(quadratic, tip, Hr=Hr, p=reference.p, reference=reference, Q=Q, R=R, u_max=u_max,
                       dt=plant.dt, terminal=P)


def _check_terminal(terminal: object, Hr: int, n: int, p: int) -> np.ndarray | None:
    """The terminal weight as a PSD matrix over ``[x; r_k; ...; r_{k+Hr-1}]`` (an LQ tracker's ``P``), or None."""
    if terminal is None:
        return None
    if isinstance(terminal, LQTracker):
        if (terminal.Hr, terminal.n, terminal.p) != (Hr, n, p):
            raise ValueError(f"terminal LQ tracker has (Hr, n, p) = {(terminal.Hr, terminal.n, terminal.p)}, the "
                             f"NMPC tracker {(Hr, n, p)}")
        terminal = terminal.P
    return as_psd("terminal", terminal, n + p * Hr)

