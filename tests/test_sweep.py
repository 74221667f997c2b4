"""agents.sweep: one run per seed, each resumable, a summary of the seeds; locally and on Ray."""

import json

import pytest

from agents import sweep

TINY_DQN = ["--total-steps", "200", "--n-envs", "1", "--learning-starts", "50", "--batch-size", "16",
            "--buffer-size", "500", "--checkpoint-every", "100", "--eval-every", "200", "--eval-episodes", "1"]


def sessions(run_dir):
    return (run_dir / "sessions.csv").read_text().splitlines()


@pytest.mark.slow
def test_local_sweep_trains_each_seed_and_resumes_when_resubmitted(tmp_path):
    out = tmp_path / "sweep"
    sweep.main(["--algorithm", "dqn", "--seeds", "3", "4", "--out-dir", str(out), "--", *TINY_DQN])
    for seed in (3, 4):
        run = out / f"dqn_s{seed}"
        assert (run / "final_model.zip").exists() and len(sessions(run)) == 1
        assert json.loads((run / "config.json").read_text())["seed"] == seed
    table = (out / "sweep.md").read_text()
    assert "| 3 | 0 | 200 |" in table and "| 4 | 0 | 200 |" in table and "Overall over 2 seeds" in table
    # resubmitted with a larger budget: each run continues from its checkpoint (a second session)
    sweep.main(["--algorithm", "dqn", "--seeds", "3", "4", "--out-dir", str(out), "--",
                *[a if a != "200" else "300" for a in TINY_DQN]])
    for seed in (3, 4):
        assert len(sessions(out / f"dqn_s{seed}")) == 2
        assert int(sessions(out / f"dqn_s{seed}")[-1].split(",")[1]) >= 300


@pytest.mark.slow
def test_failed_runs_are_reported_with_their_exit_status(tmp_path):
    with pytest.raises(SystemExit, match="2 run\\(s\\) failed"):
        sweep.main(["--algorithm", "dqn", "--seeds", "0", "1", "--out-dir", str(tmp_path), "--", *TINY_DQN,
                    "--n-envs", "0"])  # a usage error of the training CLI: exit status 2
    table = (tmp_path / "sweep.md").read_text()
    assert "| 0 | 2 | 0 |" in table and "| 1 | 2 | 0 |" in table


def test_sweep_arguments_are_checked():
    with pytest.raises(SystemExit):
        sweep.main(["--algorithm", "dqn", "--seeds", "1", "1"])
    with pytest.raises(SystemExit):
        sweep.main(["--algorithm", "ppo", "--seeds", "1"])


def test_ray_sweep_runs_each_seed_as_a_task(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    sweep.main(["--algorithm", "dqn", "--seeds", "5", "--backend", "ray", "--jobs", "1", "--out-dir", str(out),
                "--", *TINY_DQN])
    assert (out / "dqn_s5" / "final_model.zip").exists() and "| 5 | 0 | 200 |" in (out / "sweep.md").read_text()
