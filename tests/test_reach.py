"""The planner leaves out the neighbours no plan can reach, and nothing it plans changes.

``driving_cost.ego_reach`` bounds how far the ego gets over the horizon, ``touchable_neighbours``
drops the neighbours that stay out of that reach, and ``lane_paths(near=)`` predicts those far
ones at constant velocity instead of along the lane graph (``MPPIRefiner.neighbour_paths`` and ``cost``).
"""

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import holo_env
from agents.planning.driving_cost import ego_reach, touchable_neighbours
from agents.planning.mppi_policy import MPPIRefiner
from agents.planning.setup import resolve_setup
from holo_env.geometry import bicycle_step, constant_velocity
from holo_env.limits import LIMITS
from holo_env.prediction import lane_paths


def test_the_ego_reach_bounds_every_bicycle_roll_out():
    rng = np.random.default_rng(0)
    horizon, dt = 8, LIMITS.control_period
    for speed in (0.0, 4.5, 9.0, 12.0):
        state = np.tile([3.0, -2.0, 0.4, speed], (2000, 1))
        controls = rng.uniform(LIMITS.control_low, LIMITS.control_high, (2000, horizon, 2))
        controls[:100, :, 0] = LIMITS.max_accel  # the extreme: full throttle all along
        reach = ego_reach(speed, horizon, dt, LIMITS.max_accel)
        x = state
        for t in range(horizon):
            x = bicycle_step(x, controls[:, t], dt)
            assert np.linalg.norm(x[:, :2] - state[:, :2], axis=1).max() <= reach[t + 1] + 1e-9
        assert np.isclose(np.linalg.norm(x[:100, :2] - state[:100, :2], axis=1).max(), reach[-1], rtol=0.02)


def test_touchable_neighbours_keeps_the_near_and_drops_the_far():
    ego = np.array([0.0, 0.0, 0.0, 9.0])
    reach = ego_reach(9.0, 8, 0.2, 5.0)  # 20 m after 8 steps
    near, far = np.array([25.0, 0.0, np.pi]), np.array([60.0, 0.0, 0.0])
    poses = np.stack([np.stack([near, far])] * 8)[:, :, None]  # (H, N, G, 3), standing still
    keep = touchable_neighbours(ego, poses, np.array([[5.0, 2.0], [5.0, 2.0]]), reach)
    np.testing.assert_array_equal(keep, [True, False])


def _episode_states(env_id, seed, steps, **env_kwargs):
    env = gym.make(env_id, **env_kwargs)
    env.reset(seed=seed)
    for _ in range(steps):
        yield env
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            break


@pytest.mark.parametrize("profile", ["default", "paper"])
def test_the_far_vehicles_lane_paths_stay_out_of_reach(profile):
    """``lane_paths(near=)``'s slack holds: a vehicle predicted at constant velocity because it is far
    would, along the lane graph, also stay out of the circle (so the lanes could not have made it touchable)."""
    times = 0.2 * np.arange(1, 9)
    checked = 0
    for scenario in holo_env.SCENARIOS:
        for env in _episode_states(f"holo/{scenario.capitalize()}-v0", 3, 40, traffic_profile=profile):
            state = env.unwrapped.planning_state()
            centre, radius = state.ego[:2], 25.0
            lanes = lane_paths(state.lane_graph, state.neighbours, times, braking=5.0)
            near = lane_paths(state.lane_graph, state.neighbours, times, braking=5.0, near=(centre, radius))
            constant = constant_velocity(state.neighbours, times[:, None, None])[..., None, :3]  # (T, M, 1, 3)
            for i, size in enumerate(0.5 * np.hypot(*state.sizes.T)):
                if not np.array_equal(near[:, i], np.broadcast_to(constant[:, i], near[:, i].shape)):
                    continue  # not left out: predicted along the lanes
                checked += 1
                assert np.linalg.norm(lanes[:, i, :, :2] - centre, axis=-1).min() > radius + size
                assert np.linalg.norm(near[:, i, :, :2] - centre, axis=-1).min() > radius + size
    assert checked > 20  # far vehicles were met


class _EveryNeighbour(MPPIRefiner):
    """The planner without the pruning: every neighbour in the cost, all along the lane graph."""

    def observe(self):
        state = self.env.unwrapped.planning_state()
        if self.cost_config.neighbour_prediction == "constant_velocity":
            return state
        times = self.cost_config.dt * np.arange(1, self.mppi_config.horizon + 1)
        return replace(state, neighbour_paths=lane_paths(state.lane_graph, state.neighbours, times,
                                                         self.cost_config.neighbour_braking))

    def touchable(self, state):
        return state.neighbours, state.sizes, state.neighbour_paths


@pytest.mark.parametrize("setup", ["ours", "paper"])
@pytest.mark.parametrize("scenario, profile", [("intersection", "paper"), ("roundabout", "default"),
                                               ("merge", "paper")])
def test_pruned_plans_equal_the_plans_on_every_neighbour(scenario, profile, setup):
    setup = resolve_setup(setup, ["mppi.samples=200"])
    pruned = 0
    for env in _episode_states(f"holo/{scenario.capitalize()}-v0", 11, 12, traffic_profile=profile):
        fast = MPPIRefiner(env, "none", setup=setup, seed=4)
        full = _EveryNeighbour(env, "none", setup=setup, seed=4)
        state, every = fast.observe(), full.observe()
        pruned += len(state.neighbours) - len(fast.touchable(state)[0])
        np.testing.assert_array_equal(fast.plan(fast.prior(None, state), state),
                                      full.plan(full.prior(None, every), every))
    assert pruned > 0  # the pruning was exercised
