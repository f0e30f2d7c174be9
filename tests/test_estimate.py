"""State estimators and output feedback: filterpy's KF/UKF against the steady-state Kalman filter, angles on the
circle, OutputFeedback reset/save/load, and measured outputs in simulate/evaluate."""

import control
import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import predict_steadystate, update_steadystate

import gptrack_ctrl
from gptrack_ctrl import (
    CartPole,
    DynamicsModel,
    GPModel,
    KalmanObserver,
    LearnedTracker,
    LinearPolicy,
    LinearReference,
    OutputFeedback,
    ReferenceGovernor,
    SaturatedLinearPolicy,
    UnscentedObserver,
    ZeroController,
    cart_position_map,
    design_lq_tracker,
    evaluate,
    simulate,
)

C_XTHETA = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])


@pytest.fixture(scope="module")
def linear():
    """A lightly damped oscillator with a drifting bias, position measured: (sys, A, B, C)."""
    dt = 0.1
    A = np.array([[1.0, dt, 0.0], [-0.3 * dt, 1.0 - 0.05 * dt, dt], [0.0, 0.0, 1.0]])
    B = np.array([[0.0], [dt], [0.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    return control.ss(A, B, np.eye(3), np.zeros((3, 1)), dt), A, B, C


def _run_linear(A, B, C, steps, q, r, seed):
    """True states [steps, n], inputs [steps, m] and measurements [steps, n_y] of x' = A x + B u + w, y = C x + v."""
    rng = np.random.default_rng(seed)
    n = len(A)
    x = 0.1 * rng.standard_normal(n)
    X, U, Y = [], [], []
    for _ in range(steps):
        u = np.array([np.sin(0.05 * len(X))])
        X.append(x)
        U.append(u)
        Y.append(C @ x + r * rng.standard_normal(len(C)))
        x = A @ x + B @ u + q * rng.standard_normal(n)
    return np.array(X), np.array(U), np.array(Y)


def _filter(observer, U, Y):
    """Posterior estimates x_{k|k} [steps, n] of the update-then-predict cycle."""
    out = []
    for u, y in zip(U, Y):
        out.append(observer.update(y))
        observer.predict(u)
    return np.array(out)


def test_kalman_observer_reaches_the_steady_state_filter(linear):
    sys, A, B, C = linear
    q, r = 0.02, 0.05
    X, U, Y = _run_linear(A, B, C, 4000, q, r, seed=0)
    kf = KalmanObserver(sys, C, measurement_std=r, process_std=q)
    est = _filter(kf, U, Y)
    # independent steady state: the filter DARE for the prior covariance, then the gain and posterior
    P_prior = scipy.linalg.solve_discrete_are(A.T, C.T, q**2 * np.eye(3), r**2 * np.eye(1))
    K = P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + r**2)
    P_post = (np.eye(3) - K @ C) @ P_prior
    np.testing.assert_allclose(kf.filter.K, K, rtol=1e-6)
    np.testing.assert_allclose(kf.P, P_prior, rtol=1e-6)                 # after the last predict
    np.testing.assert_allclose(kf.filter.P_post, P_post, rtol=1e-6)
    # filterpy's own steady-state filter with that gain gives the same estimates once the gain has converged
    x = np.zeros(3)
    steady = []
    for u, y in zip(U, Y):
        x = update_steadystate(x, y, K, C)
        steady.append(x)
        x = predict_steadystate(x, A, u, B)
    np.testing.assert_allclose(est[500:], np.array(steady)[500:], atol=1e-8)
    # and the estimation error has the posterior covariance
    err = est[200:] - X[200:]
    np.testing.assert_allclose(np.cov(err.T), P_post, rtol=0.15, atol=0.05 * np.abs(P_post).max())
    assert np.abs(err.mean(axis=0)).max() < 4 * np.sqrt(np.diag(P_post)).max() / np.sqrt(len(err) / 50)


def test_ukf_on_a_linear_model_agrees_with_the_kf(linear):
    sys, A, B, C = linear
    X, U, Y = _run_linear(A, B, C, 300, 0.02, 0.05, seed=1)
    kf = KalmanObserver(sys, C, measurement_std=0.05, process_std=0.02)
    ukf = UnscentedObserver(lambda x, u: A @ x + B @ u, C, measurement_std=0.05, process_std=0.02)
    np.testing.assert_allclose(_filter(ukf, U, Y), _filter(kf, U, Y), atol=1e-9)
    np.testing.assert_allclose(ukf.P, kf.P, atol=1e-12)


def test_with_tiny_noise_the_estimate_converges_to_the_state(linear):
    sys, A, B, C = linear
    X, U, Y = _run_linear(A, B, C, 200, 1e-9, 1e-9, seed=2)
    kf = KalmanObserver(sys, C, measurement_std=1e-9, process_std=1e-9)
    est = _filter(kf, U, Y)
    assert np.abs(est[0] - X[0]).max() > 1e-3 and np.abs(est[-50:] - X[-50:]).max() < 1e-7
    plant = CartPole()   # the nonlinear plant, estimated by the UKF on its own step
    ukf = UnscentedObserver(plant.step, C_XTHETA, measurement_std=1e-6, process_std=1e-6,
                            angles=plant.angle_indices)
    x, errors = np.array([0.1, -0.2, 0.05, 0.1]), []
    for k in range(30):
        errors.append(np.abs(ukf.update(C_XTHETA @ x) - x).max())
        u = np.array([3.0 * np.sin(0.4 * k)])
        ukf.predict(u)
        x = plant.step(x, u)
    assert errors[0] > 0.05 and max(errors[-10:]) < 1e-4


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def test_angles_are_averaged_and_differenced_on_the_circle():
    """A rotor spinning through +-pi, its step and its sensor both wrapping the angle to [-pi, pi)."""
    dt, omega = 0.1, 2.0
    step = lambda x, u: np.array([_wrap(x[0] + dt * x[1]), x[1]])  # noqa: E731
    rng = np.random.default_rng(3)
    x = np.array([3.0, omega])
    on_circle = UnscentedObserver(step, [[1.0, 0.0]], measurement_std=0.1, process_std=0.03, x0_std=0.1,
                                  angles=[0])
    naive = UnscentedObserver(step, [[1.0, 0.0]], measurement_std=0.1, process_std=0.03, x0_std=0.1)
    for obs in (on_circle, naive):
        obs.reset([3.0, omega])
    errors = {"circle": [], "naive": []}
    for _ in range(100):   # about five turns
        y = _wrap(x[0] + 0.1 * rng.standard_normal(1))
        for name, obs in (("circle", on_circle), ("naive", naive)):
            errors[name].append(np.abs(_wrap(obs.update(y)[0] - x[0])))
            obs.predict(np.zeros(1))
        x = step(x, None)
    assert max(errors["circle"]) < 0.2 and abs(on_circle.x[1] - omega) < 0.1
    assert max(errors["naive"]) > 1.0   # without the circle the mean of points straddling pi is near 0
    sigmas = np.array([[np.pi - 0.01, 0.0], [-np.pi + 0.01, 0.0], [np.pi - 0.03, 0.0]])
    mean = on_circle._mean_x(sigmas, np.array([0.5, 0.25, 0.25]))
    np.testing.assert_allclose(mean[0], np.pi - 0.01, atol=1e-12)   # offsets 0, +0.02, -0.02 from the centre
    np.testing.assert_allclose(on_circle._residual_x(np.array([-np.pi + 0.01, 1.0]), np.array([np.pi - 0.01, 0.0])),
                               [0.02, 1.0], atol=1e-12)


@pytest.fixture(scope="module")
def cartpole_lq():
    plant = CartPole()
    ref = LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n))
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), 2, Q=np.outer(c, c), R=5e-3, reference=ref, horizon=20,
                           u_max=plant.u_max)
    return plant, ref, lq


def test_every_controller_resets_and_output_feedback_resets_its_controller(cartpole_lq):
    plant, ref, lq = cartpole_lq
    rng = np.random.default_rng(5)
    xs, previews = 0.05 * rng.standard_normal((10, 4)), 0.3 * rng.standard_normal((10, 2, 1))
    learned = LearnedTracker(SaturatedLinearPolicy.from_lq(lq), n=4, p=1, Hr=2, dt=plant.dt)
    for static in (lq, learned, ZeroController(Hr=2)):   # a no-op: the same law before and after
        first = [static(x, p) for x, p in zip(xs, previews)]
        assert static.reset() is None
        np.testing.assert_array_equal([static(x, p) for x, p in zip(xs, previews)], first)
    governor = ReferenceGovernor.for_tracker(lq, {2: 0.01})            # tight: the governor holds the preview back
    ctrl = OutputFeedback(governor, KalmanObserver(plant.linearize(), C_XTHETA, measurement_std=0.01))
    ys = xs[:, [0, 2]]
    first = [ctrl(y, p) for y, p in zip(ys, previews)]
    assert min(governor.kappas) < 1
    ctrl.reset()
    assert governor.kappas == []                                      # the governor starts from rest again
    np.testing.assert_array_equal([ctrl(y, p) for y, p in zip(ys, previews)], first)


def test_output_feedback_reset_really_resets(cartpole_lq):
    plant, ref, lq = cartpole_lq
    ctrl = OutputFeedback(lq, KalmanObserver(plant.linearize(), C_XTHETA, measurement_std=0.01))
    assert (ctrl.Hr, ctrl.dt) == (lq.Hr, lq.dt)
    rng = np.random.default_rng(4)
    ys, previews = 0.05 * rng.standard_normal((10, 2)), 0.1 * rng.standard_normal((10, 2, 1))
    first = [ctrl(y, p) for y, p in zip(ys, previews)]
    assert np.abs(ctrl.estimate).max() > 0
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.estimate, np.zeros(4))
    np.testing.assert_array_equal(ctrl.observer.P, 0.1**2 * np.eye(4))   # the learner's initial belief
    np.testing.assert_array_equal([ctrl(y, p) for y, p in zip(ys, previews)], first)
    ctrl.reset([0.1, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(ctrl.estimate, [0.1, 0.0, 0.0, 0.0])
    # the input is clipped before the prediction: the observer is told what the plant got
    saturating = OutputFeedback(lq, KalmanObserver(plant.linearize(), C_XTHETA, measurement_std=0.01),
                                u_max=0.5)
    u = saturating(np.array([0.0, 0.3]), np.zeros((2, 1)))
    assert abs(u[0]) == 0.5
    expected = KalmanObserver(plant.linearize(), C_XTHETA, measurement_std=0.01)
    expected.update([0.0, 0.3])
    expected.predict(u)
    np.testing.assert_allclose(saturating.estimate, expected.x)


@pytest.fixture(scope="module")
def learned_pair():
    """A learned tracker on a small fixed GP model, with a UKF on the model's mean step (no fitting)."""
    rng = np.random.default_rng(5)
    X, Y = rng.standard_normal((20, 4)), 0.05 * rng.standard_normal((20, 4))
    model = DynamicsModel(GPModel(X, Y, np.ones((4, 4)), np.full(4, 0.3), np.full(4, 0.01)), 4, 1,
                          state_inputs=(1, 2, 3))
    policy = LinearPolicy.random(6, 1, [10.0], rng)
    learned = LearnedTracker(policy, n=4, p=1, Hr=2, dt=0.15)
    return model, learned


def test_mean_step_is_the_gp_mean_next_state(learned_pair):
    model, _ = learned_pair
    x, u = np.array([0.3, 0.1, -0.2, 0.4]), np.array([1.5])
    np.testing.assert_array_equal(model.mean_step(x, u), model.predict(x, u)[0])
    with pytest.raises(ValueError, match=r"u must have shape \[1\]"):
        model.mean_step(x, [1.0, 2.0])


def _same_outputs(a, b, n_y, Hr):
    rng = np.random.default_rng(6)
    a.reset()
    b.reset()
    for _ in range(8):
        y, preview = 0.05 * rng.standard_normal(n_y), 0.1 * rng.standard_normal((Hr, 1))
        np.testing.assert_array_equal(b(y, preview), a(y, preview))
    np.testing.assert_array_equal(b.estimate, a.estimate)


def test_output_feedback_saves_and_loads(cartpole_lq, learned_pair, tmp_path):
    plant, _, lq = cartpole_lq
    model, learned = learned_pair
    kf_pair = OutputFeedback(lq, KalmanObserver(plant.linearize(), C_XTHETA, measurement_std=0.01,
                                                process_std=[0.01, 0.02, 0.01, 0.05], x0_std=0.2))
    learned_ukf = OutputFeedback(learned, UnscentedObserver(model.mean_step, C_XTHETA, measurement_std=0.01,
                                                            angles=plant.angle_indices))
    for name, pair in (("kf", kf_pair), ("learned", learned_ukf)):
        written = pair.save(tmp_path / name)
        assert written == tmp_path / f"{name}.npz"
        for back in (OutputFeedback.load(tmp_path / name), gptrack_ctrl.load(written)):
            assert type(back.controller) is type(pair.controller) and back.u_max.tolist() == pair.u_max.tolist()
            _same_outputs(pair, back, 2, pair.Hr)
    # a plant's step is code: it is given back on load
    plant_ukf = OutputFeedback(lq, UnscentedObserver(plant.step, C_XTHETA, measurement_std=0.01,
                                                     angles=plant.angle_indices))
    path = plant_ukf.save(tmp_path / "plant_ukf")
    with pytest.raises(ValueError, match=r"plant_ukf\.npz: the observer's transition .* pass it back"):
        gptrack_ctrl.load(path)
    _same_outputs(plant_ukf, OutputFeedback.load(path, step=plant.step), 2, lq.Hr)
    _same_outputs(plant_ukf, gptrack_ctrl.load(path, step=plant.step), 2, lq.Hr)  # as the error message says
    with pytest.raises(TypeError, match="KalmanObserver, whose load takes no"):
        gptrack_ctrl.load(kf_pair.observer.save(tmp_path / "kf_observer"), step=plant.step)
    back = KalmanObserver.load(kf_pair.observer.save(tmp_path / "observer"))
    np.testing.assert_array_equal(back.process_std, [0.01, 0.02, 0.01, 0.05])
    assert back.x0_std == 0.2 and back.dt == plant.dt


def test_simulate_hands_the_controller_the_measurement(cartpole_lq):
    plant, ref, lq = cartpole_lq

    class Recorder:
        Hr = 1

        def __init__(self):
            self.seen, self.resets = [], 0

        def reset(self):
            self.resets += 1

        def __call__(self, y, preview):
            self.seen.append(np.array(y))
            return np.zeros(1)

    r = ref.sample(20, np.random.default_rng(7))
    x0 = np.array([0.1, 0.0, 0.05, 0.0])
    rec = Recorder()
    traj = simulate(plant, rec, r, x0, measurement=C_XTHETA)
    np.testing.assert_array_equal(np.array(rec.seen), traj.x[:-1] @ C_XTHETA.T)   # noise-free: y = C_y x
    assert rec.resets == 1
    rec = Recorder()
    traj = simulate(plant, rec, ref.sample(400, np.random.default_rng(7)), x0, np.random.default_rng(8),
                    measurement=C_XTHETA, measurement_std=0.05)
    noise = np.array(rec.seen) - traj.x[:-1] @ C_XTHETA.T
    assert noise.shape == (400, 2) and abs(noise.std() - 0.05) < 0.005
    # the same controller evaluated twice gives the same table: each rollout starts from a reset observer
    ctrl = OutputFeedback(lq, KalmanObserver(plant.linearize(), C_XTHETA, measurement_std=0.01))
    tables = [evaluate({"of": ctrl}, plant, ref, 2, 30, np.random.default_rng(9), measurement=C_XTHETA)
              for _ in range(2)]
    np.testing.assert_array_equal(tables[0].costs, tables[1].costs)
    assert tables[0].costs[0].mean() < 0.5 and not tables[0].fell.any()


def test_bad_measurement_matrices_and_noise_are_rejected(cartpole_lq):
    plant, ref, lq = cartpole_lq
    sys = plant.linearize()
    for C_y, match in (([[1.0, 0.0, 0.0]], r"C_y must have shape \[\*, 4\]"),
                       ([[1.0, 0, 0, 0], [0, 0, 0, 0]], "no zero row"),
                       (np.zeros((0, 4)), "n_y >= 1"),
                       (np.ones((2, 4, 1)), r"C_y must have shape \[\*, 4\]")):
        with pytest.raises(ValueError, match=match):
            KalmanObserver(sys, C_y, measurement_std=0.01)
    for std in (0.0, -0.01, np.nan, [0.01, 0.0]):
        with pytest.raises(ValueError, match="measurement_std"):
            KalmanObserver(sys, C_XTHETA, measurement_std=std)
        with pytest.raises(ValueError, match="measurement_std"):
            UnscentedObserver(plant.step, C_XTHETA, measurement_std=std)
    with pytest.raises(ValueError, match=r"process_std must have shape \[4\]"):
        KalmanObserver(sys, C_XTHETA, measurement_std=0.01, process_std=[0.01, 0.01])
    with pytest.raises(ValueError, match="process_std"):
        UnscentedObserver(plant.step, C_XTHETA, measurement_std=0.01, process_std=0.0)
    with pytest.raises(ValueError, match="x0_std"):
        KalmanObserver(sys, C_XTHETA, measurement_std=0.01, x0_std=0.0)
    with pytest.raises(ValueError, match="angles"):
        UnscentedObserver(plant.step, C_XTHETA, measurement_std=0.01, angles=[4])
    with pytest.raises(ValueError, match=r"step\(x, u\) must return the next state \[4\].*got shape \[2\]"):
        UnscentedObserver(lambda x, u: x[:2], C_XTHETA, measurement_std=0.01).predict([0.0])
    with pytest.raises(TypeError, match="discrete-time"):
        KalmanObserver(control.ss(sys.A, sys.B, sys.C, sys.D), C_XTHETA, measurement_std=0.01)
    obs = KalmanObserver(sys, C_XTHETA, measurement_std=0.01)
    with pytest.raises(ValueError, match=r"y must have shape \[2\]"):
        obs.update(np.zeros(4))
    with pytest.raises(ValueError, match="the controller acts on n = 4 states, the observer estimates n = 3"):
        OutputFeedback(lq, UnscentedObserver(plant.step, np.eye(3), measurement_std=0.01))
    with pytest.raises(ValueError, match="run it with measurement=C_y"):
        evaluate([OutputFeedback(lq, obs)], plant, ref, 1, 5, 0)
    with pytest.raises(ValueError, match=r"measurement must have shape \[\*, 4\]"):
        simulate(plant, lq, ref.sample(5, np.random.default_rng(0)), np.zeros(4), measurement=np.eye(3))
