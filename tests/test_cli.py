"""The gptrack-ctrl command (main job at a tiny size)."""

import json

import pytest

from gptrack_ctrl.cli import main, paper_problem


def test_compare_writes_table_figure_and_controllers(tmp_path, capsys):
    assert main(["compare", "--iterations", "1", "--n-eval", "2", "--seconds", "3", "--Hr", "2",
                 "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "| controller | average stage cost | std. error | falls |" in out and "learned linear" in out
    summary = json.loads((tmp_path / "compare.json").read_text())
    assert summary["Hr"] == 2 and len(summary["mean"]) == 3 and len(summary["history"]) == 2
    assert summary["falls"][2] == 2  # the zero input drops the pole on both references
    assert (tmp_path / "compare_cartpole_Hr2_seed0.png").stat().st_size > 10_000
    assert (tmp_path / "learned_tracker.npz").exists() and (tmp_path / "lq_tracker.npz").exists()


def test_help_and_bad_arguments(capsys):
    assert main([]) == 0
    assert "compare" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["compare", "--Hr", "0"])
    with pytest.raises(ValueError, match="unknown plant"):
        paper_problem("triple")
