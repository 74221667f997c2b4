"""The driving cost and the roll-outs of MPPI's K samples in one compiled loop (numba): the CPU fast path.

``CompiledDrivingCost`` computes what ``agents.planning.driving_cost.DrivingCost`` computes (same
terms, early termination and terminal cost; see that module's docstring) and integrates the
bicycle model itself, so that ``MPPI.solve`` gets the states and the costs of all K samples from
one call (``rollout_cost``). Why compiled: the torch path evaluates ~40 small tensor operations per
call, each a few K x H x S elements; at K = 1000 on one CPU thread their dispatch and temporaries
cost more than the arithmetic (``benchmarks/plan_time.py`` measures both). The loop here also
stops working on a sample once it has ended (arrived, collided, off-road), scores first the lane
segment the sample's previous state chose and skips the segments that cannot be closer (a lower
bound on the distance), none of which changes a result.

It decides what the reference decides: the same model and terms in float64 instead of torch's
float32 (the bicycle step's ``cos(psi + beta)`` by the sum formula), so costs agree to ~1e-5 relative (``tests/test_compiled.py`` compares costs
and plans on recorded states, and episodes end the same way). The torch ``DrivingCost`` stays the
reference, and the path for ``--device cuda``.

Letters: K samples, H horizon, S lane segments of the local graph, N neighbours.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from agents.planning.compiled_dynamics import bicycle_step_one
from agents.planning.compiled_lanes import LANE, S0, WIDTH, project_point, segment_coordinates, segment_table
from agents.planning.driving_cost import (UNREACHABLE_DISTANCE, DrivingCostConfig, checked_goal_lane, checked_paths,
                                          goal_lane_tables, uses_goal_lane)
from holo_env.geometry import HALF_WHEELBASE, VEHICLE_LENGTH, VEHICLE_WIDTH, constant_velocity
from holo_env.lane_graph import LaneGraph
from holo_env.traffic_kernels import boxes_overlap


@njit(cache=True)
def _road_distance(road_table, lane, s, goal_lane, goal_s):
    """``driving_cost.road_distance`` of one point (lane number, arc length [m])."""
    if lane == goal_lane:
        return abs(goal_s - s)
    best = math.inf
    for j in range(road_table.shape[1]):
        best = min(best, road_table[lane, j, 0] - road_table[lane, j, 1] * s)
    return best


@njit(cache=True)
def _fork_branch_way(seg, fork_siblings, lane, px, py, road_table, goal_lane, goal_s):
    """``driving_cost.fork_branch_way`` of one point whose own lane ``lane`` does not lead to the
    goal: the least way over the other branches of its fork whose surface holds the point (their
    segments among ``seg``'s rows), ``inf`` if none."""
    way = math.inf
    for other in range(fork_siblings.shape[1]):
        if not fork_siblings[lane, other]:
            continue
        best_distance, best_s, half_width = math.inf, 0.0, 0.0
        for j in range(seg.shape[0]):
            if int(seg[j, LANE]) == other:
                t, _, distance = segment_coordinates(px, py, seg, j)
                if distance < best_distance:
                    best_distance, best_s, half_width = distance, seg[j, S0] + t, 0.5 * seg[j, WIDTH]
        if best_distance <= half_width:
            way = min(way, _road_distance(road_table, other, best_s, goal_lane, goal_s))
    return way


@njit(cache=True)
def rollout_costs(state, controls, seg, others, sizes, ego_size, goal, weights, dt, half_wheelbase, goal_lane,
                  candidates, road_table, fork_siblings):
    """Roll out and cost K control sequences (``DrivingCost`` on ``MPPI.rollout``).

    :param state: ``(4,)`` ``[px, py, psi, v]``; ``controls``: ``(K, H, 2)`` float32 or float64.
    :param seg: ``(S, C)`` ``compiled_lanes.segment_table``.
    :param others: ``(H, N, 3)`` the neighbours' predicted ``[px, py, psi]`` at steps 1..H; ``sizes``: ``(N, 2)``.
    :param ego_size: ``(2,)``; ``goal``: ``(2,)`` world [m].
    :param weights: ``[w_v, v*, w_a, w_delta, w_lat, w_off, w_col, w_term, arrival radius, saturated,
        w_goal_lane, road distance (1.0 or 0.0), the goal's lane, its arc length,
        driving_cost.UNREACHABLE_DISTANCE]`` (an argument, not a global: numba's cache would keep
        a global of another module as it was compiled).
    :param goal_lane: ``(3, L)`` ``driving_cost.goal_lane_tables`` (``(3, 0)`` when ``w_goal_lane``
        is 0) and ``candidates`` ``(L, L)`` ``LaneGraph.candidate_matrix``.
    :param road_table: ``(L, 3, 2)`` ``LaneGraph.road_distance_table`` (``(0, 3, 2)`` for the straight line)
        and ``fork_siblings`` ``(L, L)`` ``LaneGraph.fork_siblings`` (``(0, 0)`` then).
    :return: states ``(K, H + 1, 4)`` in the controls' dtype and costs ``(K,)`` float64.
    """
    k_count, horizon = controls.shape[0], controls.shape[1]
    w_v, v_star, w_a, w_delta, w_lat, w_off, w_col, w_term, radius, saturated = (
        weights[0], weights[1], weights[2], weights[3], weights[4], weights[5], weights[6], weights[7],
        weights[8], weights[9])
    w_goal_lane, along_road = weights[10], weights[11] > 0.0
    road_goal_lane, road_goal_s, unreachable = int(weights[12]), weights[13], weights[14]
    start_lane, start_way = -1, 0.0
    if w_goal_lane > 0.0 or along_road:
        start_row, start_t = project_point(state[0], state[1], state[2], seg, -1)[:2]
        start_lane = int(seg[start_row, LANE])
        if along_road:
            start_s = seg[start_row, S0] + start_t
            start_way = _road_distance(road_table, start_lane, start_s, road_goal_lane, road_goal_s)
    n = others.shape[1]
    cos_n, sin_n = np.cos(others[:, :, 2]), np.sin(others[:, :, 2])  # (H, N)
    ego_half_l, ego_half_w = 0.5 * ego_size[0], 0.5 * ego_size[1]
    ego_radius = 0.5 * math.sqrt(ego_size[0] ** 2 + ego_size[1] ** 2)
    reach_sq = np.empty(n)
    for i in range(n):
        reach = ego_radius + 0.5 * math.sqrt(sizes[i, 0] ** 2 + sizes[i, 1] ** 2)
        reach_sq[i] = reach * reach
    states = np.empty((k_count, horizon + 1, 4), dtype=controls.dtype)
    costs = np.empty(k_count)
    start_cos, start_sin = math.cos(state[2]), math.sin(state[2])
    for k in range(k_count):
        px, py, psi, v = state[0], state[1], state[2], state[3]
        cos_psi, sin_psi = start_cos, start_sin
        states[k, 0, 0], states[k, 0, 1], states[k, 0, 2], states[k, 0, 3] = px, py, psi, v
        total, frozen, ended = 0.0, 0.0, False
        row = -1  # the segment the previous step chose: scored first (project_point's hint)
        final_x, final_y = px, py
        final_row, final_t, final_lateral = -1, 0.0, 0.0
        reached_row, reached_t = -1, 0.0  # the last live state on a lane reachable from the start's
        for t in range(horizon):
            accel, steer = np.float64(controls[k, t, 0]), np.float64(controls[k, t, 1])
            prev_x, prev_y = px, py
            px, py, psi, v, cos_psi, sin_psi = bicycle_step_one(px, py, psi, cos_psi, sin_psi, v, accel, steer, dt,
                                                                half_wheelbase)
            states[k, t + 1, 0], states[k, t + 1, 1], states[k, t + 1, 2], states[k, t + 1, 3] = px, py, psi, v
            if ended:  # frozen: a failure's penalty again, nothing after an arrival
                total += frozen
                continue
            row, along_row, lateral, _, on_road = project_point(px, py, psi, seg, row)
            collision = False
            if n:
                for i in range(n):
                    dx, dy = px - others[t, i, 0], py - others[t, i, 1]
                    if dx * dx + dy * dy <= reach_sq[i] and boxes_overlap(
                            px, py, cos_psi, sin_psi, ego_half_l, ego_half_w, others[t, i, 0], others[t, i, 1],
                            cos_n[t, i], sin_n[t, i], 0.5 * sizes[i, 0], 0.5 * sizes[i, 1]):
                        collision = True
                        break
            # swept arrival: the goal within the radius of the segment travelled this step
            sx, sy = px - prev_x, py - prev_y
            length_sq = sx * sx + sy * sy
            along = ((goal[0] - prev_x) * sx + (goal[1] - prev_y) * sy) / (length_sq if length_sq > 0 else 1.0)
            along = min(max(along, 0.0), 1.0)
            arrived = math.sqrt((goal[0] - prev_x - along * sx) ** 2 + (goal[1] - prev_y - along * sy) ** 2) <= radius
            penalty = (w_off if not on_road else 0.0) + (w_col if collision else 0.0)
            total += (w_v * (v - v_star) ** 2 + w_a * accel * accel + w_delta * steer * steer
                      + w_lat * lateral * lateral + penalty)
            final_x, final_y, final_row, final_t, final_lateral = px, py, row, along_row, lateral
            if along_road and candidates[start_lane, int(seg[row, LANE])]:
                reached_row, reached_t = row, along_row
            if arrived or collision or not on_road:
                ended, frozen = True, penalty
        distance = math.sqrt((final_x - goal[0]) ** 2 + (final_y - goal[1]) ** 2)
        if along_road:  # driving_cost.goal_distance_along_road; a lane not reached from the start: >= the way
            lane = int(seg[final_row, LANE])  # from the last state on one that could be (the start at worst)
            way = _road_distance(road_table, lane, seg[final_row, S0] + final_t, road_goal_lane, road_goal_s)
            if way == math.inf:
                way = _fork_branch_way(seg, fork_siblings, lane, final_x, final_y, road_table, road_goal_lane,
                                       road_goal_s)
            if not candidates[start_lane, lane]:
                reached_way = start_way if reached_row < 0 else _road_distance(
                    road_table, int(seg[reached_row, LANE]), seg[reached_row, S0] + reached_t, road_goal_lane,
                    road_goal_s)
                way = max(way, reached_way)
            distance = max(distance, way) if way < math.inf else distance + unreachable
        costs[k] = total + w_term * (100.0 * distance / (10.0 + distance) if saturated else distance)
        if w_goal_lane > 0.0:
            lane = int(seg[final_row, LANE])
            if candidates[start_lane, lane]:  # driving_cost.goal_lane_offset
                toward = goal_lane[2, lane] if final_lateral > 0 else goal_lane[1, lane]
                costs[k] += w_goal_lane * (goal_lane[0, lane] + toward * abs(final_lateral))
            else:
                costs[k] += w_goal_lane * goal_lane[0, start_lane]
    return states, costs


class CompiledDrivingCost:
    """``DrivingCost``'s arguments and result, compiled: ``rollout_cost(state, controls)``.

    :param lane_graph: the episode's lane graph (a local view: only its segments are searched).
    :param goal: ``(2,)`` world goal [m]; ``neighbours``: ``(N, 4)`` now; ``sizes``: ``(N, 2)``.
    :param config: the cost weights; ``config.dt`` is also the roll-outs' step (the solver's).
    :param ego_size: ``[length, width]`` [m].
    :param neighbour_paths: ``(T, N, G, 3)``, T >= H; ``goal_lane``: as for ``DrivingCost``.
    """

    def __init__(self, lane_graph: LaneGraph, goal, neighbours, sizes, config: DrivingCostConfig = DrivingCostConfig(),
                 ego_size=(VEHICLE_LENGTH, VEHICLE_WIDTH), half_wheelbase: float = HALF_WHEELBASE,
                 neighbour_paths=None, goal_lane: int | None = None):
        self.config = config
        self.segments = segment_table(lane_graph)
        self.goal = np.asarray(goal, dtype=np.float64).reshape(2)
        self.neighbours = np.ascontiguousarray(np.asarray(neighbours, dtype=np.float64).reshape(-1, 4))
        paths, sizes = checked_paths(neighbour_paths, sizes, config)
        self.paths = paths  # (T, P, 3), every distinct hypothesis, or None (constant velocity)
        self.sizes = np.ascontiguousarray(sizes)  # one row per predicted pose of a step
        self.ego_size = np.asarray(ego_size, dtype=np.float64)
        self.half_wheelbase = float(half_wheelbase)
        c = config
        self.weights = np.array([c.w_speed, c.target_speed, c.w_accel, c.w_steer, c.w_lateral, c.w_offroad,
                                 c.w_collision, c.w_terminal, c.arrival_radius, float(c.terminal == "saturated"),
                                 c.w_goal_lane, 0.0, -1.0, 0.0, UNREACHABLE_DISTANCE])
        self.goal_lane, self.candidates = np.zeros((3, 0)), np.zeros((0, 0), dtype=bool)
        self.road_table, self.fork_siblings = np.zeros((0, 3, 2)), np.zeros((0, 0), dtype=bool)
        if uses_goal_lane(c):
            goal_lane = checked_goal_lane(goal_lane)
            self.candidates = np.ascontiguousarray(lane_graph.candidate_matrix)
        if c.w_goal_lane > 0:
            self.goal_lane = goal_lane_tables(lane_graph, goal_lane)
        if c.goal_distance != "euclidean":
            goal_s = lane_graph.arc_length_on(goal_lane, goal)
            self.road_table = np.ascontiguousarray(lane_graph.road_distance_table(goal_lane, goal_s))
            if c.goal_distance == "road_forks":
                self.fork_siblings = np.ascontiguousarray(lane_graph.fork_siblings)
            self.weights[11:14] = 1.0, goal_lane, goal_s

    def neighbour_poses(self, horizon: int) -> np.ndarray:
        """``(H, N, 3)`` the neighbours' ``[px, py, psi]`` at steps 1..H (the config's prediction)."""
        if self.paths is None:
            times = float(self.config.dt) * np.arange(1, horizon + 1)[:, None, None]
            return np.ascontiguousarray(constant_velocity(self.neighbours, times)[..., :3])
        if horizon > len(self.paths):
            raise ValueError(f"the neighbours' paths cover {len(self.paths)} steps, the roll-outs {horizon}")
        return np.ascontiguousarray(self.paths[:horizon])

    def rollout_cost(self, state: torch.Tensor, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """States ``(K, H + 1, 4)`` and costs ``(K,)`` (without the control term) of ``controls``
        ``(K, H, 2)`` from ``state`` ``(4,)``, CPU tensors in ``controls``' dtype."""
        states, costs = rollout_costs(
            np.asarray(state.detach().cpu(), dtype=np.float64), np.ascontiguousarray(controls.detach().cpu().numpy()),
            self.segments, self.neighbour_poses(controls.shape[1]), self.sizes, self.ego_size, self.goal, self.weights,
            float(self.config.dt), self.half_wheelbase, self.goal_lane, self.candidates,
            self.road_table, self.fork_siblings)
        return torch.from_numpy(states), torch.from_numpy(costs).to(controls.dtype)
