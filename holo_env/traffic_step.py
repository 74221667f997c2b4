"""The traffic's sub-step over all its vehicles at once: their states read into arrays, the
compiled loops of ``holo_env.traffic_kernels`` run, the results written back.

highway-env runs IDM, its steering controller and the bicycle model as methods of each vehicle:

- ``steer_and_accelerate``: ``ControlledVehicle.steering_control`` on each vehicle's target lane and
  ``IDMVehicle.acceleration`` behind its leader on its lane (and on its target lane while it changes
  lanes), the leaders from one ``NeighbourIndex`` of the road.
- ``move``: ``Vehicle.clip_actions`` and ``Vehicle.step`` (the kinematic bicycle), speeds kept >= 0.

``FastRoad`` runs these for its traffic; the lane decisions (highway-env's ``follow_road``, MOBIL)
stay per vehicle: they are rare (MOBIL runs once a second per vehicle) and read the decisions of
the vehicles before them in the road's order. Results equal the per-vehicle methods of
``TrafficVehicle`` bit for bit (``tests/test_traffic_step.py``; the kernels' module says how).
"""

from __future__ import annotations

from operator import attrgetter

import numpy as np

from holo_env import traffic_kernels as kernels
from holo_env.lane_table import LaneTable
from holo_env.neighbours import NeighbourIndex


def steer_and_accelerate(vehicles, index: NeighbourIndex, table: LaneTable, lane_numbers: dict,
                         rows: list[int] | None = None, lanes: list | None = None) -> None:
    """Set ``action`` (steering, acceleration) of the traffic ``vehicles``, as highway-env's
    ``IDMVehicle.act`` after its lane decisions: steer to the target lane, IDM behind the leader on
    the current lane, the lower of that and the target lane's while changing lanes, clipped
    (``holo_env.traffic_kernels.steer_and_accelerate``; numpy's power and lane headings passed in).
    ``rows`` (the vehicles' rows in ``index``) and ``lanes`` (their lane indices): if known."""
    kind = type(vehicles[0])
    rows = np.array([index.row[id(v)] for v in vehicles] if rows is None else rows)
    targets = [v.target_lane_index for v in vehicles]
    if lanes is None:
        lanes = [v.lane_index for v in vehicles]
        index.prefetch(lanes)
    index.prefetch(targets)
    target_lanes = np.array([lane_numbers[t] for t in targets])
    behaviour = np.array(list(map(_BEHAVIOUR, vehicles)), dtype=float).reshape(len(vehicles), 8)
    lane_k, target_k, s_ahead, heading_ahead, ratio = kernels.idm_inputs(
        rows, np.array([lane_numbers[lane] for lane in lanes]), target_lanes, index.slot_of_lane, index.own_s,
        index.speeds, behaviour, kind.TAU_PURSUIT, table.kind, table.heading, table.radius, table.start_phase,
        table.sense)
    if table.has_sine or table.has_other:  # numpy's arctan, or lanes of their own
        heading_ahead = table.heading_at(target_lanes, s_ahead)
    # IDM's free-road power is numpy's, as highway-env's: its SIMD kernel rounds otherwise than libm
    steering, acceleration = kernels.steer_and_accelerate(
        rows, lane_k, target_k, index.own_s, index.candidate_s, index.matched, index.lateral_s, heading_ahead,
        index.speeds, index.headings, np.power(ratio, behaviour[:, kernels.DELTA]), behaviour,
        kind.KP_LATERAL, kind.KP_HEADING, kind.MAX_STEERING_ANGLE, kind.ACC_MAX)
    for v, steering_angle, a in zip(vehicles, steering.tolist(), acceleration.tolist()):
        v.action = {"steering": steering_angle, "acceleration": a}


# a vehicle's row of traffic_kernels' behaviour columns (a lane without a speed limit: None, read as nan)
_BEHAVIOUR = attrgetter("target_speed", "lane.speed_limit", "DELTA", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN",
                        "DISTANCE_WANTED", "TIME_WANTED", "LENGTH")


def move(vehicles, dt: float) -> np.ndarray:
    """highway-env's ``Vehicle.clip_actions`` and ``Vehicle.step`` for all ``vehicles`` (the
    kinematic bicycle, a crashed vehicle braking to a stop), the speed kept >= 0 (IDM asked to stop
    brakes at up to ACC_MAX, and highway-env would let traffic reverse into the vehicles behind).
    Returns their poses after it, ``(N, 3)`` ``[x, y, heading]`` (the lane search's input)."""
    n = len(vehicles)
    x, y = np.array([v.position for v in vehicles], dtype=float).reshape(n, 2).T.copy()
    heading, speed, steer, accel, crashed, max_speed, min_speed, length = np.array(
        [(v.heading, v.speed, v.action["steering"], v.action["acceleration"], v.crashed, v.MAX_SPEED, v.MIN_SPEED,
          v.LENGTH) for v in vehicles], dtype=float).reshape(n, 8).T.copy()
    kernels.move(x, y, heading, speed, steer, accel, crashed > 0, max_speed, min_speed, length, dt)
    for i, (v, xi, yi, hi, si, steer_i, accel_i) in enumerate(zip(vehicles, x.tolist(), y.tolist(), heading.tolist(),
                                                                  speed.tolist(), steer.tolist(), accel.tolist())):
        v.timer += dt
        v.action["steering"], v.action["acceleration"] = steer_i, accel_i  # as clip_actions leaves them
        position = v.position
        position[0], position[1] = xi, yi
        if v.impact is not None:
            position += v.impact
            x[i], y[i] = position
            v.crashed = True
            v.impact = None
        v.heading, v.speed = hi, si
    return np.stack([x, y, heading], -1)
