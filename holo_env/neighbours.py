"""highway-env's leader / follower search for a whole road at once.

``Road.neighbour_vehicles(vehicle, lane)`` scans every vehicle of the road for each query: IDM asks
once or twice per vehicle and sub-step, MOBIL twice more per side lane, so a road of N vehicles pays
O(N^2) lane projections per sub-step. While the traffic decides (``Road.act``) no vehicle moves, so
``NeighbourIndex`` projects all vehicles onto a lane once (``LaneTable``), the first time a lane is
asked for, sorts them along it and answers each query by bisection: the same vehicles
highway-env's scan returns, ties broken as it breaks them.
"""

from __future__ import annotations

from bisect import bisect_left

import numpy as np
from highway_env.vehicle.objects import Landmark

from holo_env.lane_table import LaneTable

NEIGHBOUR_MARGIN = 1.0  # [m] highway-env's on_lane margin in neighbour_vehicles


class NeighbourIndex:
    """A snapshot of a road's vehicles and objects, answering ``neighbour_vehicles`` queries.

    :param road: a highway-env road whose entities do not move while the index is in use.
    :param table: the road's lanes as arrays; ``lane_numbers``: lane index -> row of ``table``.
    """

    def __init__(self, road, table: LaneTable, lane_numbers: dict):
        self.road = road
        self.table = table
        self.lane_numbers = lane_numbers
        self.entities = [v for v in road.vehicles + road.objects if not isinstance(v, Landmark)]
        self.row = {id(v): i for i, v in enumerate(self.entities)}
        state = np.array([(*v.position, v.heading, v.speed) for v in self.entities], dtype=float).reshape(-1, 4)
        self.points, self.headings, self.speeds = state[:, :2], state[:, 2], state[:, 3]
        self._along: dict = {}  # lane index -> (each entity's s on the lane, sorted s, their rows)
        self._lateral: dict = {}  # lane index -> each entity's lateral offset from the lane

    def neighbours(self, vehicle, lane_index):
        """``(front, rear)`` on ``lane_index``, as ``Road.neighbour_vehicles(vehicle, lane_index)``;
        ``None`` for a vehicle or lane the index does not hold."""
        row = self.row.get(id(vehicle))
        if row is None or lane_index not in self.lane_numbers:
            return None
        front, rear = self.neighbour_rows(row, lane_index)
        return (None if front < 0 else self.entities[front]), (None if rear < 0 else self.entities[rear])

    def along(self, lane_index) -> list[float]:
        """Every entity's s on ``lane_index`` (highway-env's ``lane.local_coordinates(position)[0]``)."""
        return self._lane(lane_index)[0]

    def lateral(self, lane_index) -> list[float]:
        """Every entity's lateral offset from ``lane_index`` (``lane.local_coordinates(position)[1]``)."""
        self._lane(lane_index)
        return self._lateral[lane_index]

    def neighbour_rows(self, row: int, lane_index) -> tuple[int, int]:
        """Rows of the front and rear entity of entity ``row`` on ``lane_index`` (-1: none)."""
        own_s, sorted_s, rows = self._lane(lane_index)
        s = own_s[row]
        start = bisect_left(sorted_s, s)  # entities with s_v >= s: the front candidates
        front = rear = None
        for j in range(start, len(rows)):  # the nearest ahead; of equal s_v, the last in road order
            if rows[j] == row:
                continue
            if front is not None and sorted_s[j] != sorted_s[front]:
                break
            front = j
        for j in range(start - 1, -1, -1):  # the nearest behind; of equal s_v, the first in road order
            if rows[j] == row:
                continue
            if rear is not None and sorted_s[j] != sorted_s[rear]:
                break
            rear = j
        return (-1 if front is None else rows[front]), (-1 if rear is None else rows[rear])

    def _lane(self, lane_index):
        if lane_index not in self._along:
            self.prefetch([lane_index])
        return self._along[lane_index]

    def prefetch(self, lane_indices) -> None:
        """Project every entity onto each of ``lane_indices`` at once (the lanes the traffic is on
        and heads to: every query of IDM asks for one of them), each matched set sorted along it."""
        todo = list(dict.fromkeys(k for k in lane_indices if k not in self._along))
        if not todo:
            return
        if getattr(self.road, "neighbour_vehicles_connected_lanes", False):
            for lane_index in todo:
                self._along[lane_index] = self._project_connected(lane_index)
            return
        m = len(self.entities)
        lanes = np.repeat([self.lane_numbers[k] for k in todo], m)
        s, lateral = self.table.coordinates(lanes, np.tile(self.points, (len(todo), 1)))
        hit = self.table.on_lane(lanes, s, lateral, NEIGHBOUR_MARGIN)
        which = np.repeat(np.arange(len(todo)), m)[hit]
        rows = np.tile(np.arange(m), len(todo))[hit]
        order = np.lexsort((rows, s[hit], which))  # by lane, then s, then road order
        sorted_s, sorted_rows = s[hit][order].tolist(), rows[order].tolist()
        ends = np.cumsum(np.bincount(which, minlength=len(todo))).tolist()
        all_s, all_lateral = s.reshape(len(todo), m).tolist(), lateral.reshape(len(todo), m).tolist()
        start = 0
        for k, lane_index in enumerate(todo):
            self._along[lane_index] = all_s[k], sorted_s[start:ends[k]], sorted_rows[start:ends[k]]
            self._lateral[lane_index] = all_lateral[k]
            start = ends[k]

    def _project_connected(self, lane_index):
        """Every entity's s on the lane (``(M,)``) and the matched ones sorted by ``(s, road order)``,
        an entity matched on the lane or else on the first of the next / previous lanes it is on,
        its s shifted into the lane's frame, as highway-env's ``neighbour_vehicles_connected_lanes``."""
        table, lane_number = self.table, self.lane_numbers[lane_index]
        own_s = None
        along = np.full(len(self.entities), np.nan)
        matched = np.zeros(len(self.entities), dtype=bool)
        for number, offset in [(lane_number, 0.0), *self._connected(lane_index)]:
            s, lateral = table.local_coordinates(number, self.points)
            if own_s is None:
                own_s = s
                self._lateral[lane_index] = lateral.tolist()
            hit = table.on_lane(number, s, lateral, NEIGHBOUR_MARGIN) & ~matched
            along[hit] = s[hit] + offset
            matched |= hit
        rows = np.flatnonzero(matched)
        order = np.lexsort((rows, along[rows]))
        return own_s.tolist(), along[rows][order].tolist(), rows[order].tolist()

    def _connected(self, lane_index):
        """highway-env's next and previous lanes of ``lane_index`` with their s offsets."""
        graph = self.road.network.graph
        _from, _to, _id = lane_index
        length = self.table.length[self.lane_numbers[lane_index]]
        found = []
        for _next, lanes in graph.get(_to, {}).items():
            if lanes:
                k = _id if _id < len(lanes) else 0
                found.append((self.lane_numbers[(_to, _next, k)], length))
        for _prev, to_dict in graph.items():
            if _from in to_dict and to_dict[_from]:
                lanes = to_dict[_from]
                k = _id if _id < len(lanes) else 0
                found.append((self.lane_numbers[(_prev, _from, k)], -self.table.length[self.lane_numbers[(_prev, _from, k)]]))
        return found
