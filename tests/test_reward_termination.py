import numpy as np
import pytest

from holo_env import EnvConfig
from holo_env.reward import control_term, lane_term, reward_terms, speed_term
from holo_env.traffic import TrafficVehicle

from conftest import clear_traffic, place_ego


def test_reward_terms_formulas():
    assert speed_term(9.0) == 1.0 and speed_term(4.5) == 0.0 and speed_term(0.0) == -1.0
    assert speed_term(20.0) == 1.0 and speed_term(6.75) == pytest.approx(0.5)
    assert lane_term(1.0) == pytest.approx(0.2) and lane_term(3.0) == 1.0 and lane_term(-1.0) == pytest.approx(0.2)
    assert control_term([5.0, np.pi / 3]) == pytest.approx(2.0)
    assert control_term([-2.5, 0.0]) == pytest.approx(0.25)
    terms = reward_terms(9.0, 1.0, np.array([2.5, 0.0]), arrived=True, accident=False, config=EnvConfig())
    assert terms == pytest.approx({"arrival": 10.0, "accident": 0.0, "speed": 0.02,
                                   "lane": -0.01 * 0.2, "control": -0.01 * 0.25})
    assert reward_terms(0.0, 0.0, np.zeros(2), False, True, EnvConfig())["accident"] == -5.0


def test_step_reward_on_a_constructed_state(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    clear_traffic(env)
    place_ego(env, [50.0, 1.0], 0.0, 9.0)  # 1 m right of lane 0's centre (y = 0)
    _, reward, terminated, _, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    assert not terminated
    t = info["reward_terms"]
    assert t["speed"] == pytest.approx(0.02)
    assert t["lane"] == pytest.approx(-0.01 * 1.0 / 5.0)
    assert t["control"] == 0.0 and t["arrival"] == 0.0 and t["accident"] == 0.0
    assert reward == pytest.approx(sum(t.values()))


def test_arrival_is_checked_along_the_swept_path(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    clear_traffic(env)
    u = env.unwrapped
    u._scenario.goal = np.array([100.0, 0.0])
    place_ego(env, [90.0, 0.0], 0.0, 12.0)  # 90 -> 92.4 m: still 7.6 m short
    _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert not info["arrived"] and not terminated
    place_ego(env, [96.5, 0.0], 0.0, 25.0)  # 96.5 -> 101.5: neither end within 1.5 m, the path crosses
    _, reward, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["arrived"] and info["is_success"] and terminated
    assert reward > 9.9


def test_collision_and_offroad_terminate(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    clear_traffic(env)
    u = env.unwrapped
    place_ego(env, [50.0, 0.0], 0.0, 5.0)
    u.road.vehicles.append(TrafficVehicle(u.road, [55.5, 0.0], 0.0, 0.0))
    _, reward, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert terminated and info["crashed"] and not info["is_success"]
    assert info["reward_terms"]["accident"] == -5.0

    env.reset(seed=0)
    clear_traffic(env)
    place_ego(env, [50.0, -1.9], -np.pi / 2, 5.0)  # heading off the left edge of lane 0
    _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert terminated and info["offroad"] and not info["crashed"]


def test_truncation_at_the_scenario_time_limit(make_env):
    env = make_env("holo/Straight-v0", time_limit={"straight": 1.0}, traffic_density=0.0)
    env.reset(seed=0)
    place_ego(env, [30.0, 0.0], 0.0, 0.0)
    for step in range(5):
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated and truncated == (step == 4)
