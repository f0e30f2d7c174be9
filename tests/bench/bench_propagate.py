"""Benchmarks of the learned core: value + exact gradient of the H-step expected cost on the cart-pole.

Run with ``python -m pytest tests/bench/bench_propagate.py --benchmark-only``. The first call of each
configuration (XLA compile) is timed separately and stored in ``benchmark.extra_info["first_call_s"]``.
"""

import time

import numpy as np
import pytest

from gptrack_ctrl.costs import tracking_cost
from gptrack_ctrl.gp import GPModel
from gptrack_ctrl.plants import CartPole
from gptrack_ctrl.policies import LinearPolicy, QuadraticPolicy
from gptrack_ctrl.propagate import long_term_cost
from gptrack_ctrl.reference import LinearReference, cart_position_map


def random_input_pairs(plant, N, episode, x0_std, rng):
    """N one-step pairs ``([x, u], x' - x)`` under uniform random inputs, restarting every ``episode`` steps
    from ``x ~ N(0, x0_std^2 I)``."""
    X, Y = [], []
    x = np.zeros(plant.n)
    for k in range(N):
        if k % episode == 0:
            x = x0_std * rng.standard_normal(plant.n)
        u = rng.uniform(-plant.u_max, plant.u_max, 1)
        x_next = plant.step(x, u, rng)
        X.append(np.r_[x, u])
        Y.append(x_next - x)
        x = x_next
    return np.array(X), np.array(Y)


def cartpole_gp(N, seed=0):
    """GP on N one-step samples of the cart-pole under random inputs (fixed, sensible hyperparameters)."""
    plant = CartPole()
    X, Y = random_input_pairs(plant, N, 20, 0.1, np.random.default_rng(seed))
    ell = np.tile(np.maximum(X.std(0), 0.1) * 2, (4, 1))
    return plant, GPModel(X, Y, ell, Y.std(0), 0.05 * Y.std(0))


@pytest.mark.parametrize("kind", ["linear", "quadratic"])
@pytest.mark.parametrize("Hr", [1, 7])
@pytest.mark.parametrize("H", [20, 60])
@pytest.mark.parametrize("N", [100, 200, 300])
def test_value_and_gradient(benchmark, N, H, Hr, kind):
    plant, gp = cartpole_gp(N)
    ref = LinearReference.first_order(0.98, plant.l, cart_position_map(4))
    C_r = ref.augment(Hr).C_r
    c = plant.tracking_output
    cost = tracking_cost(np.outer(c, c), C_r)
    q = 4 + Hr
    rng = np.random.default_rng(1)
    policy = LinearPolicy.random(q, 1, plant.u_max, rng, 0.1)
    if kind == "quadratic":
        policy = QuadraticPolicy.from_linear(policy)
    mean_r, cov_r = ref.preview_moments(Hr)
    mean0 = np.r_[np.zeros(4), mean_r]
    cov0 = np.zeros((q, q))
    cov0[:4, :4] = 0.01 * np.eye(4)
    cov0[4:, 4:] = cov_r
    t0 = time.perf_counter()
    long_term_cost(policy, gp, ref, cost, mean0, cov0, H, grad=True)
    benchmark.extra_info["first_call_s"] = time.perf_counter() - t0
    value, grad = benchmark(long_term_cost, policy, gp, ref, cost, mean0, cov0, H, grad=True)
    assert np.isfinite(value) and np.all(np.isfinite(grad))


def double_cartpole_model(N, inducing=None, seed=0):
    """DynamicsModel on N one-step samples of the double cart-pole under random inputs from near upright.

    Fixed, sensible hyperparameters (no training), so that the exact and the FITC model (the same
    hyperparameters, ``inducing`` of the data as inducing inputs) differ only by the sparse approximation.
    """
    from gptrack_ctrl.dynamics import DynamicsModel
    from gptrack_ctrl.plants import DoubleCartPole

    plant = DoubleCartPole()
    rng = np.random.default_rng(seed)
    X, Y = random_input_pairs(plant, N, 15, 0.05, rng)
    X = X[:, 1:]                                                   # the GP does not see the cart position
    ell = np.tile(np.maximum(X.std(0), 0.05) * 2, (6, 1))
    Z = None if inducing is None else X[np.sort(rng.choice(N, inducing, replace=False))]
    gp = GPModel(X, Y, ell, Y.std(0), 0.05 * Y.std(0), inducing=Z)
    return plant, DynamicsModel(gp, 6, 1, state_inputs=(1, 2, 3, 4, 5))


@pytest.mark.parametrize("M", [None, 100, 200], ids=["exact", "fitc-100", "fitc-200"])
def test_value_and_gradient_double_cartpole(benchmark, M):
    """N = 600, H = 100, E = 6, quadratic policy, Hr = 1 (the paper's Fig. 8 size): exact against FITC.

    ``extra_info["relative_value_error"]``: |V_sparse - V_exact| / V_exact for the same policy and belief.
    """
    from gptrack_ctrl.costs import TipTrackingCost

    N, H = 600, 100
    plant, model = double_cartpole_model(N, M)
    ref = LinearReference.sinusoid(0.8, plant.dt, plant.l1, cart_position_map(6, 2))
    C_r = ref.augment(1).C_r
    cost = TipTrackingCost.for_plant(plant, C_r)
    q = 8
    rng = np.random.default_rng(1)
    policy = QuadraticPolicy.from_linear(LinearPolicy.random(q, 1, plant.u_max, rng, 0.1))
    mean_r, cov_r = ref.stationary().preview_moments(1)
    mean0 = np.r_[np.zeros(6), mean_r]
    cov0 = np.zeros((q, q))
    cov0[:6, :6] = 0.01 * np.eye(6)
    cov0[6:, 6:] = cov_r
    t0 = time.perf_counter()
    value, _ = long_term_cost(policy, model, ref, cost, mean0, cov0, H, grad=True)
    benchmark.extra_info["first_call_s"] = time.perf_counter() - t0
    if M is not None:
        exact = long_term_cost(policy, double_cartpole_model(N)[1], ref, cost, mean0, cov0, H)
        benchmark.extra_info["relative_value_error"] = abs(value - exact) / exact
    value, grad = benchmark(long_term_cost, policy, model, ref, cost, mean0, cov0, H, grad=True)
    assert np.isfinite(value) and np.all(np.isfinite(grad))
