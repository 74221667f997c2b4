import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3 import DQN, SAC
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env

from wrappers import HighLevelAction, LowLevelAction


@pytest.mark.parametrize("action_type,wrapper,space", [("high", HighLevelAction, gym.spaces.Discrete(5)),
                                                       ("low", LowLevelAction, gym.spaces.Box(-1, 1, (2,)))])
def test_action_type_applies_the_wrapper_and_passes_check_env(action_type, wrapper, space):
    env = gym.make("holo/MultiScenario-v0", action_type=action_type)
    assert any(isinstance(w, wrapper) for w in _chain(env))
    assert env.action_space == space
    with pytest.warns(UserWarning, match="different from the unwrapped"):  # checking the wrapper is the point
        gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)
    env.close()


def _chain(env):
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def test_unknown_action_type_raises():
    with pytest.raises(ValueError, match=r"action_type must be one of \['physical', 'high', 'low', 'mppi'"):
        gym.make("holo/Straight-v0", action_type="meta")


def test_low_level_scaling_and_high_level_conversion(make_env):
    env = make_env("holo/Straight-v0", action_type="low", traffic_density=0.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, -1.0], dtype=np.float32))
    np.testing.assert_allclose(info["action"], [2.5, -np.pi / 3], rtol=1e-6)
    env = make_env("holo/Straight-v0", action_type="high", traffic_density=0.0)
    env.reset(seed=0)
    expected = env.unwrapped.meta_action_control(3)
    _, _, _, _, info = env.step(3)
    np.testing.assert_allclose(info["action"], expected, rtol=1e-6)
    assert info["meta_action"] == "FASTER"
    with pytest.raises(ValueError, match="meta-action in 0..4"):
        env.step(9)


def test_make_vec_env_with_env_kwargs():
    venv = make_vec_env("holo/MultiScenario-v0", n_envs=2, env_kwargs={"action_type": "high"})
    assert venv.action_space == gym.spaces.Discrete(5)
    obs = venv.reset()
    assert obs["image"].shape[0] == 2
    obs, rewards, dones, infos = venv.step(np.array([1, 3]))
    assert obs["image"].shape[0] == 2 and rewards.shape == (2,) and [i["meta_action"] for i in infos] == ["IDLE", "FASTER"]
    venv.close()


def _small_policy():
    # A small CNN keeps the 2,000-step smoke runs quick (the paper's network: agents.networks.policy).
    from stable_baselines3.common.torch_layers import CombinedExtractor

    return dict(features_extractor_class=CombinedExtractor, features_extractor_kwargs={"cnn_output_dim": 32},
                net_arch=[64, 64])


@pytest.mark.slow
def test_dqn_on_high_level_and_sac_on_low_level_train_and_reload(tmp_path):
    import torch

    torch.set_num_threads(1)
    env = gym.make("holo/MultiScenario-v0", action_type="high")
    dqn = DQN("MultiInputPolicy", env, learning_starts=200, buffer_size=5000, batch_size=32, train_freq=4,
              policy_kwargs=_small_policy(), seed=0)
    dqn.learn(2000)
    dqn.save(tmp_path / "dqn")
    obs, _ = env.reset(seed=0)
    loaded = DQN.load(tmp_path / "dqn", env=env)
    assert dqn.predict(obs, deterministic=True)[0] == loaded.predict(obs, deterministic=True)[0]

    env = gym.make("holo/MultiScenario-v0", action_type="low")
    sac = SAC("MultiInputPolicy", env, learning_starts=200, buffer_size=5000, batch_size=32, train_freq=4,
              policy_kwargs=_small_policy(), seed=0)
    sac.learn(2000)
    sac.save(tmp_path / "sac")
    obs, _ = env.reset(seed=0)
    loaded = SAC.load(tmp_path / "sac", env=env)
    np.testing.assert_allclose(sac.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
