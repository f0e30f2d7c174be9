"""Plants: energy conservation, equilibrium, linearisation, step accuracy, bad inputs."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gptrack_ctrl.plants import CartPole, DoubleCartPole

PLANTS = [CartPole, DoubleCartPole]


@pytest.mark.parametrize("cls", PLANTS)
def test_energy_conserved_without_friction_and_input(cls):
    plant = cls(b=0.0)
    x = np.zeros(plant.n)
    x[2::2] = 0.4  # tilted links, released from rest
    e0 = plant.energy(x)
    for _ in range(round(5.0 / plant.dt)):
        x = plant.step(x, [0.0])
    assert abs(x[2]) > 0.1 or abs(x[3]) > 0.1  # it really moved
    assert abs(plant.energy(x) - e0) < 1e-6


@pytest.mark.parametrize("cls", PLANTS)
def test_friction_dissipates(cls):
    plant = cls(b=0.5)
    x = np.zeros(plant.n)
    x[1] = 1.0
    e0 = plant.energy(x)
    assert plant.energy(plant.step(x, [0.0])) < e0


@pytest.mark.parametrize("cls", PLANTS)
def test_upright_is_equilibrium(cls):
    plant = cls()
    x_eq, u_eq = plant.equilibrium()
    np.testing.assert_allclose(plant.step(x_eq, u_eq), x_eq, atol=1e-14)
    np.testing.assert_allclose(plant.xdot(x_eq, u_eq), 0.0, atol=1e-14)


@pytest.mark.parametrize("cls", PLANTS)
def test_step_matches_tight_ode_solution(cls):
    plant = cls()
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u = 0.5 * rng.standard_normal(plant.n), rng.uniform(-10, 10, 1)
        sol = solve_ivp(lambda t, y, u=u: plant.xdot(y, u), (0, plant.dt), x, method="DOP853",
                        rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(plant.step(x, u), sol.y[:, -1], atol=1e-8, rtol=0)


@pytest.mark.parametrize("cls", PLANTS)
def test_linearize_matches_central_differences(cls):
    plant = cls()
    for x_eq in (None, 0.1 * np.arange(1, plant.n + 1)):
        sys = plant.linearize(x_eq, [0.5] if x_eq is not None else None)
        assert sys.dt == plant.dt and sys.nstates == plant.n
        x0 = np.zeros(plant.n) if x_eq is None else x_eq
        u0 = np.zeros(1) if x_eq is None else np.array([0.5])
        h = 1e-6
        A = np.column_stack([(plant.step(x0 + h * e, u0) - plant.step(x0 - h * e, u0)) / (2 * h)
                             for e in np.eye(plant.n)])
        B = ((plant.step(x0, u0 + h) - plant.step(x0, u0 - h)) / (2 * h))[:, None]
        np.testing.assert_allclose(sys.A, A, atol=1e-6)
        np.testing.assert_allclose(sys.B, B, atol=1e-6)


def test_cartpole_sign_convention_and_unstable_upright():
    plant = CartPole()
    x = np.array([0.0, 0.0, 0.05, 0.0])
    x1 = plant.step(x, [0.0])
    assert x1[2] > 0.05  # falls further toward +x
    assert plant.step(np.zeros(4), [5.0])[1] > 0  # push right accelerates the cart right
    np.testing.assert_allclose(plant.tip([1.0, 0, np.pi / 2, 0]), [1.6, 0.0], atol=1e-12)
    assert np.max(np.abs(np.linalg.eigvals(plant.linearize().A))) > 1  # upright is unstable


def test_double_cartpole_mass_matrix_matches_docstring():
    p = DoubleCartPole(M=0.7, m1=0.4, m2=0.3, l1=0.5, l2=0.8)
    th1, th2 = 0.3, -0.7
    M = p.mass_matrix([0, 0, th1, 0, th2, 0])
    expected = np.array([
        [0.7 + 0.4 + 0.3, (0.2 + 0.3) * 0.5 * np.cos(th1), 0.15 * 0.8 * np.cos(th2)],
        [0, (0.4 / 3 + 0.3) * 0.25, 0.15 * 0.5 * 0.8 * np.cos(th1 - th2)],
        [0, 0, 0.3 / 3 * 0.64]])
    expected = np.triu(expected) + np.triu(expected, 1).T
    np.testing.assert_allclose(M, expected, atol=1e-12)
    tip = p.tip([0.1, 0, th1, 0, th2, 0])
    np.testing.assert_allclose(tip, [0.1 + 0.5 * np.sin(th1) + 0.8 * np.sin(th2),
                                     0.5 * np.cos(th1) + 0.8 * np.cos(th2)])


def test_tracking_output_is_tip_x_near_upright():
    for plant in (CartPole(), DoubleCartPole()):
        x = 1e-4 * np.arange(1, plant.n + 1)
        assert abs(plant.tracking_output @ x - plant.tip(x)[0]) < 1e-10


def test_step_clips_input_and_noise_only_with_rng():
    plant = CartPole()
    np.testing.assert_array_equal(plant.step(np.zeros(4), [50.0]), plant.step(np.zeros(4), [10.0]))
    a = plant.step(np.zeros(4), [0.0], np.random.default_rng(0))
    b = plant.step(np.zeros(4), [0.0], np.random.default_rng(0))
    np.testing.assert_array_equal(a, b)
    assert np.linalg.norm(a) > 0 and np.all(np.abs(a) < 0.1)


@pytest.mark.parametrize("kwargs", [{"M": -1.0}, {"l": 0.0}, {"dt": 0.0}, {"u_max": -1.0},
                                    {"b": -0.1}, {"noise_std": float("nan")}])
def test_bad_constants_raise(kwargs):
    with pytest.raises(ValueError):
        CartPole(**kwargs)


def test_bad_step_arguments_raise():
    plant = CartPole()
    with pytest.raises(ValueError, match=r"x must have shape \[4\]"):
        plant.step(np.zeros(3), [0.0])
    with pytest.raises(ValueError, match="NaN"):
        plant.step([0, 0, np.nan, 0], [0.0])
    with pytest.raises(TypeError, match="Generator"):
        plant.step(np.zeros(4), [0.0], rng=0)
