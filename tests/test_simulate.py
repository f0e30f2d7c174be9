"""Closed-loop simulation and evaluation."""

import control
import numpy as np
import pytest

from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.plants import CartPole, DoubleCartPole
from gptrack_ctrl.reference import LinearReference, cart_position_map
from gptrack_ctrl.simulate import TipCost, ZeroController, evaluate, simulate, tracking_error


class PreviewEcho:
    """Applies a fixed function of the state and preview, to check what the controller is shown."""

    def __init__(self, Hr):
        self.Hr = Hr
        self.seen = []

    def __call__(self, x, preview):
        self.seen.append(np.array(preview))
        return np.array([100.0 * preview[-1, 0]])  # large: exercises clipping


@pytest.fixture
def setup():
    plant = CartPole()
    ref = LinearReference.first_order(0.98, 0.6, cart_position_map(4))
    return plant, ref


def test_zero_controller_equals_repeated_step(setup):
    plant, ref = setup
    r = ref.sample(30, np.random.default_rng(0))
    x0 = np.array([0.0, 0.1, 0.02, 0.0])
    traj = simulate(plant, ZeroController(), r, x0)
    x = x0
    for k in range(30):
        np.testing.assert_array_equal(traj.x[k], x)
        x = plant.step(x, [0.0])
    np.testing.assert_array_equal(traj.x[30], x)
    assert traj.T == 30 and traj.u.shape == (30, 1) and np.all(traj.u == 0)


def test_zero_controller_with_noise_equals_noisy_steps(setup):
    plant, ref = setup
    r = ref.sample(10, np.random.default_rng(0))
    traj = simulate(plant, ZeroController(), r, np.zeros(4), np.random.default_rng(7))
    rng = np.random.default_rng(7)
    x = np.zeros(4)
    for _ in range(10):
        rng.standard_normal(4)  # the measurement the controller saw
        x = plant.step(x, [0.0], rng)
    np.testing.assert_allclose(traj.x[-1], x)


def test_preview_window_clipping_and_cost(setup):
    plant, ref = setup
    Hr = 3
    r = ref.sample(20 + Hr - 1, np.random.default_rng(1))
    ctrl = PreviewEcho(Hr)
    traj = simulate(plant, ctrl, r, np.zeros(4))
    assert traj.T == 20 and traj.r.shape == (20, 1)
    for k, seen in enumerate(ctrl.seen):
        np.testing.assert_array_equal(seen, r[k:k + Hr])
    assert np.all(np.abs(traj.u) <= plant.u_max) and np.any(np.abs(traj.u) == plant.u_max)
    tip = plant.tip(traj.x[:-1])
    d2 = (tip[:, 0] - traj.r[:, 0]) ** 2 + (tip[:, 1] - plant.l) ** 2
    np.testing.assert_allclose(traj.cost, 1 - np.exp(-0.5 * d2 / 0.25**2), atol=1e-12)
    assert traj.average_cost == pytest.approx(traj.cost.mean())
    err = tracking_error(traj, plant)  # the linearised tip x-error
    np.testing.assert_allclose(err, traj.x[:-1, 0] + plant.l * traj.x[:-1, 2] - traj.r[:, 0], atol=1e-12)


def test_tip_cost_penalises_fallen_pole_unlike_the_linearised_cost(setup):
    plant, _ = setup
    cost = TipCost(plant, cart_position_map(4))
    fallen = np.array([0.0, 0.0, np.pi / 2, 0.0, plant.l * np.pi / 2])  # linearised tip error is zero
    assert cost(fallen) > 0.95  # tip 0.69 m from the reference point
    assert cost(np.array([0.3, 0.0, 0.0, 0.0, 0.3])) == 0.0
    assert cost(np.array([0.25, 0.0, 0.0, 0.0, 0.0])) == pytest.approx(1 - np.exp(-0.5))


def test_evaluate_same_conditions_for_every_controller(setup):
    plant, ref = setup
    table = evaluate({"a": ZeroController(), "b": ZeroController(Hr=4)}, plant, ref, 3, 15,
                     np.random.default_rng(2), keep_trajectories=True)
    np.testing.assert_allclose(table.costs[0], table.costs[1])  # same references, x0 and noise
    assert table.costs.shape == (2, 3) and table.T == 15
    np.testing.assert_array_equal(table.trajectories["a"][0].x, table.trajectories["b"][0].x)
    md = table.to_markdown()
    assert md.splitlines()[0].startswith("| controller") and "| a |" in md
    again = evaluate({"a": ZeroController()}, plant, ref, 3, 15, np.random.default_rng(2))
    np.testing.assert_array_equal(again.costs[0], table.costs[0])
    seeded = evaluate({"a": ZeroController()}, plant, ref, 3, 15, 2)  # an int seeds default_rng
    np.testing.assert_array_equal(seeded.costs[0], table.costs[0])
    with pytest.raises(TypeError, match="Generator or an int seed, got None"):
        evaluate({"a": ZeroController()}, plant, ref, 3, 15, None)


def test_int_seeds_give_the_generator_streams(setup):
    plant, ref = setup
    np.testing.assert_array_equal(ref.sample(12, 4), ref.sample(12, np.random.default_rng(4)))
    r, x0 = ref.sample(20, 1), np.array([0.0, 0.0, 0.05, 0.0])
    a = simulate(plant, ZeroController(), r, x0, 7)
    b = simulate(plant, ZeroController(), r, x0, np.random.default_rng(7))
    np.testing.assert_array_equal(a.x, b.x)
    with pytest.raises(ValueError, match="non-negative"):
        ref.sample(12, -1)


def test_evaluate_counts_dropped_poles(setup):
    plant, ref = setup
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), 1, Q=np.outer(c, c), R=1e-2, reference=ref, horizon=20,
                           u_max=plant.u_max)
    table = evaluate({"zero": ZeroController(), "LQ": lq}, plant, ref, 3, 40, np.random.default_rng(4),
                     keep_trajectories=True)
    for name in ("zero", "LQ"):  # fell = some link angle left |theta| <= pi/2
        expected = [np.abs(t.x[:, 2]).max() > np.pi / 2 for t in table.trajectories[name]]
        np.testing.assert_array_equal(table.fell[table.names.index(name)], expected)
    np.testing.assert_array_equal(table.falls, [3, 0])
    assert "| zero | " in table.to_markdown() and "| 3/3 |" in table.to_markdown()
    assert plant.fell([[0, 0, 1.6, 0]]) and not plant.fell([[0, 0, -1.5, 0]])
    np.testing.assert_array_equal(DoubleCartPole().angle_indices, [2, 4])


def test_evaluate_repeats_each_reference_with_the_evaluations_noise_first(setup):
    plant, ref = setup
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), 1, Q=np.outer(c, c), R=1e-2, reference=ref, horizon=20,
                           u_max=plant.u_max)
    ctrls = {"zero": ZeroController(), "LQ": lq}
    once = evaluate(ctrls, plant, ref, 3, 40, np.random.default_rng(4), keep_trajectories=True)
    table = evaluate(ctrls, plant, ref, 3, 40, np.random.default_rng(4), repeats=4, keep_trajectories=True)
    assert table.costs.shape == table.fell.shape == (2, 12) and table.repeats == 4
    runs = table.costs.reshape(2, 3, 4)
    np.testing.assert_array_equal(runs[:, :, 0], once.costs)              # the single evaluation, reproduced
    assert np.all(np.ptp(runs[1], axis=1) > 0)                            # the other repeats see other noise
    for i in range(3):                                                    # ... on the same reference and start
        for k in range(4):
            kept = table.trajectories["LQ"][4 * i + k]
            np.testing.assert_array_equal(kept.r, once.trajectories["LQ"][i].r)
            np.testing.assert_array_equal(kept.x[0], once.trajectories["LQ"][i].x[0])
    np.testing.assert_array_equal(table.fall_rates, table.fell.reshape(2, 3, 4).mean(axis=2))
    np.testing.assert_array_equal(table.fall_rates[0], 1.0)               # the zero input always drops the pole
    np.testing.assert_array_equal(table.falls, [12, 0])
    per_reference = runs.mean(axis=2)                                     # std. error over the references
    np.testing.assert_allclose(table.stderr, per_reference.std(axis=1, ddof=1) / np.sqrt(3))
    np.testing.assert_array_equal(once.fall_rates, once.fell.astype(float))
    first = table.first_runs()                                            # the single evaluation, as a table
    assert first.repeats == 1 and first.names == once.names
    np.testing.assert_array_equal(first.costs, once.costs)
    np.testing.assert_array_equal(first.fell, once.fell)
    np.testing.assert_array_equal(first.stderr, once.stderr)
    for name in ctrls:
        assert len(first.trajectories[name]) == 3
        for kept, single in zip(first.trajectories[name], once.trajectories[name]):
            np.testing.assert_array_equal(kept.x, single.x)
    with pytest.raises(ValueError, match="repeats"):
        evaluate(ctrls, plant, ref, 3, 40, np.random.default_rng(4), repeats=0)


def test_bad_inputs_raise(setup):
    plant, ref = setup
    with pytest.raises(ValueError, match="at least Hr = 3"):
        simulate(plant, ZeroController(Hr=3), np.zeros((2, 1)), np.zeros(4))
    with pytest.raises(ValueError, match=r"x0 must have shape \[4\]"):
        simulate(plant, ZeroController(), np.zeros((5, 1)), np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        simulate(plant, ZeroController(), np.full((5, 1), np.nan), np.zeros(4))
    with pytest.raises(ValueError, match="at least one"):
        evaluate({}, plant, ref, 2, 5, np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        evaluate([ZeroController()], plant, ref, 2, 5, rng="3")
    with pytest.raises(ValueError, match="x0_std"):
        evaluate([ZeroController()], plant, ref, 2, 5, rng=3, x0_std=-1.0)


def test_evaluate_names_repeated_reprs_apart(setup):
    plant, ref = setup
    table = evaluate([ZeroController(), ZeroController(), ZeroController(Hr=2)], plant, ref, 2, 20,
                     np.random.default_rng(0))
    assert table.names == ["ZeroController(m=1, Hr=1)", "ZeroController(m=1, Hr=1) #2", "ZeroController(m=1, Hr=2)"]
    np.testing.assert_array_equal(table.costs[0], table.costs[1])


def test_evaluate_keeps_every_controller_of_one_repr(setup):
    plant, ref = setup
    gains = [0.0, 5.0]  # two different laws that print alike

    class Pusher:
        def __init__(self, gain):
            self.gain, self.Hr = gain, 1

        def __call__(self, x, preview):
            return np.array([self.gain * (preview[0, 0] - x[0])])

        def __repr__(self):
            return "Pusher"

    ctrls = [Pusher(g) for g in gains]
    table = evaluate(ctrls, plant, ref, 2, 20, np.random.default_rng(0))
    assert table.names == ["Pusher", "Pusher #2"]
    alone = [evaluate([c], plant, ref, 2, 20, np.random.default_rng(0)).costs[0] for c in ctrls]
    np.testing.assert_array_equal(table.costs, alone)
    assert not np.array_equal(table.costs[0], table.costs[1])


def test_evaluate_takes_a_plain_function_with_one_preview_sample(setup):
    plant, ref = setup
    seen = []

    def hold(x, preview):
        seen.append(np.shape(preview))
        return np.zeros(1)

    table = evaluate([hold, ZeroController()], plant, ref, 2, 15, np.random.default_rng(3))
    assert table.names[0] == "hold" and set(seen) == {(1, 1)}
    np.testing.assert_array_equal(table.costs[0], table.costs[1])  # u = 0 both ways


def test_controller_of_another_sample_period_is_refused(setup):
    plant, ref = setup
    c = plant.tracking_output
    fast = design_lq_tracker(CartPole(dt=0.05).linearize(), 1, Q=np.outer(c, c), R=1e-2, reference=ref,
                             horizon=20)
    with pytest.raises(ValueError, match=r"designed for dt = 0.05 s.*dt = 0.15 s"):
        simulate(plant, fast, np.zeros((10, 1)), np.zeros(4))
    with pytest.raises(ValueError, match=r"controllers\['fast'\] was designed for dt = 0.05"):
        evaluate({"zero": ZeroController(), "fast": fast}, plant, ref, 2, 10, np.random.default_rng(0))
    sys = plant.linearize()
    unspecified = design_lq_tracker(control.ss(sys.A, sys.B, sys.C, sys.D, True), 1, Q=np.outer(c, c), R=1e-2,
                                    reference=ref, horizon=20)
    assert simulate(plant, unspecified, np.zeros((10, 1)), np.zeros(4)).T == 10  # dt=True: any period


def test_controller_output_of_the_wrong_size_is_named(setup):
    plant, _ = setup
    with pytest.raises(ValueError, match=r"returned an input of shape \[2\] at step 0.*\[m\] = \[1\]"):
        simulate(plant, lambda x, preview: np.zeros(2), np.zeros((5, 1)), np.zeros(4))
    with pytest.raises(TypeError, match="callable"):
        simulate(plant, 3.0, np.zeros((5, 1)), np.zeros(4))
