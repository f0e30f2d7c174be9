"""The self-tuning regulator: learning on the true cart-pole, reproducibility, persistence, history."""

import casadi as ca
import numpy as np
import pytest

from gptrack_ctrl import regulator
from gptrack_ctrl.lq import LQTracker, design_lq_tracker
from gptrack_ctrl.optimize import optimize_from_starts
from gptrack_ctrl.plants import CartPole, DoubleCartPole, Plant
from gptrack_ctrl.policies import NestedQuadraticPolicy, NestedSaturatedPolicy, SaturatedLinearPolicy
from gptrack_ctrl.propagate import long_term_cost
from gptrack_ctrl.reference import LinearReference, cart_position_map
from gptrack_ctrl.regulator import LearnedTracker, SelfTuningRegulator, load
from gptrack_ctrl.simulate import ZeroController, evaluate, simulate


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
    assert len(fitted.rollouts) == fitted.initial_episodes + 8 == 16
    assert fitted.initial_steps * CartPole().dt == pytest.approx(6.0) and fitted.H == 30   # the nested policy's
    assert all(np.isfinite(r.predicted_cost) and 0 <= r.predicted_cost <= 1 for r in h[1:])
    assert all(r.gp_seconds > 0 and r.policy_seconds > 0 for r in h[1:])
    assert fitted.model.gp.N == h[-1].n_data
    assert "| iteration |" in fitted.history_table()
    assert h[0].chosen == "" and all(r.chosen == "search" for r in h[1:])   # choose_by="objective"


def test_save_load_gives_identical_actions(fitted, tmp_path):
    ctrl = fitted.controller
    path = ctrl.save(tmp_path / "learned")
    again = load(path)
    assert isinstance(again, LearnedTracker) and (again.Hr, again.dt) == (ctrl.Hr, ctrl.dt) == (1, 0.15)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, preview = 0.2 * rng.standard_normal(4), rng.standard_normal((1, 1))
        np.testing.assert_array_equal(again(x, preview), ctrl(x, preview))
    with pytest.raises(ValueError, match="LearnedTracker"):
        LQTracker.load(path)


def test_same_seed_same_controller(problem):
    plant, ref = problem
    kwargs = dict(progress=False, initial_seconds=3.0, rollout_seconds=1.5, opt_maxiter=15, horizon=1.5)
    a = SelfTuningRegulator(plant, ref, 2, search_workers=2, **kwargs).fit(iterations=1,
                                                                          rng=np.random.default_rng(5))
    # the same again with the two policy searches of each iteration one after the other instead of side by side
    b = SelfTuningRegulator(plant, ref, 2, search_workers=1, **kwargs).fit(iterations=1,
                                                                          rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.controller.policy.params, b.controller.policy.params)
    np.testing.assert_array_equal(a.rollouts[-1].x, b.rollouts[-1].x)
    # 20 random-input steps in 8 short episodes, then one rollout; Hr = 2 does not add steps
    assert [t.T for t in a.rollouts] == [2, 3, 3, 2, 2, 3, 3, 2, 10] and a.initial_steps == 20
    c = SelfTuningRegulator(plant, ref, 2, **kwargs).fit(iterations=1, rng=np.random.default_rng(6))
    assert not np.array_equal(a.controller.policy.params, c.controller.policy.params)


def test_fit_takes_a_generator_an_int_seed_or_none(problem):
    plant, ref = problem

    def fit(rng):  # no iteration: the random-input episodes and the random initial policy, no GP
        return SelfTuningRegulator(plant, ref, 2, progress=False).fit(iterations=0, rng=rng)

    by_int, by_generator = fit(7), fit(np.random.default_rng(7))
    np.testing.assert_array_equal(by_int.controller.policy.params, fit(7).controller.policy.params)
    np.testing.assert_array_equal(by_int.controller.policy.params, by_generator.controller.policy.params)
    np.testing.assert_array_equal(by_int.rollouts[0].x, by_generator.rollouts[0].x)
    assert not np.array_equal(by_int.controller.policy.params, fit(8).controller.policy.params)
    assert not np.array_equal(fit(None).controller.policy.params, fit(None).controller.policy.params)


def test_learned_tracker_knows_its_sample_period(problem, tmp_path):
    plant, ref = problem
    ctrl = SelfTuningRegulator(plant, ref, 1, progress=False).fit(iterations=0, rng=0).controller
    assert ctrl.dt == plant.dt and "dt=0.15" in repr(ctrl)
    ctrl.save(tmp_path / "learned")
    assert LearnedTracker.load(tmp_path / "learned").dt == plant.dt  # the same name, without .npz
    with pytest.raises(ValueError, match="designed for dt = 0.15 s"):
        simulate(CartPole(dt=0.05), ctrl, np.zeros((5, 1)), np.zeros(4))
    with pytest.raises(ValueError, match="dt must be a positive"):
        LearnedTracker(ctrl.policy, n=4, p=1, Hr=1, dt=0.0)


def test_robust_search_and_final_search(problem):
    plant, ref = problem
    kwargs = dict(progress=False, initial_seconds=3.0, rollout_seconds=1.5, opt_maxiter=10, horizon=1.5)
    plain = SelfTuningRegulator(plant, ref, 1, **kwargs).fit(iterations=1, rng=np.random.default_rng(5))
    robust = SelfTuningRegulator(plant, ref, 1, robust_pairs=1, final_search=True,
                                 **kwargs).fit(iterations=1, rng=np.random.default_rng(5))
    assert [r.iteration for r in robust.history] == [0, 1, 2]      # the final search has no rollout
    assert len(robust.rollouts) == len(plain.rollouts) == 9 and np.isnan(robust.history[-1].realised_cost)
    assert robust.history[-1].n_data == sum(t.T for t in robust.rollouts) == robust.model.gp.N
    assert np.isfinite(robust.history[-1].predicted_cost)
    assert not np.array_equal(robust.controller.policy.params, plain.controller.policy.params)
    gain = SelfTuningRegulator(plant, ref, 1, robust_pairs=2, robust_mode="gain", robust_std=0.2, progress=False)
    eps = gain.perturbations(6, np.random.default_rng(0))           # common factors 1 ± 0.1, 1 ± 0.2
    np.testing.assert_allclose(eps, np.array([0.1, 0.2, -0.1, -0.2])[:, None] * np.ones((4, 6)))
    assert robust.perturbations(6, np.random.default_rng(0)).shape == (2, 6) and plain.perturbations(6, None) is None
    with pytest.raises(ValueError, match="robust_pairs"):
        SelfTuningRegulator(plant, ref, 1, robust_pairs=-1)
    with pytest.raises(ValueError, match="robust_std"):
        SelfTuningRegulator(plant, ref, 1, robust_std=0.0)
    with pytest.raises(ValueError, match="robust_mode"):
        SelfTuningRegulator(plant, ref, 1, robust_mode="random")


def test_random_inputs_come_as_short_episodes_from_near_upright(fitted):
    episodes = fitted.rollouts[:fitted.initial_episodes]
    assert [t.T for t in episodes] == [5] * 8 and sum(t.T for t in episodes) * fitted.plant.dt == pytest.approx(6.0)
    for t in episodes:
        assert np.abs(t.x[0]).max() < 0.5                         # each starts near upright, cart at 0
        assert np.abs(t.x[:, 0]).max() < 5.0                       # and stays on a few metres of track
    near_upright = np.mean([np.abs(x[2]) < 0.3 for t in episodes for x in t.x[:-1]])
    assert near_upright > 0.2                                      # one 6 s run gave 2 of 41 states (5 %)


def test_training_law_and_start_belief(problem, fitted):
    plant, ref = problem
    assert fitted.train_start == "stationary" and fitted.state_inputs == (1, 2, 3)
    mean, cov = fitted.initial_belief()  # one start belief per training reference speed
    assert mean.shape == (2, 5) and cov.shape == (2, 5, 5) and len(fitted.train_references) == 2
    np.testing.assert_allclose(cov[:, 4, 4], plant.l**2)  # preview from the stationary law
    mix = SelfTuningRegulator(plant, ref, 2, train_start="mixture", progress=False)
    mean, cov = mix.initial_belief()
    assert mean.shape == (4, 6) and cov.shape == (4, 6, 6)  # rest and stationary, for each of the two speeds
    np.testing.assert_array_equal(cov[0::2, 4, 4], 0.0)
    np.testing.assert_allclose(cov[1::2, 4, 4], plant.l**2)
    rest = SelfTuningRegulator(plant, ref, 1, train_start="rest", state_inputs=None, progress=False)
    np.testing.assert_array_equal(rest.initial_belief()[1][:, 4, 4], 0.0)
    assert rest.state_inputs is None
    # one law per speed, in the order of the speeds: the class's references from rest, the faster ones from the
    # stationary law, and the other way round
    paired = SelfTuningRegulator(plant, ref, 2, train_start=["rest", "stationary"], progress=False)
    assert paired.train_start == ("rest", "stationary") and paired.train_noise == (1.0, 1.5)
    np.testing.assert_allclose([r.B_f for r in paired.train_references], [ref.B_f, 1.5 * ref.B_f])
    mean, cov = paired.initial_belief()
    assert mean.shape == (2, 6) and cov[0, 4, 4] == 0.0 and cov[1, 4, 4] == pytest.approx(plant.l**2)
    swapped = SelfTuningRegulator(plant, ref, 2, train_start=["stationary", "rest"], train_noise=(1.0, 2.0),
                                  progress=False)
    assert swapped.train_start == ("stationary", "rest") and swapped.train_noise == (1.0, 2.0)
    np.testing.assert_allclose([r.B_f for r in swapped.train_references], [ref.B_f, 2.0 * ref.B_f])
    mean, cov = swapped.initial_belief()
    assert cov[0, 4, 4] == pytest.approx(plant.l**2) and cov[1, 4, 4] == 0.0
    with pytest.raises(ValueError, match="one per train_noise factor"):
        SelfTuningRegulator(plant, ref, 1, train_start=["rest", "stationary", "rest"])
    with pytest.raises(ValueError, match="train_start must be"):
        SelfTuningRegulator(plant, ref, 1, train_start="random")
    with pytest.raises(ValueError, match="train_start must be"):
        SelfTuningRegulator(plant, ref, 1, train_start=["rest", "random"])
    with pytest.raises(ValueError, match="initial_episodes"):
        SelfTuningRegulator(plant, ref, 1, initial_episodes=50)
    with pytest.raises(ValueError, match="state_inputs must be"):
        SelfTuningRegulator(plant, ref, 1, state_inputs="all")
    with pytest.raises(ValueError, match="train_spread"):
        SelfTuningRegulator(plant, ref, 1, train_spread=0.0)


def test_training_reference_noise_scale(problem):
    """``train_noise`` scales the filter noise of the training references and of the propagation's preview
    model, and leaves their initial laws and the reference class alone."""
    plant, ref = problem
    default = SelfTuningRegulator(plant, ref, 1, progress=False)
    assert default.policy_kind == "nested-saturated" and default.train_noise == (1.0, 1.5)   # the cart-pole's
    assert default.model_reference is default.train_references[0]
    np.testing.assert_allclose([r.B_f for r in default.train_references], [ref.B_f, 1.5 * ref.B_f])
    nested_quadratic = SelfTuningRegulator(plant, ref, 1, policy="nested-quadratic", progress=False)
    assert nested_quadratic.train_noise == (1.0, 1.5) and nested_quadratic.H == default.H
    np.testing.assert_allclose([r.B_f for r in nested_quadratic.train_references], [ref.B_f, 1.5 * ref.B_f])
    clipped = SelfTuningRegulator(plant, ref, 1, policy="saturated", progress=False)
    assert clipped.train_noise == 1.0 and clipped.H == 20 and default.H == 30   # 3 s (the paper's) and 4.5 s
    assert SelfTuningRegulator(plant, ref, 1, horizon=3.0, progress=False).H == 20
    np.testing.assert_array_equal(clipped.model_reference.B_f, ref.B_f)
    stc = SelfTuningRegulator(plant, ref, 3, train_noise=1.5, progress=False)
    (train,) = stc.train_references
    assert train.B_f[0, 0] == pytest.approx(1.5 * ref.B_f[0, 0]) and train.A_f[0, 0] == ref.A_f[0, 0]
    assert train.cov0[0, 0] == pytest.approx(plant.l**2)      # the start spread is the class's stationary law
    assert stc.model_reference is train and stc.reference is ref
    np.testing.assert_allclose(stc.model_reference.augment(3).B_r, 1.5 * ref.augment(3).B_r)
    steps = np.diff(train.sample(20000, np.random.default_rng(0))[:, 0])
    assert np.std(steps) == pytest.approx(1.5 * ref.B_f[0, 0] * np.sqrt(2 / (1 + ref.A_f[0, 0])), rel=0.03)
    assert stc.initial_belief()[1][4, 4] == pytest.approx(plant.l**2)
    mix = SelfTuningRegulator(plant, ref, 1, train_start="mixture", train_noise=1.5, progress=False)
    assert [r.B_f[0, 0] for r in mix.train_references] == pytest.approx([1.5 * ref.B_f[0, 0]] * 2)
    with pytest.raises(ValueError, match="train_noise"):
        SelfTuningRegulator(plant, ref, 1, train_noise=0.0)
    with pytest.raises(ValueError, match="train_noise"):
        SelfTuningRegulator(plant, ref, 1, train_noise=[1.0, -1.5])
    walk = LinearReference([[1.0]], [[0.1]], cart_position_map(plant.n), cov0=[[0.0]], invariant_cov=None)
    SelfTuningRegulator(plant, walk, 1, train_noise=1.5)          # no stationary law: trains from its own
    # a pole on the unit circle and noise on the other mode: invariant, but not once the noise is scaled
    noisy = LinearReference(np.diag([1.0, 0.5]), [[0.0], [1.0]], cart_position_map(plant.n, 2),
                            invariant_cov=np.diag([0.5, 4 / 3]))
    with pytest.raises(ValueError, match="unique stationary law"):
        SelfTuningRegulator(plant, noisy, 1, train_noise=1.5)


def test_a_mixture_of_training_reference_speeds(problem, monkeypatch):
    """A sequence of ``train_noise`` factors gives one training law per factor, a start belief each, and the
    policy search propagates each belief with its own filter; equal factors give the one filter."""
    import gptrack_ctrl.regulator as regulator

    plant, ref = problem
    stc = SelfTuningRegulator(plant, ref, 2, train_noise=[1.0, 1.5], model_lq_R=(), progress=False)
    assert stc.train_noise == (1.0, 1.5)
    np.testing.assert_allclose([r.B_f[0, 0] for r in stc.train_references], [ref.B_f[0, 0], 1.5 * ref.B_f[0, 0]])
    mean, cov = stc.initial_belief()
    assert mean.shape == (2, 6) and cov.shape == (2, 6, 6)
    np.testing.assert_array_equal(cov[0][:5, :5], cov[1][:5, :5])    # r_0 from the class's stationary law
    assert cov[1][5, 5] > cov[0][5, 5]                               # the next sample's wider, faster move
    mix = SelfTuningRegulator(plant, ref, 1, train_start="mixture", train_noise=[1.0, 1.5], progress=False)
    assert [r.B_f[0, 0] / ref.B_f[0, 0] for r in mix.train_references] == pytest.approx([1.0, 1.0, 1.5, 1.5])
    assert mix.initial_belief()[0].shape == (4, 5)
    seen = []

    def record(policy, model, reference, *args, **kwargs):
        seen.append(reference)
        raise FloatingPointError("stub")

    monkeypatch.setattr("gptrack_ctrl.optimize.optimize_policy", record)
    stc._policy = stc._initial_policy(np.random.default_rng(0))
    with pytest.warns(regulator.PolicyOptimizationWarning):
        stc._improve(*stc.initial_belief(), np.random.default_rng(0))
    assert seen == [stc.train_references]
    same = SelfTuningRegulator(plant, ref, 2, train_noise=[1.25, 1.25], model_lq_R=(), progress=False)
    same._policy = same._initial_policy(np.random.default_rng(0))
    with pytest.warns(regulator.PolicyOptimizationWarning):
        same._improve(*same.initial_belief(), np.random.default_rng(0))
    assert seen[-1] is same.model_reference


def test_policy_search_predicts_with_the_training_filter(problem, monkeypatch):
    """The policy search's belief propagation gets ``model_reference`` (the scaled filter), not the class."""
    import gptrack_ctrl.regulator as regulator

    plant, ref = problem
    seen = []

    def record(policy, model, reference, *args, **kwargs):
        seen.append(reference)
        raise FloatingPointError("stub")

    monkeypatch.setattr("gptrack_ctrl.optimize.optimize_policy", record)  # what each search thread calls
    stc = SelfTuningRegulator(plant, ref, 2, train_noise=1.5, model_lq_R=(), progress=False)
    stc._policy = stc._initial_policy(np.random.default_rng(0))
    with pytest.warns(regulator.PolicyOptimizationWarning):
        assert stc._improve(*stc.initial_belief(), np.random.default_rng(0)) == (None, "")
    assert seen == [stc.model_reference] and stc.model_reference is not ref


def test_search_stopping_rules_by_default_and_given(problem, monkeypatch):
    """The nested cart-pole learners stop a stalled search and give up a model-LQ search still above the current
    policy's cost; the other policies run every search to its end unless told; both reach the searches."""
    plant, ref = problem
    nested = SelfTuningRegulator(plant, ref, 2, progress=False)
    assert (nested.opt_stall, nested.opt_give_up) == ((30, 1e-4), 40)
    for kind in ("saturated", "linear"):
        stc = SelfTuningRegulator(plant, ref, 2, policy=kind, progress=False)
        assert (stc.opt_stall, stc.opt_give_up) == (None, None)
    off = SelfTuningRegulator(plant, ref, 2, opt_stall=None, opt_give_up=None, progress=False)
    assert (off.opt_stall, off.opt_give_up) == (None, None)
    given = SelfTuningRegulator(plant, ref, 2, policy="saturated", opt_stall=(10, 1e-3), opt_give_up=5,
                                model_lq_R=(), progress=False)
    assert (given.opt_stall, given.opt_give_up) == ((10, 1e-3), 5)
    seen = []

    def record(*args, **kwargs):
        seen.append(kwargs)
        return []

    monkeypatch.setattr(regulator, "optimize_from_starts", record)
    given._policy = given._initial_policy(np.random.default_rng(0))
    assert given._improve(*given.initial_belief(), np.random.default_rng(0)) == (None, "")
    assert seen[0]["stall"] == (10, 1e-3) and seen[0]["give_up_after"] == 5
    for bad in (dict(opt_stall="never"), dict(opt_stall=(0, 1e-4)), dict(opt_stall=(10, -1.0)),
                dict(opt_give_up=0), dict(opt_give_up="later")):
        with pytest.raises((ValueError, TypeError), match="opt_"):
            SelfTuningRegulator(plant, ref, 2, **bad)


def test_model_lq_starts_come_from_the_gp_linearisation(problem, fitted):
    plant, ref = problem
    stc = SelfTuningRegulator(plant, ref, 1, policy="linear", model_lq_R=[1e-2], progress=False)
    assert stc.model_lq_policies() == []                          # no model yet
    stc.model = fitted.model
    (policy,) = stc.model_lq_policies()
    c = plant.tracking_output
    expected = design_lq_tracker(fitted.model.linearize(dt=plant.dt), 1, Q=np.outer(c, c), R=1e-2, reference=ref,
                                 horizon=stc.H, u_max=plant.u_max)
    np.testing.assert_allclose(policy.K * plant.u_max, -expected.K)
    with pytest.raises(ValueError, match="model_lq_R"):
        SelfTuningRegulator(plant, ref, 1, model_lq_R=[-1.0])
    np.testing.assert_array_equal(SelfTuningRegulator(plant, ref, 1).model_lq_R, [1e-3, 3e-3, 1e-2])  # cart-pole
    assert SelfTuningRegulator(plant, ref, 1, model_lq_R=()).model_lq_R.size == 0
    stc.model_lq_R = np.array([1e-3, 3e-3, 1e-2])
    assert len(stc.model_lq_policies()) == 3


def test_noisy_state_choice_keeps_the_lowest_noisy_state_cost(problem, fitted, monkeypatch):
    plant, ref = problem
    with pytest.raises(ValueError, match="choose_by"):
        SelfTuningRegulator(plant, ref, 1, choose_by="realised")
    R = (1e-3, 1e-2, 1e-1)
    kwargs = dict(model_lq_R=R, opt_maxiter=3, search_workers=1, progress=False)
    by_objective = SelfTuningRegulator(plant, ref, 1, **kwargs)
    by_noise = SelfTuningRegulator(plant, ref, 1, choose_by="noisy-state", **kwargs)
    for stc in (by_objective, by_noise):
        stc.model, stc._policy = fitted.model, fitted.controller.policy
    mean0, cov0 = by_noise.initial_belief()
    searched, chosen = by_objective._improve(mean0, cov0, np.random.default_rng(0))
    assert chosen == "search"
    searches = []  # every search result of the noisy-state choice, not only the one its objective ranks first

    def recorded(*args, **kwargs):
        results = optimize_from_starts(*args, **kwargs)
        searches.extend(results)
        return results

    monkeypatch.setattr(regulator, "optimize_from_starts", recorded)
    result, chosen = by_noise._improve(mean0, cov0, np.random.default_rng(0))
    assert len(searches) == 2 and min(r.value for r in searches) == searched.value  # the same searches

    def noisy(policy):
        return long_term_cost(policy, fitted.model, by_noise._propagation_reference, by_noise.cost, mean0, cov0,
                              by_noise.H, obs_noise_var=fitted.model.noise_var)

    designs = dict(zip([f"model-LQ R={r:.3g}" for r in R], by_noise.model_lq_policies()))
    pool = [r.policy for r in searches] + list(designs.values())
    assert noisy(result.policy) == pytest.approx(min(noisy(p) for p in pool), rel=1e-12)
    if chosen == "search":
        found = [r.value for r in searches if np.array_equal(r.policy.params, result.policy.params)]
        assert found and result.value == found[0]
    else:                                                          # a design, with its own search-objective value
        np.testing.assert_array_equal(result.policy.params, designs[chosen].params)
        assert result.value == pytest.approx(long_term_cost(designs[chosen], fitted.model,
                                                            by_noise._propagation_reference, by_noise.cost, mean0,
                                                            cov0, by_noise.H), rel=1e-12)


def test_without_the_search_the_policy_is_the_best_model_lq_design(problem, fitted):
    plant, ref = problem
    for bad in (dict(model_lq_R=()), dict(policy="linear", model_lq_R=[1e-2])):
        with pytest.raises(ValueError, match="policy_search=False"):
            SelfTuningRegulator(plant, ref, 1, policy_search=False, **bad)
    R = (1e-3, 1e-2, 1e-1)
    stc = SelfTuningRegulator(plant, ref, 1, policy="saturated", model_lq_R=R, choose_by="noisy-state",
                              policy_search=False, progress=False)
    stc.model = fitted.model
    mean0, cov0 = stc.initial_belief()
    result, chosen = stc._improve(mean0, cov0, np.random.default_rng(0))
    designs = stc.model_lq_policies()

    def cost(policy, noise_var=None):
        return long_term_cost(policy, fitted.model, stc._propagation_reference, stc.cost, mean0, cov0, stc.H,
                              obs_noise_var=noise_var)

    noisy = [cost(p, fitted.model.noise_var) for p in designs]
    k = int(np.argmin(noisy))
    assert chosen == f"model-LQ R={R[k]:.3g}"
    np.testing.assert_array_equal(result.policy.params, designs[k].params)
    assert result.value == pytest.approx(cost(designs[k]), rel=1e-12)      # the search objective's value
    by_objective = SelfTuningRegulator(plant, ref, 1, policy="saturated", model_lq_R=R, policy_search=False,
                                       progress=False)
    by_objective.model = fitted.model
    result, chosen = by_objective._improve(mean0, cov0, np.random.default_rng(0))
    assert chosen == f"model-LQ R={R[int(np.argmin([cost(p) for p in designs]))]:.3g}"
    fit = SelfTuningRegulator(plant, ref, 1, policy="saturated", model_lq_R=R, policy_search=False,
                              progress=False).fit(iterations=2, rng=0)
    assert all(r.chosen.startswith("model-LQ R=") for r in fit.history[1:])
    table = evaluate({"learned": fit.controller}, plant, ref, 5, 100, np.random.default_rng(10))
    assert table.falls[0] == 0


def test_double_cartpole_defaults_are_the_model_lq_learner_and_the_search_keeps_its_own():
    """Constructed with only (plant, reference, Hr), the double cart-pole's learner designs the LQ law on its GP
    model over 60 s of interaction (18 iterations, exact GP, warm-started training); the paper's sine
    quadratic policy keeps the search and the 30 s defaults; explicit arguments win over the plant's."""
    plant = DoubleCartPole()
    ref = LinearReference.sinusoid(0.8, plant.dt, plant.l1, cart_position_map(plant.n, 2))
    stc = SelfTuningRegulator(plant, ref, 1, progress=False)
    assert stc.policy_kind == "saturated-quadratic" and not stc.policy_search and stc.choose_by == "noisy-state"
    assert stc.default_iterations == 18 and stc.sparse_above is None and stc.H == 100
    assert stc.gp_warm_start and stc.gp_restarts == 0 and stc.model_lq_R.size == 9
    assert (stc.initial_steps + stc.default_iterations * stc.rollout_steps) * plant.dt == pytest.approx(60.0)
    paper = SelfTuningRegulator(plant, ref, 1, policy="quadratic", progress=False)
    assert paper.policy_search and paper.choose_by == "objective" and not paper.model_lq_R.size
    assert paper.default_iterations == 8 and paper.sparse_above == 600 and paper.gp_restarts == 1
    assert not paper.gp_warm_start
    own = SelfTuningRegulator(plant, ref, 1, policy_search=True, choose_by="objective", sparse_above=300,
                              gp_restarts=2, gp_warm_start=False, progress=False)
    assert own.policy_search and own.choose_by == "objective" and own.sparse_above == 300
    assert own.gp_restarts == 2 and not own.gp_warm_start and own.default_iterations == 18
    with pytest.raises(ValueError, match="sparse_above"):
        SelfTuningRegulator(plant, ref, 1, sparse_above="never", progress=False)


def test_gp_warm_start_trains_each_model_from_the_previous_one(problem, monkeypatch):
    import gptrack_ctrl.regulator as regulator

    plant, ref = problem
    inits, models = [], []
    train = regulator.DynamicsModel.fit

    def spy(*args, init=None, **kwargs):
        inits.append(init)
        models.append(train(*args, init=init, **kwargs))
        return models[-1]

    monkeypatch.setattr(regulator.DynamicsModel, "fit", spy)
    stc = SelfTuningRegulator(plant, ref, 1, policy="saturated", model_lq_R=[1e-2], policy_search=False,
                              gp_warm_start=True, gp_restarts=0, progress=False)
    params = [stc.fit(iterations=3, rng=0).controller.policy.params for _ in range(2)]  # a second fit starts afresh
    assert inits[0] is None and inits[3] is None
    assert inits[1] is models[0] and inits[2] is models[1] and inits[4] is models[3]
    np.testing.assert_array_equal(models[2].gp.lengthscales, models[5].gp.lengthscales)
    np.testing.assert_array_equal(params[0], params[1])


def test_default_cartpole_policy_is_the_nested_law_split_from_the_model_lq_tracker(problem, fitted, tmp_path):
    plant, ref = problem
    assert isinstance(fitted.controller.policy, NestedSaturatedPolicy)
    c = plant.tracking_output

    def model_lq_law(H):
        return design_lq_tracker(fitted.model.linearize(dt=plant.dt), 1, Q=np.outer(c, c), R=1e-2, reference=ref,
                                 horizon=H, u_max=plant.u_max)

    model_lq = model_lq_law(20)                                    # the clipped learners' 3 s horizon
    clipped = SelfTuningRegulator(plant, ref, 1, policy="saturated", model_lq_R=[1e-2], progress=False)
    clipped.model = fitted.model
    (start,) = clipped.model_lq_policies()
    assert isinstance(start, SaturatedLinearPolicy)
    np.testing.assert_allclose(start.K, -model_lq.K)               # the clipped LQ law, not its sine image
    quadratic = SelfTuningRegulator(plant, ref, 1, policy="saturated-quadratic", model_lq_R=[1e-2], progress=False)
    quadratic.model = fitted.model
    (start,) = quadratic.model_lq_policies()
    np.testing.assert_allclose(start.K, -model_lq.K)
    np.testing.assert_array_equal(start.L, 0.0)
    nested = SelfTuningRegulator(plant, ref, 1, model_lq_R=[1e-2], progress=False)
    nested.model = fitted.model
    (start,) = nested.model_lq_policies()
    model_lq = model_lq_law(nested.H)                              # its 4.5 s horizon
    assert isinstance(start, NestedSaturatedPolicy) and start.c == pytest.approx(plant.u_max / 10)
    assert start.inner == (0, 1, 4)  # cart position and velocity, and the preview: not the pole's angle or rate
    np.testing.assert_allclose(start.G[0], -model_lq.K[0, [0, 1, 4]])
    np.testing.assert_allclose(start.K[0, [2, 3]], -model_lq.K[0, [2, 3]])
    np.testing.assert_array_equal(start.K[0, [0, 1, 4]], 0.0)
    nested_quadratic = SelfTuningRegulator(plant, ref, 1, policy="nested-quadratic", model_lq_R=[1e-2], progress=False)
    assert nested_quadratic.H == nested.H                          # the nested linear one's 4.5 s
    nested_quadratic.model = fitted.model
    (quadratic_start,) = nested_quadratic.model_lq_policies()
    assert isinstance(quadratic_start, NestedQuadraticPolicy) and quadratic_start.inner == start.inner
    np.testing.assert_array_equal(quadratic_start.L, 0.0)
    for name in ("K", "G", "b", "log_c"):
        np.testing.assert_array_equal(getattr(quadratic_start, name), getattr(start, name))
    loaded = LearnedTracker.load(LearnedTracker(quadratic_start, n=plant.n, p=1, Hr=1, dt=plant.dt).save(
        tmp_path / "nested-quadratic"))
    assert isinstance(loaded.policy, NestedQuadraticPolicy) and loaded.policy.inner == (0, 1, 4)
    lq = design_lq_tracker(plant.linearize(), 1, Q=np.outer(c, c), R=1e-2, reference=ref, horizon=20,
                           u_max=plant.u_max)
    table = evaluate({"learned": fitted.controller, "LQ": lq}, plant, ref, 5, 200, np.random.default_rng(7))
    assert table.falls.sum() == 0 and table["learned"] < 1.1 * table["LQ"], table.to_markdown()
    x = np.random.default_rng(8).standard_normal((20, fitted.q))
    loaded = LearnedTracker.load(fitted.controller.save(tmp_path / "nested"))
    assert isinstance(loaded.policy, NestedSaturatedPolicy) and loaded.policy.inner == (0, 1, 4)
    np.testing.assert_array_equal(np.stack([loaded.action(xi) for xi in x]),
                                  np.stack([fitted.controller.action(xi) for xi in x]))
    two_inputs = Plant.from_ode(lambda x, u: ca.vertcat(x[1], u[0] + u[1]), n=2, m=2, dt=0.1, u_max=1.0,
                                tracking_output=[1.0, 0.0], name="TwoInputs")
    with pytest.raises(ValueError, match="one input"):
        SelfTuningRegulator(two_inputs, LinearReference.first_order(0.9, 0.5, cart_position_map(2)), 1,
                            policy="saturated")


@pytest.mark.slow
def test_no_seed_drops_the_pole_with_a_small_budget(problem):
    """Regression: learners used to drop the pole on some seeds (one long random-input run, raw cart position
    in the GP, start belief and rollouts from one law). Three seeds, 6 s + 4 x 3 s of interaction, Hr = 2:
    none may drop the pole on 10 rest-start references of 30 s, and each must be near the R = 1e-2 LQ tracker."""
    plant, ref = problem
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), 2, Q=np.outer(c, c), R=1e-2, reference=ref, horizon=20,
                           u_max=plant.u_max)
    controllers = {"LQ": lq}
    for seed in (0, 1, 2):
        stc = SelfTuningRegulator(plant, ref, 2, progress=False).fit(iterations=4, rng=np.random.default_rng(seed))
        controllers[f"seed {seed}"] = stc.controller
    table = evaluate(controllers, plant, ref, 10, 200, np.random.default_rng(99))
    assert table.falls.sum() == 0, table.to_markdown()
    for name in controllers:
        assert table[name] < 1.15 * table["LQ"], table.to_markdown()


def test_bad_inputs_raise(problem):
    plant, ref = problem
    with pytest.raises(ValueError, match="Hr must be >= 1"):
        SelfTuningRegulator(plant, ref, 0)
    with pytest.raises(ValueError, match="policy must be"):
        SelfTuningRegulator(plant, ref, 1, policy="cubic")
    with pytest.raises(ValueError, match="horizon must be positive"):
        SelfTuningRegulator(plant, ref, 1, horizon=-1.0)
    for sigma_c in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="sigma_c must be positive"):
            SelfTuningRegulator(plant, ref, 1, sigma_c=sigma_c)
    with pytest.raises(ValueError, match="search_workers"):
        SelfTuningRegulator(plant, ref, 1, search_workers=0)
    with pytest.raises(ValueError, match="maps to 6 states"):
        SelfTuningRegulator(plant, LinearReference.first_order(0.9, 0.5, cart_position_map(6)), 1)
    with pytest.raises(TypeError, match="Generator, an int seed or None"):
        SelfTuningRegulator(plant, ref, 1).fit(rng="0")
    with pytest.raises(ValueError, match="non-negative int seed"):
        SelfTuningRegulator(plant, ref, 1).fit(rng=-1)
    with pytest.raises(RuntimeError, match="fit"):
        _ = SelfTuningRegulator(plant, ref, 1).controller


def test_input_weight_trades_cost_for_input_energy(problem):
    """With an input weight the search ends at a policy of lower expected input energy than without (same seed,
    same first model), and the history's predicted cost is the state cost alone."""
    plant, ref = problem
    kwargs = dict(progress=False, initial_seconds=3.0, rollout_seconds=1.5, opt_maxiter=15, horizon=1.5)
    plain = SelfTuningRegulator(plant, ref, 1, **kwargs).fit(iterations=1, rng=np.random.default_rng(5))
    weighted = SelfTuningRegulator(plant, ref, 1, input_weight=0.05, **kwargs).fit(iterations=1,
                                                                                 rng=np.random.default_rng(5))
    assert weighted.input_weight == 0.05 and plain.input_weight == 0.0
    mean0, cov0 = plain.initial_belief()

    def energy(stc):  # sum_k E[u_k^T u_k] of its policy under the plain learner's model
        args = (stc.controller.policy, plain.model, plain.train_references, plain.cost, mean0, cov0, plain.H)
        return long_term_cost(*args, input_weight=1.0) - long_term_cost(*args)

    assert energy(weighted) < 0.8 * energy(plain)
    predicted = long_term_cost(weighted.controller.policy, weighted.model, weighted.train_references,
                               weighted.cost, mean0, cov0, weighted.H) / weighted.H
    assert weighted.history[-1].predicted_cost == pytest.approx(predicted, rel=1e-10)
    for bad in (-0.1, np.nan, [0.1]):
        with pytest.raises(ValueError, match="input_weight"):
            SelfTuningRegulator(plant, ref, 1, input_weight=bad)


def test_model_ensemble_settings(problem):
    """The ensemble's increment scales: the GP, and 1 -+ eps on the rate of each angle (the pole's thetadot)."""
    plant, ref = problem
    assert SelfTuningRegulator(plant, ref, 1).delta_scales is None
    np.testing.assert_array_equal(SelfTuningRegulator(plant, ref, 1, model_ensemble=0.05).delta_scales,
                                  [[1, 1, 1, 1], [1, 1, 1, 0.95], [1, 1, 1, 1.05]])
    np.testing.assert_array_equal(SelfTuningRegulator(plant, ref, 1, model_ensemble=0.1,
                                                      ensemble_states=[1, 3]).delta_scales,
                                  [[1, 1, 1, 1], [1, 0.9, 1, 0.9], [1, 1.1, 1, 1.1]])
    motor = Plant.from_ode(lambda x, u: ca.vertcat(x[1], u[0] - x[1]), n=2, m=1, dt=0.1, u_max=1.0,
                           tracking_output=[1, 0])
    motor_ref = LinearReference.first_order(0.9, 0.5, cart_position_map(2))
    with pytest.raises(ValueError, match="explicit states"):
        SelfTuningRegulator(motor, motor_ref, 1, cost="quadratic-form", model_ensemble=0.05)
    assert SelfTuningRegulator(motor, motor_ref, 1, cost="quadratic-form", model_ensemble=0.05,
                               ensemble_states=[1]).delta_scales.shape == (3, 2)
    for bad in ({"model_ensemble": -0.1}, {"model_ensemble": 1.0}, {"model_ensemble": 0.1, "ensemble_states": [4]},
                {"ensemble_states": "rates"}, {"ensemble_states": [3, 3]}):
        with pytest.raises(ValueError, match="model_ensemble|ensemble_states"):
            SelfTuningRegulator(plant, ref, 1, **bad)


def test_observation_noise_settings(problem):
    """The noise on the state the policy sees in the propagation: none by default, stds, or the GP's."""
    plant, ref = problem
    assert SelfTuningRegulator(plant, ref, 1).obs_noise_var is None
    np.testing.assert_allclose(SelfTuningRegulator(plant, ref, 1, observation_noise=0.02).obs_noise_var,
                               np.full(plant.n, 4e-4))
    stds = [0.01, 0.02, 0.03, 0.04]
    np.testing.assert_allclose(SelfTuningRegulator(plant, ref, 1, observation_noise=stds).obs_noise_var,
                               np.square(stds))
    stc = SelfTuningRegulator(plant, ref, 1, observation_noise="model")
    with pytest.raises(RuntimeError, match="fit"):
        _ = stc.obs_noise_var
    stc.fit(iterations=1, rng=0)
    np.testing.assert_allclose(stc.obs_noise_var, stc.model.noise_var)
    for bad in ("gp", None, -0.1, [0.1, 0.1]):
        with pytest.raises(ValueError, match="observation_noise"):
            SelfTuningRegulator(plant, ref, 1, observation_noise=bad)


def test_double_cartpole_learner_sits_behind_a_reference_governor_on_its_own_model():
    """The model-LQ learner's tracker is governed with the GP model's linearisation and the policy's own law;
    ``governor_angle=None`` (and the searched learner by default) gives the policy alone."""
    from gptrack_ctrl.dynamics import DynamicsModel
    from gptrack_ctrl.governor import ReferenceGovernor

    plant = DoubleCartPole()
    ref = LinearReference.sinusoid(0.8, plant.dt, plant.l1, cart_position_map(plant.n, 2))
    rng = np.random.default_rng(0)
    states, inputs = [], []
    for _ in range(6):  # short random-input episodes near upright
        x, xs, us = 0.02 * rng.standard_normal(plant.n), [], []
        for _ in range(12):
            u = rng.uniform(-3, 3, 1)
            xs.append(x)
            us.append(u)
            x = plant.step(x, u, rng)
        states.append(np.array(xs + [x]))
        inputs.append(np.array(us))
    model = DynamicsModel.fit(states, inputs, restarts=0, rng=rng, maxiter=50, state_inputs=(1, 2, 3, 4, 5))
    stc = SelfTuningRegulator(plant, ref, 1, progress=False)
    assert stc.governor_angle == 0.06
    stc.model = model
    (R, policy), = [d for d in stc._model_lq_designs() if d[0] == 1e-2]
    stc._policy = policy
    gov = stc.controller
    assert isinstance(gov, ReferenceGovernor) and isinstance(gov.controller, LearnedTracker)
    assert gov.controller.policy is policy and gov.horizon == stc.H
    assert gov.bound_indices.tolist() == [2, 4] and np.all(gov.bound_values == 0.06)
    c = plant.tracking_output
    design = design_lq_tracker(model.linearize(dt=plant.dt), 1, Q=np.outer(c, c), R=R, reference=ref, horizon=stc.H,
                               u_max=plant.u_max)
    np.testing.assert_allclose(gov.K, design.K, atol=1e-10)
    np.testing.assert_allclose(gov.A_tr, design.A_tr, atol=1e-12)
    np.testing.assert_allclose(gov.B_tr, design.B_tr, atol=1e-12)
    plain = SelfTuningRegulator(plant, ref, 1, governor_angle=None, progress=False)
    plain.model, plain._policy = model, policy
    assert isinstance(plain.controller, LearnedTracker)
    assert SelfTuningRegulator(plant, ref, 1, policy="quadratic", progress=False).governor_angle is None
    for bad in ("always", -0.1, 0.0):
        with pytest.raises(ValueError, match="governor_angle"):
            SelfTuningRegulator(plant, ref, 1, governor_angle=bad, progress=False)
