"""Where the other vehicles will be over a plan's horizon: the planner's neighbour prediction.

Three models (``agents.planning.driving_cost.NEIGHBOUR_PREDICTIONS``):

- ``"constant_velocity"`` (the paper's "Online rollout"): each vehicle keeps its world heading and
  speed (``holo_env.geometry.constant_velocity``);
- ``"lanes"`` (ours, ``lane_paths``): from what a car observes only, each vehicle's pose, speed
  and the lane graph. Each vehicle is matched to every lane its pose fits (its centre on the lane's
  surface, its heading along it: several near a lane border or where the branches of a fork still
  overlap), plus the side lane it heads to when its lateral speed says it is changing lanes, and
  is predicted at its observed speed along **every continuation the lane graph allows within the
  horizon** (one hypothesis per branch at a fork), its lateral offset decaying to the lane's centre
  (``LATERAL_TIME_CONSTANT``). With ``braking > 0`` each hypothesis also brakes to a stop. A plan
  must avoid every hypothesis;
- ``"privileged_route"`` (``route_paths``, for the ablation only): each vehicle along its planned
  route and target lane **read from the simulator** (``vehicle.route``, ``target_lane_index``),
  which no car can observe. It is what ``"lanes"`` would be with a perfect intent model: the
  prediction's upper bound, and every report row that uses it says privileged.

Why lanes at all: on curved lanes a straight-line prediction leaves the lane within the horizon
(``studies/neighbour_prediction.py`` measures the models against the simulator). The speed stays
constant in all of them, so IDM's braking and yielding remain unpredicted; the braking hypothesis
makes the planner keep a gap to a leader that may slow down.
"""

from __future__ import annotations

import math

import numpy as np

from holo_env.geometry import constant_velocity, wrap_to_pi
from holo_env.lane_graph import LaneGraph

# [m] how far a route or lane path may stray beyond the vehicle's speed x time from where it is: its
# lateral offset decaying to the lane's centre (a side lane's hypothesis starts up to 1.5 widths off)
# and the fallback to an edge's last lane where the next edge has fewer lanes (route_paths)
ROUTE_SLACK = 15.0


def route_paths(vehicle, times: np.ndarray, decelerations=(0.0,)) -> np.ndarray:
    """**Privileged** (reads the simulator's route and target lane). ``(T, G, 3)`` ``[px, py, psi]``
    of a highway-env ``ControlledVehicle`` at ``times`` ``(T,)`` [s]
    from now, one column per hypothesis of ``decelerations`` ``(G,)`` [m/s^2]: 0 keeps its speed, a
    positive one brakes at that rate until it stops.

    highway-env's own ``predict_trajectory_constant_speed`` snaps the vehicle onto its current
    lane's centre and fails on a route edge with fewer lanes than the current one (an index
    error in roundabouts); here the lane is the one the vehicle steers to (``target_lane_index``)
    and a lane id missing on the next edge falls back to that edge's last lane.
    """
    network = vehicle.road.network
    index = vehicle.target_lane_index
    s, lateral = network.get_lane(index).local_coordinates(vehicle.position)
    route = list(vehicle.route or [])
    if not route or route[0][:2] != index[:2]:
        route = [index] + route
    lanes = []
    for start, end, lane_id in route:
        edge = network.graph[start][end]
        lanes.append(edge[min(index[2] if lane_id is None else lane_id, len(edge) - 1)])
    tau = getattr(vehicle, "TAU_LATERAL", 0.6)
    times = np.asarray(times, dtype=float).reshape(-1)
    paths = np.empty((len(times), len(decelerations), 3))
    speed = max(float(vehicle.speed), 0.0)
    for row, time in enumerate(times):
        offset = lateral * math.exp(-time / tau)
        for g, deceleration in enumerate(decelerations):
            moving = min(time, speed / deceleration) if deceleration > 0 else time
            along, k = s + speed * moving - 0.5 * deceleration * moving**2, 0
            while k + 1 < len(lanes) and along > lanes[k].length:
                along -= lanes[k].length
                k += 1
            paths[row, g, :2] = lanes[k].position(along, offset)
            paths[row, g, 2] = lanes[k].heading_at(along)
    return paths


def predict_paths(others: list, times: np.ndarray, model: str = "route", braking: float = 0.0,
                  near: tuple | None = None) -> np.ndarray:
    """**Privileged** with ``model="route"`` (``route_paths``). ``(T, M, G, 3)`` ``[px, py, psi]`` of
    the highway-env vehicles and objects ``others`` at
    ``times`` ``(T,)``: G hypotheses per vehicle, each of which a plan must avoid.

    :param model: ``"route"`` (``route_paths`` for every vehicle that follows lanes) or
        ``"constant_velocity"`` (all of them).
    :param braking: [m/s^2] with ``> 0``, a second hypothesis (G = 2): the vehicle brakes at this
        rate along its route until it stops (an obstacle's second is its first: it stands still).
    :param near: ``(xy (2,), radius [m])`` or ``None``: only the vehicles that might come within
        ``radius`` of ``xy`` plus their own half diagonal by ``times[-1]`` (their distance, less
        their speed times it and ``ROUTE_SLACK``) follow their routes; the others, whose every path
        stays out of that circle, at constant velocity: a planner that cannot reach farther than
        ``radius`` (``MPPIRefiner.observe``) gets the same costs for less work.
    """
    if model not in ("route", "constant_velocity"):
        raise ValueError(f"predict_paths: model must be 'route' or 'constant_velocity', got {model!r}")
    if not braking >= 0:
        raise ValueError(f"predict_paths: braking must be >= 0 [m/s^2], got {braking!r}")
    times = np.asarray(times, dtype=float).reshape(-1)
    decelerations = (0.0, braking) if braking > 0 else (0.0,)
    paths = np.empty((len(times), len(others), len(decelerations), 3))
    horizon = float(times.max(initial=0.0))
    for i, other in enumerate(others):
        route = model == "route" and getattr(other, "target_lane_index", None) is not None
        if route and near is not None:
            centre, radius = near
            reach = radius + 0.5 * math.hypot(other.LENGTH, other.WIDTH) + abs(other.speed) * horizon + ROUTE_SLACK
            route = float(np.hypot(*(np.asarray(other.position) - centre))) <= reach
        if route:
            paths[:, i] = route_paths(other, times, decelerations)
        else:
            state = np.array([other.position[0], other.position[1], other.heading, getattr(other, "speed", 0.0)])
            paths[:, i] = constant_velocity(state, times[:, None])[:, None, :3]
    return paths


# ---------------------------------------------------------------- from observations: "lanes"
# [m] a vehicle fits a lane when its centre lies within half the lane's width plus this of the
# centre-line (on the lane's surface, with room for a vehicle straddling a border) ...
MATCH_MARGIN = 0.5
# [rad] ... and its heading is within this of the lane's (a crossing or opposite lane is ~pi/2 or pi
# off; a highway-env lane change steers at most ~0.3 rad off the lane)
MATCH_HEADING = 0.5
# [m/s] a lateral speed toward a side lane above this is a lane change in progress: the side lane is
# a hypothesis too (a lane-keeping highway-env vehicle settles its heading within ~0.01 rad, 0.1 m/s)
LANE_CHANGE_SPEED = 0.3
# [s] a lane-following vehicle's lateral offset decays at this time constant: the steering gain of
# highway-env's ControlledVehicle (TAU_LATERAL = 0.6 s), taken as the traffic model's, not read per vehicle
LATERAL_TIME_CONSTANT = 0.6
MAX_HYPOTHESES = 6  # per vehicle, before braking: the Intersection's approach has 3 branches
SAME_PATH = 0.1  # [m] two hypotheses this close at every time are one
VEHICLE_REACH = 5.0  # [m] ``near``: how far a vehicle's box may reach from its centre (a 5 x 2 m car, with room)


def lane_matches(graph: LaneGraph, states: np.ndarray) -> list[list[tuple[int, float, float]]]:
    """Per vehicle of ``states`` ``(M, 4)`` ``[px, py, psi, v]``, the lanes its pose fits as
    ``(lane, s, d)`` (best fit first; ``MATCH_MARGIN``, ``MATCH_HEADING``), plus the side lane it
    heads to during a lane change (``LANE_CHANGE_SPEED``); ``[]`` for a vehicle off every lane."""
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    if len(states) == 0:
        return []
    arr = graph._arrays(states[:, :2])
    t, lateral, distance = graph._segment_coordinates(states[:, :2], arr, None, arcs=graph.has_arcs)  # (M, S)
    heading = graph.seg_heading[None] + graph.seg_heading_change[None] * t / graph.seg_len[None]
    mismatch = np.abs(wrap_to_pi(states[:, 2:3] - heading))
    fits = (distance <= 0.5 * graph.seg_width[None] + MATCH_MARGIN) & (mismatch <= MATCH_HEADING)
    score = distance + mismatch  # LaneGraph.project's rule (HEADING_WEIGHT = 1 m/rad)
    matches = []
    for i in range(len(states)):
        found: dict[int, tuple[float, float]] = {}
        for seg in np.flatnonzero(fits[i])[np.argsort(score[i, fits[i]])]:
            lane = int(graph.seg_lane[seg])
            if lane not in found:
                found[lane] = (float(graph.seg_s0[seg] + t[i, seg]), float(lateral[i, seg]))
        matches.append([(lane, s, d) for lane, (s, d) in found.items()])
    # a lane change in progress: the lateral speed on the best-fitting lane, for every vehicle at once
    matched = [i for i, lanes in enumerate(matches) if lanes]
    if matched:
        best = np.array([matches[i][0][0] for i in matched])
        along = np.array([matches[i][0][1] for i in matched])
        rate = states[matched, 3] * np.sin(wrap_to_pi(states[matched, 2] - graph.lane_heading(best, along)))
        for i, lane, r in zip(matched, best, rate):
            side = graph.right_neighbour[lane] if r > LANE_CHANGE_SPEED and graph.crossable[lane, 1] else \
                graph.left_neighbour[lane] if r < -LANE_CHANGE_SPEED and graph.crossable[lane, 0] else -1
            if side >= 0 and all(side != lane_ for lane_, _, _ in matches[i]):
                on_side = graph.project_on_lane(states[i:i + 1, :2], int(side))
                matches[i].append((int(side), float(on_side.s[0]), float(on_side.d[0])))
    return matches


def continuations(graph: LaneGraph, lane: int, s: float, distance: float, limit: int = MAX_HYPOTHESES) -> list[tuple[int, ...]]:
    """The lane sequences from ``lane`` (at arc length ``s``) that the lane graph's successors allow
    over ``distance`` [m] ahead, breadth first: one per branch of every fork on the way, at most
    ``limit`` (a branch past the limit is not followed further). A sequence ends early at a lane
    with no successor (a map exit)."""
    done, frontier = [], [((int(lane),), graph.lengths[lane] - s)]
    while frontier:
        grown = []
        for sequence, ahead in frontier:
            following = graph.successors[sequence[-1]]
            if ahead >= distance or not following or len(done) + len(frontier) + len(grown) >= limit:
                done.append(sequence)
                continue
            grown += [(sequence + (j,), ahead + graph.lengths[j]) for j in following]
        frontier = grown
    return done[:limit]


def lane_paths(graph: LaneGraph, states: np.ndarray, times: np.ndarray, braking: float = 0.0,
               near: tuple | None = None) -> np.ndarray:
    """``(T, M, G, 3)`` ``[px, py, psi]`` of the vehicles ``states`` ``(M, 4)`` ``[px, py, psi, v]``
    at ``times`` ``(T,)`` [s] from now, G hypotheses each (the module docstring's ``"lanes"``):
    every lane the pose fits (``lane_matches``) times every continuation of it
    (``continuations``), at the observed speed and, with ``braking`` [m/s^2] > 0, braking at that
    rate to a stop. A vehicle with fewer hypotheses repeats its first; one off every lane, and with
    ``near`` ``(xy (2,), radius [m])`` one that cannot come within ``radius`` of ``xy`` (plus ``VEHICLE_REACH``
    and ``ROUTE_SLACK``) by ``times[-1]``, keeps constant velocity. Observed inputs only: no route, target lane or
    driver parameter."""
    if not braking >= 0:
        raise ValueError(f"lane_paths: braking must be >= 0 [m/s^2], got {braking!r}")
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    times = np.asarray(times, dtype=float).reshape(-1)
    decelerations = (0.0, braking) if braking > 0 else (0.0,)
    cv = constant_velocity(states, times[:, None, None])[..., :3]  # (T, M, 3)
    horizon = float(times.max(initial=0.0))
    speed = np.maximum(states[:, 3], 0.0)
    todo = np.ones(len(states), dtype=bool)
    if near is not None:
        centre, radius = near
        gap = np.hypot(*(states[:, :2] - np.asarray(centre, dtype=float)).T)
        todo = gap <= radius + VEHICLE_REACH + speed * horizon + ROUTE_SLACK
    matches = lane_matches(graph, states[todo]) if todo.any() else []
    # every (vehicle, lane sequence, deceleration) hypothesis as one row of batched lane queries
    owners, sequences, starts, offsets, rates = [], [], [], [], []
    for i, fits in zip(np.flatnonzero(todo), matches):
        hypotheses = [(sequence, s, d) for lane, s, d in fits
                      for sequence in continuations(graph, lane, s, speed[i] * horizon + SAME_PATH, MAX_HYPOTHESES)]
        for sequence, s, d in hypotheses[:MAX_HYPOTHESES]:
            for deceleration in decelerations:
                owners.append(i)
                sequences.append(sequence)
                starts.append(s)
                offsets.append(d)
                rates.append(deceleration)
    if not owners:
        return cv[:, :, None, :]  # (T, M, 1, 3): constant velocity for every vehicle
    owners, starts, offsets, rates = (np.asarray(x) for x in (owners, starts, offsets, rates))
    counts = np.array([len(sequence) for sequence in sequences])
    width = int(counts.max())
    lanes = np.array([sequence + (sequence[-1],) * (width - len(sequence)) for sequence in sequences])  # (R, L)
    ends = np.cumsum(graph.lengths[lanes], axis=1)
    ends[np.arange(width)[None] >= counts[:, None]] = np.inf  # padding: never reached
    v = speed[owners][:, None]
    braking_rows = rates > 0
    moving = np.where(braking_rows[:, None], np.minimum(times[None], v / np.where(braking_rows, rates, 1.0)[:, None]),
                      times[None])  # (R, T)
    a = starts[:, None] + v * moving - 0.5 * rates[:, None] * moving**2
    k = np.minimum((a[:, :, None] >= ends[:, None, :]).sum(-1), counts[:, None] - 1)  # the lane of each time
    lane_all = np.take_along_axis(lanes, k, axis=1)
    start_of = np.take_along_axis(ends, k, axis=1) - graph.lengths[lane_all]
    s_all = (a - start_of).ravel()
    lane_all = lane_all.ravel()
    d_all = (offsets[:, None] * np.exp(-times / LATERAL_TIME_CONSTANT)[None]).ravel()
    length = graph.lengths[lane_all]
    inside = np.clip(s_all, 0.0, length)
    xy = graph.position(lane_all, inside, d_all)
    psi = graph.lane_heading(lane_all, inside)
    beyond = s_all - inside  # past a map exit: straight on along the lane's last heading
    xy = xy + beyond[:, None] * np.stack([np.cos(psi), np.sin(psi)], -1)
    poses = np.concatenate([xy, psi[:, None]], -1).reshape(len(owners), len(times), 3)
    kept_of: dict[int, list[int]] = {}
    for i in np.unique(owners):
        rows = np.flatnonzero(owners == i)
        gaps = np.abs(poses[rows, None, :, :2] - poses[None, rows, :, :2]).max(axis=(2, 3))  # (n, n)
        kept = []
        for j in range(len(rows)):  # in order: a hypothesis stays unless one already kept follows the same path
            if not any(gaps[j, m] <= SAME_PATH for m in kept):
                kept.append(j)
        kept_of[int(i)] = list(rows[kept])
    g = max(len(rows) for rows in kept_of.values())
    paths = np.repeat(cv[:, :, None, :], g, axis=2)  # (T, M, G, 3)
    for i, rows in kept_of.items():
        stacked = poses[rows].transpose(1, 0, 2)  # (T, G_i, 3)
        paths[:, i, :len(rows)] = stacked
        paths[:, i, len(rows):] = stacked[:, :1]
    return paths
