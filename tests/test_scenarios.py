import gymnasium as gym
import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from holo_env.traffic import TrafficVehicle

from conftest import SCENARIO_IDS

MANOEUVRES = {
    "straight": {"lane_change_left", "lane_change_right"},
    "merge": {"merge", "yield"},
    "roundabout": {"exit_1", "exit_2", "exit_3"},
    "intersection": {"left", "straight", "right"},
}


@pytest.mark.parametrize("name", list(SCENARIO_IDS))
def test_randomisation_covers_every_manoeuvre_and_layout(make_env, name):
    env = make_env(SCENARIO_IDS[name])
    manoeuvres, layouts, counts, goals, spawns, speeds = set(), set(), set(), [], [], []
    for seed in range(60):
        _, info = env.reset(seed=seed)
        u = env.unwrapped
        manoeuvres.add(info["manoeuvre"])
        layouts.add(tuple(sorted((k, v) for k, v in u._scenario.layout.items() if k in ("lanes", "ring_lanes"))))
        counts.add(len(u.road.vehicles))
        goals.append(u.goal.copy())
        spawns.append(u.ego.position.copy())
        speeds.append(u.ego.speed)
        lane, s_min, s_max = u._scenario.goal_region
        proj = u.lane_graph.project_on_lane(u.goal[None], lane)
        assert abs(proj.d[0]) < 0.05  # the goal is on its lane's centre-line, inside its region
        assert u.lane_graph.on_road(u.goal[None])[0] and u.lane_graph.on_road(u.ego.position[None])[0]
    assert manoeuvres == MANOEUVRES[name]
    if name != "intersection":
        assert len(layouts) >= 2, layouts
    assert len(counts) >= 3
    assert np.std(np.asarray(goals), axis=0).max() > 1.0 and np.std(np.asarray(spawns), axis=0).max() > 1.0
    assert np.std(speeds) > 0.5


def test_behaviour_is_per_vehicle(make_env):
    env = make_env("holo/Intersection-v0")
    env.reset(seed=0)
    traffic = [v for v in env.unwrapped.road.vehicles if isinstance(v, TrafficVehicle)]
    assert len({round(v.TIME_WANTED, 6) for v in traffic}) == len(traffic) > 2
    assert all("TIME_WANTED" in vars(v) and "COMFORT_ACC_MAX" in vars(v) for v in traffic)


def test_scenarios_do_not_touch_class_attributes():
    names = ("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED", "DELTA", "POLITENESS")
    before = {n: getattr(IDMVehicle, n) for n in names}
    before_tv = {n: getattr(TrafficVehicle, n) for n in names}
    speed_before = ControlledVehicle.DELTA_SPEED
    for env_id in ("holo/Intersection-v0", "holo/Roundabout-v0"):
        env = gym.make(env_id)
        env.reset(seed=0)
        for _ in range(20):
            env.step(env.action_space.sample())
        env.close()
    assert {n: getattr(IDMVehicle, n) for n in names} == before
    assert {n: getattr(TrafficVehicle, n) for n in names} == before_tv
    assert ControlledVehicle.DELTA_SPEED == speed_before


def _rollout(env, seed, steps=60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(
            rng.uniform([-1.0, -0.05], [1.0, 0.05]).astype(np.float32))
        trace.append(obs)
        trace.append(reward)
        if terminated or truncated:
            break
    return trace


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        if isinstance(x, dict):
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        else:
            assert x == y


@pytest.mark.parametrize("env_id", ["holo/MultiScenario-v0", "holo/Intersection-v0"])
def test_same_seed_same_episode_and_no_leak_between_instances(env_id):
    a, b = gym.make(env_id), gym.make(env_id)
    first = _rollout(a, seed=7)
    # another instance, and other scenarios run in between, must not change the episode
    other = gym.make("holo/Roundabout-v0")
    _rollout(other, seed=1)
    _assert_same(first, _rollout(b, seed=7))
    _assert_same(first, _rollout(a, seed=7))
    other_seed = _rollout(a, seed=8)
    assert not np.array_equal(first[0]["goal"], other_seed[0]["goal"])
    for env in (a, b, other):
        env.close()


def test_yield_prediction_of_the_ego_is_the_bicycle_model(make_env):
    """The conflict check predicts non-traffic vehicles by repeated bicycle steps (closed form)."""
    from holo_env.geometry import bicycle_step
    from holo_env.traffic import EgoVehicle

    env = make_env("holo/Intersection-v0")
    env.reset(seed=0)
    road = env.unwrapped.road
    egos = [EgoVehicle(road, [float(x), 3.0], 0.3 * x, 4.0 + x) for x in range(3)]
    for i, ego in enumerate(egos):
        ego.action = {"steering": 0.2 * (i - 1), "acceleration": 0.0}
    xy, heading = road.predict(egos, road.YIELD_STEP, len(road.YIELD_HORIZON))
    state = np.array([[*e.position, e.heading, e.speed] for e in egos])
    control = np.array([[0.0, e.action["steering"]] for e in egos])
    for t in range(len(road.YIELD_HORIZON)):
        state = bicycle_step(state, control, road.YIELD_STEP)
        np.testing.assert_allclose(xy[:, t], state[:, :2], atol=1e-9)
        np.testing.assert_allclose(heading[:, t], state[:, 2], atol=1e-9)


def test_traffic_steering_is_highway_envs_controller(make_env):
    env = make_env("holo/Roundabout-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    traffic = [v for v in env.unwrapped.road.vehicles if isinstance(v, TrafficVehicle)]
    assert traffic
    for vehicle in traffic:
        for _ in range(100):
            vehicle.position = vehicle.position + rng.normal(0, 1.0, 2)
            vehicle.heading += rng.normal(0, 0.3)
            vehicle.speed = rng.uniform(-2, 12)
            ours = TrafficVehicle.steering_control(vehicle, vehicle.target_lane_index)
            theirs = ControlledVehicle.steering_control(vehicle, vehicle.target_lane_index)
            assert ours == pytest.approx(theirs, abs=1e-12)
