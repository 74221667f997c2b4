import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.networks.policy import HoloFeaturesExtractor, NetworkConfig, policy_kwargs
from agents.training.sb3_trainer import TrainConfig, latest_checkpoint, main


@pytest.fixture(scope="module")
def space():
    env = gym.make("holo/MultiScenario-v0")
    yield env.observation_space
    env.close()


def _batch(space, n=4, seed=0):
    space.seed(seed)
    obs = [space.sample() for _ in range(n)]
    batch = {k: torch.as_tensor(np.stack([o[k] for o in obs]), dtype=torch.float32) for k in obs[0]}
    batch["image"] = batch["image"] / 255.0
    batch["kinematics"][:, :, 0] = (batch["kinematics"][:, :, 0] > 0).float()
    batch["kinematics"][:, 0, 0] = 1.0
    return batch


def test_extractor_output_shape_and_config(space):
    extractor = HoloFeaturesExtractor(space)
    assert extractor.features_dim == 64 + 64 + 16
    assert extractor(_batch(space)).shape == (4, 144)
    small = HoloFeaturesExtractor(space, {"kinematics_features": 32, "image_features": 16, "goal_features": 8})
    assert small(_batch(space)).shape == (4, 56)
    with pytest.raises(ValueError, match="multiple of attention_heads"):
        NetworkConfig(kinematics_features=33)
    with pytest.raises(ValueError, match="Dict space with keys"):
        HoloFeaturesExtractor(gym.spaces.Dict({"image": space["image"]}))
    kwargs = policy_kwargs()
    assert kwargs["net_arch"] == [128, 64]
    # shipped models name their parameters so: renaming layers breaks loading them
    assert {"image.convolutions.0.weight", "image.convolutions.4.weight",
            "kinematics.attention.in_proj_weight"} <= set(extractor.state_dict())


def test_extractor_without_image_ignores_it(space):
    extractor = HoloFeaturesExtractor(space, {"image_features": 0})
    assert extractor.image is None and extractor.features_dim == 64 + 16
    batch = _batch(space)
    other_image = {**batch, "image": torch.rand_like(batch["image"])}
    torch.testing.assert_close(extractor(other_image), extractor(batch))
    with pytest.raises(ValueError, match="image_features must be >= 0"):
        NetworkConfig(image_features=-1)


def test_goal_input_scale_multiplies_the_goal(space):
    torch.manual_seed(0)
    plain = HoloFeaturesExtractor(space).eval()
    scaled = HoloFeaturesExtractor(space, {"goal_input_scale": 20.0}).eval()
    scaled.load_state_dict(plain.state_dict())  # the scale is no parameter: same weights, same names
    batch = _batch(space)
    torch.testing.assert_close(scaled(batch), plain({**batch, "goal": batch["goal"] * 20.0}))
    assert not torch.allclose(scaled(batch), plain(batch))
    # a model saved before the option existed has no such key: it loads as scale 1
    assert HoloFeaturesExtractor(space, {"goal_features": 16}).goal.input_scale == 1.0


def test_extractor_is_invariant_to_vehicle_order_and_absent_rows(space):
    torch.manual_seed(0)
    extractor = HoloFeaturesExtractor(space).eval()
    batch = _batch(space)
    batch["kinematics"][:, 6:, 0] = 0.0  # rows 6-9 absent
    out = extractor(batch)
    permuted = {k: v.clone() for k, v in batch.items()}
    order = torch.tensor([0, 3, 5, 1, 2, 4, 9, 7, 6, 8])  # others shuffled, absent ones too
    permuted["kinematics"] = batch["kinematics"][:, order]
    torch.testing.assert_close(extractor(permuted), out, atol=1e-5, rtol=1e-5)
    garbage = {k: v.clone() for k, v in batch.items()}
    garbage["kinematics"][:, 6:, 1:] = torch.randn(4, 4, 6)  # what absent rows hold does not matter
    torch.testing.assert_close(extractor(garbage), out, atol=1e-5, rtol=1e-5)
    moved = {k: v.clone() for k, v in batch.items()}
    moved["kinematics"][:, 1, 1] += 0.3  # a present vehicle does matter
    assert not torch.allclose(extractor(moved), out)


def test_gradient_schedule_keeps_the_replay_ratio():
    assert TrainConfig(n_envs=40, batch_size=1024).gradient_schedule() == (4, 1)  # the paper's setting
    assert TrainConfig(n_envs=8, batch_size=256).gradient_schedule() == (5, 1)
    assert TrainConfig(n_envs=8, batch_size=32).gradient_schedule() == (1, 2)
    with pytest.raises(ValueError, match="algorithm must be"):
        TrainConfig(algorithm="ppo")


@pytest.mark.slow
@pytest.mark.parametrize("module", ["prior", "sac"])
def test_cli_trains_checkpoints_and_resumes(tmp_path, module):
    algorithm = "dqn" if module == "prior" else "sac"
    out = tmp_path / module
    args = ["--total-steps", "300", "--n-envs", "2", "--vec-env", "dummy", "--learning-starts", "50",
            "--batch-size", "32", "--checkpoint-every", "150", "--eval-every", "300", "--eval-episodes", "1",
            "--buffer-size", "2000", "--out-dir", str(out), "--no-progress-bar"]
    main(algorithm, "test", args)
    assert (out / "final_model.zip").exists() and (out / "learning_curves.png").exists()
    rows = (out / "eval.csv").read_text().splitlines()
    assert rows[0].startswith("timesteps,scenario,success_rate") and len(rows) == 5
    assert rows[0].endswith(",wall_time_s") and float(rows[1].split(",")[-1]) > 0  # the x axis of training_efficiency
    checkpoint, steps = latest_checkpoint(out)
    assert steps == 300
    assert json.loads((out / "config.json").read_text())["algorithm"] == algorithm
    main(algorithm, "test", [a if a != "300" else "450" for a in args] + ["--resume"])
    from stable_baselines3 import DQN, SAC

    model = (DQN if algorithm == "dqn" else SAC).load(out / "final_model.zip")
    from agents.training.evaluate import load_model

    loaded, interface = load_model(out / "final_model.zip")
    assert isinstance(loaded, type(model)) and interface == ("high" if algorithm == "dqn" else "low")
    assert 450 <= model.num_timesteps <= 450 + 2 * 2  # SB3 stops at the end of a vec step
    assert len((out / "sessions.csv").read_text().splitlines()) == 2
    from agents.training.ship import main as ship

    ship([str(out), "--name", "m", "--models-dir", str(tmp_path / "models")])
    record = json.loads((tmp_path / "models" / "m.json").read_text())
    first, resumed = record["sessions"]  # a resumed run's record: both sessions' commands
    assert first["start_timesteps"] == 0 and "--resume" not in first["command"] and " 300 " in first["command"]
    assert resumed["start_timesteps"] == 300 and "--resume" in resumed["command"] and " 450 " in resumed["command"]
    assert record["command"] == resumed["command"]


def test_evaluate_reference_policies_run_paired_episodes():
    from agents.training.evaluate import run_episodes

    idle = run_episodes(lambda obs, rng: 1, "intersection", episodes=2, seed=5)
    again = run_episodes(lambda obs, rng: 1, "intersection", episodes=2, seed=5)
    assert idle == again and 0.0 <= idle["success"] <= 1.0


def test_behaviour_cloning_cli_saves_a_dqn_model(tmp_path):
    from stable_baselines3 import DQN

    from agents.training.train_bc import main as bc_main

    bc_main(["--out-dir", str(tmp_path), "--episodes", "2", "--epochs", "2", "--batch-size", "64"])
    model = DQN.load(tmp_path / "final_model.zip")
    env = gym.make("holo/Straight-v0", action_type="high")
    obs, _ = env.reset(seed=0)
    assert env.action_space.contains(int(model.predict(obs, deterministic=True)[0]))
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["timesteps"] > 0 and len(status["history"]) == 2
    from agents.training.sb3_trainer import TrainConfig, make_envs, make_model

    config = TrainConfig(n_envs=1, buffer_size=100, batch_size=32, init=str(tmp_path / "final_model.zip"),
                         out_dir=str(tmp_path / "dqn"))
    dqn = make_model(config, make_envs(config))
    for key, value in model.policy.state_dict().items():
        torch.testing.assert_close(dqn.policy.state_dict()[key], value)


def test_init_runs_take_the_init_priors_network(tmp_path):
    from stable_baselines3 import DQN

    from agents.training.runs import prior_network
    from agents.training.sb3_trainer import train

    shipped = Path(__file__).parents[1] / "models" / "prior_dagger.zip"
    assert prior_network(DQN.load(shipped, device="cpu")).goal_input_scale == 20.0  # trained so
    config = TrainConfig(n_envs=1, total_steps=20, learning_starts=10, batch_size=8, buffer_size=100,
                         eval_every=10_000, checkpoint_every=10_000, init=str(shipped), out_dir=str(tmp_path))
    model = train(config, progress_bar=False)  # config.network says scale 1: the init's 20 wins
    assert model.policy.q_net.features_extractor.goal.input_scale == 20.0
    assert json.loads((tmp_path / "config.json").read_text())["network"]["goal_input_scale"] == 20.0
