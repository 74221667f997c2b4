"""The paper's reward, term by term (pure functions of the post-step state)."""

from __future__ import annotations

import numpy as np

from holo_env.config import EnvConfig
from holo_env.limits import LIMITS

REWARD_TERMS = ("arrival", "accident", "speed", "lane", "control")


def speed_term(speed, reference: float = 4.5):
    """``r_speed = clip((v - 4.5) / 4.5, -1, 1)``."""
    return np.clip((speed - reference) / reference, -1.0, 1.0)


def lane_term(lateral_offset, scale: float = 5.0):
    """``r_lane = min(d_lane^2 / 5, 1)``, ``d_lane`` [m] to the closest lane centre-line."""
    return np.minimum(np.square(lateral_offset) / scale, 1.0)


def control_term(control, max_accel: float = LIMITS.max_accel, max_steer: float = LIMITS.max_steer):
    """``r_control = (a / 5)^2 + (delta / (pi/3))^2``; ``control``: ``(..., 2)`` ``[a, delta]``."""
    control = np.asarray(control)
    return (control[..., 0] / max_accel) ** 2 + (control[..., 1] / max_steer) ** 2


def reward_terms(speed: float, lateral_offset: float, control, arrived: bool, accident: bool,
                 config: EnvConfig) -> dict[str, float]:
    """Weighted contribution of each term; their sum is the step reward.

    ``10*1{arrived} - 5*1{accident} + 0.02*r_speed - 0.01*(r_lane + r_control)``.
    """
    w = config.reward
    return {
        "arrival": w.arrival if arrived else 0.0,
        "accident": w.accident if accident else 0.0,
        "speed": w.speed * float(speed_term(speed, w.speed_reference)),
        "lane": w.lane * float(lane_term(lateral_offset, w.lane_scale)),
        "control": w.control * float(control_term(control, config.max_accel, config.max_steer)),
    }
