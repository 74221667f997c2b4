"""The traffic's sub-step as array operations over all its vehicles at once.

highway-env runs IDM, its steering controller and the bicycle model as methods of each vehicle,
in numpy calls on scalars. Here the same formulas, operation for operation, run once per sub-step
over arrays of all traffic vehicles:

- ``steer_and_accelerate``: ``ControlledVehicle.steering_control`` on each vehicle's target lane and
  ``IDMVehicle.acceleration`` behind its leader on its lane (and on its target lane while it changes
  lanes), the leaders from one ``NeighbourIndex`` of the road.
- ``move``: ``Vehicle.clip_actions`` and ``Vehicle.step`` (the kinematic bicycle), speeds kept >= 0.

``FastRoad`` runs these from ``FastRoad.BATCH_MIN`` traffic vehicles up (below, the per-vehicle
methods of ``TrafficVehicle``: numpy's cost per call outweighs them for a few vehicles). The lane
decisions (highway-env's ``follow_road``, MOBIL) stay per vehicle: they are rare (MOBIL
runs once a second per vehicle) and read the decisions of the vehicles before them in the road's
order. Results equal the per-vehicle methods' bit for bit: the functions numpy's SIMD kernels round
otherwise than ``math`` (tan, arctan, arcsin) run through ``math`` element by element
(``holo_env.lane_table.elementwise``), and IDM's power is numpy's, as highway-env's.
"""

from __future__ import annotations

import math

import numpy as np

from holo_env.lane_table import LaneTable, elementwise
from holo_env.neighbours import NeighbourIndex


def not_zero(x: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """highway-env's ``utils.not_zero`` (which takes one float), element-wise: ``x`` kept at least ``eps`` away from 0."""
    return np.where(np.abs(x) > eps, x, np.where(x >= 0, eps, -eps))


def wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    """highway-env's ``utils.wrap_to_pi`` (by ``%``; ``holo_env.geometry``'s rounds, another last bit)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def steering(vehicles, speed: np.ndarray, heading: np.ndarray, target_lanes: np.ndarray, s: np.ndarray,
             lateral: np.ndarray, table: LaneTable) -> np.ndarray:
    """``(N,)`` highway-env's ``ControlledVehicle.steering_control`` of ``vehicles`` with ``speed``
    and ``heading`` ``(N,)``, at ``(s, lateral)`` on their ``target_lanes`` (lane numbers): lateral
    and heading proportional control, clipped to the steering range."""
    kind = type(vehicles[0])
    heading_ahead = table.heading_at(target_lanes, s + speed * kind.TAU_PURSUIT)
    speed = not_zero(speed)
    heading_command = elementwise(math.asin, np.clip(-kind.KP_LATERAL * lateral / speed, -1.0, 1.0))
    heading_ref = heading_ahead + np.clip(heading_command, -math.pi / 4, math.pi / 4)
    length = np.array([v.LENGTH for v in vehicles], dtype=float)
    slip = elementwise(math.asin, np.clip(length / 2 / speed * kind.KP_HEADING * wrap_to_pi(heading_ref - heading),
                                          -1.0, 1.0))
    steer = elementwise(math.atan, 2 * elementwise(math.tan, slip))
    return np.clip(steer, -kind.MAX_STEERING_ANGLE, kind.MAX_STEERING_ANGLE)


def idm_acceleration(behaviour: np.ndarray, speed: np.ndarray, heading: np.ndarray, gap: np.ndarray,
                     front_speed: np.ndarray, front_heading: np.ndarray, has_front: np.ndarray) -> np.ndarray:
    """highway-env's ``IDMVehicle.acceleration``, ``(Q,)``, of vehicles each with its own parameters.

    :param behaviour: ``(Q, 6)`` ``[target speed (clipped to the lane's limit), DELTA, COMFORT_ACC_MAX,
        COMFORT_ACC_MIN, DISTANCE_WANTED, TIME_WANTED]``.
    :param gap: ``(Q,)`` the leader's s minus the vehicle's on the vehicle's lane [m]; the leader's
        ``front_speed`` and ``front_heading``; rows without a leader (``has_front`` False) are free.
    """
    target, delta, acc_max, acc_min, distance_wanted, time_wanted = behaviour.T
    free = acc_max * (1 - np.power(np.maximum(speed, 0) / np.abs(not_zero(target)), delta))
    cos, sin = np.cos(heading), np.sin(heading)
    dv = (speed * cos - front_speed * np.cos(front_heading)) * cos + (speed * sin - front_speed * np.sin(front_heading)) * sin
    desired = distance_wanted + speed * time_wanted + speed * dv / (2 * np.sqrt(-acc_max * acc_min))
    interaction = acc_max * np.power(desired / not_zero(np.where(has_front, gap, 1.0)), 2)
    return np.where(has_front, free - interaction, free)


def steer_and_accelerate(vehicles, index: NeighbourIndex, table: LaneTable, lane_numbers: dict) -> None:
    """Set ``action`` (steering, acceleration) of the traffic ``vehicles``, as highway-env's
    ``IDMVehicle.act`` after its lane decisions: steer to the target lane, IDM behind the leader on
    the current lane, the lower of that and the target lane's while changing lanes, clipped."""
    kind = type(vehicles[0])
    rows = np.array([index.row[id(v)] for v in vehicles])
    lanes = [v.lane_index for v in vehicles]
    targets = [v.target_lane_index for v in vehicles]
    index.prefetch(lanes + targets)
    s = np.array([index.along(t)[r] for t, r in zip(targets, rows.tolist())])
    lateral = np.array([index.lateral(t)[r] for t, r in zip(targets, rows.tolist())])
    steer = steering(vehicles, index.speeds[rows], index.headings[rows], np.array([lane_numbers[t] for t in targets]),
                     s, lateral, table).tolist()

    # IDM queries: each vehicle behind its leader on its lane, and on its target lane while it changes
    query_vehicle, front_rows, gaps = [], [], []
    for i, (v, row, lane, target) in enumerate(zip(vehicles, rows.tolist(), lanes, targets)):
        along = index.along(lane)  # the gap is measured on the vehicle's own lane, as lane_distance_to
        for searched in (lane,) if lane == target else (lane, target):
            front, _ = index.neighbour_rows(row, searched)
            query_vehicle.append(i)
            front_rows.append(front)
            gaps.append(along[front] - along[row] if front >= 0 else 1.0)
    query_vehicle, front_rows = np.array(query_vehicle), np.array(front_rows)
    behaviour = np.array([(_target_speed(v), v.DELTA, v.COMFORT_ACC_MAX, v.COMFORT_ACC_MIN, v.DISTANCE_WANTED,
                           v.TIME_WANTED) for v in vehicles], dtype=float)
    own = rows[query_vehicle]
    has_front = front_rows >= 0
    front = np.where(has_front, front_rows, own)
    acceleration = idm_acceleration(behaviour[query_vehicle], index.speeds[own], index.headings[own],
                                    np.array(gaps), index.speeds[front], index.headings[front], has_front).tolist()
    q = 0
    for v, lane, target, steering_angle in zip(vehicles, lanes, targets, steer):
        a = acceleration[q]
        q += 1
        if lane != target:
            a = min(a, acceleration[q])
            q += 1
        v.action = {"steering": steering_angle, "acceleration": min(max(a, -kind.ACC_MAX), kind.ACC_MAX)}


def _target_speed(vehicle) -> float:
    """The IDM target speed: the vehicle's, clipped to its lane's speed limit where it has one."""
    target, lane = getattr(vehicle, "target_speed", 0), vehicle.lane
    if lane and lane.speed_limit is not None:
        return min(max(target, 0), lane.speed_limit)
    return target


def move(vehicles, dt: float) -> None:
    """highway-env's ``Vehicle.clip_actions`` and ``Vehicle.step`` for all ``vehicles`` (the
    kinematic bicycle, a crashed vehicle braking to a stop), the speed kept >= 0 (IDM asked to stop
    brakes at up to ACC_MAX, and highway-env would let traffic reverse into the vehicles behind)."""
    state = np.array([(*v.position, v.heading, v.speed, v.action["steering"], v.action["acceleration"],
                       v.crashed, v.MAX_SPEED, v.MIN_SPEED, v.LENGTH) for v in vehicles], dtype=float)
    x, y, heading, speed, steer, accel, crashed, max_speed, min_speed, length = state.T
    crashed = crashed > 0
    steer = np.where(crashed, 0.0, steer)
    accel = np.where(crashed, -1.0 * speed, accel)
    accel = np.where(speed > max_speed, np.minimum(accel, 1.0 * (max_speed - speed)),
                     np.where(speed < min_speed, np.maximum(accel, 1.0 * (min_speed - speed)), accel))
    beta = elementwise(math.atan, 0.5 * elementwise(math.tan, steer))
    step = speed * dt
    x = x + step * np.cos(heading + beta)
    y = y + step * np.sin(heading + beta)
    heading = heading + speed * np.sin(beta) / (length / 2) * dt
    speed = np.maximum(speed + accel * dt, 0.0)
    for v, xi, yi, hi, si, steer_i, accel_i in zip(vehicles, x.tolist(), y.tolist(), heading.tolist(),
                                                   speed.tolist(), steer.tolist(), accel.tolist()):
        v.timer += dt
        v.action["steering"], v.action["acceleration"] = steer_i, accel_i  # as clip_actions leaves them
        position = v.position
        position[0], position[1] = xi, yi
        if v.impact is not None:
            position += v.impact
            v.crashed = True
            v.impact = None
        v.heading, v.speed = hi, si
