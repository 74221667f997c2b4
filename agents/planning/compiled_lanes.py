"""``LaneGraph``'s point queries for one point at a time, compiled (numba): the planner's fast path.

``holo_env.lane_graph.LaneGraph`` answers batched queries with broadcast numpy/torch arithmetic,
which is right for thousands of points and slow for one (~0.1 ms of dispatch per query). The
compiled cost (``agents.planning.compiled_cost``) and the compiled meta-action model
(``agents.planning.compiled_meta_action``) call these per point inside their own loops. Same
formulas as ``LaneGraph`` (lines and exact arcs), in float64; ``tests/test_compiled.py`` checks
them against it.

The graph is passed as a ``segment_table``: one row per segment, columns ``SEGMENT_COLUMNS`` (the
constants below name the ones read by position).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from holo_env.lane_graph import HEADING_WEIGHT, LaneGraph

SEGMENT_COLUMNS = ("start_x", "start_y", "dir_x", "dir_y", "length", "heading", "heading_change", "width",
                   "is_arc", "centre_x", "centre_y", "radius", "phase", "sense", "mid_cos", "mid_sin", "lane", "s0")
LENGTH, HEADING, HEADING_CHANGE, WIDTH, IS_ARC, RADIUS, SENSE, LANE, S0 = 4, 5, 6, 7, 8, 11, 13, 16, 17


def segment_table(graph: LaneGraph, query_order: bool = True) -> np.ndarray:
    """``(S, len(SEGMENT_COLUMNS))`` float64 rows of ``graph``'s segments.

    :param query_order: the segments a projection searches (a local view's own), in the order of
        ``LaneGraph._query_arrays`` (lines, then arcs), so that ties go to the same segment as in
        the reference; ``False``: all segments in the graph's order (lane after lane, the order
        ``LaneGraph.lane_first_segment`` indexes).
    """
    if query_order:
        q = graph._query_arrays(np.zeros((1, 2)))
    else:
        q = {n: getattr(graph, n) for n in ("seg_start", "seg_dir", "seg_len", "seg_heading", "seg_heading_change",
                                             "seg_width", "seg_is_arc", "seg_centre", "seg_radius", "seg_phase",
                                             "seg_sense", "seg_mid_cos", "seg_mid_sin", "seg_lane", "seg_s0")}
    columns = [q["seg_start"][:, 0], q["seg_start"][:, 1], q["seg_dir"][:, 0], q["seg_dir"][:, 1], q["seg_len"],
               q["seg_heading"], q["seg_heading_change"], q["seg_width"], q["seg_is_arc"], q["seg_centre"][:, 0],
               q["seg_centre"][:, 1], q["seg_radius"], q["seg_phase"], q["seg_sense"], q["seg_mid_cos"],
               q["seg_mid_sin"], q["seg_lane"], q["seg_s0"]]
    return np.ascontiguousarray(np.stack([np.asarray(c, dtype=np.float64) for c in columns], 1))


@njit(cache=True)
def wrap_to_pi(angle):
    return angle - 2.0 * math.pi * np.round(angle / (2.0 * math.pi))


@njit(cache=True)
def segment_coordinates(px, py, seg, j):
    """``(t, d, distance)`` of a point on segment row ``j``: the clamped arc length along it, the
    signed lateral offset and the euclidean distance (``lane_graph._line_coordinates`` /
    ``_arc_coordinates``)."""
    length = seg[j, LENGTH]
    if seg[j, IS_ARC] == 0.0:
        ux, uy = seg[j, 2], seg[j, 3]
        rx, ry = px - seg[j, 0], py - seg[j, 1]
        along = rx * ux + ry * uy
        t = min(max(along, 0.0), length)
        lateral = ux * ry - uy * rx
        return t, lateral, math.sqrt(lateral * lateral + (along - t) ** 2)
    radius, sense = seg[j, RADIUS], seg[j, SENSE]
    tx, ty = px - seg[j, 9], py - seg[j, 10]
    cos_mid, sin_mid = seg[j, 14], seg[j, 15]
    sweep = length / radius
    from_mid = math.atan2(ty * cos_mid - tx * sin_mid, tx * cos_mid + ty * sin_mid)
    travelled = min(max(sense * from_mid + 0.5 * sweep, 0.0), sweep)
    phi = seg[j, 12] + sense * travelled
    distance = math.sqrt((tx - radius * math.cos(phi)) ** 2 + (ty - radius * math.sin(phi)) ** 2)
    return radius * travelled, sense * (radius - math.sqrt(tx * tx + ty * ty)), distance


@njit(cache=True)
def _distance_bound(px, py, seg, j):
    """A lower bound on the distance of a point to segment row ``j``, cheaper than the distance:
    to the line through a line segment, to the circle of an arc."""
    if seg[j, IS_ARC] == 0.0:
        return abs(seg[j, 2] * (py - seg[j, 1]) - seg[j, 3] * (px - seg[j, 0]))
    tx, ty = px - seg[j, 9], py - seg[j, 10]
    return abs(math.sqrt(tx * tx + ty * ty) - seg[j, RADIUS])


@njit(cache=True)
def project_point(px, py, psi, seg, hint=-1):
    """The closest valid lane of one point over every row of ``seg`` (``LaneGraph.project`` with the
    heading, and ``on_road``): ``(row, t along it, lateral offset d, lane heading, on_road)``.

    A segment whose distance bound is beyond the best score so far cannot be the closest lane (the
    heading term is >= 0) and is skipped unless it could still put the point on the road; ``hint``
    (e.g. the row a roll-out's previous point chose) is scored first, so that most are skipped.
    Ties go to the lowest row, as the reference's argmin.
    """
    best, best_score = -1, math.inf
    best_t = best_d = best_heading = 0.0
    on_road = False
    for i in range(-1, seg.shape[0]):
        j = hint if i < 0 else i
        if j < 0 or (i >= 0 and j == hint):
            continue
        half_width = 0.5 * seg[j, WIDTH]
        if best >= 0:
            bound = _distance_bound(px, py, seg, j)
            if (bound > best_score or (bound == best_score and j > best)) and (on_road or bound > half_width):
                continue
        t, lateral, distance = segment_coordinates(px, py, seg, j)
        if distance <= half_width:
            on_road = True
        heading = seg[j, HEADING] + seg[j, HEADING_CHANGE] * t / seg[j, LENGTH]
        mismatch = abs(wrap_to_pi(psi - heading))
        score = distance + HEADING_WEIGHT * mismatch
        if score < best_score or (score == best_score and j < best):
            best, best_score, best_t, best_d, best_heading = j, score, t, lateral, heading
    return best, best_t, best_d, best_heading, on_road


@njit(cache=True)
def project_on_lane(px, py, segments, first, last):
    """A point on one lane, rows ``first:last`` of a graph-order table: ``(s, d)`` on the closest
    of its segments (``LaneGraph.project(points, lanes=...)``)."""
    best, best_distance, best_t, best_d = first, math.inf, 0.0, 0.0
    for j in range(first, last):
        t, lateral, distance = segment_coordinates(px, py, segments, j)
        if distance < best_distance:
            best, best_distance, best_t, best_d = j, distance, t, lateral
    return segments[best, S0] + best_t, best_d


@njit(cache=True)
def distance_to_lane(px, py, segments, first, last):
    """The euclidean distance of a point to one lane's centre-line, rows ``first:last`` of a
    graph-order table (``LaneGraph.project(points, lanes=...).distance``)."""
    best = math.inf
    for j in range(first, last):
        best = min(best, segment_coordinates(px, py, segments, j)[2])
    return best


@njit(cache=True)
def lane_heading(segments, first, last, lane_length, s):
    """Heading of a lane (rows ``first:last``) at arc length ``s``, clamped to the lane
    (``LaneGraph.lane_heading``)."""
    s = min(max(s, 0.0), lane_length)
    j = first
    while j + 1 < last and segments[j + 1, S0] <= s:
        j += 1
    along = min(max(s - segments[j, S0], 0.0), segments[j, LENGTH])
    return segments[j, HEADING] + segments[j, HEADING_CHANGE] * along / segments[j, LENGTH]
