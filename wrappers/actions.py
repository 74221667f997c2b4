"""High-level (``Discrete(5)`` meta-actions) and low-level (``Box(-1, 1, (2,))``) action interfaces.

Both wrap an ``HoloDrivingEnv`` whose own action is ``[a, delta]`` in physical units, so the
reward's control term always sees the executed physical control.

Actions are checked, not coerced: a value the action space does not hold raises ``ValueError``
naming the wrapper, what it expects and what it got (``discrete_action``, ``box_action``), so
that ``1.5``, ``True`` or ``"1"`` cannot pass for a meta-action.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from holo_env.meta_actions import MetaAction
from holo_env.validation import is_real

META_ACTIONS = "the meta-actions are 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER"


def discrete_action(action, n: int, wrapper: str, expected: str, hint: str = "") -> int:
    """The index in ``0..n-1`` that ``action`` is, else ``ValueError``.

    Accepted: a Python int (an ``IntEnum`` such as ``MetaAction.FASTER`` too), a numpy integer
    scalar (what ``action_space.sample()`` and SB3's ``predict`` give) and an integer array of
    shape ``()`` or ``(1,)``. Not accepted, even when integral: bools (``True`` is an int to
    Python), floats (``4.9`` would truncate to 4) and strings.
    """
    value = action
    if isinstance(value, np.ndarray) and value.shape in ((), (1,)) and np.issubdtype(value.dtype, np.integer):
        value = value.reshape(())[()]  # np.issubdtype(bool, np.integer) is False: bool arrays stay out
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not 0 <= value < n:
        raise ValueError(f"{wrapper}: expected {expected} as an int, a numpy integer or an integer array of "
                         f"shape () or (1,), got {action!r}{'; ' + hint if hint else ''}")
    return int(value)


def box_action(action, wrapper: str) -> np.ndarray:
    """``action`` as a ``(2,)`` float64 array, else ``ValueError``: a numpy array of real numbers or a
    list / tuple of 2 numbers (not bools), finite, of shape ``(2,)``. The range is not checked."""
    array = None
    # each element of a list is checked: numpy would turn [True, 0.5] into [1.0, 0.5]
    if not isinstance(action, (list, tuple)) or all(is_real(x) for x in action):
        try:
            array = np.asarray(action)
        except (TypeError, ValueError):  # e.g. an object numpy cannot convert
            pass
    if array is None or array.dtype.kind not in "iuf" or array.shape != (2,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{wrapper}: expected a finite action of shape (2,), the normalised [a, delta] in "
                         f"[-1, 1] (a numpy array or a list of 2 numbers), got {action!r}")
    return array.astype(np.float64)


def normalised_control(action, wrapper: str, scale: np.ndarray) -> np.ndarray:
    """A normalised low-level action in physical units: ``box_action`` checked, clipped to [-1, 1]
    and scaled by ``scale`` ``(2,)`` (``[a_max, delta_max]``). Clipping before scaling is the env's
    clipping after it (the box is symmetric), and keeps a finite 1e39 from overflowing float32."""
    return np.clip(box_action(action, wrapper), -1.0, 1.0).astype(np.float32) * scale


class HighLevelAction(gym.ActionWrapper):
    """Meta-actions ``0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER`` through ``g``.

    Each step converts the meta-action with the env's ``meta_action_control`` (the paper's
    Markov model, recomputed from the current state) and executes the result;
    ``info["meta_action"]`` names the meta-action taken. The action must be an integer in 0..4
    (see ``discrete_action``); anything else raises ``ValueError``.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.action_space = spaces.Discrete(len(MetaAction))

    def _index(self, action) -> int:
        return discrete_action(action, len(MetaAction), "HighLevelAction", "a meta-action in 0..4", META_ACTIONS)

    def action(self, action) -> np.ndarray:
        return self.env.unwrapped.meta_action_control(self._index(action))

    def step(self, action):
        index = self._index(action)  # once: the same index is executed and named
        obs, reward, terminated, truncated, info = self.env.step(self.env.unwrapped.meta_action_control(index))
        info["meta_action"] = MetaAction(index).name
        return obs, reward, terminated, truncated, info


class LowLevelAction(gym.ActionWrapper):
    """``Box(-1, 1, (2,))`` mapped linearly to ``[a, delta]`` in ``[-a_max, a_max] x [-delta_max, delta_max]``.

    The action must be a finite ``(2,)`` array or a list of 2 numbers (see ``box_action``), else
    ``ValueError``. Finite values outside [-1, 1] are clipped to it (by the env, after scaling: the
    clipped value is what is executed and what the control reward sees), as SB3 clips a policy's
    actions to the box.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._scale = np.asarray(env.action_space.high, dtype=np.float32)
        if not np.allclose(env.action_space.low, -self._scale):
            raise ValueError("LowLevelAction needs a symmetric physical action box")
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def action(self, action) -> np.ndarray:
        return normalised_control(action, "LowLevelAction", self._scale)
