"""The meta-action model ``g`` for one state, compiled (numba): the HOLO-MPPI roll-out's fast path.

HOLO-MPPI evaluates ``g(x_t, h_t)`` once per predicted step, H times per control step, each time for
a single state. ``holo_env.meta_actions.meta_action_control`` is batched numpy/torch and spends
~0.2 ms per single-state call in dispatch; this is the same controller (its docstring has the
equations) as one compiled function of ~2 us. ``tests/test_compiled.py`` compares both on states
of every scenario.

Departure: the current lane is searched over every segment of the graph; the batched query looks
up a spatial grid instead when the graph has more than ``lane_graph.BROADCAST_SEGMENTS`` segments
(none of the four scenarios has), which is exact within ~3 m of a lane.
"""

from __future__ import annotations

import functools
import math
import weakref

import numpy as np
from numba import njit

from agents.planning.compiled_dynamics import bicycle_step_one
from agents.planning.compiled_lanes import (LANE, WIDTH, distance_to_lane, lane_heading, project_on_lane,
                                            project_point, segment_table, wrap_to_pi)
from holo_env.lane_graph import LaneGraph
from holo_env.meta_actions import DEFAULT_CONFIG, MetaAction, MetaActionConfig

_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # LaneGraph -> its tables (graphs are immutable)


@njit(cache=True)
def _control(px, py, psi, v, action, goal_branch, query, segments, lane_first, lane_length, left, right, grid, gains):
    speed_gain, max_accel, lookahead, lateral_gain, max_correction, heading_gain, max_steer, tan_margin, \
        min_speed, half_wheelbase, max_speedup = gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], \
        gains[6], gains[7], gains[8], gains[9], gains[10]
    # longitudinal: the next speed of the grid up or down from the nearest one
    nearest, gap = 0, math.inf
    for i in range(grid.shape[0]):
        if abs(grid[i] - v) < gap:
            nearest, gap = i, abs(grid[i] - v)
    index = nearest + (1 if action == 3 else -1 if action == 4 else 0)
    index = min(max(index, 0), grid.shape[0] - 1)
    accel = min(max(speed_gain * (grid[index] - v), -max_accel), max_speedup)
    # lateral: the target lane, then the cascaded lane-tracking controller
    row = project_point(px, py, psi, query)[0]
    lane = int(query[row, LANE])
    if goal_branch.shape[0] > 0 and goal_branch[lane] >= 0:  # meta_actions.on_goal_branch
        other = goal_branch[lane]
        first, last = lane_first[other], lane_first[other + 1]
        if distance_to_lane(px, py, segments, first, last) <= 0.5 * segments[first, WIDTH]:
            lane = other
    if action == 0:
        lane = left[lane]
    elif action == 2:
        lane = right[lane]
    first, last = lane_first[lane], lane_first[lane + 1]
    s, d = project_on_lane(px, py, segments, first, last)
    heading_ahead = lane_heading(segments, first, last, lane_length[lane], s + v * lookahead)
    nz_speed = max(abs(v), min_speed) if v >= 0 else -max(abs(v), min_speed)
    correction = min(max(math.asin(min(max(-lateral_gain * d / nz_speed, -1.0), 1.0)), -max_correction),
                     max_correction)
    yaw_rate = heading_gain * wrap_to_pi(heading_ahead + correction - psi)
    slip = math.asin(min(max(half_wheelbase * yaw_rate / nz_speed, -1.0), 1.0))
    slip = min(max(slip, -math.pi / 2 + tan_margin), math.pi / 2 - tan_margin)
    steer = min(max(math.atan(2.0 * math.tan(slip)), -max_steer), max_steer)
    return accel, steer


def _tables(graph: LaneGraph) -> tuple:
    tables = _TABLES.get(graph)
    if tables is None:
        tables = (segment_table(graph), segment_table(graph, query_order=False),
                  np.asarray(graph.lane_first_segment, dtype=np.int64), np.asarray(graph.lengths, dtype=np.float64),
                  np.asarray(graph.left_choice, dtype=np.int64), np.asarray(graph.right_choice, dtype=np.int64))
        _TABLES[graph] = tables
    return tables


@functools.lru_cache(maxsize=8)
def _gains(c: MetaActionConfig) -> tuple[np.ndarray, np.ndarray]:
    """The speed grid and the gains of ``g`` as arrays (a config is frozen: built once)."""
    return np.asarray(c.speed_grid, dtype=np.float64), np.array(
        [c.speed_gain, c.max_accel, c.lookahead_time, c.lateral_gain, c.max_heading_correction, c.heading_gain,
         c.max_steer, c.tan_margin, c.min_speed, c.half_wheelbase, c.max_speedup])


_NO_GOAL_BRANCH = np.zeros(0, dtype=np.int64)


def meta_action_control_one(graph: LaneGraph, state, action: int, config: MetaActionConfig = DEFAULT_CONFIG,
                            goal_branch=None) -> np.ndarray:
    """``g`` of one state: ``meta_action_control(graph, state[None], [action], config, goal_branch)[0]``, compiled.

    :param graph: the episode's (full) lane graph; ``state``: ``(4,)`` ``[px, py, psi, v]``.
    :param action: a meta-action index in ``0..4``; ``goal_branch``: ``None`` or ``LaneGraph.goal_branches``.
    :return: ``(2,)`` ``[a, delta]``.
    """
    action = int(action)
    if not 0 <= action <= 4:
        raise ValueError(f"meta_action_control_one: the meta-action must be in 0..4 ({', '.join(a.name for a in MetaAction)}), "
                         f"got {action}")
    px, py, psi, v = (float(x) for x in np.asarray(state, dtype=np.float64).reshape(4))
    branches = _NO_GOAL_BRANCH if goal_branch is None else np.asarray(goal_branch, dtype=np.int64)
    return np.array(_control(px, py, psi, v, action, branches, *_tables(graph), *_gains(config)))


@njit(cache=True)
def _held_plans(state, actions, horizon, dt, goal_branch, query, segments, lane_first, lane_length, left, right, grid,
                gains):
    plans = np.empty((actions.shape[0], horizon, 2))
    for m in range(actions.shape[0]):
        px, py, psi, v = state[0], state[1], state[2], state[3]
        cos_psi, sin_psi = math.cos(psi), math.sin(psi)
        for t in range(horizon):
            accel, steer = _control(px, py, psi, v, actions[m], goal_branch, query, segments, lane_first, lane_length,
                                    left, right, grid, gains)
            plans[m, t, 0], plans[m, t, 1] = accel, steer
            px, py, psi, v, cos_psi, sin_psi = bicycle_step_one(px, py, psi, cos_psi, sin_psi, v, accel, steer, dt,
                                                                gains[9])
    return plans


def meta_action_plans_compiled(graph: LaneGraph, state, actions, horizon: int, dt: float,
                               config: MetaActionConfig = DEFAULT_CONFIG, goal_branch=None) -> np.ndarray:
    """``mppi_policy.meta_action_plans``, compiled: ``(M, H, 2)`` the controls of each meta-action of
    ``actions`` ``(M,)`` held for H steps from ``state`` ``(4,)``, ``g`` and the bicycle model
    (``compiled_dynamics.bicycle_step_one``, the roll-outs' own) in one call."""
    actions = np.asarray(actions, dtype=np.int64).reshape(-1)
    if actions.size and not ((actions >= 0) & (actions <= 4)).all():
        raise ValueError(f"meta_action_plans: the meta-actions must be in 0..4 ({', '.join(a.name for a in MetaAction)}), "
                         f"got {actions.tolist()}")
    branches = _NO_GOAL_BRANCH if goal_branch is None else np.asarray(goal_branch, dtype=np.int64)
    return _held_plans(np.asarray(state, dtype=np.float64).reshape(4), actions, int(horizon), float(dt), branches,
                       *_tables(graph), *_gains(config))
