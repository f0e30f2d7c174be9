"""Reference governor: maximal admissible kappa, bounds held on the design model, the fast start held."""

import numpy as np
import pytest

from gptrack_ctrl import (
    DoubleCartPole,
    KalmanObserver,
    LinearReference,
    OutputFeedback,
    ReferenceGovernor,
    design_lq_tracker,
    evaluate,
    load,
)
from gptrack_ctrl.reference import cart_position_map

ANGLES = {2: 0.15, 4: 0.15}


@pytest.fixture(scope="module")
def double():
    plant = DoubleCartPole()
    ref = LinearReference.sinusoid(0.8, plant.dt, plant.l1, cart_position_map(plant.n, 2))
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), 1, Q=np.outer(c, c), R=5.62e-3, reference=ref, horizon=100,
                           u_max=plant.u_max)
    return plant, ref, lq


def _predicted(gov, x, v):
    """Inputs [horizon] and bounded states [horizon, 2] of the design model's closed loop from [x; v]."""
    z, us, states = np.concatenate([x, np.ravel(v)]), [], []
    for _ in range(gov.horizon):
        us.append(float(-gov.K[0] @ z))
        states.append(z[gov.bound_indices])
        z = (gov.A_tr - gov.B_tr @ gov.K) @ z
    return np.array(us), np.array(states)


def test_small_references_pass_through_unchanged(double):
    _, _, lq = double
    gov = ReferenceGovernor.for_tracker(lq, ANGLES)
    x, preview = 1e-3 * np.arange(6), np.array([[0.0, 0.05]])
    assert np.array_equal(gov(x, preview), lq(x, preview))
    assert gov.kappas == [1.0] and gov.kappa == 1.0
    np.testing.assert_array_equal(gov.governed_preview(x, preview), preview)


def test_kappa_is_the_largest_that_keeps_the_prediction_within_bounds(double):
    _, _, lq = double
    gov = ReferenceGovernor.for_tracker(lq, ANGLES)
    x = np.zeros(6)
    v = gov.governed_preview(x, [[0.0, 0.82]])  # the fast start: unchanged it tilts the links past 0.2 rad
    kappa = gov.kappa
    assert 0.0 < kappa < 1.0
    np.testing.assert_allclose(v, [[0.0, kappa * 0.82]])
    us, states = _predicted(gov, x, v)
    assert np.abs(us).max() <= 10.0 + 1e-9 and np.abs(states).max() <= 0.15 + 1e-9
    _, more = _predicted(gov, x, [[0.0, (kappa + 1e-3) * 0.82]])
    assert np.abs(more).max() > 0.15  # any faster start breaks the bound
    _, ungoverned = _predicted(gov, x, [[0.0, 0.82]])
    assert np.abs(ungoverned).max() > 0.2


def test_bounds_hold_along_a_run_of_the_design_model(double):
    """On the design model itself (no noise) the governed loop keeps the angles within their bounds at every
    step of a run whose ungoverned loop tilts them to 0.42 rad, and catches up with the reference."""
    _, ref, lq = double
    r = ref.sample(200, np.random.default_rng(0), r0=[0.0, 1.5])

    def run(ctrl):
        x, us, xs = np.zeros(6), [], []
        for k in range(200):
            u = ctrl(x, r[k:k + 1])
            x = lq.A_tr[:6, :6] @ x + lq.B_tr[:6, 0] * u[0]
            us.append(u[0])
            xs.append(x[[2, 4]])
        return np.array(us), np.array(xs)

    free_u, free_x = run(lambda x, preview: -lq.K @ np.concatenate([x, np.ravel(preview)]))  # no clip
    assert np.abs(free_x).max() > 0.4
    gov = ReferenceGovernor.for_tracker(lq, ANGLES)
    us, xs = run(gov)
    assert np.abs(us).max() <= 10.0 + 1e-6 and np.abs(xs).max() <= 0.15 + 1e-6
    assert min(gov.kappas) < 1.0 and gov.kappas[-1] == 1.0  # caught up by the end


def test_the_fast_start_that_drops_the_links_under_lq_is_held(double):
    """The Fig. 8 evaluation's reference no. 1 (0.82 m/s at t = 0): the LQ law saturates and drops the
    links; behind the governor it holds them, and reference no. 0 costs about the same."""
    plant, ref, lq = double
    gov = ReferenceGovernor.for_tracker(lq, ANGLES)
    table = evaluate({"lq": lq, "governed": gov}, plant, ref, 2, 400, np.random.default_rng(809), x0_std=0.01)
    assert table.fell[0].tolist() == [False, True]
    assert not table.fell[1].any()
    assert table.costs[1][1] < 0.2 and table.costs[1][0] == pytest.approx(table.costs[0][0], rel=0.05)


def test_no_admissible_kappa_takes_the_least_excess(double):
    _, _, lq = double
    gov = ReferenceGovernor.for_tracker(lq, ANGLES)
    x = np.zeros(6)
    x[2] = 0.3  # the state alone breaks the angle bound
    u = gov(x, [[0.0, 0.5]])
    assert np.all(np.isfinite(u)) and 0.0 <= gov.kappa <= 1.0
    excess = [np.abs(_predicted(gov, x, [[0.0, k * 0.5]])[1]).max() for k in np.linspace(0, 1, 101)]
    assert np.abs(_predicted(gov, x, [[0.0, gov.kappa * 0.5]])[1]).max() == pytest.approx(min(excess))


def test_reset_restarts_from_rest_and_runs_repeat(double):
    _, ref, lq = double
    gov = ReferenceGovernor.for_tracker(lq, ANGLES)
    r = ref.sample(30, np.random.default_rng(1), r0=[0.0, 0.9])
    first = [gov(np.zeros(6), r[k:k + 1]) for k in range(30)]
    gov.reset()
    assert gov.kappas == [] and np.isnan(gov.kappa)
    again = [gov(np.zeros(6), r[k:k + 1]) for k in range(30)]
    np.testing.assert_array_equal(first, again)


def test_save_load_round_trip(double, tmp_path):
    _, ref, lq = double
    gov = ReferenceGovernor.for_tracker(lq, ANGLES, horizon=30)
    back = load(gov.save(tmp_path / "gov"))
    assert isinstance(back, ReferenceGovernor) and back.horizon == 30 and back.bound_indices.tolist() == [2, 4]
    r = ref.sample(20, np.random.default_rng(2), r0=[0.0, 1.0])
    np.testing.assert_array_equal([gov(np.zeros(6), r[k:k + 1]) for k in range(20)],
                                  [back(np.zeros(6), r[k:k + 1]) for k in range(20)])
    with pytest.raises(TypeError, match="cannot save a function: the controllers that save are LQTracker"):
        ReferenceGovernor(lambda x, preview: np.zeros(1), lq.A_tr, lq.B_tr, lq.K, n=6).save(tmp_path / "f")


def test_bad_arguments_are_named(double):
    _, _, lq = double
    with pytest.raises(TypeError, match="callable"):
        ReferenceGovernor(object(), lq.A_tr, lq.B_tr, lq.K, n=6)
    with pytest.raises(ValueError, match="bounds"):
        ReferenceGovernor.for_tracker(lq, {6: 0.1})
    with pytest.raises(ValueError, match="bounds"):
        ReferenceGovernor.for_tracker(lq, {2: -0.1})
    with pytest.raises(ValueError, match="A_tr"):
        ReferenceGovernor(lq, lq.A_tr[:6, :6], lq.B_tr[:6], lq.K[:, :6], n=6)
    with pytest.raises(ValueError, match="horizon"):
        ReferenceGovernor.for_tracker(lq, ANGLES, horizon=0)
    with pytest.raises(ValueError, match="n = 6 plant states, the governor got n = 5"):
        ReferenceGovernor(lq, lq.A_tr, lq.B_tr, lq.K, n=5)
    observer = KalmanObserver(DoubleCartPole().linearize(), np.eye(6)[[0, 2, 4]], measurement_std=0.01)
    with pytest.raises(TypeError, match=r"put the governor inside it, OutputFeedback\(governor, observer\)"):
        ReferenceGovernor.for_tracker(lq, ANGLES, controller=OutputFeedback(lq, observer))
