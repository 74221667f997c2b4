"""The Markov meta-action model ``g(x, o, h) -> [a, delta]`` of the paper ("High-level action model").

Meta-actions use highway-env's indices and names (``DiscreteMetaAction``)::

    0 LANE_LEFT   1 IDLE   2 LANE_RIGHT   3 FASTER   4 SLOWER

Unlike highway-env, nothing is stored between steps: the target speed and the target lane are
recomputed from the current state and the lane graph at every call, which keeps the high-level
decision process Markov.

Longitudinal: ``i* = clip(argmin_i |v^i - v| + Delta(h), 0, M-1)`` on the grid ``(0, 4.5, 9)``,
``Delta = +1`` for FASTER, ``-1`` for SLOWER, and ``a = clip(K_a (v^{i*} - v), -a_max, a_max)``.

Lateral: the target lane is the closest valid lane (``LaneGraph.project`` with the heading) or,
for LANE_LEFT / LANE_RIGHT, ``LaneGraph.left_choice`` / ``right_choice`` of it: the adjacent lane
when its border may be crossed, else the adjacent branch at a fork, else the lane itself (the
branch rule is documented in ``LaneGraph._lane_choices``). Then, with ``(s, d)`` the coordinates
of the ego in the target lane:

1. ``theta_fut = theta(s + v tau_p)``, the lane heading a short lookahead ahead;
2. ``v_lat = -K_lat d``;
3. ``psi_ref = theta_fut + clip(asin(clip(v_lat / nz(v), -1, 1)), -psi_bar, psi_bar)``;
4. ``psi_dot = K_psi wrap(psi_ref - psi)``;
5. ``gamma = asin(clip(l psi_dot / nz(v), -1, 1))``;
6. ``delta = clip(atan(2 tan(clip(gamma, -pi/2 + eps, pi/2 - eps))), -delta_max, delta_max)``;

with ``nz(v) = sign(v) max(|v|, 1e-2)``, taking ``sign(0) = +1`` (the paper's ``sign(0) = 0``
would divide by zero at standstill).

Letters in shapes: B batch (any number of states, e.g. K x H planner samples flattened).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from holo_env.geometry import HALF_WHEELBASE, array_module, clamp, wrap_to_pi
from holo_env.lane_graph import LaneGraph
from holo_env.limits import LIMITS
from holo_env.validation import check_real, is_finite_real


class MetaAction(IntEnum):
    """highway-env's ``DiscreteMetaAction`` indices."""

    LANE_LEFT = 0
    IDLE = 1
    LANE_RIGHT = 2
    FASTER = 3
    SLOWER = 4


@dataclass(frozen=True)
class MetaActionConfig:
    """Gains and bounds of ``g``, the paper's values."""

    speed_grid: tuple[float, ...] = (0.0, 4.5, 9.0)  # [m/s] target speeds V
    speed_gain: float = 1 / 0.6  # [1/s] K_a
    max_accel: float = LIMITS.max_accel  # [m/s^2] a_max
    # [m/s^2] the bound of a > 0 (a departure, default the paper's a_max): the effort metric is
    # the mean of a^2, and FASTER at a_max spends most of it in reaching the speed (benchmarks/results)
    max_speedup: float = LIMITS.max_accel
    lookahead_time: float = 0.1  # [s] tau_p
    lateral_gain: float = 0.5  # [1/s] K_lat
    max_heading_correction: float = math.pi / 4  # [rad] psi_bar
    heading_gain: float = 3.0  # [1/s] K_psi
    max_steer: float = LIMITS.max_steer  # [rad] delta_max
    tan_margin: float = 1e-3  # [rad] eps before the tan
    min_speed: float = 1e-2  # [m/s] floor of nz(v)
    half_wheelbase: float = HALF_WHEELBASE  # [m] l

    def __post_init__(self):
        grid = self.speed_grid
        values = tuple(grid) if isinstance(grid, (tuple, list, np.ndarray)) else ()
        # >= 0: g drives forwards (no goal lies behind the ego; the traffic never reverses either)
        if not values or not all(is_finite_real(v) and v >= 0 for v in values) \
                or any(b <= a for a, b in zip(values, values[1:])):
            raise ValueError(f"MetaActionConfig.speed_grid must be a non-empty, strictly increasing sequence "
                             f"of finite speeds >= 0 [m/s], e.g. (0.0, 4.5, 9.0), got {grid!r}")
        object.__setattr__(self, "speed_grid", tuple(float(v) for v in values))  # hashable, as the default
        positive = dict(low=0.0, low_open=True)
        below_half_pi = dict(high=math.pi / 2, high_open=True, high_label="pi/2")
        for name, bounds in (
                ("speed_gain", positive),
                ("max_accel", positive),
                ("max_speedup", positive),
                ("lookahead_time", dict(low=0.0)),
                ("lateral_gain", dict(low=0.0)),  # a negative gain steers away from the lane
                ("max_heading_correction", dict(positive, high=math.pi / 2, high_label="pi/2")),  # bounds an asin
                ("heading_gain", dict(low=0.0)),
                ("max_steer", dict(positive, **below_half_pi)),  # tan(delta) changes sign past pi/2
                ("tan_margin", dict(positive, **below_half_pi)),  # clip(gamma, -pi/2 + eps, pi/2 - eps)
                ("min_speed", positive),  # floor of the divisor nz(v)
                ("half_wheelbase", positive)):
            check_real("MetaActionConfig", name, getattr(self, name), **bounds)


DEFAULT_CONFIG = MetaActionConfig()


def _nonzero(v, floor: float):
    """``nz(v) = sign(v) max(|v|, floor)`` with ``sign(0) = +1``."""
    xp = array_module(v)
    magnitude = xp.abs(v)
    magnitude = xp.where(magnitude > floor, magnitude, xp.full_like(magnitude, floor))
    return xp.where(v >= 0, magnitude, -magnitude)


def target_acceleration(speed, actions, config: MetaActionConfig = DEFAULT_CONFIG):
    """Longitudinal part of ``g``.

    :param speed: ``(B,)`` [m/s]; ``actions``: ``(B,)`` meta-action indices.
    :return: ``(B,)`` acceleration [m/s^2].
    """
    xp = array_module(speed)
    grid = np.asarray(config.speed_grid, dtype=float)
    if xp is not np:
        grid = xp.as_tensor(grid, dtype=speed.dtype, device=speed.device)
    nearest = xp.abs(grid[None, :] - speed[:, None]).argmin(-1)
    shift = (actions == MetaAction.FASTER).astype(int) - (actions == MetaAction.SLOWER).astype(int) \
        if xp is np else (actions == MetaAction.FASTER).long() - (actions == MetaAction.SLOWER).long()
    index = clamp(nearest + shift, 0, len(config.speed_grid) - 1)
    return clamp(config.speed_gain * (grid[index] - speed), -config.max_accel, config.max_speedup)


def on_goal_branch(graph: LaneGraph, points, lanes, goal_branch):
    """``(B,)`` ``lanes`` with each replaced by ``goal_branch[lane]`` (``LaneGraph.goal_branches``)
    where that is a lane whose surface holds the point (centre-line within half its width).

    :param points: ``(B, 2)`` world [m]; ``lanes``: ``(B,)`` lane numbers; ``goal_branch``: ``(L,)`` int.
    """
    xp = array_module(points)
    current = lanes if xp is np else lanes.cpu().numpy()
    branch = np.asarray(goal_branch)[current]
    has = branch >= 0
    if not has.any():
        return lanes
    candidate = np.where(has, branch, current)
    half_width = 0.5 * np.asarray(graph.widths)[candidate]
    if xp is not np:
        candidate, has = xp.as_tensor(candidate, device=points.device), xp.as_tensor(has, device=points.device)
        half_width = xp.as_tensor(half_width, dtype=points.dtype, device=points.device)
    on = graph.project(points, lanes=candidate).distance <= half_width
    return xp.where(has & on, candidate, lanes)


def target_lane(graph: LaneGraph, states, actions, goal_branch=None):
    """Lane numbers ``(B,)`` targeted by ``actions`` ``(B,)`` from ``states`` ``(B, 4)``;
    with ``goal_branch`` (``LaneGraph.goal_branches``) the current lane is ``on_goal_branch``'s."""
    xp = array_module(states)
    current = graph.project(states[:, :2], states[:, 2]).lane
    if goal_branch is not None:
        current = on_goal_branch(graph, states[:, :2], current, goal_branch)
    left, right = graph.left_choice, graph.right_choice
    if xp is not np:
        left = xp.as_tensor(left, device=states.device)
        right = xp.as_tensor(right, device=states.device)
    target = xp.where(actions == MetaAction.LANE_LEFT, left[current], current)
    return xp.where(actions == MetaAction.LANE_RIGHT, right[current], target)


def steering_to_lane(graph: LaneGraph, states, lanes, config: MetaActionConfig = DEFAULT_CONFIG):
    """Lateral part of ``g``: the cascaded lane-tracking controller, steps 1-6 of the module doc.

    :param states: ``(B, 4)`` ``[px, py, psi, v]``; ``lanes``: ``(B,)`` target lane numbers.
    :return: ``(B,)`` steering angle [rad].
    """
    xp = array_module(states)
    psi, speed = states[:, 2], states[:, 3]
    on_target = graph.project(states[:, :2], lanes=lanes)
    heading_ahead = graph.lane_heading(lanes, on_target.s + speed * config.lookahead_time)
    nz_speed = _nonzero(speed, config.min_speed)
    lateral_speed = -config.lateral_gain * on_target.d
    correction = clamp(xp.arcsin(clamp(lateral_speed / nz_speed, -1.0, 1.0)),
                       -config.max_heading_correction, config.max_heading_correction)
    yaw_rate = config.heading_gain * wrap_to_pi(heading_ahead + correction - psi)
    slip = xp.arcsin(clamp(config.half_wheelbase * yaw_rate / nz_speed, -1.0, 1.0))
    slip = clamp(slip, -math.pi / 2 + config.tan_margin, math.pi / 2 - config.tan_margin)
    return clamp(xp.arctan(2 * xp.tan(slip)), -config.max_steer, config.max_steer)


def meta_action_control(graph: LaneGraph, states, actions, config: MetaActionConfig = DEFAULT_CONFIG,
                        goal_branch=None):
    """``g``, batched: low-level controls for meta-actions in arbitrary states (numpy or torch).

    :param graph: the lane graph of the episode.
    :param states: ``(B, 4)`` ego states ``[px, py, psi, v]`` [m, m, rad, m/s].
    :param actions: ``(B,)`` meta-action indices in ``0..4`` (``MetaAction``).
    :param goal_branch: ``None`` (the paper's closest lane), or ``LaneGraph.goal_branches`` of the
        goal's lane: on the surface of a fork's branch that leads to the goal, that branch is the
        current lane (a departure of the planner's, ``MPPIConfig.goal_branch_at_forks``).
    :return: ``(B, 2)`` ``[a, delta]`` within ``[-a_max, a_max] x [-delta_max, delta_max]``.
    """
    xp = array_module(states)
    if tuple(states.shape[-1:]) != (4,) or states.ndim != 2:
        raise ValueError(f"meta_action_control: states must have shape (B, 4), got {tuple(states.shape)}")
    if tuple(actions.shape) != tuple(states.shape[:1]):
        raise ValueError(f"meta_action_control: actions must have shape ({states.shape[0]},), "
                         f"got {tuple(actions.shape)}")
    integer = actions.dtype.kind in "iu" if xp is np else not (actions.is_floating_point() or actions.is_complex())
    if not integer or bool((actions < 0).any()) or bool((actions > 4).any()):
        raise ValueError("meta_action_control: meta-actions must be integers in 0..4 "
                         f"(LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER), got dtype {actions.dtype}")
    if not bool(xp.isfinite(states).all()):
        raise ValueError("meta_action_control: states must be finite")
    accel = target_acceleration(states[:, 3], actions, config)
    steer = steering_to_lane(graph, states, target_lane(graph, states, actions, goal_branch), config)
    return xp.stack([accel, steer], -1)


# Preference among meta-actions that give the same control: the no-op first, then speed, then lanes.
CANONICAL_ORDER = (MetaAction.IDLE, MetaAction.FASTER, MetaAction.SLOWER, MetaAction.LANE_LEFT,
                   MetaAction.LANE_RIGHT)


def canonical_meta_action(graph: LaneGraph, state, action: int, config: MetaActionConfig = DEFAULT_CONFIG) -> int:
    """The canonical member of ``action``'s group: the first meta-action of ``CANONICAL_ORDER`` that
    gives the same control as ``action`` in ``state`` (``(4,)``).

    ``g`` is Markov, so meta-actions with the same control now are the same decision (e.g.
    LANE_LEFT on the leftmost lane is IDLE, FASTER at the top speed is IDLE); a labeller that names
    one of each group keeps its labels unambiguous for a learner.
    """
    order = np.array([int(a) for a in CANONICAL_ORDER])
    controls = meta_action_control(graph, np.repeat(np.asarray(state, float)[None], len(order), 0), order, config)
    same = np.all(np.abs(controls - controls[list(order).index(int(action))]) <= 1e-9, axis=-1)
    return int(order[int(np.argmax(same))])
