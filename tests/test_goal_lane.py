"""The lateral way left to the goal's lane (``DrivingCostConfig.w_goal_lane``, an extension) and
the lane-graph query behind it (``LaneGraph.lane_changes_to``)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import holo_env  # noqa: F401  (registers the envs)
from agents.planning.compiled_cost import CompiledDrivingCost
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig, goal_lane_offset, goal_lane_tables
from agents.planning.mppi_policy import MPPIRefiner
from benchmarks.evaluate import parse_cost
from holo_env import PlanningState


def _straight(seed=0, lanes=4, **kwargs):
    """A Straight episode of a road with ``lanes`` lanes (the first seed from ``seed`` that has it)."""
    env = gym.make("holo/Straight-v0", **kwargs)
    for s in range(seed, seed + 200):
        env.reset(seed=s)
        if env.unwrapped.lane_graph.num_lanes == lanes:
            return env
    raise AssertionError(f"no {lanes}-lane Straight episode in 200 seeds")


def test_lane_changes_count_the_lanes_between_and_follow_successors():
    env = _straight()
    graph = env.unwrapped.lane_graph
    for goal_lane in range(graph.num_lanes):
        ids = [graph.lane_ids[i][2] for i in range(graph.num_lanes)]
        expected = np.abs(np.asarray(ids) - ids[goal_lane])
        np.testing.assert_array_equal(graph.lane_changes_to(goal_lane), expected)
    env = gym.make("holo/Merge-v0")
    env.reset(seed=0)
    graph, goal_lane = env.unwrapped.lane_graph, env.unwrapped.planning_state().goal_lane
    changes = graph.lane_changes_to(goal_lane)
    ramp = [i for i, (a, b, _) in enumerate(graph.lane_ids) if (a, b) == ("j", "k")]
    # the ramp reaches the main road through its successors and needs at least one change
    assert ramp and all(np.isfinite(changes[i]) and changes[i] >= 1 for i in ramp)
    with pytest.raises(ValueError, match="not one of the"):
        graph.lane_changes_to(graph.num_lanes)


def test_the_goal_lane_offset_falls_continuously_across_the_road_to_the_goal_lane():
    env = _straight()
    u = env.unwrapped
    graph, goal_lane = u.lane_graph, 0  # the leftmost lane: every other lane is 1-3 changes away
    x = float(u.ego_state()[0])
    heading = 0.0
    y = np.linspace(graph.position(np.array([goal_lane]), np.array([x]))[0, 1],
                    graph.position(np.array([graph.num_lanes - 1]), np.array([x]))[0, 1], 301)
    points = np.stack([np.full_like(y, x), y], 1)
    projection = graph.project(points, np.full(len(y), heading))
    every_lane = np.ones((graph.num_lanes, graph.num_lanes), dtype=bool)
    offset = goal_lane_offset(projection.lane, projection.d, goal_lane_tables(graph, goal_lane), goal_lane, every_lane)
    lateral = np.abs(y - y[0])
    np.testing.assert_allclose(offset, lateral, atol=1e-6)  # on a straight road: the lateral distance itself
    # the lanes of one road all leave the same node: candidates of each other, so the same from any of them
    np.testing.assert_array_equal(offset, goal_lane_offset(projection.lane, projection.d,
                                                           goal_lane_tables(graph, goal_lane), goal_lane,
                                                           graph.candidate_matrix))


def test_no_credit_for_the_main_road_seen_from_the_merge_ramp():
    env = gym.make("holo/Merge-v0")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    goal_lane = graph.lane_number[("c", "d", 0)]
    main_lanes = [i for i, (a, b, _) in enumerate(graph.lane_ids) if (a, b) == ("a", "b")]
    ramp, main = graph.lane_number[("k", "b", 0)], main_lanes[-1]  # the ramp merges beside the rightmost lane
    tables = goal_lane_tables(graph, goal_lane)
    assert tables[0][main] < tables[0][ramp]  # the main road is closer to the goal lane in lane changes...
    lanes, d = np.array([main]), np.array([2.0])
    # ...but a roll-out that starts on the ramp and ends closest to it gets the ramp's value
    assert goal_lane_offset(lanes, d, tables, ramp, graph.candidate_matrix)[0] == tables[0][ramp]


def test_mppi_starts_the_lane_change_early_only_with_the_goal_lane_term():
    moved = {}
    for weight in (0.0, 2.0):
        env = _straight(lanes=3, traffic_density=0.0)
        u = env.unwrapped
        start = u.ego_state()[1]
        planner = MPPIRefiner(env, "none", setup="paper", cost_config=DrivingCostConfig(w_goal_lane=weight), seed=0)
        for _ in range(20):  # 4 s: far from the goal (70-120 m ahead)
            env.step(planner())
        moved[weight] = abs(u.ego_state()[1] - start)
        env.close()
    assert moved[0.0] < 1.0 < moved[2.0]


def test_a_goal_lane_cost_without_the_goal_lane_fails_with_a_message():
    env = _straight()
    state = env.unwrapped.planning_state()
    config = DrivingCostConfig(w_goal_lane=1.0)
    for cost in (DrivingCost, CompiledDrivingCost):
        with pytest.raises(ValueError, match="goal_lane="):
            cost(state.lane_graph, state.goal, state.neighbours, state.sizes, config)
    with pytest.raises(ValueError, match=r"w_goal_lane must be a finite number in \[0, inf\)"):
        DrivingCostConfig(w_goal_lane=-1.0)
    with pytest.raises(ValueError, match="goal_lane: 99"):
        PlanningState(state.ego, state.neighbours, state.sizes, state.goal, state.lane_graph, goal_lane=99)
    # without a goal lane, a hand-made state takes the lane the goal lies on (the env's own)
    assert PlanningState(state.ego, state.neighbours, state.sizes, state.goal, state.lane_graph).goal_lane \
        == state.goal_lane
    assert parse_cost("linear:1:lanes:goal_lane=2").w_goal_lane == 2.0
    assert parse_cost("linear:1:goal_lane=0.5").neighbour_prediction == "constant_velocity"
    with pytest.raises(ValueError, match="goal_lane=W"):
        parse_cost("linear:1:lane=2")


def test_the_term_is_zero_on_the_goal_lane_centre_and_one_lane_per_width_elsewhere():
    env = _straight()
    u = env.unwrapped
    state = u.planning_state()
    cost = DrivingCost(state.lane_graph, state.goal, state.neighbours[:0], state.sizes[:0],
                       DrivingCostConfig(w_goal_lane=1.0, w_terminal=0.0, w_speed=0.0), goal_lane=state.goal_lane,
                       dtype=torch.float64)
    graph = state.lane_graph
    for lane in range(graph.num_lanes):
        xy = graph.position(np.array([lane]), np.array([float(state.ego[0])]))[0]
        states = torch.tensor([[[xy[0], xy[1], 0.0, 0.0]] * 2], dtype=torch.float64)
        changes = abs(graph.lane_ids[lane][2] - graph.lane_ids[state.goal_lane][2])
        assert float(cost(states, torch.zeros(1, 1, 2, dtype=torch.float64))) == pytest.approx(
            changes * graph.widths[lane], abs=1e-6)
