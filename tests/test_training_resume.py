"""A resumed DAgger or world-model run ends with the weights of an uninterrupted one, and a cut file
of a run, or a value its data cannot serve, stops it in one line naming the file or the option."""

import json
import shutil

import numpy as np
import pytest
import torch
from stable_baselines3 import DQN

from agents.training import train_dagger, train_world_model

torch.set_num_threads(1)

# one short straight episode per iteration; 6 updates: 2 passes of 3 batches over iteration 0's ~40
# states, so the resumed fit goes on from Adam moments and a batch order that are not the initial ones
DAGGER = ["--episodes", "1", "--scenarios", "straight", "--updates", "6", "--batch-size", "16",
          "--eval-episodes", "0"]
WORLD_MODEL = ["--episodes", "1", "--updates", "6", "--batch-size", "3", "--checkpoint-every", "2"]


def cut(path):
    """``path`` truncated to half its bytes: a copy or a disk fault that lost its end."""
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def one_line_exit(stop) -> str:
    """The message of a ``SystemExit`` that is one ``error:`` line (not a traceback, not a usage exit)."""
    message = str(stop.value.code)
    assert message.startswith("error: ") and "\n" not in message, message
    return message


def max_difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a if a[k].is_floating_point())


@pytest.fixture(scope="module")
def dagger_run(tmp_path_factory):
    """A finished DAgger run of one iteration (the run a resume to two continues)."""
    out = tmp_path_factory.mktemp("dagger") / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", *DAGGER])
    return out


def test_a_resumed_dagger_run_ends_with_the_weights_of_an_uninterrupted_one(tmp_path, dagger_run):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train_dagger.main(["--out-dir", str(straight), "--iterations", "2", *DAGGER])
    shutil.copytree(dagger_run, resumed)
    train_dagger.main(["--out-dir", str(resumed), "--iterations", "2", "--resume"])
    weights = [DQN.load(run / "final_model.zip", device="cpu").policy.state_dict() for run in (straight, resumed)]
    assert max_difference(*weights) <= 1e-6  # measured: 0.0 (a fresh Adam and generator gave 3e-3)
    with np.load(straight / "data" / "iteration_1.npz") as a, np.load(resumed / "data" / "iteration_1.npz") as b:
        np.testing.assert_array_equal(a["label"], b["label"])  # the learner drove iteration 1 alike
    history = [[{k: v for k, v in h.items() if k not in ("wall_time_s", "command")}
                for h in json.loads((run / "status.json").read_text())["history"]] for run in (straight, resumed)]
    assert history[0] == history[1]


def test_a_dagger_run_without_state_files_resumes_with_a_warning(tmp_path, dagger_run):
    """A run from before the optimiser was saved still resumes: Adam starts afresh, and it says so."""
    out = tmp_path / "run"
    shutil.copytree(dagger_run, out)
    (out / "iterations" / "state_0.pt").unlink()
    with pytest.warns(UserWarning, match=r"state_0\.pt is missing .*Adam starts afresh"):
        train_dagger.main(["--out-dir", str(out), "--iterations", "2", "--resume"])
    assert json.loads((out / "status.json").read_text())["iterations_done"] == 2
    assert (out / "iterations" / "state_1.pt").exists()  # the continuation has one again


def test_a_dagger_status_json_of_0_bytes_is_taken_from_the_state_file(tmp_path, dagger_run):
    out = tmp_path / "run"
    shutil.copytree(dagger_run, out)
    (out / "status.json").write_bytes(b"")
    with pytest.warns(UserWarning, match=r"status\.json is unreadable .*resuming after iteration 0"):
        train_dagger.main(["--out-dir", str(out), "--iterations", "1", "--resume"])  # nothing left to run
    assert json.loads((out / "status.json").read_text()) == json.loads((dagger_run / "status.json").read_text())
    (out / "status.json").write_bytes(b"")
    (out / "iterations" / "state_0.pt").unlink()  # and no copy of it: refused, naming it
    with pytest.raises(SystemExit) as stop:
        train_dagger.main(["--out-dir", str(out), "--iterations", "2", "--resume"])
    assert f"{out / 'status.json'} is unreadable" in one_line_exit(stop)


@pytest.mark.parametrize("name", ["data/iteration_0.npz", "iterations/state_0.pt", "iterations/model_0.zip"])
def test_a_cut_dagger_file_stops_a_resume_in_one_line_naming_it(tmp_path, dagger_run, name, monkeypatch):
    out = tmp_path / "run"
    shutil.copytree(dagger_run, out)
    cut(out / name)
    monkeypatch.setattr(train_dagger, "new_prior", lambda *a, **k: pytest.fail("the run started"))
    with pytest.raises(SystemExit) as stop:
        train_dagger.main(["--out-dir", str(out), "--iterations", "2", "--resume"])
    assert f"cannot resume: {out / name}" in one_line_exit(stop)


def test_a_dagger_batch_larger_than_the_data_is_all_of_it(tmp_path):
    """Not refused (a first data set is often smaller than --batch-size): each pass is one step."""
    out = tmp_path / "run"
    train_dagger.main(["--out-dir", str(out), "--iterations", "1", *DAGGER, "--batch-size", "1000000"])
    (entry,) = json.loads((out / "status.json").read_text())["history"]
    assert entry["timesteps"] < 1000000 and entry["epochs"] == 6  # --updates 6 full-batch passes


@pytest.fixture(scope="module")
def world_model_run(tmp_path_factory):
    """A world-model run of 6 updates killed in its 5th, after its checkpoint at 4."""
    out = tmp_path_factory.mktemp("world_model") / "run"
    real, calls = train_world_model.rollout_loss, []

    def killed_in_update_5(*args, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(train_world_model, "rollout_loss", killed_in_update_5)
        with pytest.raises(KeyboardInterrupt):
            train_world_model.main(["--out-dir", str(out), *WORLD_MODEL])
    assert torch.load(out / "checkpoint.pt")["updates"] == 4 and not (out / "world_model.pt").exists()
    return out


def test_a_killed_world_model_run_resumed_ends_with_the_uninterrupted_weights(tmp_path, world_model_run):
    """Same --updates (the teacher-forcing schedule runs over them), interrupted mid-way: the resumed
    run samples the batches and teacher-forcing draws the uninterrupted one does."""
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train_world_model.main(["--out-dir", str(straight), *WORLD_MODEL])
    shutil.copytree(world_model_run, resumed)
    train_world_model.main(["--out-dir", str(resumed), "--resume"])
    weights = [torch.load(run / "world_model.pt") for run in (straight, resumed)]
    assert max_difference(*weights) <= 1e-6  # measured: 0.0 (seeded seed + updates, as before: 7e-4)


def test_a_world_model_checkpoint_without_its_generator_still_resumes(tmp_path, world_model_run):
    """A checkpoint from before the generator was saved resumes (on a sampling stream of its own),
    and a --learning-rate given with --resume is the one Adam goes on with."""
    out = tmp_path / "run"
    shutil.copytree(world_model_run, out)
    state = torch.load(out / "checkpoint.pt")
    del state["generator"]
    torch.save(state, out / "checkpoint.pt")
    train_world_model.main(["--out-dir", str(out), "--resume", "--learning-rate", "0.0001"])
    state = torch.load(out / "checkpoint.pt")
    assert state["updates"] == 6 and "generator" in state
    assert state["optimiser"]["param_groups"][0]["lr"] == pytest.approx(1e-4)


@pytest.mark.parametrize("name, advice", [("checkpoint.pt", "delete it to train from update 0"),
                                          ("data.npz", "delete it to collect the data again")])
def test_a_cut_world_model_file_stops_a_resume_in_one_line_naming_it(tmp_path, world_model_run, name, advice):
    out = tmp_path / "run"
    shutil.copytree(world_model_run, out)
    cut(out / name)
    with pytest.raises(SystemExit) as stop:
        train_world_model.main(["--out-dir", str(out), "--resume"])
    message = one_line_exit(stop)
    assert f"cannot resume: {out / name} is not a whole" in message and advice in message


def test_a_world_model_batch_or_rollout_the_data_cannot_serve_is_refused_naming_it(tmp_path, world_model_run):
    """Batches are drawn with replacement: a --batch-size above the data's roll-outs (or a --rollout
    longer than its episodes) is refused once the data is known, before training; the data is kept."""
    out = tmp_path / "run"
    shutil.copytree(world_model_run, out)
    with np.load(out / "data.npz") as data:
        episode = data["episode"]
    steps = int((episode >= 0).sum())  # one episode: its control steps
    starts = len(train_world_model.start_indices(episode, 4))
    with pytest.raises(SystemExit) as stop:
        train_world_model.main(["--out-dir", str(out), "--resume", "--batch-size", "1000000"])
    assert f"--batch-size 1000000 is more than the {starts} roll-outs" in one_line_exit(stop)
    with pytest.raises(SystemExit) as stop:
        train_world_model.main(["--out-dir", str(out), "--resume", "--rollout", str(steps + 1)])
    assert f"--rollout {steps + 1}: no episode" in one_line_exit(stop) and f"the longest has {steps}" in str(stop.value)
    assert torch.load(out / "checkpoint.pt")["updates"] == 4  # nothing trained


def test_a_world_model_rollout_longer_than_any_episode_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        train_world_model.main(["--out-dir", str(tmp_path / "run"), "--rollout", "100000"])
    assert stop.value.code == 2 and not (tmp_path / "run").exists()  # before any work
    error = capsys.readouterr().err
    assert "--rollout" in error and "got 100000" in error and "at most 175" in error  # roundabout: 35 s at 5 Hz
