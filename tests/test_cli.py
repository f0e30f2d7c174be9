"""The gptrack-ctrl command (main job at a tiny size)."""

import json

import pytest

from gptrack_ctrl import LearnedTracker, __version__, cli, load
from gptrack_ctrl.cli import build_parser, learner, main, paper_problem


def test_compare_writes_table_figure_and_controllers(tmp_path, capsys):
    assert main(["compare", "--iterations", "1", "--n-eval", "2", "--seconds", "3", "--Hr", "2",
                 "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "| controller | average stage cost | std. error | falls |" in out and "learned nested-saturated" in out
    summary = json.loads((tmp_path / "compare.json").read_text())
    assert summary["Hr"] == 2 and len(summary["mean"]) == 3 and len(summary["history"]) == 2
    assert summary["falls"][2] == 2  # the zero input drops the pole on both references
    assert (tmp_path / "compare_cartpole_Hr2_seed0.png").stat().st_size > 10_000
    assert (tmp_path / "learned_tracker.npz").exists() and (tmp_path / "lq_tracker.npz").exists()
    text = (tmp_path / "compare.json").read_text()
    json.loads(text, parse_constant=lambda name: pytest.fail(f"compare.json holds {name}"))  # strict JSON
    assert summary["history"][0]["predicted_cost"] is None  # no prediction before the first policy search
    assert isinstance(load(tmp_path / "learned_tracker"), LearnedTracker)


def test_help_shows_defaults_without_rst(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "200")  # one line per option
    with pytest.raises(SystemExit) as info:
        main(["compare", "--help"])
    text = capsys.readouterr().out
    assert info.value.code == 0 and "``" not in text and ":class:" not in text
    for default in ("(default: 3)", "(default: 20)", "(default: 30.0)", "(default: gptrack_out)"):
        assert default in text
    words = " ".join(text.split())
    assert "default: nested-saturated on the cartpole" in words and "(default: None)" not in text
    assert "(default: the learner's, 8 on the cartpole, 18 on the double)" in words
    assert main([]) == 0 and "compare" in capsys.readouterr().out


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"gptrack-ctrl {__version__}"


@pytest.mark.parametrize("argv, message", [
    (["--iterations", "-1"], "--iterations: must be >= 0"),
    (["--n-eval", "0"], "--n-eval: must be >= 1"),
    (["--Hr", "0"], "--Hr: must be >= 1"),
    (["--Hr", "two"], "'two' is not an int"),
    (["--seed", "-3"], "--seed: must be >= 0"),
    (["--seconds", "0"], "--seconds: must be > 0"),
    (["--seconds", "nan"], "--seconds: must be > 0"),
    (["--seconds", "0.01"], "shorter than one sample period"),
    (["--policy", "cubic"], "invalid choice"),
    (["--out", __file__], "exists and is not a folder"),
])
def test_bad_options_are_argparse_errors_before_any_work(monkeypatch, capsys, argv, message):
    monkeypatch.setattr(cli, "compare", lambda args: pytest.fail("work started"))
    with pytest.raises(SystemExit) as info:
        main(["compare", *argv])
    assert info.value.code == 2 and message in capsys.readouterr().err


def test_double_cartpole_learns_the_model_lq_design_and_the_cartpole_its_nested_saturated_policy():
    args = build_parser().parse_args(["compare", "--plant", "double", "--quiet"])
    plant, reference, Hr = paper_problem("double")
    stc = learner(args, plant, reference, Hr)
    assert stc.policy_kind == "saturated-quadratic" and not stc.policy_search
    assert args.iterations is None and stc.default_iterations == 18     # fit(iterations=None): the learner's
    args = build_parser().parse_args(["compare", "--plant", "double", "--quiet", "--policy", "quadratic"])
    assert learner(args, plant, reference, Hr).policy_search
    args = build_parser().parse_args(["compare", "--quiet"])
    assert learner(args, *paper_problem("cartpole")[:2], 3).policy_kind == "nested-saturated"
    args = build_parser().parse_args(["compare", "--quiet", "--policy", "linear"])
    assert learner(args, *paper_problem("cartpole")[:2], 3).policy_kind == "linear"
    with pytest.raises(ValueError, match="unknown plant"):
        paper_problem("triple")
