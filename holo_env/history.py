"""``MotionHistory``: the kinematics observation with each vehicle's recent past beside it.

A single frame shows where the other vehicles are and how fast they go, not whether one is
braking, starting a lane change or turning: the intent the traffic-aware expert reads from the
simulator. A car sees it as motion over time, so this wrapper appends to every kinematics row
the same vehicle's observed state ``stride``, ``2 stride``, ... control steps ago, re-expressed in
the *current* ego frame (``holo_env.observation.relative_rows``: position and velocity relative to
the ego now, heading relative to its heading now). Differences between the blocks are then
displacement, acceleration and yaw rate. What it reads is observable: the poses and speeds of
the vehicles in view at earlier steps, tracked by identity (what a perception stack's tracker
gives), nothing of their routes or controllers.

``kinematics`` becomes ``(max_vehicles, 7 * frames)``: block 0 (features 0-6) is the env's own
observation unchanged, block ``j`` the row's vehicle ``j * stride`` steps ago; row 0 (the ego) in
block ``j > 0`` is the ego's own past state relative to now, in the others' format. A vehicle
not tracked that far back (the episode's first steps, a vehicle that came into view since) repeats
its oldest tracked state: the first observation of an episode is its frame repeated ``frames``
times, deterministically. An absent row stays zero in every block. ``reset`` clears the history.

The network needs nothing new: ``agents.networks.policy.EgoAttentionEncoder`` embeds rows of
any width, and the output stays ``Discrete(5)`` for the high-level interface.
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from holo_env.observation import KINEMATICS_FEATURES, nearest_others, relative_rows
from holo_env.planning_state import kinematic_states, road_users, vehicle_state

DEFAULT_FRAMES = 4  # the current frame and three past ones, 1.2 s back in all...
# ...0.4 s apart at the 5 Hz control: a 5 m/s^2 braking is then a 2 m/s step (0.1 in the
# observation's units) and a turn at 0.5 rad/s a 0.2 rad one, well above the float noise
DEFAULT_STRIDE = 2


class MotionTracker:
    """The history of one episode: ``observe`` after each reset and step (``clear`` between episodes).

    :param frames: blocks per row (1: the env's observation unchanged).
    :param stride: control steps between blocks.
    """

    def __init__(self, frames: int = DEFAULT_FRAMES, stride: int = DEFAULT_STRIDE):
        for name, value in (("frames", frames), ("stride", stride)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= 100:
                raise ValueError(f"MotionHistory: {name} must be an integer in 1..100, got {value!r}")
        self.frames, self.stride = int(frames), int(stride)
        # past snapshots, newest last: {vehicle object: [px, py, psi, v]} (keyed by the object
        # itself, so that a vehicle removed from the road cannot hand its history to a new one)
        self._past: deque[dict] = deque(maxlen=(self.frames - 1) * self.stride + 1)

    def clear(self) -> None:
        self._past.clear()

    def observe(self, env, observation: dict) -> dict:
        """``observation`` (the ``HoloDrivingEnv`` ``env``'s, of its state now) with the past blocks."""
        if self.frames == 1:
            return observation
        env = env.unwrapped
        users = road_users(env.road, env.ego)
        ego, others = vehicle_state(env.ego), kinematic_states(users)[0]
        self._past.append({"ego": ego, **dict(zip(users, others))})
        near = nearest_others(ego, others, env.config)  # the rows of the env's own observation
        keys, now = ["ego"] + [users[i] for i in near], np.concatenate([ego[None], others[near]])
        width = len(KINEMATICS_FEATURES)
        kinematics = np.zeros((len(observation["kinematics"]), width * self.frames), np.float32)
        kinematics[:, :width] = observation["kinematics"]
        for j in range(1, self.frames):
            back = min(j * self.stride, len(self._past) - 1)
            past = np.stack([self._state_back(key, back, state) for key, state in zip(keys, now)])
            kinematics[:len(keys), j * width:(j + 1) * width] = relative_rows(ego, past, env.config)
        return {**observation, "kinematics": kinematics}

    def _state_back(self, key, back: int, now: np.ndarray) -> np.ndarray:
        """``(4,)``: ``key``'s state ``back`` snapshots ago, or the oldest one tracked since."""
        for snapshot in list(self._past)[-1 - back:]:  # oldest first
            if key in snapshot:
                return snapshot[key]
        return now


class MotionHistory(gym.ObservationWrapper):
    """Adds the recent past of each kinematics row (module docstring) to a ``holo_env`` env.

    :param frames: blocks per row (1: the env's observation unchanged).
    :param stride: control steps between blocks.
    """

    def __init__(self, env: gym.Env, frames: int = DEFAULT_FRAMES, stride: int = DEFAULT_STRIDE):
        super().__init__(env)
        self.tracker = MotionTracker(frames, stride)
        kin = env.observation_space["kinematics"]
        self.observation_space = spaces.Dict({
            **env.observation_space.spaces,
            "kinematics": spaces.Box(-1.0, 1.0, (kin.shape[0], kin.shape[1] * frames), np.float32)})

    def reset(self, **kwargs):
        self.tracker.clear()
        return super().reset(**kwargs)

    def observation(self, observation: dict) -> dict:
        return self.tracker.observe(self.env, observation)


def history_frames(model) -> int:
    """The frames an SB3 prior's kinematics input holds (1: the paper's single frame)."""
    return model.observation_space["kinematics"].shape[-1] // len(KINEMATICS_FEATURES)
