"""The self-tuning regulator: learning on the true cart-pole, reproducibility, persistence, history."""

import numpy as np
import pytest

from gptrack_ctrl.lq import LQTracker
from gptrack_ctrl.plants import CartPole
from gptrack_ctrl.reference import LinearReference, cart_position_map
from gptrack_ctrl.regulator import LearnedTracker, SelfTuningRegulator, load
from gptrack_ctrl.simulate import ZeroController, evaluate


@pytest.fixture(scope="module")
def problem():
    plant = CartPole()
    return plant, LinearReference.first_order(0.98, plant.l, cart_position_map(plant.n))


@pytest.fixture(scope="module")
def fitted(problem):
    plant, ref = problem
    return SelfTuningRegulator(plant, ref, 1, progress=False).fit(iterations=8, rng=np.random.default_rng(0))


def test_learned_tracker_keeps_the_pole_up_and_beats_doing_nothing(problem, fitted):
    plant, ref = problem
    table = evaluate({"learned": fitted.controller, "zero": ZeroController()}, plant, ref, 5, 100,
                     np.random.default_rng(10), keep_trajectories=True)
    for traj in table.trajectories["learned"]:
        assert np.max(np.abs(traj.x[:, 2])) < 0.5  # upright throughout
    assert table["learned"] < 0.6 * table["zero"]


def test_history_is_consistent(fitted):
    h = fitted.history
    assert [r.iteration for r in h] == list(range(9))
    assert h[0].n_data == 0 and h[1].n_data == fitted.initial_steps
    for prev, cur in zip(h[1:], h[2:]):
        assert cur.n_data == prev.n_data + fitted.rollout_steps
    assert sum(t.T for t in fitted.rollouts) == fitted.initial_steps + 8 * fitted.rollout_steps
    assert fitted.initial_steps * CartPole().dt == pytest.approx(6.0) and fitted.H == 20
    assert all(np.isfinite(r.predicted_cost) and 0 <= r.predicted_cost <= 1 for r in h[1:])
    assert all(r.gp_seconds > 0 and r.policy_seconds > 0 for r in h[1:])
    assert fitted.model.gp.N == h[-1].n_data
    assert "| iteration |" in fitted.history_table()


def test_save_load_gives_identical_actions(fitted, tmp_path):
    ctrl = fitted.controller
    path = ctrl.save(tmp_path / "learned")
    again = load(path)
    assert isinstance(again, LearnedTracker) and again.Hr == ctrl.Hr
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, preview = 0.2 * rng.standard_normal(4), rng.standard_normal((1, 1))
        np.testing.assert_array_equal(again(x, preview), ctrl(x, preview))
    with pytest.raises(ValueError, match="LearnedTracker"):
        LQTracker.load(path)


def test_same_seed_same_controller(problem):
    plant, ref = problem
    kwargs = dict(progress=False, initial_seconds=3.0, rollout_seconds=1.5, opt_maxiter=15, horizon=1.5)
    a = SelfTuningRegulator(plant, ref, 2, **kwargs).fit(iterations=1, rng=np.random.default_rng(5))
    b = SelfTuningRegulator(plant, ref, 2, **kwargs).fit(iterations=1, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.controller.policy.params, b.controller.policy.params)
    np.testing.assert_array_equal(a.rollouts[-1].x, b.rollouts[-1].x)
    assert [t.T for t in a.rollouts] == [a.initial_steps, a.rollout_steps] == [20, 10]  # Hr = 2 does not add steps
    c = SelfTuningRegulator(plant, ref, 2, **kwargs).fit(iterations=1, rng=np.random.default_rng(6))
    assert not np.array_equal(a.controller.policy.params, c.controller.policy.params)


def test_bad_inputs_raise(problem):
    plant, ref = problem
    with pytest.raises(ValueError, match="Hr must be >= 1"):
        SelfTuningRegulator(plant, ref, 0)
    with pytest.raises(ValueError, match="policy must be"):
        SelfTuningRegulator(plant, ref, 1, policy="cubic")
    with pytest.raises(ValueError, match="horizon must be positive"):
        SelfTuningRegulator(plant, ref, 1, horizon=-1.0)
    with pytest.raises(ValueError, match="maps to 6 states"):
        SelfTuningRegulator(plant, LinearReference.first_order(0.9, 0.5, cart_position_map(6)), 1)
    with pytest.raises(TypeError, match="Generator"):
        SelfTuningRegulator(plant, ref, 1).fit(rng=0)
    with pytest.raises(RuntimeError, match="fit"):
        _ = SelfTuningRegulator(plant, ref, 1).controller
