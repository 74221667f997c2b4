"""The MPPI-refined action interface: the agent's action becomes MPPI's prior.

``gym.make(id, action_type="mppi")`` is vanilla MPPI (``Discrete(1)``: there is nothing to
choose, the planner drives); ``"mppi-high"`` takes meta-actions (``Discrete(5)``) and
``"mppi-low"`` normalised low-level actions (``Box(-1, 1, (2,))``) as priors. Each step plans
with ``agents.mppi_policy.MPPIRefiner`` and executes the first refined control;
``info["mppi"]`` carries the effective sample size.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class MPPIAction(gym.Wrapper):
    """MPPI around the agent's action (see the module docstring).

    :param env: an ``HoloDrivingEnv`` with its physical ``[a, delta]`` action.
    :param prior_type: ``"none"``, ``"high"`` or ``"low"``.
    :param refiner_kwargs: ``mppi_config``, ``cost_config``, ``seed``, ``num_threads`` of ``MPPIRefiner``.
    """

    def __init__(self, env: gym.Env, prior_type: str = "none", **refiner_kwargs: Any):
        from agents.mppi_policy import MPPIRefiner  # agents builds on holo_env and wrappers

        super().__init__(env)
        self.refiner = MPPIRefiner(env, prior_type, **refiner_kwargs)
        self.prior_type = prior_type
        self._scale = np.asarray(env.action_space.high, dtype=np.float32)
        self.action_space = {"none": spaces.Discrete(1), "high": spaces.Discrete(5),
                             "low": spaces.Box(-1.0, 1.0, (2,), np.float32)}[prior_type]

    def reset(self, **kwargs):
        self.refiner.reset()
        return self.env.reset(**kwargs)

    def step(self, action=None):
        if self.prior_type == "high" and not self.action_space.contains(int(np.asarray(action).reshape(()))):
            raise ValueError(f"MPPIAction: expected a meta-action in 0..4, got {action!r}")
        agent_action = None if self.prior_type == "none" else (
            np.asarray(action, dtype=np.float32) * self._scale if self.prior_type == "low" else action)
        control = self.refiner(agent_action)
        obs, reward, terminated, truncated, info = self.env.step(control)
        info["mppi"] = {"effective_sample_size": self.refiner.last_result.effective_sample_size}
        return obs, reward, terminated, truncated, info
