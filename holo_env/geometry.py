"""The analytic models shared by the simulator and the planner: bicycle dynamics and SAT collision.

Every function is a pure, batched function over leading dimensions and accepts numpy arrays or
torch tensors (the output has the input's type). Letters in shapes: ``...`` any batch dimensions
(for the planner ``(K, H)`` or ``(K, H, N)``).

Frames: highway-env's world frame (x right, y down, so a positive heading turns clockwise on
screen and lane ids increase to the right).
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

from holo_env.limits import LIMITS

VEHICLE_LENGTH = 5.0  # [m] highway-env's Vehicle.LENGTH
VEHICLE_WIDTH = 2.0  # [m] highway-env's Vehicle.WIDTH
HALF_WHEELBASE = VEHICLE_LENGTH / 2  # [m] the paper's l: highway-env divides by LENGTH / 2


def is_torch(x: Any) -> bool:
    """Whether ``x`` is a torch tensor, without importing torch (the env itself never needs it)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def array_module(x: Any):
    """``torch`` for a tensor, ``numpy`` otherwise: lets one formula serve both."""
    return sys.modules["torch"] if is_torch(x) else np


def clamp(x, low, high):
    """Elementwise clip of ``x`` to ``[low, high]``; the bounds may be scalars or arrays of ``x``'s type."""
    if is_torch(x):
        torch = array_module(x)
        as_tensor = lambda b: torch.as_tensor(b, dtype=x.dtype, device=x.device)  # noqa: E731
        return torch.clamp(x, as_tensor(low), as_tensor(high))
    return np.clip(x, low, high)


def wrap_to_pi(angle):
    """Wrap angles to [-pi, pi]. Shape preserved. (``round`` is much cheaper than ``%`` in torch.)"""
    xp = array_module(angle)
    return angle - (2 * math.pi) * xp.round(angle / (2 * math.pi))


def bicycle_step(state, control, dt: float = LIMITS.control_period, half_wheelbase: float = HALF_WHEELBASE):
    """One explicit-Euler step of the paper's kinematic bicycle model (highway-env's ``Vehicle.step``).

    ``beta = arctan(tan(delta) / 2)``; position moves along ``psi + beta`` at the *current* speed,
    then ``psi += v sin(beta) / l * dt`` and ``v += a * dt``.

    :param state: ``(..., 4)`` rows ``[px, py, psi, v]`` in [m, m, rad, m/s].
    :param control: ``(..., 2)`` rows ``[a, delta]`` in [m/s^2, rad]; broadcast against ``state``.
    :param dt: integration step [s]; the env's control period is 0.2 s.
    :return: ``(..., 4)`` the next state.
    """
    xp = array_module(state)
    px, py, psi, v = state[..., 0], state[..., 1], state[..., 2], state[..., 3]
    accel, steer = control[..., 0], control[..., 1]
    beta = xp.arctan(0.5 * xp.tan(steer))
    next_state = [
        px + v * xp.cos(psi + beta) * dt,
        py + v * xp.sin(psi + beta) * dt,
        psi + v * xp.sin(beta) / half_wheelbase * dt,
        v + accel * dt,
    ]
    broadcast = np.broadcast_arrays if xp is np else xp.broadcast_tensors
    return xp.stack(broadcast(*next_state), -1)


def world_velocity(states):
    """Velocity vectors of ``(..., 4)`` states ``[px, py, psi, v]``: ``(..., 2)`` [m/s], world frame."""
    xp = array_module(states)
    return states[..., 3:4] * xp.stack([xp.cos(states[..., 2]), xp.sin(states[..., 2])], -1)


def constant_velocity(states, time):
    """The neighbours' motion model of the planner, the world model and the cost: each vehicle
    keeps its heading and speed.

    :param states: ``(..., 4)`` ``[px, py, psi, v]``; ``time``: [s], a scalar or an array that
        broadcasts against ``states[..., :1]`` (e.g. ``(T, 1, 1)`` against ``(N, 4)`` for
        ``T`` prediction times).
    :return: the states after ``time``: positions moved, heading and speed unchanged, the
        broadcast shape of ``(..., 4)``.
    """
    xp = array_module(states)
    position = states[..., :2] + time * world_velocity(states)
    rest = states[..., 2:] + 0 * time  # broadcast to the positions' shape
    return xp.cat([position, rest], -1) if xp is not np else np.concatenate([position, rest], -1)


def rectangle_axes(heading):
    """Unit body axes of oriented rectangles.

    :param heading: ``(...)`` [rad].
    :return: ``(longitudinal, lateral)``, each ``(..., 2)``.
    """
    xp = array_module(heading)
    c, s = xp.cos(heading), xp.sin(heading)
    return xp.stack([c, s], -1), xp.stack([-s, c], -1)


def rectangles_overlap(center_a, heading_a, size_a, center_b, heading_b, size_b):
    """Separating-axis test between oriented rectangles (the paper's collision check).

    Two rectangles are separated iff, on one of the four body axes ``a`` (two per rectangle),
    ``|T . a| > r_a(a) + r_b(a)``, with ``T`` the centre displacement and ``r(a)`` the projected
    half-extent. All arguments broadcast against each other.

    :param center_a: ``(..., 2)`` [m].
    :param heading_a: ``(...)`` [rad].
    :param size_a: ``(..., 2)`` ``[length, width]`` [m].
    :param center_b, heading_b, size_b: the same for the other rectangle.
    :return: ``(...)`` bool, True where the rectangles intersect (touching counts as overlap).
    """
    xp = array_module(center_a)
    long_a, lat_a = rectangle_axes(heading_a)
    long_b, lat_b = rectangle_axes(heading_b)
    half_a = 0.5 * size_a
    half_b = 0.5 * size_b
    delta = center_b - center_a
    separated = None
    for axis in (long_a, lat_a, long_b, lat_b):
        radius_a = half_a[..., 0] * xp.abs((long_a * axis).sum(-1)) + half_a[..., 1] * xp.abs(
            (lat_a * axis).sum(-1)
        )
        radius_b = half_b[..., 0] * xp.abs((long_b * axis).sum(-1)) + half_b[..., 1] * xp.abs(
            (lat_b * axis).sum(-1)
        )
        gap = xp.abs((delta * axis).sum(-1)) > radius_a + radius_b
        separated = gap if separated is None else separated | gap
    return ~separated


def rectangle_corners(center, heading, size):
    """Corners of oriented rectangles, counter-clockwise in the body frame.

    :param center: ``(..., 2)``; ``heading``: ``(...)``; ``size``: ``(..., 2)`` ``[length, width]``.
    :return: ``(..., 4, 2)``.
    """
    xp = array_module(center)
    long_axis, lat_axis = rectangle_axes(heading)
    half_l = 0.5 * size[..., 0:1]
    half_w = 0.5 * size[..., 1:2]
    corners = [
        center + half_l * long_axis + half_w * lat_axis,
        center - half_l * long_axis + half_w * lat_axis,
        center - half_l * long_axis - half_w * lat_axis,
        center + half_l * long_axis - half_w * lat_axis,
    ]
    return xp.stack(corners, -2)


def point_segment_distance_scalar(point, seg_start, seg_end) -> float:
    """``point_segment_distance`` of one point and one segment (2-sequences), in its order of
    operations on floats: the env's arrival test each sub-step, where numpy's per-call cost was most of it."""
    px, py = float(point[0]), float(point[1])
    sx, sy = float(seg_start[0]), float(seg_start[1])
    dx, dy = float(seg_end[0]) - sx, float(seg_end[1]) - sy
    length_sq = dx * dx + dy * dy
    t = min(max(((px - sx) * dx + (py - sy) * dy) / (length_sq if length_sq > 0 else 1.0), 0.0), 1.0)
    ex, ey = px - (sx + t * dx), py - (sy + t * dy)
    return math.sqrt(ex * ex + ey * ey)


def point_segment_distance(points, seg_start, seg_end):
    """Euclidean distance from points to segments.

    :param points: ``(..., 2)``; ``seg_start``, ``seg_end``: ``(..., 2)``, broadcast together.
    :return: ``(...)`` [m].
    """
    xp = array_module(points)
    direction = seg_end - seg_start
    length_sq = (direction * direction).sum(-1)
    safe = xp.where(length_sq > 0, length_sq, xp.ones_like(length_sq))
    t = xp.clip(((points - seg_start) * direction).sum(-1) / safe, 0.0, 1.0)
    closest = seg_start + t[..., None] * direction
    return xp.sqrt(((points - closest) ** 2).sum(-1))
