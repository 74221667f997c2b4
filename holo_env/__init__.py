"""holo_env: the multi-scenario driving envs of HOLO-MPPI, registered with Gymnasium on import.

>>> import gymnasium as gym, holo_env
>>> env = gym.make("holo/MultiScenario-v0")              # one of four scenarios per episode
>>> env = gym.make("holo/Intersection-v0")               # a single scenario
>>> env = gym.make("holo/MultiScenario-v0", scenarios={"merge": 2, "roundabout": 1})
"""

from gymnasium.envs.registration import register, registry

from holo_env.config import SCENARIOS, EnvConfig, RewardConfig
from holo_env.env import HoloDrivingEnv
from holo_env.lane_graph import LaneGraph, LaneProjection

__version__ = "0.1.0"

ENV_IDS = {
    "holo/MultiScenario-v0": None,
    "holo/Straight-v0": "straight",
    "holo/Merge-v0": "merge",
    "holo/Roundabout-v0": "roundabout",
    "holo/Intersection-v0": "intersection",
}


def _register() -> None:
    for env_id, scenario in ENV_IDS.items():
        if env_id in registry:
            continue
        kwargs = {} if scenario is None else {"scenarios": (scenario,)}
        # The per-scenario time limit is enforced inside the env (it depends on the scenario drawn).
        register(id=env_id, entry_point="holo_env.env:HoloDrivingEnv", kwargs=kwargs)


_register()

__all__ = ["ENV_IDS", "SCENARIOS", "EnvConfig", "RewardConfig", "HoloDrivingEnv", "LaneGraph",
           "LaneProjection"]
