"""The traffic-aware expert (``agents.training.expert``), canonical labels and the route prediction."""

from __future__ import annotations

import numpy as np
import pytest

from agents.training.expert import ObservedStateExpert, TrafficAwareExpert
from agents.training.scripted import GoalSearchPolicy
from holo_env.meta_actions import CANONICAL_ORDER, MetaAction, canonical_meta_action, meta_action_control
from holo_env.traffic import TrafficVehicle, predict_along_route


def run_episode(env, policy, seed: int) -> dict:
    env.reset(seed=seed)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(policy())
        done = terminated or truncated
    return info


# (scenario, seed): traffic episodes where the traffic-blind goal search crashes
GOAL_SEARCH_CRASHES = [("straight", 5), ("merge", 2), ("roundabout", 4), ("intersection", 8)]


@pytest.mark.parametrize("scenario, seed", GOAL_SEARCH_CRASHES)
def test_expert_reaches_the_goal_where_the_goal_search_crashes(make_env, scenario, seed):
    env = make_env(f"holo/{scenario.capitalize()}-v0", action_type="high")
    blind = run_episode(env, GoalSearchPolicy(env), seed)
    assert blind["crashed"] and not blind["is_success"]
    assert run_episode(env, TrafficAwareExpert(env), seed)["is_success"]


def test_canonical_label_is_the_first_of_its_group_of_equal_controls(make_env):
    env = make_env("holo/MultiScenario-v0", action_type="high")
    rng = np.random.default_rng(0)
    order = [int(a) for a in CANONICAL_ORDER]
    checked = 0
    for seed in range(4):
        env.reset(seed=seed)
        for _ in range(25):
            u = env.unwrapped
            state = u.ego_state()
            controls = meta_action_control(u.lane_graph, np.repeat(state[None], 5, 0), np.arange(5))
            for action in range(5):
                label = canonical_meta_action(u.lane_graph, state, action)
                same = [a for a in order if np.allclose(controls[a], controls[action], atol=1e-9, rtol=0)]
                assert label == same[0]
                checked += 1
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                break
    assert checked > 200


def test_lane_left_on_the_leftmost_lane_is_labelled_idle(make_env):
    env = make_env("holo/Straight-v0", action_type="high")
    env.reset(seed=0)
    u = env.unwrapped
    lane = u.ego.projection.lane[0]
    graph = u.lane_graph
    state = u.ego_state()
    for side, action in ((graph.left_choice, MetaAction.LANE_LEFT), (graph.right_choice, MetaAction.LANE_RIGHT)):
        expected = MetaAction.IDLE if side[lane] == lane else action
        assert canonical_meta_action(graph, state, action) == expected


def test_expert_labels_are_canonical(make_env):
    env = make_env("holo/Roundabout-v0", action_type="high")
    expert = TrafficAwareExpert(env)
    env.reset(seed=3)
    for _ in range(20):
        u = env.unwrapped
        label = expert()
        assert canonical_meta_action(u.lane_graph, u.ego_state(), label) == label
        _, _, terminated, truncated, _ = env.step(label)
        if terminated or truncated:
            break


def test_route_prediction_follows_the_route_past_the_next_lane(make_env):
    """Three lanes ahead, a vehicle keeps moving at its speed where one lane ahead stops it at the end."""
    env = make_env("holo/Roundabout-v0")
    env.reset(seed=0)
    u = env.unwrapped
    vehicles = [v for v in u.road.vehicles if isinstance(v, TrafficVehicle) and v.speed > 3.0]
    times = 0.2 * np.arange(1, 31)  # 6 s: past the next ring segment
    far, _ = predict_along_route(u.lane_graph, vehicles, times, lanes_ahead=3)
    near, _ = predict_along_route(u.lane_graph, vehicles, times, lanes_ahead=1)
    speed = np.array([v.speed for v in vehicles])
    steps = np.linalg.norm(np.diff(far, axis=1), axis=-1)  # (F, T - 1) chords: at most the arc
    moving = steps > 0.9 * speed[:, None] * 0.2
    assert moving.mean() > 0.9
    assert np.all(u.lane_graph.on_road(far.reshape(-1, 2)))
    assert np.linalg.norm(np.diff(near, axis=1), axis=-1).min() < 1e-9  # stopped at the end of the next lane


def test_route_prediction_of_a_braking_vehicle_stops_it(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    u = env.unwrapped
    vehicle = next(v for v in u.road.vehicles if isinstance(v, TrafficVehicle) and v.speed > 3.0)
    vehicle.action = {"acceleration": -3.0, "steering": 0.0}
    times = 0.1 * np.arange(1, 41)
    braking, _ = predict_along_route(u.lane_graph, [vehicle], times, accelerate=True)
    steady, _ = predict_along_route(u.lane_graph, [vehicle], times)
    travelled = np.linalg.norm(braking[0, -1] - vehicle.position)
    assert travelled == pytest.approx(vehicle.speed**2 / 6.0, rel=0.02)  # v^2 / (2 * 3 m/s^2)
    assert np.linalg.norm(steady[0, -1] - vehicle.position) > travelled


@pytest.mark.parametrize("env_id", ["holo/Intersection-PaperTraffic-v0", "holo/Roundabout-PaperTraffic-v0"])
def test_the_observed_state_expert_reads_no_driver_intention(make_env, env_id):
    """Other routes, target lanes, IDM accelerations and parameters scrambled: the same plan scores
    (the privileged expert's prediction changes: it reads them)."""
    env = make_env(env_id)
    env.reset(seed=7)
    for _ in range(5):
        env.step(env.unwrapped.meta_action_control(int(MetaAction.IDLE)))
    observed, privileged = ObservedStateExpert(env), TrafficAwareExpert(env)
    want, want_privileged = observed.plan_scores(), privileged.traffic_prediction(12)[0]
    rng = np.random.default_rng(0)
    graph = env.unwrapped.lane_graph
    for v in env.unwrapped.road.vehicles:
        if isinstance(v, TrafficVehicle):
            v.route = [graph.lane_ids[rng.integers(len(graph.lane_ids))]]
            v.target_lane_index = graph.lane_ids[rng.integers(len(graph.lane_ids))]
            v.action = {"steering": float(rng.uniform(-0.5, 0.5)), "acceleration": float(rng.uniform(-5, 5))}
            v.target_speed, v.TIME_WANTED = float(rng.uniform(0, 15)), float(rng.uniform(0.5, 3))
    np.testing.assert_array_equal(observed.plan_scores(), want)
    assert not np.allclose(privileged.traffic_prediction(12)[0], want_privileged)


def test_the_observed_state_expert_predicts_every_lane_hypothesis_of_a_vehicle_at_a_fork(make_env):
    """A vehicle approaching the Intersection has a hypothesis per branch: more boxes than vehicles."""
    env = make_env("holo/Intersection-PaperTraffic-v0")
    env.reset(seed=7)
    expert = ObservedStateExpert(env)
    xy, heading, sizes = expert.traffic_prediction(12)
    assert xy.shape[1:] == (12, 2) and heading.shape == xy.shape[:2] and len(sizes) == len(xy)
    near = [v for v in env.unwrapped.road.vehicles if v is not env.unwrapped.ego
            and np.hypot(*(v.position - env.unwrapped.ego.position)) < 30.0]
    assert near and len(xy) > len(near)
