import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

import holo_env
from holo_env import ENV_IDS


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_gymnasium_and_sb3_check_env(env_id):
    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)
    env.close()


def test_render_rgb_array(make_env):
    env = make_env("holo/Roundabout-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 4  # road, off-road, vehicles, goal


@pytest.mark.parametrize("env_id,scenario", [(i, s) for i, s in ENV_IDS.items() if s])
def test_single_scenario_ids_draw_their_scenario(make_env, env_id, scenario):
    env = make_env(env_id)
    for seed in range(3):
        _, info = env.reset(seed=seed)
        assert info["scenario"] == scenario


def test_multiscenario_draws_all_and_respects_weights(make_env):
    env = make_env("holo/MultiScenario-v0")
    seen = {env.reset(seed=s)[1]["scenario"] for s in range(40)}
    assert seen == set(holo_env.SCENARIOS)
    env = make_env("holo/MultiScenario-v0", scenarios={"merge": 3.0, "intersection": 1.0})
    names = [env.reset(seed=s)[1]["scenario"] for s in range(200)]
    assert set(names) == {"merge", "intersection"}
    assert 0.65 < names.count("merge") / len(names) < 0.85
    env = make_env("holo/MultiScenario-v0", scenarios=["roundabout"])
    assert env.reset(seed=0)[1]["scenario"] == "roundabout"


def test_gym_make_vec():
    envs = gym.make_vec("holo/MultiScenario-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = envs.reset(seed=0)
    assert obs["image"].shape == (2, 1, 80, 80)
    obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
    assert reward.shape == (2,)
    envs.close()


@pytest.mark.slow
def test_sb3_subproc_vec_env():
    venv = make_vec_env("holo/MultiScenario-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    obs = venv.reset()
    assert obs["kinematics"].shape == (2, 10, 7)
    for _ in range(5):
        obs, reward, done, infos = venv.step(np.stack([venv.action_space.sample() for _ in range(2)]))
    assert {"scenario", "is_success"} <= set(infos[0])
    venv.close()


def test_a_physical_env_steps_without_torch_or_agents():
    """The env layer stands alone: ``holo_env`` imports nothing above it, and only the ``mppi*``
    interfaces bring in the planner (and torch)."""
    import subprocess
    import sys

    code = ("import sys, gymnasium as gym, holo_env\n"
            "for action_type in ('physical', 'high', 'low'):\n"
            "    env = gym.make('holo/MultiScenario-v0', action_type=action_type)\n"
            "    env.reset(seed=0)\n"
            "    for _ in range(3):\n"
            "        env.step(env.action_space.sample())\n"
            "loaded = sorted(m for m in sys.modules if m == 'torch' or m.split('.')[0] in ('agents', 'benchmarks'))\n"
            "print(','.join(loaded))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == ""


def test_holo_env_imports_nothing_above_it():
    import ast
    from pathlib import Path

    import holo_env

    root = Path(holo_env.__file__).parent
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                assert name.split(".")[0] not in ("wrappers", "agents", "benchmarks"), f"{path.name} imports {name}"
