"""``train_prior --init PRIOR --keep-prior margin|bc --demo-data RUN_DIR``: the keep-prior
term keeps the init's greedy actions where plain fine-tuning forgets them, and a resumed run goes on
with the same steps, schedule, buffer and demonstrations."""

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import DQN

import holo_env  # noqa: F401 (registers the envs)
from agents.training.sb3_trainer import TrainConfig, train
from agents.training.keep_prior import KeepPriorDQN, PriorKeeper, large_margin_loss, prepare_demonstrations
from agents.training.dagger_data import OBSERVATION_KEYS

INIT = str(Path(__file__).resolve().parent.parent / "models" / "prior_dagger.zip")


def write_demonstrations(run: Path, iteration: int, states: int, seed: int) -> None:
    """A tiny DAgger data file: states the init visits (a random meta-action a third of the time),
    each labelled with the init's greedy action (the init stands in for the expert)."""
    prior = DQN.load(INIT, device="cpu")
    env = gym.make("holo/MultiScenario-v0", action_type="high")
    rng = np.random.default_rng(seed)
    rows = {key: [] for key in (*OBSERVATION_KEYS, "label")}
    obs, _ = env.reset(seed=seed)
    while len(rows["label"]) < states:
        label = int(prior.predict(obs, deterministic=True)[0])
        for key in OBSERVATION_KEYS:
            rows[key].append(obs[key])
        rows["label"].append(label)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)) if rng.random() < 1 / 3 else label)
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
    env.close()
    (run / "data").mkdir(parents=True, exist_ok=True)
    np.savez(run / "data" / f"iteration_{iteration}.npz", **{k: np.asarray(v) for k, v in rows.items()})


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("dagger")
    write_demonstrations(run, 0, 300, seed=0)
    return run


def fine_tuning(out: Path, demo_run: Path, **overrides) -> TrainConfig:
    """A short DQN fine-tuning of the DAgger prior that plain DQN reliably forgets it in: epsilon 1
    (every meta-action tried), one gradient step of 32 per vec step at 1e-3."""
    options = dict(init=INIT, demo_data=(str(demo_run),), n_envs=2, total_steps=600, learning_starts=100,
                   batch_size=32, replay_ratio=16.0, learning_rate=1e-3, buffer_size=2000, exploration_fraction=1.0,
                   exploration_final_eps=1.0, target_update_interval=200, checkpoint_every=100_000,
                   eval_every=100_000, eval_episodes=0, keep_prior_batch_size=32, out_dir=str(out))
    return TrainConfig(**{**options, **overrides})


def agreement_with_init(model, out: Path) -> float:
    demos = prepare_demonstrations(None, None, out, resume=True)  # the run's own record
    return demos.agreement(model.policy.q_net)[0]


@pytest.fixture(scope="module")
def plain_agreement(demo_run, tmp_path_factory) -> float:
    """Plain ``--init`` fine-tuning (``--demo-data`` only logs the agreement) with the test's budget."""
    out = tmp_path_factory.mktemp("plain") / "run"
    model = train(fine_tuning(out, demo_run), progress_bar=False)
    assert type(model) is DQN
    return agreement_with_init(model, out)


KEEPS = 0.9  # agreement with the init on the demonstration states that --keep-prior holds
FORGETS = 0.7  # and that plain fine-tuning falls below (measured: 0.38; margin 0.97, bc 0.96)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["margin", "bc"])
def test_keep_prior_keeps_the_init_where_plain_fine_tuning_forgets(mode, demo_run, plain_agreement, tmp_path):
    torch.manual_seed(0)
    model = train(fine_tuning(tmp_path / mode, demo_run, keep_prior=mode), progress_bar=False)
    assert isinstance(model, KeepPriorDQN) and model.keeper.mode == mode
    kept = agreement_with_init(model, tmp_path / mode)
    assert plain_agreement < FORGETS, f"plain fine-tuning kept {plain_agreement:.2f} of the init's actions"
    assert kept >= KEEPS, f"--keep-prior {mode} kept only {kept:.2f} of the init's actions (plain: {plain_agreement:.2f})"
    rows = (tmp_path / mode / "agreement.csv").read_text().splitlines()
    assert rows[0] == "timesteps,agreement_with_init,agreement_with_labels,keep_prior_weight"
    assert rows[1].startswith("0,1.0000,1.0000,1")  # the init, at step 0
    assert type(DQN.load(tmp_path / mode / "final_model.zip", device="cpu")) is DQN  # a plain DQN zip


def test_the_margin_loss_is_dqfd_s():
    """0 once a_E leads every other action by the margin, else the shortfall."""
    q = torch.tensor([[1.0, 2.0, 0.0, 0.0, 0.0], [1.0, 1.5, 0.0, 0.0, 0.0], [3.0, 1.0, 0.0, 0.0, 0.0]])
    loss = large_margin_loss(q, torch.tensor([1, 1, 1]), 0.8)
    assert loss.tolist() == pytest.approx([0.0, 0.3, 2.8])  # leads by 1; by 0.5: 0.3 short; 3 + 0.8 - 1


def test_the_weight_decays_linearly_to_zero():
    keeper = PriorKeeper(None, "bc", 2.0, 0.8, 1000, 8, torch.Generator())
    assert [keeper.weight_at(t) for t in (0, 250, 1000, 5000)] == [2.0, 1.5, 0.0, 0.0]
    assert PriorKeeper(None, "margin", 2.0, 0.8, 0, 8, torch.Generator()).weight_at(10**9) == 2.0


@pytest.mark.parametrize(("overrides", "message"), [
    (dict(keep_prior="margin", demo_data=("runs/x",)), r"TrainConfig.keep_prior needs a DQN run from a prior \(--init"),
    (dict(keep_prior="margin", init="prior.zip"), r"keep_prior 'margin' needs demonstration states: add --demo-data"),
    (dict(keep_prior="cql", init="prior.zip", demo_data=("runs/x",)), r"TrainConfig.keep_prior must be one of"),
    (dict(demo_data=("runs/x",)), r"TrainConfig.demo_data needs a DQN run from a prior"),
    (dict(keep_prior_weight=0.0), r"TrainConfig.keep_prior_weight must be"),
])
def test_keep_prior_options_are_checked(overrides, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**overrides)


@pytest.mark.slow
def test_a_resume_continues_the_steps_schedule_buffer_and_demonstrations(demo_run, tmp_path):
    out = tmp_path / "run"
    demo_run = Path(shutil.copytree(demo_run, tmp_path / "dagger"))  # a copy: this test changes its files
    first = fine_tuning(out, demo_run, keep_prior="margin", total_steps=300, checkpoint_every=100,
                        keep_prior_decay_steps=1000)
    train(first, progress_bar=False)
    record = json.loads((out / "demonstrations" / "files.json").read_text())
    assert [entry["states"] for entry in record["files"]] == [300]
    # the DAgger run goes on meanwhile: the resumed run keeps its own 300 states
    write_demonstrations(demo_run, 1, 50, seed=1)
    model = train(fine_tuning(out, demo_run, keep_prior="margin", total_steps=500, checkpoint_every=100,
                              keep_prior_decay_steps=1000), resume=True, progress_bar=False)
    assert model.num_timesteps == 500
    assert model.replay_buffer.size() * model.n_envs == 500  # the first session's 300 transitions and 200 more
    assert len(model.keeper.demos) == 300
    assert model.keeper.weight_at(model.num_timesteps) == pytest.approx(0.5)  # on the run's step axis
    assert model._n_updates == (500 - 100) // 2  # one per vec step after learning_starts, both sessions
    sessions = sorted((out / "monitor").glob("session_*"))
    assert [json.loads((s / "session.json").read_text())["start_timesteps"] for s in sessions] == [0, 300]
    # the record is the run's: another --demo-data on a resume is refused, as is a changed file
    with pytest.raises(ValueError, match=r"demo_data of a resumed run must be its own"):
        train(fine_tuning(out, tmp_path / "other", keep_prior="margin", total_steps=600), resume=True,
              progress_bar=False)
    np.savez(demo_run / "data" / "iteration_0.npz", **dict(np.load(demo_run / "data" / "iteration_0.npz")),
             extra=np.zeros(1))
    with pytest.raises(ValueError, match=r"iteration_0.npz changed since the run started"):
        train(fine_tuning(out, demo_run, keep_prior="margin", total_steps=600), resume=True, progress_bar=False)
