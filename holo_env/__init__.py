"""holo_env: the multi-scenario driving envs of HOLO-MPPI, registered with Gymnasium on import.

>>> import gymnasium as gym, holo_env
>>> env = gym.make("holo/MultiScenario-v0")              # one of four scenarios per episode
>>> env = gym.make("holo/Intersection-v0")               # a single scenario
>>> env = gym.make("holo/MultiScenario-v0", scenarios={"merge": 2, "roundabout": 1})
>>> env = gym.make("holo/Merge-v0", action_type="high")   # Discrete(5) meta-actions
>>> env = gym.make("holo/Intersection-PaperTraffic-v0")   # the "paper" traffic profile
>>> env = gym.make("holo/Intersection-v0", traffic_profile="paper")  # the same
>>> env = gym.make("holo/Unseen-v0")                     # one of three held-out types per episode
"""

from gymnasium.envs.registration import register, registry

from holo_env.config import SCENARIOS, TRAFFIC_PROFILES, UNSEEN_SCENARIOS, EnvConfig, RewardConfig
from holo_env.env import HoloDrivingEnv
from holo_env.lane_graph import LaneGraph, LaneProjection
from holo_env.meta_actions import MetaAction, MetaActionConfig, meta_action_control
from holo_env.planning_state import PlanningState

__version__ = "0.1.0"

ENV_IDS = {
    "holo/MultiScenario-v0": None,
    "holo/Straight-v0": "straight",
    "holo/Merge-v0": "merge",
    "holo/Roundabout-v0": "roundabout",
    "holo/Intersection-v0": "intersection",
}
# The same envs on the "paper" traffic profile (``EnvConfig.traffic_profile``, ``holo_env.traffic.PaperTraffic``)
PAPER_TRAFFIC_IDS = {
    "holo/MultiScenario-PaperTraffic-v0": None,
    "holo/Straight-PaperTraffic-v0": "straight",
    "holo/Merge-PaperTraffic-v0": "merge",
    "holo/Roundabout-PaperTraffic-v0": "roundabout",
    "holo/Intersection-PaperTraffic-v0": "intersection",
}
# Held-out scenario types (``UNSEEN_SCENARIOS``): never in ``holo/MultiScenario-v0``'s draw;
# ``holo/Unseen-v0`` draws one of them per episode. ``traffic_profile="paper"`` works on each.
UNSEEN_ENV_IDS = {
    "holo/Unseen-v0": UNSEEN_SCENARIOS,
    "holo/TJunction-v0": ("tjunction",),
    "holo/Exit-v0": ("exit",),
    "holo/LaneDrop-v0": ("lane_drop",),
}


# Every scenario name (the four and the held-out types) -> its registered single-scenario ID
SCENARIO_ENV_IDS = {**{s: i for i, s in ENV_IDS.items() if s is not None},
                    **{s[0]: i for i, s in UNSEEN_ENV_IDS.items() if len(s) == 1}}


def scenario_env_id(scenario: str) -> str:
    """The registered single-scenario ID of a scenario name (``SCENARIO_ENV_IDS``):
    ``"intersection"`` -> ``"holo/Intersection-v0"``, ``"lane_drop"`` -> ``"holo/LaneDrop-v0"``."""
    if scenario not in SCENARIO_ENV_IDS:
        raise ValueError(f"unknown scenario {scenario!r}; valid names are {list(SCENARIO_ENV_IDS)}")
    return SCENARIO_ENV_IDS[scenario]


def _register() -> None:
    for env_id, scenario in {**ENV_IDS, **PAPER_TRAFFIC_IDS}.items():
        if env_id in registry:
            continue
        kwargs = {} if scenario is None else {"scenarios": (scenario,)}
        if env_id in PAPER_TRAFFIC_IDS:
            kwargs["traffic_profile"] = "paper"
        # The per-scenario time limit is enforced inside the env (it depends on the scenario drawn).
        # The entry point lives in the layer that has every action interface; named, not imported.
        register(id=env_id, entry_point="wrappers.registration:make_env", kwargs=kwargs)
    for env_id, scenarios in UNSEEN_ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point="wrappers.registration:make_env", kwargs={"scenarios": scenarios})


def _preload_in_forkserver() -> None:
    """Make SB3's ``SubprocVecEnv`` (forkserver workers) see the IDs without the user importing us.

    Its workers call ``gym.make(env_id)`` in a fresh process where nothing registered ``holo/``;
    forkserver children inherit the modules the server preloaded. Under the ``spawn`` start
    method use the module-qualified ID instead: ``gym.make("holo_env:holo/Merge-v0")``.
    """
    try:
        from multiprocessing import forkserver
    except ImportError:  # pragma: no cover  (no forkserver on this platform)
        return
    modules = list(getattr(forkserver._forkserver, "_preload_modules", ["__main__"]))
    if __name__ not in modules:
        forkserver.set_forkserver_preload(modules + [__name__])


_register()
_preload_in_forkserver()

__all__ = ["ENV_IDS", "PAPER_TRAFFIC_IDS", "UNSEEN_ENV_IDS", "SCENARIOS", "UNSEEN_SCENARIOS",
           "TRAFFIC_PROFILES", "EnvConfig", "RewardConfig", "HoloDrivingEnv", "LaneGraph",
           "LaneProjection", "MetaAction", "MetaActionConfig", "PlanningState", "meta_action_control",
           "SCENARIO_ENV_IDS", "scenario_env_id"]
