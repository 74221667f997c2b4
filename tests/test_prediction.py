"""The neighbours' prediction along their routes (``holo_env.prediction``) and the cost that uses it."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import holo_env  # noqa: F401  (registers the envs)
from agents.planning.compiled_cost import CompiledDrivingCost
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig
from agents.planning.mppi import MPPIConfig
from agents.planning.mppi_policy import MPPIRefiner, planning_reach
from benchmarks.evaluate import parse_cost
from holo_env import PlanningState
from holo_env.geometry import bicycle_step
from holo_env.prediction import predict_paths, route_paths

HORIZON, DT = 8, 0.2


def _roundabout_traffic(steps=45, seed=0):
    """Per step: ``{vehicle: position}`` and ``{vehicle: (constant-velocity, route) positions H steps ahead}``."""
    env = gym.make("holo/Roundabout-v0")
    env.reset(seed=seed)
    u = env.unwrapped
    times = DT * np.arange(1, HORIZON + 1)
    history = []
    for _ in range(steps):
        others = [v for v in u._others() if hasattr(v, "target_lane_index")]
        constant = predict_paths(others, times, model="constant_velocity")[-1, :, 0, :2]
        route = predict_paths(others, times, model="route")[-1, :, 0, :2]
        history.append(({v: v.position.copy() for v in others},
                        {v: (constant[i], route[i]) for i, v in enumerate(others)}))
        _, _, terminated, truncated, _ = env.step(u.meta_action_control(4))  # SLOWER: the ego stays out of the way
        if terminated or truncated:
            break
    env.close()
    return history


def test_route_prediction_follows_the_roundabout_where_constant_velocity_leaves_it():
    errors = {"constant": [], "route": []}
    history = _roundabout_traffic()
    for step, (_, predicted) in enumerate(history[:-HORIZON]):
        actual = history[step + HORIZON][0]
        for vehicle, (constant, route) in predicted.items():
            if vehicle in actual:
                errors["constant"].append(np.linalg.norm(constant - actual[vehicle]))
                errors["route"].append(np.linalg.norm(route - actual[vehicle]))
    assert len(errors["route"]) > 50
    # measured: ~2.3 m against ~0.3 m (benchmarks/neighbour_prediction.py)
    assert np.median(errors["route"]) < 0.5 * np.median(errors["constant"])


def test_the_braking_hypothesis_stops_after_the_braking_distance():
    env = gym.make("holo/Straight-v0")
    env.reset(seed=0)
    vehicle = next(v for v in env.unwrapped._others() if hasattr(v, "target_lane_index") and v.speed > 3)
    times = np.linspace(0.05, 6.0, 120)
    constant, braking = route_paths(vehicle, times, decelerations=(0.0, 5.0)).transpose(1, 0, 2)
    start = vehicle.position
    travelled = np.linalg.norm(braking[:, :2] - start, axis=1)
    assert np.all(np.diff(travelled) >= -1e-9)  # never backwards
    assert travelled[-1] == pytest.approx(vehicle.speed**2 / (2 * 5.0), rel=0.02)  # a straight lane: v^2 / 2b
    assert np.all(travelled <= np.linalg.norm(constant[:, :2] - start, axis=1) + 1e-9)
    paths = predict_paths(env.unwrapped._others(), times[:3], braking=5.0)
    assert paths.shape == (3, len(env.unwrapped._others()), 2, 3)
    with pytest.raises(ValueError, match="braking"):
        predict_paths(env.unwrapped._others(), times, braking=-1.0)
    env.close()


def _state_behind_a_leader(gap):
    """The Straight ego at 9 m/s, a leader ``gap`` m ahead at 9 m/s on its lane: paths ``(H, 1, 2, 3)``
    keeping its speed and braking at 5 m/s^2."""
    env = gym.make("holo/Straight-v0")
    env.reset(seed=0)
    state = env.unwrapped.planning_state()
    ego = np.array([state.ego[0], state.ego[1], state.ego[2], 9.0])
    heading = np.array([np.cos(ego[2]), np.sin(ego[2])])
    times = DT * np.arange(1, HORIZON + 1)
    moving = np.minimum(times, 9.0 / 5.0)
    paths = np.zeros((HORIZON, 1, 2, 3))
    for g, along in enumerate((9.0 * times, 9.0 * moving - 2.5 * moving**2)):
        paths[:, 0, g, :2] = ego[:2] + (gap + along)[:, None] * heading
        paths[:, 0, g, 2] = ego[2]
    leader = np.r_[ego[:2] + gap * heading, ego[2], 9.0][None]
    env.close()
    return PlanningState(ego, leader, np.array([[5.0, 2.0]]), state.goal, state.lane_graph, neighbour_paths=paths)


@pytest.mark.parametrize("cost_class", [DrivingCost, CompiledDrivingCost])
def test_a_plan_holding_its_speed_behind_a_leader_collides_only_if_the_leader_brakes(cost_class):
    state = _state_behind_a_leader(gap=10.0)
    controls = torch.zeros(1, HORIZON, 2)  # hold 9 m/s
    x0 = torch.as_tensor(state.ego, dtype=torch.float32)
    rollout = torch.stack([x0] + [x0] * HORIZON)[None]
    for t in range(HORIZON):
        rollout[0, t + 1] = bicycle_step(rollout[0, t:t + 1], controls[0, t:t + 1], DT)[0]
    graph = state.lane_graph.local(state.ego[:2], planning_reach(9.0, MPPIConfig(), DT))
    costs = {}
    configs = {"paper": DrivingCostConfig(), "route": DrivingCostConfig(neighbour_prediction="route")}
    for name, config in configs.items():
        cost = cost_class(graph, state.goal, state.neighbours, state.sizes, config,
                          neighbour_paths=state.neighbour_paths)
        costs[name] = float(cost.rollout_cost(x0, controls)[1][0] if cost_class is CompiledDrivingCost
                            else cost(rollout, controls)[0])
    # constant velocity: the gap stays 10 m; braking at 5 m/s^2 the leader is hit within 1.6 s
    assert costs["route"] > costs["paper"] + 90.0


def test_route_costs_need_paths_and_reject_malformed_ones():
    state = _state_behind_a_leader(gap=10.0)
    config = DrivingCostConfig(neighbour_prediction="route")
    with pytest.raises(ValueError, match="prediction_times"):
        DrivingCost(state.lane_graph, state.goal, state.neighbours, state.sizes, config)
    with pytest.raises(ValueError, match="neighbour paths"):
        CompiledDrivingCost(state.lane_graph, state.goal, state.neighbours, state.sizes, config,
                            neighbour_paths=state.neighbour_paths[:, :, 0])
    with pytest.raises(ValueError, match="neighbour_paths"):
        PlanningState(state.ego, state.neighbours, state.sizes, state.goal, state.lane_graph,
                      neighbour_paths=np.zeros((HORIZON, 2, 1, 3)))
    with pytest.raises(ValueError, match="neighbour_prediction"):
        DrivingCostConfig(neighbour_prediction="learned")
    assert parse_cost("linear:1:route").neighbour_prediction == "route"
    assert parse_cost("linear:1").neighbour_prediction == "constant_velocity"
    with pytest.raises(ValueError, match="prediction"):
        parse_cost("linear:1:learned")


def test_the_refiner_observes_paths_over_its_horizon():
    env = gym.make("holo/Intersection-v0")
    env.reset(seed=0)
    refiner = MPPIRefiner(env, "none", mppi_config=MPPIConfig(horizon=5),
                          cost_config=DrivingCostConfig(neighbour_prediction="route"))
    state = refiner.observe()
    assert state.neighbour_paths.shape == (5, len(state.neighbours), 2, 3)
    # step 1 of the kept-speed hypothesis is where constant velocity puts a vehicle on a straight lane, ~v dt away
    moved = np.linalg.norm(state.neighbour_paths[0, :, 0, :2] - state.neighbours[:, :2], axis=1)
    np.testing.assert_allclose(moved, state.neighbours[:, 3] * DT, atol=0.3)
    action = refiner()
    assert np.all(np.isfinite(action))
    assert MPPIRefiner(env, "none", setup="paper").observe().neighbour_paths is None  # the paper's cost asks for none
    env.close()
