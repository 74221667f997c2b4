"""The local lane graph: lane centre-lines, widths and connectivity, with batched point queries.

The planner and the meta-action model see the road only through this object (it is not part of
the observation). It is built once per reset from highway-env's ``RoadNetwork``. The scenario maps
are small (every lane lies within ~250 m of the ego), so the graph holds the whole map.

Every lane is stored as a polyline: ``StraightLane`` exactly (one segment), curved lanes
(``CircularLane``, ``SineLane``, ``PolyLane``) sampled every ``SAMPLE_SPACING`` metres of
longitudinal coordinate, which keeps the centre-line error below a centimetre for the radii used
here. All queries then reduce to point-to-segment projections, vectorised over N points x S
segments with no Python loop. ``s`` is the arc length along the polyline, ``d`` the signed lateral
offset (highway-env's sign: positive to the right of the direction of travel).

Letters in shapes: N query points, L lanes, S segments.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from highway_env.road.lane import AbstractLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from holo_env.geometry import array_module, clamp, is_torch, wrap_to_pi

LaneIndex = tuple[str, str, int]

SAMPLE_SPACING = 1.0  # [m] polyline resolution of curved lanes
HEADING_WEIGHT = 1.0  # [m/rad] as highway-env's ``distance_with_heading``
CONTINUITY_TOLERANCE = 1.0  # [m] a successor lane starts this close to the end of its predecessor


@dataclass
class LaneProjection:
    """Result of projecting N points on lanes. Arrays of the query's type, all ``(N,)``."""

    lane: object  # int lane number into ``LaneGraph.lane_ids``
    s: object  # [m] arc length along the lane
    d: object  # [m] signed lateral offset, positive to the right of travel
    heading: object  # [rad] lane heading at s
    distance: object  # [m] euclidean distance to the centre-line


class LaneGraph:
    """Lane centre-lines, widths, successors and lateral neighbours of a ``RoadNetwork``.

    Public arrays (numpy; ``L`` lanes, ``S`` segments):

    - ``lane_ids``: tuple of L highway-env lane indices ``(from, to, id)``;
    - ``widths (L,)``, ``lengths (L,)`` [m];
    - ``successors``: tuple of L tuples of lane numbers that continue each lane;
    - ``left_neighbour (L,)``, ``right_neighbour (L,)``: lane number of the adjacent lane on the
      same road (highway-env's side lanes, id - 1 / id + 1), ``-1`` where there is none;
    - ``line_types (L, 2)``: highway-env ``LineType`` of the left and right lane borders;
    - ``after_fork (L,)``: the lane starts where several roads branch (intersection, ring exits);
    - ``seg_start (S, 2)``, ``seg_end (S, 2)``, ``seg_lane (S,)``, ``seg_s0 (S,)``: the polylines.
    """

    def __init__(self, network: RoadNetwork):
        self.network = network
        lane_ids: list[LaneIndex] = []
        lanes: list[AbstractLane] = []
        for _from, to_dict in network.graph.items():
            for _to, road_lanes in to_dict.items():
                for _id, lane in enumerate(road_lanes):
                    lane_ids.append((_from, _to, _id))
                    lanes.append(lane)
        if not lanes:
            raise ValueError("LaneGraph: the road network has no lanes")
        self.lane_ids = tuple(lane_ids)
        self.lane_number = {index: i for i, index in enumerate(lane_ids)}
        self.lanes = tuple(lanes)

        starts, ends, seg_lane, seg_s0, lengths, vertex_heading = [], [], [], [], [], []
        for i, lane in enumerate(lanes):
            points, headings = _centre_line(lane)
            seg_len = np.linalg.norm(np.diff(points, axis=0), axis=1)
            starts.append(points[:-1])
            ends.append(points[1:])
            vertex_heading.append(np.stack([headings[:-1], headings[1:]], -1))
            seg_lane.append(np.full(len(seg_len), i))
            seg_s0.append(np.concatenate([[0.0], np.cumsum(seg_len)[:-1]]))
            lengths.append(seg_len.sum())
        self.seg_start = np.concatenate(starts)
        self.seg_end = np.concatenate(ends)
        self.seg_lane = np.concatenate(seg_lane)
        self.seg_s0 = np.concatenate(seg_s0)
        self.lengths = np.asarray(lengths)
        self.widths = np.asarray([lane.width_at(0.0) for lane in lanes])
        self.line_types = np.asarray([list(lane.line_types) for lane in lanes])
        seg_vec = self.seg_end - self.seg_start
        self.seg_len = np.linalg.norm(seg_vec, axis=1)
        self.seg_dir = seg_vec / np.maximum(self.seg_len, 1e-9)[:, None]
        # The lane's true heading at both ends of each segment, interpolated along it: a chord's
        # own direction would be off by half the turn of a segment (1.4 deg on a 20 m radius).
        vertex_heading = np.concatenate(vertex_heading)
        self.seg_heading = vertex_heading[:, 0]
        self.seg_heading_change = wrap_to_pi(vertex_heading[:, 1] - vertex_heading[:, 0])
        # Global, strictly increasing coordinate for batched "which segment holds s on lane l"
        self.lane_offset = np.concatenate([[0.0], np.cumsum(self.lengths)[:-1]])
        self.seg_global_s0 = self.lane_offset[self.seg_lane] + self.seg_s0
        # Segments of a lane are contiguous: lane i owns seg_first[i] : seg_first[i + 1]
        self.seg_first = np.searchsorted(self.seg_lane, np.arange(len(lanes) + 1))

        # highway-env's node graph also links lanes that do not touch (the intersection's map-edge
        # nodes join each exit to the entry beside it): a successor must start where the lane ends.
        first, last = self.seg_first[:-1], self.seg_first[1:] - 1
        self.successors = tuple(
            tuple(j for nxt in network.graph.get(_to, {})
                  for j in (self.lane_number[(_to, nxt, k)] for k in range(len(network.graph[_to][nxt])))
                  if np.linalg.norm(self.seg_start[first[j]] - self.seg_end[last[i]]) < CONTINUITY_TOLERANCE)
            for i, (_from, _to, _id) in enumerate(lane_ids)
        )
        left, right = [], []
        for _from, _to, _id in lane_ids:
            n_road = len(network.graph[_from][_to])
            left.append(self.lane_number[(_from, _to, _id - 1)] if _id > 0 else -1)
            right.append(self.lane_number[(_from, _to, _id + 1)] if _id + 1 < n_road else -1)
        self.left_neighbour = np.asarray(left)
        self.right_neighbour = np.asarray(right)
        # Lanes that start at a fork (a node where several roads leave): a vehicle on one has
        # chosen its branch, e.g. it is inside the intersection or on the ring past an exit.
        self.after_fork = np.asarray([len(network.graph[index[0]]) > 1 for index in lane_ids])
        # Lanes a lane-following vehicle can be on one step later: its lane, side lanes, the other
        # branches leaving the same node (it may have been matched to the wrong branch at a fork),
        # and the successors of all these.
        siblings = [[j for j, other in enumerate(lane_ids) if other[0] == index[0]] for index in lane_ids]
        near = [list(dict.fromkeys([i, *[n for n in (left[i], right[i]) if n >= 0], *siblings[i]]))
                for i in range(len(lane_ids))]
        self.local_candidates = tuple(
            tuple(dict.fromkeys([*near[i], *[c for n in near[i] for c in self.successors[n]]]))
            for i in range(len(lane_ids))
        )
        self._tensor_cache: dict = {}

    # ------------------------------------------------------------------ helpers
    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    @cached_property
    def bounds(self) -> np.ndarray:
        """``[[xmin, ymin], [xmax, ymax]]`` of the drivable area [m]."""
        pts = np.concatenate([self.seg_start, self.seg_end])
        margin = self.widths.max()
        return np.stack([pts.min(0) - margin, pts.max(0) + margin])

    def _arrays(self, like):
        """The segment arrays in the type (and device, dtype) of ``like``."""
        names = ("seg_start", "seg_dir", "seg_len", "seg_lane", "seg_s0", "seg_heading",
                 "seg_heading_change", "widths", "lengths", "lane_offset", "seg_global_s0")
        if not is_torch(like):
            return {n: getattr(self, n) for n in names}
        torch = array_module(like)
        key = (like.device, like.dtype)
        if key not in self._tensor_cache:
            self._tensor_cache[key] = {
                n: torch.as_tensor(getattr(self, n), device=like.device,
                                   dtype=torch.long if n == "seg_lane" else like.dtype)
                for n in names
            }
        return self._tensor_cache[key]

    def _segment_coordinates(self, points, arrays):
        """Per point and segment: clamped longitudinal t, lateral d, distance. Each ``(N, S)``."""
        xp = array_module(points)
        rel = points[:, None, :] - arrays["seg_start"][None, :, :]
        along = (rel * arrays["seg_dir"][None]).sum(-1)
        lateral = arrays["seg_dir"][None, :, 0] * rel[..., 1] - arrays["seg_dir"][None, :, 1] * rel[..., 0]
        t = clamp(along, 0.0, arrays["seg_len"][None, :])
        overshoot = along - t
        distance = xp.sqrt(lateral**2 + overshoot**2)
        return t, lateral, distance

    @staticmethod
    def _check_points(points):
        shape = tuple(points.shape)
        if len(shape) != 2 or shape[1] != 2:
            raise ValueError(f"LaneGraph: expected points of shape (N, 2), got {shape}")

    # ------------------------------------------------------------------ queries
    def project(self, points, heading=None, lanes=None) -> LaneProjection:
        """Project N points on their closest lane.

        :param points: ``(N, 2)`` world positions [m], numpy or torch.
        :param heading: optional ``(N,)`` headings [rad]. When given, the score is
            ``distance + HEADING_WEIGHT * |wrap(heading - lane heading)|`` (highway-env's rule), so
            lanes of the opposite direction or of another branch are not "closest" where roads
            overlap (intersection centre, roundabout entries). This is what "closest valid lane"
            means throughout the project.
        :param lanes: optional ``(N,)`` lane numbers: project each point on that lane instead.
        :return: a ``LaneProjection`` of ``(N,)`` arrays.
        """
        self._check_points(points)
        xp = array_module(points)
        arr = self._arrays(points)
        t, lateral, distance = self._segment_coordinates(points, arr)
        score = distance
        if heading is not None:
            lane_heading = arr["seg_heading"][None] + arr["seg_heading_change"][None] * t / arr["seg_len"][None]
            score = score + HEADING_WEIGHT * xp.abs(wrap_to_pi(heading[:, None] - lane_heading))
        if lanes is not None:
            mismatch = arr["seg_lane"][None, :] != lanes[:, None]
            score = xp.where(mismatch, xp.full_like(score, np.inf), score)
        seg = score.argmin(-1)
        rows = xp.arange(points.shape[0])
        lane = arr["seg_lane"][seg]
        t_seg = t[rows, seg]
        return LaneProjection(
            lane=lane,
            s=arr["seg_s0"][seg] + t_seg,
            d=lateral[rows, seg],
            heading=arr["seg_heading"][seg] + arr["seg_heading_change"][seg] * t_seg / arr["seg_len"][seg],
            distance=distance[rows, seg],
        )

    def project_on_lane(self, points, lane: int) -> LaneProjection:
        """Project N points on one lane (only its segments are searched). ``points``: ``(N, 2)``."""
        self._check_points(points)
        xp = array_module(points)
        arr = self._arrays(points)
        lo, hi = int(self.seg_first[lane]), int(self.seg_first[lane + 1])
        sub = {k: arr[k][lo:hi] for k in ("seg_start", "seg_dir", "seg_len", "seg_s0", "seg_heading",
                                            "seg_heading_change")}
        t, lateral, distance = self._segment_coordinates(points, sub)
        seg = distance.argmin(-1)
        rows = xp.arange(points.shape[0])
        t_seg = t[rows, seg]
        return LaneProjection(
            lane=xp.full_like(seg, lane),
            s=sub["seg_s0"][seg] + t_seg,
            d=lateral[rows, seg],
            heading=sub["seg_heading"][seg] + sub["seg_heading_change"][seg] * t_seg / sub["seg_len"][seg],
            distance=distance[rows, seg],
        )

    def closest_lane(self, points, heading=None):
        """``(N,)`` lane numbers of the closest valid lane (see ``project``)."""
        return self.project(points, heading).lane

    def lateral_offset(self, points, heading=None):
        """``(N,)`` signed lateral offset [m] to the closest valid lane centre-line."""
        return self.project(points, heading).d

    def lane_heading(self, lanes, s):
        """Lane heading [rad] at arc length ``s`` (clamped to the lane), ``(N,)`` each."""
        xp = array_module(s)
        arr = self._arrays(s)
        s = clamp(s, 0.0, arr["lengths"][lanes])
        seg = self._segment_at(lanes, s, arr)
        along = clamp(s - arr["seg_s0"][seg], 0.0, arr["seg_len"][seg])
        return arr["seg_heading"][seg] + arr["seg_heading_change"][seg] * along / arr["seg_len"][seg]

    def _segment_at(self, lanes, s, arr):
        """Segment numbers ``(N,)`` holding arc length ``s`` on ``lanes`` (s clamped to the lane)."""
        xp = array_module(s)
        s = clamp(s, 0.0, arr["lengths"][lanes] - 1e-6)
        global_s = arr["lane_offset"][lanes] + s
        if xp is np:
            return np.searchsorted(arr["seg_global_s0"], global_s, side="right") - 1
        return xp.searchsorted(arr["seg_global_s0"], global_s.contiguous(), right=True) - 1

    def position(self, lanes, s, d=None):
        """World position ``(N, 2)`` of lane coordinates ``(s, d)`` (``s`` clamped to the lane)."""
        xp = array_module(s)
        arr = self._arrays(s)
        s = clamp(s, 0.0, arr["lengths"][lanes])
        seg = self._segment_at(lanes, s, arr)
        u = arr["seg_dir"][seg]
        along = (s - arr["seg_s0"][seg])[:, None]
        point = arr["seg_start"][seg] + along * u
        if d is not None:
            normal = xp.stack([-u[:, 1], u[:, 0]], -1)
            point = point + d[:, None] * normal
        return point

    def on_road(self, points):
        """``(N,)`` bool: the point lies within half a lane width of some lane centre-line."""
        self._check_points(points)
        arr = self._arrays(points)
        _, _, distance = self._segment_coordinates(points, arr)
        margin = distance - 0.5 * arr["widths"][arr["seg_lane"]][None, :]
        return margin.amin(-1) <= 0.0 if is_torch(points) else margin.min(-1) <= 0.0


def _centre_line(lane: AbstractLane) -> tuple[np.ndarray, np.ndarray]:
    """Centre-line samples ``(P, 2)`` of a highway-env lane, endpoints included, and the lane
    heading ``(P,)`` at each."""
    if not lane.length > 0:
        # e.g. a CircularLane whose end phase lies on the wrong side of its start phase
        raise ValueError(f"LaneGraph: lane {lane} has non-positive length {lane.length}")
    samples = [0.0, lane.length] if isinstance(lane, StraightLane) else \
        np.linspace(0.0, lane.length, max(2, int(np.ceil(lane.length / SAMPLE_SPACING)) + 1))
    points = np.stack([lane.position(s, 0.0) for s in samples])
    headings = np.unwrap([lane.heading_at(s) for s in samples])
    return points, headings


__all__ = ["LaneGraph", "LaneProjection", "LineType"]
