"""Tests of the sine-squashed and clipped linear and quadratic policies and their Gaussian moments."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from jax.flatten_util import ravel_pytree
from jax.test_util import check_grads

from gptrack_ctrl.policies import (
    LinearPolicy,
    NestedQuadraticPolicy,
    NestedSaturatedPolicy,
    QuadraticPolicy,
    SaturatedLinearPolicy,
    SaturatedQuadraticPolicy,
    clip_moments,
    linear_moments,
    load_policy,
    n_pairs,
    pairwise_indices,
    pairwise_product_moments,
    policy_from_dict,
    quadratic_moments,
    quadratic_v_moments,
    sin_moments,
)

N_MC = 200_000
Z = 5.0  # tolerance in standard errors (fixed seeds; ~1e-6 false-alarm rate per entry)


# ---------------------------------------------------------------------------------------------------------
# Monte Carlo helpers
# ---------------------------------------------------------------------------------------------------------


def mc_stats(x: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray]:
    """Sample mean/cov(u)/cov(x, u) with the standard error of every entry."""
    n = len(u)
    xc, uc = x - x.mean(0), u - u.mean(0)
    uu = uc[:, :, None] * uc[:, None, :]
    xu = xc[:, :, None] * uc[:, None, :]
    return {
        "M": u.mean(0), "M_se": u.std(0) / np.sqrt(n),
        "S": uu.mean(0), "S_se": uu.std(0) / np.sqrt(n),
        "C": xu.mean(0), "C_se": xu.std(0) / np.sqrt(n),
    }


def assert_mc(stats: dict[str, np.ndarray], M: np.ndarray, S: np.ndarray, C: np.ndarray, slack: float = 0.0):
    """Every entry of (M, S, C) within Z standard errors (+ ``slack``) of the Monte Carlo estimate."""
    for key, exact in (("M", M), ("S", S), ("C", C)):
        err = np.abs(stats[key] - exact)
        tol = Z * stats[key + "_se"] + slack + 1e-12
        assert np.all(err <= tol), f"{key}: max |err|/tol = {np.max(err / tol):.2f}\n{stats[key]}\n{exact}"


def random_gaussian(rng: np.random.Generator, q: int, mean_scale: float, cov_scale: float, rank: int | None = None):
    A = rng.standard_normal((q, rank or q))
    cov = cov_scale * A @ A.T / (rank or q)
    return mean_scale * rng.standard_normal(q), cov


# Regimes: (name, K scale, input mean scale, input cov scale) -> var(v) from ~1e-3 (linear) to ~10 (saturated)
REGIMES = [("near_linear", 0.05, 0.3, 0.05), ("moderate", 0.5, 0.5, 0.5), ("saturated", 1.0, 1.0, 4.0)]


# ---------------------------------------------------------------------------------------------------------
# Sine moments
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("var_scale", [0.01, 1.0, 9.0])
def test_sin_moments_match_monte_carlo(m: int, var_scale: float) -> None:
    rng = np.random.default_rng(10 + m)
    mean_v, cov_v = random_gaussian(rng, m, 1.0, var_scale)
    u_max = rng.uniform(0.5, 3.0, m)
    v = rng.multivariate_normal(mean_v, cov_v, size=N_MC)
    u = u_max * np.sin(v)
    with jax.enable_x64(True):
        M, S, C = (np.asarray(a) for a in sin_moments(jnp.asarray(mean_v), jnp.asarray(cov_v), jnp.asarray(u_max)))
    assert_mc(mc_stats(v, u), M, S, C)


def test_sin_moments_mc_check_rejects_naive_formula() -> None:
    """The Monte Carlo check has power: dropping the exp(-s/2) damping of the mean is caught."""
    rng = np.random.default_rng(3)
    mean_v, cov_v = np.array([0.7, -0.4]), np.array([[1.0, 0.3], [0.3, 0.5]])
    u_max = np.array([2.0, 1.0])
    v = rng.multivariate_normal(mean_v, cov_v, size=N_MC)
    stats = mc_stats(v, u_max * np.sin(v))
    with jax.enable_x64(True):
        M, S, C = (np.asarray(a) for a in sin_moments(jnp.asarray(mean_v), jnp.asarray(cov_v), jnp.asarray(u_max)))
    assert_mc(stats, M, S, C)
    with pytest.raises(AssertionError):
        assert_mc(stats, u_max * np.sin(mean_v), S, C)
    with pytest.raises(AssertionError):
        assert_mc(stats, M, S * 1.02, C)


def test_sin_moments_huge_variance_is_finite() -> None:
    """var(v) >> 700: exp(-s/2) underflows and expm1(s) overflows; the result and its gradient stay finite."""
    mean_v, u_max = jnp.array([0.3, -1.0]), jnp.array([2.0, 1.0])
    with jax.enable_x64(True):
        cov_v = jnp.array([[2000.0, 1500.0], [1500.0, 1800.0]])
        M, S, C = sin_moments(mean_v, cov_v, u_max)
        grad = jax.grad(lambda c: jnp.sum(sin_moments(mean_v, c, u_max)[1]))(cov_v)
    np.testing.assert_allclose(M, 0.0, atol=1e-300)
    np.testing.assert_allclose(S, np.diag(np.asarray(u_max) ** 2 / 2), atol=1e-12)  # uniform phase
    assert np.all(np.isfinite(C)) and np.all(np.isfinite(grad))


def test_sin_moments_deterministic_input() -> None:
    with jax.enable_x64(True):
        M, S, C = sin_moments(jnp.array([0.3, -1.2]), jnp.zeros((2, 2)), jnp.array([2.0, 5.0]))
    np.testing.assert_allclose(M, [2 * np.sin(0.3), 5 * np.sin(-1.2)], rtol=1e-14)
    np.testing.assert_allclose(S, 0.0, atol=1e-15)
    np.testing.assert_allclose(C, 0.0, atol=1e-15)
    assert M.dtype == jnp.float64


# ---------------------------------------------------------------------------------------------------------
# Linear policy
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("q,m", [(3, 1), (6, 2)])
@pytest.mark.parametrize("regime", REGIMES, ids=[r[0] for r in REGIMES])
def test_linear_moments_match_monte_carlo(q: int, m: int, regime: tuple) -> None:
    _, k_scale, mean_scale, cov_scale = regime
    rng = np.random.default_rng(100 * q + m)
    policy = LinearPolicy(k_scale * rng.standard_normal((m, q)), 0.3 * rng.standard_normal(m),
                          rng.uniform(1.0, 10.0, m))
    mean, cov = random_gaussian(rng, q, mean_scale, cov_scale)
    x = rng.multivariate_normal(mean, cov, size=N_MC)
    M, S, C = policy.moments(mean, cov)
    assert M.shape == (m,) and S.shape == (m, m) and C.shape == (q, m)
    assert M.dtype == np.float64
    assert_mc(mc_stats(x, policy(x)), M, S, C)


def test_linear_moments_rank_deficient_input() -> None:
    """A singular input covariance (e.g. deterministic reference states) needs no inverse."""
    rng = np.random.default_rng(7)
    q, m = 5, 2
    policy = LinearPolicy.random(q, m, [3.0, 1.0], rng, scale=0.8)
    mean, cov = random_gaussian(rng, q, 0.5, 1.0, rank=2)
    x = rng.multivariate_normal(mean, cov, size=N_MC)
    M, S, C = policy.moments(mean, cov)
    assert np.all(np.isfinite(S)) and np.all(np.isfinite(C))
    assert_mc(mc_stats(x, policy(x)), M, S, C)


def test_small_gain_linear_policy_is_linear_map() -> None:
    rng = np.random.default_rng(1)
    K = 1e-3 * rng.standard_normal((2, 4))
    u_max = np.array([10.0, 4.0])
    policy = LinearPolicy(K, np.zeros(2), u_max)
    x = rng.standard_normal((50, 4))
    u = policy(x)
    np.testing.assert_allclose(u, (x @ K.T) * u_max, rtol=1e-4, atol=1e-12)
    M, S, C = policy.moments(np.zeros(4), np.eye(4))
    np.testing.assert_allclose(S, np.diag(u_max) @ K @ K.T @ np.diag(u_max), rtol=1e-4)
    np.testing.assert_allclose(C, K.T * u_max, rtol=1e-4)


def test_call_single_and_batch() -> None:
    rng = np.random.default_rng(2)
    policy = LinearPolicy.random(3, 2, 5.0, rng, scale=1.0)
    X = rng.standard_normal((7, 3))
    U = policy(X)
    assert U.shape == (7, 2) and U.dtype == np.float64
    np.testing.assert_allclose(policy(X[3]), U[3], rtol=1e-14)
    np.testing.assert_allclose(U, 5.0 * np.sin(X @ policy.K.T + policy.b), rtol=1e-13)
    assert np.all(np.abs(U) <= 5.0)


def test_from_lq_small_signal_equivalent() -> None:
    rng = np.random.default_rng(4)
    K = rng.standard_normal((2, 5))
    tracker = SimpleNamespace(K=K, u_max=np.array([10.0, 3.0]))
    policy = LinearPolicy.from_lq(tracker)
    np.testing.assert_allclose(policy.K, -K / np.array([[10.0], [3.0]]))
    np.testing.assert_array_equal(policy.b, 0.0)
    np.testing.assert_array_equal(policy.u_max, [10.0, 3.0])
    x = 1e-4 * rng.standard_normal(5)
    np.testing.assert_allclose(policy(x), -K @ x, rtol=1e-6)  # same sign and scale as u = -K x
    # large signals saturate at +-u_max like the clipped LQ input
    big = 1e3 * np.sign(-K[0]) / 5.0
    assert abs(policy(big)[0]) <= 10.0
    # scalar u_max broadcasts
    policy1 = LinearPolicy.from_lq(SimpleNamespace(K=K[:1], u_max=10.0))
    np.testing.assert_allclose(policy1.K, -K[:1] / 10.0)


def test_from_lq_requires_u_max() -> None:
    with pytest.raises(ValueError, match="u_max"):
        LinearPolicy.from_lq(SimpleNamespace(K=np.ones((1, 3)), u_max=None))
    with pytest.raises(ValueError, match="u_max"):
        LinearPolicy.from_lq(SimpleNamespace(K=np.ones((1, 3)), u_max=-1.0))
    with pytest.raises(ValueError, match="tracker.K"):
        LinearPolicy.from_lq(SimpleNamespace(K=np.ones(3), u_max=1.0))


# ---------------------------------------------------------------------------------------------------------
# Quadratic policy
# ---------------------------------------------------------------------------------------------------------


def test_pairwise_order_is_row_major_upper_triangle() -> None:
    rows, cols = pairwise_indices(3)
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == [
        (0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    assert n_pairs(3) == 6
    # one weight on z_(0,2) only: v = x0 * x2
    L = np.zeros((1, 6))
    L[0, 2] = 1.0
    policy = QuadraticPolicy(np.zeros((1, 3)), L, np.zeros(1), 1.0)
    x = np.array([0.3, 0.7, -0.5])
    np.testing.assert_allclose(policy(x), np.sin([0.3 * -0.5]), rtol=1e-14)


@pytest.mark.parametrize("q,m", [(3, 1), (5, 2)])
def test_quadratic_v_moments_match_monte_carlo(q: int, m: int) -> None:
    rng = np.random.default_rng(200 + 10 * q + m)
    policy = QuadraticPolicy.random(q, m, 1.0, rng, scale=0.6)
    policy = policy.with_params(policy.params + 0.2 * rng.standard_normal(policy.n_params))
    mean, cov = random_gaussian(rng, q, 0.7, 0.6)
    x = rng.multivariate_normal(mean, cov, size=N_MC)
    rows, cols = pairwise_indices(q)
    v = x @ policy.K.T + (x[:, rows] * x[:, cols]) @ policy.L.T + policy.b
    mean_v, cov_v, cov_xv = policy.v_moments(mean, cov)
    assert_mc(mc_stats(x, v), mean_v, cov_v, cov_xv)
    # power: the fourth-moment term 2 tr(A s A s) matters here
    with jax.enable_x64(True):
        K, L, b = jnp.asarray(policy.K), jnp.asarray(policy.L), jnp.asarray(policy.b)
        _, cov_v_no_quad, _ = jax.jit(quadratic_v_moments)(K, 0.0 * L, b, mean, cov)
    with pytest.raises(AssertionError):
        assert_mc(mc_stats(x, v), mean_v, np.asarray(cov_v_no_quad), cov_xv)


def test_pairwise_product_moments_match_monte_carlo() -> None:
    rng = np.random.default_rng(5)
    q = 4
    mean, cov = random_gaussian(rng, q, 0.8, 0.7)
    x = rng.multivariate_normal(mean, cov, size=N_MC)
    rows, cols = pairwise_indices(q)
    z = x[:, rows] * x[:, cols]
    with jax.enable_x64(True):
        Ez, Szz, Cxz = (np.asarray(a) for a in jax.jit(pairwise_product_moments)(mean, cov))
    assert Ez.shape == (10,) and Szz.shape == (10, 10) and Cxz.shape == (4, 10)
    assert_mc(mc_stats(x, z), Ez, Szz, Cxz)


def test_quadratic_v_moments_equal_feature_route() -> None:
    """Matrix route (x^T A x) equals the explicit E[z], cov(z), cov(x, z) route to rounding."""
    rng = np.random.default_rng(6)
    q, m = 6, 2
    K, L, b = rng.standard_normal((m, q)), rng.standard_normal((m, n_pairs(q))), rng.standard_normal(m)
    mean, cov = random_gaussian(rng, q, 1.0, 1.0)
    with jax.enable_x64(True):
        out = jax.jit(quadratic_v_moments)(K, L, b, mean, cov)
        out += jax.jit(pairwise_product_moments)(mean, cov)
    mv, Sv, Cxv, Ez, Szz, Cxz = (np.asarray(a) for a in out)
    W = np.hstack([K, L])
    joint = np.block([[cov, Cxz], [Cxz.T, Szz]])
    np.testing.assert_allclose(mv, K @ mean + L @ Ez + b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Sv, W @ joint @ W.T, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(Cxv, cov @ K.T + Cxz @ L.T, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("q,m", [(3, 1), (6, 2)])
@pytest.mark.parametrize("regime", REGIMES, ids=[r[0] for r in REGIMES])
def test_quadratic_moments_exact_under_moment_matched_v(q: int, m: int, regime: tuple) -> None:
    """(M, S, C) are exact for u = u_max sin(v) with (x, v) jointly Gaussian with the exact v moments."""
    _, k_scale, mean_scale, cov_scale = regime
    rng = np.random.default_rng(300 + 10 * q + m)
    policy = QuadraticPolicy(k_scale * rng.standard_normal((m, q)), k_scale * rng.standard_normal((m, n_pairs(q))),
                             0.3 * rng.standard_normal(m), rng.uniform(1.0, 5.0, m))
    mean, cov = random_gaussian(rng, q, mean_scale, cov_scale)
    mean_v, cov_v, cov_xv = policy.v_moments(mean, cov)
    joint_mean = np.concatenate([mean, mean_v])
    joint_cov = np.block([[cov, cov_xv], [cov_xv.T, cov_v]])
    xv = rng.multivariate_normal(joint_mean, joint_cov, size=N_MC)
    x, v = xv[:, :q], xv[:, q:]
    M, S, C = policy.moments(mean, cov)
    assert_mc(mc_stats(x, policy.u_max * np.sin(v)), M, S, C)


def test_quadratic_moments_close_to_true_monte_carlo_for_mild_curvature() -> None:
    """Small var(v) and small L: v is nearly Gaussian and the moment-matched result tracks the true output.

    (For var(v) ~ 1 the Gaussian approximation of v is not accurate even for small L, because x^T A x is
    largest where cos(K x) averages out; that is PILCO's approximation, not checked here.)
    """
    rng = np.random.default_rng(8)
    q, m = 4, 2
    policy = QuadraticPolicy(0.5 * rng.standard_normal((m, q)), 0.1 * rng.standard_normal((m, n_pairs(q))),
                             np.zeros(m), [2.0, 1.0])
    mean, cov = random_gaussian(rng, q, 0.5, 0.05)
    x = rng.multivariate_normal(mean, cov, size=N_MC)
    M, S, C = policy.moments(mean, cov)
    assert_mc(mc_stats(x, policy(x)), M, S, C, slack=5e-3)


def test_quadratic_from_linear_matches_linear() -> None:
    rng = np.random.default_rng(9)
    lin = LinearPolicy(rng.standard_normal((2, 4)), rng.standard_normal(2), [3.0, 1.0])
    quad = QuadraticPolicy.from_linear(lin)
    assert quad.L.shape == (2, 10) and not quad.L.any()
    x = rng.standard_normal((5, 4))
    np.testing.assert_allclose(quad(x), lin(x), rtol=1e-14)
    mean, cov = random_gaussian(rng, 4, 0.5, 0.5)
    for a, b in zip(quad.moments(mean, cov), lin.moments(mean, cov), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    with pytest.raises(TypeError):
        QuadraticPolicy.from_linear(quad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------------
# Clipped linear policy
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("regime", [("inside the bound", 0.2, 0.3), ("on both bounds", 1.0, 3.0),
                                    ("mostly clipped", 2.5, 1.0)], ids=lambda r: r[0])
def test_clipped_linear_moments_match_monte_carlo(regime: tuple) -> None:
    _, K_scale, cov_scale = regime
    rng = np.random.default_rng(21)
    policy = SaturatedLinearPolicy(K_scale * rng.standard_normal((1, 4)), [0.4], 2.0)
    mean, cov = random_gaussian(rng, 4, 0.6, cov_scale)
    M, S, C = policy.moments(mean, cov)
    x = rng.multivariate_normal(mean, cov, N_MC)
    assert_mc(mc_stats(x, policy(x)), M, S, C)


def test_clipped_quadratic_moments_exact_under_moment_matched_v() -> None:
    """(M, S, C) are exact for u = clip(v) with (x, v) jointly Gaussian with the exact v moments."""
    rng = np.random.default_rng(23)
    q = 4
    policy = SaturatedQuadraticPolicy(rng.standard_normal((1, q)), 0.5 * rng.standard_normal((1, n_pairs(q))),
                                      [0.2], 1.5)
    mean, cov = random_gaussian(rng, q, 0.5, 1.0)
    quadratic = QuadraticPolicy(policy.K, policy.L, policy.b, policy.u_max)
    mean_v, cov_v, cov_xv = quadratic.v_moments(mean, cov)
    xv = rng.multivariate_normal(np.concatenate([mean, mean_v]), np.block([[cov, cov_xv], [cov_xv.T, cov_v]]),
                                 size=N_MC)
    M, S, C = policy.moments(mean, cov)
    assert 0.05 < float(np.mean(np.abs(xv[:, q]) > 1.5)) < 0.95  # the bound is active on part of the belief
    assert_mc(mc_stats(xv[:, :q], np.clip(xv[:, q:], -1.5, 1.5)), M, S, C)
    linear = SaturatedLinearPolicy(policy.K, policy.b, policy.u_max)
    for a, b in zip(SaturatedQuadraticPolicy.from_linear(linear).moments(mean, cov), linear.moments(mean, cov),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)



def test_nested_policy_moments_match_monte_carlo() -> None:
    """Outer bound out of reach: u = K x + clip(G x, ±c) + b, whose moments are exact; the inner clip is active
    on part of the belief."""
    rng = np.random.default_rng(24)
    q = 5
    inner = [0, 1, 4]
    K, G = rng.standard_normal((1, q)), 2.0 * rng.standard_normal((1, 3))
    mean, cov = random_gaussian(rng, q, 0.5, 1.0)
    c = float(np.sqrt(G[0] @ cov[np.ix_(inner, inner)] @ G[0]))  # the std of w = G x[inner]
    policy = NestedSaturatedPolicy(K, G, [0.2], [np.log(c)], 1e3, inner=inner)
    x = rng.multivariate_normal(mean, cov, N_MC)
    assert 0.2 < float(np.mean(np.abs(x[:, inner] @ G[0]) > c)) < 0.8
    M, S, C = policy.moments(mean, cov)
    assert_mc(mc_stats(x, policy(x)), M, S, C)


def test_nested_policy_moments_exact_under_moment_matched_v() -> None:
    """With both bounds active on part of the belief, (M, S, C) are exact for u = clip(v) with (x, v) jointly
    Gaussian with the exact moments of v (those of the same policy with the outer bound out of reach)."""
    rng = np.random.default_rng(25)
    q = 4
    K, G = rng.standard_normal((1, q)), 2.0 * rng.standard_normal((1, q))  # G on every entry
    mean, cov = random_gaussian(rng, q, 0.5, 1.0)
    log_c = [np.log(np.sqrt(G[0] @ cov @ G[0]))]
    mean_v, cov_v, cov_xv = NestedSaturatedPolicy(K, G, [0.3], log_c, 1e6).moments(mean, cov)
    u_max = float(np.sqrt(cov_v[0, 0]))
    policy = NestedSaturatedPolicy(K, G, [0.3], log_c, u_max)
    assert policy.inner == tuple(range(q))
    xv = rng.multivariate_normal(np.concatenate([mean, mean_v]), np.block([[cov, cov_xv], [cov_xv.T, cov_v]]),
                                 size=N_MC)
    assert 0.05 < float(np.mean(np.abs(xv[:, q]) > u_max)) < 0.95
    assert_mc(mc_stats(xv[:, :q], np.clip(xv[:, q:], -u_max, u_max)), *policy.moments(mean, cov))


def test_nested_policy_from_linear_splits_the_law() -> None:
    rng = np.random.default_rng(26)
    linear = SaturatedLinearPolicy(rng.standard_normal((1, 5)), [0.1], 2.0)
    nested = NestedSaturatedPolicy.from_linear(linear, [0, 1, 4])
    assert nested.c == pytest.approx(1.0)  # half the input bound by default
    assert nested.inner == (0, 1, 4) and nested.n_params == 5 + 3 + 2
    np.testing.assert_array_equal(nested.G[0], linear.K[0, [0, 1, 4]])
    np.testing.assert_array_equal(nested.K[0], linear.K[0] * [0, 0, 1, 1, 0])
    np.testing.assert_array_equal(nested.with_params(nested.params).inner, nested.inner)
    x = 0.3 * rng.standard_normal((200, 5))
    inside = np.abs(x[:, [0, 1, 4]] @ nested.G[0]) <= nested.c
    assert 0 < inside.mean() < 1
    np.testing.assert_allclose(nested(x)[inside], linear(x)[inside], rtol=1e-13)
    assert not np.allclose(nested(x)[~inside], linear(x)[~inside])
    wide = NestedSaturatedPolicy.from_linear(linear, [0, 1, 4], c=1e8)  # an inner bound out of reach: the law
    mean, cov = random_gaussian(rng, 5, 0.5, 0.5)
    for a, b in zip(wide.moments(mean, cov), linear.moments(mean, cov), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    for bad in ([0, 5], [1, 0], [], [0.5]):
        with pytest.raises(ValueError, match="inner"):
            NestedSaturatedPolicy.from_linear(linear, bad)
    with pytest.raises(ValueError, match="c must be positive"):
        NestedSaturatedPolicy.from_linear(linear, [0], c=0.0)
    with pytest.raises(TypeError, match="SaturatedLinearPolicy"):
        NestedSaturatedPolicy.from_linear(LinearPolicy.random(5, 1, 1.0, rng), [0])
    with pytest.raises(ValueError, match="one input"):
        NestedSaturatedPolicy(np.ones((2, 3)), np.ones((1, 3)), [0.0, 0.0], [0.0], 1.0)


def test_nested_quadratic_policy_moments_match_monte_carlo() -> None:
    """Outer bound out of reach: u = K x + L z + clip(G x, ±c) + b, whose mean, variance and cov(x, u) are exact;
    the inner clip is active on part of the belief and the quadratic part is large enough that its covariance with
    the clip (the term beyond a Gaussian approximation of the pair) is many standard errors of the variance."""
    rng = np.random.default_rng(39)
    q, inner = 5, [0, 1, 4]
    K, G, L = rng.standard_normal((1, q)), 2.0 * rng.standard_normal((1, 3)), 0.5 * rng.standard_normal((1, 15))
    mean, cov = random_gaussian(rng, q, 0.5, 1.0)
    c = float(np.sqrt(G[0] @ cov[np.ix_(inner, inner)] @ G[0]))
    policy = NestedQuadraticPolicy(K, L, G, [0.2], [np.log(c)], 1e4, inner=inner)
    x = rng.multivariate_normal(mean, cov, N_MC)
    assert 0.2 < float(np.mean(np.abs(x[:, inner] @ G[0]) > c)) < 0.8
    M, S, C = policy.moments(mean, cov)
    stats = mc_stats(x, policy(x))
    assert_mc(stats, M, S, C)
    # cov(L z, clip(w)) is not P(|w| < c) cov(L z, w), as it would be if (L z, w) were jointly Gaussian
    A = np.zeros((q, q))
    rows, cols = pairwise_indices(q)
    np.add.at(A, (rows, cols), 0.5 * L[0])
    np.add.at(A, (cols, rows), 0.5 * L[0])  # x^T A x = L z
    cov_xw = cov[:, inner] @ G[0]
    s, mean_w = float(np.sqrt(G[0] @ cov_xw[inner])), float(G[0] @ mean[inner])
    tails = scipy.stats.norm.pdf((-c - mean_w) / s) - scipy.stats.norm.pdf((c - mean_w) / s)
    beyond = 2.0 * (cov_xw @ A @ cov_xw) * tails / s
    assert abs(beyond) > 10.0 * stats["S_se"][0, 0]


def test_nested_quadratic_policy_with_no_quadratic_part_is_the_nested_policy() -> None:
    rng = np.random.default_rng(28)
    linear = SaturatedLinearPolicy(rng.standard_normal((1, 5)), [0.1], 2.0)
    nested = NestedSaturatedPolicy.from_linear(linear, [0, 1, 4], c=0.7)
    quadratic = NestedQuadraticPolicy.from_nested(nested)
    assert quadratic.kind == "nested-quadratic" and quadratic.inner == (0, 1, 4)
    assert quadratic.c == pytest.approx(0.7) and quadratic.n_params == nested.n_params + 15
    np.testing.assert_array_equal(quadratic.L, np.zeros((1, 15)))
    np.testing.assert_array_equal(NestedQuadraticPolicy.from_linear(linear, [0, 1, 4], c=0.7).params,
                                  quadratic.params)
    np.testing.assert_array_equal(quadratic.with_params(quadratic.params).inner, quadratic.inner)
    x = rng.standard_normal((200, 5))
    np.testing.assert_allclose(quadratic(x), nested(x), rtol=1e-14)
    mean, cov = random_gaussian(rng, 5, 0.5, 0.5)
    for a, b in zip(quadratic.moments(mean, cov), nested.moments(mean, cov), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    with pytest.raises(TypeError, match="NestedSaturatedPolicy"):
        NestedQuadraticPolicy.from_nested(linear)
    with pytest.raises(ValueError, match=r"L must have shape \[1, 15\]"):
        NestedQuadraticPolicy(linear.K, np.zeros((1, 14)), nested.G, [0.0], [0.0], 2.0, inner=[0, 1, 4])
    with pytest.raises(ValueError, match="NestedQuadraticPolicy takes one input"):
        NestedQuadraticPolicy(np.ones((2, 5)), np.zeros((2, 15)), nested.G, [0.0, 0.0], [0.0], 2.0)
    with pytest.raises(ValueError, match="inner"):
        NestedQuadraticPolicy(linear.K, np.zeros((1, 15)), nested.G, [0.0], [0.0], 2.0, inner=[0, 5, 1])


def test_nested_quadratic_moments_of_a_point_belief_are_the_policy_itself() -> None:
    """``cov = 0`` (and a singular ``cov``): finite moments and gradients; at a point ``E[u] = u(mean)``."""
    rng = np.random.default_rng(29)
    policy = make_policies(rng)[5]
    mean = 0.3 * rng.standard_normal(4)
    M, S, C = policy.moments(mean, np.zeros((4, 4)))
    np.testing.assert_allclose(M, policy(mean), rtol=1e-12)
    np.testing.assert_allclose(S, 0.0, atol=1e-14)
    np.testing.assert_allclose(C, 0.0, atol=1e-14)
    a = rng.standard_normal(4)
    singular = 0.2 * np.outer(a, a)  # rank one
    with jax.enable_x64(True):
        grad = jax.grad(lambda p, m, s: jnp.sum(p.jax_moments(m, s)[1]))(policy, jnp.asarray(mean),
                                                                          jnp.asarray(singular))
        assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(grad))
    x = rng.multivariate_normal(mean, singular, N_MC, method="eigh")
    inner_u_max = NestedQuadraticPolicy(policy.K, policy.L, policy.G, policy.b, policy.log_c, 1e4, inner=policy.inner)
    assert_mc(mc_stats(x, inner_u_max(x)), *inner_u_max.moments(mean, singular))


def test_clip_moments_gradient_at_zero_variance_is_the_clips() -> None:
    with jax.enable_x64(True):
        for mu, inside in ((0.3, 1.0), (1.7, 0.0)):
            dM, dS, _ = (jax.grad(lambda m, v, i=i: clip_moments(m, v, jnp.asarray(1.0))[i], argnums=(0, 1))(
                jnp.asarray(mu), jnp.asarray(0.0)) for i in range(3))
            assert float(dM[0]) == pytest.approx(inside) and float(dS[1]) == pytest.approx(inside)
            eps = 1e-8  # the one-sided difference from the deterministic input agrees
            M1, S1, _ = clip_moments(jnp.asarray(mu), jnp.asarray(eps), jnp.asarray(1.0))
            assert float(S1) / eps == pytest.approx(inside, abs=1e-6)


def test_clip_moments_reduce_to_the_clip_of_a_point() -> None:
    with jax.enable_x64(True):
        for mu in (-3.0, -0.5, 0.0, 1.2, 4.0):
            M, S, Z = clip_moments(jnp.asarray(mu), jnp.asarray(0.0), jnp.asarray(2.0))
            assert float(M) == pytest.approx(np.clip(mu, -2.0, 2.0), abs=1e-12)
            assert float(S) == pytest.approx(0.0, abs=1e-12) and float(Z) == float(abs(mu) < 2.0)
        # far inside the bound the clip is the identity: E[u] = mu, var(u) = var(v), Z = 1
        M, S, Z = clip_moments(jnp.asarray(0.1), jnp.asarray(1e-4), jnp.asarray(10.0))
        np.testing.assert_allclose([float(M), float(S), float(Z)], [0.1, 1e-4, 1.0], rtol=1e-12)


def test_clipped_policy_from_lq_is_the_lq_tracker() -> None:
    from gptrack_ctrl.lq import design_lq_tracker
    from gptrack_ctrl.plants import CartPole
    from gptrack_ctrl.reference import LinearReference, cart_position_map

    plant = CartPole()
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), 2, Q=np.outer(c, c), R=2e-3, horizon=20, u_max=plant.u_max,
                           reference=LinearReference.first_order(0.98, 0.6, cart_position_map(4)))
    policy = SaturatedLinearPolicy.from_lq(lq)
    x = np.random.default_rng(22).standard_normal((50, 6))
    u = policy(x)
    assert 0 < np.mean(np.abs(u) == plant.u_max) < 1  # both sides of the bound are exercised
    np.testing.assert_allclose(u, np.stack([lq.action(xi) for xi in x]), rtol=1e-14, atol=1e-12)
    sine = LinearPolicy.from_lq(lq)
    np.testing.assert_allclose(SaturatedLinearPolicy.from_sine(sine).K, policy.K, rtol=1e-14)
    with pytest.raises(ValueError, match="u_max"):
        SaturatedLinearPolicy.from_lq(SimpleNamespace(K=lq.K, u_max=None))


def test_clipped_policy_takes_one_input() -> None:
    with pytest.raises(ValueError, match="one input"):
        SaturatedLinearPolicy(np.ones((2, 3)), [0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="one input"):
        SaturatedLinearPolicy.random(3, 2, 1.0, np.random.default_rng(0))
    with pytest.raises(TypeError, match="LinearPolicy"):
        SaturatedLinearPolicy.from_sine(QuadraticPolicy.random(3, 1, 1.0, np.random.default_rng(0)))
    with pytest.raises(ValueError, match="one input"):
        SaturatedQuadraticPolicy(np.ones((2, 2)), np.ones((2, 3)), [0.0, 0.0], 1.0)
    with pytest.raises(TypeError, match="SaturatedLinearPolicy"):
        SaturatedQuadraticPolicy.from_linear(LinearPolicy.random(3, 1, 1.0, np.random.default_rng(0)))


# ---------------------------------------------------------------------------------------------------------
# Parameters, JAX entry points, gradients
# ---------------------------------------------------------------------------------------------------------


def make_policies(rng: np.random.Generator) -> list:
    return [LinearPolicy.random(4, 2, [2.0, 5.0], rng, scale=0.7),
            QuadraticPolicy.random(4, 2, [2.0, 5.0], rng, scale=0.4),
            SaturatedLinearPolicy(rng.standard_normal((1, 4)), [0.3], 1.5),
            SaturatedQuadraticPolicy(rng.standard_normal((1, 4)), 0.3 * rng.standard_normal((1, 10)), [0.3], 1.5),
            NestedSaturatedPolicy(rng.standard_normal((1, 4)), 2.0 * rng.standard_normal((1, 3)), [0.3], [np.log(0.8)],
                                  1.5, inner=[0, 1, 3]),
            NestedQuadraticPolicy(rng.standard_normal((1, 4)), 0.3 * rng.standard_normal((1, 10)),
                                  2.0 * rng.standard_normal((1, 3)), [0.3], [np.log(0.8)], 1.5, inner=[0, 1, 3])]


def test_params_round_trip_and_order() -> None:
    rng = np.random.default_rng(11)
    lin, quad, *_ = make_policies(rng)
    assert lin.n_params == 2 * 4 + 2 and quad.n_params == 2 * 4 + 2 * 10 + 2
    np.testing.assert_array_equal(lin.params, np.concatenate([lin.K.ravel(), lin.b]))
    np.testing.assert_array_equal(quad.params, np.concatenate([quad.K.ravel(), quad.L.ravel(), quad.b]))
    nested_quad = make_policies(rng)[5]
    np.testing.assert_array_equal(nested_quad.params, np.concatenate([nested_quad.K.ravel(), nested_quad.L.ravel(),
                                                                      nested_quad.G.ravel(), nested_quad.b,
                                                                      nested_quad.log_c]))
    for policy in (lin, quad, nested_quad):
        theta = rng.standard_normal(policy.n_params)
        new = policy.with_params(theta)
        assert type(new) is type(policy)
        np.testing.assert_array_equal(new.params, theta)
        np.testing.assert_array_equal(new.u_max, policy.u_max)
        np.testing.assert_array_equal(policy.with_params(policy.params).params, policy.params)
        assert not np.array_equal(policy.params, theta)  # original untouched
        with pytest.raises(ValueError, match="theta"):
            policy.with_params(theta[:-1])
        with pytest.raises(ValueError, match="NaN"):
            policy.with_params(np.full(policy.n_params, np.nan))


def test_params_are_read_only_copies() -> None:
    K = np.ones((1, 2))
    policy = LinearPolicy(K, [0.0], 1.0)
    K[0, 0] = 5.0
    assert policy.K[0, 0] == 1.0
    with pytest.raises(ValueError):
        policy.K[0, 0] = 2.0


@pytest.mark.parametrize("kind", range(6), ids=["linear", "quadratic", "saturated", "saturated-quadratic",
                                                "nested-saturated", "nested-quadratic"])
def test_policy_is_a_pytree_and_its_pure_methods_match_the_numpy_ones(kind: int) -> None:
    rng = np.random.default_rng(12)
    policy = make_policies(rng)[kind]
    mean, cov = random_gaussian(rng, 4, 0.5, 0.5)
    x = rng.standard_normal((3, 4))
    leaves, treedef = jax.tree_util.tree_flatten(policy)
    assert [leaf.shape for leaf in leaves] == [np.shape(getattr(policy, f)) for f in policy._fields]
    with jax.enable_x64(True):
        flat, unravel = ravel_pytree(policy)
        np.testing.assert_array_equal(np.asarray(flat), policy.params)
        out = jax.jit(lambda p, m, s: p.jax_moments(m, s))(policy, jnp.asarray(mean), jnp.asarray(cov))
        u = jax.jit(lambda p, x: p.jax_apply(x))(unravel(flat), jnp.asarray(x))
    for a, b in zip(out, policy.moments(mean, cov), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(u, policy(x), rtol=1e-13)
    assert isinstance(policy(x), np.ndarray) and policy(x).dtype == np.float64


@pytest.mark.parametrize("kind", range(6), ids=["linear", "quadratic", "saturated", "saturated-quadratic",
                                                "nested-saturated", "nested-quadratic"])
def test_jax_moments_inside_scan(kind: int) -> None:
    rng = np.random.default_rng(13)
    policy = make_policies(rng)[kind]
    means = 0.5 * rng.standard_normal((5, 4))
    _, cov = random_gaussian(rng, 4, 0.5, 0.5)
    with jax.enable_x64(True):
        def step(carry, mean):
            M, S, C = policy.jax_moments(mean, jnp.asarray(cov))
            return carry + jnp.sum(M), (M, S, C)

        total, (Ms, Ss, Cs) = jax.lax.scan(step, jnp.zeros(()), jnp.asarray(means))
    for i in range(5):
        M, S, C = policy.moments(means[i], cov)
        np.testing.assert_allclose(Ms[i], M, rtol=1e-12)
        np.testing.assert_allclose(Ss[i], S, rtol=1e-12)
        np.testing.assert_allclose(Cs[i], C, rtol=1e-12)


@pytest.mark.parametrize("kind", range(6), ids=["linear", "quadratic", "saturated", "saturated-quadratic",
                                                "nested-saturated", "nested-quadratic"])
def test_gradients_match_finite_differences(kind: int) -> None:
    """Reverse-mode gradients in the policy's leaves, the mean and the covariance against central differences."""
    rng = np.random.default_rng(14)
    policy = make_policies(rng)[kind]
    q, m = policy.q, policy.m
    mean, cov = random_gaussian(rng, q, 0.6, 0.8)
    wM, wS, wC = rng.standard_normal(m), rng.standard_normal((m, m)), rng.standard_normal((q, m))

    def scalar(p, mu, s):
        M, S, C = p.jax_moments(mu, s)
        return jnp.sum(wM * M) + jnp.sum(wS * S) + jnp.sum(wC * C)

    with jax.enable_x64(True):
        check_grads(scalar, (policy, jnp.asarray(mean), jnp.asarray(cov)), order=1, modes=("rev",),
                    eps=1e-6, atol=1e-7, rtol=1e-6)
        grad = jax.grad(scalar)(policy, jnp.asarray(mean), jnp.asarray(cov))
        assert type(grad) is type(policy) and np.all(np.isfinite(ravel_pytree(grad)[0]))


def test_pure_functions_agree_with_linear_special_case() -> None:
    rng = np.random.default_rng(15)
    K, b, u_max = rng.standard_normal((2, 3)), rng.standard_normal(2), np.array([1.0, 2.0])
    mean, cov = random_gaussian(rng, 3, 0.5, 0.5)
    with jax.enable_x64(True):
        a = linear_moments(*(jnp.asarray(v) for v in (K, b, u_max, mean, cov)))
        c = quadratic_moments(*(jnp.asarray(v) for v in (K, np.zeros((2, 6)), b, u_max, mean, cov)))
    for x, y in zip(a, c, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-15)


# ---------------------------------------------------------------------------------------------------------
# Random init, persistence
# ---------------------------------------------------------------------------------------------------------


def test_random_is_reproducible_and_needs_generator() -> None:
    a = QuadraticPolicy.random(3, 1, 10.0, np.random.default_rng(0), scale=0.2)
    b = QuadraticPolicy.random(3, 1, 10.0, np.random.default_rng(0), scale=0.2)
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.b, 0.0)
    with pytest.raises(TypeError, match="Generator"):
        LinearPolicy.random(3, 1, 10.0, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="q"):
        LinearPolicy.random(0, 1, 10.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="scale"):
        LinearPolicy.random(2, 1, 10.0, np.random.default_rng(0), scale=-1.0)


def test_save_load_and_dict_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(16)
    for policy in make_policies(rng):
        path = policy.save(tmp_path / f"policy_{policy.kind}")
        assert path.suffix == ".npz" and path.exists()
        for loaded in (load_policy(path), type(policy).load(path), policy_from_dict(policy.to_dict()),
                       type(policy).from_dict(policy.to_dict())):
            assert type(loaded) is type(policy)
            np.testing.assert_array_equal(loaded.params, policy.params)
            np.testing.assert_array_equal(loaded.u_max, policy.u_max)
            assert getattr(loaded, "inner", None) == getattr(policy, "inner", None)
    with pytest.raises(ValueError, match="not a QuadraticPolicy"):
        QuadraticPolicy.load(tmp_path / "policy_linear.npz")
    import gptrack_ctrl

    policy = make_policies(rng)[1]
    policy.save(tmp_path / "name")                                      # with or without .npz, one layout
    for loaded in (QuadraticPolicy.load(tmp_path / "name"), gptrack_ctrl.load(tmp_path / "name")):
        np.testing.assert_array_equal(loaded.params, policy.params)
    with pytest.raises(ValueError, match="kind"):
        policy_from_dict({"kind": "cubic"})


# ---------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------


def test_bad_construction_raises() -> None:
    with pytest.raises(ValueError, match=r"K must have shape \[\*, \*\]"):
        LinearPolicy(np.ones(3), [0.0], 1.0)
    with pytest.raises(ValueError, match="K contains NaN"):
        LinearPolicy(np.array([[np.nan, 1.0]]), [0.0], 1.0)
    with pytest.raises(ValueError, match=r"b must have shape \[2\]"):
        LinearPolicy(np.ones((2, 3)), [0.0], 1.0)
    with pytest.raises(ValueError, match="u_max must be positive"):
        LinearPolicy(np.ones((1, 3)), [0.0], 0.0)
    with pytest.raises(ValueError, match="u_max must be positive"):
        LinearPolicy(np.ones((2, 3)), [0.0, 0.0], [1.0, -1.0])
    with pytest.raises(ValueError, match=r"u_max must have shape \[2\]"):
        LinearPolicy(np.ones((2, 3)), [0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="u_max"):
        LinearPolicy(np.ones((1, 3)), [0.0], None)
    with pytest.raises(ValueError, match="u_max contains NaN"):
        LinearPolicy(np.ones((1, 3)), [0.0], np.inf)
    with pytest.raises(ValueError, match=r"L must have shape \[1, 6\]"):
        QuadraticPolicy(np.ones((1, 3)), np.ones((1, 5)), [0.0], 1.0)
    with pytest.raises(TypeError, match="K must be a real array"):
        LinearPolicy("abc", [0.0], 1.0)


def test_bad_call_and_moment_inputs_raise() -> None:
    policy = LinearPolicy(np.ones((1, 3)), [0.0], 1.0)
    with pytest.raises(ValueError, match=r"x_tr must have shape \[3\]"):
        policy(np.ones(4))
    with pytest.raises(ValueError, match=r"x_tr must have shape \[\*, 3\]"):
        policy(np.ones((2, 4)))
    with pytest.raises(ValueError, match="x_tr contains NaN"):
        policy(np.array([0.0, np.nan, 1.0]))
    with pytest.raises(ValueError, match=r"mean must have shape \[3\]"):
        policy.moments(np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="cov must be a square matrix"):
        policy.moments(np.zeros(3), np.eye(2))
    with pytest.raises(ValueError, match="cov must be positive semi-definite"):
        policy.moments(np.zeros(3), -np.eye(3))
    with pytest.raises(ValueError, match="cov must be symmetric"):
        policy.moments(np.zeros(3), np.triu(np.ones((3, 3))))
    with pytest.raises(ValueError, match="mean contains NaN"):
        policy.moments(np.array([0.0, np.nan, 0.0]), np.eye(3))
