"""The paper's MPC cost for driving ("MPC formulation", "Collision evaluation"), batched in torch.

Stage cost of step t (evaluated on the state ``x_{t+1}`` that control ``u_t`` leads to, so the
last control is judged too; the paper's Algorithm 1 writes ``l(x_t, o_t, u_t)``):

    w_v (v - v*)^2 + w_a a^2 + w_delta delta^2 + w_lat d_lat^2 + w_off 1[offroad] + w_col 1[collision]

``d_lat`` is the lateral offset to the closest valid lane centre-line of the lane graph (with the
heading, ``LaneGraph.project``), off-road is ``LaneGraph.on_road`` of the ego centre (the env's own
rule), collision the SAT test of ``holo_env.geometry.rectangles_overlap`` against every neighbour
predicted at constant velocity in the world frame (the paper), or along the lane graph's
continuations of its observed pose (``neighbour_prediction="lanes"``, ``holo_env.prediction``: the
planner passes the paths; ``"privileged_route"``, along its route read from the simulator, is the
ablation's oracle).

Early termination: a roll-out ends at the first step that reaches the goal (the 1.5 m swept check
of the env), collides or leaves the road. After that it is frozen: a roll-out that ended by
arrival pays nothing more; one that ended by collision or leaving the road pays that penalty
again at every remaining step (so failing earlier costs more, never less). The terminal cost
``Phi`` is taken at the last live state:

    "linear":    w_term * ||g_H||              "saturated": w_term * 100 ||g_H|| / (10 + ||g_H||)

with ``g_H`` the goal in the ego frame (its norm is the world distance to the goal).

Extension, off by default (``w_goal_lane = 0``, the paper): ``Phi`` also charges
``w_goal_lane * goal_lane_offset(x_H)``, the lateral way [m] the last live state still has to go
to the goal's lane (``goal_lane_offset``). Why: the distance ``||g_H||`` hardly tells lanes apart
far from the goal (one lane off 100 m ahead adds 0.08 m), while ``w_lat d_lat^2`` charges the
first metres of every lane change, so MPPI on the paper's cost holds its lane until the goal is
a few steps away and then misses it by a lane when the gap is taken (vanilla MPPI's Straight
time-outs), and overrules a prior that changes lanes early.

Extension, off by default (``goal_distance="euclidean"``, the paper): with ``"road"`` the
distance in ``Phi`` is the way along the road (``road_distance``, from
``LaneGraph.road_distance_table``), never less than the straight line, and the straight line plus
``UNREACHABLE_DISTANCE`` on a lane that does not lead to the goal (``goal_distance_along_road``).
Why: in the roundabout the straight line points across the island, so it draws the plans the
wrong way round onto the exit lane beside the entry, and a wrong exit at a fork costs no more than
the right one. With ``"road_forks"``, where the branches of a fork still overlap (the first
metres of the Intersection's turns, a roundabout exit leaving the ring), a point on the surface of
a branch that leads to the goal has that branch's way, whichever branch it projects to
(``fork_branch_way``). Why: a plan that brakes to a stop at the entry of a junction, pointing
straight on, projects to the straight branch, and was charged ``UNREACHABLE_DISTANCE`` for a left
turn it can still take, while the plans that drove on into the turn were not (a replay:
``docs/planning.md``, "The overlapping branches of a fork").

Letters: K samples, H horizon, N neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from holo_env.geometry import (VEHICLE_LENGTH, VEHICLE_WIDTH, constant_velocity, point_segment_distance,
                               rectangles_overlap)
from holo_env.lane_graph import LaneGraph
from holo_env.limits import LIMITS
from holo_env.validation import check_choice, check_real

TERMINAL_COSTS = ("linear", "saturated")
NEIGHBOUR_PREDICTIONS = ("constant_velocity", "lanes", "privileged_route")  # holo_env.prediction says what each is
GOAL_DISTANCES = ("euclidean", "road", "road_forks")  # what the terminal cost measures (DrivingCostConfig.goal_distance)
UNREACHABLE_DISTANCE = 1000.0  # [m] "road": added to the straight line on a lane that does not lead to the goal


@dataclass(frozen=True)
class DrivingCostConfig:
    """Weights of the paper's cost (same for every scenario)."""

    w_speed: float = 0.1  # w_v
    target_speed: float = 9.0  # [m/s] v*
    w_accel: float = 0.1  # w_a
    w_steer: float = 0.1  # w_delta
    w_lateral: float = 0.1  # w_lat
    w_offroad: float = 100.0  # w_off
    w_collision: float = 100.0  # w_col
    terminal: str = "linear"  # or "saturated" (eq. terminal_cost)
    w_terminal: float = 1.0  # the paper sweeps {1, 5, 10}
    arrival_radius: float = LIMITS.arrival_radius  # [m]
    dt: float = LIMITS.control_period  # [s] the step of the neighbours' prediction
    neighbour_prediction: str = "constant_velocity"  # the paper's; "lanes" (ours) along the lane graph
    neighbour_braking: float = 5.0  # [m/s^2] along lanes: also avoid each vehicle braking to a stop (0: not)
    w_goal_lane: float = 0.0  # [1/m] terminal: the lateral way left to the goal's lane (ours; paper: 0)
    goal_distance: str = "euclidean"  # the paper's ||g_H||; "road" (ours): along the road, >= the straight line;
    # "road_forks" (ours): "road", and a point on another branch of its fork that leads to the goal has its way

    def __post_init__(self):
        if self.neighbour_prediction == "route":
            raise ValueError("DrivingCostConfig.neighbour_prediction: 'route' read every other vehicle's route from "
                             "the simulator, which no car observes; it is 'privileged_route' now (the ablation's "
                             "oracle), and 'lanes' predicts from observations along the lane graph")
        for name, choices in (("terminal", TERMINAL_COSTS), ("neighbour_prediction", NEIGHBOUR_PREDICTIONS),
                              ("goal_distance", GOAL_DISTANCES)):
            check_choice("DrivingCostConfig", name, getattr(self, name), choices)
        # every number finite (a NaN or an infinite weight plans nonsense without an error) and in range
        for name in ("w_speed", "target_speed", "w_accel", "w_steer", "w_lateral", "w_offroad", "w_collision",
                     "w_terminal", "arrival_radius", "neighbour_braking", "w_goal_lane"):
            check_real("DrivingCostConfig", name, getattr(self, name), 0.0)
        check_real("DrivingCostConfig", "dt", self.dt, 0.0, low_open=True, unit="s")


def terminal_cost(distance: torch.Tensor, config: DrivingCostConfig) -> torch.Tensor:
    """``Phi`` from the distance to the goal ``||g_H||`` [m], any shape."""
    if config.terminal == "linear":
        return config.w_terminal * distance
    return config.w_terminal * 100.0 * distance / (10.0 + distance)


def goal_lane_offset(lanes, d, tables, start_lane: int, candidates):
    """``(N,)`` the lateral way [m] left to the goal's lane from lane coordinates.

    ``n width + a_right max(d, 0) + a_left max(-d, 0)`` on a lane ``n`` changes from the goal
    lane (``goal_lane_tables``), ``a_side`` -1 where the side lane is a change closer, +1 where it
    is one farther, 0 else: it falls continuously as the ego moves toward the goal lane (each
    border is half a width from both sides), is 0 on the centre of any lane that reaches the goal
    lane without a change, and grows as it drifts toward a lane farther away. A lane the roll-out
    cannot have reached from ``start_lane`` in a horizon (not in its ``LaneGraph.local_candidates``,
    e.g. the main road seen from the merge ramp, with no crossable border between them) counts as
    ``start_lane``'s centre: the closest lane of a point near the edge may be such a lane, and
    crediting it would draw the plans to that edge and off the road.

    :param lanes: ``(N,)`` lane numbers; ``d``: ``(N,)`` [m], positive to the right;
        ``tables``: ``(3, L)`` ``[n width, a_left, a_right]``; ``candidates``: ``(L, L)`` bool
        (``LaneGraph.candidate_matrix``); all in the type of ``d`` (torch or numpy).
    """
    xp = torch if torch.is_tensor(d) else np
    base, toward_left, toward_right = tables[0][lanes], tables[1][lanes], tables[2][lanes]
    offset = base + toward_right * xp.clip(d, 0, None) + toward_left * xp.clip(-d, 0, None)
    return xp.where(candidates[start_lane][lanes], offset, tables[0][start_lane])


def road_distance(lanes, s, table, goal_lane: int, goal_s: float):
    """``(N,)`` the way [m] along the road to the goal from lane coordinates ``lanes``, ``s``
    ``(N,)`` (``LaneGraph.road_distance_table`` ``(L, 3, 2)`` in the type of ``s``): the best of
    the lane's options, ``|goal_s - s|`` on the goal lane."""
    xp = torch if torch.is_tensor(s) else np
    options = table[lanes, :, 0] - table[lanes, :, 1] * s[:, None]
    along = options.amin(-1) if xp is torch else options.min(-1)
    return xp.where(lanes == goal_lane, xp.abs(goal_s - s), along)


def fork_branch_way(graph: LaneGraph, points, lanes, way, table, goal_lane: int, goal_s: float):
    """``(N,)`` ``way`` where it is finite; elsewhere the least ``road_distance`` over the other
    branches of the fork of ``lanes`` (``LaneGraph.fork_siblings``) whose surface holds the point
    (centre-line within half the lane's width), ``inf`` if none. Torch in, torch out.

    :param points: ``(N, 2)`` world [m]; ``lanes``: ``(N,)`` their lanes; ``way``: ``(N,)`` the way
        on those lanes; ``table``: ``LaneGraph.road_distance_table``.
    """
    lost = ~torch.isfinite(way)
    if not bool(lost.any()):
        return way
    siblings = torch.from_numpy(np.array(graph.fork_siblings)).to(points.device)[lanes]  # (N, L)
    for lane in torch.nonzero((siblings & lost[:, None]).any(0)).flatten().tolist():
        on_lane = graph.project_on_lane(points, lane)
        on = siblings[:, lane] & lost & (on_lane.distance <= 0.5 * float(graph.widths[lane]))
        branch = road_distance(torch.full_like(lanes, lane), on_lane.s, table, goal_lane, goal_s)
        way = torch.where(on, torch.minimum(way, branch), way)
    return way


def goal_distance_along_road(straight, way):
    """The terminal cost's distance [m] (``goal_distance="road"``) from the straight-line distance
    and ``road_distance`` (``inf`` on a lane that does not reach the goal lane), any shape: the way
    along the road, never less than the straight line; on a lane that leads elsewhere (the wrong
    branch at a fork, an oncoming lane) the straight line plus ``UNREACHABLE_DISTANCE``, so that
    the plans still see which way the goal is (a constant would leave them no direction)."""
    xp = torch if torch.is_tensor(straight) else np
    return xp.where(xp.isfinite(way), xp.maximum(straight, way), straight + UNREACHABLE_DISTANCE)


def uses_goal_lane(config: DrivingCostConfig) -> bool:
    """A cost of ``config`` needs the goal's lane (``PlanningState.goal_lane``)."""
    return config.w_goal_lane > 0 or config.goal_distance != "euclidean"


def checked_goal_lane(goal_lane) -> int:
    """``goal_lane`` as an int, or a message naming where a cost that ``uses_goal_lane`` gets it."""
    if goal_lane is None:
        raise ValueError("w_goal_lane > 0 and goal_distance='road' need the goal's lane: pass goal_lane= "
                         "(PlanningState.goal_lane; MPPIRefiner.cost does)")
    return int(goal_lane)


def goal_lane_tables(graph: LaneGraph, goal_lane: int) -> np.ndarray:
    """``(3, L)`` float ``[n width, a_left, a_right]`` of ``goal_lane_offset``: each lane's
    ``LaneGraph.lane_changes_to`` (a lane that cannot reach the goal lane counts one change more
    than the farthest that can) times its width [m], and the sign of the change to each side lane
    (0 where there is none)."""
    changes = graph.lane_changes_to(goal_lane)
    reachable = np.isfinite(changes)
    changes = np.where(reachable, changes, changes[reachable].max() + 1.0)
    neighbours = np.stack([graph.left_neighbour, graph.right_neighbour])  # (2, L), -1: none
    changeable = (neighbours >= 0) & graph.crossable.T  # LaneGraph.side_lanes, as a mask
    toward = np.where(changeable, np.sign(changes[neighbours] - changes), 0.0)
    return np.concatenate([(changes * graph.widths)[None], toward])


def predict_neighbours(states: torch.Tensor, steps: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant-velocity prediction in the world frame.

    :param states: ``(N, 4)`` ``[px, py, psi, v]`` now; ``steps``: ``(T,)`` step indices (time ``steps * dt``).
    :return: positions ``(T, N, 2)`` and headings ``(T, N)``.
    """
    predicted = constant_velocity(states, steps.to(states.dtype)[:, None, None] * dt)  # (T, N, 4)
    return predicted[..., :2], predicted[..., 2]


def ego_reach(speed: float, horizon: int, dt: float, max_accel: float) -> np.ndarray:
    """``(H + 1,)`` [m]: the farthest the ego can be from where it is after 0..H steps of the
    bicycle model (``holo_env.geometry.bicycle_step``: each step moves it at its speed then, which
    changes by at most ``max_accel * dt`` a step): ``|v| t dt + max_accel dt^2 t (t - 1) / 2``."""
    t = np.arange(horizon + 1, dtype=float)
    return abs(float(speed)) * t * dt + max_accel * dt * dt * t * (t - 1.0) / 2.0


def touchable_neighbours(ego, poses, sizes, reach, ego_size=(VEHICLE_LENGTH, VEHICLE_WIDTH)) -> np.ndarray:
    """``(N,)`` bool: the neighbours some plan from ``ego`` might collide with. A neighbour whose
    every pose at step t (every hypothesis) is farther from the ego's start than ``reach[t]`` plus
    both half diagonals cannot overlap the ego at step t (the collision test's bounding circles,
    ``compiled_cost.rollout_costs``), so leaving it out changes no cost.

    :param ego: ``(4,)``; ``poses``: ``(H, N, G, 3)`` ``[px, py, psi]`` at steps 1..H; ``sizes``: ``(N, 2)``.
    :param reach: ``(H + 1,)`` ``ego_reach``; ``ego_size``: ``[length, width]`` [m].
    """
    poses = np.asarray(poses, dtype=float)
    if poses.shape[1] == 0:
        return np.zeros(0, dtype=bool)
    horizon = poses.shape[0]
    distance = np.linalg.norm(poses[..., :2] - np.asarray(ego, dtype=float)[:2], axis=-1).min(axis=2)  # (H, N)
    clearance = 0.5 * np.hypot(*np.asarray(ego_size, dtype=float)) + 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])
    slack = 1e-6 * (1.0 + distance)  # float rounding of the roll-outs' positions
    return (distance <= np.asarray(reach)[1:horizon + 1, None] + clearance[None] + slack).any(axis=0)


def checked_paths(paths, sizes, config: DrivingCostConfig):
    """What a cost of ``config`` checks collisions against: ``(None, sizes)`` for constant velocity
    (the cost predicts it), else every distinct hypothesis as a neighbour of its own, ``(T, P, 3)``
    poses and their ``(P, 2)`` sizes (P <= N G), from ``paths`` ``(T, N, G, 3)`` (required then) and
    ``sizes`` ``(N, 2)``."""
    sizes = np.asarray(sizes, dtype=float).reshape(-1, 2)
    if config.neighbour_prediction == "constant_velocity":
        return None, sizes
    if paths is None:
        raise ValueError(f"neighbour_prediction={config.neighbour_prediction!r} needs the neighbours' paths "
                         "(holo_env.prediction.lane_paths; MPPIRefiner.neighbour_paths gives them)")
    paths = np.asarray(paths, dtype=float)
    if paths.ndim != 4 or paths.shape[1] != len(sizes) or paths.shape[3] != 3:
        raise ValueError(f"neighbour paths must be (T, {len(sizes)}, G, 3), got {paths.shape}")
    # a vehicle with fewer hypotheses than G repeats its first (lane_paths): the repeats are left
    # out, since a plan collides if it meets any hypothesis and checking one twice finds nothing new
    distinct = ~np.all(paths == paths[:, :, :1], axis=(0, 3))  # (N, G)
    distinct[:, 0] = True
    return np.ascontiguousarray(paths.transpose(1, 2, 0, 3)[distinct].transpose(1, 0, 2)), \
        np.repeat(sizes, distinct.sum(axis=1), axis=0)


class DrivingCost:
    """``J(states (K, H + 1, 4), controls (K, H, 2)) -> (K,)`` for one planning step.

    :param lane_graph: the episode's lane graph.
    :param goal: ``(2,)`` world goal [m].
    :param neighbours: ``(N, 4)`` neighbour states ``[px, py, psi, v]`` now; ``sizes``: ``(N, 2)``.
    :param ego_size: ``[length, width]`` [m].
    :param neighbour_paths: ``(T, N, G, 3)`` ``[px, py, psi]`` at steps 1..T, T >= H, G hypotheses
        (``PlanningState.neighbour_paths``): what a ``config.neighbour_prediction`` other than
        constant velocity checks collisions against; unused otherwise.
    :param goal_lane: the lane number of the goal (``PlanningState.goal_lane``): what
        ``config.w_goal_lane > 0`` measures the lateral way left to; unused otherwise.
    """

    def __init__(self, lane_graph: LaneGraph, goal, neighbours, sizes, config: DrivingCostConfig = DrivingCostConfig(),
                 ego_size=(VEHICLE_LENGTH, VEHICLE_WIDTH), device="cpu", dtype=torch.float32, neighbour_paths=None,
                 goal_lane: int | None = None):
        kw = dict(device=device, dtype=dtype)
        self.goal_lane = checked_goal_lane(goal_lane) if uses_goal_lane(config) else None
        self.candidates = None  # LaneGraph.candidate_matrix, for the terms that use the goal lane
        if self.goal_lane is not None:
            self.candidates = torch.tensor(np.array(lane_graph.candidate_matrix), device=device)
        self.goal_lane_tables = None  # goal_lane_offset's when w_goal_lane > 0
        if config.w_goal_lane > 0:
            self.goal_lane_tables = torch.as_tensor(goal_lane_tables(lane_graph, self.goal_lane), **kw)
        self.road_table = None  # road_distance's when goal_distance is "road" or "road_forks"
        self.fork_branches = config.goal_distance == "road_forks"
        if config.goal_distance != "euclidean":
            self.goal_s = lane_graph.arc_length_on(self.goal_lane, goal)
            table = np.array(lane_graph.road_distance_table(self.goal_lane, self.goal_s))  # writable: torch shares it
            self.road_table = torch.as_tensor(table, **kw)
        self.config = config
        self.graph = lane_graph
        self.goal = torch.as_tensor(np.asarray(goal), **kw)
        self.neighbours = torch.as_tensor(np.asarray(neighbours).reshape(-1, 4), **kw)
        paths, sizes = checked_paths(neighbour_paths, sizes, config)
        self.paths = None if paths is None else torch.as_tensor(paths, **kw)
        self.sizes = torch.as_tensor(sizes, **kw)  # one row per predicted pose of a step
        self.ego_size = torch.as_tensor(ego_size, **kw)

    def terms(self, states: torch.Tensor, controls: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every stage term ``(K, H)`` before termination, and the events ``(K, H)`` bool.

        :param states: ``(K, H + 1, 4)`` roll-outs from now; ``controls``: ``(K, H, 2)``.
        """
        steps = torch.arange(1, states.shape[1], device=states.device)
        return self.step_terms(states[:, 1:], controls, steps, previous_xy=states[:, :-1, :2])

    def step_terms(self, states: torch.Tensor, controls: torch.Tensor, steps: torch.Tensor,
                   previous_xy: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Stage terms of states ``(K, T, 4)`` reached at step indices ``steps`` ``(T,)`` by
        ``controls`` ``(K, T, 2)``; each ``(K, T)``. ``previous_xy`` ``(K, T, 2)`` (the positions one
        step earlier) enables the swept arrival check, else ``arrived`` is all False."""
        cfg = self.config
        k, t_count, _ = states.shape
        flat = states.reshape(-1, 4)
        projection, on_road = self.graph.project_with_on_road(flat[:, :2], flat[:, 2])
        terms = {
            "speed": cfg.w_speed * (states[..., 3] - cfg.target_speed) ** 2,
            "accel": cfg.w_accel * controls[..., 0] ** 2,
            "steer": cfg.w_steer * controls[..., 1] ** 2,
            "lateral": cfg.w_lateral * projection.d.reshape(k, t_count) ** 2,
        }
        offroad = ~on_road.reshape(k, t_count)
        collision = torch.zeros_like(offroad)
        if len(self.sizes):
            collision = self.collisions(states, steps)
        if previous_xy is None:
            arrived = torch.zeros_like(offroad)
        else:
            arrived = point_segment_distance(self.goal, previous_xy, states[..., :2]) <= cfg.arrival_radius
        return {**terms, "offroad": offroad, "collision": collision, "arrived": arrived,
                "lane": projection.lane.reshape(k, t_count), "s": projection.s.reshape(k, t_count)}

    def collisions(self, states: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """``(K, T)`` bool: the ego at ``states`` ``(K, T, 4)`` overlaps a neighbour at ``steps``.

        SAT runs only on the pairs whose bounding circles touch (a handful of the K x T x N), so
        the cost is one distance per pair plus SAT on the close ones.
        """
        positions, headings = self.neighbour_poses(steps)  # (T, N, 2), (T, N)
        ego_radius = 0.5 * torch.linalg.norm(self.ego_size)
        reach = ego_radius + 0.5 * torch.linalg.norm(self.sizes, dim=-1)  # (N,)
        dx = states[:, :, None, 0] - positions[None, :, :, 0]
        dy = states[:, :, None, 1] - positions[None, :, :, 1]
        k, t, n = torch.nonzero(dx * dx + dy * dy <= reach * reach, as_tuple=True)
        collision = torch.zeros(states.shape[:2], dtype=torch.bool, device=states.device)
        if len(k):
            hit = rectangles_overlap(states[k, t, :2], states[k, t, 2], self.ego_size,
                                     positions[t, n], headings[t, n], self.sizes[n])
            collision[k[hit], t[hit]] = True
        return collision

    def neighbour_poses(self, steps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions ``(T, N, 2)`` and headings ``(T, N)`` of the neighbours at ``steps`` ``(T,)`` (>= 1)."""
        if self.paths is None:
            return predict_neighbours(self.neighbours, steps, self.config.dt)
        if int(steps.max()) > len(self.paths):
            raise ValueError(f"the neighbours' paths cover {len(self.paths)} steps, the roll-outs {int(steps.max())}")
        at = self.paths[steps - 1]
        return at[..., :2], at[..., 2]

    def __call__(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        t = self.terms(states, controls)
        failed = t["offroad"] | t["collision"]
        penalty = cfg.w_offroad * t["offroad"] + cfg.w_collision * t["collision"]
        # ended_before[:, s]: the roll-out ended at a step < s
        ended = t["arrived"] | failed
        ended_before = torch.cumsum(ended, 1) - ended.to(torch.long) > 0
        live_cost = t["speed"] + t["accel"] + t["steer"] + t["lateral"] + penalty
        # After a failure its penalty repeats: carry the penalty of the first failing step forward.
        first_end = ended & ~ended_before
        end_penalty = torch.where(first_end & failed, penalty, torch.zeros_like(penalty)).sum(1, keepdim=True)
        ended_by_failure = (first_end & failed).any(1, keepdim=True)
        frozen_cost = torch.where(ended_by_failure, end_penalty, torch.zeros_like(end_penalty))
        stage = torch.where(ended_before, frozen_cost.expand_as(live_cost), live_cost).sum(1)
        # Terminal cost at the last live state: the first ending step, else x_H.
        last = torch.where(ended.any(1), first_end.to(torch.long).argmax(1), torch.full_like(stage, states.shape[1] - 2,
                                                                                              dtype=torch.long))
        rows = torch.arange(states.shape[0])
        final = states[rows, last + 1]
        distance = torch.linalg.norm(final[:, :2] - self.goal, dim=-1)
        if self.goal_lane is None:
            return stage + terminal_cost(distance, cfg)
        start = self.graph.project(states[:1, 0, :2], states[:1, 0, 2])
        projection = self.graph.project(final[:, :2], final[:, 2])
        start_lane = int(start.lane[0])
        if self.road_table is not None:
            # a lane the roll-out cannot have reached (not a local candidate) gives no credit: at
            # least the way from its last live state on a lane it could have reached, the start at
            # worst (the main road seen from the merge ramp's edge; a crossing lane of another arm
            # that leads to the goal, seen from a swerve onto a turn that does not; an oncoming lane
            # beside the ego's, which does not reach the goal lane at all, keeps its larger way)
            along = road_distance(projection.lane, projection.s, self.road_table, self.goal_lane, self.goal_s)
            if self.fork_branches:
                along = fork_branch_way(self.graph, final[:, :2], projection.lane, along, self.road_table,
                                        self.goal_lane, self.goal_s)
            from_start = road_distance(start.lane, start.s, self.road_table, self.goal_lane, self.goal_s)
            k, horizon = t["lane"].shape
            ways = road_distance(t["lane"].reshape(-1), t["s"].reshape(-1), self.road_table, self.goal_lane,
                                 self.goal_s).reshape(k, horizon)
            ways = torch.cat([from_start.expand(k, 1), ways], 1)  # column 0: the start
            reachable = self.candidates[start_lane][t["lane"]] & ~ended_before
            steps = torch.arange(1, horizon + 1, device=ways.device)
            last_reached = torch.where(reachable, steps, torch.zeros_like(steps)).amax(1)  # 0: none after the start
            reached = ways[rows, last_reached]
            along = torch.where(self.candidates[start_lane][projection.lane], along, torch.maximum(along, reached))
            distance = goal_distance_along_road(distance, along)
        terminal = terminal_cost(distance, cfg)
        if self.goal_lane_tables is not None:
            offset = goal_lane_offset(projection.lane, projection.d, self.goal_lane_tables, start_lane, self.candidates)
            terminal = terminal + cfg.w_goal_lane * offset
        return stage + terminal
