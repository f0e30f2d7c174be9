"""Tests of the SE-ARD GP: moment matching vs Monte Carlo, gradients vs finite differences, training."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.stats import multivariate_normal

from gptrack_ctrl.dynamics import DynamicsModel, training_pairs
from gptrack_ctrl.gp import (
    GPJitterWarning,
    GPModel,
    GPOptimizationWarning,
    LogHyperparameters,
    hyper_penalty,
    load,
    moments,
    neg_log_marginal_likelihood,
    pad_factors,
)


def random_gp(D: int, E: int, N: int = 40, seed: int = 0, bucket: int = 50) -> GPModel:
    """A small GP on smooth random targets with hand-set hyperparameters (no training)."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((N, D))
    W = rng.standard_normal((D, E))
    Y = np.sin(X @ W) + 0.3 * np.cos(X[:, :1] * np.arange(1, E + 1)) + 0.05 * rng.standard_normal((N, E))
    ell = rng.uniform(0.8, 1.8, (E, D))
    return GPModel(X, Y, ell, rng.uniform(0.6, 1.4, E), rng.uniform(0.05, 0.2, E), bucket=bucket)


def random_input(D: int, seed: int, scale: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    A = scale * rng.standard_normal((D, D)) / np.sqrt(D)
    return 0.3 * rng.standard_normal(D), A @ A.T + 0.2 * scale**2 * np.eye(D)


# ------------------------------------------------------------------------------------------ Monte Carlo


@pytest.mark.parametrize("D", [3, 5, 7])
@pytest.mark.parametrize("E", [2, 4])
def test_moments_match_monte_carlo(D: int, E: int) -> None:
    gp = random_gp(D, E, seed=D * 10 + E)
    m, s = random_input(D, seed=D + E, scale=0.7)
    M, S, C = gp.predict_moments(m, s)

    n = 100_000
    x = np.random.default_rng(123).multivariate_normal(m, s, size=n)
    mu, var = gp.predict(x)                                   # exact posterior at each sample
    mu_c, x_c = mu - mu.mean(0), x - x.mean(0)
    M_mc = mu.mean(0)
    S_mc = mu_c.T @ mu_c / (n - 1) + np.diag(var.mean(0))     # law of total covariance
    C_mc = x_c.T @ mu_c / (n - 1)                             # cov(x, f) = cov(x, E[f | x])
    se_M = mu.std(0) / np.sqrt(n)
    se_S = (mu_c[:, :, None] * mu_c[:, None, :]).std(0) / np.sqrt(n) + np.diag(var.std(0) / np.sqrt(n))
    se_C = (x_c[:, :, None] * mu_c[:, None, :]).std(0) / np.sqrt(n)

    tol = 5.0
    z = [np.max(np.abs(a - b) / se) for a, b, se in ((M, M_mc, se_M), (S, S_mc, se_S), (C, C_mc, se_C))]
    err = [np.abs(M - M_mc).max(), np.abs(S - S_mc).max(), np.abs(C - C_mc).max()]
    print(f"D={D} E={E}: max |analytic - MC| / SE for M, S, C = {z[0]:.2f}, {z[1]:.2f}, {z[2]:.2f}; "
          f"max abs err {err[0]:.1e}, {err[1]:.1e}, {err[2]:.1e}")
    assert np.all(np.abs(M - M_mc) <= tol * se_M + 1e-12), (M, M_mc, se_M)
    assert np.all(np.abs(S - S_mc) <= tol * se_S + 1e-12), (S, S_mc, se_S)
    assert np.all(np.abs(C - C_mc) <= tol * se_C + 1e-12), (C, C_mc, se_C)
    # the input uncertainty matters: the answer is far from the deterministic prediction at the mean
    mu0, var0 = gp.predict(m[None])
    assert np.max(np.abs(M - mu0[0]) / se_M) > 20
    assert np.max(np.abs(np.diag(S) - var0[0]) / np.diag(se_S)) > 20
    assert np.max(np.abs(S - np.diag(np.diag(S))) / se_S) > 5  # cross-covariances are non-trivial
    assert np.allclose(S, S.T) and np.linalg.eigvalsh(S).min() > 0


def test_moments_agree_with_direct_formula() -> None:
    """Against a loop over the data of the textbook formula with explicit inverses (Deisenroth 2010)."""
    gp = random_gp(3, 2, seed=3)
    m, s = random_input(3, seed=4)
    M, S, C = gp.predict_moments(m, s)
    beta, iK = np.asarray(gp.factors.beta)[:, :gp.N], np.asarray(gp.factors.iK)[:, :gp.N, :gp.N]
    sf2, nu, D = gp.signal_std**2, gp.X - m, 3
    Lam = [np.diag(gp.lengthscales[a] ** 2) for a in range(2)]
    k = [sf2[a] * np.exp(-0.5 * np.sum(nu**2 / gp.lengthscales[a] ** 2, 1)) for a in range(2)]
    q = [sf2[a] / np.sqrt(np.linalg.det(s @ np.linalg.inv(Lam[a]) + np.eye(D)))
         * np.exp(-0.5 * np.einsum("nd,de,ne->n", nu, np.linalg.inv(s + Lam[a]), nu)) for a in range(2)]
    M_ref = np.array([beta[a] @ q[a] for a in range(2)])
    C_ref = np.column_stack([s @ np.linalg.inv(s + Lam[a]) @ (nu.T @ (beta[a] * q[a])) for a in range(2)])
    S_ref = np.zeros((2, 2))
    for a in range(2):
        for b in range(2):
            iLa, iLb = np.linalg.inv(Lam[a]), np.linalg.inv(Lam[b])
            R = s @ (iLa + iLb) + np.eye(D)
            Z = (nu @ iLa)[:, None, :] + (nu @ iLb)[None, :, :]
            Q = np.outer(k[a], k[b]) / np.sqrt(np.linalg.det(R)) * np.exp(
                0.5 * np.einsum("ijd,de,ije->ij", Z, np.linalg.solve(R, s), Z))
            S_ref[a, b] = (beta[a] @ Q @ beta[b] - M_ref[a] * M_ref[b]
                           + (a == b) * (sf2[a] - np.sum(iK[a] * Q)))
    np.testing.assert_allclose(M, M_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(S, S_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(C, C_ref, rtol=1e-10, atol=1e-13)


def test_zero_input_covariance_reduces_to_predict() -> None:
    gp = random_gp(3, 4, seed=5)
    m, _ = random_input(3, seed=6)
    mu, var = gp.predict(m[None])
    M, S, C = gp.predict_moments(m, np.zeros((3, 3)))
    np.testing.assert_allclose(M, mu[0], atol=1e-12)
    np.testing.assert_allclose(S, np.diag(var[0]), atol=1e-12)
    np.testing.assert_allclose(C, 0.0, atol=1e-15)
    M2, S2, _ = gp.predict_moments(m, 1e-9 * np.eye(3))     # continuous at s = 0
    np.testing.assert_allclose(M2, mu[0], atol=1e-7)
    np.testing.assert_allclose(S2, np.diag(var[0]), atol=1e-7)


def test_padding_invariance() -> None:
    gp1 = random_gp(5, 4, seed=8, bucket=1)
    gp50 = random_gp(5, 4, seed=8, bucket=50)
    gp64 = random_gp(5, 4, seed=8, bucket=64)
    assert gp1.factors.X.shape[0] == 40 and gp50.factors.X.shape[0] == 50
    assert np.all(np.asarray(gp50.factors.beta)[:, 40:] == 0)
    iK = np.asarray(gp50.factors.iK)
    assert np.all(iK[:, 40:] == 0) and np.all(iK[:, :, 40:] == 0)
    m, s = random_input(5, seed=9)
    ref = gp1.predict_moments(m, s)
    for other in (gp50, gp64):
        for a, b in zip(ref, other.predict_moments(m, s)):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(gp1.log_marginal_likelihood, other.log_marginal_likelihood, rtol=1e-12)
    with jax.enable_x64(True):
        padded = pad_factors(gp1.factors, 50)
        out = jax.jit(moments)(padded, jnp.asarray(m), jnp.asarray(s))
    for a, b in zip(ref[:2], out[:2]):
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(ref[2], s @ np.asarray(out[2]), rtol=1e-11, atol=1e-13)


# ------------------------------------------------------------------------------------------ gradients


def _weighted_moments(factors, m, s, wM, wS, wV):
    M, S, V = moments(factors, m, s)
    return jnp.sum(wM * M) + jnp.sum(wS * S) + jnp.sum(wV * (s @ V))


@pytest.mark.parametrize("singular", [False, True])
def test_moments_gradient_matches_finite_differences(singular: bool) -> None:
    D, E = 4, 3
    gp = random_gp(D, E, N=25, seed=11)
    m, s = random_input(D, seed=12)
    if singular:                                   # rank-1 input covariance: s is never inverted
        v = np.random.default_rng(1).standard_normal(D)
        s = 0.3 * np.outer(v, v)
    rng = np.random.default_rng(13)
    w = [rng.standard_normal(E), rng.standard_normal((E, E)), rng.standard_normal((D, E))]
    with jax.enable_x64(True):
        f = gp.factors
        loss = jax.jit(lambda mm, ss: _weighted_moments(f, mm, ss, *w))
        check_grads(loss, (jnp.asarray(m), jnp.asarray(s)), order=1, modes=("rev",), eps=1e-6, atol=1e-7,
                    rtol=1e-6)
        gm, gs = (np.asarray(g) for g in jax.grad(loss, argnums=(0, 1))(jnp.asarray(m), jnp.asarray(s)))
    assert np.abs(gm).max() > 1e-2 and np.abs(gs).max() > 1e-2


def test_moments_gradient_with_respect_to_the_data_matches_finite_differences() -> None:
    """The data (training inputs, beta, iK) are not differentiated in a propagation, but their gradients
    through the N x N contraction's custom reverse pass are exact too."""
    D, E = 3, 2
    gp = random_gp(D, E, N=15, seed=16)
    m, s = random_input(D, seed=17)
    rng = np.random.default_rng(18)
    w = [rng.standard_normal(E), rng.standard_normal((E, E)), rng.standard_normal((D, E))]
    with jax.enable_x64(True):
        f = gp.factors
        loss = jax.jit(lambda X, beta, iK: _weighted_moments(f._replace(X=X, beta=beta, iK=iK), jnp.asarray(m),
                                                             jnp.asarray(s), *w))
        check_grads(loss, (f.X, f.beta, f.iK), order=1, modes=("rev",), eps=1e-6, atol=1e-7, rtol=1e-6)


def test_moments_inside_scan_and_grad() -> None:
    """The propagation calls moments inside lax.scan and differentiates through it."""
    gp = random_gp(3, 3, N=20, seed=14)
    m, s = random_input(3, seed=15)
    with jax.enable_x64(True):
        f = gp.factors

        def rollout(m0: jax.Array) -> jax.Array:
            def step(carry, _):
                mm, ss = carry
                M, S, V = moments(f, mm, ss)
                C = ss @ V
                return (mm + M, ss + S + C + C.T + 0.01 * jnp.eye(3)), jnp.trace(ss)
            _, tr = jax.lax.scan(step, (m0, jnp.asarray(s)), None, length=4)
            return jnp.sum(tr)

        check_grads(jax.jit(rollout), (jnp.asarray(m),), order=1, modes=("rev",), eps=1e-6, atol=1e-7,
                    rtol=1e-6)


def test_marginal_likelihood_value_and_gradient() -> None:
    gp = random_gp(3, 1, N=30, seed=16, bucket=1)
    X, y = gp.X, gp.Y[:, 0]
    hyp = LogHyperparameters(np.array([0.1, -0.2, 0.3]), np.float64(0.05), np.float64(np.log(0.1)))
    # value against scipy's Gaussian log density
    ell, sf2, sn2 = np.exp(hyp.log_lengthscales), np.exp(2 * hyp.log_signal_std), np.exp(2 * hyp.log_noise_std)
    d2 = np.sum(((X[:, None, :] - X[None, :, :]) / ell) ** 2, -1)
    K = sf2 * np.exp(-0.5 * d2) + sn2 * np.eye(30)
    ref = -multivariate_normal(np.zeros(30), K).logpdf(y)
    with jax.enable_x64(True):
        mask = jnp.ones(30)
        lsx = jnp.log(jnp.asarray(X.std(0)))

        def obj(th: jax.Array) -> jax.Array:
            nl = neg_log_marginal_likelihood(th, jnp.asarray(X), jnp.asarray(y), mask)
            return nl + hyper_penalty(th, lsx)

        hyp_j = jax.tree_util.tree_map(jnp.asarray, hyp)
        check_grads(jax.jit(obj), (hyp_j,), order=1, modes=("rev",), eps=1e-6, atol=1e-7, rtol=1e-6)
        nlml_vg = jax.jit(jax.value_and_grad(neg_log_marginal_likelihood))
        v0, g0 = nlml_vg(hyp_j, jnp.asarray(X), jnp.asarray(y), mask)
        nl = float(v0)
        # padded points leave value and gradient unchanged
        Xp = jnp.concatenate([jnp.asarray(X), jnp.zeros((10, 3))])
        yp = jnp.concatenate([jnp.asarray(y), jnp.ones(10)])
        mp = jnp.concatenate([mask, jnp.zeros(10)])
        vp, gpd = nlml_vg(hyp_j, Xp, yp, mp)
    np.testing.assert_allclose(nl, ref, rtol=1e-10)
    np.testing.assert_allclose(float(vp), float(v0), rtol=1e-12)
    for a, b in zip(gpd, g0):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12)
    # the penalty is a wall: negligible inside, large outside
    with jax.enable_x64(True):
        pen = jax.jit(hyper_penalty)
        inside = float(pen(LogHyperparameters.from_vector(jnp.array([0.0, 1.0, -1.0, 0.0, -2.0])), jnp.zeros(3)))
        outside = float(pen(LogHyperparameters.from_vector(jnp.array([0.0, 0.0, 0.0, 0.0, -np.log(2000.0)])),
                            jnp.zeros(3)))
    assert inside < 1e-10 and outside > 100


# ------------------------------------------------------------------------------------------ training


def cartpole_samples(n: int, rng: np.random.Generator, noise: bool) -> tuple[np.ndarray, np.ndarray]:
    from gptrack_ctrl.plants import CartPole

    plant = CartPole()
    x = rng.uniform(-1, 1, (n, 4)) * np.array([1.0, 2.0, np.pi / 2, 3.0])
    u = rng.uniform(-plant.u_max, plant.u_max, (n, 1))
    nxt = np.array([plant.step(xi, ui, rng=rng if noise else None) for xi, ui in zip(x, u)])
    return np.column_stack([x, u]), nxt - x


def test_cartpole_one_step_accuracy() -> None:
    X, Y = cartpole_samples(200, np.random.default_rng(0), noise=True)
    Xt, Yt = cartpole_samples(500, np.random.default_rng(1), noise=False)
    gp = GPModel.fit(X, Y, rng=np.random.default_rng(2))
    mean, var = gp.predict(Xt)
    rmse, std = np.sqrt(np.mean((mean - Yt) ** 2, 0)), Yt.std(0)
    print("one-step RMSE", rmse, "target std", std, "ratio", rmse / std, "noise_std", gp.noise_std)
    assert np.all(rmse < 0.1 * std), rmse / std
    assert np.all((gp.noise_std > 0.004) & (gp.noise_std < 0.03))     # true process noise std 0.01
    # the latent predictive std is calibrated to within a factor of a few
    z = (mean - Yt) / np.sqrt(var)
    assert np.all(np.abs(np.std(z, 0) - 1) < 2)
    # training raised the likelihood above pilco's initial guess
    init = GPModel(X, Y, np.tile(X.std(0), (4, 1)), Y.std(0), Y.std(0) / 10)
    assert gp.log_marginal_likelihood > init.log_marginal_likelihood + 100


def test_fit_is_reproducible_and_validates() -> None:
    gp = random_gp(2, 1, N=25, seed=20)
    a = GPModel.fit(gp.X, gp.Y, restarts=1, rng=np.random.default_rng(3), maxiter=50)
    b = GPModel.fit(gp.X, gp.Y, restarts=1, rng=np.random.default_rng(3), maxiter=50)
    np.testing.assert_array_equal(a.lengthscales, b.lengthscales)
    with pytest.raises(TypeError, match="rng"):
        GPModel.fit(gp.X, gp.Y, rng=3)
    with pytest.raises(ValueError, match="restarts"):
        GPModel.fit(gp.X, gp.Y, restarts=-1)


def test_constant_targets_are_handled() -> None:
    X = np.random.default_rng(4).standard_normal((20, 2))
    Y = np.column_stack([np.full(20, 2.5), np.sin(X[:, 0])])
    with pytest.warns(GPOptimizationWarning, match="constant"):
        gp = GPModel.fit(X, Y, restarts=0, maxiter=100)
    mean, var = gp.predict(X[:5])
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
    np.testing.assert_allclose(mean[:, 0], 2.5, atol=1e-2)


def test_jitter_is_added_and_reported() -> None:
    X0 = np.random.default_rng(5).standard_normal((10, 2))
    X = np.concatenate([X0] * 4)                             # every input four times
    Y = np.sin(X[:, :1]) + np.arange(40)[:, None] * 1e-3     # conflicting targets
    with pytest.warns(GPJitterWarning):
        gp = GPModel(X, Y, 1.0, 1.0, 1e-10)
    assert gp.jitter[0] > 0 and np.all(np.isfinite(gp.predict(X0)[0]))


# ------------------------------------------------------------------------------------------ bad input


def test_bad_inputs_raise() -> None:
    rng = np.random.default_rng(6)
    X, Y = rng.standard_normal((10, 3)), rng.standard_normal((10, 2))
    ok = {"lengthscales": np.ones((2, 3)), "signal_std": np.ones(2), "noise_std": 0.1 * np.ones(2)}
    Xn = X.copy()
    Xn[2, 1] = np.nan
    with pytest.raises(ValueError, match="X contains NaN"):
        GPModel(Xn, Y, **ok)
    with pytest.raises(ValueError, match=r"Y must have shape \[10, \*\]"):
        GPModel(X, Y[:8], **ok)
    with pytest.raises(ValueError, match="Y contains NaN"):
        GPModel(X, np.where(Y > 1, np.inf, Y), **ok)
    with pytest.raises(ValueError, match="lengthscales must be positive"):
        GPModel(X, Y, **{**ok, "lengthscales": -np.ones((2, 3))})
    with pytest.raises(ValueError, match=r"lengthscales must have shape \[E, D\]"):
        GPModel(X, Y, **{**ok, "lengthscales": np.ones((2, 4))})
    with pytest.raises(ValueError, match="noise_std must be positive"):
        GPModel(X, Y, **{**ok, "noise_std": np.zeros(2)})
    with pytest.raises(ValueError, match="signal_std"):
        GPModel(X, Y, **{**ok, "signal_std": np.ones(3)})
    with pytest.raises(ValueError, match="N=2 points but D=3"):
        GPModel(X[:2], Y[:2], **ok)
    with pytest.raises(ValueError, match="N=2 points but D=3"):
        GPModel.fit(X[:2], Y[:2])
    gp = GPModel(X, Y, **ok)
    with pytest.raises(ValueError, match=r"Xs must have shape \[\*, 3\]"):
        gp.predict(np.ones((4, 2)))
    with pytest.raises(ValueError, match=r"m must have shape \[3\]"):
        gp.predict_moments(np.ones(2), np.eye(3))
    with pytest.raises(ValueError, match="s must be a square matrix of shape"):
        gp.predict_moments(np.ones(3), np.eye(2))
    with pytest.raises(ValueError, match="s must be positive semi-definite"):
        gp.predict_moments(np.ones(3), -np.eye(3))
    with pytest.raises(ValueError, match="s must be symmetric"):
        gp.predict_moments(np.ones(3), np.triu(np.ones((3, 3))))


# ------------------------------------------------------------------------------------------ persistence


def test_save_load_round_trip(tmp_path) -> None:
    gp = random_gp(3, 2, seed=21)
    path = gp.save(tmp_path / "model")
    assert path.suffix == ".npz"
    with np.load(path, allow_pickle=False) as f:               # plain arrays, no pickle
        assert "metadata" in f.files
    for loaded in (GPModel.load(path), load(path)):
        np.testing.assert_array_equal(loaded.lengthscales, gp.lengthscales)
        m, s = random_input(3, seed=22)
        for a, b in zip(gp.predict_moments(m, s), loaded.predict_moments(m, s)):
            np.testing.assert_array_equal(a, b)
        assert loaded.log_marginal_likelihood == gp.log_marginal_likelihood


def test_pickle_round_trip_keeps_float64_outside_an_x64_scope() -> None:
    import pickle

    gp = random_gp(3, 2, N=60, seed=23)
    m, s = random_input(3, seed=24)
    before = gp.predict_moments(m, s)                          # forms and keeps the pair weights
    assert not jax.config.jax_enable_x64                       # JAX's default: float32 arrays
    back = pickle.loads(pickle.dumps(gp))
    assert {a.dtype for a in jax.tree_util.tree_leaves(back.factors)} == {np.dtype(np.float64)}
    for a, b in zip(before, back.predict_moments(m, s)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.pair_weights, gp.pair_weights)


# ------------------------------------------------------------------------------------------ dynamics


def cartpole_rollouts(rng, episodes, T, u_max, noisy):
    """Random-input rollouts of the cart-pole from near upright: states [T + 1, 4] and inputs [T, 1] each."""
    from gptrack_ctrl.plants import CartPole

    plant, states, inputs = CartPole(), [], []
    for _ in range(episodes):
        x = [rng.normal(0, 0.1, 4)]
        u = rng.uniform(-u_max, u_max, (T, 1))
        for k in range(T):
            x.append(plant.step(x[-1], u[k], rng=rng if noisy else None))
        states.append(np.array(x))
        inputs.append(u)
    return plant, states, inputs


def test_dynamics_model_pairs_fit_and_save(tmp_path) -> None:
    _, states, inputs = cartpole_rollouts(np.random.default_rng(7), 3, 15, 3.0, noisy=True)
    inputs[0] = inputs[0][:, 0]                                # 1-D inputs accepted for m = 1
    X, Y = training_pairs(states, inputs)
    assert X.shape == (45, 5) and Y.shape == (45, 4)
    np.testing.assert_array_equal(X[16, :4], states[1][1])
    np.testing.assert_array_equal(Y[16], states[1][2] - states[1][1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GPOptimizationWarning)
        dyn = DynamicsModel.fit(states, inputs, restarts=0, maxiter=100)
    assert (dyn.n, dyn.m) == (4, 1) and dyn.noise_var.shape == (4,)
    assert dyn.factors.X.shape == (50, 5) and dyn.factors.beta.shape == (4, 50)
    mean, var = dyn.predict(states[0][3], inputs[0][3:4])
    assert mean.shape == (4,) and np.all(var >= dyn.noise_var)
    assert np.abs(mean - states[0][4]).max() < 0.2
    path = dyn.save(tmp_path / "dyn.npz")
    dyn2 = DynamicsModel.load(path)
    np.testing.assert_array_equal(dyn2.predict(states[0][3], inputs[0][3:4])[0], mean)
    with pytest.raises(ValueError, match="not a GPModel"):
        GPModel.load(path)
    with pytest.raises(ValueError, match=r"inputs_list\[1\] must have shape \[15, 1\]"):
        training_pairs(states, [inputs[0], inputs[1][:10], inputs[2]])


def test_dynamics_model_without_the_cart_position_and_its_linearisation(tmp_path) -> None:
    plant, states, inputs = cartpole_rollouts(np.random.default_rng(8), 6, 8, 4.0, noisy=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GPOptimizationWarning)
        dyn = DynamicsModel.fit(states, inputs, restarts=0, maxiter=200, state_inputs=[1, 2, 3])
    assert dyn.gp.D == 4 and dyn.state_inputs.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(dyn.input_map, np.eye(5)[[1, 2, 3, 4]])
    # the prediction of x' - x does not depend on where the cart is
    x, u = states[2][3], inputs[2][3]
    m0, v0 = dyn.predict(x, u)
    m1, v1 = dyn.predict(x + np.array([5.0, 0, 0, 0]), u)
    np.testing.assert_allclose(m1 - m0, [5.0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(v1, v0, atol=1e-12)
    # linearize: exact Jacobians of the GP mean, against central differences of predict
    sys = dyn.linearize(dt=plant.dt)
    assert sys.dt == plant.dt and sys.A.shape == (4, 4) and sys.B.shape == (4, 1)
    h, z = 1e-5, np.zeros(4)
    fd_A = np.column_stack([(dyn.predict(z + h * e, [0.0])[0] - dyn.predict(z - h * e, [0.0])[0]) / (2 * h)
                            for e in np.eye(4)])
    fd_B = (dyn.predict(z, [h])[0] - dyn.predict(z, [-h])[0]) / (2 * h)
    np.testing.assert_allclose(sys.A, fd_A, atol=1e-6)
    np.testing.assert_allclose(sys.B[:, 0], fd_B, atol=1e-6)
    # ... and close to the plant's exact linearisation where the data are (near upright)
    true = plant.linearize()
    assert np.abs(sys.B - true.B).max() < 0.05
    assert np.abs(sys.A[:, 1] - true.A[:, 1]).max() < 0.1
    again = DynamicsModel.load(dyn.save(tmp_path / "dyn"))
    assert again.state_inputs.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(again.predict(x, u)[0], m0)
    with pytest.raises(ValueError, match="distinct indices"):
        DynamicsModel(dyn.gp, 4, 1, state_inputs=[1, 1, 3])
    with pytest.raises(ValueError, match="2 states"):
        DynamicsModel(dyn.gp, 4, 1, state_inputs=[1, 2])
