"""Augmented-state belief propagation: one step against Monte Carlo, exact gradient against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gptrack_ctrl._numpy_api import float64
from gptrack_ctrl.costs import SaturatingCost, tracking_cost
from gptrack_ctrl.dynamics import DynamicsModel
from gptrack_ctrl.gp import GPModel, pair_weights
from gptrack_ctrl.policies import (
    LinearPolicy,
    NestedQuadraticPolicy,
    NestedSaturatedPolicy,
    QuadraticPolicy,
    SaturatedLinearPolicy,
    SaturatedQuadraticPolicy,
)
from gptrack_ctrl.propagate import (
    Belief,
    Problem,
    long_term_cost,
    noisy_policy_moments,
    one_step,
    predict_trajectory,
    propagate_step,
)
from gptrack_ctrl.reference import LinearReference

N_STATE, N_INPUT, HR = 2, 1, 2
Q_DIM = N_STATE + HR


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.5, 1.5, (40, N_STATE + N_INPUT))
    Y = np.column_stack([0.3 * np.sin(2 * X[:, 0]) + 0.2 * X[:, 2], 0.4 * np.cos(X[:, 1] + X[:, 2])])
    gp = GPModel(X, Y, lengthscales=[[0.8, 1.2, 1.0], [1.1, 0.7, 0.9]], signal_std=[0.4, 0.5],
                 noise_std=[0.05, 0.08])
    S = np.array([[1.0], [0.0]])
    ref = LinearReference.first_order(0.9, 0.5, S)
    mean = np.array([0.2, -0.3, 0.4, 0.1])
    L = 0.25 * rng.standard_normal((Q_DIM, Q_DIM))
    cov = L @ L.T + 0.02 * np.eye(Q_DIM)
    return gp, ref, mean, cov


def make_policy(kind, rng):
    """A linear policy on the 4-dim augmented state, a quadratic one with the same K and random L, or the
    clipped linear one with the same small-signal gain (whose bound the belief reaches)."""
    lin = LinearPolicy(np.array([[0.8, -0.5, 0.6, 0.3]]), [0.1], [2.0])
    if kind == "saturated":
        return SaturatedLinearPolicy(2.0 * lin.K, [0.2], 0.5)
    if kind == "saturated-quadratic":
        return SaturatedQuadraticPolicy(2.0 * lin.K, 0.4 * rng.standard_normal((1, 10)), [0.2], 0.5)
    if kind == "nested-saturated":
        return NestedSaturatedPolicy.from_linear(make_policy("saturated", rng), [0, 2, 3], c=0.2)
    if kind == "nested-quadratic":
        nested = make_policy("nested-saturated", rng)  # neither draws from rng
        return NestedQuadraticPolicy(nested.K, 0.4 * rng.standard_normal((1, 10)), nested.G, nested.b, nested.log_c,
                                     nested.u_max, inner=nested.inner)
    return lin if kind == "linear" else QuadraticPolicy(lin.K, 0.2 * rng.standard_normal((1, 10)), [0.1], [2.0])


OBS_VAR = np.array([0.04, 0.09])  # noise variances on the two plant states that a policy may see


def noisy_moments(policy, mean, cov, obs_var):
    """``noisy_policy_moments`` as numpy arrays, ``obs_var`` [n] on the plant states (0 on the preview)."""
    full = np.concatenate([obs_var, np.zeros(Q_DIM - N_STATE)])
    with jax.enable_x64(True):
        return [np.asarray(a) for a in noisy_policy_moments(policy, jnp.asarray(mean), jnp.asarray(cov),
                                                            jnp.asarray(full))]


def sample_step(gp, ref, policy, mean, cov, n_samples, rng, state_inputs=None, obs_var=None):
    """Monte Carlo of one step from the joint Gaussian of (x_tr, u) that the step forms.

    The GP sees the states ``state_inputs`` (all by default) and the input; with ``obs_var`` the policy sees
    the plant state plus noise of that variance.
    """
    Mu, Su, Cu = policy.moments(mean, cov) if obs_var is None else noisy_moments(policy, mean, cov, obs_var)
    jm = np.concatenate([mean, Mu])
    jc = np.block([[cov, Cu], [Cu.T, Su]])
    z = rng.multivariate_normal(jm, jc, n_samples, method="eigh")
    x, xr, u = z[:, :N_STATE], z[:, N_STATE:Q_DIM], z[:, Q_DIM:]
    fm, fv = gp.predict(np.column_stack([x if state_inputs is None else x[:, state_inputs], u]))
    delta = fm + np.sqrt(fv + gp.noise_std**2) * rng.standard_normal(fm.shape)
    A_r, B_r, _ = ref.augment(HR)
    xr_next = xr @ A_r.T + rng.standard_normal((n_samples, B_r.shape[1])) @ B_r.T
    return np.column_stack([x + delta, xr_next])


@pytest.mark.parametrize("kind", ["linear", "quadratic", "saturated", "saturated-quadratic", "nested-saturated",
                                  "nested-quadratic"])
def test_one_step_against_monte_carlo(problem, kind):
    gp, ref, mean, cov = problem
    rng = np.random.default_rng(1)
    policy = make_policy(kind, rng)
    m1, S1 = one_step(policy, gp, ref, mean, cov)
    n = 400_000
    samples = sample_step(gp, ref, policy, mean, cov, n, rng)
    mc_mean, mc_cov = samples.mean(0), np.cov(samples.T)
    se_mean = np.sqrt(np.diag(mc_cov) / n)
    np.testing.assert_array_less(np.abs(mc_mean - m1), 5 * se_mean + 1e-4)
    sd = np.sqrt(np.diag(mc_cov))
    se_cov = np.sqrt((np.outer(sd, sd) ** 2 + mc_cov**2) / n)  # std error of a sample covariance
    np.testing.assert_array_less(np.abs(mc_cov - S1), 5 * se_cov + 1e-4)
    # all blocks are non-trivial, in particular the state-reference cross-covariance
    assert np.min(np.abs(S1[:N_STATE, N_STATE:])) > 10 * np.max(se_cov)


@pytest.mark.parametrize("kind", ["linear", "saturated"])
def test_moments_of_a_policy_that_sees_a_noisy_state_against_monte_carlo(problem, kind):
    """u = policy(x_tr + v): mean, variance and cov(x_tr, u) (through the noise-free x_tr) of the samples, for
    the policies whose moments are exact (the quadratic ones approximate the pre-sine signal as Gaussian)."""
    _, _, mean, cov = problem
    rng = np.random.default_rng(5)
    policy = make_policy(kind, rng)
    M, S, C = noisy_moments(policy, mean, cov, OBS_VAR)
    n = 400_000
    x = rng.multivariate_normal(mean, cov, n, method="eigh")
    v = np.column_stack([np.sqrt(OBS_VAR) * rng.standard_normal((n, N_STATE)), np.zeros((n, Q_DIM - N_STATE))])
    u = policy(x + v)
    joint = np.cov(np.column_stack([x, u]).T)
    mc_C, mc_S = joint[:Q_DIM, Q_DIM:], joint[Q_DIM:, Q_DIM:]
    sd = np.sqrt(np.diag(joint))
    se = np.sqrt((np.outer(sd, sd) ** 2 + joint**2) / n)
    np.testing.assert_array_less(np.abs(u.mean(0) - M), 5 * np.sqrt(np.diag(mc_S) / n) + 1e-4)
    np.testing.assert_array_less(np.abs(mc_S - S), 5 * se[Q_DIM:, Q_DIM:] + 1e-4)
    np.testing.assert_array_less(np.abs(mc_C - C), 5 * se[:Q_DIM, Q_DIM:] + 1e-4)
    # the noise changes the moments by more than the Monte Carlo error
    M0, S0, C0 = policy.moments(mean, cov)
    assert np.max(np.abs(S - S0)) > 10 * np.max(se[Q_DIM:, Q_DIM:]) or np.max(np.abs(C - C0)) > 10 * np.max(se)


@pytest.mark.parametrize("kind", ["quadratic", "saturated-quadratic"])
def test_a_quadratic_policy_on_a_noisy_state_has_its_moments_at_the_noisy_belief(problem, kind):
    """M and S are the policy's moments at cov + diag(noise); C = cov(x_tr, u) = cov inv(cov_v) cov(x_tr + v, u),
    the identity that the Monte Carlo samples of u = policy(x_tr + v) satisfy too."""
    _, _, mean, cov = problem
    rng = np.random.default_rng(7)
    policy = make_policy(kind, rng)
    cov_v = cov + np.diag(np.concatenate([OBS_VAR, np.zeros(Q_DIM - N_STATE)]))
    M, S, C = noisy_moments(policy, mean, cov, OBS_VAR)
    Mv, Sv, Cv = policy.moments(mean, cov_v)
    np.testing.assert_allclose(M, Mv, rtol=1e-12)
    np.testing.assert_allclose(S, Sv, rtol=1e-12)
    np.testing.assert_allclose(C, cov @ np.linalg.solve(cov_v, Cv), rtol=1e-9, atol=1e-14)
    n = 400_000
    x = rng.multivariate_normal(mean, cov, n, method="eigh")
    y = x + np.column_stack([np.sqrt(OBS_VAR) * rng.standard_normal((n, N_STATE)), np.zeros((n, Q_DIM - N_STATE))])
    u = policy(y)[:, 0]
    c_xu = (x - x.mean(0)).T @ (u - u.mean()) / n
    c_yu = (y - y.mean(0)).T @ (u - u.mean()) / n
    # c_xu - cov inv(cov_v) c_yu is the sample covariance of u with x - E[x | y], which is independent of y
    sd_e = np.sqrt(np.clip(np.diag(cov - cov @ np.linalg.solve(cov_v, cov)), 0, None))  # 0 on the preview
    np.testing.assert_array_less(np.abs(c_xu - cov @ np.linalg.solve(cov_v, c_yu)), 5 * np.std(u) * sd_e / np.sqrt(n)
                                 + 1e-12)


def test_one_step_with_a_noisy_policy_input_against_monte_carlo(problem):
    gp, ref, mean, cov = problem
    rng = np.random.default_rng(6)
    policy = make_policy("quadratic", rng)
    m1, S1 = one_step(policy, gp, ref, mean, cov, obs_noise_var=OBS_VAR)
    n = 400_000
    samples = sample_step(gp, ref, policy, mean, cov, n, rng, obs_var=OBS_VAR)
    mc_mean, mc_cov = samples.mean(0), np.cov(samples.T)
    np.testing.assert_array_less(np.abs(mc_mean - m1), 5 * np.sqrt(np.diag(mc_cov) / n) + 1e-4)
    sd = np.sqrt(np.diag(mc_cov))
    np.testing.assert_array_less(np.abs(mc_cov - S1), 5 * np.sqrt((np.outer(sd, sd) ** 2 + mc_cov**2) / n) + 1e-4)
    m0, S0 = one_step(policy, gp, ref, mean, cov)
    assert np.max(np.abs(S1 - S0)) > 1e-3
    # zero noise is the noise-free step; a scalar is broadcast over the plant states
    np.testing.assert_allclose(one_step(policy, gp, ref, mean, cov, obs_noise_var=0.0)[1], S0, atol=1e-10)
    np.testing.assert_allclose(one_step(policy, gp, ref, mean, cov, obs_noise_var=0.05)[1],
                               one_step(policy, gp, ref, mean, cov, obs_noise_var=[0.05, 0.05])[1], atol=1e-14)


def test_one_step_with_a_gp_that_sees_only_some_states_against_monte_carlo(problem):
    """A model that leaves state 0 out of the GP inputs: V = P^T V_z carries cov((x, u), Delta) back."""
    _, ref, mean, cov = problem
    rng = np.random.default_rng(11)
    X = rng.uniform(-1.5, 1.5, (40, 2))                                  # (x_1, u)
    Y = np.column_stack([0.3 * np.sin(2 * X[:, 0]) + 0.4 * X[:, 1], 0.4 * np.cos(X[:, 0] + X[:, 1])])
    gp = GPModel(X, Y, lengthscales=[[0.8, 1.0], [1.1, 0.9]], signal_std=[0.4, 0.5], noise_std=[0.05, 0.08])
    model = DynamicsModel(gp, N_STATE, N_INPUT, state_inputs=[1])
    policy = make_policy("linear", rng)
    m1, S1 = one_step(policy, model, ref, mean, cov)
    n = 400_000
    samples = sample_step(gp, ref, policy, mean, cov, n, rng, state_inputs=[1])
    mc_mean, mc_cov = samples.mean(0), np.cov(samples.T)
    np.testing.assert_array_less(np.abs(mc_mean - m1), 5 * np.sqrt(np.diag(mc_cov) / n) + 1e-4)
    sd = np.sqrt(np.diag(mc_cov))
    np.testing.assert_array_less(np.abs(mc_cov - S1), 5 * np.sqrt((np.outer(sd, sd) ** 2 + mc_cov**2) / n) + 1e-4)
    # state 0 is not a GP input, yet its covariance with x'_1 changes through Delta's dependence on u
    assert abs(S1[0, 1] - cov[0, 1]) > 1e-2


def test_a_batch_of_start_beliefs_is_the_mean_of_their_costs(problem):
    gp, ref, mean, cov = problem
    policy = make_policy("linear", np.random.default_rng(4))
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r, sigma_c=0.5)
    mean_b, cov_b = mean + 0.3, 0.5 * cov
    v1, g1 = long_term_cost(policy, gp, ref, cost, mean, cov, 5, grad=True)
    v2, g2 = long_term_cost(policy, gp, ref, cost, mean_b, cov_b, 5, grad=True)
    v, g = long_term_cost(policy, gp, ref, cost, np.stack([mean, mean_b]), np.stack([cov, cov_b]), 5, grad=True)
    assert v == pytest.approx(0.5 * (v1 + v2), rel=1e-12)
    np.testing.assert_allclose(g, 0.5 * (g1 + g2), rtol=1e-10, atol=1e-14)
    with pytest.raises(ValueError, match=r"cov0 must be \[B, q, q\]"):
        long_term_cost(policy, gp, ref, cost, np.stack([mean, mean_b]), cov, 5)
    with pytest.raises(ValueError, match="one start belief"):
        predict_trajectory(policy, gp, ref, cost, np.stack([mean, mean_b]), np.stack([cov, cov_b]), 5)


def test_one_reference_per_start_belief_is_the_mean_of_their_costs(problem):
    """A batch of start beliefs with a reference each (the same filter, other noise) costs the mean of the
    beliefs propagated one by one with their own reference, value and gradient."""
    gp, ref, mean, cov = problem
    fast = ref.with_noise(1.5)
    policy = make_policy("linear", np.random.default_rng(4))
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r, sigma_c=0.5)
    mean_b, cov_b = mean + 0.3, 0.5 * cov
    v1, g1 = long_term_cost(policy, gp, ref, cost, mean, cov, 5, grad=True)
    v2, g2 = long_term_cost(policy, gp, fast, cost, mean_b, cov_b, 5, grad=True)
    means, covs = np.stack([mean, mean_b]), np.stack([cov, cov_b])
    v, g = long_term_cost(policy, gp, [ref, fast], cost, means, covs, 5, grad=True)
    assert v == pytest.approx(0.5 * (v1 + v2), rel=1e-12)
    np.testing.assert_allclose(g, 0.5 * (g1 + g2), rtol=1e-10, atol=1e-14)
    assert abs(v2 - long_term_cost(policy, gp, ref, cost, mean_b, cov_b, 5)) > 1e-3   # the noise matters here
    with pytest.raises(ValueError, match="needs as many start beliefs"):
        long_term_cost(policy, gp, [ref, fast], cost, mean, cov, 5)
    with pytest.raises(ValueError, match="needs as many start beliefs"):
        long_term_cost(policy, gp, [ref, fast, ref], cost, means, covs, 5)
    with pytest.raises(TypeError, match="sequence of them"):
        long_term_cost(policy, gp, [ref, "fast"], cost, means, covs, 5)
    other = LinearReference(0.5 * ref.A_f, ref.B_f, ref.S)
    with pytest.raises(ValueError, match="may differ only in their noise"):
        long_term_cost(policy, gp, [ref, other], cost, means, covs, 5)


def test_the_models_pair_weights_are_kept_and_are_the_propagations_own(problem):
    gp, ref, mean, cov = problem
    W = gp.pair_weights
    assert W is gp.pair_weights                                     # formed once, then kept
    A_r, B_r, _ = ref.augment(HR)
    policy = make_policy("quadratic", np.random.default_rng(5))
    with float64():
        np.testing.assert_array_equal(np.asarray(W), np.asarray(pair_weights(gp.factors)))
        given = Problem(gp.factors, np.eye(gp.D), A_r, B_r, weights=W)
        formed = Problem(gp.factors, np.eye(gp.D), A_r, B_r)        # weights formed inside the step
        belief = Belief(jnp.asarray(mean), jnp.asarray(cov))
        a, b = propagate_step(policy, belief, given), propagate_step(policy, belief, formed)
    np.testing.assert_allclose(np.asarray(a.mean), np.asarray(b.mean), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(np.asarray(a.cov), np.asarray(b.cov), rtol=1e-13, atol=1e-15)


def test_predict_trajectory_consistent_with_long_term_cost(problem):
    gp, ref, mean, cov = problem
    policy = LinearPolicy(np.array([[0.8, -0.5, 0.6, 0.3]]), [0.1], [2.0])
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r, sigma_c=0.5)
    means, covs, costs = predict_trajectory(policy, gp, ref, cost, mean, cov, 6)
    assert means.shape == (6, Q_DIM) and covs.shape == (6, Q_DIM, Q_DIM)
    m1, S1 = one_step(policy, gp, ref, mean, cov)
    np.testing.assert_allclose(means[0], m1, atol=1e-12)
    np.testing.assert_allclose(covs[0], S1, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(covs) > -1e-10)
    assert costs[0] == pytest.approx(cost.expected(means[0], covs[0]))
    assert long_term_cost(policy, gp, ref, cost, mean, cov, 6) == pytest.approx(costs.sum(), rel=1e-12)


def test_preview_block_is_the_references_float64_predict(problem):
    """The preview part of every propagated belief is the reference's own Kalman predict in float64 (the
    propagation's reference matrices were once built as float32, off by about 1e-8)."""
    gp, ref, mean, cov = problem
    policy = make_policy("saturated", np.random.default_rng(5))
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r, sigma_c=0.5)
    means, covs, _ = predict_trajectory(policy, gp, ref, cost, mean, cov, 5)
    m_r, P_r = mean[N_STATE:], cov[N_STATE:, N_STATE:]
    for k in range(5):
        m_r, P_r, _ = ref.predict(m_r, P_r, HR)
        np.testing.assert_allclose(means[k, N_STATE:], m_r, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(covs[k, N_STATE:, N_STATE:], P_r, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("obs_var", [None, OBS_VAR])
@pytest.mark.parametrize("kind", ["linear", "saturated-quadratic"])
def test_input_weight_adds_the_expected_input_energy(problem, kind, obs_var):
    """``V(rho) = V(0) + rho sum_k E[u_k^T u_k]``, with the input moments of each step's belief (the start and
    the first H - 1 predicted ones) computed outside the propagation."""
    gp, ref, mean, cov = problem
    policy = make_policy(kind, np.random.default_rng(4))
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r, sigma_c=0.5)
    H, rho = 6, 0.3
    means, covs, costs = predict_trajectory(policy, gp, ref, cost, mean, cov, H, obs_noise_var=obs_var)
    energy = []
    for m, S in zip([mean, *means[:-1]], [cov, *covs[:-1]]):
        M_u, S_u = (noisy_moments(policy, m, S, obs_var) if obs_var is not None else policy.moments(m, S))[:2]
        energy.append(M_u @ M_u + np.trace(S_u))
    _, _, costs_rho = predict_trajectory(policy, gp, ref, cost, mean, cov, H, obs_noise_var=obs_var,
                                         input_weight=rho)
    np.testing.assert_allclose(costs_rho, costs + rho * np.array(energy), rtol=1e-10)
    assert min(energy) > 1e-3
    v0 = long_term_cost(policy, gp, ref, cost, mean, cov, H, obs_noise_var=obs_var)
    assert long_term_cost(policy, gp, ref, cost, mean, cov, H, obs_noise_var=obs_var, input_weight=rho) == \
        pytest.approx(v0 + rho * sum(energy), rel=1e-10)
    assert long_term_cost(policy, gp, ref, cost, mean, cov, H, obs_noise_var=obs_var, input_weight=0.0) == v0


def test_scaled_increments_are_the_gp_of_scaled_targets(problem):
    """``delta_scale = d`` is the model ``x' = x + d * Delta + w``: the same step as a GP trained on targets scaled
    by ``d`` (signal and noise std scaled alike, so its posterior is ``d`` times the original's), up to that
    GP's scaled process noise. A scale of ones is the GP itself."""
    gp, ref, mean, cov = problem
    policy = make_policy("quadratic", np.random.default_rng(6))
    d = np.array([0.9, 1.2])
    scaled = GPModel(gp.X, gp.Y * d, lengthscales=gp.lengthscales, signal_std=gp.signal_std * d,
                     noise_std=gp.noise_std * d)
    m_d, S_d = one_step(policy, gp, ref, mean, cov, delta_scale=d)
    m_s, S_s = one_step(policy, scaled, ref, mean, cov)
    np.testing.assert_allclose(m_d, m_s, rtol=1e-10, atol=1e-12)
    S_s = S_s - np.pad(np.diag((d**2 - 1) * gp.noise_std**2), (0, Q_DIM - N_STATE))
    np.testing.assert_allclose(S_d, S_s, rtol=1e-9, atol=1e-12)
    m1, S1 = one_step(policy, gp, ref, mean, cov)
    assert np.abs(m_d - m1).max() > 1e-3
    m_ones, S_ones = one_step(policy, gp, ref, mean, cov, delta_scale=np.ones(N_STATE))
    np.testing.assert_allclose(m_ones, m1, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(S_ones, S1, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("kind, obs_var, rho, delta", [
    ("linear", None, 0.0, None), ("quadratic", None, 0.0, None), ("saturated", None, 0.0, None),
    ("saturated-quadratic", None, 0.0, None), ("quadratic", OBS_VAR, 0.0, None), ("saturated", OBS_VAR, 0.0, None),
    ("linear", None, 0.2, None), ("saturated", OBS_VAR, 0.2, None), ("quadratic", None, 0.0, [0.9, 1.1])])
def test_gradient_against_central_differences(problem, kind, obs_var, rho, delta):
    gp, ref, mean, cov = problem
    rng = np.random.default_rng(2)
    policy = make_policy(kind, rng)
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r, sigma_c=0.5)
    H = 8

    def V(pol, grad=False):
        return long_term_cost(pol, gp, ref, cost, mean, cov, H, grad=grad, obs_noise_var=obs_var,
                              input_weight=rho, delta_scale=delta)

    value, grad = V(policy, grad=True)
    theta = policy.params
    fd = np.empty_like(theta)
    for i in range(len(theta)):
        h = 1e-5 * max(1.0, abs(theta[i]))
        e = np.zeros_like(theta)
        e[i] = h
        fd[i] = (V(policy.with_params(theta + e)) - V(policy.with_params(theta - e))) / (2 * h)
    assert value == pytest.approx(V(policy))
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * np.abs(fd).max())
    assert np.abs(grad).max() > 1e-3


def test_bad_inputs_raise(problem):
    gp, ref, mean, cov = problem
    policy = LinearPolicy(np.zeros((1, Q_DIM)), [0.0], [2.0])
    cost = tracking_cost(np.diag([1.0, 0.0]), ref.augment(HR).C_r)
    with pytest.raises(ValueError, match=r"mean0 must have shape \[4\]"):
        long_term_cost(policy, gp, ref, cost, mean[:3], cov, 5)
    with pytest.raises(ValueError, match="H must be >= 1"):
        long_term_cost(policy, gp, ref, cost, mean, cov, 0)
    with pytest.raises(ValueError, match="cost acts on"):
        long_term_cost(policy, gp, ref, SaturatingCost(np.eye(3)), mean, cov, 5)
    with pytest.raises(ValueError, match="n \\+ m"):
        long_term_cost(LinearPolicy(np.zeros((2, Q_DIM)), [0.0, 0.0], [1.0, 1.0]), gp, ref, cost, mean, cov, 5)
    with pytest.raises(TypeError, match="model must be"):
        long_term_cost(policy, object(), ref, cost, mean, cov, 5)
    with pytest.raises(ValueError, match="obs_noise_var must be finite and >= 0"):
        long_term_cost(policy, gp, ref, cost, mean, cov, 5, obs_noise_var=[0.1, -0.1])
    with pytest.raises(ValueError, match=r"obs_noise_var must have shape \[2\]"):
        long_term_cost(policy, gp, ref, cost, mean, cov, 5, obs_noise_var=[0.1, 0.1, 0.1])
    for bad in (-0.1, np.nan, np.inf, [0.1, 0.2], True):
        with pytest.raises(ValueError, match="input_weight must be"):
            long_term_cost(policy, gp, ref, cost, mean, cov, 5, input_weight=bad)
    for bad in ([1.0, -0.1], [1.0, np.nan], [1.0, 1.0, 1.0]):
        with pytest.raises(ValueError, match="delta_scale must"):
            long_term_cost(policy, gp, ref, cost, mean, cov, 5, delta_scale=bad)
