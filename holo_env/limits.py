"""``VehicleLimits``: the ego's control bounds, the control period and the arrival radius, once.

The paper's values; every config that needs one of them takes its default from ``LIMITS``
(``EnvConfig``, ``MetaActionConfig``, ``agents.planning.mppi.MPPIConfig``,
``agents.planning.driving_cost.DrivingCostConfig``, ``holo_env.reward.control_term``, the default step of
``holo_env.geometry.bicycle_step``), so the defaults agree by construction. A planner built on an
env configured otherwise follows the env's values (``agents.planning.mppi_policy.MPPIRefiner``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleLimits:
    """The paper's bounds and timing of the controlled vehicle."""

    max_accel: float = 5.0  # [m/s^2] a_max: |a| <= a_max
    max_steer: float = math.pi / 3  # [rad] delta_max: |delta| <= delta_max
    control_period: float = 0.2  # [s] dt of the paper's model f and of the 5 Hz policy
    arrival_radius: float = 1.5  # [m] the goal counts as reached within this distance

    @property
    def control_low(self) -> tuple[float, float]:
        """``(-a_max, -delta_max)``: the lower corner of the control box."""
        return -self.max_accel, -self.max_steer

    @property
    def control_high(self) -> tuple[float, float]:
        """``(a_max, delta_max)``: the upper corner of the control box."""
        return self.max_accel, self.max_steer


LIMITS = VehicleLimits()
