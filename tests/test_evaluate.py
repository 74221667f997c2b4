import json

import numpy as np
import pytest

from benchmarks.evaluate import Job, control_metrics, episode_seed, main, run_job, summarise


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
    log.write_text(lines[0] + "\n")  # as if interrupted after the first episode
    main(args)
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(r["episode"] for r in records) == [0, 1]
    assert json.loads(lines[1]) == records[1]  # the redone episode is the same (deterministic)
    assert (tmp_path / "table.md").exists() and (tmp_path / "episodes.csv").exists()
