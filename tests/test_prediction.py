"""The neighbours' prediction (``holo_env.prediction``): from observations along the lane graph, the
privileged route oracle, the cost that uses them, and planners that never read the simulator's secrets."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import holo_env  # noqa: F401  (registers the envs)
from agents.holo_mppi import HoloMPPI
from agents.planning.compiled_cost import CompiledDrivingCost
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig
from agents.planning.mppi import MPPIConfig
from agents.planning.mppi_policy import MPPIPolicy, MPPIRefiner, planning_reach
from agents.planning.setup import SETUPS
from benchmarks.evaluate import parse_cost
from holo_env import PlanningState
from holo_env.geometry import bicycle_step
from holo_env.prediction import continuations, lane_matches, lane_paths, predict_paths, route_paths
from conftest import clear_traffic

HORIZON, DT = 8, 0.2
TIMES = DT * np.arange(1, HORIZON + 1)


def _roundabout_traffic(steps=45, seed=0):
    """Per step: ``{vehicle: position}`` and ``{vehicle: (constant velocity, lanes, route) positions H steps
    ahead}``; the lane hypotheses ``(G, 2)``, the others ``(2,)``."""
    env = gym.make("holo/Roundabout-v0")
    env.reset(seed=seed)
    u = env.unwrapped
    history = []
    for _ in range(steps):
        others = [v for v in u._others() if hasattr(v, "target_lane_index")]
        states = np.array([[*v.position, v.heading, v.speed] for v in others]).reshape(-1, 4)
        constant = predict_paths(others, TIMES, model="constant_velocity")[-1, :, 0, :2]
        lanes = lane_paths(u.lane_graph, states, TIMES)[-1, :, :, :2]
        route = predict_paths(others, TIMES, model="route")[-1, :, 0, :2]
        history.append(({v: v.position.copy() for v in others},
                        {v: (constant[i], lanes[i], route[i]) for i, v in enumerate(others)}))
        _, _, terminated, truncated, _ = env.step(u.meta_action_control(4))  # SLOWER: the ego stays out of the way
        if terminated or truncated:
            break
    env.close()
    return history


def test_lane_prediction_follows_the_roundabout_where_constant_velocity_leaves_it():
    errors = {"constant": [], "lanes": [], "route": []}
    history = _roundabout_traffic()
    for step, (_, predicted) in enumerate(history[:-HORIZON]):
        actual = history[step + HORIZON][0]
        for vehicle, (constant, lanes, route) in predicted.items():
            if vehicle in actual:
                errors["constant"].append(np.linalg.norm(constant - actual[vehicle]))
                errors["lanes"].append(np.linalg.norm(lanes - actual[vehicle], axis=-1).min())  # the closest hypothesis
                errors["route"].append(np.linalg.norm(route - actual[vehicle]))
    assert len(errors["lanes"]) > 50
    # measured: ~2.3 m at constant velocity, ~0.3 m along the route or the closest lane hypothesis
    # (studies/results/neighbour_prediction.md)
    assert np.median(errors["route"]) < 0.5 * np.median(errors["constant"])
    assert np.median(errors["lanes"]) < 0.5 * np.median(errors["constant"])


def test_the_braking_hypothesis_stops_after_the_braking_distance():
    env = gym.make("holo/Straight-v0")
    env.reset(seed=0)
    u = env.unwrapped
    vehicle = next(v for v in u._others() if hasattr(v, "target_lane_index") and v.speed > 3)
    times = np.linspace(0.05, 6.0, 120)
    state = np.array([[*vehicle.position, vehicle.heading, vehicle.speed]])
    for keep, brake in (route_paths(vehicle, times, decelerations=(0.0, 5.0)).transpose(1, 0, 2),
                        lane_paths(u.lane_graph, state, times, braking=5.0)[:, 0].transpose(1, 0, 2)):
        travelled = np.linalg.norm(brake[:, :2] - vehicle.position, axis=1)
        assert np.all(np.diff(travelled) >= -1e-9)  # never backwards
        assert travelled[-1] == pytest.approx(vehicle.speed**2 / (2 * 5.0), rel=0.02)  # a straight lane: v^2 / 2b
        assert np.all(travelled <= np.linalg.norm(keep[:, :2] - vehicle.position, axis=1) + 1e-9)
    paths = predict_paths(u._others(), times[:3], braking=5.0)
    assert paths.shape == (3, len(u._others()), 2, 3)
    for bad in (lambda: predict_paths(u._others(), times, braking=-1.0),
                lambda: lane_paths(u.lane_graph, state, times, braking=float("nan"))):
        with pytest.raises(ValueError, match="braking"):
            bad()
    env.close()


# ---------------------------------------------------------------- hypotheses on hand-made states
def _road(env_id, **kwargs):
    env = gym.make(env_id, traffic_density=0.0, **kwargs)
    env.reset(seed=0)
    clear_traffic(env)
    return env, env.unwrapped.lane_graph


def _pose_on(graph, lane_id, s, d=0.0, heading_offset=0.0, speed=8.0):
    lane = graph.lane_number[lane_id]
    xy = graph.position(np.array([lane]), np.array([s]), np.array([d]))[0]
    heading = graph.lane_heading(np.array([lane]), np.array([s]))[0] + heading_offset
    return np.array([xy[0], xy[1], heading, speed])


def test_a_vehicle_before_the_intersection_gets_one_hypothesis_per_exit():
    env, graph = _road("holo/Intersection-v0")
    approach = next(index for index in graph.lane_ids if index[0].startswith("o") and
                    len(graph.successors[graph.lane_number[index]]) == 3)
    length = graph.lengths[graph.lane_number[approach]]
    state = _pose_on(graph, approach, length - 4.0)  # 4 m before the fork, 8 m/s: ~9 m into the junction
    paths = lane_paths(graph, state[None], TIMES)
    assert paths.shape[2] == 3  # left, straight, right
    ends = paths[-1, 0, :, :2]
    assert min(np.linalg.norm(a - b) for i, a in enumerate(ends) for b in ends[i + 1:]) > 1.0  # three ways
    assert {graph.closest_lane(p[None], np.array([h]))[0] for p, h in zip(ends, paths[-1, 0, :, 2])} == \
        set(graph.successors[graph.lane_number[approach]])  # each on its own branch
    env.close()


def test_a_vehicle_on_a_straight_road_gets_one_hypothesis():
    env, graph = _road("holo/Straight-v0")
    lane_id = graph.lane_ids[0]
    state = _pose_on(graph, lane_id, 40.0, d=0.3)
    assert [lane for lane, _, _ in lane_matches(graph, state[None])[0]] == [graph.lane_number[lane_id]]
    paths = lane_paths(graph, state[None], TIMES)
    assert paths.shape[2] == 1
    # along its lane at its speed, its offset decaying to the centre
    np.testing.assert_allclose(paths[-1, 0, 0, 0] - state[0], 8.0 * TIMES[-1], atol=1e-6)
    assert abs(graph.project(paths[-1, :, 0, :2]).d[0]) < 0.3 * np.exp(-1.0)
    assert lane_paths(graph, state[None], TIMES, braking=5.0).shape[2] == 2  # and braking
    env.close()


def test_a_vehicle_changing_lanes_gets_the_lane_it_heads_to():
    env, graph = _road("holo/Straight-v0")
    left, right = graph.lane_ids[0], graph.lane_ids[1]  # ids grow to the right
    steering_right = _pose_on(graph, left, 40.0, d=0.8, heading_offset=0.12)  # 0.96 m/s to the right
    lanes = [lane for lane, _, _ in lane_matches(graph, steering_right[None])[0]]
    assert lanes == [graph.lane_number[left], graph.lane_number[right]]
    paths = lane_paths(graph, steering_right[None], TIMES)
    assert paths.shape[2] == 2
    ends = graph.project(paths[-1, 0, :, :2], paths[-1, 0, :, 2])
    assert set(ends.lane.tolist()) == {graph.lane_number[left], graph.lane_number[right]}
    keeping = _pose_on(graph, left, 40.0, d=0.8, heading_offset=0.0)
    assert len(lane_matches(graph, keeping[None])[0]) == 1  # no lateral speed: no lane change seen
    env.close()


def test_an_obstacle_and_a_vehicle_off_every_lane_keep_constant_velocity():
    env, graph = _road("holo/Straight-v0")
    far = np.array([[40.0, -30.0, 0.0, 5.0]])  # 30 m beside the road
    assert lane_matches(graph, far) == [[]]
    paths = lane_paths(graph, far, TIMES, braking=5.0)
    np.testing.assert_allclose(paths[:, 0, 0, 0], 40.0 + 5.0 * TIMES)
    assert lane_paths(graph, np.zeros((0, 4)), TIMES).shape == (HORIZON, 0, 1, 3)
    env.close()


def test_continuations_follow_every_branch_and_stop_at_the_limit():
    env, graph = _road("holo/Roundabout-v0")
    fork = next(i for i, following in enumerate(graph.successors) if len(following) == 2)
    assert len(continuations(graph, fork, graph.lengths[fork] - 1.0, 5.0)) == 2
    assert continuations(graph, fork, 0.0, 0.5) == [(fork,)]  # the fork lies beyond the distance
    assert len(continuations(graph, fork, 0.0, 500.0, limit=3)) == 3
    env.close()


# ---------------------------------------------------------------- the cost
def _state_behind_a_leader(gap):
    """The Straight ego at 9 m/s, a leader ``gap`` m ahead at 9 m/s on its lane: paths ``(H, 1, 2, 3)``
    keeping its speed and braking at 5 m/s^2."""
    env = gym.make("holo/Straight-v0")
    env.reset(seed=0)
    state = env.unwrapped.planning_state()
    ego = np.array([state.ego[0], state.ego[1], state.ego[2], 9.0])
    heading = np.array([np.cos(ego[2]), np.sin(ego[2])])
    moving = np.minimum(TIMES, 9.0 / 5.0)
    paths = np.zeros((HORIZON, 1, 2, 3))
    for g, along in enumerate((9.0 * TIMES, 9.0 * moving - 2.5 * moving**2)):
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
    configs = {"paper": DrivingCostConfig(), "lanes": DrivingCostConfig(neighbour_prediction="lanes")}
    for name, config in configs.items():
        cost = cost_class(graph, state.goal, state.neighbours, state.sizes, config,
                          neighbour_paths=state.neighbour_paths)
        costs[name] = float(cost.rollout_cost(x0, controls)[1][0] if cost_class is CompiledDrivingCost
                            else cost(rollout, controls)[0])
    # constant velocity: the gap stays 10 m; braking at 5 m/s^2 the leader is hit within 1.6 s
    assert costs["lanes"] > costs["paper"] + 90.0
    # the planner's own lane paths of that leader hold the same braking hypothesis
    own = lane_paths(state.lane_graph, state.neighbours, TIMES, braking=5.0)
    np.testing.assert_allclose(own[:, 0, :, :2], state.neighbour_paths[:, 0, :, :2], atol=1e-6)


def test_predicted_costs_need_paths_and_reject_malformed_ones():
    state = _state_behind_a_leader(gap=10.0)
    config = DrivingCostConfig(neighbour_prediction="lanes")
    with pytest.raises(ValueError, match="needs the neighbours' paths"):
        DrivingCost(state.lane_graph, state.goal, state.neighbours, state.sizes, config)
    with pytest.raises(ValueError, match="neighbour paths"):
        CompiledDrivingCost(state.lane_graph, state.goal, state.neighbours, state.sizes, config,
                            neighbour_paths=state.neighbour_paths[:, :, 0])
    with pytest.raises(ValueError, match="neighbour_paths"):
        PlanningState(state.ego, state.neighbours, state.sizes, state.goal, state.lane_graph,
                      neighbour_paths=np.zeros((HORIZON, 2, 1, 3)))
    with pytest.raises(ValueError, match="neighbour_prediction"):
        DrivingCostConfig(neighbour_prediction="learned")
    with pytest.raises(ValueError, match="privileged_route"):  # the old name says where it went
        DrivingCostConfig(neighbour_prediction="route")
    assert parse_cost("linear:1:lanes").neighbour_prediction == "lanes"
    assert parse_cost("linear:1").neighbour_prediction == "constant_velocity"
    with pytest.raises(ValueError, match="prediction"):
        parse_cost("linear:1:learned")


def test_the_refiner_predicts_paths_over_its_horizon_from_the_planning_state():
    env = gym.make("holo/Intersection-v0")
    env.reset(seed=0)
    refiner = MPPIRefiner(env, "none", mppi_config=MPPIConfig(horizon=5),
                          cost_config=DrivingCostConfig(neighbour_prediction="lanes"))
    plain = env.unwrapped.planning_state()
    assert plain.neighbour_paths is None  # the env offers observations only
    state = refiner.observe()
    assert state.neighbour_paths.shape[:2] == (5, len(state.neighbours))
    # step 1 of the kept-speed hypothesis is where constant velocity puts a vehicle on a straight lane, ~v dt away
    moved = np.linalg.norm(state.neighbour_paths[0, :, 0, :2] - state.neighbours[:, :2], axis=1)
    np.testing.assert_allclose(moved, state.neighbours[:, 3] * DT, atol=0.3)
    # a logged state without paths plans the same: the refiner predicts them from the state itself
    assert all(np.array_equal(a, b) for a, b in zip(refiner.touchable(plain), refiner.touchable(state)))
    assert np.all(np.isfinite(refiner()))
    assert MPPIRefiner(env, "none", setup="paper").observe().neighbour_paths is None  # the paper's cost asks for none
    env.close()


def test_no_preset_reads_the_routes():
    assert all(setup.cost.neighbour_prediction != "privileged_route" for setup in SETUPS.values())
    assert SETUPS["ours"].cost.neighbour_prediction == "lanes"


# ---------------------------------------------------------------- no planner reads the simulator's secrets
class _Scrambled:
    """While the refiner plans, every other vehicle's route, target lane and IDM / MOBIL parameters
    are garbage; they are restored before the env steps, so the traffic drives as in a twin episode."""

    FIELDS = ("route", "target_lane_index", "target_speed", "TIME_WANTED", "COMFORT_ACC_MAX", "POLITENESS")

    def __init__(self, refiner, env, seed):
        self.env, self.rng, self.saved = env.unwrapped, np.random.default_rng(seed), []
        observe, plan = refiner.observe, refiner.plan
        refiner.observe = lambda: (self.scramble(), observe())[1]
        refiner.plan = lambda *args, **kwargs: (plan(*args, **kwargs), self.restore())[0]

    def scramble(self):
        u = self.env
        lanes = list(u.lane_graph.lane_ids)
        for vehicle in u.road.vehicles:
            if vehicle is u.ego:
                continue
            self.saved.append((vehicle, {f: getattr(vehicle, f) for f in self.FIELDS if hasattr(vehicle, f)}))
            if hasattr(vehicle, "target_lane_index"):
                vehicle.target_lane_index = lanes[self.rng.integers(len(lanes))]
                vehicle.route = [lanes[self.rng.integers(len(lanes))] for _ in range(3)]
                vehicle.target_speed = float(self.rng.uniform(0.0, 30.0))
            for name in ("TIME_WANTED", "COMFORT_ACC_MAX", "POLITENESS"):
                if hasattr(vehicle, name):
                    setattr(vehicle, name, float(self.rng.uniform(0.1, 5.0)))

    def restore(self):
        for vehicle, fields in self.saved:
            for name, value in fields.items():
                setattr(vehicle, name, value)
        self.saved = []


def _planner(method, env, setup):
    kwargs = dict(setup=SETUPS[setup].with_overrides(["mppi.samples=128"]))
    if method == "MPPI":
        return MPPIPolicy(None, env, **kwargs)
    if method == "SAC+MPPI":  # a low-level prior: a fixed gentle throttle
        return MPPIPolicy(lambda obs: np.array([0.5, 0.0]), env, prior_type="low", **kwargs)
    return HoloMPPI(lambda obs: 3, env, prior_type="high", **kwargs)  # FASTER, rolled out by g


# an episode where the routes matter: the route oracle's first 15 actions move by up to 4.9 under the scrambling
SCRAMBLE_SEED = 2


@pytest.mark.parametrize("setup", sorted(SETUPS))
@pytest.mark.parametrize("method", ["MPPI", "HOLO-MPPI", "SAC+MPPI", "mppi-high"])
def test_no_planner_changes_its_action_when_the_simulators_routes_change(method, setup):
    """The Intersection on the paper traffic, where the routes decide who crosses whose path."""
    actions = []
    for scrambled in (False, True):
        if method == "mppi-high":  # the env's own MPPI interface
            env = gym.make("holo/Intersection-PaperTraffic-v0", action_type="mppi-high",
                           setup=SETUPS[setup].with_overrides(["mppi.samples=128"]))
            refiner = _find_refiner(env)
        else:
            env = gym.make("holo/Intersection-PaperTraffic-v0")
            planner = _planner(method, env, setup)
            refiner = planner.refiner
        if scrambled:
            _Scrambled(refiner, env, seed=1)
        obs, _ = env.reset(seed=SCRAMBLE_SEED)
        taken = []
        for _ in range(15):
            action = 3 if method == "mppi-high" else planner.predict(obs)[0]
            obs, _, terminated, truncated, info = env.step(action)
            taken.append(info["action"])
            if terminated or truncated:
                break
        actions.append(np.array(taken))
        env.close()
    assert len(actions[0]) == len(actions[1]) >= 10
    np.testing.assert_allclose(actions[1], actions[0], atol=1e-6)


def _find_refiner(env):
    while not hasattr(env, "refiner"):
        env = env.env
    return env.refiner


def test_the_scrambling_does_reach_a_planner_that_reads_the_routes():
    """The invariance test can fail: the route oracle's plans do change under the same scrambling."""
    actions = []
    for scrambled in (False, True):
        env = gym.make("holo/Intersection-PaperTraffic-v0")
        planner = MPPIPolicy(None, env, setup=SETUPS["ours"].with_overrides(["cost.neighbour_prediction=privileged_route",
                                                                                "mppi.samples=128"]))
        if scrambled:
            _Scrambled(planner.refiner, env, seed=1)
        obs, _ = env.reset(seed=SCRAMBLE_SEED)
        taken = []
        for _ in range(15):
            obs, _, terminated, truncated, info = env.step(planner.predict(obs)[0])
            taken.append(info["action"])
            if terminated or truncated:
                break
        actions.append(np.array(taken))
        env.close()
    n = min(len(a) for a in actions)
    assert np.abs(actions[0][:n] - actions[1][:n]).max() > 0.1
