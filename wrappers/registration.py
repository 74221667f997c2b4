"""The entry point of the registered IDs, ``gym.make(id, action_type=...)``: where the layers meet.

``holo_env`` registers the IDs under this entry point by name and imports nothing above itself;
this module composes the env with the action interface asked for. Only the ``mppi*`` interfaces
bring in the planner (``agents.planning.mppi_policy``, hence torch), and only when asked for, so an env
with the physical, high or low interface never imports torch or ``agents``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from holo_env.env import HoloDrivingEnv
from wrappers.actions import HighLevelAction, LowLevelAction
from wrappers.mppi import MPPIAction

ACTION_TYPES = ("physical", "high", "low", "mppi", "mppi-high", "mppi-low")
MPPI_PRIOR_TYPES = {"mppi": "none", "mppi-high": "high", "mppi-low": "low"}


def make_env(action_type: str = "physical", setup: Any = None, **kwargs: Any) -> gym.Env:
    """The env of a registered ID with one of the action interfaces.

    :param action_type: ``"physical"`` (default): ``Box(2)`` ``[a, delta]`` in m/s^2 and rad;
        ``"high"``: ``Discrete(5)`` meta-actions through ``g`` (``wrappers.HighLevelAction``);
        ``"low"``: ``Box(-1, 1, (2,))`` scaled to the physical bounds (``wrappers.LowLevelAction``).
        ``"mppi"``: vanilla MPPI drives (``Discrete(1)``); ``"mppi-high"`` / ``"mppi-low"``: the
        agent's meta-action / normalised low-level action is MPPI's prior (``wrappers.MPPIAction``).
    :param setup: the MPPI interfaces' planner setup (``agents.planning.setup``: ``"ours"``, the
        default, ``"paper"`` or a ``PlannerSetup``); the planner's own, the env's ``g`` stays the paper's.
    :param kwargs: ``render_mode`` and ``EnvConfig`` overrides, passed to ``HoloDrivingEnv``.
    """
    if action_type not in ACTION_TYPES:
        raise ValueError(f"action_type must be one of {list(ACTION_TYPES)}, got {action_type!r}")
    if setup is not None and action_type not in MPPI_PRIOR_TYPES:
        raise ValueError(f"setup= is the planner's, for the MPPI action types {list(MPPI_PRIOR_TYPES)}; "
                         f"action_type {action_type!r} has no planner")
    env = HoloDrivingEnv(**kwargs)
    if action_type == "physical":
        return env
    if action_type in MPPI_PRIOR_TYPES:
        from agents.planning.mppi_policy import MPPIRefiner  # the planner, only for the MPPI interfaces

        planner = MPPIRefiner(env, MPPI_PRIOR_TYPES[action_type], **({} if setup is None else {"setup": setup}))
        return MPPIAction(env, planner)
    return HighLevelAction(env) if action_type == "high" else LowLevelAction(env)


make_env.metadata = HoloDrivingEnv.metadata  # gym.make reads the render modes from the entry point
