"""Policy search lowers the expected cost from an LQ warm start and from a random start."""

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from gptrack_ctrl.costs import TipTrackingCost, tracking_cost
from gptrack_ctrl.dynamics import DynamicsModel
from gptrack_ctrl.lq import design_lq_tracker
from gptrack_ctrl.optimize import optimize_from_starts, optimize_policy
from gptrack_ctrl.plants import CartPole
from gptrack_ctrl.policies import LinearPolicy, QuadraticPolicy
from gptrack_ctrl.propagate import long_term_cost
from gptrack_ctrl.reference import LinearReference, cart_position_map

HR, H = 1, 10


@pytest.fixture(scope="module")
def setup():
    plant = CartPole()
    ref = LinearReference.first_order(0.98, plant.l, cart_position_map(4))
    rng = np.random.default_rng(0)
    states, inputs = [], []
    for _ in range(6):  # short random-input episodes from near upright
        x = [0.1 * rng.standard_normal(4)]
        u = rng.uniform(-5, 5, (15, 1))
        for uk in u:
            x.append(plant.step(x[-1], uk, rng))
        states.append(np.array(x))
        inputs.append(u)
    model = DynamicsModel.fit(states, inputs, restarts=0, rng=rng)
    mean_r, cov_r = ref.preview_moments(HR)
    mean0, cov0 = np.r_[np.zeros(4), mean_r], np.zeros((5, 5))
    cov0[:4, :4], cov0[4:, 4:] = 0.01 * np.eye(4), cov_r
    return plant, ref, model, mean0, cov0


def lq_start(plant, ref):
    """The sine image of the plant's LQ tracker (R = 1e-2) and the tip cost: a policy-search start that works."""
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), HR, Q=np.outer(c, c), R=1e-2, reference=ref, horizon=20,
                           u_max=plant.u_max)
    return LinearPolicy.from_lq(lq), TipTrackingCost.for_plant(plant, ref.augment(HR).C_r)


def test_lq_warm_start_is_improved(setup):
    plant, ref, model, mean0, cov0 = setup
    policy, cost = lq_start(plant, ref)
    result = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=30, restarts=0)
    assert result.value < result.initial_value - 1e-3
    assert result.value == pytest.approx(long_term_cost(result.policy, model, ref, cost, mean0, cov0, H))
    assert result.runs and result.runs[0]["nit"] > 0


@pytest.mark.parametrize("kind", ["linear", "quadratic"])
def test_random_start_is_improved_and_restarts_keep_the_best(setup, kind):
    plant, ref, model, mean0, cov0 = setup
    rng = np.random.default_rng(1)
    policy = LinearPolicy.random(5, 1, plant.u_max, rng, 0.1)
    if kind == "quadratic":
        policy = QuadraticPolicy.from_linear(policy)
    c = plant.tracking_output
    cost = tracking_cost(np.outer(c, c), ref.augment(HR).C_r)
    result = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=20, restarts=1, rng=rng)
    assert result.value < result.initial_value - 1e-2
    assert len(result.runs) == 2
    assert result.value <= min(r["value"] for r in result.runs) + 1e-12


def test_robust_objective_is_the_mean_over_perturbed_parameters(setup):
    plant, ref, model, mean0, cov0 = setup
    policy, cost = lq_start(plant, ref)
    theta = policy.params
    eps = 0.15 * np.random.default_rng(2).standard_normal((1, theta.size))
    eps = np.vstack([eps, -eps])
    result = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=10, restarts=0, perturbations=eps)

    def robust(th):
        return np.mean([long_term_cost(policy.with_params(th * s), model, ref, cost, mean0, cov0, H)
                        for s in (np.ones_like(th), *(1 + eps))])

    assert result.initial_value == pytest.approx(robust(theta))
    assert result.value == pytest.approx(robust(result.policy.params)) and result.value < result.initial_value
    # zero perturbations: the nominal search (up to the rounding of the mean)
    plain = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=5, restarts=0)
    zero = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=5, restarts=0,
                           perturbations=np.zeros((2, theta.size)))
    np.testing.assert_allclose(zero.policy.params, plain.policy.params, rtol=1e-7, atol=1e-9)


def test_ensemble_objective_is_the_mean_over_scaled_models(setup):
    plant, ref, model, mean0, cov0 = setup
    policy, cost = lq_start(plant, ref)
    rows = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 0.9], [1.0, 1.0, 1.0, 1.1]])
    result = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=10, restarts=0, delta_scales=rows)

    def ensemble(th):
        return np.mean([long_term_cost(policy.with_params(th), model, ref, cost, mean0, cov0, H, delta_scale=d)
                        for d in rows])

    # the search and this check run separately compiled programs (value and gradient, value only): equal up
    # to rounding, which the covariance's cancellations in the moment matching lift above 1e-12
    assert result.initial_value == pytest.approx(ensemble(policy.params), rel=1e-10)
    assert result.value == pytest.approx(ensemble(result.policy.params), rel=1e-10)
    assert result.value < result.initial_value
    assert abs(long_term_cost(policy, model, ref, cost, mean0, cov0, H, delta_scale=rows[2]) -
               long_term_cost(policy, model, ref, cost, mean0, cov0, H)) > 1e-4      # the models differ
    for bad in (np.ones(4), -rows, np.ones((0, 4))):
        with pytest.raises(ValueError, match="delta_scales"):
            optimize_policy(policy, model, ref, cost, mean0, cov0, H, restarts=0, delta_scales=bad)


def _blas_threads():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_searches_side_by_side_equal_searches_one_after_the_other(setup, monkeypatch):
    """Threads change only the wall time: each start's search, with its own child of the rng, gives the same
    policy and value bit for bit; the process's BLAS thread setting is left as it was; a search stopped by a
    non-finite propagation comes back as its error."""
    plant, ref, model, mean0, cov0 = setup
    lq, cost = lq_start(plant, ref)
    bad = lq.with_params(2 * lq.params)

    def search(start, *args, **kwargs):
        if start is bad:
            raise FloatingPointError("long_term_cost: the propagation produced NaN/inf")
        return optimize_policy(start, *args, **kwargs)

    monkeypatch.setattr("gptrack_ctrl.optimize.optimize_policy", search)
    starts = [lq, LinearPolicy.random(5, 1, plant.u_max, np.random.default_rng(2), 0.1), bad]
    blas = _blas_threads()
    options = {"maxiter": 8, "restarts": 1}
    side = optimize_from_starts(starts, model, ref, cost, mean0, cov0, H, workers=3, rng=np.random.default_rng(3),
                                **options)
    assert _blas_threads() == blas
    serial = optimize_from_starts(starts, model, ref, cost, mean0, cov0, H, workers=1,
                                  rng=np.random.default_rng(3), **options)
    alone = optimize_policy(starts[1], model, ref, cost, mean0, cov0, H, rng=np.random.default_rng(3).spawn(3)[1],
                            **options)
    for a, b in [(side[0], serial[0]), (side[1], serial[1]), (side[1], alone)]:
        np.testing.assert_array_equal(a.policy.params, b.policy.params)
        assert a.value == b.value and a.runs == b.runs
    assert side[1].value < side[1].initial_value
    assert isinstance(side[2], FloatingPointError) and isinstance(serial[2], FloatingPointError)
    assert optimize_from_starts([], model, ref, cost, mean0, cov0, H) == []
    with pytest.raises(ValueError, match="workers"):
        optimize_from_starts(starts, model, ref, cost, mean0, cov0, H, workers=0)


def _recording(monkeypatch):
    """Record every value the searches' objectives return, per policy start (by its parameters' bytes)."""
    import gptrack_ctrl.optimize as optimize

    values: dict[bytes, list[float]] = {}
    original = optimize.search_objective

    def search_objective(policy, *args, **kwargs):
        objective = original(policy, *args, **kwargs)
        seen = values.setdefault(policy.params.tobytes(), [])

        def recorded(theta, grad):
            out = objective(theta, grad)
            if grad:
                seen.append(out[0])
            return out
        return recorded

    monkeypatch.setattr(optimize, "search_objective", search_objective)
    return values


def test_stall_ends_a_run_once_its_best_value_stops_improving(setup, monkeypatch):
    """A stalled run is the first part of the full run, evaluation for evaluation; it ends at the first
    iteration after which its last ``w`` evaluations improved the best value by less than ``tol`` relative,
    and its result is the best value of that part."""
    plant, ref, model, mean0, cov0 = setup
    policy, cost = lq_start(plant, ref)
    values = _recording(monkeypatch)
    full = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=60, restarts=0)
    full_values = values.pop(policy.params.tobytes())
    w, tol = 5, 1e-3
    stalled = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=60, restarts=0, stall=(w, tol))
    seen = values.pop(policy.params.tobytes())
    (run,) = stalled.runs
    assert run["message"].startswith("stalled") and run["success"]
    assert w < run["nfev"] == len(seen) < full.runs[0]["nfev"] == len(full_values)
    assert seen == full_values[:len(seen)]
    best = np.minimum.accumulate(seen)
    assert best[-1 - w] - best[-1] < tol * abs(best[-1])
    assert stalled.value == min(stalled.initial_value, best[-1]) >= full.value
    never = optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=60, restarts=0, stall=(w, 0.0))
    np.testing.assert_array_equal(never.policy.params, full.policy.params)  # tol 0: no improvement is < 0
    assert never.runs == full.runs


def test_give_up_ends_a_run_still_above_the_bar(setup, monkeypatch):
    """``give_up=(k, bar)``: a run whose best is above ``bar`` after ``k`` evaluations ends at that iteration;
    one that got below it runs its course. In ``optimize_from_starts`` the bar of every search but the first is
    the first start's objective, and the first search is the one it runs alone."""
    plant, ref, model, mean0, cov0 = setup
    lq, cost = lq_start(plant, ref)
    poor = LinearPolicy.random(5, 1, plant.u_max, np.random.default_rng(2), 0.1)
    values = _recording(monkeypatch)
    low = optimize_policy(poor, model, ref, cost, mean0, cov0, H, maxiter=40, restarts=0, give_up=(3, -1.0))
    (run,) = low.runs
    assert run["message"].startswith("gave up") and 3 <= run["nfev"] < 3 + 25
    high = optimize_policy(poor, model, ref, cost, mean0, cov0, H, maxiter=40, restarts=0, give_up=(3, 1e9))
    full = optimize_policy(poor, model, ref, cost, mean0, cov0, H, maxiter=40, restarts=0)
    assert high.runs == full.runs and high.value == full.value
    values.clear()
    bar = long_term_cost(lq, model, ref, cost, mean0, cov0, H)
    assert full.value > bar  # this start does not reach the first start's cost in 40 iterations
    first, second = optimize_from_starts([lq, poor], model, ref, cost, mean0, cov0, H, workers=1, maxiter=40,
                                         restarts=0, give_up_after=3)
    assert second.runs[0]["message"].startswith("gave up") and second.runs[0]["nfev"] < full.runs[0]["nfev"]
    assert np.minimum.accumulate(values[poor.params.tobytes()])[2] > bar * (1 - 1e-12)
    alone = optimize_policy(lq, model, ref, cost, mean0, cov0, H, maxiter=40, restarts=0)
    assert first.runs == alone.runs and first.value == alone.value
    with pytest.raises(TypeError, match="give_up_after"):
        optimize_from_starts([lq, poor], model, ref, cost, mean0, cov0, H, give_up=(3, 0.0))
    with pytest.raises(ValueError, match="give_up_after"):
        optimize_from_starts([lq, poor], model, ref, cost, mean0, cov0, H, give_up_after=0)


def test_bad_arguments(setup):
    plant, ref, model, mean0, cov0 = setup
    policy = LinearPolicy.random(5, 1, plant.u_max, np.random.default_rng(0), 0.1)
    cost = TipTrackingCost.for_plant(plant, ref.augment(HR).C_r)
    with pytest.raises(ValueError, match="rng"):
        optimize_policy(policy, model, ref, cost, mean0, cov0, H, restarts=2)
    with pytest.raises(ValueError, match="maxiter"):
        optimize_policy(policy, model, ref, cost, mean0, cov0, H, maxiter=0)
    with pytest.raises(ValueError, match="perturbations"):
        optimize_policy(policy, model, ref, cost, mean0, cov0, H, restarts=0, perturbations=np.zeros((2, 3)))
    for bad in ((10,), (0, 1e-4), (10, -1.0), "10"):
        with pytest.raises((ValueError, TypeError), match="stall"):
            optimize_policy(policy, model, ref, cost, mean0, cov0, H, stall=bad)
    with pytest.raises(ValueError, match="give_up"):
        optimize_policy(policy, model, ref, cost, mean0, cov0, H, give_up=(5, np.nan))
