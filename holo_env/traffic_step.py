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

from holo_env import traffic_kernels as kernels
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
    the current lane, the lower of that and the target lane's while changing lanes, clipped
    (``holo_env.traffic_kernels.steer_and_accelerate``; numpy's power and lane headings passed in)."""
    kind = type(vehicles[0])
    rows = np.array([index.row[id(v)] for v in vehicles])
    lanes = [v.lane_index for v in vehicles]
    targets = [v.target_lane_index for v in vehicles]
    index.prefetch(lanes + targets)
    lane_k = np.array([index.slot[lane] for lane in lanes])
    target_k = np.array([index.slot[target] for target in targets])
    speeds = index.speeds[rows]
    target_lanes = np.array([lane_numbers[t] for t in targets])
    s_ahead = index.own_s[target_k, rows] + speeds * kind.TAU_PURSUIT
    if table.has_sine or table.has_other:  # numpy's arctan, or lanes of their own
        heading_ahead = table.heading_at(target_lanes, s_ahead)
    else:
        heading_ahead = kernels.lane_headings(table.kind, table.heading, table.radius, table.start_phase, table.sense,
                                              target_lanes, s_ahead)
    behaviour = np.array([(_target_speed(v), v.DELTA, v.COMFORT_ACC_MAX, v.COMFORT_ACC_MIN, v.DISTANCE_WANTED,
                           v.TIME_WANTED, v.LENGTH) for v in vehicles], dtype=float)
    # IDM's free-road term with numpy's power, as highway-env's: its SIMD kernel rounds otherwise than libm
    free = behaviour[:, 2] * (1 - np.power(kernels.speed_ratio(speeds, behaviour[:, 0].copy()), behaviour[:, 1]))
    steering, acceleration = kernels.steer_and_accelerate(
        rows, lane_k, target_k, index.own_s, index.candidate_s, index.matched, index.lateral_s, heading_ahead,
        index.speeds, index.headings, behaviour[:, 6].copy(), free, np.ascontiguousarray(behaviour[:, 2:6]),
        kind.KP_LATERAL, kind.KP_HEADING, kind.MAX_STEERING_ANGLE, kind.ACC_MAX)
    for v, steering_angle, a in zip(vehicles, steering.tolist(), acceleration.tolist()):
        v.action = {"steering": steering_angle, "acceleration": a}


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
    n = len(vehicles)
    x, y = np.array([v.position for v in vehicles], dtype=float).reshape(n, 2).T.copy()
    heading, speed, steer, accel, crashed, max_speed, min_speed, length = np.array(
        [(v.heading, v.speed, v.action["steering"], v.action["acceleration"], v.crashed, v.MAX_SPEED, v.MIN_SPEED,
          v.LENGTH) for v in vehicles], dtype=float).reshape(n, 8).T.copy()
    kernels.move(x, y, heading, speed, steer, accel, crashed > 0, max_speed, min_speed, length, dt)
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
