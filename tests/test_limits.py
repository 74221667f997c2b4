"""Every config takes its bounds and timing from ``holo_env.limits.LIMITS``: the defaults agree."""

import gymnasium as gym
import numpy as np

from agents.planning.driving_cost import DrivingCostConfig
from agents.planning.mppi import MPPIConfig
from holo_env import EnvConfig, MetaActionConfig
from holo_env.limits import LIMITS


def test_the_default_bounds_and_timing_agree_everywhere():
    env, meta, mppi, cost = EnvConfig(), MetaActionConfig(), MPPIConfig(), DrivingCostConfig()
    assert (env.max_accel, env.max_steer) == (meta.max_accel, meta.max_steer) == LIMITS.control_high
    assert mppi.control_low == LIMITS.control_low and mppi.control_high == LIMITS.control_high
    assert env.dt == cost.dt == LIMITS.control_period
    assert env.arrival_radius == cost.arrival_radius == LIMITS.arrival_radius
    space = gym.make("holo/Straight-v0").action_space
    np.testing.assert_allclose(space.high, LIMITS.control_high, rtol=1e-6)
