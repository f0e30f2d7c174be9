"""Tests of the augmented-state LQ tracker with preview (gptrack_ctrl.lq).

The gains are checked against computations that share no code with the module: a reduced problem (the plain
regulator DARE from scipy plus a Stein equation for the feedforward block), a plain value iteration written
here, and the H-step problem solved as one stacked least-squares problem over the whole input sequence.
"""

from __future__ import annotations

import warnings

import control
import numpy as np
import pytest
import scipy.linalg

from gptrack_ctrl.lq import LQSweep, LQTracker, UnstableDesignWarning, design_lq_tracker, load, tune_lq_tracker
from gptrack_ctrl.plants import CartPole, DoubleCartPole
from gptrack_ctrl.reference import LinearReference, cart_position_map

R0 = 1e-2  # near the best input weight on the nonlinear cart-pole


@pytest.fixture(scope="module")
def cartpole() -> CartPole:
    return CartPole()


@pytest.fixture(scope="module")
def cp_sys(cartpole: CartPole) -> control.StateSpace:
    return cartpole.linearize()


@pytest.fixture(scope="module")
def cp_Q(cartpole: CartPole) -> np.ndarray:
    c = cartpole.tracking_output
    return np.outer(c, c)


@pytest.fixture(scope="module")
def first_order() -> LinearReference:
    return LinearReference.first_order(0.98, 0.6, cart_position_map(4))


@pytest.fixture(scope="module")
def double() -> DoubleCartPole:
    return DoubleCartPole()


def _two_dim_reference() -> LinearReference:
    """A stable p = 2 reference for the double cart-pole (exercises p > 1 in the preview stacking)."""
    A_f = np.array([[0.97, 0.02], [-0.03, 0.9]])
    return LinearReference(A_f, 0.1 * np.eye(2), cart_position_map(6, 2))


def _problems(cartpole, cp_sys, cp_Q, first_order, double):
    """(A, B, Q, R, reference) combinations used by the gain tests."""
    c2 = double.tracking_output
    sys2 = double.linearize()
    return [(cp_sys, cp_Q, R0, first_order), (cp_sys, cp_Q + 0.01 * np.eye(4), 5e-4, first_order),
            (sys2, np.outer(c2, c2), 1e-3, _two_dim_reference())]


# ---------------------------------------------------------------------------------------------------------
# independent computations
# ---------------------------------------------------------------------------------------------------------


def _augmented(sys, Q, reference, Hr):
    """Augmented matrices built directly from the definitions (not through lq.py)."""
    A, B = np.asarray(sys.A), np.asarray(sys.B)
    n, p = A.shape[0], reference.p
    A_r = np.zeros((p * Hr, p * Hr))
    for j in range(Hr - 1):  # r_{k+j} <- r_{k+j+1}
        A_r[p * j:p * (j + 1), p * (j + 1):p * (j + 2)] = np.eye(p)
    A_r[p * (Hr - 1):, p * (Hr - 1):] = reference.A_f
    C_r = np.zeros((n, p * Hr))
    C_r[:, :p] = reference.S
    A_tr = np.block([[A, np.zeros((n, p * Hr))], [np.zeros((p * Hr, n)), A_r]])
    B_tr = np.vstack([B, np.zeros((p * Hr, B.shape[1]))])
    E = np.hstack([np.eye(n), -C_r])
    return A_tr, B_tr, E.T @ Q @ E, A_r, C_r


def _reduced_infinite_gain(sys, Q, R, reference, Hr):
    """Plant block from scipy's regulator DARE of (A, B, Q, R), preview block from the Stein equation.

    With P = [[P_xx, P_xr], [P_rx, P_rr]] the augmented DARE splits into the regulator DARE for P_xx and
    ``P_xr = (A - B K_x)^T P_xr A_r - Q C_r``; then ``K_r = (R + B^T P_xx B)^{-1} B^T P_xr A_r``.
    """
    A, B = np.asarray(sys.A), np.asarray(sys.B)
    R = np.atleast_2d(R)
    _, _, _, A_r, C_r = _augmented(sys, Q, reference, Hr)
    P_xx = scipy.linalg.solve_discrete_are(A, B, Q, R)
    G = R + B.T @ P_xx @ B
    K_x = np.linalg.solve(G, B.T @ P_xx @ A)
    A_cl = A - B @ K_x
    n, q = A.shape[0], A_r.shape[0]
    lhs = np.eye(n * q) - np.kron(A_r.T, A_cl.T)  # vec(A_cl^T X A_r) = (A_r^T kron A_cl^T) vec(X)
    P_xr = np.linalg.solve(lhs, (-Q @ C_r).ravel(order="F")).reshape((n, q), order="F")
    K_r = np.linalg.solve(G, B.T @ P_xr @ A_r)
    return np.hstack([K_x, K_r]), P_xx, P_xr


def _value_iteration(A, B, Q, R, tol=1e-13, max_iter=20000):
    """Plain Riccati value iteration from P = 0 to a fixed point (infinite-horizon gain and value)."""
    R = np.atleast_2d(R)
    P = np.zeros_like(A)
    for _ in range(max_iter):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P_new = Q + K.T @ R @ K + (A - B @ K).T @ P @ (A - B @ K)  # Joseph-like form
        P_new = 0.5 * (P_new + P_new.T)
        if np.max(np.abs(P_new - P)) <= tol * max(1.0, np.max(np.abs(P))):
            P = P_new
            break
        P = P_new
    else:  # pragma: no cover
        raise AssertionError("value iteration did not converge")
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), P


def _batch_first_gain(A, B, Q, R, H):
    """First gain and value matrix of the H-step problem solved as one stacked least-squares problem.

    With x_k = A^k x_0 + sum_j A^{k-1-j} B u_j (k = 1..H) stacked as X = Phi x_0 + Gamma U, the cost
    x_0^T Q x_0 + sum_{k=0}^{H-1} u_k^T R u_k + sum_{k=1}^{H} x_k^T Q x_k (the H-step cost with terminal
    weight Q) is ||W (Phi x_0 + Gamma U)||^2 + ||V U||^2 + x_0^T Q x_0 with W^T W = blkdiag(Q), V^T V = R.
    Minimising over U for every unit x_0 at once gives U* = -K_stack x_0; the first m rows are K_0.
    """
    q, m = B.shape
    R = np.atleast_2d(R)
    Phi = np.vstack([np.linalg.matrix_power(A, k) for k in range(1, H + 1)])
    Gamma = np.zeros((H * q, H * m))
    for k in range(1, H + 1):
        for j in range(k):
            Gamma[(k - 1) * q:k * q, j * m:(j + 1) * m] = np.linalg.matrix_power(A, k - 1 - j) @ B
    w, V = np.linalg.eigh(Q)
    Wq = (V * np.sqrt(np.clip(w, 0, None))).T  # Wq^T Wq = Q
    W = np.kron(np.eye(H), Wq)
    Vr = np.linalg.cholesky(R).T
    M = np.vstack([W @ Gamma, np.kron(np.eye(H), Vr)])
    rhs = -np.vstack([W @ Phi, np.zeros((H * m, q))])
    U, *_ = np.linalg.lstsq(M, rhs, rcond=None)  # U = -K_stack (columns: unit initial states)
    resid = M @ U - rhs
    P0 = Q + resid.T @ resid  # optimal cost x_0^T P0 x_0
    return -U[:m], 0.5 * (P0 + P0.T)


# ---------------------------------------------------------------------------------------------------------
# gains against independent computations
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("Hr", [1, 2, 4, 7])
def test_infinite_gain_matches_reduced_problem(Hr, cartpole, cp_sys, cp_Q, first_order, double):
    for sys, Q, R, ref in _problems(cartpole, cp_sys, cp_Q, first_order, double):
        ctrl = design_lq_tracker(sys, Hr, Q=Q, R=R, reference=ref)
        K, P_xx, P_xr = _reduced_infinite_gain(sys, Q, R, ref, Hr)
        n = sys.nstates
        assert ctrl.K.shape == (1, n + ref.p * Hr)
        np.testing.assert_allclose(ctrl.K, K, rtol=1e-7, atol=1e-7 * np.abs(K).max())
        np.testing.assert_allclose(ctrl.P[:n, :n], P_xx, rtol=1e-7, atol=1e-8 * np.abs(P_xx).max())
        np.testing.assert_allclose(ctrl.P[:n, n:], P_xr, rtol=1e-6, atol=1e-8 * np.abs(P_xx).max())


@pytest.mark.parametrize("Hr", [1, 3, 6])
def test_infinite_gain_matches_value_iteration(Hr, cartpole, cp_sys, cp_Q, first_order, double):
    for sys, Q, R, ref in _problems(cartpole, cp_sys, cp_Q, first_order, double):
        ctrl = design_lq_tracker(sys, Hr, Q=Q, R=R, reference=ref)
        A_tr, B_tr, Q_tr, _, C_r = _augmented(sys, Q, ref, Hr)
        np.testing.assert_allclose(ctrl.A_tr, A_tr, atol=0)
        np.testing.assert_allclose(ctrl.B_tr, B_tr, atol=0)
        np.testing.assert_allclose(ctrl.Q_tr, Q_tr, atol=1e-14)
        np.testing.assert_allclose(ctrl.C_r, C_r, atol=0)
        K, P = _value_iteration(A_tr, B_tr, Q_tr, R)
        np.testing.assert_allclose(ctrl.K, K, rtol=1e-6, atol=1e-7 * np.abs(K).max())
        np.testing.assert_allclose(ctrl.P, P, rtol=1e-6, atol=1e-7 * np.abs(P).max())


@pytest.mark.filterwarnings("ignore::gptrack_ctrl.lq.UnstableDesignWarning")  # short horizons
@pytest.mark.parametrize("Hr", [1, 3, 5])
@pytest.mark.parametrize("H", [1, 4, 12])
def test_receding_gain_matches_batch_least_squares(Hr, H, cartpole, cp_sys, cp_Q, first_order, double):
    for sys, Q, R, ref in _problems(cartpole, cp_sys, cp_Q, first_order, double):
        ctrl = design_lq_tracker(sys, Hr, Q=Q, R=R, reference=ref, horizon=H)
        A_tr, B_tr, Q_tr, _, _ = _augmented(sys, Q, ref, Hr)
        K0, P0 = _batch_first_gain(A_tr, B_tr, Q_tr, R, H)
        assert ctrl.horizon == H
        np.testing.assert_allclose(ctrl.K, K0, rtol=1e-6, atol=1e-6 * np.abs(K0).max())
        np.testing.assert_allclose(ctrl.P, P0, rtol=1e-6, atol=1e-6 * np.abs(P0).max())


@pytest.mark.filterwarnings("ignore::gptrack_ctrl.lq.UnstableDesignWarning")  # short horizons
def test_receding_gain_converges_to_infinite_horizon(cp_sys, cp_Q, first_order):
    for Hr in (1, 5):
        K_inf = design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order).K
        errs = [np.abs(design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order, horizon=H).K
                       - K_inf).max() for H in (2, 5, 10, 20, 50, 200)]
        assert errs[-1] < 1e-8 * np.abs(K_inf).max()
        assert all(b <= a * 1.0001 + 1e-12 for a, b in zip(errs, errs[1:])), errs
        assert errs[0] > 1e-3 * np.abs(K_inf).max()  # a short horizon really differs


def test_unstable_receding_horizon_design_warns_with_its_spectral_radius(cp_sys, cp_Q, first_order):
    with pytest.warns(UnstableDesignWarning, match="spectral radius 1.86") as record:
        ctrl = design_lq_tracker(cp_sys, 3, Q=cp_Q, R=2e-3, reference=first_order, horizon=1)
    (warning,) = record
    assert issubclass(warning.category, UserWarning)
    rho = np.max(np.abs(np.linalg.eigvals(cp_sys.A - cp_sys.B @ ctrl.K_x)))  # the design model's loop
    assert warning.message.spectral_radius == pytest.approx(rho, rel=1e-12) and rho > 1.0
    assert warning.message.horizon == 1 and not ctrl.is_stable
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert design_lq_tracker(cp_sys, 3, Q=cp_Q, R=2e-3, reference=first_order, horizon=20).is_stable


def test_closed_loop_forced_response_equals_the_simulated_linear_loop(cp_sys, cp_Q, first_order):
    Hr, N = 3, 40
    lq = design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order, horizon=20)  # no clipping
    A_r, B_r, C_r = first_order.augment(Hr)
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((N, 1))                     # n_k, the reference filter's white noise
    x, x_r = 0.05 * rng.standard_normal(4), 0.5 * rng.standard_normal(Hr)
    x_tr0, errors = np.r_[x, x_r], []
    for k in range(N):  # the LQ loop on the linear model, stepped by hand
        errors.append(x - C_r @ x_r)
        u = lq(x, x_r.reshape(Hr, 1))
        x, x_r = cp_sys.A @ x + cp_sys.B @ u, A_r @ x_r + B_r @ noise[k]
    loop = lq.closed_loop(cp_sys)
    assert loop.dt == cp_sys.dt and loop.input_labels == ["n[0]"] and loop.output_labels[0] == "e[0]"
    resp = control.forced_response(loop, T=cp_sys.dt * np.arange(N), U=noise.T, X0=x_tr0)
    np.testing.assert_allclose(resp.outputs.T, errors, rtol=1e-9, atol=1e-12)
    other = CartPole(l=0.7).linearize()  # another plant: the plant block of the poles is its own loop
    expected = np.r_[np.linalg.eigvals(other.A - other.B @ lq.K_x), np.linalg.eigvals(A_r)]
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(lq.closed_loop(other).A)),
                               np.sort_complex(expected), atol=1e-10)
    with pytest.raises(ValueError, match="dt"):
        lq.closed_loop(CartPole(dt=0.05).linearize())


def test_to_statespace_is_the_static_gain_minus_K(cp_sys, cp_Q, first_order):
    lq = design_lq_tracker(cp_sys, 2, Q=cp_Q, R=R0, reference=first_order, horizon=20)
    gain = lq.to_statespace()
    assert (gain.nstates, gain.ninputs, gain.noutputs, gain.dt) == (0, 6, 1, cp_sys.dt)
    assert gain.input_labels == ["x[0]", "x[1]", "x[2]", "x[3]", "xr[0]", "xr[1]"] and gain.output_labels == ["u[0]"]
    np.testing.assert_array_equal(gain.D, -lq.K)
    X = 0.1 * np.random.default_rng(1).standard_normal((6, 5))
    resp = control.forced_response(gain, T=cp_sys.dt * np.arange(5), U=X)
    np.testing.assert_allclose(np.reshape(resp.outputs, -1), [lq.action(x)[0] for x in X.T], rtol=1e-12)


def test_to_statespace_with_the_plant_state_names_closes_the_loop_in_interconnect(cp_Q, first_order):
    plant = CartPole()
    lq = design_lq_tracker(plant.linearize(), 2, Q=cp_Q, R=R0, reference=first_order, horizon=20)
    gain = lq.to_statespace(plant.state_names)
    assert gain.input_labels == [*plant.state_names, "xr[0]", "xr[1]"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an input left unconnected is a python-control warning
        loop = control.interconnect([plant.to_nlsys(), gain], inplist=["xr[0]", "xr[1]"], inputs=["r0", "r1"],
                                    outlist=list(plant.state_names))
    T, x0 = 30, np.array([0.1, 0.0, 0.1, 0.0])
    preview = 0.2 * np.random.default_rng(3).standard_normal((2, T))
    resp = control.input_output_response(loop, plant.dt * np.arange(T), preview, X0=x0)
    x = x0
    for k in range(T):  # the same unsaturated law iterated on the plant's own step
        np.testing.assert_allclose(resp.outputs[:, k], x, rtol=1e-9, atol=1e-12)
        x = plant.step(x, -lq.K @ np.concatenate([x, preview[:, k]]))
    with pytest.raises(ValueError, match="distinct names"):
        lq.to_statespace(["x", "x", "theta", "thetadot"])
    with pytest.raises(ValueError, match="xr"):
        lq.to_statespace(["x", "xdot", "theta", "xr[0]"])


def test_plant_block_is_regulator_gain_independent_of_Hr(cp_sys, cp_Q, first_order):
    K_lqr, _, _ = control.dlqr(cp_sys.A, cp_sys.B, cp_Q, R0)
    for Hr in (1, 4, 7):
        ctrl = design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order)
        np.testing.assert_allclose(ctrl.K_x, K_lqr, rtol=1e-8)
        assert ctrl.K_r.shape == (1, Hr)


# ---------------------------------------------------------------------------------------------------------
# closed loop
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("horizon", [None, 20])
def test_linear_closed_loop_is_stable(horizon, cp_sys, cp_Q, first_order):
    A, B = np.asarray(cp_sys.A), np.asarray(cp_sys.B)
    assert np.max(np.abs(np.linalg.eigvals(A))) > 1  # open loop unstable
    for Hr in range(1, 8):
        ctrl = design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order, horizon=horizon)
        poles = ctrl.closed_loop_poles()
        np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(np.linalg.eigvals(A - B @ ctrl.K_x)))
        assert np.max(np.abs(poles)) < 1 and ctrl.is_stable
        full = ctrl.closed_loop_poles(include_reference=True)
        assert full.shape == (4 + Hr,) and np.max(np.abs(full)) < 1
        x = np.array([0.3, 0.0, 0.1, 0.0])  # regulation: zero reference, the state decays
        for _ in range(200):
            x = A @ x + B @ ctrl(x, np.zeros((Hr, 1)))
        assert np.linalg.norm(x) < 1e-6


def test_predicted_beliefs_and_cost_match_monte_carlo_of_the_linear_closed_loop(cartpole, cp_sys, cp_Q,
                                                                                first_order):
    """The Kalman propagation of the closed loop against simulating it with sampled reference noise."""
    from gptrack_ctrl.costs import TipTrackingCost

    Hr, H, N = 3, 15, 40_000
    ctrl = design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order, horizon=20)
    A_r, B_r, C_r = first_order.augment(Hr)
    mean_r, cov_r = first_order.stationary(0.5).preview_moments(Hr)
    mean0, cov0 = np.r_[0.05, 0.0, 0.02, 0.0, mean_r], scipy.linalg.block_diag(0.01 * np.eye(4), cov_r)
    means, covs = ctrl.predict_trajectory(mean0, cov0, H)
    cost = TipTrackingCost.for_plant(cartpole, C_r)
    V = ctrl.predicted_cost(cost, mean0, cov0, H)
    rng = np.random.default_rng(5)
    x = rng.multivariate_normal(mean0, cov0, N)
    A_cl = ctrl.A_tr - ctrl.B_tr @ ctrl.K
    costs = np.zeros(N)
    for _ in range(H):
        x = x @ A_cl.T
        x[:, 4:] += rng.standard_normal((N, B_r.shape[1])) @ B_r.T
        costs += cost(x)
    se = x.std(0) / np.sqrt(N)
    np.testing.assert_array_less(np.abs(x.mean(0) - means[-1]), 5 * se + 1e-12)
    S = covs[-1]
    se_cov = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S**2) / N)     # std error of a sample covariance
    np.testing.assert_array_less(np.abs(np.cov(x.T) - S), 5 * se_cov)
    # the expected tip cost uses the Gaussian tip approximation: close to Monte Carlo, not exact
    assert V == pytest.approx(costs.mean(), rel=0.03)
    assert means.shape == (H, 4 + Hr) and covs.shape == (H, 4 + Hr, 4 + Hr)
    with pytest.raises(ValueError, match="cost acts on"):
        ctrl.predicted_cost(TipTrackingCost.for_plant(cartpole, C_r[:, :1]), mean0, cov0, H)


def test_a_learned_sine_policy_scored_under_the_linear_model_matches_monte_carlo(cartpole, cp_sys, cp_Q,
                                                                                   first_order):
    """predict_trajectory(policy=...) against sampling the sine policy on the linear design model."""
    from gptrack_ctrl.costs import TipTrackingCost
    from gptrack_ctrl.policies import LinearPolicy

    Hr, H, N = 2, 12, 40_000
    ctrl = design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=1e-2, reference=first_order, horizon=20, u_max=10.0)
    policy = LinearPolicy.from_lq(ctrl)
    mean_r, cov_r = first_order.stationary(0.5).preview_moments(Hr)
    mean0, cov0 = np.r_[0.05, 0.0, 0.02, 0.0, mean_r], scipy.linalg.block_diag(0.01 * np.eye(4), cov_r)
    cost = TipTrackingCost.for_plant(cartpole, first_order.augment(Hr).C_r)
    means, covs = ctrl.predict_trajectory(mean0, cov0, H, policy=policy)
    V = ctrl.predicted_cost(cost, mean0, cov0, H, policy=policy)
    rng = np.random.default_rng(6)
    x = rng.multivariate_normal(mean0, cov0, N)
    costs = np.zeros(N)
    for _ in range(H):
        x = x @ ctrl.A_tr.T + policy(x) @ ctrl.B_tr.T
        x[:, 4:] += rng.standard_normal((N, ctrl.B_r.shape[1])) @ ctrl.B_r.T
        costs += cost(x)
    # the sine makes the next state non-Gaussian: moment matching is close to Monte Carlo, not exact
    np.testing.assert_allclose(x.mean(0), means[-1], atol=0.02)
    np.testing.assert_allclose(np.cov(x.T), covs[-1], rtol=0.1, atol=2e-3)
    assert V == pytest.approx(costs.mean(), rel=0.05)
    # the small-signal equivalent of the law scores close to the law itself
    assert V == pytest.approx(ctrl.predicted_cost(cost, mean0, cov0, H), rel=0.05)
    with pytest.raises(ValueError, match="policy must act on"):
        ctrl.predict_trajectory(mean0, cov0, H, policy=LinearPolicy(np.ones((1, 4)), [0.0], 10.0))


def test_preview_helps_on_the_nonlinear_cartpole(cartpole, cp_sys, cp_Q, first_order):
    from gptrack_ctrl.simulate import evaluate

    ctrls = {f"Hr={Hr}": design_lq_tracker(cp_sys, Hr, Q=cp_Q, R=R0, reference=first_order, horizon=20,
                                           u_max=cartpole.u_max) for Hr in (1, 7)}
    table = evaluate(ctrls, cartpole, first_order, 4, 100, np.random.default_rng(7))
    assert table["Hr=7"] <= table["Hr=1"], table.to_markdown()
    assert np.all(table.costs[1] <= table.costs[0] + 0.02), table.costs  # on every reference, not on average


def test_sinusoid_tracked_with_finite_horizon_on_double_cartpole(double):
    sys = double.linearize()
    A, B = np.asarray(sys.A), np.asarray(sys.B)
    c = double.tracking_output
    S = cart_position_map(6, 2)
    ref = LinearReference.sinusoid(0.8, 0.05, 0.6, S)
    with pytest.raises(ValueError, match="horizon"):
        design_lq_tracker(sys, 1, Q=np.outer(c, c), R=1e-3, reference=ref)
    ctrl = design_lq_tracker(sys, 1, Q=np.outer(c, c), R=1e-3, reference=ref, horizon=100)  # 5 s
    assert ctrl.is_stable and ctrl.K.shape == (1, 8)
    rng = np.random.default_rng(3)
    T, settle = 600, 200  # 30 s, judge after 10 s
    for _ in range(3):
        r = ref.sample(T, rng)
        x, err = np.zeros(6), np.empty(T)
        for k in range(T):
            err[k] = c @ x - c @ S @ r[k]
            x = A @ x + B @ ctrl(x, r[k:k + 1])
        rms_ref = np.sqrt(np.mean((c @ S @ r[settle:].T) ** 2))
        assert np.sqrt(np.mean(err[settle:] ** 2)) < 0.02 * rms_ref
        assert np.abs(err[settle:]).max() < 0.05 * np.abs(r[:, 0]).max()


def test_action_clips_and_call_stacks_preview_current_first(cp_sys, cp_Q, first_order):
    ctrl = design_lq_tracker(cp_sys, 3, Q=cp_Q, R=R0, reference=first_order, u_max=2.0)
    x = np.array([0.01, -0.02, 0.005, 0.0])
    preview = np.array([[0.1], [0.2], [0.3]])
    expected = -(ctrl.K_x @ x + ctrl.K_r @ np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(ctrl(x, preview), np.clip(expected, -2, 2))
    np.testing.assert_allclose(ctrl(x, preview.ravel()), ctrl(x, preview))
    big = ctrl.action(np.r_[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    assert big.shape == (1,) and abs(big[0]) == 2.0
    free = design_lq_tracker(cp_sys, 3, Q=cp_Q, R=R0, reference=first_order)
    assert abs(free.action(np.r_[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])[0]) > 2.0
    with pytest.raises(ValueError, match="preview"):
        ctrl(x, np.zeros((2, 1)))
    with pytest.raises(ValueError, match="x_tr"):
        ctrl.action(np.zeros(5))


# ---------------------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------------------


def test_bad_inputs_raise(cp_sys, cp_Q, first_order):
    kw = dict(Q=cp_Q, R=R0, reference=first_order)
    with pytest.raises(ValueError, match="discrete-time"):
        design_lq_tracker(control.ss(cp_sys.A, cp_sys.B, np.eye(4), 0), 1, **kw)
    with pytest.raises(TypeError, match="StateSpace"):
        design_lq_tracker((cp_sys.A, cp_sys.B), 1, **kw)
    with pytest.raises(ValueError, match="Hr"):
        design_lq_tracker(cp_sys, 0, **kw)
    with pytest.raises(TypeError, match="Hr"):
        design_lq_tracker(cp_sys, 2.0, **kw)
    with pytest.raises(ValueError, match="horizon"):
        design_lq_tracker(cp_sys, 1, horizon=0, **kw)
    with pytest.raises(ValueError, match=r"Q must be a square matrix of shape \[4, 4\]"):
        design_lq_tracker(cp_sys, 1, Q=np.eye(3), R=R0, reference=first_order)
    with pytest.raises(ValueError, match="Q must be positive semi-definite"):
        design_lq_tracker(cp_sys, 1, Q=-np.eye(4), R=R0, reference=first_order)
    with pytest.raises(ValueError, match="Q contains NaN"):
        design_lq_tracker(cp_sys, 1, Q=np.full((4, 4), np.nan), R=R0, reference=first_order)
    with pytest.raises(ValueError, match="R must be positive definite"):
        design_lq_tracker(cp_sys, 1, Q=cp_Q, R=0.0, reference=first_order)
    with pytest.raises(ValueError, match=r"R must be a square matrix of shape \[1, 1\]"):
        design_lq_tracker(cp_sys, 1, Q=cp_Q, R=np.eye(2), reference=first_order)
    with pytest.raises(ValueError, match="reference"):
        design_lq_tracker(cp_sys, 1, Q=cp_Q, R=R0,
                          reference=LinearReference.first_order(0.9, 1.0, cart_position_map(6)))
    with pytest.raises(TypeError, match="reference"):
        design_lq_tracker(cp_sys, 1, Q=cp_Q, R=R0, reference=None)
    with pytest.raises(ValueError, match="u_max"):
        design_lq_tracker(cp_sys, 1, u_max=-1.0, **kw)
    # scalar and [1, 1] R are the same design
    np.testing.assert_array_equal(design_lq_tracker(cp_sys, 2, Q=cp_Q, R=[[R0]], reference=first_order).K,
                                  design_lq_tracker(cp_sys, 2, **kw).K)


def test_unstabilisable_plant_pair_raises():
    ref = LinearReference.first_order(0.5, 1.0, [[1.0], [0.0]])
    bad = control.ss(np.diag([1.5, 0.5]), [[0.0], [1.0]], np.eye(2), 0, 0.1)  # unstable mode not actuated
    with pytest.raises(ValueError, match="not stabilisable"):
        design_lq_tracker(bad, 2, Q=np.eye(2), R=1.0, reference=ref)
    ok = control.ss(np.diag([0.9, 1.5]), [[0.0], [1.0]], np.eye(2), 0, 0.1)  # uncontrollable but stable
    assert design_lq_tracker(ok, 2, Q=np.eye(2), R=1.0, reference=ref).is_stable


def test_unit_circle_mode_unseen_by_Q_raises():
    ref = LinearReference.first_order(0.5, 1.0, [[1.0], [0.0]])
    sys = control.ss(np.diag([1.0, 0.5]), np.eye(2)[:, :1] + np.eye(2)[:, 1:], np.eye(2), 0, 0.1)
    with pytest.raises(ValueError, match="Q"):
        design_lq_tracker(sys, 1, Q=np.diag([0.0, 1.0]), R=1.0, reference=ref)


# ---------------------------------------------------------------------------------------------------------
# persistence, repr, tuning
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("horizon, u_max", [(None, 10.0), (20, None)])
def test_save_load_round_trip(tmp_path, horizon, u_max, cp_sys, cp_Q, first_order):
    ctrl = design_lq_tracker(cp_sys, 4, Q=cp_Q, R=R0, reference=first_order, horizon=horizon, u_max=u_max)
    path = ctrl.save(tmp_path / "tracker")
    assert path.suffix == ".npz"
    for back in (LQTracker.load(path), load(path)):
        for name in ("K", "A_tr", "B_tr", "Q_tr", "C_r", "P", "Q", "R"):
            np.testing.assert_array_equal(getattr(back, name), getattr(ctrl, name))
        assert (back.Hr, back.n, back.m, back.p, back.horizon, back.dt) == (4, 4, 1, 1, horizon, cp_sys.dt)
        assert (back.u_max is None) == (u_max is None)
        x_tr = np.linspace(-1, 1, 8)
        np.testing.assert_array_equal(back.action(x_tr), ctrl.action(x_tr))
        assert repr(back) == repr(ctrl)
    np.savez(tmp_path / "other.npz", meta=np.array('{"kind": "LinearPolicy", "format": 1}'), K=ctrl.K)
    with pytest.raises(ValueError, match="LQTracker"):
        load(tmp_path / "other.npz")


def test_repr_is_readable(cp_sys, cp_Q, first_order):
    text = repr(design_lq_tracker(cp_sys, 7, Q=cp_Q, R=5e-4, reference=first_order, horizon=20, u_max=10.0))
    for part in ("LQTracker", "Hr=7", "receding horizon H=20", "R=0.0005", "u_max=10.0"):
        assert part in text, text
    assert "infinite horizon" in repr(design_lq_tracker(cp_sys, 1, Q=cp_Q, R=R0, reference=first_order))


def test_tune_picks_the_lowest_cost_and_is_reproducible(cartpole, first_order):
    grid = [1e-4, 1e-2, 1.0]
    best, sweep = tune_lq_tracker(cartpole, first_order, 2, grid, horizon=20, n_trajectories=3, T=60,
                                  rng=np.random.default_rng(0))
    assert isinstance(sweep, LQSweep) and sweep.mean.shape == (3,) and sweep.stderr.shape == (3,)
    assert sweep.best == int(np.argmin(sweep.mean)) and best is sweep.trackers[sweep.best]
    assert best.R[0, 0] == sweep.best_R and best.u_max[0] == cartpole.u_max and best.Hr == 2
    assert sweep.best_R == 1e-2  # R = 1e-4 drops the pole, R = 1 barely moves
    assert sweep.table.costs.shape == (4, 3) and sweep.table.names[-1] == "zero"
    md = sweep.to_markdown()
    assert "| R | average stage cost | std. error | falls |" in md and "**0.01**" in md
    assert sweep.falls[0] > 0 and f"| 0.0001 | {sweep.mean[0]:.4f} | {sweep.stderr[0]:.4f} | {sweep.falls[0]}/3 |" in md
    _, again = tune_lq_tracker(cartpole, first_order, 2, grid, horizon=20, n_trajectories=3, T=60,
                               rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again.mean, sweep.mean)
    assert 0 < sweep.zero_cost <= 1 and "zero input" in md
    # common random numbers across preview lengths: identical references, initial states and noise
    _, s1 = tune_lq_tracker(cartpole, first_order, 1, grid[1:2], n_trajectories=2, T=30, pad_Hr=3,
                            rng=np.random.default_rng(5))
    _, s3 = tune_lq_tracker(cartpole, first_order, 3, grid[1:2], n_trajectories=2, T=30, pad_Hr=3,
                            rng=np.random.default_rng(5))
    np.testing.assert_array_equal(s1.table.costs[-1], s3.table.costs[-1])
    assert not np.array_equal(s1.table.costs[0], s3.table.costs[0])
    with pytest.raises(ValueError, match="R_grid"):
        tune_lq_tracker(cartpole, first_order, 1, [1e-3, -1.0], rng=np.random.default_rng(0))
    _, seeded = tune_lq_tracker(cartpole, first_order, 1, grid[1:2], n_trajectories=2, T=30, pad_Hr=3, rng=5)
    np.testing.assert_array_equal(seeded.table.costs, s1.table.costs)  # an int seeds default_rng
    with pytest.raises(TypeError, match="rng"):
        tune_lq_tracker(cartpole, first_order, 1, grid, rng=None)


def test_tune_scores_each_weight_from_the_initial_spread_it_is_given(cartpole, first_order):
    """x0_std reaches the evaluation: the sweep's costs are those of evaluate() with that spread."""
    from gptrack_ctrl.simulate import evaluate

    grid = [1e-2, 1e-1]
    best, sweep = tune_lq_tracker(cartpole, first_order, 1, grid, horizon=20, n_trajectories=2, T=40,
                                  rng=np.random.default_rng(4), x0_std=0.01)
    table = evaluate(dict(zip(["a", "b"], sweep.trackers)), cartpole, first_order, 2, 40, np.random.default_rng(4),
                     x0_std=0.01)
    np.testing.assert_allclose(sweep.mean, table.mean, rtol=1e-12)
    _, wide = tune_lq_tracker(cartpole, first_order, 1, grid, horizon=20, n_trajectories=2, T=40,
                              rng=np.random.default_rng(4))
    assert not np.allclose(wide.mean, sweep.mean)


def test_tune_with_an_observer_scores_every_weight_with_the_estimator_in_the_loop(cartpole, first_order):
    """``observer=``: each design runs as OutputFeedback on the measurement; the best comes back wrapped."""
    from gptrack_ctrl.estimate import KalmanObserver, OutputFeedback
    from gptrack_ctrl.simulate import evaluate

    C_y = np.eye(4)[[0, 2]]

    def kf() -> KalmanObserver:
        return KalmanObserver(cartpole.linearize(), C_y, measurement_std=0.01)

    grid = [3e-3, 1e-1]
    best, sweep = tune_lq_tracker(cartpole, first_order, 2, grid, horizon=20, n_trajectories=2, T=40,
                                  rng=np.random.default_rng(3), observer=kf, measurement_std=0.02)
    assert isinstance(best, OutputFeedback) and best.controller is sweep.trackers[sweep.best]
    assert isinstance(best.observer, KalmanObserver) and best.Hr == 2
    np.testing.assert_array_equal(best.estimate, np.zeros(4))  # a fresh observer, at its initial belief
    wrapped = {f"R={r}": OutputFeedback(t, kf()) for r, t in zip(grid, sweep.trackers)}
    table = evaluate(wrapped, cartpole, first_order, 2, 40, np.random.default_rng(3), measurement=C_y,
                     measurement_std=0.02)
    np.testing.assert_allclose(sweep.mean, table.mean, rtol=1e-12)
    _, full = tune_lq_tracker(cartpole, first_order, 2, grid, horizon=20, n_trajectories=2, T=40,
                              rng=np.random.default_rng(3))
    assert not np.allclose(full.mean, sweep.mean)  # the estimate costs something
    with pytest.raises(ValueError, match="observer"):
        tune_lq_tracker(cartpole, first_order, 2, grid, rng=np.random.default_rng(3), measurement_std=0.01)
    with pytest.raises(TypeError, match="factory"):
        tune_lq_tracker(cartpole, first_order, 2, grid, rng=np.random.default_rng(3), observer=kf())


def test_tune_avoiding_falls_keeps_the_cheapest_weight_that_never_drops_the_pole(cartpole, first_order):
    grid = [3e-4, 1e-3, 1e-2, 1e-1]
    kwargs = {"horizon": 20, "n_trajectories": 3, "T": 60}
    _, plain = tune_lq_tracker(cartpole, first_order, 2, grid, rng=np.random.default_rng(2), **kwargs)
    best, safe = tune_lq_tracker(cartpole, first_order, 2, grid, rng=np.random.default_rng(2), avoid_falls=True,
                                 **kwargs)
    np.testing.assert_array_equal(plain.mean, safe.mean)  # the same rollouts, another choice rule
    assert plain.falls[0] > 0 and (plain.falls == 0).any()
    no_fall = np.flatnonzero(safe.falls == 0)
    assert safe.best == no_fall[np.argmin(safe.mean[no_fall])] and best is safe.trackers[safe.best]
    assert plain.best == int(np.argmin(plain.mean))
    # when every weight drops the pole somewhere, the cheapest wins
    _, worst = tune_lq_tracker(cartpole, first_order, 2, grid[:1], rng=np.random.default_rng(2), avoid_falls=True,
                               **kwargs)
    assert worst.falls[0] > 0 and worst.best == 0


def test_tune_designs_on_the_model_it_is_given_and_scores_on_the_plant(cartpole, first_order):
    """``model=``: every tracker is the design on that linear model; the costs are still the plant's."""
    from gptrack_ctrl.simulate import evaluate

    model = CartPole(l=0.7).linearize()
    grid = [1e-2, 1e-1]
    _, sweep = tune_lq_tracker(cartpole, first_order, 1, grid, horizon=20, n_trajectories=2, T=40,
                               rng=np.random.default_rng(4), model=model)
    c = cartpole.tracking_output
    for R, tracker in zip(grid, sweep.trackers):
        expected = design_lq_tracker(model, 1, Q=np.outer(c, c), R=R, reference=first_order, horizon=20)
        np.testing.assert_allclose(tracker.K, expected.K, rtol=1e-12)
    table = evaluate(dict(zip(["a", "b"], sweep.trackers)), cartpole, first_order, 2, 40, np.random.default_rng(4))
    np.testing.assert_allclose(sweep.mean, table.mean, rtol=1e-12)
    _, own = tune_lq_tracker(cartpole, first_order, 1, grid, horizon=20, n_trajectories=2, T=40,
                             rng=np.random.default_rng(4))
    assert not np.allclose(own.trackers[0].K, sweep.trackers[0].K)
