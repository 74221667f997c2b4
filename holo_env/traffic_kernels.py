"""The traffic sub-step's arithmetic, compiled (numba): loops over a road's vehicles in one call each.

highway-env's per-vehicle formulas as numpy operations over arrays spent most of their time in
numpy's cost per call (~1.5 us, some hundred calls a sub-step, for a few dozen vehicles). These
kernels run the same formulas as loops (``holo_env.traffic_step`` and ``FastRoad`` read the states
in and write the results back), operation for operation, so that the results equal highway-env's
methods bit for bit:

- ``math`` functions compile to the C library's, which are Python's ``math`` ones too, except
  ``math.hypot``: CPython computes it itself (``py_hypot`` is its algorithm).
- numpy's SIMD ``power`` and ``arctan`` round otherwise than the C library: IDM's free-road term
  (numpy's power, as highway-env's) and the sine lanes' heading (numpy's arctan) are computed by
  numpy outside the kernels and passed in.

A road's lanes come as the arrays of ``holo_env.lane_table.LaneTable.kernel_arrays``; lanes of a
kind other than straight, circular and sine stay with ``LaneTable`` (the road does not call these).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from holo_env.lane_table import CIRCULAR, SINE

_DBL_MIN = 2.2250738585072014e-308
_SPLIT = 134217729.0  # 2^27 + 1, Dekker's splitter


@njit(cache=True, inline="always")
def _two_product(x, y):
    """``(p, e)`` with ``p = fl(x * y)`` and ``p + e == x * y`` exactly (Dekker)."""
    t = x * _SPLIT
    x_hi = t - (t - x)
    x_lo = x - x_hi
    t = y * _SPLIT
    y_hi = t - (t - y)
    y_lo = y - y_hi
    p = x * y
    return p, ((x_hi * y_hi - p) + x_hi * y_lo + x_lo * y_hi) + x_lo * y_lo


@njit(cache=True)
def py_hypot(x: float, y: float) -> float:
    """CPython's ``math.hypot(x, y)`` (``vector_norm`` in ``Modules/mathmodule.c``) for finite
    ``x``, ``y``: an error-free sum of squares, its square root and one correction step; the C
    library's ``hypot`` (numpy's, numba's) rounds otherwise in about one case in a hundred."""
    a, b = abs(x), abs(y)
    largest = max(a, b)
    if largest == 0.0:
        return largest
    _, exponent = math.frexp(largest)
    if exponent < -1023:
        return _DBL_MIN * py_hypot(a / _DBL_MIN, b / _DBL_MIN)
    scale = math.ldexp(1.0, -exponent)
    total, low_products, low_sums = 1.0, 0.0, 0.0
    for value in (a, b):
        value *= scale
        hi, lo = _two_product(value, value)
        s = total + hi
        low_sums += (total - s) + hi
        total = s
        low_products += lo
    h = math.sqrt(total - 1.0 + (low_products + low_sums))
    hi, lo = _two_product(-h, h)
    s = total + hi
    low_sums += (total - s) + hi
    total = s
    low_products += lo
    h += (total - 1.0 + (low_products + low_sums)) / (2.0 * h)
    return h / scale


@njit(cache=True, inline="always")
def wrap(angle):
    """highway-env's ``wrap_to_pi``, by Python's float modulo."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


@njit(cache=True)
def lane_coordinates(kind, origin, axis, radius, start_phase, sense, wave, lane, x, y):
    """``(s, lateral)`` of point ``(x, y)`` on lane number ``lane``: highway-env's ``local_coordinates``."""
    dx = x - origin[lane, 0]
    dy = y - origin[lane, 1]
    if kind[lane] == CIRCULAR:
        turned = wrap(math.atan2(dy, dx) - start_phase[lane])
        return sense[lane] * turned * radius[lane], sense[lane] * (radius[lane] - py_hypot(dx, dy))
    ux, uy = axis[lane, 0], axis[lane, 1]
    s, lateral = dx * ux + dy * uy, dx * -uy + dy * ux
    if kind[lane] == SINE:
        lateral -= wave[lane, 0] * math.sin(wave[lane, 1] * s + wave[lane, 2])
    return s, lateral


@njit(cache=True)
def heading_at(kind, heading, radius, start_phase, sense, lane, s):
    """highway-env's ``heading_at`` of a straight or circular lane (a sine lane's: ``LaneTable``)."""
    if kind[lane] == CIRCULAR:
        return sense[lane] * s / radius[lane] + start_phase[lane] + math.pi / 2 * sense[lane]
    return heading[lane]


@njit(cache=True)
def project(kind, origin, axis, radius, start_phase, sense, wave, length, half_width, vehicle_length,
            lanes, points, margin):
    """Every point on each of ``lanes`` ``(K,)``: ``s`` and ``lateral`` ``(K, M)`` of ``points``
    ``(M, 2)``, and ``on`` ``(K, M)``, highway-env's ``on_lane`` with ``margin``."""
    k_count, m = len(lanes), len(points)
    s = np.empty((k_count, m))
    lateral = np.empty((k_count, m))
    on = np.empty((k_count, m), dtype=np.bool_)
    for k in range(k_count):
        lane = lanes[k]
        for j in range(m):
            sj, rj = lane_coordinates(kind, origin, axis, radius, start_phase, sense, wave, lane,
                                      points[j, 0], points[j, 1])
            s[k, j], lateral[k, j] = sj, rj
            on[k, j] = (abs(rj) <= half_width[lane] + margin and -vehicle_length[lane] <= sj
                        and sj < length[lane] + vehicle_length[lane])
    return s, lateral, on


@njit(cache=True)
def neighbours(own_s, candidate_s, matched, row):
    """``(front, rear)`` rows of entity ``row`` on one lane (-1: none), as highway-env's
    ``Road.neighbour_vehicles``: of the matched entities, the nearest with ``s_v >= s`` (of equal
    ones, the last in road order) and the nearest with ``s_v < s`` (of equal ones, the first).

    :param own_s: ``(M,)`` each entity's s on the lane (the querying one's is read);
        ``candidate_s``: ``(M,)`` the s a matched entity is found at (the same, or shifted onto a
        connected lane); ``matched``: ``(M,)`` bool.
    """
    s = own_s[row]
    front, rear = -1, -1
    s_front, s_rear = 0.0, 0.0
    for j in range(len(own_s)):
        if j == row or not matched[j]:
            continue
        s_v = candidate_s[j]
        if s <= s_v and (front < 0 or s_v <= s_front):
            front, s_front = j, s_v
        if s_v < s and (rear < 0 or s_v > s_rear):
            rear, s_rear = j, s_v
    return front, rear


# columns of the ``behaviour`` rows of ``idm_inputs`` and ``steer_and_accelerate``: highway-env's names
TARGET_SPEED, SPEED_LIMIT, DELTA, COMFORT_ACC_MAX, COMFORT_ACC_MIN, DISTANCE_WANTED, TIME_WANTED, LENGTH = range(8)


@njit(cache=True)
def idm_inputs(rows, lanes, target_lanes, slot, own_s, speeds, behaviour, tau_pursuit, kind, heading, radius,
               start_phase, sense):
    """What ``steer_and_accelerate`` needs before numpy's power, for N traffic vehicles: the slots
    of their lane and target lane in the projections (``slot``: lane number -> row of ``own_s``),
    where steering aims on the target lane (``s + TAU_PURSUIT * speed``), the lane heading there
    (straight and circular lanes; a sine lane's is ``LaneTable``'s), and the base of IDM's free-road
    power, ``max(v, 0) / |not_zero(v0)|``, the target speed ``v0`` clipped to ``[0, limit]`` where
    the lane has a speed limit (``nan``: none).

    :param behaviour: ``(N, 8)`` rows of the columns ``TARGET_SPEED`` ... ``LENGTH``.
    """
    n = len(rows)
    lane_k, target_k = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    s_ahead, heading_ahead, ratio = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        lane_k[i], target_k[i] = slot[lanes[i]], slot[target_lanes[i]]
        speed = speeds[rows[i]]
        s_ahead[i] = own_s[target_k[i], rows[i]] + speed * tau_pursuit
        heading_ahead[i] = heading_at(kind, heading, radius, start_phase, sense, target_lanes[i], s_ahead[i])
        target, limit = behaviour[i, TARGET_SPEED], behaviour[i, SPEED_LIMIT]
        if not math.isnan(limit):
            target = min(max(target, 0.0), limit)
        target = target if abs(target) > 1e-2 else (1e-2 if target >= 0 else -1e-2)
        ratio[i] = max(speed, 0.0) / abs(target)
    return lane_k, target_k, s_ahead, heading_ahead, ratio


@njit(cache=True)
def steer_and_accelerate(rows, lane_k, target_k, own_s, candidate_s, matched, lateral, heading_ahead,
                         speeds, headings, power, behaviour, kp_lateral, kp_heading, max_steering, acc_max):
    """Steering and acceleration ``(N,)`` of N traffic vehicles, as highway-env's ``IDMVehicle.act``
    after its lane decisions: ``steering_control`` to the target lane; IDM behind the leader on the
    current lane, the lower of that and the target lane's while changing lanes, clipped to ``acc_max``.

    :param rows: ``(N,)`` each vehicle's entity row; ``lane_k``, ``target_k``: ``(N,)`` the rows of
        its lane and its target lane in the projections ``own_s``, ``candidate_s``, ``matched``,
        ``lateral`` ``(K, M)`` (``neighbours``; ``lateral`` from the lane's own projection).
    :param heading_ahead: ``(N,)`` the target lane's heading at ``TAU_PURSUIT * speed`` ahead.
    :param speeds, headings: ``(M,)`` every entity's.
    :param power: ``(N,)`` ``(v / v0)^DELTA`` of IDM's free-road term (numpy's power, of ``idm_inputs``' base).
    :param behaviour: ``(N, 8)`` rows of the columns ``TARGET_SPEED`` ... ``LENGTH``.
    """
    n = len(rows)
    steering = np.empty(n)
    acceleration = np.empty(n)
    for i in range(n):
        row = rows[i]
        speed, heading = speeds[row], headings[row]
        # ControlledVehicle.steering_control on the target lane
        v = speed if abs(speed) > 1e-2 else (1e-2 if speed >= 0 else -1e-2)  # utils.not_zero
        command = math.asin(min(max(-kp_lateral * lateral[target_k[i], row] / v, -1.0), 1.0))
        reference = heading_ahead[i] + min(max(command, -math.pi / 4), math.pi / 4)
        slip = math.asin(min(max(behaviour[i, LENGTH] / 2 / v * kp_heading * wrap(reference - heading), -1.0), 1.0))
        steering[i] = min(max(math.atan(2 * math.tan(slip)), -max_steering), max_steering)
        # IDMVehicle.acceleration behind the leader of each lane; gaps on the vehicle's own lane
        comfort_max, comfort_min = behaviour[i, COMFORT_ACC_MAX], behaviour[i, COMFORT_ACC_MIN]
        distance_wanted, time_wanted = behaviour[i, DISTANCE_WANTED], behaviour[i, TIME_WANTED]
        free = comfort_max * (1 - power[i])
        best = 0.0
        searches = 1 if lane_k[i] == target_k[i] else 2
        for q in range(searches):
            k = lane_k[i] if q == 0 else target_k[i]
            front, _ = neighbours(own_s[k], candidate_s[k], matched[k], row)
            a = free
            if front >= 0:
                own = own_s[lane_k[i]]
                gap = own[front] - own[row]
                cos, sin = math.cos(heading), math.sin(heading)
                front_speed, front_heading = speeds[front], headings[front]
                dv = ((speed * cos - front_speed * math.cos(front_heading)) * cos
                      + (speed * sin - front_speed * math.sin(front_heading)) * sin)
                desired = distance_wanted + speed * time_wanted + speed * dv / (2 * math.sqrt(-comfort_max * comfort_min))
                gap = gap if abs(gap) > 1e-2 else (1e-2 if gap >= 0 else -1e-2)
                a = a - comfort_max * (desired / gap) ** 2
            best = a if q == 0 else min(best, a)
        acceleration[i] = min(max(best, -acc_max), acc_max)
    return steering, acceleration


@njit(cache=True)
def move(x, y, heading, speed, steering, acceleration, crashed, max_speed, min_speed, length, dt):
    """highway-env's ``Vehicle.clip_actions`` and ``Vehicle.step`` (the kinematic bicycle; a crashed
    vehicle brakes to a stop), the speed kept >= 0, in place on the ``(N,)`` arrays; ``steering``
    and ``acceleration`` are left clipped, as ``clip_actions`` leaves them."""
    for i in range(len(x)):
        if crashed[i]:
            steering[i] = 0.0
            acceleration[i] = -1.0 * speed[i]
        if speed[i] > max_speed[i]:
            acceleration[i] = min(acceleration[i], 1.0 * (max_speed[i] - speed[i]))
        elif speed[i] < min_speed[i]:
            acceleration[i] = max(acceleration[i], 1.0 * (min_speed[i] - speed[i]))
        beta = math.atan(0.5 * math.tan(steering[i]))
        step = speed[i] * dt
        x[i] = x[i] + step * math.cos(heading[i] + beta)
        y[i] = y[i] + step * math.sin(heading[i] + beta)
        heading[i] = heading[i] + speed[i] * math.sin(beta) / (length[i] / 2) * dt
        speed[i] = max(speed[i] + acceleration[i] * dt, 0.0)


@njit(cache=True)
def closest_candidates(kind, origin, axis, radius, start_phase, sense, wave, lane_heading, length,
                       candidates, counts, points, headings, limit):
    """The lane of each of N vehicles after it moved: the closest of its ``candidates`` ``(N, C)``
    (the first ``counts`` of each row) by highway-env's ``distance_with_heading``, the first of
    equal distances; -1 where even that one is ``limit`` or farther (the map-wide search's case)."""
    n = len(points)
    best = np.empty(n, dtype=np.int64)
    for i in range(n):
        best_lane, best_distance = -1, math.inf
        for c in range(counts[i]):
            lane = candidates[i, c]
            s, r = lane_coordinates(kind, origin, axis, radius, start_phase, sense, wave, lane,
                                    points[i, 0], points[i, 1])
            angle = wrap(headings[i] - heading_at(kind, lane_heading, radius, start_phase, sense, lane, s))
            distance = abs(r) + max(s - length[lane], 0.0) + max(-s, 0.0) + abs(angle)
            if distance < best_distance:
                best_lane, best_distance = lane, distance
        best[i] = best_lane if best_distance < limit else -1
    return best


@njit(cache=True)
def overlapping_pairs(position, heading, size):
    """Pairs ``(i, j)``, i < j, of oriented rectangles that overlap (touching counts), as
    ``holo_env.geometry.rectangles_overlap`` after the bounding-circle test of ``FastRoad``:
    ``(P, 2)`` rows."""
    n = len(position)
    cos = np.empty(n)
    sin = np.empty(n)
    reach = np.empty(n)
    for i in range(n):
        cos[i], sin[i] = math.cos(heading[i]), math.sin(heading[i])
        reach[i] = math.hypot(size[i, 0], size[i, 1])
    pairs = np.empty((n * (n - 1) // 2, 2), dtype=np.int64)
    found = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = position[i, 0] - position[j, 0], position[i, 1] - position[j, 1]
            if not math.sqrt(dx * dx + dy * dy) < 0.5 * (reach[i] + reach[j]):
                continue
            if boxes_overlap(position[i, 0], position[i, 1], cos[i], sin[i], 0.5 * size[i, 0], 0.5 * size[i, 1],
                             position[j, 0], position[j, 1], cos[j], sin[j], 0.5 * size[j, 0], 0.5 * size[j, 1]):
                pairs[found, 0], pairs[found, 1] = i, j
                found += 1
    return pairs[:found]


@njit(cache=True)
def boxes_overlap(ax, ay, a_cos, a_sin, a_half_l, a_half_w, bx, by, b_cos, b_sin, b_half_l, b_half_w):
    """``holo_env.geometry.rectangles_overlap`` of two rectangles (centre, heading's cos and sin, half
    length and width), in its order of operations: touching overlaps. The planner's compiled cost
    tests its collisions with it too."""
    dx, dy = bx - ax, by - ay
    for k in range(4):
        if k == 0:
            nx, ny = a_cos, a_sin
        elif k == 1:
            nx, ny = -a_sin, a_cos
        elif k == 2:
            nx, ny = b_cos, b_sin
        else:
            nx, ny = -b_sin, b_cos
        ra = a_half_l * abs(a_cos * nx + a_sin * ny) + a_half_w * abs(-a_sin * nx + a_cos * ny)
        rb = b_half_l * abs(b_cos * nx + b_sin * ny) + b_half_w * abs(-b_sin * nx + b_cos * ny)
        if abs(dx * nx + dy * ny) > ra + rb:
            return False
    return True


@njit(cache=True)
def project_connected(kind, origin, axis, radius, start_phase, sense, wave, length, half_width, vehicle_length,
                      chain, offsets, points, margin):
    """Every point on lane ``chain[0]`` as highway-env's ``neighbour_vehicles_connected_lanes`` finds
    it: ``(own_s, candidate_s, matched, lateral)``, each ``(M,)``; a point is matched on the lane or
    else on the first lane of ``chain`` (its next and previous lanes) it is on, at its s there
    plus the lane's ``offsets`` entry (``own_s``, ``lateral``: on ``chain[0]`` itself)."""
    m = len(points)
    own_s, lateral = np.empty(m), np.empty(m)
    candidate_s = np.full(m, np.nan)
    matched = np.zeros(m, dtype=np.bool_)
    for c in range(len(chain)):
        lane = chain[c]
        for j in range(m):
            s, r = lane_coordinates(kind, origin, axis, radius, start_phase, sense, wave, lane,
                                    points[j, 0], points[j, 1])
            if c == 0:
                own_s[j], lateral[j] = s, r
            if not matched[j] and (abs(r) <= half_width[lane] + margin and -vehicle_length[lane] <= s
                                   and s < length[lane] + vehicle_length[lane]):
                candidate_s[j] = s + offsets[c]
                matched[j] = True
    return own_s, candidate_s, matched, lateral


@njit(cache=True, inline="always")
def _lane_pose(seg_start, seg_dir, seg_len, seg_s0, seg_heading, seg_heading_change, seg_is_arc, seg_centre,
               seg_radius, seg_phase, seg_sense, seg_global_s0, lengths, lane_offset, lane_first_segment, lane, s):
    """``(x, y, heading)`` at ``s`` on ``lane`` (clamped to it), as ``LaneGraph.position`` and ``lane_heading``."""
    s = min(max(s, 0.0), lengths[lane])
    seg = np.searchsorted(seg_global_s0, lane_offset[lane] + s, side="right") - 1
    seg = min(max(seg, lane_first_segment[lane]), lane_first_segment[lane + 1] - 1)
    t = s - seg_s0[seg]
    if seg_is_arc[seg]:
        phi = seg_phase[seg] + seg_sense[seg] * t / seg_radius[seg]
        x = seg_centre[seg, 0] + seg_radius[seg] * math.cos(phi)
        y = seg_centre[seg, 1] + seg_radius[seg] * math.sin(phi)
    else:
        x = seg_start[seg, 0] + t * seg_dir[seg, 0] + 0.0 * -seg_dir[seg, 1]
        y = seg_start[seg, 1] + t * seg_dir[seg, 1] + 0.0 * seg_dir[seg, 0]
    along = min(max(t, 0.0), seg_len[seg])
    return x, y, seg_heading[seg] + seg_heading_change[seg] * along / seg_len[seg]


@njit(cache=True)
def route_poses(seg_start, seg_dir, seg_len, seg_s0, seg_heading, seg_heading_change, seg_is_arc, seg_centre,
                seg_radius, seg_phase, seg_sense, seg_global_s0, lengths, lane_offset, lane_first_segment, chains,
                chain_length, s):
    """Poses along chains of lanes: ``(F, T, 2)`` positions and ``(F, T)`` headings at ``s`` ``(F, T)``
    along each chain ``chains`` ``(F, C)`` (its first ``chain_length`` lanes; a lane starts where the
    ones before it end, their lengths summed in order), on the lane each ``s`` falls in, past the
    last one at its end."""
    f_count, steps = s.shape
    xy = np.empty((f_count, steps, 2))
    heading = np.empty((f_count, steps))
    starts = np.empty(chains.shape[1])
    for f in range(f_count):
        starts[0] = 0.0
        for c in range(1, chain_length[f]):
            starts[c] = starts[c - 1] + lengths[chains[f, c - 1]]
        for t in range(steps):
            k = 0
            for c in range(1, chain_length[f]):
                if s[f, t] > starts[c]:
                    k += 1
            xy[f, t, 0], xy[f, t, 1], heading[f, t] = _lane_pose(
                seg_start, seg_dir, seg_len, seg_s0, seg_heading, seg_heading_change, seg_is_arc, seg_centre,
                seg_radius, seg_phase, seg_sense, seg_global_s0, lengths, lane_offset, lane_first_segment,
                chains[f, k], s[f, t] - starts[k])
    return xy, heading


@njit(cache=True)
def conflicting_pairs(xy, heading, distance, length, width):
    """Pairs ``(i, j)``, i < j, of predicted trajectories ``xy`` ``(N, T, 2)``, ``heading`` ``(N, T)``
    that come within ``distance`` of each other at some time and whose ``length`` x ``width``
    boxes overlap at some time (``FastRoad.enforce_road_rules``' test): ``(P, 2)`` rows."""
    n, steps = xy.shape[0], xy.shape[1]
    cos, sin = np.cos(heading), np.sin(heading)
    pairs = np.empty((n * (n - 1) // 2, 2), dtype=np.int64)
    found = 0
    for i in range(n):
        for j in range(i + 1, n):
            close = False
            for t in range(steps):
                dx, dy = xy[i, t, 0] - xy[j, t, 0], xy[i, t, 1] - xy[j, t, 1]
                if math.sqrt(dx * dx + dy * dy) < distance:
                    close = True
                    break
            if not close:
                continue
            for t in range(steps):
                if boxes_overlap(xy[i, t, 0], xy[i, t, 1], cos[i, t], sin[i, t], 0.5 * length, 0.5 * width,
                                 xy[j, t, 0], xy[j, t, 1], cos[j, t], sin[j, t], 0.5 * length, 0.5 * width):
                    pairs[found, 0], pairs[found, 1] = i, j
                    found += 1
                    break
    return pairs[:found]
