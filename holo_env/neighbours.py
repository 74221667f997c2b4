"""highway-env's leader / follower search for a whole road at once.

``Road.neighbour_vehicles(vehicle, lane)`` scans every vehicle of the road for each query: IDM asks
once or twice per vehicle and sub-step, MOBIL twice more per side lane, so a road of N vehicles pays
O(N^2) lane projections per sub-step. While the traffic decides (``Road.act``) no vehicle moves, so
``NeighbourIndex`` projects all vehicles onto a lane once, the first time a lane is asked for, and
answers each query by one compiled scan (``holo_env.traffic_kernels.neighbours``): the same
vehicles highway-env's scan returns, ties broken as it breaks them.
"""

from __future__ import annotations

import weakref

import numpy as np
from highway_env.vehicle.objects import Landmark

from holo_env import traffic_kernels as kernels
from holo_env.lane_table import LaneTable

NEIGHBOUR_MARGIN = 1.0  # [m] highway-env's on_lane margin in neighbour_vehicles


class NeighbourIndex:
    """A snapshot of a road's vehicles and objects, answering ``neighbour_vehicles`` queries.

    :param road: a highway-env road whose entities do not move while the index is in use.
    :param table: the road's lanes as arrays; ``lane_numbers``: lane index -> row of ``table``.

    Each lane asked for has a slot ``k`` (``slot[lane_index]``) in the ``(K, M)`` arrays of the M
    entities: ``own_s`` (each one's s on the lane), ``lateral``, ``matched`` (highway-env's
    ``on_lane`` with its margin) and ``candidate_s`` (the s a matched entity is found at: its own,
    or on a road with ``neighbour_vehicles_connected_lanes``, shifted from a connected lane).
    """

    def __init__(self, road, table: LaneTable, lane_numbers: dict):
        self.road = road
        self.table = table
        self.lane_numbers = lane_numbers
        self.entities = entities = [v for v in road.vehicles + road.objects if not isinstance(v, Landmark)]
        self.row = {id(v): i for i, v in enumerate(entities)}
        m = len(entities)
        self.points = np.array([v.position for v in entities], dtype=float).reshape(m, 2)
        self.headings = np.fromiter([v.heading for v in entities], float, m)
        self.speeds = np.fromiter([v.speed for v in entities], float, m)
        self.slot: dict = {}
        self.slot_of_lane = np.full(len(table.length), -1, dtype=np.int64)  # lane number -> slot
        self.own_s, self.candidate_s, self.lateral_s = np.empty((0, m)), np.empty((0, m)), np.empty((0, m))
        self.matched = np.empty((0, m), dtype=bool)

    def neighbours(self, vehicle, lane_index):
        """``(front, rear)`` on ``lane_index``, as ``Road.neighbour_vehicles(vehicle, lane_index)``;
        ``None`` for a vehicle or lane the index does not hold."""
        row = self.row.get(id(vehicle))
        if row is None or lane_index not in self.lane_numbers:
            return None
        front, rear = self.neighbour_rows(row, lane_index)
        return (None if front < 0 else self.entities[front]), (None if rear < 0 else self.entities[rear])

    def along(self, lane_index) -> np.ndarray:
        """Every entity's s on ``lane_index`` (highway-env's ``lane.local_coordinates(position)[0]``)."""
        return self.own_s[self._slot(lane_index)]

    def lateral(self, lane_index) -> np.ndarray:
        """Every entity's lateral offset from ``lane_index`` (``lane.local_coordinates(position)[1]``)."""
        return self.lateral_s[self._slot(lane_index)]

    def neighbour_rows(self, row: int, lane_index) -> tuple[int, int]:
        """Rows of the front and rear entity of entity ``row`` on ``lane_index`` (-1: none)."""
        k = self._slot(lane_index)
        return kernels.neighbours(self.own_s[k], self.candidate_s[k], self.matched[k], row)

    def _slot(self, lane_index) -> int:
        if lane_index not in self.slot:
            self.prefetch([lane_index])
        return self.slot[lane_index]

    def prefetch(self, lane_indices) -> None:
        """Project every entity onto each of ``lane_indices`` at once (the lanes the traffic is on
        and heads to: every query of IDM asks for one of them)."""
        todo = list(dict.fromkeys(k for k in lane_indices if k not in self.slot))
        if not todo:
            return
        if getattr(self.road, "neighbour_vehicles_connected_lanes", False):
            rows = [self._project_connected(lane_index) for lane_index in todo]
            own_s, candidate_s, matched, lateral = (np.array([r[i] for r in rows]) for i in range(4))
        else:
            lanes = np.array([self.lane_numbers[k] for k in todo])
            own_s, lateral, matched = self._project(lanes)
            candidate_s = own_s
        first = len(self.slot)
        for k, lane_index in enumerate(todo):
            self.slot[lane_index] = first + k
            self.slot_of_lane[self.lane_numbers[lane_index]] = first + k
        if first == 0:
            self.own_s, self.candidate_s, self.matched, self.lateral_s = own_s, candidate_s, matched, lateral
        else:
            self.own_s = np.concatenate([self.own_s, own_s])
            self.candidate_s = np.concatenate([self.candidate_s, candidate_s])
            self.matched = np.concatenate([self.matched, matched])
            self.lateral_s = np.concatenate([self.lateral_s, lateral])

    def _project(self, lanes: np.ndarray):
        """``(s, lateral, on)``, each ``(K, M)``: every entity on each lane number of ``lanes``."""
        table = self.table
        if not table.has_other:
            return kernels.project(*table.kernel_arrays, table.length, table.half_width, table.vehicle_length,
                                   lanes, self.points, NEIGHBOUR_MARGIN)
        k, m = len(lanes), len(self.points)
        flat = np.repeat(lanes, m)
        s, lateral = table.coordinates(flat, np.tile(self.points, (k, 1)))
        on = table.on_lane(flat, s, lateral, NEIGHBOUR_MARGIN)
        return s.reshape(k, m), lateral.reshape(k, m), on.reshape(k, m)

    def _project_connected(self, lane_index):
        """``(own_s, candidate_s, matched, lateral)``, each ``(M,)``, on one lane: an entity matched on
        the lane or else on the first of the next / previous lanes it is on, its s shifted into the
        lane's frame, as highway-env's ``neighbour_vehicles_connected_lanes``."""
        chains = _CHAINS.setdefault(self.road.network, {})
        if lane_index not in chains:
            found = [(self.lane_numbers[lane_index], 0.0), *self._connected(lane_index)]
            chains[lane_index] = (np.array([n for n, _ in found], dtype=np.int64), np.array([o for _, o in found]))
        table = self.table
        if not table.has_other:
            return kernels.project_connected(*table.kernel_arrays, table.length, table.half_width,
                                             table.vehicle_length, *chains[lane_index], self.points, NEIGHBOUR_MARGIN)
        own_s = own_lateral = None  # lanes of their own kind: LaneTable's queries, lane by lane
        along = np.full(len(self.entities), np.nan)
        matched = np.zeros(len(self.entities), dtype=bool)
        for number, offset in zip(*(a.tolist() for a in chains[lane_index])):
            s, lateral = table.local_coordinates(number, self.points)
            if own_s is None:
                own_s, own_lateral = s, lateral
            hit = table.on_lane(number, s, lateral, NEIGHBOUR_MARGIN) & ~matched
            along[hit] = s[hit] + offset
            matched |= hit
        return own_s, along, matched, own_lateral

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


# road network -> {lane index: (the lane and its connected lanes' numbers, their s offsets)}: a map's
# lanes do not change once built
_CHAINS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
