import json

import numpy as np
import pytest

from benchmarks.evaluate import (Job, control_metrics, episode_seed, main, parse_cost, read_log, run_job, summarise,
                                 sweep_table, timing_table)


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
    assert "| overall | MPPI | 1 |" in table and "| merge | Prior | 1 |" in table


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
    assert "| MPPI | 1 | 100.0 | 0.0 | 50.0 | 100.0 |" in table and "| Prior | 1 |  |  | 100.0 | 100.0 |" in table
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
    monkeypatch.setattr(evaluate, "load_models", lambda args: {"prior": Idle()})
    main(args)
    rows = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted((r["method"], r["cost"]) for r in rows) == [("MPPI", "linear:1"), ("MPPI", "saturated:10"),
                                                                ("Prior", "-")]
    assert "Table II" in (tmp_path / "table.md").read_text()
