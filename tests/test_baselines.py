"""The experiment scripts build their task lists (without running them): a broken builder fails here, not
after minutes of sweep."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BASELINES = Path(__file__).resolve().parents[1] / "baselines"


@pytest.fixture(scope="module")
def scripts():
    sys.path.insert(0, str(BASELINES))
    try:
        import ablation
        import figure7
        yield figure7, ablation
    finally:
        sys.path.remove(str(BASELINES))


def test_ablation_builds_one_learned_task_per_variant_hr_and_seed(scripts):
    figure7, ablation = scripts
    options = ablation.VARIANTS["robust gain ±20 %, spread 0.5"]
    tasks = figure7.build_tasks(ablation.sweep_arguments([2, 4], [0, 1]), options)
    learned = [t for t in tasks if t["fn"] == "learned_task"]
    assert {(t["kwargs"]["Hr"], t["kwargs"]["seed"]) for t in learned} == {(Hr, s) for Hr in (2, 4, 7) for s in (0, 1)}
    assert all(t["kwargs"]["options"] == options and t["kwargs"]["policy"] == "linear" for t in learned)
    assert {t["fn"] for t in tasks} == {"learned_task", "lq_task"}


def test_figure8_runs_end_to_end_at_a_tiny_size_and_writes_its_tables_and_plot(tmp_path):
    sys.path.insert(0, str(BASELINES))
    try:
        import figure8
    finally:
        sys.path.remove(str(BASELINES))
    options = '{"horizon": 0.25, "opt_maxiter": 2, "initial_seconds": 0.5, "initial_episodes": 2}'
    assert figure8.main(["--seeds", "0", "--iterations", "1", "--n-eval", "2", "--seconds", "1",
                         "--learner-options", options, "--out", str(tmp_path)]) == 0
    records = __import__("json").loads((tmp_path / "figure8.json").read_text())["records"]
    base, fit = records
    assert base["kind"] == "baseline" and len(base["LQ H=100"]["costs"]) == 2
    assert fit["kind"] == "learned"
    assert fit["interaction_seconds"] == pytest.approx(0.5 + 3.0)  # the random inputs, then one 3 s rollout
    assert len(fit["trajectory"]["tip_distance"]) == 20 and (tmp_path / "figure8.png").stat().st_size > 0
    assert "learned quadratic | 0 |" in (tmp_path / "figure8.md").read_text()
