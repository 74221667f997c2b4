"""The analytic half of one world-model step, compiled (numba): the HOLO-MPPI roll-out's fast path.

``HybridWorldModel.advance`` moves the states (``predicted_step``), shifts the image and adds the
learned residual (``next_image``) and recomputes the kinematics and goal observations
(``holo_env.observation``): a dozen small numpy and torch calls per predicted step, H - 1 times
per control step, whose dispatch costs more than their arithmetic. ``world_step`` does the same arithmetic in one
compiled call; ``tests/test_compiled.py`` compares it with the reference functions along
roll-outs in every scenario.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agents.planning.compiled_dynamics import bicycle_step_one


@njit(cache=True)
def _to_ego_frame(x, y, cos_psi, sin_psi):
    return cos_psi * x + sin_psi * y, -sin_psi * x + cos_psi * y


@njit(cache=True)
def _clip(x, bound):
    return min(max(x, -bound), bound)


@njit(cache=True)
def world_step(ego, neighbours, action, image, residual, goal, dt, half_wheelbase, image_scale, max_vehicles,
               perception_range, position_scale, speed_scale, goal_bound):
    """One step of ``predicted_step`` + ``next_image`` + the observations.

    :param ego: ``(4,)``; ``neighbours``: ``(M, 4)``; ``action``: ``(2,)`` physical ``[a, delta]``.
    :param image: ``(n, n)`` float32 in [0, 1]; ``residual``: ``(n, n)`` float32, or ``(0, 0)`` for ``T`` alone.
    :param goal: ``(2,)`` world goal; the rest: the env's ``EnvConfig`` values and ``GOAL_BOUND``.
    :return: ``(next ego (4,), next neighbours (M, 4), next image (n, n) float32, kinematics
        (max_vehicles, 7) float32, goal observation (2,) float32)``.
    """
    px, py, psi, v = ego[0], ego[1], ego[2], ego[3]
    nx, ny, npsi, nv, cos_psi, sin_psi = bicycle_step_one(px, py, psi, math.cos(psi), math.sin(psi), v, action[0],
                                                          action[1], dt, half_wheelbase)
    next_ego = np.array([nx, ny, npsi, nv])
    m = neighbours.shape[0]
    others = neighbours.copy()
    for i in range(m):  # constant velocity in the world frame
        others[i, 0] += dt * neighbours[i, 3] * math.cos(neighbours[i, 2])
        others[i, 1] += dt * neighbours[i, 3] * math.sin(neighbours[i, 2])
    # T: the view moves by the whole-pixel shift of the ego (holo_env.bev.ego_pixel), then the residual
    dx = int(math.floor(nx / image_scale)) - int(math.floor(px / image_scale))
    dy = int(math.floor(ny / image_scale)) - int(math.floor(py / image_scale))
    n_rows, n_cols = image.shape
    next_image = np.zeros_like(image)
    for r in range(max(0, -dy), min(n_rows, n_rows - dy)):
        for c in range(max(0, -dx), min(n_cols, n_cols - dx)):
            next_image[r, c] = image[r + dy, c + dx]
    if residual.shape[0]:
        for r in range(n_rows):
            for c in range(n_cols):
                next_image[r, c] = min(max(next_image[r, c] + residual[r, c], np.float32(0.0)), np.float32(1.0))
    # the observations of the new states (holo_env.observation)
    kinematics = np.zeros((max_vehicles, 7), dtype=np.float32)
    kinematics[0, 0], kinematics[0, 3], kinematics[0, 5], kinematics[0, 6] = 1.0, nv / speed_scale, cos_psi, sin_psi
    distance = np.empty(m)
    for i in range(m):
        distance[i] = math.hypot(others[i, 0] - nx, others[i, 1] - ny)
    order = np.argsort(distance, kind="mergesort")  # stable, as the reference's
    ego_vx, ego_vy = nv * math.cos(npsi), nv * math.sin(npsi)
    row = 1
    for i in order:
        if row >= max_vehicles:
            break
        if distance[i] > perception_range:
            continue
        rel_x, rel_y = _to_ego_frame(others[i, 0] - nx, others[i, 1] - ny, cos_psi, sin_psi)
        vel_x, vel_y = _to_ego_frame(others[i, 3] * math.cos(others[i, 2]) - ego_vx,
                                     others[i, 3] * math.sin(others[i, 2]) - ego_vy, cos_psi, sin_psi)
        kinematics[row, 0] = 1.0
        kinematics[row, 1], kinematics[row, 2] = _clip(rel_x / position_scale, 1.0), _clip(rel_y / position_scale, 1.0)
        kinematics[row, 3], kinematics[row, 4] = _clip(vel_x / speed_scale, 1.0), _clip(vel_y / speed_scale, 1.0)
        kinematics[row, 5] = _clip(math.cos(others[i, 2] - npsi), 1.0)
        kinematics[row, 6] = _clip(math.sin(others[i, 2] - npsi), 1.0)
        row += 1
    gx, gy = _to_ego_frame(goal[0] - nx, goal[1] - ny, cos_psi, sin_psi)
    goal_observation = np.array([_clip(gx / position_scale, goal_bound), _clip(gy / position_scale, goal_bound)],
                                dtype=np.float32)
    return next_ego, others, next_image, kinematics, goal_observation
