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


def cartpole_gp(N, seed=0):
    """GP on N one-step samples of the cart-pole under random inputs (fixed, sensible hyperparameters)."""
    plant = CartPole()
    rng = np.random.default_rng(seed)
    X, Y = [], []
    x = np.zeros(4)
    for k in range(N):
        if k % 20 == 0:
            x = 0.1 * rng.standard_normal(4)
        u = rng.uniform(-10, 10, 1)
        x_next = plant.step(x, u, rng)
        X.append(np.r_[x, u])
        Y.append(x_next - x)
        x = x_next
    X, Y = np.array(X), np.array(Y)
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
