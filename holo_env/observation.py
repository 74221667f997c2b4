"""The observation as pure functions of world states (env, world model and the stock-env wrapper).

Frames and normalisation are documented in ``holo_env.env``: row 0 the ego with its speed and
world heading, then up to ``max_vehicles - 1`` others within ``perception_range``, nearest first,
relative to the ego and rotated into its frame (x forward, y to its right); the goal likewise.
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces
from numba import njit

from holo_env.bev import EGO, OTHER
from holo_env.config import EnvConfig
from holo_env.geometry import world_velocity

KINEMATICS_FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
GOAL_BOUND = 10.0  # the goal observation is clipped to +-10 (1 km at the default scale)


def to_ego_frame(vectors: np.ndarray, heading: float) -> np.ndarray:
    """World vectors ``(..., 2)`` expressed in a frame rotated by ``heading`` (x forward, y right)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * vectors[..., 0] + s * vectors[..., 1], -s * vectors[..., 0] + c * vectors[..., 1]], -1)


def nearest_others(ego: np.ndarray, others: np.ndarray, config: EnvConfig) -> np.ndarray:
    """Indices into ``others`` ``(M, 4)`` of the rows 1.. of the kinematics observation: the others
    within ``perception_range`` of ``ego``, nearest first, at most ``max_vehicles - 1``."""
    if len(others) == 0:
        return np.zeros(0, dtype=int)
    rel = others[:, :2] - np.asarray(ego[:2])
    dist = np.hypot(rel[:, 0], rel[:, 1])
    near = np.nonzero(dist <= config.perception_range)[0]
    return near[np.argsort(dist[near], kind="stable")][: config.max_vehicles - 1]


def relative_rows(ego: np.ndarray, states: np.ndarray, config: EnvConfig) -> np.ndarray:
    """``(K, 7)`` rows ``[1, x, y, vx, vy, cos, sin]`` of ``states`` ``(K, 4)`` relative to ``ego``
    ``(4,)``, in its frame, normalised and clipped to [-1, 1] (the other vehicles' rows)."""
    px, py, psi, _ = ego
    rel = states[:, :2] - np.array([px, py])
    rel_v = world_velocity(states) - world_velocity(np.asarray(ego, dtype=float))
    rows = np.concatenate([
        np.ones((len(states), 1)),
        to_ego_frame(rel, psi) / config.position_scale,
        to_ego_frame(rel_v, psi) / config.speed_scale,
        np.stack([np.cos(states[:, 2] - psi), np.sin(states[:, 2] - psi)], -1)], -1)
    return np.clip(rows, -1.0, 1.0)


def kinematics_observation(ego: np.ndarray, others: np.ndarray, config: EnvConfig) -> np.ndarray:
    """``(max_vehicles, 7)`` float32 rows ``[presence, x, y, vx, vy, cos psi, sin psi]``.

    :param ego: ``(4,)`` ``[px, py, psi, v]``; ``others``: ``(M, 4)`` the other vehicles and obstacles.
    """
    return _kinematics_rows(np.asarray(ego, dtype=float), np.asarray(others, dtype=float).reshape(-1, 4),
                            config.max_vehicles, float(config.perception_range), float(config.position_scale),
                            float(config.speed_scale))


@njit(cache=True)
def _kinematics_rows(ego, others, max_vehicles, perception_range, position_scale, speed_scale):
    """``kinematics_observation`` in one compiled loop: ``nearest_others`` and ``relative_rows``
    in their numpy order of operations (the same float32 rows; ``tests/test_observation.py``)."""
    px, py, psi, v = ego[0], ego[1], ego[2], ego[3]
    kin = np.zeros((max_vehicles, 7), np.float32)
    c, s = math.cos(psi), math.sin(psi)
    kin[0, 0], kin[0, 3], kin[0, 5], kin[0, 6] = 1.0, v / speed_scale, c, s
    distance = np.empty(len(others))
    for i in range(len(others)):
        distance[i] = math.hypot(others[i, 0] - px, others[i, 1] - py)
    order = np.argsort(distance, kind="mergesort")  # stable: of equal distances, the first listed
    ego_vx, ego_vy = v * c, v * s
    row = 1
    for i in order:
        if row >= max_vehicles or not distance[i] <= perception_range:
            break
        rx, ry = others[i, 0] - px, others[i, 1] - py
        dvx = others[i, 3] * math.cos(others[i, 2]) - ego_vx
        dvy = others[i, 3] * math.sin(others[i, 2]) - ego_vy
        values = (1.0, (c * rx + s * ry) / position_scale, (-s * rx + c * ry) / position_scale,
                  (c * dvx + s * dvy) / speed_scale, (-s * dvx + c * dvy) / speed_scale,
                  math.cos(others[i, 2] - psi), math.sin(others[i, 2] - psi))
        for k in range(7):
            kin[row, k] = min(max(values[k], -1.0), 1.0)
        row += 1
    return kin


def goal_observation(ego: np.ndarray, goal: np.ndarray, config: EnvConfig) -> np.ndarray:
    """``(2,)`` float32: the goal in the ego frame / ``position_scale``, clipped to +-``GOAL_BOUND``."""
    vector = to_ego_frame(np.asarray(goal) - ego[:2], ego[2]) / config.position_scale
    return np.clip(vector, -GOAL_BOUND, GOAL_BOUND).astype(np.float32)


def observation_space(config: EnvConfig) -> spaces.Dict:
    """The ``Dict`` observation space of ``observe`` (``holo_env.env`` documents each key)."""
    n = config.image_size
    return spaces.Dict({
        "kinematics": spaces.Box(-1.0, 1.0, (config.max_vehicles, len(KINEMATICS_FEATURES)), np.float32),
        "image": spaces.Box(0, 255, (1, n, n), np.uint8),
        "goal": spaces.Box(-GOAL_BOUND, GOAL_BOUND, (2,), np.float32),
    })


def observe(ego: np.ndarray, ego_size, others: np.ndarray, sizes: np.ndarray, goal: np.ndarray, bev,
            config: EnvConfig) -> dict[str, np.ndarray]:
    """The observation of ``observation_space``: kinematics, the bird's-eye view (``bev``, a
    ``holo_env.bev.BirdsEyeView`` of the road's lane graph) and the goal.

    :param ego: ``(4,)`` ``[px, py, psi, v]``; ``ego_size``: its ``[length, width]`` [m].
    :param others: ``(M, 4)`` the other vehicles and obstacles; ``sizes``: ``(M, 2)`` theirs.
    :param goal: ``(2,)`` [m].
    """
    # the others drawn first and the ego last, so the ego stays visible where they overlap
    positions = np.vstack([others[:, :2], np.asarray(ego[:2])[None]])
    headings = np.r_[others[:, 2], ego[2]]
    draw_sizes = np.vstack([sizes, np.asarray(ego_size, dtype=float)[None]])
    values = np.r_[np.full(len(others), OTHER), EGO].astype(np.uint8)
    return {"kinematics": kinematics_observation(ego, others, config),
            "image": bev.render(np.asarray(ego[:2]), positions, headings, draw_sizes, values),
            "goal": goal_observation(ego, goal, config)}
