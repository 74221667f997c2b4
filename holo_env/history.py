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
its oldest tracked state: in the first observation of an episode every block holds each row's
vehicle now, deterministically. An absent row stays zero in every block. ``reset`` clears the
history. ``MotionTracker`` keeps it outside a wrapper (the benchmark's Prior, HOLO-MPPI's roll-out,
which continues it with the world model's predicted states), ``stacked_kinematics`` is the math.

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
from holo_env.validation import check_int

DEFAULT_FRAMES = 4  # the current frame and three past ones, 1.2 s back in all...
# ...0.4 s apart at the 5 Hz control: a 5 m/s^2 braking is then a 2 m/s step (0.1 in the
# observation's units) and a turn at 0.5 rad/s a 0.2 rad one, well above the float noise
DEFAULT_STRIDE = 2


def stacked_kinematics(current: np.ndarray, ego_past: np.ndarray, others_past: np.ndarray, frames: int,
                       stride: int, config) -> np.ndarray:
    """The history observation: ``current`` ``(V, 7)`` (the env's kinematics of ``ego_past[0]`` and
    ``others_past[0]``) with each row's vehicle ``j * stride`` steps back beside it.

    :param ego_past: ``(B + 1, 4)`` the ego's ``[px, py, psi, v]``, ``b`` steps back at index ``b``;
        ``others_past``: ``(B + 1, M, 4)`` the others' (in one order). Further back than ``B``: ``B``.
    :return: ``(V, 7 * frames)`` float32.
    """
    width = len(KINEMATICS_FEATURES)
    out = np.zeros((len(current), width * frames), np.float32)
    out[:, :width] = current
    ego = ego_past[0]
    near = nearest_others(ego, others_past[0], config)  # the rows of ``current``
    for j in range(1, frames):
        back = min(j * stride, len(ego_past) - 1)
        past = np.concatenate([ego_past[back][None], others_past[back][near]])
        out[:1 + len(near), j * width:(j + 1) * width] = relative_rows(ego, past, config)
    return out


class MotionTracker:
    """The history of the episode an env runs: ``observe`` once per step (each reset and step);
    a new episode (``HoloDrivingEnv.episode``) starts a new history.

    :param frames: blocks per row (1: the env's observation unchanged).
    :param stride: control steps between blocks.
    """

    def __init__(self, frames: int = DEFAULT_FRAMES, stride: int = DEFAULT_STRIDE):
        check_int("MotionHistory", "frames", frames, 1, 100)
        check_int("MotionHistory", "stride", stride, 1, 100)
        self.frames, self.stride = int(frames), int(stride)
        # past snapshots, newest last: {vehicle object: [px, py, psi, v]} (keyed by the object
        # itself, so that a vehicle removed from the road cannot hand its history to a new one)
        self._past: deque[dict] = deque(maxlen=(self.frames - 1) * self.stride + 1)
        self._moment = None  # (episode, step) of the newest snapshot

    def clear(self) -> None:
        self._past.clear()
        self._moment = None

    def record(self, env) -> tuple[np.ndarray, np.ndarray]:
        """The states now and back (``stacked_kinematics``' ``ego_past``, ``others_past``, the others
        in ``env.neighbour_states()``'s order; a vehicle tracked for less long repeats its oldest
        state). Recording twice in one step keeps one snapshot."""
        env = env.unwrapped
        users = road_users(env.road, env.ego)
        ego, others = vehicle_state(env.ego), kinematic_states(users)[0]
        moment = (env.episode, env.steps)
        if self._moment is not None and moment[0] != self._moment[0]:
            self._past.clear()
        if moment != self._moment:
            self._past.append({"ego": ego, **dict(zip(users, others))})
        else:
            self._past[-1] = {"ego": ego, **dict(zip(users, others))}
        self._moment = moment
        ego_past, others_past = [ego], [others]
        for snapshot in list(self._past)[-2::-1]:  # one step back, two, ...
            ego_past.append(snapshot["ego"])
            others_past.append(np.array([snapshot.get(u, newer) for u, newer in zip(users, others_past[-1])])
                               .reshape(-1, 4))
        return np.stack(ego_past), np.stack(others_past)

    def observe(self, env, observation: dict) -> dict:
        """``observation`` (``env``'s, of its state now) with the past blocks."""
        if self.frames == 1:
            return observation
        ego_past, others_past = self.record(env)
        kinematics = stacked_kinematics(observation["kinematics"], ego_past, others_past, self.frames, self.stride,
                                        env.unwrapped.config)
        return {**observation, "kinematics": kinematics}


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
    """The frames an SB3 prior's kinematics input holds (1: the paper's single frame, or a prior
    without a ``Dict`` observation space, e.g. a plain callable)."""
    space = getattr(getattr(model, "observation_space", None), "spaces", {}).get("kinematics")
    return 1 if space is None else space.shape[-1] // len(KINEMATICS_FEATURES)
