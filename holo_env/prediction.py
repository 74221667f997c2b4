"""Where the other vehicles will be over a plan's horizon: the planner's neighbour prediction.

Two models (``agents.planning.driving_cost.NEIGHBOUR_PREDICTIONS``):

- ``"constant_velocity"`` (the paper's "Online rollout"): each vehicle keeps its world heading and
  speed (``holo_env.geometry.constant_velocity``);
- ``"route"`` (ours, ``route_paths``): a lane-following vehicle keeps its speed *along the lanes it
  follows*: its target lane, then the rest of its planned route, with its lateral offset from the
  target lane's centre decaying at the vehicle's own lateral time constant (highway-env's
  ``ControlledVehicle.TAU_LATERAL``, the gain its steering applies). Anything without lanes (an
  obstacle) falls back to constant velocity. With ``braking > 0`` each vehicle has a second
  hypothesis, braking along its route to a stop, and a plan must avoid both.

Why a second model: on curved lanes a straight-line prediction leaves the lane within the
horizon (``benchmarks/neighbour_prediction.py`` measures both against the simulator:
``benchmarks/results/neighbour_prediction.md``). The speed stays constant in both, so IDM's
braking and yielding remain unpredicted; the braking hypothesis makes the planner keep a gap to a
leader that may slow down. The paper names learned neighbour behaviour "a natural extension";
this one needs no learning because the simulator's vehicles follow their lanes.

Privileged, like the rest of ``PlanningState``: the routes come from the simulator.
"""

from __future__ import annotations

import math

import numpy as np

from holo_env.geometry import constant_velocity

# [m] how far a route path may stray beyond the vehicle's speed x time from where it is: its
# lateral offset decaying to the lane's centre (under a lane's width) and the fallback to an edge's
# last lane where the next edge has fewer lanes (route_paths; two lane widths at most)
ROUTE_SLACK = 15.0


def route_paths(vehicle, times: np.ndarray, decelerations=(0.0,)) -> np.ndarray:
    """``(T, G, 3)`` ``[px, py, psi]`` of a highway-env ``ControlledVehicle`` at ``times`` ``(T,)`` [s]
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
    """``(T, M, G, 3)`` ``[px, py, psi]`` of the highway-env vehicles and objects ``others`` at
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
