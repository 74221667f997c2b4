"""The compiled fast paths (numba cost and g, ONNX Runtime networks) decide what the reference paths decide.

Tolerances: costs agree to 1e-4 relative (float64 here, float32 in torch); g to 1e-9 (both
float64); a whole planning step's control to 1e-3 (the same samples; the weights are
exp(-cost / 0.01), so a cost difference of 1e-5 moves the plan by ~1e-3 of a sample's spread).
"""

from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

import holo_env
from agents.holo_mppi import HoloMPPI
from agents.networks.policy import policy_kwargs
from agents.networks.world_model import ImageResidualNet
from agents.planning.compiled_cost import CompiledDrivingCost
from agents.planning.compiled_lanes import project_point, segment_table
from agents.planning.compiled_meta_action import meta_action_control_one, meta_action_plans_compiled
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig
from agents.planning.mppi import MPPI, MPPIConfig
from agents.planning.mppi_policy import MPPIRefiner, meta_action_plans, planning_reach
from holo_env.geometry import bicycle_step
from holo_env.meta_actions import DEFAULT_CONFIG as DEFAULT_META, MetaActionConfig, meta_action_control
from holo_env.prediction import lane_paths


def _near_lane_states(graph, rng, n):
    """``(n, 4)`` states scattered around the lanes: up to a lane off, headings and speeds varied."""
    lanes = rng.integers(graph.num_lanes, size=n)
    s = rng.uniform(0, graph.lengths[lanes])
    xy = graph.position(lanes, s) + rng.normal(0, 2.5, (n, 2))
    heading = graph.lane_heading(lanes, s) + rng.normal(0, 0.6, n)
    return np.column_stack([xy, heading, rng.uniform(-1, 12, n)])


def _recorded_states(scenario, steps=25, seed=0, prediction_times=None):
    """Planning states of an MPPI-driven episode (the reference planner), every 5th step (with the
    neighbours' paths along the lane graph at ``prediction_times``, if given)."""
    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    env.reset(seed=seed)
    planner = MPPIRefiner(env, "none", compiled=False)
    states = []
    for step in range(steps):
        if step % 5 == 0:
            state = env.unwrapped.planning_state()
            if prediction_times is not None:
                state = replace(state, neighbour_paths=lane_paths(state.lane_graph, state.neighbours,
                                                                  prediction_times, braking=5.0))
            states.append(state)
        _, _, terminated, truncated, _ = env.step(planner())
        if terminated or truncated:
            break
    env.close()
    return states


@pytest.mark.parametrize("scenario", holo_env.SCENARIOS)
def test_project_point_matches_the_lane_graph(scenario):
    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    points = _near_lane_states(graph, np.random.default_rng(1), 500)
    projection, on_road = graph.project_with_on_road(points[:, :2], points[:, 2])
    table = segment_table(graph)
    for i, (x, y, psi, _) in enumerate(points):
        row, _, d, heading, inside = project_point(x, y, psi, table, -1)
        assert int(table[row, 16]) == projection.lane[i]
        assert d == pytest.approx(projection.d[i], abs=1e-9) and heading == pytest.approx(projection.heading[i], abs=1e-9)
        assert inside == on_road[i]
        hinted = project_point(x, y, psi, table, (i * 7) % len(table))  # any hint: the same answer
        assert hinted[0] == row and hinted[2] == d and hinted[4] == inside
    assert 0.3 < on_road.mean() < 0.95  # both outcomes tested
    env.close()


@pytest.mark.parametrize("scenario", holo_env.SCENARIOS)
def test_compiled_meta_action_model_equals_g(scenario):
    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    rng = np.random.default_rng(2)
    states = _near_lane_states(graph, rng, 300)
    actions = rng.integers(5, size=len(states))
    goal_lane = int(graph.closest_lane(env.unwrapped.planning_state().goal[None])[0])
    for config, branch in ((DEFAULT_META, None), (MetaActionConfig(speed_gain=0.5, max_speedup=1.5), None),
                           (DEFAULT_META, graph.goal_branches(goal_lane))):
        expected = meta_action_control(graph, states, actions, config, branch)
        got = np.stack([meta_action_control_one(graph, x, a, config, branch) for x, a in zip(states, actions)])
        np.testing.assert_allclose(got, expected, atol=1e-9)
    assert np.abs(expected[:, 1]).max() > 0.1  # the lateral controller is exercised, not just idle
    with pytest.raises(ValueError, match="must be in 0..4"):
        meta_action_control_one(graph, states[0], 5)
    env.close()


@pytest.mark.parametrize("scenario", holo_env.SCENARIOS)
def test_compiled_held_plans_equal_the_reference(scenario):
    """The held plans of the meta-action samples (g and the bicycle model in one compiled call)
    follow the batched numpy reference; the compiled bicycle step's sum formula differs in the
    last bits only."""
    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    goal_lane = int(graph.closest_lane(env.unwrapped.planning_state().goal[None])[0])
    for state in _near_lane_states(graph, np.random.default_rng(3), 20):
        for branch in (None, graph.goal_branches(goal_lane)):
            expected = meta_action_plans(graph, state, [0, 2, 4, 1], 8, 0.2, goal_branch=branch)
            got = meta_action_plans_compiled(graph, state, [0, 2, 4, 1], 8, 0.2, goal_branch=branch)
            np.testing.assert_allclose(got, expected, atol=1e-7)
    with pytest.raises(ValueError, match="must be in 0..4"):
        meta_action_plans_compiled(graph, state, [1, 7], 8, 0.2)
    env.close()


@pytest.mark.parametrize("terminal, prediction, w_goal_lane, goal_distance", [
    ("linear", "constant_velocity", 0.0, "euclidean"),
    ("saturated", "constant_velocity", 0.0, "euclidean"),
    ("linear", "lanes", 0.0, "euclidean"), ("linear", "lanes", 2.0, "euclidean"),
    ("saturated", "lanes", 1.0, "road")])
@pytest.mark.parametrize("scenario", holo_env.SCENARIOS)
def test_compiled_cost_equals_the_driving_cost_on_recorded_states(scenario, terminal, prediction, w_goal_lane,
                                                                   goal_distance):
    config = DrivingCostConfig(terminal=terminal, neighbour_prediction=prediction, w_goal_lane=w_goal_lane,
                               goal_distance=goal_distance)
    mppi = MPPIConfig()
    solver = MPPI(lambda x, u: bicycle_step(x, u, config.dt), None, mppi, seed=0)
    events = 0
    times = config.dt * np.arange(1, mppi.horizon + 1) if prediction == "lanes" else None
    for state in _recorded_states(scenario, prediction_times=times):
        graph = state.lane_graph.local(state.ego[:2], planning_reach(state.ego[3], mppi, config.dt))
        reference = DrivingCost(graph, state.goal, state.neighbours, state.sizes, config,
                                neighbour_paths=state.neighbour_paths, goal_lane=state.goal_lane)
        compiled = CompiledDrivingCost(graph, state.goal, state.neighbours, state.sizes, config,
                                       neighbour_paths=state.neighbour_paths, goal_lane=state.goal_lane)
        samples = solver.sample(torch.zeros(mppi.horizon, 2))
        x0 = torch.as_tensor(state.ego, dtype=torch.float32)
        rollouts = solver.rollout(x0, samples)
        states, costs = compiled.rollout_cost(x0, samples)
        expected = reference(rollouts, samples)
        torch.testing.assert_close(states, rollouts, atol=1e-4, rtol=0)
        torch.testing.assert_close(costs, expected, rtol=1e-4, atol=1e-4)
        assert int(costs.argmin()) == int(expected.argmin())
        terms = reference.terms(rollouts, samples)
        events += int((terms["offroad"] | terms["collision"] | terms["arrived"]).any(1).sum())
    assert events > 0  # early termination exercised


def _holo_planners(env, seed=0):
    from stable_baselines3 import DQN

    torch.manual_seed(seed)
    high = gym.make("holo/Straight-v0", action_type="high")
    prior = DQN("MultiInputPolicy", high, buffer_size=10, policy_kwargs=policy_kwargs(), device="cpu", seed=seed)
    world = ImageResidualNet().eval()
    torch.nn.init.normal_(world.up1.weight, std=0.02)  # a non-zero residual
    fast = HoloMPPI(prior, env, world_model=world)
    reference = HoloMPPI(prior, env, world_model=world, inference_backend="torchscript", compiled=False)
    return fast, reference


def test_fast_holo_mppi_plans_what_the_reference_plans():
    env = gym.make("holo/Merge-v0")
    obs, _ = env.reset(seed=4)
    fast, reference = _holo_planners(env)
    for step in range(20):
        controls = []
        for planner in (fast, reference):
            planner.refiner.start_step()
            planner.refiner.solver.generator.manual_seed(step)  # the same samples for both
            moment = planner.refiner.observe()
            controls.append(planner.refiner.plan(planner.rollout_prior(obs, True, moment), moment))
        np.testing.assert_allclose(controls[0], controls[1], atol=1e-3)
        obs, _, terminated, truncated, _ = env.step(controls[1])
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize("scenario", holo_env.SCENARIOS)
def test_seeded_mppi_episodes_end_the_same_way_on_both_paths(scenario):
    outcomes = []
    for compiled in (True, False):
        env = gym.make(f"holo/{scenario.capitalize()}-v0")
        env.reset(seed=7)
        planner = MPPIRefiner(env, "none", compiled=compiled)
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(planner())
        outcomes.append(((info["arrived"], info["crashed"], info["offroad"]), env.unwrapped.steps))
        env.close()
    # float rounding grows along a closed loop (after ~100 steps the paths are ~0.3 m apart), so
    # the episodes are compared by how they end, not state by state
    assert outcomes[0][0] == outcomes[1][0]
    assert abs(outcomes[0][1] - outcomes[1][1]) <= 3


def test_compiled_cost_keeps_float64_controls_in_float64():
    state = _recorded_states("straight", steps=1)[0]
    graph = state.lane_graph.local(state.ego[:2], 60.0)
    cost = CompiledDrivingCost(graph, state.goal, state.neighbours, state.sizes)
    controls = torch.zeros(3, 8, 2, dtype=torch.float64)
    controls[1, :, 0] = 1.0 / 3.0  # not a float32 number
    states, costs = cost.rollout_cost(torch.as_tensor(state.ego), controls)
    assert states.dtype == costs.dtype == torch.float64
    expected = state.ego[3] + 0.2 * 8 / 3.0
    assert float(states[1, -1, 3]) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("scenario", holo_env.SCENARIOS)
def test_compiled_world_model_step_equals_the_reference(scenario):
    from agents.networks.world_model import HybridWorldModel

    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    obs, _ = env.reset(seed=5)
    for _ in range(10):  # into the traffic
        obs, *_ = env.step(np.array([1.0, 0.0], dtype=np.float32))
    state = env.unwrapped.planning_state()
    torch.manual_seed(0)
    net = ImageResidualNet().eval()
    torch.nn.init.normal_(net.up1.weight, std=0.05)  # residuals that push pixels past 0 and 1
    rng = np.random.default_rng(3)
    for residual_net in (net, None):
        models = [HybridWorldModel(residual_net, env.unwrapped.config, backend="torchscript", compiled=c)
                  for c in (True, False)]
        for model in models:
            model.reset(obs, state.ego, state.neighbours, state.goal)
        for _ in range(8):
            action = rng.uniform([-5, -0.5], [5, 0.5])
            for model in models:
                model.advance(action)
            fast, reference = models
            np.testing.assert_allclose(fast.ego, reference.ego, atol=1e-12)
            np.testing.assert_allclose(fast.neighbours, reference.neighbours, atol=1e-12)
            torch.testing.assert_close(fast.kinematics, reference.kinematics, atol=1e-6, rtol=0)
            torch.testing.assert_close(fast.goal_observation, reference.goal_observation, atol=1e-6, rtol=0)
            torch.testing.assert_close(fast.image, reference.image, atol=1e-6, rtol=0)
        assert int((reference.kinematics[0, :, 0] > 0).sum()) > 1  # other vehicles in the rows
    env.close()
