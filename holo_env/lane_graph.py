"""The local lane graph: lane centre-lines, widths and connectivity, with batched point queries.

The planner and the meta-action model see the road only through this object (it is not part of
the observation). It is built once per reset from highway-env's ``RoadNetwork``. The scenario maps
are small (every lane lies within ~250 m of the ego), so the graph holds the whole map.

Every lane is stored as segments: ``StraightLane`` as one line, ``CircularLane`` as one exact
arc, other curves (``SineLane``, ``PolyLane``) as a polyline sampled every ``SAMPLE_SPACING``
metres (the merge ramp's sine curves at a >100 m radius: chord error ~1 cm). All queries then
reduce to point-to-segment projections, vectorised over N points x C
candidate segments with no Python loop. Small maps (the four scenarios have 2-32 segments) score
every segment by broadcasting; larger ones look up a spatial grid that lists, per 5 m cell, the
segments near it (on CPU the gathers cost more than scoring a few dozen segments). ``s`` is the
arc length along the polyline, ``d`` the signed lateral offset (highway-env's sign: positive to the
right of the direction of travel).

Letters in shapes: N query points, L lanes, S segments, C candidate segments per point.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from holo_env.geometry import array_module, clamp, is_torch, wrap_to_pi

LaneIndex = tuple[str, str, int]

SAMPLE_SPACING = 3.0  # [m] polyline resolution of non-circular curves (sine ramps: R > 100 m)
HEADING_WEIGHT = 1.0  # [m/rad] as highway-env's ``distance_with_heading``
BROADCAST_SEGMENTS = 64  # up to this many segments, queries score them all (no gathers)
GRID_CELL = 5.0  # [m] side of a spatial-index cell
GRID_MARGIN = 6.5  # [m] a cell lists every segment within this distance of it
CONTINUITY_TOLERANCE = 1.0  # [m] a successor lane starts this close to the end of its predecessor
BRANCH_LOOKAHEAD = 10.0  # [m] where branches leaving a fork are compared, left to right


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
      ``crossable (L, 2)``: whether a lane change may cross them (not a continuous line);
    - ``after_fork (L,)``: the lane starts where several roads branch (intersection, ring exits);
    - ``left_choice (L,)``, ``right_choice (L,)``: the lane LANE_LEFT / LANE_RIGHT target from
      each lane (itself when there is none; see ``_lane_choices`` for the rule);
    - ``seg_start (S, 2)``, ``seg_end (S, 2)``, ``seg_lane (S,)``, ``seg_s0 (S,)``, ``seg_is_arc (S,)``:
      the segments (lines and arcs) of all lanes, lane after lane;
    - ``outline``: per lane, ``(P, 2)`` centre-line samples (for drawing).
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

        segments = [_segments(lane) for lane in lanes]
        seg_lane = np.concatenate([np.full(len(segs["length"]), i) for i, segs in enumerate(segments)])
        cat = {k: np.concatenate([segs[k] for segs in segments]) for k in segments[0]}
        self.seg_lane = seg_lane
        self.seg_start, self.seg_end = cat["start"], cat["end"]
        self.seg_len = cat["length"]
        self.seg_dir = cat["direction"]  # unit direction of a line segment (tangent at start for arcs)
        self.seg_heading, self.seg_heading_change = cat["heading"], cat["heading_change"]
        # Arcs (CircularLane, exact): centre, radius, start phase, turn sense (+1 phase increasing)
        self.seg_is_arc, self.seg_centre, self.seg_radius = cat["is_arc"], cat["centre"], cat["radius"]
        self.seg_phase, self.seg_sense = cat["phase"], cat["sense"]
        self.has_arcs = bool(self.seg_is_arc.any())
        mid_phase = self.seg_phase + self.seg_sense * self.seg_len / self.seg_radius / 2
        self.seg_mid_cos, self.seg_mid_sin = np.cos(mid_phase), np.sin(mid_phase)
        self.seg_s0 = np.concatenate([np.concatenate([[0.0], np.cumsum(segs["length"])[:-1]]) for segs in segments])
        self.lengths = np.asarray([segs["length"].sum() for segs in segments])
        self.widths = np.asarray([lane.width_at(0.0) for lane in lanes])
        self.seg_width = self.widths[self.seg_lane]
        self.line_types = np.asarray([list(lane.line_types) for lane in lanes])
        # (L, 2): the left / right border may be crossed (not a continuous line)
        self.crossable = ~np.isin(self.line_types, [LineType.CONTINUOUS, LineType.CONTINUOUS_LINE])
        self.outline = tuple(_centre_line(lane)[0] for lane in lanes)  # (P, 2) samples, for drawing
        # Global, strictly increasing coordinate for batched "which segment holds s on lane l"
        self.lane_offset = np.concatenate([[0.0], np.cumsum(self.lengths)[:-1]])
        self.seg_global_s0 = self.lane_offset[self.seg_lane] + self.seg_s0
        # Segments of a lane are contiguous: lane i owns seg_first[i] : seg_first[i + 1]
        self.seg_first = np.searchsorted(self.seg_lane, np.arange(len(lanes) + 1))
        self.lane_first_segment = self.seg_first  # (L + 1,) the name query tables know it by
        counts = np.diff(self.seg_first)
        # (L, max segments per lane), each row padded by repeating its lane's first segment
        self.lane_segments = np.stack([np.resize(np.arange(self.seg_first[i], self.seg_first[i + 1]),
                                                 counts.max()) for i in range(len(lanes))])

        # highway-env's node graph also links lanes that do not touch (the intersection's map-edge
        # nodes join each exit to the entry beside it): a successor must start where the lane ends.
        first, last = self.seg_first[:-1], self.seg_first[1:] - 1
        self.successors = tuple(
            tuple(j for nxt in network.graph.get(_to, {})
                  for j in (self.lane_number[(_to, nxt, k)] for k in range(len(network.graph[_to][nxt])))
                  if np.linalg.norm(self.seg_start[first[j]] - self.seg_end[last[i]]) < CONTINUITY_TOLERANCE)
            for i, (_from, _to, _id) in enumerate(lane_ids)
        )
        # the roads (from, to) each lane leads onto: a route's next road is one of them or not
        self.successor_roads = tuple(frozenset(lane_ids[j][:2] for j in nxt) for nxt in self.successors)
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
        self._tensor_cache: dict = {}
        self._fast_query_order: np.ndarray | None = None  # project_point's candidates (broadcast case)
        self._goal_lane_cache: dict = {}  # lane_changes_to's and the goal's tables, shared with local views
        self._local_index: np.ndarray | None = None  # set on views made by ``local``
        self._local_cache: dict = {}
        self._query_has_arcs = self.has_arcs
        self._build_grid()
        self.left_choice, self.right_choice = self._lane_choices()
        for value in vars(self).values():  # shared between envs (cached_layout): keep it immutable
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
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
        # (L, L) bool: [i, j] when j is one of local_candidates[i]
        self.candidate_matrix = np.zeros((len(lane_ids), len(lane_ids)), dtype=bool)
        for i, candidates in enumerate(self.local_candidates):
            self.candidate_matrix[i, list(candidates)] = True
        self.candidate_matrix.setflags(write=False)
        # (L, L) bool: [i, j] when j is another branch of the fork lane i leaves (the same start node,
        # another end), e.g. the left and straight turns from one Intersection arm
        self.fork_siblings = np.array([[other[0] == index[0] and other[1] != index[1] for other in lane_ids]
                                       for index in lane_ids], dtype=bool).reshape(len(lane_ids), len(lane_ids))
        self.fork_siblings.setflags(write=False)

    def _lane_choices(self) -> tuple[np.ndarray, np.ndarray]:
        """The lane a LANE_LEFT / LANE_RIGHT command targets from each lane (the branch rule).

        1. The lateral neighbour on the same road in that direction, if the border between them
           may be crossed (not a continuous line).
        2. Otherwise, on a lane that starts at a fork, the adjacent *branch* in that direction:
           the branches leaving the same point are ordered by their lateral position 10 m in,
           seen from the fork along the lane's initial heading (left of the straight branch is
           the left turn, right of the ring is the exit). IDLE keeps whichever branch is the
           closest valid lane (the straightest continuation when entering a fork).
        3. Otherwise the lane itself: no feasible lane, no change.

        :return: ``(left_choice (L,), right_choice (L,))`` lane numbers.
        """
        n = self.num_lanes
        left = np.arange(n)
        right = np.arange(n)
        start = self.seg_start[self.seg_first[:-1]]
        crossable = self.crossable
        for i in range(n):
            if self.left_neighbour[i] >= 0 and crossable[i, 0]:
                left[i] = self.left_neighbour[i]
            if self.right_neighbour[i] >= 0 and crossable[i, 1]:
                right[i] = self.right_neighbour[i]
            if not self.after_fork[i]:
                continue
            branches = [j for j in range(n) if self.lane_ids[j][0] == self.lane_ids[i][0]
                        and np.linalg.norm(start[j] - start[i]) < CONTINUITY_TOLERANCE]
            if len(branches) < 2:
                continue
            heading = self.seg_heading[self.seg_first[i]]
            normal = np.array([-np.sin(heading), np.cos(heading)])  # to the right of travel
            ahead = [self.position(np.array([j]), np.array([min(BRANCH_LOOKAHEAD, self.lengths[j])]))[0]
                     for j in branches]
            offset = {j: float((p - start[i]) @ normal) for j, p in zip(branches, ahead)}
            more_left = [j for j in branches if offset[j] < offset[i] - 0.5]
            more_right = [j for j in branches if offset[j] > offset[i] + 0.5]
            if left[i] == i and more_left:
                left[i] = max(more_left, key=offset.get)
            if right[i] == i and more_right:
                right[i] = min(more_right, key=offset.get)
        return left, right

    def lane_changes_to(self, goal_lane: int) -> np.ndarray:
        """``(L,)`` float: the fewest lane changes from each lane to ``goal_lane``, ``inf`` where it
        cannot be reached.

        A lane reaches the goal lane through its successors (free) and through changes to a side
        lane across a border that may be crossed (``crossable``; one change each): a 0-1 shortest
        path on the reversed graph. Cached per goal lane (the graph is immutable).
        """
        goal_lane = int(goal_lane)
        if not 0 <= goal_lane < self.num_lanes:
            raise ValueError(f"LaneGraph.lane_changes_to: lane {goal_lane} is not one of the {self.num_lanes} lanes")
        if goal_lane not in self._goal_lane_cache:
            changes = np.full(self.num_lanes, np.inf)
            changes[goal_lane] = 0.0
            for _ in range(self.num_lanes):  # Bellman-Ford: at most L rounds on L lanes
                before = changes.copy()
                for i in range(self.num_lanes):
                    options = [changes[j] for j in self.successors[i]]
                    options += [changes[n] + 1.0 for n in self.side_lanes(i)]
                    changes[i] = min([changes[i], *options])
                if np.array_equal(before, changes):
                    break
            changes.setflags(write=False)
            self._goal_lane_cache[goal_lane] = changes
        return self._goal_lane_cache[goal_lane]

    def goal_branches(self, goal_lane: int) -> np.ndarray:
        """``(L,)`` int: for a lane that cannot reach ``goal_lane`` (``lane_changes_to``) and leaves a
        fork another branch of which can (``fork_siblings``), that branch (the fewest lane changes
        to the goal first, then the lowest number); ``-1`` elsewhere. The branches of a fork
        overlap where they start, and there the closest lane may be one that leads elsewhere: the
        planner's ``g`` follows this branch instead while the ego is on its surface
        (``MPPIConfig.goal_branch_at_forks``). Cached per goal lane."""
        key = ("goal branches", int(goal_lane))
        if key not in self._goal_lane_cache:
            changes = self.lane_changes_to(goal_lane)
            branches = np.full(self.num_lanes, -1, dtype=np.int64)
            for lane in np.flatnonzero(~np.isfinite(changes)):
                options = [j for j in np.flatnonzero(self.fork_siblings[lane]) if np.isfinite(changes[j])]
                if options:
                    branches[lane] = min(options, key=lambda j: (changes[j], j))
            branches.setflags(write=False)
            self._goal_lane_cache[key] = branches
        return self._goal_lane_cache[key]

    def arc_length_on(self, lane: int, point) -> float:
        """The arc length [m] of ``point`` ``(2,)`` projected on ``lane`` (``project_on_lane``),
        cached per lane and point: the planner asks it for the goal at every step."""
        point = np.asarray(point, dtype=float).reshape(2)
        key = ("arc length", int(lane), float(point[0]), float(point[1]))
        if key not in self._goal_lane_cache:
            self._goal_lane_cache[key] = float(self.project_on_lane(point[None], int(lane)).s[0])
        return self._goal_lane_cache[key]

    def road_distance_table(self, goal_lane: int, goal_s: float) -> np.ndarray:
        """``(L, 3, 2)`` float: the way [m] along the road from a point of each lane to arc length
        ``goal_s`` of ``goal_lane``, as ``min_j (table[l, j, 0] - table[l, j, 1] * s)`` over the
        lane's three options: its own successors (slope 1) and a change now to its left / right
        side lane (``side_lanes``, slope ``length(side) / length(l)``: the same fraction along it).
        A missing option has base ``inf`` and slope 0: a lane that cannot reach the goal lane has
        no finite one.

        A lane change is free here (what it costs is ``lane_changes_to``'s business); the road's
        way is what the straight-line distance misses: in a roundabout the exit three arms on is
        near across the island and far along the ring (77 m against 151 m from the entry of the
        Roundabout's seed 27). On the goal lane the way is
        ``|goal_s - s|`` (``driving_cost.road_distance``), its own option is ``goal_s - s``.
        Bellman-Ford on the lane starts, cached per ``(goal_lane, goal_s)``.
        """
        goal_lane = int(goal_lane)
        if not 0 <= goal_lane < self.num_lanes:
            raise ValueError(f"LaneGraph.road_distance_table: lane {goal_lane} is not one of the "
                             f"{self.num_lanes} lanes")
        key = ("route", goal_lane, float(goal_s))
        if key not in self._goal_lane_cache:
            lengths = self.lengths
            from_start = np.full(self.num_lanes, np.inf)  # the way from each lane's start
            from_start[goal_lane] = goal_s
            for _ in range(2 * self.num_lanes):
                before = from_start.copy()
                for i in range(self.num_lanes):
                    if i == goal_lane:
                        continue
                    options = [lengths[i] + from_start[j] for j in self.successors[i]]
                    options += [from_start[n] for n in self.side_lanes(i)]
                    from_start[i] = min([from_start[i], *options])
                if np.array_equal(before, from_start):
                    break
            table = np.zeros((self.num_lanes, 3, 2))
            table[:, :, 0] = np.inf
            for i in range(self.num_lanes):
                ends = [from_start[j] for j in self.successors[i]]
                table[i, 0] = (goal_s, 1.0) if i == goal_lane else (lengths[i] + min(ends, default=np.inf), 1.0)
                for column, side in ((1, self.left_neighbour[i]), (2, self.right_neighbour[i])):
                    if side >= 0 and side in self.side_lanes(i):
                        table[i, column] = (from_start[side], lengths[side] / lengths[i])
            table[~np.isfinite(from_start)] = (np.inf, 0.0)
            table.setflags(write=False)
            self._goal_lane_cache[key] = table
        return self._goal_lane_cache[key]

    def side_lanes(self, lane: int) -> list[int]:
        """The side lanes of ``lane`` that a lane change may reach (left first): a neighbour on the
        same road across a border that is not a continuous line (``_lane_choices`` rule 1)."""
        return [int(n[lane]) for n, ok in ((self.left_neighbour, self.crossable[:, 0]),
                                           (self.right_neighbour, self.crossable[:, 1])) if n[lane] >= 0 and ok[lane]]

    # ------------------------------------------------------------------ helpers
    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    @cached_property
    def bounds(self) -> np.ndarray:
        """``[[xmin, ymin], [xmax, ymax]]`` of the drivable area [m]."""
        pts = np.concatenate(self.outline)
        margin = self.widths.max()
        return np.stack([pts.min(0) - margin, pts.max(0) + margin])

    def _arrays(self, like):
        """The query arrays in the type (and device, dtype) of ``like``."""
        names = ("seg_start", "seg_dir", "seg_len", "seg_lane", "seg_s0", "seg_heading",
                 "seg_heading_change", "widths", "lengths", "lane_offset", "seg_global_s0",
                 "lane_segments", "cell_segments", "left_choice", "right_choice", "seg_is_arc",
                 "seg_centre", "seg_radius", "seg_phase", "seg_sense", "seg_mid_cos", "seg_mid_sin", "seg_width",
                 "lane_first_segment")
        integer = {"seg_lane", "lane_segments", "cell_segments", "left_choice", "right_choice", "lane_first_segment"}
        if not is_torch(like):  # (during __init__, only the arrays built so far)
            return {n: getattr(self, n) for n in names if hasattr(self, n)}
        torch = array_module(like)
        # integer queries (lane numbers) get float tables in torch's default float type
        dtype = like.dtype if like.is_floating_point() else torch.get_default_dtype()
        key = (like.device, dtype)
        if key not in self._tensor_cache:
            self._tensor_cache[key] = {  # torch.tensor copies: no tensor aliases the numpy tables
                n: torch.tensor(getattr(self, n), device=like.device,
                                dtype=torch.long if n in integer else torch.bool if n == "seg_is_arc" else dtype)
                for n in names
            }
        return self._tensor_cache[key]

    def _query_arrays(self, like):
        """The table that broadcast projections search: the local view's segments (all of them
        for a full graph), lines first then arcs (``n_lines``). Grid queries use ``_arrays``."""
        key = (getattr(like, "device", None), getattr(like, "dtype", None)) if not is_torch(like) or \
            like.is_floating_point() else (like.device, array_module(like).get_default_dtype())
        if key not in self._local_cache:
            full = self._arrays(like)
            index = np.arange(len(self.seg_len)) if self._local_index is None else self._local_index
            index = np.concatenate([index[~self.seg_is_arc[index]], index[self.seg_is_arc[index]]])
            n_lines = int((~self.seg_is_arc[index]).sum())
            if is_torch(like):
                index = array_module(like).as_tensor(index, device=like.device)
            table = {n: full[n][index] for n in full if n.startswith("seg_")}
            self._local_cache[key] = {**full, **table, "n_lines": n_lines}
        return self._local_cache[key]

    def local(self, center, radius: float) -> "LaneGraph":
        """A view whose projections search only the segments within ``radius`` [m] of ``center``.

        The planner's samples stay within a few tens of metres of the ego: searching the local
        lane graph instead of the map's is what the paper's "local lane graph" means and cuts
        the work of every query. Lane numbers, lane-coordinate queries (``position``,
        ``lane_heading``) and the lane tables are the full graph's. Projections of points within
        ``radius - GRID_MARGIN`` of ``center`` are exact; farther points may miss their lane.
        """
        centre = np.asarray(center, dtype=float).reshape(1, 2)
        distance = self._segment_coordinates(centre, self._arrays(centre), None, arcs=self.has_arcs)[2][0]
        index = np.nonzero(distance <= radius)[0]
        if len(index) == 0:  # far from every lane: keep the nearest segment so queries stay defined
            index = np.array([int(np.argmin(distance))])
        view = copy.copy(self)
        view._local_index = index
        view._query_has_arcs = bool(self.seg_is_arc[index].any())
        view._local_cache = {}  # the full arrays' cache stays shared with the parent
        view._fast_query_order = None
        return view

    def _build_grid(self) -> None:
        """Spatial index: for each ``GRID_CELL`` square, the segments within ``GRID_MARGIN`` of it.

        Queries then look at ``C`` candidate segments per point instead of all ``S``. Padding
        repeats a cell's first candidate (a duplicate cannot change an argmin). A cell far from
        every lane holds its ``C`` nearest segments instead, so far-off points still get the
        nearest lane among those (approximate there, and correctly off-road).
        """
        lo = self.bounds[0] - GRID_MARGIN
        shape = np.ceil((self.bounds[1] + GRID_MARGIN - lo) / GRID_CELL).astype(np.int64)
        ix, iy = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        centres = lo + (np.stack([ix.ravel(), iy.ravel()], -1) + 0.5) * GRID_CELL
        reach = GRID_CELL / np.sqrt(2) + GRID_MARGIN
        distance = self._segment_coordinates(centres, self._arrays(centres), None, arcs=self.has_arcs)[2]
        near = [np.nonzero(row <= reach)[0] for row in distance]
        width = max(1, max(len(n) for n in near))
        table = np.empty((len(centres), width), dtype=np.int64)
        for cell, (row, segs) in enumerate(zip(distance, near)):
            if len(segs) == 0:
                segs = np.argsort(row)[:width]
            table[cell] = np.resize(segs, width)
        self.grid_origin, self.grid_shape, self.cell_segments = lo, shape, table

    def _candidates(self, points, arr):
        """``(N, C)`` candidate segment numbers for each point (the grid cell's list)."""
        xp = array_module(points)
        origin = self.grid_origin
        ix = clamp(xp.floor((points[:, 0] - origin[0]) / GRID_CELL), 0, self.grid_shape[0] - 1)
        iy = clamp(xp.floor((points[:, 1] - origin[1]) / GRID_CELL), 0, self.grid_shape[1] - 1)
        cell = ix * self.grid_shape[1] + iy
        cell = cell.astype(np.int64) if xp is np else cell.long()
        return arr["cell_segments"][cell]

    @staticmethod
    def _take(arr, name, seg):
        """Segment field ``name`` for candidates ``seg`` ``(N, C)``, or as a ``(1, S)`` row to
        broadcast when ``seg`` is None (every segment; no gather, which dominates on CPU)."""
        return arr[name][None] if seg is None else arr[name][seg]

    def _segment_coordinates(self, points, arr, seg, arcs: bool):
        """For points ``(N, 2)`` and candidate segments ``seg`` ``(N, C)`` (``None``: all S of
        ``arr``): the clamped arc length ``t`` along each segment, the lateral offset ``d`` and the
        euclidean distance, each ``(N, C)`` (or ``(N, S)``).

        A query table (``_query_arrays``) lists its lines before its arcs (``n_lines``), so each
        formula runs on its own segments only; gathered candidates mix both and use ``where``.
        """
        xp = array_module(points)
        if seg is None and "n_lines" in arr:
            n = arr["n_lines"]
            lines = {k: v[None, :n] for k, v in arr.items() if k.startswith("seg_")}
            circles = {k: v[None, n:] for k, v in arr.items() if k.startswith("seg_")}
            parts = [p for p in (_line_coordinates(points, lines) if n else None,
                                 _arc_coordinates(points, circles) if n < len(arr["seg_len"]) else None) if p]
            if len(parts) == 1:
                return parts[0]
            return tuple(xp.cat([a, b], 1) if xp is not np else np.concatenate([a, b], 1)
                         for a, b in zip(*parts))
        take = {k: self._take(arr, k, seg) for k in _SEGMENT_FIELDS}
        line = _line_coordinates(points, take)
        if not arcs:
            return line
        arc = _arc_coordinates(points, take)
        is_arc = take["seg_is_arc"]
        return tuple(xp.where(is_arc, a, b) for a, b in zip(arc, line))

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
            means throughout the project. Exact for points within ``GRID_MARGIN - pi`` (~3.3 m)
            of a lane; farther, the nearest among the lanes near its grid cell.
        :param lanes: optional ``(N,)`` lane numbers: project each point on that lane instead
            (exact at any distance).
        :return: a ``LaneProjection`` of ``(N,)`` arrays.
        """
        return self._project(points, heading, lanes)[0]

    def project_with_on_road(self, points, heading=None) -> tuple[LaneProjection, object]:
        """``project(points, heading)`` and ``on_road(points)`` from one pass over the candidates."""
        projection, distance, seg, arr = self._project(points, heading, None)
        margin = distance - 0.5 * self._take(arr, "seg_width", seg)
        return projection, (margin.amin(-1) if is_torch(points) else margin.min(-1)) <= 0.0

    def project_point(self, point, heading: float) -> tuple[LaneProjection, bool]:
        """``project_with_on_road`` of one numpy point ``(2,)`` with its heading: the same projection
        (``(1,)`` arrays) and on-road flag, from compiled loops over the same candidate segments in
        the same order (the ego's lane search each step; numpy's cost per call was most of it).
        Each candidate's numbers are the numpy formulas' in their order of operations, the arcs'
        angle from numpy's own ``arctan2`` (whose SIMD kernel rounds otherwise than the C library)."""
        point = np.asarray(point, dtype=np.float64).reshape(2)
        if self._local_index is not None or len(self.seg_len) <= BROADCAST_SEGMENTS:
            candidates = self._query_order()
        else:
            candidates = self._candidates(point[None], self._arrays(point))[0]
        rotated_y, rotated_x = _arc_rotations(point[0], point[1], candidates, self.seg_is_arc, self.seg_centre,
                                              self.seg_mid_cos, self.seg_mid_sin)
        best, t, d, lane_heading, distance, on_road = _project_candidates(
            point[0], point[1], float(heading), candidates, np.arctan2(rotated_y, rotated_x), self.seg_is_arc,
            self.seg_start, self.seg_dir, self.seg_len, self.seg_centre, self.seg_radius, self.seg_sense,
            self.seg_phase, self.seg_heading, self.seg_heading_change, self.seg_width, HEADING_WEIGHT)
        projection = LaneProjection(lane=self.seg_lane[best:best + 1], s=self.seg_s0[best:best + 1] + t,
                                    d=np.array([d]), heading=np.array([lane_heading]), distance=np.array([distance]))
        return projection, on_road

    def _query_order(self) -> np.ndarray:
        """The segments a broadcast projection scores, in its order: the view's lines, then its arcs."""
        if self._fast_query_order is None:
            index = np.arange(len(self.seg_len)) if self._local_index is None else self._local_index
            self._fast_query_order = np.concatenate([index[~self.seg_is_arc[index]], index[self.seg_is_arc[index]]])
        return self._fast_query_order

    def _project(self, points, heading, lanes):
        self._check_points(points)
        xp = array_module(points)
        if heading is not None and is_torch(points) and not is_torch(heading):
            heading = xp.as_tensor(heading, dtype=points.dtype, device=points.device)
        broadcast = lanes is None and (self._local_index is not None or len(self.seg_len) <= BROADCAST_SEGMENTS)
        if broadcast:
            arr, seg = self._query_arrays(points), None
        else:  # a lane's own segments (exact on local views too), or the grid's candidates
            arr = self._arrays(points)
            seg = arr["lane_segments"][lanes] if lanes is not None else self._candidates(points, arr)
        t, lateral, distance = self._segment_coordinates(points, arr, seg, arcs=self._query_has_arcs)
        lane_heading = self._take(arr, "seg_heading", seg) + self._take(arr, "seg_heading_change", seg) \
            * t / self._take(arr, "seg_len", seg)
        score = distance
        if heading is not None and lanes is None:
            mismatch = xp.abs(wrap_to_pi(heading[:, None] - lane_heading))
            score = score + HEADING_WEIGHT * mismatch
        best = score.argmin(-1)
        rows = xp.arange(points.shape[0])
        chosen = best if seg is None else seg[rows, best]
        projection = LaneProjection(
            lane=arr["seg_lane"][chosen],
            s=arr["seg_s0"][chosen] + t[rows, best],
            d=lateral[rows, best],
            heading=lane_heading[rows, best],
            distance=distance[rows, best],
        )
        return projection, distance, seg, arr

    def project_on_lane(self, points, lane: int) -> LaneProjection:
        """Project N points ``(N, 2)`` on one lane."""
        xp = array_module(points)
        lanes = np.full(len(points), lane) if xp is np else xp.full((points.shape[0],), lane,
                                                                     dtype=xp.long, device=points.device)
        return self.project(points, lanes=lanes)

    def closest_lane(self, points, heading=None):
        """``(N,)`` lane numbers of the closest valid lane (see ``project``)."""
        return self.project(points, heading).lane

    def lateral_offset(self, points, heading=None):
        """``(N,)`` signed lateral offset [m] to the closest valid lane centre-line."""
        return self.project(points, heading).d

    def lane_heading(self, lanes, s):
        """Lane heading [rad] at arc length ``s`` (clamped to the lane), ``(N,)`` each."""
        arr = self._arrays(s)
        s = clamp(s, 0.0, arr["lengths"][lanes])
        seg = self._segment_at(lanes, s, arr)
        along = clamp(s - arr["seg_s0"][seg], 0.0, arr["seg_len"][seg])
        return arr["seg_heading"][seg] + arr["seg_heading_change"][seg] * along / arr["seg_len"][seg]

    def _segment_at(self, lanes, s, arr):
        """Segment numbers ``(N,)`` holding arc length ``s`` on ``lanes`` (s clamped to the lane)."""
        xp = array_module(s)
        s = clamp(s, 0.0, arr["lengths"][lanes])
        global_s = arr["lane_offset"][lanes] + s
        if xp is np:
            seg = np.searchsorted(arr["seg_global_s0"], global_s, side="right") - 1
        else:
            seg = xp.searchsorted(arr["seg_global_s0"], global_s.contiguous(), right=True) - 1
        # The global coordinate cannot tell a lane's end from the next lane's start (in float32
        # not even 1e-6 m before it): keep the segment inside the queried lane.
        return clamp(seg, arr["lane_first_segment"][lanes], arr["lane_first_segment"][lanes + 1] - 1)

    def position(self, lanes, s, d=None):
        """World position ``(N, 2)`` of lane coordinates ``(s, d)`` (``s`` clamped to the lane)."""
        xp = array_module(s)
        arr = self._arrays(s)
        s = clamp(s, 0.0, arr["lengths"][lanes])
        seg = self._segment_at(lanes, s, arr)
        t = (s - arr["seg_s0"][seg])[:, None]
        u = arr["seg_dir"][seg]
        normal = xp.stack([-u[:, 1], u[:, 0]], -1)
        d = xp.zeros_like(s) if d is None else d
        point = arr["seg_start"][seg] + t * u + d[:, None] * normal
        if not self.has_arcs:
            return point
        radius, sense = arr["seg_radius"][seg], arr["seg_sense"][seg]
        phi = arr["seg_phase"][seg] + sense * t[:, 0] / radius
        on_arc = arr["seg_centre"][seg] + ((radius - sense * d)[:, None]
                                             * xp.stack([xp.cos(phi), xp.sin(phi)], -1))
        return xp.where(arr["seg_is_arc"][seg][:, None], on_arc, point)

    def on_road(self, points):
        """``(N,)`` bool: the point lies within half a lane width of some lane centre-line (exact)."""
        return self.project_with_on_road(points)[1]


_SEGMENT_FIELDS = ("seg_start", "seg_dir", "seg_len", "seg_radius", "seg_sense", "seg_centre",
                   "seg_mid_cos", "seg_mid_sin", "seg_phase", "seg_is_arc")


def _line_coordinates(points, seg):
    """``(t, d, distance)`` of points ``(N, 2)`` on line segments (fields ``(1 or N, C, ...)``)."""
    xp = array_module(points)
    start, u = seg["seg_start"], seg["seg_dir"]
    rel_x, rel_y = points[:, 0:1] - start[..., 0], points[:, 1:2] - start[..., 1]
    along = rel_x * u[..., 0] + rel_y * u[..., 1]
    lateral = u[..., 0] * rel_y - u[..., 1] * rel_x
    t = clamp(along, 0.0, seg["seg_len"])
    return t, lateral, xp.sqrt(lateral**2 + (along - t) ** 2)


def _arc_coordinates(points, seg):
    """``(t, d, distance)`` of points ``(N, 2)`` on circular arcs: the angle from the arc's
    middle (one atan2 after rotating by -mid_phase, so any arc shorter than a turn works),
    clamped to the arc."""
    xp = array_module(points)
    radius, sense, centre = seg["seg_radius"], seg["seg_sense"], seg["seg_centre"]
    to_x, to_y = points[:, 0:1] - centre[..., 0], points[:, 1:2] - centre[..., 1]
    cos_mid, sin_mid = seg["seg_mid_cos"], seg["seg_mid_sin"]
    sweep = seg["seg_len"] / radius
    from_mid = xp.arctan2(to_y * cos_mid - to_x * sin_mid, to_x * cos_mid + to_y * sin_mid)
    travelled = clamp(sense * from_mid + sweep / 2, 0.0, sweep)
    phi = seg["seg_phase"] + sense * travelled
    distance = xp.sqrt((to_x - radius * xp.cos(phi)) ** 2 + (to_y - radius * xp.sin(phi)) ** 2)
    return radius * travelled, sense * (radius - xp.sqrt(to_x**2 + to_y**2)), distance


def _segments(lane: AbstractLane) -> dict[str, np.ndarray]:
    """The segments of one lane: one line (``StraightLane``), one exact arc (``CircularLane``),
    or a polyline through samples every ``SAMPLE_SPACING`` (other curves: ``SineLane``...)."""
    if isinstance(lane, CircularLane):
        start, end = lane.position(0.0, 0.0), lane.position(lane.length, 0.0)
        heading = lane.heading_at(0.0)
        return {
            "start": start[None], "end": end[None], "length": np.array([lane.length]),
            "direction": np.array([[np.cos(heading), np.sin(heading)]]),
            "heading": np.array([heading]), "heading_change": np.array([lane.direction * lane.length / lane.radius]),
            "is_arc": np.array([True]), "centre": np.asarray(lane.center, float)[None],
            "radius": np.array([float(lane.radius)]), "phase": np.array([float(lane.start_phase)]),
            "sense": np.array([float(lane.direction)]),
        }
    points, headings = _centre_line(lane)
    vec = np.diff(points, axis=0)
    length = np.linalg.norm(vec, axis=1)
    n = len(length)
    return {
        "start": points[:-1], "end": points[1:], "length": length,
        "direction": vec / np.maximum(length, 1e-9)[:, None],
        # the lane's true heading at both ends, interpolated: a chord's own direction would be off
        # by half the turn of a segment
        "heading": headings[:-1], "heading_change": wrap_to_pi(np.diff(headings)),
        "is_arc": np.zeros(n, bool), "centre": np.zeros((n, 2)), "radius": np.ones(n),
        "phase": np.zeros(n), "sense": np.ones(n),
    }


def _centre_line(lane: AbstractLane) -> tuple[np.ndarray, np.ndarray]:
    """Centre-line samples ``(P, 2)`` of a highway-env lane, endpoints included, and the lane
    heading ``(P,)`` at each."""
    if not lane.length > 0:
        # e.g. a CircularLane whose end phase lies on the wrong side of its start phase
        raise ValueError(f"LaneGraph: lane {lane} has non-positive length {lane.length}")
    # SineLane subclasses StraightLane but is curved
    straight = isinstance(lane, StraightLane) and not isinstance(lane, SineLane)
    samples = [0.0, lane.length] if straight else \
        np.linspace(0.0, lane.length, max(2, int(np.ceil(lane.length / SAMPLE_SPACING)) + 1))
    points = np.stack([lane.position(s, 0.0) for s in samples])
    headings = np.unwrap([lane.heading_at(s) for s in samples])
    return points, headings


__all__ = ["LaneGraph", "LaneProjection", "LineType"]


@njit(cache=True)
def _arc_rotations(px, py, candidates, is_arc, centre, mid_cos, mid_sin):
    """The two arguments of ``_arc_coordinates``' arctan2 for each arc of ``candidates`` (0 for lines)."""
    y = np.zeros(len(candidates))
    x = np.zeros(len(candidates))
    for k in range(len(candidates)):
        j = candidates[k]
        if is_arc[j]:
            to_x, to_y = px - centre[j, 0], py - centre[j, 1]
            y[k] = to_y * mid_cos[j] - to_x * mid_sin[j]
            x[k] = to_x * mid_cos[j] + to_y * mid_sin[j]
    return y, x


@njit(cache=True)
def _project_candidates(px, py, heading, candidates, from_mid, is_arc, start, direction, length, centre, radius,
                        sense, phase, seg_heading, heading_change, width, heading_weight):
    """``LaneGraph._project`` and the on-road margin of one point over ``candidates``, each
    candidate's numbers as ``_line_coordinates`` / ``_arc_coordinates`` compute them (``from_mid``:
    the arcs' angles): the best segment (the first of equal scores), its ``t``, ``d``, lane heading
    and distance, and whether some candidate is within half its width."""
    best, best_score = -1, np.inf
    best_t = best_d = best_heading = best_distance = 0.0
    margin = np.inf
    for k in range(len(candidates)):
        j = candidates[k]
        if is_arc[j]:
            to_x, to_y = px - centre[j, 0], py - centre[j, 1]
            sweep = length[j] / radius[j]
            travelled = min(max(sense[j] * from_mid[k] + sweep / 2, 0.0), sweep)
            phi = phase[j] + sense[j] * travelled
            ex, ey = to_x - radius[j] * np.cos(phi), to_y - radius[j] * np.sin(phi)
            distance = np.sqrt(ex * ex + ey * ey)
            t = radius[j] * travelled
            d = sense[j] * (radius[j] - np.sqrt(to_x * to_x + to_y * to_y))
        else:
            rel_x, rel_y = px - start[j, 0], py - start[j, 1]
            along = rel_x * direction[j, 0] + rel_y * direction[j, 1]
            d = direction[j, 0] * rel_y - direction[j, 1] * rel_x
            t = min(max(along, 0.0), length[j])
            distance = np.sqrt(d * d + (along - t) * (along - t))
        lane_heading = seg_heading[j] + heading_change[j] * t / length[j]
        angle = heading - lane_heading
        score = distance + heading_weight * abs(angle - (2 * np.pi) * np.rint(angle / (2 * np.pi)))
        if score < best_score:
            best, best_score = k, score
            best_t, best_d, best_heading, best_distance = t, d, lane_heading, distance
        margin = min(margin, distance - 0.5 * width[j])
    return candidates[best], best_t, best_d, best_heading, best_distance, margin <= 0.0
