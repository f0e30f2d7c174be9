"""The experiment scripts build their task lists (without running them): a broken builder fails here, not
after minutes of sweep."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

BASELINES = Path(__file__).resolve().parents[1] / "baselines"


def import_baseline(name: str):
    """The script ``baselines/<name>.py`` as a module (the folder is on ``sys.path`` while it imports, so the
    scripts' imports of one another resolve)."""
    sys.path.insert(0, str(BASELINES))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(BASELINES))


@pytest.fixture(scope="module")
def scripts():
    return import_baseline("figure7"), import_baseline("ablation")


def test_ablation_builds_one_learned_task_per_variant_hr_and_seed(scripts):
    figure7, ablation = scripts
    options = ablation.VARIANTS["robust gain ±20 %, spread 0.5"]
    tasks = figure7.build_tasks(ablation.sweep_arguments([2, 4], [0, 1]), options)
    learned = [t for t in tasks if t["fn"] == "learned_task"]
    assert {(t["kwargs"]["Hr"], t["kwargs"]["seed"]) for t in learned} == {(Hr, s) for Hr in (2, 4, 7) for s in (0, 1)}
    assert all(t["kwargs"]["options"] == options and t["kwargs"]["policy"] == "linear" for t in learned)
    assert {t["fn"] for t in tasks} == {"learned_task", "lq_task"}
    clipped = [t for t in ablation.variant_tasks("clipped, horizon 6 s", [4], [0]) if t["fn"] == "learned_task"]
    assert {(t["kwargs"]["policy"], json.dumps(t["kwargs"]["options"])) for t in clipped} == {
        ("saturated", '{"horizon": 6.0}')}  # the variant's policy is the task's, not a learner option


@pytest.mark.filterwarnings("ignore:the receding-horizon law")  # the tiny model-LQ horizon
def test_figure7_runs_end_to_end_at_a_tiny_size_with_both_of_the_learners_policies(scripts, tmp_path, capsys):
    figure7, _ = scripts
    options = '{"horizon": 0.6, "opt_maxiter": 3, "initial_seconds": 1.5, "initial_episodes": 2}'
    argv = ["--Hr", "2", "--seeds", "1", "--iterations", "1", "--n-eval", "2", "--seconds", "3", "--jobs", "1",
            "--learner-options", options, "--out", str(tmp_path)]
    assert figure7.main(argv) == 0
    records = json.loads((tmp_path / "figure7.json").read_text())["records"]
    assert sorted((r["kind"], r["controller"]) for r in records) == [
        ("learned", "nested-quadratic"), ("learned", "nested-saturated"), ("lq", "LQ H=20"), ("lq", "LQ inf")]
    assert all(len(r["costs"]) == len(r["stationary_costs"]) == 2 for r in records)
    assert all(sum(r["fell"]) == r["falls"] and sum(r["stationary_fell"]) == r["stationary_falls"] and
               len(r["fell"]) == len(r["stationary_fell"]) == 2 for r in records)  # which runs fell, per record
    md = (tmp_path / "figure7.md").read_text()
    assert "nested-saturated median /LQ H=20" in md and "nested-quadratic falls" in md
    assert (tmp_path / "figure7.png").stat().st_size > 0
    assert figure7.main(argv + ["--resume"]) == 0                   # every task is there: nothing runs again
    assert "(4 already in" in capsys.readouterr().out
    assert (tmp_path / "records.jsonl").read_text().count("\n") == 4
    # the records keep each learned policy, and fall_hazard.py reruns every tracker on the same references
    learned = next(r for r in records if r["controller"] == "nested-saturated")
    tracker = figure7.learned_controller(learned)
    assert type(tracker.policy).__name__ == "NestedSaturatedPolicy" and tracker.Hr == 2
    fall_hazard = import_baseline("fall_hazard")
    assert fall_hazard.main(["--figure7", str(tmp_path), "--repeats", "2", "--jobs", "1"]) == 0
    text = capsys.readouterr().out
    assert "warning" not in text                                    # the first runs reproduce the records
    results = [json.loads(line) for line in (tmp_path / "hazard" / "hazard.jsonl").read_text().splitlines()]
    assert sorted(r["controller"] for r in results) == ["LQ H=20", "nested-quadratic", "nested-saturated"]
    for r in results:
        record = next(x for x in records if x["controller"] == r["controller"])
        for kind, key in (("rest", "costs"), ("steps", "stationary_costs")):
            assert r[kind]["reproduces_record"] and len(r[kind]["fell"]) == 4
            assert all(isinstance(f, bool) for f in r[kind]["fell"])  # the flags as the records keep them
            np.testing.assert_array_equal(r[kind]["costs"][::2], record[key])
            assert r[kind]["fell"][::2] == record["fell" if kind == "rest" else "stationary_fell"]
            assert r[kind]["costs"][1::2] != record[key]             # the second run of each has other noise
    table = (tmp_path / "hazard" / "hazard.md").read_text()
    assert "| 2 | LQ H=20 | - |" in table and "| 2 | nested-saturated | 1 |" in table
    assert (tmp_path / "hazard" / "hazard.png").stat().st_size > 0


def test_figure7_nmpc_lines_take_the_best_lq_weight_per_objective(scripts, tmp_path):
    figure7, _ = scripts
    parser = figure7._parser()
    for given, costs in (([], []), (["--nmpc"], ["quadratic"]), (["--nmpc", "tip", "quadratic"], ["tip", "quadratic"])):
        args = parser.parse_args(["--Hr", "2", "3", "--policies", *given])
        args.nmpc = figure7.nmpc_costs(args.nmpc)
        nmpc = [t["kwargs"] for t in figure7.build_tasks(args, {}) if t["fn"] == "nmpc_task"]
        assert [(k["Hr"], k["cost"]) for k in nmpc] == [(Hr, c) for Hr in (3, 2) for c in costs]
    with pytest.raises(SystemExit):
        parser.parse_args(["--nmpc", "linear"])
    argv = ["--Hr", "1", "--policies", "--nmpc", "quadratic", "tip", "--n-eval", "1", "--seconds", "1.5",
            "--jobs", "1", "--out", str(tmp_path)]
    assert figure7.main(argv) == 0
    records = {r["controller"]: r for r in json.loads((tmp_path / "figure7.json").read_text())["records"]}
    assert sorted(records) == ["LQ H=20", "LQ inf", "NMPC H=20", "NMPC tip H=20"]
    for name in ("NMPC H=20", "NMPC tip H=20"):
        r = records[name]
        assert r["R"] == records["LQ H=20"]["R"] and r["horizon"] == 20 and r["nmpc_failures"] >= 0
        assert len(r["costs"]) == len(r["stationary_costs"]) == 1 and 0 <= r["mean"] <= 1
    assert records["NMPC tip H=20"]["costs"] != records["NMPC H=20"]["costs"]  # two objectives, two plans
    assert "NMPC tip H=20" in (tmp_path / "figure7.md").read_text()


@pytest.mark.filterwarnings("ignore:the receding-horizon law")  # the tiny model-LQ horizon
def test_fit_time_reports_each_fit_and_the_same_policy_with_searches_side_by_side_or_not(tmp_path, monkeypatch):
    fit_time = import_baseline("fit_time")
    options = '{"horizon": 0.6, "opt_maxiter": 4, "initial_seconds": 1.5, "initial_episodes": 2}'
    hashes = []
    for workers in ("1", "2"):
        out = tmp_path / workers
        assert fit_time.main(["--Hr", "2", "--seeds", "0", "3", "--iterations", "1", "--search-workers", workers,
                              "--learner-options", options, "--out", str(out)]) == 0
        records = json.loads((out / "fit_time.json").read_text())["records"]
        assert [(r["Hr"], r["seed"], r["policy"]) for r in records] == [(2, 0, "nested-saturated"),
                                                                       (2, 3, "nested-saturated")]
        assert all(r["fit_s"] >= r["search_s"] > 0 and len(r["history"]) == 2 for r in records)
        assert "median fit" in (out / "fit_time.md").read_text()
        hashes.append([r["params_sha1"] for r in records])
    assert hashes[0] == hashes[1] and hashes[0][0] != hashes[0][1]

    def second_fit_interrupted(Hr, seed, *args):
        if seed == 3:
            raise KeyboardInterrupt
        return {**records[0], "Hr": Hr, "seed": seed}

    monkeypatch.setattr(fit_time, "fit_once", second_fit_interrupted)
    with pytest.raises(KeyboardInterrupt):
        fit_time.main(["--Hr", "2", "--seeds", "0", "3", "--out", str(tmp_path / "cut")])
    kept = json.loads((tmp_path / "cut" / "fit_time.json").read_text())["records"]
    assert [(r["Hr"], r["seed"]) for r in kept] == [(2, 0)]      # the finished fit is on disk


def test_figure8_rejects_bad_learner_options_before_any_work(tmp_path, capsys):
    figure8 = import_baseline("figure8")
    for text, message in (('{"horizn": 1.0}', "rejected by SelfTuningRegulator"), ("[1]", "JSON object"),
                          ("{bad", "not valid JSON"), ('{"policy": "linear"}', "other than")):
        with pytest.raises(SystemExit) as exit_info:
            figure8.main(["--learner-options", text, "--out", str(tmp_path / "out")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()                      # nothing tuned, nothing written


def test_figure8_runs_end_to_end_at_a_tiny_size_and_writes_its_tables_and_plot(tmp_path):
    figure8 = import_baseline("figure8")
    options = '{"horizon": 0.25, "opt_maxiter": 2, "initial_seconds": 0.5, "initial_episodes": 2}'
    assert figure8.main(["--seeds", "0", "--iterations", "1", "--n-eval", "2", "--seconds", "1", "--repeats", "2",
                         "--other-references", "5", "--learner-options", options, "--out", str(tmp_path)]) == 0
    records = __import__("json").loads((tmp_path / "figure8.json").read_text())["records"]
    base, fit = records
    assert base["kind"] == "baseline" and len(base["LQ H=100"]["costs"]) == 2
    assert fit["kind"] == "learned"
    assert fit["interaction_seconds"] == pytest.approx(0.5 + 3.0)  # the random inputs, then one 3 s rollout
    assert len(fit["trajectory"]["tip_distance"]) == 20 and (tmp_path / "figure8.png").stat().st_size > 0
    md = (tmp_path / "figure8.md").read_text()
    assert "learned saturated-quadratic | 0 |" in md
    # the LQ grid replays the common references: its design at the tuned R is the LQ baseline itself
    grid = base["lq_grid"]
    i = int(np.argmin(np.abs(np.log(np.asarray(grid["R"]) / base["best_R"]))))
    assert grid["mean"][i] == pytest.approx(base["LQ H=100"]["mean"], rel=1e-12)
    assert grid["falls"][i] == base["LQ H=100"]["falls"]
    assert fit["model_lq"]["R"] == grid["R"] and np.all(np.isfinite(fit["model_lq"]["mean"]))
    assert "| GP model of learned saturated-quadratic, seed 0 |" in md and "| the plant |" in md
    # the learner's reference governor: beside the learned tracker its bare policy, beside LQ the governed LQ
    assert fit["governor_angle"] == base["LQ H=100 + governor"]["governor_angle"] == 0.06
    assert len(fit["without_governor"]["costs"]) == 2 and "without its governor | 0 |" in md
    assert "| LQ H=100 + governor (0.06 rad) |" in md
    # the plot's third panel: every controller's rollout on the first reference the best LQ tracker drops
    lq_fell = np.flatnonzero(base["LQ H=100"]["fell"])
    assert ("shown" in fit) == ("shown" in fit["without_governor"]) == bool(lq_fell.size)
    if lq_fell.size:
        assert fit["shown"]["index"] == base["LQ H=100 + governor"]["shown"]["index"] == lq_fell[0]
    # repeated noise: two rollouts per reference for every controller
    rep = base["LQ H=100"]["repeated"]
    assert rep["runs"] == 4 and rep["repeats"] == 2 and len(rep["fall_rates"]) == 2
    assert fit["repeated"]["runs"] == fit["without_governor"]["repeated"]["runs"] == 4
    other = fit["other_references"]["5"]
    assert other["single"]["runs"] == 2 and other["repeated"]["runs"] == 4
    assert base["LQ H=100"]["other_references"]["5"]["single"]["runs"] == 2
    assert "| controller | seed | 808, 2 runs | 5, 1 run | 5, 2 runs |" in md
    with pytest.raises(SystemExit):
        figure8.main(["--repeats", "0", "--out", str(tmp_path / "bad")])


@pytest.fixture(scope="module")
def ceiling():
    return import_baseline("policy_ceiling")


@pytest.mark.parametrize("kind", ["linear", "quadratic", "saturated", "nested-saturated"])
def test_policy_ceiling_objective_is_the_evaluation_cost_and_its_gradient_is_exact(ceiling, kind):
    """The CasADi rollouts replay evaluate()'s references, starts and noise: same cost, exact gradient."""
    from gptrack_ctrl.cli import paper_problem
    from gptrack_ctrl.lq import design_lq_tracker
    from gptrack_ctrl.policies import LinearPolicy, NestedSaturatedPolicy, QuadraticPolicy, SaturatedLinearPolicy
    from gptrack_ctrl.regulator import LearnedTracker, nested_inner
    from gptrack_ctrl.simulate import evaluate

    plant, reference, _ = paper_problem("cartpole")
    Hr, T, n = 2, 25, 3
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), Hr, Q=np.outer(c, c), R=3e-3, reference=reference, horizon=20,
                           u_max=plant.u_max)
    theta = LinearPolicy.from_lq(lq).params
    inner = nested_inner(plant, plant.n + Hr)
    if kind == "saturated":
        theta = SaturatedLinearPolicy.from_lq(lq).params
    if kind == "nested-saturated":  # an inner bound of 1 N, active on part of the rollouts
        theta = NestedSaturatedPolicy.from_linear(SaturatedLinearPolicy.from_lq(lq), inner, c=1.0).params
    if kind == "quadratic":
        theta = QuadraticPolicy.from_linear(LinearPolicy.from_lq(lq)).params
        theta = theta + 0.02 * np.random.default_rng(0).standard_normal(theta.size)
    policy = ceiling.as_policy(kind, theta, plant.n + Hr, plant.u_max, inner)
    table = evaluate([LearnedTracker(policy, n=plant.n, p=1, Hr=Hr, dt=plant.dt)], plant, reference, n, T,
                     np.random.default_rng(3))
    rollouts = ceiling.draw_rollouts(plant, reference, n, T, Hr, np.random.default_rng(3))
    f, n_theta = ceiling.rollout_objective(plant, reference.S, kind, Hr, rollouts)
    assert n_theta == theta.size
    J, g = (np.asarray(a, dtype=float).ravel() for a in f(theta))
    assert J[0] == pytest.approx(table.mean[0], rel=1e-6)  # summation order differs
    q = plant.n + Hr
    checked = (0, 2, plant.n, n_theta - 1) + {"quadratic": (q, q + 4, n_theta - 2),
                                               "nested-saturated": (q, n_theta - 2)}.get(kind, ())
    for i in checked:
        e = np.zeros(n_theta)
        e[i] = 1e-6
        fd = (float(f(theta + e)[0]) - float(f(theta - e)[0])) / 2e-6
        assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_policy_ceiling_treats_a_dropped_pole_as_absorbing_at_cost_one(ceiling):
    from gptrack_ctrl.cli import paper_problem

    plant, reference, _ = paper_problem("cartpole")
    rollouts = ceiling.draw_rollouts(plant, reference, 1, 10, 1, np.random.default_rng(0))
    rollouts[0]["x0"] = np.array([0.0, 0.0, 2.0, 0.0])  # already down
    f, n_theta = ceiling.rollout_objective(plant, reference.S, "linear", 1, rollouts)
    J, g = f(np.ones(n_theta))
    assert float(J) == 1.0 and np.all(np.asarray(g) == 0)


def test_policy_ceiling_runs_end_to_end_at_a_tiny_size_and_reuses_finished_runs(ceiling, tmp_path, capsys):
    argv = ["--Hr", "1", "--n-train", "2", "--train-seconds", "1.5", "--seconds", "1.5", "--n-eval", "2",
            "--maxiter", "3", "--out", str(tmp_path)]
    assert ceiling.main(argv) == 0
    lines = (tmp_path / "records.jsonl").read_text().splitlines()
    table = (tmp_path / "policy_ceiling_2.md").read_text()
    assert len(lines) == 1 and "| 1 | linear |" in table
    assert ceiling.main(argv) == 0  # same settings: nothing is run again
    assert len((tmp_path / "records.jsonl").read_text().splitlines()) == 1
    assert ceiling.main(argv[:-2] + ["--maxiter", "2", "--out", str(tmp_path)]) == 0  # other settings: a new run
    assert len((tmp_path / "records.jsonl").read_text().splitlines()) == 2
    assert ceiling.main(argv + ["--angle-weight", "1"]) == 0  # the near-fall penalty is a setting too
    assert len((tmp_path / "records.jsonl").read_text().splitlines()) == 3
    assert "| 1 | linear |" in (tmp_path / "policy_ceiling_2_angle1at0.6.md").read_text()
    assert ceiling.main(argv + ["--n-train-steps", "1"]) == 0  # so are the large-step training rollouts
    first, record = (json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()[::3])
    assert record["n_train_steps"] == 1 and first["n_train"] == record["n_train"] == 2
    assert record["train_cost_lq"] != first["train_cost_lq"]  # the same LQ start, scored on one more rollout
    assert "| 2 + 1 steps |" in (tmp_path / "policy_ceiling_2_steps1.md").read_text()


def test_policy_ceiling_near_fall_penalty_is_the_hinge_on_the_evaluated_angles(ceiling):
    from gptrack_ctrl.cli import paper_problem
    from gptrack_ctrl.lq import design_lq_tracker
    from gptrack_ctrl.policies import LinearPolicy
    from gptrack_ctrl.regulator import LearnedTracker
    from gptrack_ctrl.simulate import evaluate

    plant, reference, _ = paper_problem("cartpole")
    Hr, T, n, weight, margin = 1, 30, 2, 3.0, 0.02
    c = plant.tracking_output
    lq = design_lq_tracker(plant.linearize(), Hr, Q=np.outer(c, c), R=3e-3, reference=reference, horizon=20,
                           u_max=plant.u_max)
    theta = LinearPolicy.from_lq(lq).params
    tracker = LearnedTracker(ceiling.as_policy("linear", theta, plant.n + Hr, plant.u_max), n=plant.n, p=1, Hr=Hr,
                             dt=plant.dt)
    table = evaluate({"searched": tracker}, plant, reference.stationary(), n, T, np.random.default_rng(5),
                     keep_trajectories=True)
    tilt = np.abs(np.concatenate([tr.x[:-1, list(plant.angle_indices)] for tr in table.trajectories["searched"]]))
    penalty = weight * np.mean(np.sum(np.maximum(tilt - margin, 0) ** 2, axis=1))
    assert penalty > 1e-4 and not table.fell.any()
    rollouts = ceiling.draw_rollouts(plant, reference.stationary(), n, T, Hr, np.random.default_rng(5))
    plain, _ = ceiling.rollout_objective(plant, reference.S, "linear", Hr, rollouts)
    warned, _ = ceiling.rollout_objective(plant, reference.S, "linear", Hr, rollouts, margin, weight)
    assert float(warned(theta)[0]) - float(plain(theta)[0]) == pytest.approx(penalty, rel=1e-6)
    with pytest.raises(ValueError, match="angle_margin"):
        ceiling.rollout_objective(plant, reference.S, "linear", Hr, rollouts, 2.0, weight)


def test_output_feedback_runs_end_to_end_at_a_tiny_size_and_scores_each_pair_against_itself(tmp_path):
    output_feedback = import_baseline("output_feedback")
    assert output_feedback.main(["--no-learned", "--n-eval", "2", "--seconds", "1.5", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "output_feedback_cartpole.json").read_text())
    pairs = [r["pair"] for r in result["rows"]]
    assert pairs[:2] == ["LQ + KF", "LQ + UKF"] and len(pairs) == 4
    assert pairs[2].startswith("LQ re-tuned (R=") and pairs[2].endswith(") + KF") and pairs[3].endswith(") + UKF")
    best = result["rows"][0]["full_state"]
    assert result["rows"][1]["full_state"] == best  # the same full-state tracker
    for r in result["rows"]:
        assert r["ratio"] == pytest.approx(r["output_feedback"] / r["full_state"], rel=1e-12)
        assert r["vs_best_lq"] == pytest.approx(r["output_feedback"] / best, rel=1e-12)
    kf = result["retuned_R"]["KF"]
    assert kf["process_std"] in output_feedback.KF_PROCESS_STDS and kf["R"] in output_feedback.PROTOCOL[
        "cartpole"]["retune_grid"]
    rank = {ps: (falls > 0, kf["tuning_costs"][ps]) for ps, falls in kf["tuning_falls"].items()}
    assert set(rank) == {str(ps) for ps in output_feedback.KF_PROCESS_STDS}
    assert rank[str(kf["process_std"])] == min(rank.values())  # no fall first, then the lowest cost
    assert "| / best LQ |" in (tmp_path / "output_feedback_cartpole.md").read_text()


def test_other_plants_summary_ratios_skip_the_references_where_either_controller_fell(tmp_path):
    other = import_baseline("other_plants")
    plant, reference = other.problem(other.PLANTS["long pole"])
    assert plant.l == 0.8 and np.isclose(reference.stationary_cov()[0, 0], 0.8**2)  # the paper's law for the plant
    lq = {"kind": "lq", "plant": "long pole", "Hr": 2, "R": 1e-3, "mean": 0.4, "costs": [0.2, 0.2, 0.8],
          "fell": [False, False, True], "falls": 1, "stationary_falls": 2, "stationary_costs": [0.9, 0.9, 0.1]}
    learned = [{"kind": "learned", "plant": "long pole", "Hr": 2, "seed": s, "mean": m, "costs": c, "fell": f,
                "falls": sum(f), "stationary_falls": 0, "fit_s": 10.0}
               for s, m, c, f in ((0, 0.2, [0.1, 0.3, 0.2], [False, False, False]),
                                  (1, 0.6, [0.9, 0.1, 0.8], [True, False, False]))]
    md = other.summarise([lq, *learned], {"plants": ["long pole"], "n_eval": 3, "seconds": 3.0}, tmp_path)
    row = next(line for line in md.splitlines() if line.startswith("| long pole |"))
    # per seed 0.5 and 1.5 of LQ's mean; where neither fell: seed 0 median(0.5, 1.5) = 1.0, seed 1 only 0.5
    assert "| 0.50, 1.50 | 1.00 | 1.50 | 1/6 | 0.75 | 2/3, 0/6 |" in row
    assert (tmp_path / "other_plants.md").read_text() == md
    assert md.startswith("## The default learner on other cart-poles")
    other_args = {"plants": ["long pole"], "n_eval": 3, "seconds": 3.0, "learner_options": {"horizon": 3.0}}
    assert other.summarise([lq, *learned], other_args, tmp_path).startswith("## The learner with the options below")
    with pytest.raises(SystemExit):
        other.main(["--seeds", "-1", "--out", str(tmp_path)])


def test_fall_hazard_summary_is_per_plant_and_hr_with_each_policys_seeds_in_order():
    fall_hazard = import_baseline("fall_hazard")

    def result(plant, Hr, controller, seed, falls):  # 2 references x 2 runs, the falls on the first reference
        fell = [i < falls for i in range(4)]
        kind = {"costs": [0.1] * 4, "fell": fell, "fall_rates": [np.mean(fell[:2]), np.mean(fell[2:])]}
        return {"plant": plant, "Hr": Hr, "controller": controller, "seed": seed, "repeats": 2, "rest": kind,
                "steps": kind}

    results = [result("short pole", 7, "nested-saturated", 2, 2), result("heavy pole", 1, "nested-saturated", 2, 2),
               result("heavy pole", 1, "LQ H=20", None, 0), result("heavy pole", 1, "nested-saturated", 0, 0),
               result("heavy pole", 1, "nested-saturated", 1, 1)]
    rows = [line for line in fall_hazard.summary(results).splitlines() if line.startswith("| ") and "pole" in line]
    assert [row.split(" | ")[:4] for row in rows] == [["| short pole", "7", "nested-saturated", "2"],
                                                      ["| heavy pole", "1", "LQ H=20", "-"],
                                                      ["| heavy pole", "1", "nested-saturated", "0, 1, 2"]]
    assert " | 3/12 (0 + 1 + 2) | 1 | 0.50 (no. 0) | " in rows[2]  # the rate pooled over the seeds


def test_other_plants_runs_end_to_end_at_a_tiny_size_and_resumes(tmp_path, capsys):
    other = import_baseline("other_plants")
    argv = ["--plants", "heavy pole", "--Hr", "1", "--seeds", "0", "--iterations", "1", "--n-eval", "2",
            "--seconds", "3", "--jobs", "1", "--learner-options",
            '{"horizon": 0.6, "opt_maxiter": 3, "initial_seconds": 1.5, "initial_episodes": 2}', "--out", str(tmp_path)]
    assert other.main(argv) == 0
    records = [json.loads(line) for line in (tmp_path / "records.jsonl").read_text().splitlines()]
    assert sorted(r["kind"] for r in records) == ["learned", "lq"] and {r["plant"] for r in records} == {"heavy pole"}
    assert all(len(r["costs"]) == len(r["stationary_costs"]) == 2 and sum(r["fell"]) == r["falls"] for r in records)
    assert "| heavy pole | 1 |" in (tmp_path / "other_plants.md").read_text()
    assert other.main(argv + ["--resume"]) == 0
    assert "(2 already in" in capsys.readouterr().out
    assert (tmp_path / "records.jsonl").read_text().count("\n") == 2
    # fall_hazard.py reruns each tracker on its own plant: the first runs reproduce the records
    fall_hazard = import_baseline("fall_hazard")
    assert fall_hazard.main(["--figure7", str(tmp_path), "--repeats", "2", "--jobs", "1"]) == 0
    assert "warning" not in capsys.readouterr().out
    results = [json.loads(line) for line in (tmp_path / "hazard" / "hazard.jsonl").read_text().splitlines()]
    assert sorted((r["plant"], r["controller"]) for r in results) == [("heavy pole", "LQ H=20"),
                                                                       ("heavy pole", "nested-saturated")]
    for r in results:
        record = next(x for x in records if x["kind"] == ("lq" if r["controller"] == "LQ H=20" else "learned"))
        assert r["rest"]["reproduces_record"] and r["steps"]["reproduces_record"]
        np.testing.assert_array_equal(r["rest"]["costs"][::2], record["costs"])
    table = (tmp_path / "hazard" / "hazard.md").read_text()
    assert "| heavy pole | 1 | LQ H=20 | - |" in table and "| heavy pole | 1 | nested-saturated | 0 |" in table


@pytest.mark.parametrize(("name", "argv", "message"), [
    ("figure7", ["--seeds", "-1"], "argument --seeds: must be >= 0, got -1"),
    ("figure7", ["--seconds", "0"], "argument --seconds: must be a positive number"),
    ("figure8", ["--jobs", "0"], "argument --jobs: must be >= 1, got 0"),
    ("ablation", ["--Hr", "0"], "argument --Hr: must be >= 1, got 0"),
    ("lq_sweep", ["--grid", "-4", "0", "0"], "--grid needs LOG10_MIN < LOG10_MAX and a whole N >= 1"),
    ("fit_time", ["--learner-options", '{"bogus": 1}'], "rejected by SelfTuningRegulator"),
    ("other_plants", ["--learner-options", '{"bogus": 1}'], "rejected by SelfTuningRegulator on the"),
    ("sparse_quality", ["--models", "random:abc"], "argument --models: must be 'exact' or"),
])
def test_bad_arguments_are_usage_errors_before_any_work(name, argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        import_baseline(name).main([*argv, "--out", str(out)] if name not in ("lq_sweep", "sparse_quality") else argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists()  # nothing written


def test_replot_without_a_summary_is_a_usage_error(tmp_path, capsys):
    for name in ("figure7", "figure8"):
        with pytest.raises(SystemExit):
            import_baseline(name).main(["--replot", "--out", str(tmp_path)])
        assert f"--replot needs {tmp_path / (name + '.json')}" in capsys.readouterr().err


def test_policy_ceiling_reads_the_figure7_records_from_the_folder_or_the_file(tmp_path):
    ceiling = import_baseline("policy_ceiling")
    records = [{"kind": "lq", "controller": "LQ H=20", "Hr": 2, "mean": 0.2},
               {"kind": "learned", "controller": "nested-saturated", "Hr": 2, "mean": 0.18, "options": {}}]
    (tmp_path / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    expected = {(2, "nested-saturated"): [pytest.approx(0.9)]}
    assert ceiling.figure7_ratios(tmp_path) == expected == ceiling.figure7_ratios(tmp_path / "records.jsonl")
