"""A planner reused across episodes starts each one afresh, and seeded episodes replay exactly."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agents.holo_mppi import HoloMPPI
from agents.mppi import MPPIConfig


def _record_previous(planner):
    """Wrap the solver so that each call's ``previous`` nominal is recorded."""
    seen = []
    solve = planner.refiner.solver.solve

    def spy(*args, previous=None, **kwargs):
        seen.append(previous)
        return solve(*args, previous=previous, **kwargs)

    planner.refiner.solver.solve = spy
    return seen


@pytest.mark.parametrize("how", ["env_reset", "episode_start"])
def test_holo_mppi_forgets_the_previous_plan_at_an_episode_start(make_env, how):
    env = make_env("holo/Straight-v0")
    planner = HoloMPPI(lambda obs: 1, env, prior_type="high",
                       mppi_config=MPPIConfig(samples=64, previous_plan_share=0.5))
    seen = _record_previous(planner)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        action, _ = planner.predict(obs, episode_start=np.array([False]))
        obs, *_ = env.step(action)
    assert seen[0] is None and all(p is not None for p in seen[1:])
    if how == "env_reset":
        obs, _ = env.reset(seed=1)
        planner.predict(obs)
    else:  # SB3's convention: the caller says a new episode starts
        planner.predict(obs, episode_start=np.array([True]))
    assert seen[-1] is None


def _actions(env, seed, steps=6):
    env.reset(seed=seed)
    actions = []
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(0)
        actions.append(info["action"])
        if terminated or truncated:
            break
    return np.array(actions)


def test_mppi_env_is_reproducible_from_the_reset_seed():
    env = gym.make("holo/Merge-v0", action_type="mppi")
    first = _actions(env, seed=7)
    _actions(env, seed=8)  # an episode in between must not change the next one
    np.testing.assert_array_equal(_actions(env, seed=7), first)
    env.close()


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version")
@pytest.mark.parametrize("action_type", ["mppi", "mppi-high", "mppi-low"])
def test_check_env_passes_for_the_mppi_interfaces(action_type):
    env = gym.make("holo/Straight-v0", action_type=action_type)
    check_env(env, skip_render_check=True)
    env.close()
