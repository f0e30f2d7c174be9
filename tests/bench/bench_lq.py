"""pytest-benchmark timings of the LQ tracker design and control law (excluded from the default run).

Run with ``PYTHONPATH=. python -m pytest tests/bench/bench_lq.py --benchmark-only``.
"""

from __future__ import annotations

import numpy as np
import pytest

from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.plants import CartPole
from gptrack_ctrl.reference import LinearReference, cart_position_map


@pytest.fixture(scope="module")
def setup():
    plant = CartPole()
    c = plant.tracking_output
    ref = LinearReference.first_order(0.98, 0.6, cart_position_map(plant.n))
    return plant.linearize(), np.outer(c, c), ref


@pytest.mark.parametrize("horizon", [None, 20])
def test_bench_design_hr7(benchmark, setup, horizon):
    sys, Q, ref = setup
    ctrl = benchmark(design_lq_tracker, sys, 7, Q=Q, R=1e-2, reference=ref, horizon=horizon, u_max=10.0)
    assert ctrl.is_stable


def test_bench_call(benchmark, setup):
    sys, Q, ref = setup
    ctrl = design_lq_tracker(sys, 7, Q=Q, R=1e-2, reference=ref, horizon=20, u_max=10.0)
    x, preview = np.zeros(4), np.zeros((7, 1))
    u = benchmark(ctrl, x, preview)
    assert u.shape == (1,)
