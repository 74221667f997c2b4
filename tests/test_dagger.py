"""DAgger (``agents.training.train_dagger``) end to end on a tiny budget, resume, and ``--init`` checks."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import pytest

from agents.training import train_dagger
from agents.training.sb3_trainer import TrainConfig, train

TINY = ["--episodes", "4", "--updates", "2", "--batch-size", "64", "--eval-episodes", "1"]


def eval_rows(out):
    with (out / "eval.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_dagger_runs_end_to_end_and_saves_a_prior(tmp_path):
    from stable_baselines3 import DQN

    out = tmp_path / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "2", *TINY])
    rows = eval_rows(out)
    assert [(r["iteration"], r["scenario"]) for r in rows] == [
        (str(i), s) for i in range(2) for s in ("straight", "merge", "roundabout", "intersection")]
    status = json.loads((out / "status.json").read_text())
    first, second = status["history"]
    assert status["iterations_done"] == 2 and status["timesteps"] == second["timesteps"]
    assert first["expert_share"] == 1.0 and 0.0 < second["expert_share"] < 1.0  # beta 1, then 0.5
    assert second["timesteps"] == first["timesteps"] + second["states_this_iteration"]  # aggregated
    assert (out / "learning_curves.png").stat().st_size > 0
    from agents.training.curves import main as curves_main

    curves_main([str(out), str(out), "--out", str(tmp_path / "seeds.png")])  # several seeds overlaid
    assert (tmp_path / "seeds.png").stat().st_size > 0
    model = DQN.load(out / "final_model.zip")
    env = gym.make("holo/Merge-v0", action_type="high")
    obs, _ = env.reset(seed=0)
    assert env.action_space.contains(int(model.predict(obs, deterministic=True)[0]))


@pytest.mark.slow
def test_dagger_resumes_after_an_interruption(tmp_path, monkeypatch):
    out = tmp_path / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", *TINY])
    first_data = (out / "data" / "iteration_0.npz").stat().st_mtime_ns

    calls = {"n": 0}
    real_fit = train_dagger.fit_labels

    def killed_in_iteration_2(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # a kill in the second resumed iteration's training
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(train_dagger, "fit_labels", killed_in_iteration_2)
    with pytest.raises(KeyboardInterrupt):
        train_dagger.main(["--out-dir", str(out), "--iterations", "3", "--resume", *TINY])
    status = json.loads((out / "status.json").read_text())
    assert status["iterations_done"] == 2  # iteration 1 kept; iteration 2 lost, but its data was saved
    assert (out / "data" / "iteration_2.npz").exists()
    iteration_2_data = (out / "data" / "iteration_2.npz").stat().st_mtime_ns

    monkeypatch.setattr(train_dagger, "fit_labels", real_fit)
    train_dagger.main(["--out-dir", str(out), "--iterations", "3", "--resume", *TINY])
    status = json.loads((out / "status.json").read_text())
    assert status["iterations_done"] == 3 and [h["iteration"] for h in status["history"]] == [0, 1, 2]
    assert len(eval_rows(out)) == 3 * 4
    from agents.training.ship import training_sessions

    first, resumed = training_sessions(out)  # which command ran which iterations
    assert first["iterations"] == [0] and "--resume" not in first["command"]
    assert resumed["iterations"] == [1, 2] and "--resume" in resumed["command"]
    # the finished iteration's data and the interrupted one's were reused, not collected again
    assert (out / "data" / "iteration_0.npz").stat().st_mtime_ns == first_data
    assert (out / "data" / "iteration_2.npz").stat().st_mtime_ns == iteration_2_data


@pytest.mark.slow
def test_dagger_fits_other_runs_labelled_states_too(tmp_path):
    """``--extra-data``: another run's states join the aggregated data set; a directory without
    data, or the run's own, fails at once naming it."""
    other, out = tmp_path / "other", tmp_path / "run"
    train_dagger.main(["--out-dir", str(other), "--iterations", "1", "--eval-episodes", "0", *TINY[:-2]])
    extra = json.loads((other / "status.json").read_text())["timesteps"]
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", "--extra-data", str(other), *TINY])
    (entry,) = json.loads((out / "status.json").read_text())["history"]
    assert entry["extra_states"] == extra > 0
    assert entry["timesteps"] == entry["states_this_iteration"] + extra
    from agents.training.dagger_data import data_files

    assert [f.name for f in data_files(f"{other}:0")] == [f.name for f in data_files(str(other))] == ["iteration_0.npz"]
    with pytest.raises(SystemExit, match="no labelled states"):
        data_files(f"{other}:1-3")  # a run of one iteration has no iterations 1-3
    with pytest.raises(SystemExit, match="no labelled states"):
        train_dagger.main(["--out-dir", str(tmp_path / "c"), "--extra-data", str(tmp_path / "empty"), *TINY])
    with pytest.raises(SystemExit, match="own out dir"):
        train_dagger.main(["--out-dir", str(out), "--resume", "--iterations", "2", "--extra-data", str(out), *TINY])


@pytest.mark.slow
def test_dagger_starts_from_an_init_prior_in_the_scenarios_named(tmp_path, monkeypatch):
    """``--init`` with ``--beta-start 0``: the given prior drives iteration 0 (no expert action
    executed) with its own weights; ``--scenarios`` names the roll-outs' scenarios, repeats weigh."""
    import numpy as np
    import torch
    from stable_baselines3 import DQN

    first = tmp_path / "first"
    train_dagger.main(["--out-dir", str(first), "--iterations", "1", "--eval-episodes", "0", *TINY[:-2],
                       "--network.goal-input-scale", "5"])
    monkeypatch.setattr(train_dagger, "fit_labels", lambda *args, **kwargs: [{"loss": 0.0, "accuracy": 0.0}])
    out = tmp_path / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", "--init", str(first / "final_model.zip"),
                       "--beta-start", "0", "--scenarios", "roundabout", "roundabout", "merge", *TINY])
    (entry,) = json.loads((out / "status.json").read_text())["history"]
    assert entry["beta"] == 0.0 and entry["expert_share"] == 0.0
    with np.load(out / "data" / "iteration_0.npz") as data:
        assert data["scenario"].tolist() == [2, 2, 1, 2]  # cycled: roundabout, roundabout, merge, ...
    # not fitted (fit_labels patched out): the saved learner is the --init prior, with its network
    assert json.loads((out / "config.json").read_text())["network"]["goal_input_scale"] == 5.0
    saved, given = (DQN.load(path / "final_model.zip").policy.state_dict() for path in (out, first))
    assert all(torch.equal(saved[k], given[k]) for k in given)
    with pytest.raises(SystemExit, match="--init .*nothing.zip"):
        train_dagger.main(["--out-dir", str(tmp_path / "bad"), "--init", str(tmp_path / "nothing.zip"), *TINY])


@pytest.mark.slow
def test_dagger_mixes_traffic_profiles_and_held_out_types(tmp_path, monkeypatch):
    """``--traffic-profiles default paper``: each cycle through --scenarios drives the next profile
    (recorded per episode), and the held-out evaluation covers every scenario named on every profile."""
    import numpy as np

    monkeypatch.setattr(train_dagger, "fit_labels", lambda *args, **kwargs: [{"loss": 0.0, "accuracy": 0.0}])
    made = []
    real_make = gym.make
    monkeypatch.setattr(train_dagger.gym, "make", lambda *a, **k: made.append((a[0], k.get("traffic_profile")))
                        or real_make(*a, **k))
    out = tmp_path / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", "--scenarios", "merge", "lane_drop",
                       "--traffic-profiles", "default", "paper", *TINY])
    with np.load(out / "data" / "iteration_0.npz") as data:
        assert [train_dagger.ROLLOUT_SCENARIOS[i] for i in data["scenario"]] == ["merge", "lane_drop"] * 2
        assert data["traffic_profile"].tolist() == [0, 0, 1, 1]  # default, default, paper, paper
    assert {("holo/Merge-v0", "default"), ("holo/LaneDrop-v0", "default"),  # the roll-outs' (and evaluation's)
            ("holo/Merge-v0", "paper"), ("holo/LaneDrop-v0", "paper")} <= set(made)
    names = ("straight", "merge", "roundabout", "intersection", "lane_drop")
    assert [r["scenario"] for r in eval_rows(out)] == [*names, *(f"{n}/paper" for n in names)]


def test_dagger_config_rejects_bad_values():
    with pytest.raises(ValueError, match="beta_decay"):
        train_dagger.DaggerConfig(beta_decay=1.5)
    with pytest.raises(ValueError, match="beta_start"):
        train_dagger.DaggerConfig(beta_start=-0.1)
    with pytest.raises(ValueError, match="scenarios"):
        train_dagger.DaggerConfig(scenarios=("roundabout", "highway"))
    with pytest.raises(ValueError, match="traffic_profiles"):
        train_dagger.DaggerConfig(traffic_profiles=("dense",))
    with pytest.raises(ValueError, match="iterations"):
        train_dagger.DaggerConfig(iterations=0)


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory):
    from stable_baselines3 import SAC

    path = tmp_path_factory.mktemp("sac") / "sac.zip"
    SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10, device="cpu").save(path)
    return path


@pytest.mark.parametrize("case", ["missing", "corrupt", "not a prior"])
def test_init_with_a_bad_file_fails_at_once_naming_it(tmp_path, case, sac_zip):
    from agents.model_files import ModelError

    path = {"missing": tmp_path / "nothing.zip", "corrupt": tmp_path / "corrupt.zip", "not a prior": sac_zip}[case]
    if case == "corrupt":
        path.write_bytes(b"PK\x03\x04 truncated")
    config = TrainConfig(n_envs=1, buffer_size=100, batch_size=32, init=str(path), out_dir=str(tmp_path / "dqn"))
    with pytest.raises(ModelError, match=f"--init {path}"):
        train(config, progress_bar=False)
    assert not (tmp_path / "dqn").exists()  # failed before building anything


@pytest.mark.slow
def test_label_accuracy_scores_a_fit_on_held_out_iterations(tmp_path):
    from studies import label_accuracy

    run = tmp_path / "run"
    train_dagger.main(["--out-dir", str(run), "--iterations", "2", "--eval-episodes", "0", *TINY[:-2]])
    history = json.loads((run / "status.json").read_text())["history"]
    out = tmp_path / "accuracy.json"
    label_accuracy.main(["--train", f"{run}:0", "--test", f"{run}:1-1", "--updates", "2", "--batch-size", "64",
                         "--image-features", "0", "--out", str(out)])
    record = json.loads(out.read_text())
    assert record["train_states"] == history[0]["states_this_iteration"]
    assert record["test_states"] == history[1]["states_this_iteration"]
    assert record["network"]["image_features"] == 0 and "--image-features 0" in record["command"]
    assert all(0.0 <= h["test_accuracy"] <= 1.0 for h in record["history"]) and record["history"][-1]["updates"] >= 2
    with pytest.raises(SystemExit, match="no labelled states"):
        label_accuracy.main(["--train", f"{run}:5-6", "--test", str(run)])
    # --init: the first score is the given prior's own, on its network
    from stable_baselines3 import DQN

    label_accuracy.main(["--init", str(run / "final_model.zip"), "--train", f"{run}:0", "--test", f"{run}:1",
                         "--updates", "2", "--batch-size", "64", "--evaluate-every", "1", "--out", str(out)])
    record = json.loads(out.read_text())
    test_obs, test_labels = label_accuracy.load([f"{run}:1"])
    given = label_accuracy.predictions(DQN.load(run / "final_model.zip"), test_obs)
    assert record["history"][0]["updates"] == 0
    assert record["history"][0]["test_accuracy"] == round(float((given == test_labels).mean()), 4)
    assert record["network"]["image_features"] == 64 and record["history"][-1]["updates"] >= 2


@pytest.mark.slow
def test_parallel_collection_gives_the_serial_data_and_both_teachers_labels(tmp_path):
    """``workers=2`` drives the same episodes as one process, to the last bit; ``also_label``
    records the observed-state teacher's label of every state, ``history_frames`` the motion blocks."""
    import numpy as np

    from agents.training.train_dagger import DaggerConfig, collect

    learner = tmp_path / "learner"
    train_dagger.main(["--out-dir", str(learner), "--iterations", "1", "--eval-episodes", "0", *TINY[:-2]])
    config = DaggerConfig(episodes=3, beta_start=0.5, scenarios=("merge", "intersection", "roundabout"),
                          also_label=("observed",), history_frames=3, traffic_profiles=("paper",))
    serial = collect(config, 1, str(learner / "final_model.zip"))
    parallel = collect(DaggerConfig(**{**config.__dict__, "workers": 2}), 1, str(learner / "final_model.zip"))
    assert set(serial) == set(parallel) >= {"label", "label_observed", "motion", "expert_executed"}
    for key in serial:
        np.testing.assert_array_equal(serial[key], parallel[key], err_msg=key)
    n = len(serial["label"])
    assert serial["kinematics"].shape == (n, 10, 7) and serial["motion"].shape == (n, 10, 14)
    assert 0 < serial["expert_executed"].mean() < 1  # the mixture: beta 0.5 ** 1 * 0.5
    assert (serial["label"] != serial["label_observed"]).any()  # two teachers, not one twice


@pytest.mark.slow
def test_a_killed_collection_resumes_after_its_saved_episodes(tmp_path, monkeypatch):
    """The roll-outs of an unfinished iteration are saved every ``SAVE_EVERY``; ``--resume`` drives
    only the rest, and the iteration's data equal an uninterrupted run's."""
    import numpy as np

    monkeypatch.setattr(train_dagger, "SAVE_EVERY", 2)
    args = ["--iterations", "1", "--episodes", "5", "--updates", "1", "--eval-episodes", "0",
            "--scenarios", "straight"]
    whole = tmp_path / "whole"
    train_dagger.main(["--out-dir", str(whole), *args])
    real_episode, driven = train_dagger.EpisodeCollector.episode, []

    def killed_at_the_fifth(self, episode):
        driven.append(episode)
        if episode == 4 and len(driven) == 5:
            raise KeyboardInterrupt
        return real_episode(self, episode)

    monkeypatch.setattr(train_dagger.EpisodeCollector, "episode", killed_at_the_fifth)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train_dagger.main(["--out-dir", str(out), *args])
    assert sorted(p.name for p in (out / "data" / "iteration_0.partial").iterdir()) == ["chunk_0.npz", "chunk_1.npz"]
    train_dagger.main(["--out-dir", str(out), "--resume", *args])
    assert driven == [0, 1, 2, 3, 4, 4]  # episodes 0-3 saved, only 4 driven again
    assert not (out / "data" / "iteration_0.partial").exists()
    with np.load(whole / "data" / "iteration_0.npz") as a, np.load(out / "data" / "iteration_0.npz") as b:
        assert set(a.files) == set(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_a_fit_takes_each_data_sets_labels_of_the_runs_teacher():
    """``teacher_labels``: a set's own labels when its teacher is the run's (sets from before the
    ``teacher`` key are the privileged expert's), the ones recorded beside them otherwise, and a
    one-line refusal naming the set when it has none of that teacher."""
    import numpy as np

    from agents.training.dagger_data import teacher_labels

    old = {"label": np.array([1, 1, 4])}
    both = {"label": np.array([1, 1, 4]), "label_observed": np.array([4, 1, 4])}
    observed = {"label": np.array([0, 1, 2]), "teacher": np.asarray("observed")}
    assert teacher_labels(old, "privileged", "old").tolist() == [1, 1, 4]
    assert teacher_labels(both, "observed", "both").tolist() == [4, 1, 4]
    assert teacher_labels(observed, "observed", "obs").tolist() == [0, 1, 2]
    with pytest.raises(SystemExit, match="runs/x.*privileged teacher's, none of the observed"):
        teacher_labels(old, "observed", "runs/x")
    with pytest.raises(SystemExit, match="observed teacher's, none of the privileged"):
        teacher_labels(observed, "privileged", "obs")


@pytest.mark.slow
def test_the_mixed_teacher_fits_half_of_each_experts_label(tmp_path, monkeypatch):
    """``--teacher mixed``: both experts label every state (the privileged one's executed and saved as
    ``label``), and the fit's targets put half on each; extra data without observed labels is refused."""
    import numpy as np

    fitted = {}
    real_fit = train_dagger.fit_labels

    def spy(model, observations, labels, *args, **kwargs):
        fitted["targets"] = labels
        return real_fit(model, observations, labels, *args, **kwargs)

    monkeypatch.setattr(train_dagger, "fit_labels", spy)
    out = tmp_path / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", "--teacher", "mixed", "--scenarios", "intersection",
                       "--traffic-profiles", "paper", "--eval-episodes", "0", "--episodes", "1", "--updates", "2"])
    with np.load(out / "data" / "iteration_0.npz") as data:
        assert str(data["teacher"]) == "privileged" and data["label_observed"].shape == data["label"].shape
        want = np.zeros((len(data["label"]), 5))
        want[np.arange(len(want)), data["label"]] += 0.5
        want[np.arange(len(want)), data["label_observed"]] += 0.5
    np.testing.assert_allclose(fitted["targets"], want)
    plain = tmp_path / "plain"
    train_dagger.main(["--out-dir", str(plain), "--iterations", "1", "--eval-episodes", "0", "--episodes", "1",
                       "--updates", "1"])
    with pytest.raises(SystemExit, match="none of the observed"):
        train_dagger.main(["--out-dir", str(tmp_path / "c"), "--teacher", "mixed", "--extra-data", str(plain), *TINY])
