"""High-level (``Discrete(5)`` meta-actions) and low-level (``Box(-1, 1, (2,))``) action interfaces.

Both wrap an ``HoloDrivingEnv`` whose own action is ``[a, delta]`` in physical units, so the
reward's control term always sees the executed physical control.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from holo_env.meta_actions import MetaAction


class HighLevelAction(gym.ActionWrapper):
    """Meta-actions ``0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER`` through ``g``.

    Each step converts the meta-action with the env's ``meta_action_control`` (the paper's
    Markov model, recomputed from the current state) and executes the result;
    ``info["meta_action"]`` names the meta-action taken.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.action_space = spaces.Discrete(len(MetaAction))

    def action(self, action) -> np.ndarray:
        if not self.action_space.contains(np.int64(np.asarray(action).reshape(()))
                                          if np.asarray(action).size == 1 else action):
            raise ValueError(f"HighLevelAction: expected a meta-action in 0..4, got {action!r}")
        return self.env.unwrapped.meta_action_control(int(np.asarray(action).reshape(())))

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["meta_action"] = MetaAction(int(np.asarray(action).reshape(()))).name
        return obs, reward, terminated, truncated, info


class LowLevelAction(gym.ActionWrapper):
    """``Box(-1, 1, (2,))`` mapped linearly to ``[a, delta]`` in ``[-a_max, a_max] x [-delta_max, delta_max]``.

    Values outside [-1, 1] are clipped by the env after scaling; NaN / inf raise there.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._scale = np.asarray(env.action_space.high, dtype=np.float32)
        if not np.allclose(env.action_space.low, -self._scale):
            raise ValueError("LowLevelAction needs a symmetric physical action box")
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def action(self, action) -> np.ndarray:
        return np.asarray(action, dtype=np.float32) * self._scale
