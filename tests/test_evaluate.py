import argparse
import json

import numpy as np
import pytest

from agents.planning.setup import OURS, PAPER
from benchmarks.episodes import Job, control_metrics, episode_seed, load_models, parse_cost, run_job
from benchmarks.evaluate import main
from benchmarks.records import read_log, report_header
from benchmarks.tables import collapsed_priors, labelled, model_table, summarise, sweep_table, timing_table


def test_control_metrics_on_hand_made_sequences():
    assert control_metrics(np.zeros((5, 2))) == (0.0, 0.0)
    effort, comfort = control_metrics(np.array([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.5]]))
    assert effort == pytest.approx((1 + 1 + 1.25) / 3)
    # differences from u_{-1} = 0: (1, 0), (0, 0), (-2, 0.5)
    assert comfort == pytest.approx((1 + 0 + 4.25) / 3)
    assert control_metrics(np.zeros((0, 2))) == (0.0, 0.0)


def test_same_seed_same_initial_scene_for_every_method():
    class Idle:  # a stand-in prior: always IDLE
        def predict(self, obs, deterministic=True):
            return np.array(1), None

    seed = episode_seed(300, "merge", 4)
    assert seed == 300 + 1000 * 1 + 4
    records = [run_job(Job(m, "merge", 4, seed), {"prior": Idle()}) for m in ("MPPI", "Prior")]
    assert records[0]["initial_ego_state"] == records[1]["initial_ego_state"]
    assert records[0]["manoeuvre"] == records[1]["manoeuvre"]
    table = summarise(records)
    assert "| overall | MPPI | 1 | 1 |" in table and "| merge | Prior | 1 | 1 |" in table


def test_evaluation_resumes_after_an_interruption(tmp_path):
    args = ["--methods", "MPPI", "--scenarios", "straight", "--episodes", "2", "--workers", "1",
            "--out", str(tmp_path)]
    main(args)
    log = tmp_path / "episodes.jsonl"
    lines = log.read_text().splitlines()
    assert len(lines) == 2
    log.write_text(lines[0] + "\n" + lines[0] + "\n")  # interrupted after the first episode, logged twice
    assert len(read_log(log)) == 1
    main(args)
    records = read_log(log)
    assert sorted(r["episode"] for r in records) == [0, 1]
    redone, original = records[1], json.loads(lines[1])
    assert len(redone.pop("step_ms")) == len(original.pop("step_ms"))  # timings differ, the episode does not
    assert redone == original  # the redone episode is the same (deterministic)
    assert (tmp_path / "table.md").exists() and (tmp_path / "episodes.csv").exists()
    sessions = (tmp_path / "sessions.jsonl").read_text().splitlines()
    assert [json.loads(s)["episodes_run"] for s in sessions] == [2, 1]
    assert "2 invocation(s)" in (tmp_path / "table.md").read_text()
    (tmp_path / "NOTES.md").write_text("Merged by hand.\n")
    main(args)
    assert "Merged by hand." in (tmp_path / "table.md").read_text()


def test_terminal_cost_settings_and_the_sweep_table():
    assert parse_cost("saturated:5").terminal == "saturated" and parse_cost("saturated:5").w_terminal == 5.0
    with pytest.raises(ValueError, match="form:w_term"):
        parse_cost("quadratic:1")
    base = {"scenario": "merge", "episode": 0, "step_ms": [1.0, 3.0]}
    records = [{**base, "method": "MPPI", "cost": "linear:1", "success": True},
               {**base, "method": "MPPI", "cost": "linear:5", "success": False},
               {**base, "method": "Prior", "cost": "-", "success": True}]
    records.append({**base, "episode": 1, "method": "MPPI", "cost": "linear:1", "success": False})  # unpaired
    records.append({**base, "episode": 1, "method": "Prior", "cost": "-", "success": False})
    table = sweep_table(records)
    assert "| MPPI | 1 | 1 | 100.0 | 0.0 | 50.0 | 100.0 | 0.0 |" in table  # one episode: no noise, no bias
    assert "| Prior | 1 | 1 |  |  | 100.0 | 100.0 |  |" in table
    assert sweep_table(records[:1]) == ""  # one setting: no sweep
    assert "| MPPI | 4 | 2.00 ± 1.00 |" in timing_table(records)  # linear:1 only


def test_a_sweep_runs_every_setting_for_the_planning_methods_only(tmp_path, monkeypatch):
    class Idle:
        def predict(self, obs, deterministic=True):
            return np.array(1), None

    from benchmarks import evaluate

    records = [run_job(Job("MPPI", "straight", 0, 11, c), {}) for c in ("linear:1", "saturated:10")]
    assert {r["cost"] for r in records} == {"linear:1", "saturated:10"}
    assert records[0]["path"][0] != records[0]["path"][-1] and len(records[0]["step_ms"]) == records[0]["steps"]
    args = ["--methods", "MPPI", "Prior", "--scenarios", "straight", "--episodes", "1", "--workers", "1",
            "--costs", "linear:1", "saturated:10", "--prior", "unused", "--out", str(tmp_path)]
    monkeypatch.setattr(evaluate, "load_models", lambda args: {"prior": Idle(), "by_path": {"unused": Idle()}})
    main(args)
    rows = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted((r["method"], r["cost"]) for r in rows) == [("MPPI", "linear:1"), ("MPPI", "saturated:10"),
                                                                ("Prior", "-")]
    assert "Table II" in (tmp_path / "table.md").read_text()


class Constant:  # a stand-in prior: always the same meta-action
    def __init__(self, action):
        self.action = action

    def predict(self, obs, deterministic=True):
        return np.array(self.action), None


def record(method, model, success, episode=0, cost="-", scenario="merge", **extra):
    return {"method": method, "model": model, "scenario": scenario, "episode": episode, "cost": cost,
            "success": success, "effort": 1.0 if success else 3.0, "comfort": 0.5, "step_ms": [1.0], **extra}


def test_several_models_give_success_over_models_and_effort_over_episodes():
    records = [record("Prior", "a.zip", True, 0), record("Prior", "a.zip", True, 1),
               record("Prior", "b.zip", False, 0), record("Prior", "b.zip", False, 1),
               record("MPPI", "", True, 0, "linear:1"), record("MPPI", "", False, 1, "linear:1")]
    table = summarise(records)
    # success per model 100 % and 0 %: mean 50, sample std over models 70.7; effort over the four
    # episodes 1, 1, 3, 3: 2 ± 1.15 (over models it would be ± 1.41)
    assert "| overall | Prior | 2 | 4 | 50.0 ± 70.7 | 2.00 ± 1.15 | 0.50 ± 0.00 |" in table
    # one "model" (MPPI has none): no success ±, but an effort ± over its episodes 1 and 3
    assert "| overall | MPPI | 1 | 2 | 50.0 | 2.00 ± 1.41 | 0.50 ± 0.00 |" in table


def test_the_fhp_rule_splits_off_the_collapsed_priors():
    validation = ([record("Prior", "a", s) for s in (True, True, True, False, False)]  # 60 %
                  + [record("Prior", "b", s) for s in (True, False, False, False, False)]  # 20 % < 0.5 x 60
                  + [record("Prior", "c", s) for s in (True, True, False, False, False)])  # 40 %: kept
    assert collapsed_priors(validation) == {"b"}
    assert collapsed_priors(validation, ratio=0.8) == {"b", "c"}
    assert collapsed_priors(validation[:5]) == set()  # one prior: nothing to compare against
    records = [record(m, k, True) for m in ("Prior", "HOLO-MPPI") for k in "abc"] + [record("SAC", "s", False)]
    rows = labelled(records, {"b"})
    assert [r["method"] for r in rows] == ["Prior", "FHP", "Prior", "HOLO-MPPI", "FHP+MPPI", "HOLO-MPPI", "SAC"]
    assert records[1]["method"] == "Prior"  # the records themselves are left alone
    table = summarise(rows)
    assert table.index("| Prior | 2 |") < table.index("| FHP | 1 |") < table.index("| FHP+MPPI | 1 |") \
        < table.index("| HOLO-MPPI | 2 |")
    models = model_table([{**r, "cost": "linear:1"} if r["method"] == "HOLO-MPPI" else r for r in records],
                         validation, {"b"})
    assert "| model | validation success (%) | rows | SAC | Prior | HOLO-MPPI |" in models
    assert "| `b` | 20.0 | FHP, FHP+MPPI (collapsed) |  | 100.0 | 100.0 |" in models
    assert "| `s` |  |  | 0.0 |  |  |" in models


def test_the_sweep_table_over_several_models():
    records = [record("HOLO-MPPI", "a", s, 0, c) for c, s in (("linear:1", True), ("linear:5", False))]
    records += [record("HOLO-MPPI", "b", s, 0, c) for c, s in (("linear:1", False), ("linear:5", False))]
    table = sweep_table(records)
    # a: 100 / 0 (mean 50, best 100); b: 0 / 0 (mean 0, best 0)
    assert "| HOLO-MPPI | 2 | 2 | 50.0 | 0.0 | 25.0 ± 35.4 | 50.0 ± 70.7 | 0.0 |" in table
    # a third model at one setting only, or at other settings, is not part of the sweep
    table = sweep_table(records + [record("HOLO-MPPI", "c", True, 0, "linear:1")])
    assert "| HOLO-MPPI | 2 | 2 | 50.0 | 0.0 | 25.0 ± 35.4 | 50.0 ± 70.7 | 0.0 |" in table
    other = [record("HOLO-MPPI", "d", True, 0, c) for c in ("linear:1", "saturated:5")]
    assert "| HOLO-MPPI | 2 | 2 | 50.0 | 0.0 |  | 25.0 ± 35.4 | 50.0 ± 70.7 | 0.0 |" in sweep_table(records + other)


def test_several_priors_run_validation_first_and_every_model(tmp_path, monkeypatch):
    from benchmarks import evaluate

    priors = {"idle.zip": Constant(1), "slower.zip": Constant(2)}
    monkeypatch.setattr(evaluate, "load_models", lambda args: {"prior": priors["idle.zip"], "by_path": priors,
                                                                "family": {"idle.zip": "DAgger"}})
    args = ["--methods", "MPPI", "Prior", "--scenarios", "straight", "--episodes", "1", "--workers", "1",
            "--validation-episodes", "2", "--prior", *priors, "--out", str(tmp_path)]
    main(args)
    validation = read_log(tmp_path / "validation.jsonl")
    assert sorted((r["model"], r["seed"]) for r in validation) == [(k, 100_000 + i) for k in priors for i in (0, 1)]
    episodes = read_log(tmp_path / "episodes.jsonl")
    assert sorted((r["method"], r["model"]) for r in episodes) == [("MPPI", ""), ("Prior", "idle.zip"),
                                                                    ("Prior", "slower.zip")]
    assert len({tuple(r["initial_ego_state"]) for r in episodes}) == 1  # paired across methods and models
    idle, slower = (next(r["path"][-1] for r in episodes if r["model"] == k) for k in priors)
    assert idle != slower  # each prior drove its own episodes
    assert {r["model"]: r["family"] for r in episodes} == {"": "", "idle.zip": "DAgger", "slower.zip": ""}
    table = (tmp_path / "table.md").read_text()
    assert "Every model (FHP rule" in table and "`slower.zip`" in table
    assert "| straight | Prior (DAgger) |" in table and "| straight | Prior |" in table  # rows by family
    main(args)  # nothing left to run: no new session
    assert len((tmp_path / "sessions.jsonl").read_text().splitlines()) == 1
    assert json.loads((tmp_path / "sessions.jsonl").read_text())["validation_episodes_run"] == 4


def test_bad_model_and_seed_options_are_refused(tmp_path):
    with pytest.raises(SystemExit):
        main(["--methods", "Prior", "--prior", "a.zip", "a.zip", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["--methods", "Prior", "--prior", "a.zip", "./a.zip", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["--methods", "Prior", "--prior", "a.zip", "b.zip", "--validation-seed", "201000", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["--methods", "MPPI", "--episodes", "1001", "--out", str(tmp_path)])


def test_a_bad_device_or_a_folder_for_the_report_is_refused_before_any_episode(tmp_path, capsys):
    for extra, message in ((["--device", "tpu"], "not a torch device"), (["--device", "meta"], "run on cpu or cuda"),
                           (["--report", str(tmp_path)], "is a folder")):
        with pytest.raises(SystemExit) as stop:
            main(["--methods", "MPPI", "--episodes", "1", "--out", str(tmp_path / "run"), *extra])
        assert stop.value.code == 2 and message in capsys.readouterr().err
        assert not (tmp_path / "run" / "episodes.jsonl").exists()


def test_methods_that_would_all_be_skipped_are_an_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:  # no --prior: nothing would run
        main(["--methods", "HOLO-MPPI", "Prior", "--episodes", "1", "--out", str(tmp_path)])
    assert stop.value.code == 2 and "need a model: pass --prior" in capsys.readouterr().err
    assert not (tmp_path / "episodes.jsonl").exists()


def _mppi(tmp_path, *flags, scenario="straight", episodes="1"):
    main(["--methods", "MPPI", "--scenarios", scenario, "--episodes", episodes, "--workers", "1", *flags,
          "--out", str(tmp_path)])
    return read_log(tmp_path / "episodes.jsonl")


def test_the_setup_and_its_overrides_reach_the_planner_and_are_recorded(tmp_path):
    # without noise every sample is vanilla MPPI's nominal, the shifted previous plan from zero: it never moves
    record = _mppi(tmp_path, "--setup", "paper", "--set", "mppi.noise_std=0,0")[0]
    assert record["effort"] == 0.0 and record["setup"] == "paper, mppi.noise_std=0,0"
    session = json.loads((tmp_path / "sessions.jsonl").read_text().splitlines()[0])
    assert session["setup_settings"] == {"mppi.noise_std": [0.0, 0.0]}
    assert session["setup_digest"] == PAPER.with_overrides(["mppi.noise_std=0,0"]).digest == record["settings"]
    assert "planner setup paper, mppi.noise_std=0,0" in report_header(tmp_path)
    assert "| straight | MPPI, paper, mppi.noise_std=0,0 |" in (tmp_path / "table.md").read_text()
    models = load_models(argparse.Namespace(setup="paper", set=["mppi.brake_levels=1,0.5"]))
    assert models["setup"].mppi.brake_levels == (1.0, 0.5)
    assert load_models(argparse.Namespace())["setup"] == OURS  # the default
    for bad in (["--set", "mppi.nope=1"], ["--set", "mppi.noise_std=-0.5,0.1"], ["--set", "rate_weight"],
                ["--set", "mppi.meta_action_samples=LEFT"], ["--setup", "mine"], ["--traffic-profile", "rush"]):
        with pytest.raises(SystemExit):
            main(["--methods", "MPPI", *bad, "--out", str(tmp_path / "bad")])


def test_runs_with_other_settings_into_one_out_are_kept_apart_never_mixed(tmp_path):
    """The settings digest is in the resume key: a run with other settings into a finished run's --out
    runs its own episodes (not skipped as done), and the table gives each its own row."""
    first = _mppi(tmp_path, "--setup", "paper")
    both = _mppi(tmp_path, "--setup", "paper", "--set", "mppi.brake_levels=1.0")
    assert len(first) == 1 and len(both) == 2 and len({r["settings"] for r in both}) == 2
    _mppi(tmp_path, "--setup", "paper")  # resumes: nothing left to run
    assert len((tmp_path / "sessions.jsonl").read_text().splitlines()) == 2
    table = (tmp_path / "table.md").read_text()
    assert "| straight | MPPI, paper |" in table and "| straight | MPPI, paper, mppi.brake_levels=1.0 |" in table
    other_env = _mppi(tmp_path, "--setup", "paper", "--simulation-frequency", "5")  # an env option too
    assert len(other_env) == 3 and len({r["settings"] for r in other_env}) == 3


def test_a_preset_and_the_same_settings_as_overrides_give_identical_records(tmp_path):
    """"ours" by name and the paper's setup with every extension of ours set by hand drive the same
    episode control for control, under the same digest."""
    overrides = OURS.overrides()
    named = _mppi(tmp_path / "named", "--setup", "ours", scenario="intersection")[0]
    by_hand = _mppi(tmp_path / "by_hand", "--setup", "paper", "--set", *overrides, scenario="intersection")[0]
    assert named["settings"] == by_hand["settings"] == OURS.digest
    for key in ("path", "effort", "comfort", "steps", "success"):
        assert named[key] == by_hand[key]
    assert named["setup"] == "ours" and by_hand["setup"].startswith("paper, ")


def test_records_and_reports_write_paths_inside_the_working_directory_relative(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _mppi(tmp_path / "runs" / "x", "--setup", "paper", "--report", str(tmp_path / "report.md"))
    session = json.loads((tmp_path / "runs" / "x" / "sessions.jsonl").read_text())
    assert "--out runs/x" in session["command"] and str(tmp_path) not in session["command"]
    assert str(tmp_path) not in (tmp_path / "report.md").read_text()


def test_the_env_s_g_is_the_paper_s_whatever_the_planner_setup():
    import gymnasium as gym

    from holo_env.meta_actions import MetaActionConfig

    env = gym.make("holo/Straight-v0", action_type="mppi-high", setup="ours")
    env.reset(seed=0)
    state = env.unwrapped.planning_state()
    assert env.unwrapped.config.meta_action == MetaActionConfig() == state.meta_action
    assert env.get_wrapper_attr("refiner").meta_action(state).max_speedup == OURS.g_max_speedup == 2.0
    high = gym.make("holo/Straight-v0", action_type="high")
    assert high.unwrapped.config.meta_action == MetaActionConfig()
    with pytest.raises(ValueError, match="setup"):
        gym.make("holo/Straight-v0", action_type="high", setup="ours")
    env.close()
    high.close()


def test_a_log_from_before_records_named_their_model_is_flagged(tmp_path, capsys, monkeypatch):
    (tmp_path / "episodes.jsonl").write_text(json.dumps(record("Prior", "", True)).replace('"model": "", ', "") + "\n")
    monkeypatch.setattr("benchmarks.evaluate.run_jobs", lambda *a, **k: None)  # the report alone
    main(["--methods", "MPPI", "--episodes", "1", "--scenarios", "straight", "--out", str(tmp_path)])
    assert "Prior episodes that name no model" in capsys.readouterr().err


def test_sampler_seeds_repeat_an_episode_with_other_noise_and_count_as_models(tmp_path):
    main(["--methods", "MPPI", "--scenarios", "straight", "--episodes", "1", "--workers", "1",
          "--sampler-seeds", "0", "3", "--out", str(tmp_path)])
    records = read_log(tmp_path / "episodes.jsonl")
    assert sorted(r["sampler_seed"] for r in records) == [0, 3]
    first, moved = sorted(records, key=lambda r: r["sampler_seed"])
    assert first["initial_ego_state"] == moved["initial_ego_state"]  # the same episode ...
    assert first["effort"] != moved["effort"]  # ... driven with other sampling noise
    # offset 0 is the run without the option: the same episode, control for control
    main(["--methods", "MPPI", "--scenarios", "straight", "--episodes", "1", "--workers", "1",
          "--out", str(tmp_path / "plain")])
    plain = read_log(tmp_path / "plain" / "episodes.jsonl")[0]
    assert (plain["effort"], plain["steps"], plain["path"]) == (first["effort"], first["steps"], first["path"])
    assert json.loads((tmp_path / "sessions.jsonl").read_text())["sampler_seeds"] == [0, 3]
    main(["--methods", "MPPI", "--scenarios", "straight", "--episodes", "1", "--workers", "1",
          "--sampler-seeds", "0", "3", "--out", str(tmp_path)])  # resumes: nothing left to run
    assert len((tmp_path / "sessions.jsonl").read_text().splitlines()) == 1
    with pytest.raises(SystemExit):
        main(["--methods", "MPPI", "--sampler-seeds", "1", "1", "--out", str(tmp_path / "bad")])
    # in the table each offset is a model of vanilla MPPI: success ± over the runs
    table = summarise([record("MPPI", "", True, 0, "linear:1"), record("MPPI", "", True, 1, "linear:1"),
                       record("MPPI", "", False, 0, "linear:1", sampler_seed=1),
                       record("MPPI", "", False, 1, "linear:1", sampler_seed=1)])
    assert "| overall | MPPI | 2 | 4 | 50.0 ± 70.7 |" in table


def test_the_horizon_reaches_the_planner_and_the_prior_s_roll_out():
    import gymnasium as gym

    from agents.holo_mppi import HoloMPPI

    setup = load_models(argparse.Namespace(set=["mppi.horizon=12"]))["setup"]
    assert setup.mppi.horizon == 12

    class Idle:
        action_space = gym.spaces.Discrete(5)

        def predict(self, obs, deterministic=True):
            return np.array(1), None

    env = gym.make("holo/Straight-v0")
    obs, _ = env.reset(seed=0)
    planner = HoloMPPI(Idle(), env, setup=setup)
    planner.predict(obs)  # the prior rolled out through the world model over 12 steps, then refined
    assert planner.refiner.last_prior.shape == (12, 2) and planner.refiner.last_result.plan.shape == (12, 2)
    env.close()


def test_sampler_seeds_repeat_vanilla_mppi_only(tmp_path, monkeypatch):
    """The methods with a learned model vary their models; only vanilla MPPI runs once per offset."""
    ran = []
    monkeypatch.setattr("benchmarks.evaluate.run_jobs", lambda jobs, *a, **k: ran.extend(jobs))
    monkeypatch.setattr("benchmarks.evaluate.load_models", lambda args: {})
    main(["--methods", "MPPI", "Prior", "--prior", "models/prior_bc.zip", "--scenarios", "straight", "--episodes", "2",
          "--sampler-seeds", "0", "1", "2", "--out", str(tmp_path)])
    assert sorted((j.method, j.sampler_seed) for j in ran if j.episode == 0) == [
        ("MPPI", 0), ("MPPI", 1), ("MPPI", 2), ("Prior", 0)]


def test_a_log_from_before_the_named_setups_still_renders(tmp_path, monkeypatch):
    """Records without ``settings`` / ``setup`` and a session that names its settings by the flags of
    then: the report renders them as before (rows without a setup), and a new run into the same
    --out is kept apart from them."""
    old = record("MPPI", "", True, 0, "linear:1:lanes:goal_lane=1:distance=road_forks", scenario="straight")
    (tmp_path / "episodes.jsonl").write_text(json.dumps(old) + "\n")
    (tmp_path / "sessions.jsonl").write_text(json.dumps({
        "command": "python -m benchmarks.evaluate --methods MPPI --brake-levels 1.0 --rate-weight 0.5", "commit": "0abde55",
        "cpu": "Intel", "workers": 1, "methods": ["MPPI"], "episodes_run": 1, "wall_time_s": 6.0,
        "finished": "2026-12-19T18:44:10+00:00", "models": {}, "brake_levels": [1.0], "rate_weight": 0.5}) + "\n")
    monkeypatch.setattr("benchmarks.evaluate.run_jobs", lambda *a, **k: None)  # the report alone
    main(["--methods", "MPPI", "--episodes", "1", "--scenarios", "straight", "--costs", old["cost"], "--out",
          str(tmp_path)])
    table = (tmp_path / "table.md").read_text()
    assert "--brake-levels 1.0 --rate-weight 0.5" in table and "| straight | MPPI | 1 | 1 | 100.0 |" in table
