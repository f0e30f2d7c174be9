"""Gaussian helpers: linear propagation and conditional-independence cross-covariances, numpy and JAX."""

import jax
import jax.numpy as jnp
import numpy as np

from gptrack_ctrl.gaussian import conditional_cross_cov, joint, linear_predict


def random_cov(rng, d, scale=1.0):
    L = rng.standard_normal((d, d)) * scale
    return L @ L.T + 0.05 * np.eye(d)


def test_linear_predict_against_monte_carlo():
    rng = np.random.default_rng(0)
    mean, cov = rng.standard_normal(3), random_cov(rng, 3)
    A, B = rng.standard_normal((2, 3)), rng.standard_normal((2, 2))
    Sn = random_cov(rng, 2, 0.3)
    m1, P1, C = linear_predict(mean, cov, A, B, Sn)
    xs = rng.multivariate_normal(mean, cov, 300_000)
    ys = xs @ A.T + rng.multivariate_normal(np.zeros(2), Sn, len(xs)) @ B.T
    np.testing.assert_allclose(ys.mean(0), m1, atol=0.02)
    np.testing.assert_allclose(np.cov(ys.T), P1, rtol=0.02, atol=0.02)
    np.testing.assert_allclose((xs - xs.mean(0)).T @ (ys - ys.mean(0)) / len(xs), C, rtol=0.02, atol=0.02)


def test_conditional_cross_cov_matches_chain_monte_carlo():
    # a <- b -> c: a and c independent given b
    rng = np.random.default_rng(1)
    cov_b = random_cov(rng, 3)
    Ga, Gc = rng.standard_normal((2, 3)), rng.standard_normal((4, 3))
    b = rng.multivariate_normal(np.zeros(3), cov_b, 300_000)
    a = b @ Ga.T + 0.5 * rng.standard_normal((len(b), 2))
    c = b @ Gc.T + 0.5 * rng.standard_normal((len(b), 4))
    gain_ba = np.linalg.solve(cov_b, cov_b @ Ga.T)  # inv(cov b) cov(b, a)
    cov_bc = cov_b @ Gc.T
    expected = conditional_cross_cov(gain_ba, cov_bc)
    mc = (a - a.mean(0)).T @ (c - c.mean(0)) / len(b)
    np.testing.assert_allclose(mc, expected, atol=0.05)
    np.testing.assert_allclose(expected, Ga @ cov_b @ Gc.T, atol=1e-10)


def test_joint_stacks_blocks():
    m, P = joint(np.ones(2), np.eye(2), np.zeros(1), 2 * np.eye(1), np.array([[0.1], [0.2]]))
    np.testing.assert_allclose(m, [1, 1, 0])
    np.testing.assert_allclose(P, [[1, 0, 0.1], [0, 1, 0.2], [0.1, 0.2, 2]])


def test_same_code_runs_in_jax_traces_and_differentiates():
    rng = np.random.default_rng(2)
    mean, cov = rng.standard_normal(3), random_cov(rng, 3)
    A, B = rng.standard_normal((3, 3)), rng.standard_normal((3, 1))
    with jax.enable_x64(True):
        f = jax.jit(lambda m, P: linear_predict(m, P, jnp.asarray(A), jnp.asarray(B)))
        jm, jP, jC = f(jnp.asarray(mean), jnp.asarray(cov))
        g = jax.grad(lambda P: jnp.trace(joint(jnp.zeros(3), P, jnp.zeros(3), P, P)[1]))(jnp.asarray(cov))
    nm, nP, nC = linear_predict(mean, cov, A, B)
    np.testing.assert_allclose(jm, nm, atol=1e-12)
    np.testing.assert_allclose(jP, nP, atol=1e-12)
    np.testing.assert_allclose(jC, nC, atol=1e-12)
    np.testing.assert_allclose(g, 2 * np.eye(3), atol=1e-12)
