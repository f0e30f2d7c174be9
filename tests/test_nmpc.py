"""Tests of the NMPC tracker with preview (gptrack_ctrl.nmpc).

The receding-horizon LQ law is the minimiser of the same H-step quadratic problem on a linear model, so on a
linear plant with inactive input bounds both must give the same input; the rest checks the hard bounds, the
warm start and the failure fallback on the nonlinear cart-pole.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.nmpc import NMPCSolverWarning, NMPCTracker, design_nmpc_tracker
from gptrack_ctrl.plants import CartPole, Plant
from gptrack_ctrl.reference import LinearReference, cart_position_map
from gptrack_ctrl.simulate import simulate

Hr, H = 3, 10


@pytest.fixture(scope="module")
def cartpole() -> CartPole:
    return CartPole()


@pytest.fixture(scope="module")
def reference() -> LinearReference:
    return LinearReference.first_order(0.98, 0.6, cart_position_map(4))


@pytest.fixture(scope="module")
def Q(cartpole: CartPole) -> np.ndarray:
    c = cartpole.tracking_output
    return np.outer(c, c)


@pytest.fixture(scope="module")
def linear_cartpole(cartpole: CartPole) -> Plant:
    """The cart-pole's continuous-time linearisation about upright as a plant (its discrete map is linear)."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
    f = cartpole.ode(x, u)
    jac = ca.Function("f_jac", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
    A_c, B_c = (ca.DM(J) for J in jac(np.zeros(4), np.zeros(1)))
    return Plant.from_ode(lambda x, u: ca.mtimes(A_c, x) + ca.mtimes(B_c, u), n=4, m=1, dt=cartpole.dt,
                          u_max=1e3, tracking_output=cartpole.tracking_output, name="LinearCartPole")


@pytest.fixture(scope="module", params=["first order", "sinusoid"])
def both_references(request, reference, cartpole) -> LinearReference:
    """The first-order reference, and a sinusoid whose samples are [position, rate] (p = 2): it checks how the
    samples are laid out in the NLP."""
    if request.param == "sinusoid":
        return LinearReference.sinusoid(0.8, cartpole.dt, 0.6, cart_position_map(4, 2))
    return reference


def test_linear_plant_equals_receding_horizon_lq(linear_cartpole, both_references, Q):
    plant, reference = linear_cartpole, both_references
    lq = design_lq_tracker(plant.linearize(), Hr, Q=Q, R=1e-2, reference=reference, horizon=H, u_max=plant.u_max)
    nmpc = design_nmpc_tracker(plant, Hr, Q=Q, R=1e-2, reference=reference, horizon=H)
    rng = np.random.default_rng(0)
    r = reference.stationary().sample(8 + Hr, rng)
    x = 0.1 * rng.standard_normal(4)
    for k in range(8):  # along a closed loop, so that the warm-started solves are compared too
        u_lq, u_nmpc = lq(x, r[k:k + Hr]), nmpc(x, r[k:k + Hr])
        assert np.abs(u_lq).max() < 0.5 * plant.u_max  # bounds inactive
        np.testing.assert_allclose(u_nmpc, u_lq, rtol=0, atol=1e-6)
        x = plant.step(x, u_lq)
    assert nmpc.failures == 0


def test_terminal_lq_weight_lengthens_the_horizon(linear_cartpole, both_references, Q):
    # On a linear plant, H nonlinear-model steps followed by the cost-to-go of an H_P-step LQ law are the
    # (H + H_P)-step problem: the NMPC input equals that receding-horizon LQ input. With the sinusoid (p = 2)
    # the terminal state holds Hr two-entry samples beyond the horizon.
    plant, reference, H_P = linear_cartpole, both_references, 15
    sys = plant.linearize()
    tail = design_lq_tracker(sys, Hr, Q=Q, R=1e-2, reference=reference, horizon=H_P)
    lq = design_lq_tracker(sys, Hr, Q=Q, R=1e-2, reference=reference, horizon=H + H_P, u_max=plant.u_max)
    short = design_lq_tracker(sys, Hr, Q=Q, R=1e-2, reference=reference, horizon=H)
    nmpc = design_nmpc_tracker(plant, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, terminal=tail)
    rng = np.random.default_rng(1)
    r = reference.stationary().sample(6 + Hr, rng)
    x = 0.1 * rng.standard_normal(4)
    for k in range(6):
        u_lq, u_nmpc = lq(x, r[k:k + Hr]), nmpc(x, r[k:k + Hr])
        assert np.abs(u_lq - short(x, r[k:k + Hr])).max() > 1e-4  # the terminal weight changes the input
        np.testing.assert_allclose(u_nmpc, u_lq, rtol=0, atol=1e-6)
        x = plant.step(x, u_lq)
    assert nmpc.failures == 0
    np.testing.assert_array_equal(nmpc.terminal, tail.P)


def test_reference_beyond_preview_is_filter_mean(cartpole, reference, Q):
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, substeps=3)
    preview = np.array([[0.3], [0.5], [0.7]])
    r = nmpc.reference_trajectory(preview)
    assert r.shape == (H + 1, 1)
    np.testing.assert_array_equal(r[:Hr], preview)
    np.testing.assert_allclose(r[Hr:, 0], 0.7 * 0.98 ** np.arange(1, H + 2 - Hr))


@pytest.mark.parametrize("u_max", [None, 3.0])
def test_input_bounds_hold(cartpole, reference, Q, u_max):
    bound = cartpole.u_max if u_max is None else u_max
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-3, reference=reference, horizon=H, u_max=u_max, substeps=3)
    r = np.full((12 + Hr, 1), 1.5)  # a large step: the unconstrained optimum needs more than the bound
    traj = simulate(cartpole, nmpc, r, np.zeros(4))
    assert np.all(np.abs(traj.u) <= bound + 1e-12)
    assert np.isclose(np.abs(traj.u).max(), bound, atol=1e-6)  # the bound is active
    _, U = nmpc.plan
    assert np.all(np.abs(U) <= bound + 1e-12)
    assert nmpc.failures == 0
    assert u_max is not None or not cartpole.fell(traj.x)  # 10 N suffice to bring the pole along


def test_warm_start_reduces_iterations(cartpole, reference, Q):
    warm = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=20, substeps=3)
    cold = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=20, substeps=3)
    r = reference.stationary().sample(30 + Hr, np.random.default_rng(1))
    x = np.array([0.0, 0.0, 0.1, 0.0])
    warm_iters, cold_iters = [], []
    for k in range(30):
        u = warm(x, r[k:k + Hr])
        warm_iters.append(warm.iterations)
        cold.reset()
        np.testing.assert_allclose(cold(x, r[k:k + Hr]), u, atol=1e-6)  # the same optimum
        cold_iters.append(cold.iterations)
        x = cartpole.step(x, u)
    assert sum(warm_iters[1:]) < sum(cold_iters[1:])


def test_failed_solve_falls_back_to_shifted_plan(cartpole, reference, Q, monkeypatch):
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=H, substeps=3)
    preview = np.full((Hr, 1), 0.5)
    nmpc(np.zeros(4), preview)
    X, U = nmpc.plan
    nlp = nmpc._quadratic

    def failing_solve(x0, r, w0, lam_x0, lam_g0):
        nan = np.full(nlp.n_w, np.nan)
        return nan, nan, np.full(nlp.n_g, np.nan), {"success": False, "return_status": "Invalid_Number_Detected",
                                                    "iter_count": 3}

    monkeypatch.setattr(nlp, "solve", failing_solve)
    with pytest.warns(NMPCSolverWarning, match="Invalid_Number_Detected") as record:
        u1 = nmpc(X[1], preview)
        u2 = nmpc(X[2], preview)
    assert nmpc.failures == 2 and record[-1].message.failures == 2
    np.testing.assert_array_equal(u1, U[1])
    np.testing.assert_array_equal(u2, U[2])
    np.testing.assert_array_equal(nmpc.plan[1][-3:], np.repeat(U[-1:], 3, axis=0))


def test_real_solver_failure_is_counted_never_nan(cartpole, reference, Q):
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=H, substeps=3,
                               solver_options={"max_iter": 1})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        u = nmpc(np.array([0.0, 0.0, 0.3, 0.0]), np.full((Hr, 1), 1.5))
    assert nmpc.failures == 1
    assert any(issubclass(w.category, NMPCSolverWarning) for w in caught)
    np.testing.assert_array_equal(u, np.zeros(1))  # no previous plan: zero input, not NaN


def test_tip_cost_tracks_within_bounds(cartpole, reference, Q):
    tip = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=H, cost="tip", substeps=3)
    assert tip.cost == "tip" and "cost='tip'" in repr(tip)
    r = np.full((10 + Hr, 1), 0.3)
    traj = simulate(cartpole, tip, r, np.zeros(4))
    assert np.all(np.isfinite(traj.u)) and np.all(np.abs(traj.u) <= cartpole.u_max)
    assert tip.failures == 0 and not cartpole.fell(traj.x)
    assert abs(traj.x[-1, 0] + cartpole.l * np.sin(traj.x[-1, 2]) - 0.3) < 0.1  # the tip reaches the reference


def test_simulate_resets_the_warm_start(cartpole, reference, Q):
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=H, substeps=3)
    r = reference.stationary().sample(6 + Hr, np.random.default_rng(2))
    a = simulate(cartpole, nmpc, r, np.zeros(4))
    b = simulate(cartpole, nmpc, r, np.zeros(4))
    np.testing.assert_array_equal(a.u, b.u)
    assert len(nmpc.solve_times) == 2 * a.T and isinstance(nmpc, NMPCTracker) and nmpc.dt == cartpole.dt


def test_action_matches_call(cartpole, reference, Q):
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=2e-3, reference=reference, horizon=H, substeps=3)
    x, preview = np.array([0.1, 0.0, -0.05, 0.0]), np.array([[0.2], [0.25], [0.3]])
    u = nmpc(x, preview)
    nmpc.reset()
    np.testing.assert_allclose(nmpc.action(np.concatenate([x, preview.ravel()])), u, atol=1e-8)


def test_bad_arguments(cartpole, reference, Q):
    with pytest.raises(ValueError, match="cost must be one of"):
        design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, cost="tipp")
    with pytest.raises(ValueError, match="Q"):
        design_nmpc_tracker(cartpole, Hr, Q=np.eye(3), R=1e-2, reference=reference, horizon=H)
    with pytest.raises(ValueError, match="horizon"):
        design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=0)
    with pytest.raises(ValueError, match="reference"):
        design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=LinearReference.first_order(
            0.9, 1.0, cart_position_map(6)), horizon=H)
    with pytest.raises(TypeError, match="plant"):
        design_nmpc_tracker(object(), Hr, Q=Q, R=1e-2, reference=reference, horizon=H)
    with pytest.raises(ValueError, match="terminal"):
        design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, terminal=np.eye(4))
    with pytest.raises(ValueError, match="terminal"):
        design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, terminal=-np.eye(7))
    other = design_lq_tracker(cartpole.linearize(), Hr + 1, Q=Q, R=1e-2, reference=reference, horizon=H)
    with pytest.raises(ValueError, match="terminal LQ tracker"):
        design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, terminal=other)
    nmpc = design_nmpc_tracker(cartpole, Hr, Q=Q, R=1e-2, reference=reference, horizon=H, substeps=3)
    with pytest.raises(ValueError, match="preview"):
        nmpc(np.zeros(4), np.zeros((2, 1)))
