"""Checkpoints survive a kill and a resume keeps the training history."""

import json
import pickle
import shutil
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer

from agents.training.curves import monitor_sessions, training_episodes
from agents.training.sb3_trainer import (TrainConfig, latest_checkpoint, load_replay_buffer, resume_checkpoint, save_replay_buffer,
                             train)


def small_buffer(transitions: int, size: int = 400, n_envs: int = 2) -> DictReplayBuffer:
    """A DictReplayBuffer like the training one (dict observations, uint8 image) with ``transitions`` vec steps."""
    space = spaces.Dict({"image": spaces.Box(0, 255, (1, 16, 16), np.uint8), "goal": spaces.Box(-1, 1, (3,))})
    buffer = DictReplayBuffer(size, space, spaces.Discrete(5), device="cpu", n_envs=n_envs)
    rng = np.random.default_rng(0)
    for _ in range(transitions):
        obs = {"image": rng.integers(0, 255, (n_envs, 1, 16, 16), dtype=np.uint8),
               "goal": rng.uniform(-1, 1, (n_envs, 3)).astype(np.float32)}
        buffer.add(obs, {k: v + 1 for k, v in obs.items()}, rng.integers(0, 5, n_envs), rng.normal(size=n_envs),
                   rng.random(n_envs) < 0.1, [{"TimeLimit.truncated": bool(rng.random() < 0.5)}] * n_envs)
    return buffer


def arrays(buffer):
    return {name: value for name in ("actions", "rewards", "dones", "timeouts") for value in [getattr(buffer, name)]} | \
        {f"{o}/{k}": v for o in ("observations", "next_observations") for k, v in getattr(buffer, o).items()}


@pytest.mark.parametrize("transitions", [7, 200, 270])  # part filled, just full, wrapped around
def test_the_buffer_round_trips_with_its_filled_rows_only(tmp_path, transitions):
    buffer = small_buffer(transitions)  # 400 transitions over 2 envs: 200 rows
    path = tmp_path / "buffer.pkl"
    with path.open("wb") as f:
        save_replay_buffer(buffer, f)
    whole = len(pickle.dumps(buffer, protocol=pickle.HIGHEST_PROTOCOL))
    if transitions < 200:
        assert path.stat().st_size < 0.1 * whole  # the empty rows are not written
    else:
        assert path.stat().st_size == pytest.approx(whole, rel=0.01)
    assert len(buffer.actions) == 200  # the live buffer is left whole
    model = SimpleNamespace(n_envs=2, device="cpu", replay_buffer=None)
    load_replay_buffer(model, path)
    loaded = model.replay_buffer
    assert (loaded.pos, loaded.full, loaded.buffer_size) == (buffer.pos, buffer.full, buffer.buffer_size)
    for name, value in arrays(buffer).items():
        np.testing.assert_array_equal(arrays(loaded)[name], value, err_msg=name)  # the zeros after pos too
    assert loaded.sample(8).observations["image"].shape == (8, 1, 16, 16)
    row = {k: v[0] for k, v in buffer.observations.items()}
    loaded.add(row, row, np.zeros(2), np.zeros(2), np.zeros(2), [{}, {}])  # collecting goes on where it stopped
    assert loaded.pos == (buffer.pos + 1) % 200 and loaded.full == (transitions + 1 >= 200)
    with pytest.raises(ValueError, match="collected by 2 envs, the model now runs 4: resume with --n-envs 2"):
        load_replay_buffer(SimpleNamespace(n_envs=4, device="cpu"), path)


def config(out, total):
    return TrainConfig(algorithm="dqn", total_steps=total, n_envs=2, learning_starts=50, batch_size=16,
                       buffer_size=2000, checkpoint_every=100, eval_every=100_000, out_dir=str(out))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny DQN run of 300 steps with a checkpoint every 100."""
    out = tmp_path_factory.mktemp("run") / "prior"
    train(config(out, 300), progress_bar=False)
    return out


def test_one_buffer_per_checkpoint_the_last_only(run):
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["checkpoint_100_steps.zip", "checkpoint_200_steps.zip", "checkpoint_300_steps.zip",
                     "replay_buffer_300.pkl"]  # no temporary file left behind, no older buffer
    # 300 transitions of a 2000 preallocated: the pickle holds the 300 (~2 KB each with the image)
    size = (run / "checkpoints" / "replay_buffer_300.pkl").stat().st_size
    assert size < 0.3 * 2000 * 2 * 80 * 80
    assert latest_checkpoint(run) == (run / "checkpoints" / "checkpoint_300_steps.zip", 300)


def test_a_kill_during_a_checkpoint_resumes_from_the_last_whole_one(run, tmp_path):
    out = tmp_path / "prior"
    shutil.copytree(run, out)
    checkpoints = out / "checkpoints"
    # killed while writing checkpoint 400: its model zip truncated (only a copy by hand can do that
    # now), its buffer a temporary file
    (checkpoints / "checkpoint_400_steps.zip").write_bytes((checkpoints / "checkpoint_300_steps.zip").read_bytes()[:3000])
    (checkpoints / ".replay_buffer_400.pkl.x.tmp").write_bytes(b"partial")
    with pytest.warns(UserWarning, match="skipping checkpoint .*checkpoint_400_steps.zip: not a whole model zip"):
        model, checkpoint, buffer = resume(out)
    assert checkpoint.name == "checkpoint_300_steps.zip" and buffer.name == "replay_buffer_300.pkl"
    # taken at the start of a roll-out, after SB3 stored the vec step's transitions: all 300 are in it
    assert model.num_timesteps == 300 and model.replay_buffer.size() * 2 == 300
    model.save_replay_buffer(tmp_path / "sb3.pkl")  # as runs from before one buffer per checkpoint saved it: all 2000 rows
    # a buffer truncated by a kill (as the one rewritten in place could be): skipped, named
    data = (checkpoints / "replay_buffer_300.pkl").read_bytes()
    (checkpoints / "replay_buffer_300.pkl").write_bytes(data[:len(data) // 2])
    with pytest.warns(UserWarning) as caught:
        model, checkpoint, buffer = resume(out)
    messages = " | ".join(str(w.message) for w in caught)
    assert "skipping replay buffer" in messages and "replay_buffer_300.pkl" in messages
    assert "without a replay buffer" in messages  # no whole buffer left: said so
    assert checkpoint.name == "checkpoint_300_steps.zip" and buffer is None and model.replay_buffer.size() == 0
    # a run from before: one replay_buffer.pkl, SB3's own pickle, written after the newest checkpoint
    (checkpoints / "replay_buffer_300.pkl").unlink()
    shutil.copyfile(tmp_path / "sb3.pkl", checkpoints / "replay_buffer.pkl")
    model, checkpoint, buffer = resume(out)
    assert buffer.name == "replay_buffer.pkl" and model.replay_buffer.size() * 2 == 300


def resume(out):
    """``resume_checkpoint`` of the run in ``out``, on envs closed after it (nothing is trained)."""
    from agents.training.sb3_trainer import make_envs

    env = make_envs(config(out, 1), out / "monitor" / "scratch")  # not a session: not in the curves
    try:
        return resume_checkpoint(config(out, 600), env)
    finally:
        env.close()


@pytest.mark.slow
def test_a_resume_continues_the_run_and_its_curves(run, tmp_path):
    out = tmp_path / "prior"
    shutil.copytree(run, out)
    first_steps, _ = training_episodes(out)
    assert len(first_steps) > 0
    (out / "checkpoints" / ".replay_buffer_400.pkl.x.tmp").write_bytes(b"left by a kill")
    # 150 steps per env: longer than the first episodes of the envs' seeds (102, 130 steps), so that
    # the second session ends some whatever the exploration draws
    model = train(config(out, 600), resume=True, progress_bar=False)
    assert 600 <= model.num_timesteps <= 602
    assert (out / "checkpoints" / "replay_buffer_600.pkl").exists()
    assert not (out / "checkpoints" / "replay_buffer_300.pkl").exists()  # replaced once 600 was whole
    assert not list((out / "checkpoints").glob(".*.tmp"))
    sessions = monitor_sessions(out)
    assert [start for start, _ in sessions] == [0, 300]
    steps, returns = training_episodes(out)
    assert np.all(np.diff(steps) > 0) and len(steps) == len(returns)
    np.testing.assert_array_equal(steps[:len(first_steps)], first_steps)  # the first session's history is kept
    assert steps[-1] > 300 and len(steps) > len(first_steps)  # and the second's follows it
    # a fresh run in the same directory starts a new history: the sessions before it drop out of the curve
    train(config(out, 100), progress_bar=False)
    assert training_episodes(out)[0].max(initial=0) <= 100


def test_max_wall_time_stops_with_a_checkpoint_and_resumes(tmp_path):
    out = tmp_path / "timed"
    timed = replace(config(out, 1_000_000), max_wall_time_s=2.0)
    model = train(timed, progress_bar=False)
    assert 0 < model.num_timesteps < 1_000_000 and (out / "final_model.zip").exists()
    _, steps = latest_checkpoint(out)
    assert steps == model.num_timesteps  # where it stopped: a resume loses nothing
    status = json.loads((out / "status.json").read_text())
    assert status["wall_time_s"] >= 2.0
    # the budget is the run's, over its sessions: a resume of a spent run stops at its first step
    again = train(timed, resume=True, progress_bar=False)
    assert model.num_timesteps <= again.num_timesteps <= model.num_timesteps + timed.n_envs
    with pytest.raises(ValueError, match=r"max_wall_time_s must be a finite number in \[0, inf\)"):
        replace(timed, max_wall_time_s=-1.0)
