"""The terminal distance along the road (``DrivingCostConfig.goal_distance="road"``, an extension)
and the lane-graph table behind it (``LaneGraph.road_distance_table``)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import holo_env  # noqa: F401  (registers the envs)
from agents.planning.compiled_cost import CompiledDrivingCost
from agents.planning.driving_cost import UNREACHABLE_DISTANCE, DrivingCost, DrivingCostConfig, road_distance
from agents.planning.mppi import MPPI, MPPIConfig
from benchmarks.evaluate import parse_cost
from holo_env.geometry import bicycle_step


def _episode(scenario, manoeuvre, **layout):
    """The planning state of the first seed whose episode asks ``manoeuvre`` (and ``layout``)."""
    env = gym.make(f"holo/{scenario}-v0")
    for seed in range(300):
        env.reset(seed=seed)
        s = env.unwrapped._scenario
        if s.manoeuvre == manoeuvre and all(s.layout.get(k) == v for k, v in layout.items()):
            return env, env.unwrapped.planning_state()
    raise AssertionError(f"no {scenario} episode with {manoeuvre} {layout} in 300 seeds")


def _way(table, goal_lane, goal_s, lane, s):
    return float(road_distance(np.array([lane]), np.array([s]), table, goal_lane, goal_s)[0])


def test_the_way_along_a_one_lane_roundabout_is_the_length_of_the_lanes_driven():
    env, state = _episode("Roundabout", "exit_3", ring_lanes=1)
    graph, goal_lane = state.lane_graph, state.goal_lane
    goal_s = graph.arc_length_on(goal_lane, state.goal)
    table = graph.road_distance_table(goal_lane, goal_s)
    start = graph.project(state.ego[None, :2], state.ego[None, 2])
    lane, s = int(start.lane[0]), float(start.s[0])
    way = _way(table, goal_lane, goal_s, lane, s)
    driven = 0.0
    for _ in range(graph.num_lanes):  # follow the successor the table says is nearer, to the goal lane
        if lane == goal_lane:
            break
        driven += graph.lengths[lane] - s
        at_end = _way(table, goal_lane, goal_s, lane, graph.lengths[lane])
        lane = min(graph.successors[lane], key=lambda j: _way(table, goal_lane, goal_s, j, 0.0))
        s = 0.0
        assert _way(table, goal_lane, goal_s, lane, 0.0) == pytest.approx(at_end)  # continuous at nodes
    assert lane == goal_lane
    assert way == pytest.approx(driven + goal_s)
    # three quarters of the ring: much longer than the straight line across the island
    assert way > 1.5 * np.linalg.norm(state.ego[:2] - state.goal)
    env.close()


def test_on_a_straight_road_the_cost_is_the_papers():
    """Along a straight road the way is never longer than the straight line: the max keeps it."""
    env, state = _episode("Straight", "lane_change_left")
    mppi = MPPIConfig()
    solver = MPPI(lambda x, u: bicycle_step(x, u, DrivingCostConfig().dt), None, mppi, seed=0)
    samples = solver.sample(torch.zeros(mppi.horizon, 2))
    x0 = torch.as_tensor(state.ego, dtype=torch.float32)
    rollouts = solver.rollout(x0, samples)
    for cost in (DrivingCost, CompiledDrivingCost):
        costs = [cost(state.lane_graph, state.goal, state.neighbours, state.sizes,
                      DrivingCostConfig(w_goal_lane=1.0, goal_distance=distance), goal_lane=state.goal_lane)
                 for distance in ("euclidean", "road")]
        if cost is DrivingCost:
            torch.testing.assert_close(costs[1](rollouts, samples), costs[0](rollouts, samples))
        else:
            torch.testing.assert_close(costs[1].rollout_cost(x0, samples)[1], costs[0].rollout_cost(x0, samples)[1])
    env.close()


def test_the_oncoming_lane_beside_a_roundabout_entry_leads_nowhere():
    """The ego on the exit lane beside its entry, heading in: the paper's distance says it is as
    near to the goal as on the entry; along the road the exit lane does not reach the goal."""
    env, state = _episode("Roundabout", "exit_3")
    graph = state.lane_graph
    arm = env.unwrapped._scenario.layout["entry"]
    entry = graph.lane_number[(f"{arm}er", f"{arm}es", 0)]
    on_entry = graph.position(np.array([entry]), np.array([20.0]))[0]
    heading = float(graph.lane_heading(np.array([entry]), np.array([20.0]))[0])
    beside = on_entry + 4.0 * np.array([np.sin(heading), -np.cos(heading)])
    terminal = {}
    for distance in ("euclidean", "road"):
        config = DrivingCostConfig(goal_distance=distance, w_speed=0.0, w_lateral=0.0)
        cost = DrivingCost(graph, state.goal, state.neighbours[:0], state.sizes[:0], config, dtype=torch.float64,
                           goal_lane=state.goal_lane)
        rollouts = torch.tensor([[[*state.ego[:2], heading, 0.0], [*on_entry, heading, 0.0]],
                                 [[*state.ego[:2], heading, 0.0], [*beside, heading, 0.0]]], dtype=torch.float64)
        terminal[distance] = cost(rollouts, torch.zeros(2, 1, 2, dtype=torch.float64)).numpy()
    assert terminal["euclidean"][1] < terminal["euclidean"][0]  # the paper's: the wrong way is nearer
    assert terminal["road"][1] > terminal["road"][0]  # along the road: the entry is
    # the exit lane does not lead to the goal: the straight line plus the penalty
    assert terminal["road"][1] == pytest.approx(terminal["euclidean"][1] + UNREACHABLE_DISTANCE)
    env.close()


def _on_lane(graph, lane, s, speed=8.0):
    position = graph.position(np.array([lane]), np.array([s]))[0]
    return [*position, float(graph.lane_heading(np.array([lane]), np.array([s]))[0]), speed]


def test_a_swerve_onto_a_turn_earns_nothing_from_a_crossing_lane_that_leads_to_the_goal():
    """Straight through the Intersection: a roll-out that swerves onto a turn (which leads
    elsewhere) and ends where another arm's lane to the goal's exit crosses it would be credited
    with that lane's way; what it could have reached from its start is the turn: unreachable."""
    env, state = _episode("Intersection", "straight")
    graph, goal_lane = state.lane_graph, state.goal_lane
    goal_s = graph.arc_length_on(goal_lane, state.goal)
    table = graph.road_distance_table(goal_lane, goal_s)
    start = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
    leads = lambda j: np.isfinite(_way(table, goal_lane, goal_s, j, 0.0))  # noqa: E731
    ahead = next(j for j in graph.successors[start] if leads(j))
    turn = next(j for j in graph.successors[start] if not leads(j))
    bend = np.array(_on_lane(graph, turn, 6.0)[:2])
    crossing = min((j for j in range(graph.num_lanes) if leads(j) and j not in graph.local_candidates[start]),
                   key=lambda j: abs(float(graph.project(bend[None], lanes=[j]).d[0])))
    end = float(graph.project(bend[None], lanes=[crossing]).s[0])
    config = DrivingCostConfig(goal_distance="road", w_speed=0.0, w_lateral=0.0)
    cost = DrivingCost(graph, state.goal, state.neighbours[:0], state.sizes[:0], config, dtype=torch.float64,
                       goal_lane=goal_lane)
    rollouts = torch.tensor([[list(state.ego), _on_lane(graph, lane, 2.0), _on_lane(graph, lane, 4.0),
                              _on_lane(graph, crossing, end)] for lane in (turn, ahead)], dtype=torch.float64)
    swerve, straight = cost(rollouts, torch.zeros(2, 3, 2, dtype=torch.float64)).numpy()
    assert swerve > UNREACHABLE_DISTANCE
    assert straight == pytest.approx(max(_way(table, goal_lane, goal_s, ahead, 4.0),
                                         _way(table, goal_lane, goal_s, crossing, end)))
    env.close()


def test_the_compiled_cost_agrees_on_swerves_at_a_junction():
    """3 m before the Intersection's node at 9.4 m/s, the steering of a logged swerve (benchmark
    episode 4, seed 203004) ends on another arm's lane to the goal's exit, after a turn that leads
    elsewhere: unreachable in both implementations, which agree on it and on wide samples."""
    env, state = _episode("Intersection", "straight")
    graph = state.lane_graph
    start = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
    ego = torch.tensor(_on_lane(graph, start, graph.lengths[start] - 3.0, speed=9.4), dtype=torch.float32)
    config = parse_cost("linear:1:goal_lane=1:distance=road")  # no traffic: no routes to predict
    args = (graph, state.goal, state.neighbours[:0], state.sizes[:0], config)
    reference = DrivingCost(*args, goal_lane=state.goal_lane)
    compiled = CompiledDrivingCost(*args, goal_lane=state.goal_lane)
    solver = MPPI(lambda x, u: bicycle_step(x, u, config.dt), None, MPPIConfig(samples=500, noise_std=(2.0, 0.4)),
                  seed=0)
    swerve = torch.tensor([[0.0, -0.42], [0.0, -0.31], [0.0, -0.18], [0.0, 0.19], [0.0, -0.02], [0.0, 0.23],
                           [0.0, -0.19], [0.0, -0.07]])
    samples = torch.cat([swerve[None], solver.sample(torch.zeros(8, 2))])
    states, costs = compiled.rollout_cost(ego, samples)
    expected = reference(solver.rollout(ego, samples), samples)
    torch.testing.assert_close(costs, expected.to(costs.dtype), rtol=1e-4, atol=1e-3)
    final = graph.project(states[:1, -1, :2].numpy(), states[:1, -1, 2].numpy())
    goal_s = graph.arc_length_on(state.goal_lane, state.goal)
    end_way = road_distance(final.lane, final.s, graph.road_distance_table(state.goal_lane, goal_s),
                            state.goal_lane, goal_s)
    assert int(final.lane[0]) not in graph.local_candidates[start] and np.isfinite(end_way[0])
    assert float(costs[0]) > UNREACHABLE_DISTANCE
    env.close()


def test_bad_settings_fail_with_a_message():
    env, state = _episode("Straight", "lane_change_left")
    with pytest.raises(ValueError, match="goal_distance must be one of"):
        DrivingCostConfig(goal_distance="manhattan")
    for cost in (DrivingCost, CompiledDrivingCost):
        with pytest.raises(ValueError, match="goal_lane="):
            cost(state.lane_graph, state.goal, state.neighbours, state.sizes, DrivingCostConfig(goal_distance="road"))
    with pytest.raises(ValueError, match="not one of the"):
        state.lane_graph.road_distance_table(state.lane_graph.num_lanes, 0.0)
    assert parse_cost("linear:1:lanes:goal_lane=1:distance=road").goal_distance == "road"
    with pytest.raises(ValueError, match="distance=D"):
        parse_cost("linear:1:distance")
    env.close()


def test_a_stop_at_the_entry_of_a_junction_keeps_the_way_of_the_turn_it_can_still_take():
    """A left turn at the Intersection: the ego brakes from 9 m/s at the end of its arm and stops
    a few metres into the junction, pointing straight on. The stop projects to the straight-on
    branch, which leads elsewhere: with ``distance=road`` it is charged ``UNREACHABLE_DISTANCE``;
    it is still on the surface of the left turn, so with ``road_forks`` it has the turn's way (as
    the plan that drives on into the turn has), the same in the compiled cost; a stop well inside
    the straight branch, off the turn's surface, is still unreachable."""
    env, state = _episode("Intersection", "left")
    graph, goal_lane = state.lane_graph, state.goal_lane
    start = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
    goal_s = graph.arc_length_on(goal_lane, state.goal)
    table = graph.road_distance_table(goal_lane, goal_s)
    leads = lambda j: np.isfinite(_way(table, goal_lane, goal_s, j, 0.0))  # noqa: E731
    turn = next(j for j in graph.successors[start] if leads(j))
    ahead = max((j for j in graph.successors[start] if not leads(j)), key=lambda j: graph.lengths[j])
    assert graph.fork_siblings[ahead, turn]
    ego = torch.tensor(_on_lane(graph, start, graph.lengths[start] - 3.0, speed=9.0), dtype=torch.float64)
    brake = torch.tensor([[[-5.0, 0.0]] * 8], dtype=torch.float64)  # stops ~5 m into the junction
    costs = {}
    for distance in ("road", "road_forks"):
        config = parse_cost(f"linear:1:distance={distance}")
        args = (graph, state.goal, state.neighbours[:0], state.sizes[:0], config)
        reference = DrivingCost(*args, goal_lane=goal_lane, dtype=torch.float64)
        states, compiled = CompiledDrivingCost(*args, goal_lane=goal_lane).rollout_cost(ego, brake)
        costs[distance] = float(reference(states, brake)[0])
        assert float(compiled[0]) == pytest.approx(costs[distance], rel=1e-6)
    stop = states[0, -1]
    assert int(graph.project(stop[None, :2].numpy(), stop[2:3].numpy()).lane[0]) == ahead
    assert costs["road"] > UNREACHABLE_DISTANCE > costs["road_forks"]
    on_turn = graph.project(stop[None, :2].numpy(), lanes=[turn])
    expected = max(float(np.linalg.norm(stop[:2].numpy() - state.goal)),
                   _way(table, goal_lane, goal_s, turn, float(on_turn.s[0])))
    assert costs["road"] - costs["road_forks"] == pytest.approx(
        UNREACHABLE_DISTANCE + float(np.linalg.norm(stop[:2].numpy() - state.goal)) - expected, rel=1e-6)
    # deep in the straight-on branch, off the turn's surface: no credit
    far = torch.tensor([_on_lane(graph, ahead, 0.8 * graph.lengths[ahead], speed=0.0)], dtype=torch.float64)
    config = parse_cost("linear:1:distance=road_forks")
    reference = DrivingCost(graph, state.goal, state.neighbours[:0], state.sizes[:0], config, goal_lane=goal_lane,
                            dtype=torch.float64)
    idle = torch.zeros(1, 1, 2, dtype=torch.float64)
    assert float(reference(torch.stack([ego, far[0]])[None], idle)[0]) > UNREACHABLE_DISTANCE
    env.close()


def test_at_the_start_of_a_fork_the_planner_s_g_follows_the_branch_to_the_goal():
    """Straight on at the Intersection: a few metres into the junction, the ego turned 0.25 rad
    towards a turn (as a plan that followed it for a moment leaves it). The closest lane is the
    turn, which leads elsewhere, and the paper's ``g`` follows it: FASTER held from there ends on
    the turn, off the goal's road. With ``LaneGraph.goal_branches`` the straight-on branch, on
    whose surface the ego still is, is the current lane: the same plan comes back to it; deep in
    the turn, off the straight branch's surface, ``g`` is the paper's."""
    from agents.planning.mppi_policy import meta_action_prior
    from holo_env.meta_actions import MetaAction, target_lane

    env, state = _episode("Intersection", "straight")
    graph, goal_lane = state.lane_graph, state.goal_lane
    goal_s = graph.arc_length_on(goal_lane, state.goal)
    table = graph.road_distance_table(goal_lane, goal_s)
    leads = lambda j: np.isfinite(_way(table, goal_lane, goal_s, j, 0.0))  # noqa: E731
    start = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
    straight = next(j for j in graph.successors[start] if leads(j))
    branches = graph.goal_branches(goal_lane)
    assert branches[straight] == -1 and branches[start] == -1
    assert all(branches[j] == -1 or (graph.fork_siblings[j, branches[j]] and leads(branches[j]))
               for j in range(graph.num_lanes))
    # a few metres into the straight branch, turned towards a turn and still on the straight's
    # surface, where the turn is the closest lane (the first such state of a small grid)
    def state_at(along, offset, turn):
        at = graph.position(np.array([straight]), np.array([along]), np.array([offset]))[0]
        return np.array([at[0], at[1], float(graph.lane_heading(np.array([straight]), np.array([along]))[0]) + turn, 2.0])
    ego = next(x for along in (2.0, 3.0, 4.0, 5.0) for offset in (-1.0, -0.5, 0.5, 1.0) for turn in (-0.25, 0.25)
               if graph.project((x := state_at(along, offset, turn))[None, :2], x[None, 2]).lane[0] != straight)
    assert graph.project(ego[None, :2], lanes=[straight]).distance[0] <= 0.5 * graph.widths[straight]
    left = int(graph.project(ego[None, :2], ego[None, 2]).lane[0])
    assert graph.fork_siblings[straight, left] and not leads(left) and branches[left] == straight
    faster = np.array([int(MetaAction.FASTER)])
    assert int(target_lane(graph, ego[None], faster)[0]) == left
    assert int(target_lane(graph, ego[None], faster, branches)[0]) == straight
    ends = {}
    for rule in (None, branches):
        x = ego.copy()
        for u in meta_action_prior(graph, ego, int(MetaAction.FASTER), 12, goal_branch=rule):
            x = bicycle_step(x[None], u[None], DrivingCostConfig().dt)[0]
        ends[rule is not None] = int(graph.project(x[None, :2], x[None, 2]).lane[0])
    assert not leads(ends[False]) and leads(ends[True])
    deep = graph.position(np.array([left]), np.array([0.8 * graph.lengths[left]]))[0]
    deep_heading = float(graph.lane_heading(np.array([left]), np.array([0.8 * graph.lengths[left]]))[0])
    inside = np.array([[deep[0], deep[1], deep_heading, 5.0]])
    assert int(target_lane(graph, inside, faster, branches)[0]) == left
    env.close()
