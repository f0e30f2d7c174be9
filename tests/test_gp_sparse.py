"""Tests of the FITC sparse GP: it reduces to the exact GP when the inducing inputs are the data, its moments
at a Gaussian input match Monte Carlo of its own predictive distribution, its gradients match finite
differences, and its marginal likelihood matches the dense FITC covariance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.stats import multivariate_normal

import gptrack_ctrl
from gptrack_ctrl.gp import GPModel, moments
from gptrack_ctrl.gp.kernel import se_kernel


def _data(N: int = 60, D: int = 3, E: int = 2, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((N, D))
    Y = np.sin(X @ rng.standard_normal((D, E))) + 0.05 * rng.standard_normal((N, E))
    hyp = {"lengthscales": rng.uniform(0.8, 1.6, (E, D)), "signal_std": rng.uniform(0.7, 1.2, E),
           "noise_std": rng.uniform(0.05, 0.15, E)}
    return X, Y, hyp


def test_fitc_with_the_data_as_inducing_inputs_is_the_exact_gp():
    X, Y, hyp = _data()
    exact, sparse = GPModel(X, Y, **hyp), GPModel(X, Y, **hyp, inducing=X)
    Xs = np.random.default_rng(1).standard_normal((30, 3))
    for a, b in zip(exact.predict(Xs), sparse.predict(Xs)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    m, s = np.zeros(3), 0.3 * np.eye(3)
    for a, b in zip(exact.predict_moments(m, s), sparse.predict_moments(m, s)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert sparse.log_marginal_likelihood == pytest.approx(exact.log_marginal_likelihood, rel=1e-6)


def test_fitc_moments_match_monte_carlo_of_its_own_predictions():
    X, Y, hyp = _data(N=120)
    Z = X[::6]                                                      # M = 20 of N = 120
    gp = GPModel(X, Y, **hyp, inducing=Z)
    assert gp.factors.X.shape[0] == 20 and gp.inducing.shape == (20, 3)
    rng = np.random.default_rng(3)
    A = 0.5 * rng.standard_normal((3, 3))
    m, s = 0.3 * rng.standard_normal(3), A @ A.T + 0.05 * np.eye(3)
    M, S, C = gp.predict_moments(m, s)
    n = 100_000
    x = rng.multivariate_normal(m, s, size=n)
    mu, var = gp.predict(x)
    mu_c, x_c = mu - mu.mean(0), x - x.mean(0)
    S_mc = mu_c.T @ mu_c / (n - 1) + np.diag(var.mean(0))
    C_mc = x_c.T @ mu_c / (n - 1)
    se_M = mu.std(0) / np.sqrt(n)
    se_S = (mu_c[:, :, None] * mu_c[:, None, :]).std(0) / np.sqrt(n) + np.diag(var.std(0) / np.sqrt(n))
    se_C = (x_c[:, :, None] * mu_c[:, None, :]).std(0) / np.sqrt(n)
    assert np.all(np.abs(M - mu.mean(0)) <= 5 * se_M)
    assert np.all(np.abs(S - S_mc) <= 5 * se_S)
    assert np.all(np.abs(C - C_mc) <= 5 * se_C)
    # and the sparse model is a close approximation of the exact one here
    exact = GPModel(X, Y, **hyp)
    np.testing.assert_allclose(M, exact.predict_moments(m, s)[0], atol=0.05)


def test_fitc_moment_gradients_match_finite_differences():
    X, Y, hyp = _data(N=80)
    gp = GPModel(X, Y, **hyp, inducing=X[::4])
    w = np.random.default_rng(4).standard_normal(2)

    def loss(m, s):
        M, S, V = moments(gp.factors, m, s)
        return jnp.sum(w * M) + jnp.sum(S) + jnp.sum(s @ V)

    with jax.enable_x64(True):
        check_grads(jax.jit(loss), (jnp.asarray([0.1, -0.2, 0.3]), jnp.asarray(0.2 * np.eye(3) + 0.05)),
                    order=1, modes=("rev",), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_fitc_marginal_likelihood_matches_the_dense_fitc_covariance():
    X, Y, hyp = _data(N=40, E=1)
    Z = X[::5]
    gp = GPModel(X, Y, **hyp, inducing=Z)
    ell, sf2, sn2 = hyp["lengthscales"][0], hyp["signal_std"][0] ** 2, hyp["noise_std"][0] ** 2
    with jax.enable_x64(True):
        Kuu = np.asarray(se_kernel(jnp.asarray(Z), jnp.asarray(Z), ell, sf2)) + 1e-8 * sf2 * np.eye(len(Z))
        Kuf = np.asarray(se_kernel(jnp.asarray(Z), jnp.asarray(X), ell, sf2))
    Q = Kuf.T @ np.linalg.solve(Kuu, Kuf)
    cov = Q + np.diag(sf2 - np.diag(Q) + sn2)
    ref = multivariate_normal(np.zeros(len(X)), cov).logpdf(Y[:, 0])
    assert gp.log_marginal_likelihood == pytest.approx(ref, rel=1e-8)


def test_fitc_model_saves_and_loads_with_its_inducing_inputs(tmp_path):
    X, Y, hyp = _data()
    gp = GPModel(X, Y, **hyp, inducing=X[::3])
    back = gptrack_ctrl.load(gp.save(tmp_path / "fitc"))
    np.testing.assert_array_equal(back.inducing, gp.inducing)
    Xs = np.random.default_rng(2).standard_normal((5, 3))
    np.testing.assert_array_equal(back.predict(Xs)[0], gp.predict(Xs)[0])
    with pytest.raises(ValueError, match="inducing"):
        GPModel(X, Y, **hyp, inducing=np.zeros((4, 2)))


def test_fitc_training_raises_its_own_marginal_likelihood_and_tracks_the_exact_fit():
    X, Y, hyp = _data(N=150, D=3, E=2, seed=5)
    start = GPModel(X, Y, **hyp, inducing=X[np.sort(np.random.default_rng(0).choice(150, 25, replace=False))])
    fitted = GPModel.fit(X, Y, restarts=0, rng=np.random.default_rng(0), inducing=25)
    np.testing.assert_array_equal(fitted.inducing, start.inducing)       # the same draw of M = 25 points
    refit = GPModel(X, Y, fitted.lengthscales, fitted.signal_std, fitted.noise_std, inducing=start.inducing)
    assert refit.log_marginal_likelihood == pytest.approx(fitted.log_marginal_likelihood, rel=1e-10)
    assert fitted.log_marginal_likelihood > start.log_marginal_likelihood
    exact = GPModel.fit(X, Y, restarts=0)
    Xs = np.random.default_rng(6).standard_normal((200, 3))
    rmse = np.sqrt(np.mean((fitted.predict(Xs)[0] - exact.predict(Xs)[0]) ** 2))
    assert rmse < 0.2 * Y.std()                                         # a zero model scores about 1
    with pytest.raises(ValueError, match="between 1 and N"):
        GPModel.fit(X, Y, inducing=0)


def test_the_regulator_switches_to_fitc_above_its_threshold():
    from gptrack_ctrl import CartPole, LinearReference, SelfTuningRegulator, cart_position_map

    plant = CartPole()
    ref = LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n))
    kwargs = dict(progress=False, initial_seconds=3.0, rollout_seconds=1.5, opt_maxiter=5, horizon=1.5)
    sparse = SelfTuningRegulator(plant, ref, 1, sparse_above=15, n_inducing=12, **kwargs).fit(iterations=1, rng=0)
    assert sparse.model.gp.inducing.shape == (12, 4) and sparse.model.gp.N == 20
    exact = SelfTuningRegulator(plant, ref, 1, **kwargs).fit(iterations=1, rng=0)
    assert exact.model.gp.inducing is None


def test_optimised_inducing_inputs_raise_the_fitc_likelihood_and_approach_the_exact_gp():
    X, Y, _ = _data(N=150, D=2, E=2, seed=5)
    fixed = GPModel.fit(X, Y, inducing=6, restarts=0, rng=np.random.default_rng(0))
    moved = GPModel.fit(X, Y, inducing=6, restarts=0, rng=np.random.default_rng(0), optimize_inducing=True)
    assert moved.inducing.shape == (6, 2)
    assert not np.allclose(moved.inducing, fixed.inducing)
    assert moved.log_marginal_likelihood > fixed.log_marginal_likelihood + 1.0
    exact = GPModel.fit(X, Y, restarts=0)
    Xs = np.random.default_rng(2).standard_normal((200, 2))
    err_fixed = np.abs(fixed.predict(Xs)[0] - exact.predict(Xs)[0]).mean()
    err_moved = np.abs(moved.predict(Xs)[0] - exact.predict(Xs)[0]).mean()
    assert err_moved < err_fixed
    with pytest.raises(ValueError, match="optimize_inducing needs inducing"):
        GPModel.fit(X, Y, optimize_inducing=True)
