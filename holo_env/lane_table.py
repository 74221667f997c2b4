"""highway-env's lane queries for many points at once: a road's lanes as arrays.

The traffic step asks two questions of the lanes many times per sub-step: where every vehicle is on
a lane (``local_coordinates``, for the leader / follower search of IDM and MOBIL) and which lane a
vehicle is on after it moved (``distance_with_heading`` over its candidate lanes). ``LaneTable``
answers them for arrays of points with highway-env's own formulas, operation for operation, bit for bit:
numpy's SIMD ``arctan2`` and ``hypot`` round differently from ``math``'s in the last bit, and a
vehicle creeping at a standstill (IDM stop-and-go, its steering gain ~1/speed) grows such a bit into
centimetres within seconds, so those two run through ``math`` element by element (``elementwise``).
A lane of another type is asked point by point. ``holo_env.lane_graph.LaneGraph`` answers the planner's
questions (the closest lane, on polylines, in float32 or torch); this table answers highway-env's own,
on its lane objects, in its frames and to its last bit.
"""

from __future__ import annotations

import math

import numpy as np

from highway_env.road.lane import SineLane

from holo_env.lanes import FastCircularLane, FastStraightLane

STRAIGHT, CIRCULAR, SINE, OTHER = 0, 1, 2, 3


def elementwise(function, *arrays) -> np.ndarray:
    """``function`` (a ``math`` one) applied element by element: libm's rounding, not numpy's SIMD one."""
    return np.fromiter(map(function, *(a.tolist() for a in arrays)), dtype=float, count=len(arrays[0]))


class LaneTable:
    """Per-lane parameters of ``lanes`` (a tuple of highway-env lanes), indexed by lane number.

    Straight: ``start`` and unit ``direction``; circular: ``centre``, ``radius``, ``start_phase``
    and ``sense`` (highway-env's ``direction``, +-1); sine (the Merge ramp): a straight lane's with
    ``amplitude``, ``pulsation`` and ``phase``. Lanes are immutable once a road is built.
    """

    def __init__(self, lanes):
        self.lanes = tuple(lanes)
        n = len(self.lanes)
        self.kind = np.full(n, OTHER)
        self.origin = np.zeros((n, 2))  # straight: start; circular: centre
        self.axis = np.zeros((n, 2))  # straight: unit direction
        self.radius = np.ones(n)
        self.start_phase = np.zeros(n)
        self.sense = np.ones(n)
        self.heading = np.zeros(n)  # straight and sine: the straight line's heading
        self.wave = np.zeros((n, 3))  # sine: amplitude, pulsation, phase
        self.length = np.array([lane.length for lane in self.lanes], dtype=float)
        self.half_width = np.array([lane.width / 2 for lane in self.lanes], dtype=float)
        self.vehicle_length = np.array([lane.VEHICLE_LENGTH for lane in self.lanes], dtype=float)
        # highway-env's after_end: past this s a lane-following vehicle moves on to the next lane
        self.end_s = self.length - self.vehicle_length / 2
        for i, lane in enumerate(self.lanes):
            if isinstance(lane, SineLane) and type(lane).local_coordinates is SineLane.local_coordinates:
                self.kind[i] = SINE
                self.origin[i] = lane.start
                self.axis[i] = lane.direction
                self.heading[i] = lane.heading
                self.wave[i] = lane.amplitude, lane.pulsation, lane.phase
            elif isinstance(lane, FastStraightLane):
                self.kind[i] = STRAIGHT
                self.origin[i] = lane.start
                self.axis[i] = lane.direction
                self.heading[i] = lane.heading
            elif isinstance(lane, FastCircularLane):
                self.kind[i] = CIRCULAR
                self.origin[i] = lane.center
                self.radius[i] = lane.radius
                self.start_phase[i] = lane.start_phase
                self.sense[i] = lane.direction
        self.has_circular, self.has_sine, self.has_other = ((self.kind == k).any() for k in (CIRCULAR, SINE, OTHER))
        # the lane arrays in the argument order of holo_env.traffic_kernels' lane queries
        self.kernel_arrays = (self.kind, self.origin, self.axis, self.radius, self.start_phase, self.sense, self.wave)

    def local_coordinates(self, lane: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(s, lateral)``, each ``(N,)``, of ``points`` ``(N, 2)`` on lane number ``lane``."""
        return self.coordinates(np.full(len(points), lane), points)

    def on_lane(self, lanes: np.ndarray, s: np.ndarray, lateral: np.ndarray, margin: float) -> np.ndarray:
        """highway-env's ``on_lane`` (``(N,)`` bool) of coordinates each on its lane ``lanes`` (or one lane)."""
        return ((np.abs(lateral) <= self.half_width[lanes] + margin)
                & (-self.vehicle_length[lanes] <= s) & (s < self.length[lanes] + self.vehicle_length[lanes]))

    def coordinates(self, lanes: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(s, lateral)``, each ``(N,)``, of ``points`` ``(N, 2)`` each on its own lane ``lanes`` ``(N,)``."""
        dx = points[:, 0] - self.origin[lanes, 0]
        dy = points[:, 1] - self.origin[lanes, 1]
        ux, uy = self.axis[lanes, 0], self.axis[lanes, 1]  # 0 on other lanes: overwritten below
        s, lateral = dx * ux + dy * uy, dx * -uy + dy * ux
        if self.has_circular and len(rows := np.flatnonzero(self.kind[lanes] == CIRCULAR)):
            lane, dx, dy = lanes[rows], dx[rows], dy[rows]
            sense, radius = self.sense[lane], self.radius[lane]
            turned = (elementwise(math.atan2, dy, dx) - self.start_phase[lane] + math.pi) % (2 * math.pi) - math.pi
            s[rows], lateral[rows] = sense * turned * radius, sense * (radius - elementwise(math.hypot, dx, dy))
        if self.has_sine and len(rows := np.flatnonzero(self.kind[lanes] == SINE)):
            amplitude, pulsation, phase = self.wave[lanes[rows]].T
            lateral[rows] -= amplitude * np.sin(pulsation * s[rows] + phase)  # numpy's, as highway-env's
        if self.has_other:
            for row in np.flatnonzero(self.kind[lanes] == OTHER):
                s[row], lateral[row] = self.lanes[lanes[row]].local_coordinates(points[row])
        return s, lateral

    def heading_at(self, lanes: np.ndarray, s: np.ndarray) -> np.ndarray:
        """highway-env's ``heading_at``: ``(N,)`` headings at ``s`` ``(N,)`` each on its lane ``lanes``."""
        kind = self.kind[lanes]
        sense, radius = self.sense[lanes], self.radius[lanes]
        circular = sense * s / radius + self.start_phase[lanes] + math.pi / 2 * sense
        heading = np.where(kind == CIRCULAR, circular, self.heading[lanes])
        if self.has_sine and len(rows := np.flatnonzero(kind == SINE)):
            amplitude, pulsation, phase = self.wave[lanes[rows]].T
            heading[rows] += np.arctan(amplitude * pulsation * np.cos(pulsation * s[rows] + phase))
        if self.has_other:
            for row in np.flatnonzero(kind == OTHER):
                heading[row] = self.lanes[lanes[row]].heading_at(s[row])
        return heading

    def distance_with_heading(self, lanes: np.ndarray, points: np.ndarray, headings: np.ndarray) -> np.ndarray:
        """highway-env's ``distance_with_heading`` (heading weight 1) of ``points`` ``(N, 2)`` with
        ``headings`` ``(N,)`` each to its own lane ``lanes`` ``(N,)``: ``(N,)``."""
        s, r = self.coordinates(lanes, points)
        angle = (headings - self.heading_at(lanes, s) + math.pi) % (2 * math.pi) - math.pi
        length = self.length[lanes]
        distance = np.abs(r) + np.maximum(s - length, 0.0) + np.maximum(-s, 0.0) + np.abs(angle)
        if self.has_other:
            for row in np.flatnonzero(self.kind[lanes] == OTHER):
                distance[row] = self.lanes[lanes[row]].distance_with_heading(points[row], headings[row])
        return distance
