"""What went wrong in a failed episode: the collision's kind and the time-out's (shared by the
calibration of the paper traffic, ``studies.paper_traffic``, and the held-out types, ``benchmarks.unseen``).

``collision_kind(env)`` reads the crashed road; ``timeout_kind(speeds, distances, dt)`` reads the
ego's speed and distance to the goal after every control step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

STUCK_SPEED = 0.5  # [m/s] a time-out whose last STUCK_TIME the ego spent below this is "stuck"
STUCK_TIME = 3.0  # [s]
MISSED_MARGIN = 5.0  # [m] a time-out that ends this much farther from the goal than its closest is "missed goal"
SAME_DIRECTION = math.radians(30)  # [rad] within this heading difference a collision is a rear-end


def collision_kind(u) -> str:
    """What the ego (of the unwrapped env ``u``) hit, from its frame: a vehicle ahead / behind (same
    heading), a crossing one, an obstacle; "(ego stopped)" when the ego stood."""
    ego = u.ego
    others = [v for v in u.road.vehicles if v is not ego and v.crashed] + [o for o in u.road.objects if o.crashed]
    if not others:
        return "unknown"
    other = min(others, key=lambda v: np.linalg.norm(v.position - ego.position))
    if not hasattr(other, "target_speed"):
        return "obstacle"
    rel = other.position - ego.position
    ahead = rel[0] * math.cos(ego.heading) + rel[1] * math.sin(ego.heading)
    dpsi = abs((other.heading - ego.heading + math.pi) % (2 * math.pi) - math.pi)
    stopped = " (ego stopped)" if ego.speed < STUCK_SPEED else ""
    if dpsi < SAME_DIRECTION:
        return ("ego into vehicle ahead" if ahead > 0 else "hit from behind") + stopped
    return "crossing / side" + stopped


def timeout_kind(speeds: Sequence[float], distances: Sequence[float], dt: float) -> str:
    """``"stuck"`` (the last ``STUCK_TIME`` below ``STUCK_SPEED``), ``"missed goal"`` (ended more than
    ``MISSED_MARGIN`` farther than its closest approach) or ``"slow"`` (still on its way).

    :param speeds: [m/s] the ego's speed after each control step; ``distances`` [m] to the goal, the same steps.
    :param dt: [s] the control period."""
    tail = max(1, int(round(STUCK_TIME / dt)))
    if max(speeds[-tail:]) < STUCK_SPEED:
        return "stuck"
    if distances[-1] > min(distances) + MISSED_MARGIN:
        return "missed goal"
    return "slow"
