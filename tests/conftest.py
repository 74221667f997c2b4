import gymnasium as gym
import numpy as np
import pytest

import holo_env

SCENARIO_IDS = {name: f"holo/{name.capitalize()}-v0" for name in holo_env.SCENARIOS}


@pytest.fixture
def make_env():
    """Factory for envs that are closed at the end of the test."""
    made = []

    def _make(env_id="holo/MultiScenario-v0", **kwargs):
        env = gym.make(env_id, **kwargs)
        made.append(env)
        return env

    yield _make
    for env in made:
        env.close()


def place_ego(env, position, heading, speed):
    """Teleport the ego (a test helper; envs are never driven like this)."""
    ego = env.unwrapped.ego
    ego.position = np.asarray(position, dtype=float)
    ego.heading = float(heading)
    ego.speed = float(speed)
    ego.on_state_update()
    return ego


def clear_traffic(env):
    road = env.unwrapped.road
    road.vehicles = [env.unwrapped.ego]
    road.objects = []
