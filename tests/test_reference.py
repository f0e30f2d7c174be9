"""Reference models: stationary statistics, preview augmentation, Kalman predict of the preview state."""

import numpy as np
import pytest
from filterpy.kalman import predict as filterpy_predict

from gptrack_ctrl.reference import LinearReference, cart_position_map


def first_order(n=4, start="stationary"):
    return LinearReference.first_order(0.98, 0.6, cart_position_map(n), start=start)


def test_first_order_starts_at_rest_by_default_then_follows_the_filter():
    ref = LinearReference.first_order(0.98, 0.6, cart_position_map(4))
    assert ref.cov0[0, 0] == 0.0 and ref.mean0[0] == 0.0
    rng = np.random.default_rng(1)
    draws = np.array([ref.sample(41, rng)[:, 0] for _ in range(4000)])
    assert np.all(draws[:, 0] == 0.0)
    # var(r_k) = std^2 (1 - a^(2k)) from rest
    np.testing.assert_allclose(draws[:, [10, 40]].std(0), 0.6 * np.sqrt(1 - 0.98 ** (2 * np.array([10, 40]))),
                               rtol=0.05)
    stationary = ref.stationary()
    np.testing.assert_allclose(stationary.cov0, [[0.36]])
    np.testing.assert_array_equal(stationary.A_f, ref.A_f)
    np.testing.assert_array_equal(stationary.B_f, ref.B_f)
    with pytest.raises(ValueError, match="start must be"):
        LinearReference.first_order(0.98, 0.6, cart_position_map(4), start="random")
    with pytest.raises(ValueError, match="no stationary distribution"):
        LinearReference([[1.0]], [[0.0]], [[1.0]], cov0=[[1.0]]).stationary()


def test_first_order_sample_std_matches_stationary_std():
    ref = first_order()
    rng = np.random.default_rng(0)
    samples = np.concatenate([ref.sample(400, rng)[::50, 0] for _ in range(400)])  # ~independent draws
    assert ref.stationary_cov()[0, 0] == pytest.approx(0.36)
    assert np.std(samples) == pytest.approx(0.6, rel=0.05)
    long = ref.sample(200_000, rng)[:, 0]
    assert np.std(long) == pytest.approx(0.6, rel=0.05)
    lag1 = np.corrcoef(long[:-1], long[1:])[0, 1]
    assert lag1 == pytest.approx(0.98, abs=0.005)


@pytest.mark.parametrize("Hr", [1, 2, 5])
def test_augment_shapes_and_shift_structure(Hr):
    ref = LinearReference.sinusoid(0.8, 0.05, 0.6, cart_position_map(6, 2))
    A_r, B_r, C_r = ref.augment(Hr)
    p = 2
    assert A_r.shape == (p * Hr, p * Hr) and B_r.shape == (p * Hr, 1) and C_r.shape == (6, p * Hr)
    r = ref.sample(Hr + 1, np.random.default_rng(3))
    x_r = r[:Hr].ravel()
    np.testing.assert_allclose(A_r @ x_r, r[1:Hr + 1].ravel(), atol=1e-12)  # shift + filter on the last block
    np.testing.assert_allclose(C_r @ x_r, ref.S @ r[0])
    assert np.all(B_r[: p * (Hr - 1)] == 0)


def test_augment_noise_enters_last_block_only():
    ref = first_order()
    A_r, B_r, C_r = ref.augment(4)
    np.testing.assert_allclose(B_r.ravel(), [0, 0, 0, 0.6 * np.sqrt(1 - 0.98**2)])
    np.testing.assert_allclose(A_r[:3, 1:], np.eye(3))
    assert A_r[3, 3] == 0.98 and np.count_nonzero(A_r) == 4


def test_preview_moments_match_samples():
    ref = first_order()
    rng = np.random.default_rng(4)
    draws = np.array([ref.sample(5, rng).ravel() for _ in range(40_000)])
    mean, cov = ref.preview_moments(5)
    np.testing.assert_allclose(draws.mean(0), mean, atol=0.02)
    np.testing.assert_allclose(np.cov(draws.T), cov, atol=0.02)


def test_kalman_predict_of_preview_against_monte_carlo_and_filterpy():
    ref = first_order()
    Hr = 3
    A_r, B_r, _ = ref.augment(Hr)
    rng = np.random.default_rng(5)
    mean = np.array([0.3, -0.1, 0.2])
    L = rng.standard_normal((3, 3)) * 0.3
    cov = L @ L.T + 0.01 * np.eye(3)
    m1, P1, cross = ref.predict(mean, cov, Hr)
    xs = rng.multivariate_normal(mean, cov, 200_000)
    ys = xs @ A_r.T + rng.standard_normal((len(xs), 1)) @ B_r.T
    np.testing.assert_allclose(ys.mean(0), m1, atol=5e-3)
    np.testing.assert_allclose(np.cov(ys.T), P1, atol=5e-3)
    np.testing.assert_allclose(((xs - mean).T @ (ys - ys.mean(0))) / len(xs), cross, atol=5e-3)
    fm, fP = filterpy_predict(mean, cov, A_r, B_r @ B_r.T)
    np.testing.assert_allclose(m1, fm, atol=1e-14)
    np.testing.assert_allclose(P1, fP, atol=1e-14)


def test_sinusoid_starts_at_zero_position_with_a_gaussian_amplitude():
    omega, dt, std = 0.8, 0.05, 0.6
    ref = LinearReference.sinusoid(omega, dt, std, cart_position_map(6, 2))
    rng = np.random.default_rng(6)
    t = dt * np.arange(400)
    amplitudes = []
    for _ in range(2000):
        r = ref.sample(400, rng)
        amp = r[0, 1] / omega                                   # r(t) = A sin(omega t): r_0 = [0, A omega]
        assert r[0, 0] == 0.0
        np.testing.assert_allclose(r[:, 0], amp * np.sin(omega * t), atol=1e-10)
        np.testing.assert_allclose(r[:, 1], amp * omega * np.cos(omega * t), atol=1e-10)
        amplitudes.append(amp)
    assert np.std(amplitudes) == pytest.approx(std, rel=0.05) and abs(np.mean(amplitudes)) < 0.05
    with pytest.raises(ValueError, match="start must be"):
        LinearReference.sinusoid(omega, dt, std, cart_position_map(6, 2), start="rest")


def test_sinusoid_stationary_law_is_the_random_phase_law_and_invariant():
    omega, dt, std = 0.8, 0.05, 0.6
    ref = LinearReference.sinusoid(omega, dt, std, cart_position_map(6, 2))
    assert ref.marginally_stable
    stationary = ref.stationary()
    Sigma = ref.stationary_cov()
    np.testing.assert_allclose(Sigma, np.diag([std**2, (omega * std) ** 2]))
    np.testing.assert_allclose(stationary.cov0, Sigma)
    np.testing.assert_allclose(ref.A_f @ Sigma @ ref.A_f.T, Sigma, atol=1e-12)
    draws = np.array([stationary.sample(60, np.random.default_rng(k))[[0, 59], 0] for k in range(3000)])
    np.testing.assert_allclose(draws.std(0), [std, std], rtol=0.06)   # the position law does not change
    with pytest.raises(ValueError, match="not stationary"):
        LinearReference(ref.A_f, ref.B_f, ref.S, cov0=ref.cov0, invariant_cov=np.diag([1.0, 2.0]))
    with pytest.raises(ValueError, match="has its own"):
        LinearReference([[0.9]], [[0.1]], [[1.0]], invariant_cov=[[1.0]])


def test_same_seed_same_samples():
    ref = first_order()
    np.testing.assert_array_equal(ref.sample(50, np.random.default_rng(9)), ref.sample(50, np.random.default_rng(9)))


def test_bad_inputs_raise():
    S = cart_position_map(4)
    with pytest.raises(ValueError, match="Hr must be >= 1"):
        first_order().augment(0)
    with pytest.raises(TypeError, match="Hr must be an int"):
        first_order().augment(2.5)
    with pytest.raises(ValueError, match=r"\|a\| < 1"):
        LinearReference.first_order(1.0, 0.6, S)
    with pytest.raises(ValueError, match="std must be positive"):
        LinearReference.first_order(0.9, -1.0, S)
    with pytest.raises(ValueError, match="pass cov0"):
        LinearReference([[1.0]], [[0.0]], S)
    with pytest.raises(ValueError, match="A_f must be a square"):
        LinearReference(np.ones((2, 3)), np.ones((2, 1)), np.ones((4, 2)))
    with pytest.raises(ValueError, match=r"S must have shape \[\*, 2\]"):
        LinearReference(0.5 * np.eye(2), np.ones((2, 1)), np.ones((4, 3)))
    with pytest.raises(ValueError, match="NaN"):
        LinearReference([[np.nan]], [[1.0]], S)
    with pytest.raises(TypeError, match="Generator"):
        first_order().sample(10, rng=1.5)


def test_augmented_state_stacks_current_sample_first():
    from gptrack_ctrl.reference import augmented_state

    preview = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])  # Hr = 3, p = 2
    x_tr = augmented_state([0.1, 0.2], preview, 2, 2, 3)
    np.testing.assert_array_equal(x_tr, [0.1, 0.2, 1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(augmented_state([0.1, 0.2], preview.ravel(), 2, 2, 3), x_tr)
    with pytest.raises(ValueError, match=r"preview must have shape \[3, 2\]"):
        augmented_state([0.1, 0.2], preview.T, 2, 2, 3)
