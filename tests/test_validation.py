"""Config values and actions that used to pass and then fail deep inside, hang or be coerced."""

import math

import gymnasium as gym
import numpy as np
import pytest

from holo_env import EnvConfig, MetaAction

NAN, INF = math.nan, math.inf


@pytest.mark.parametrize("kwargs,match", [
    ({"traffic_density": 1e6}, r"EnvConfig\.traffic_density .*\[0, 10\].*got 1000000\.0"),
    ({"traffic_density": NAN}, r"EnvConfig\.traffic_density .*got nan"),
    ({"traffic_density": INF}, r"EnvConfig\.traffic_density .*got inf"),
    ({"traffic_density": -0.5}, r"EnvConfig\.traffic_density"),
    ({"traffic_density": "1"}, r"EnvConfig\.traffic_density .*got '1'"),
    ({"scenarios": {"merge": INF}}, r"EnvConfig\.scenario_weights.*got \(inf,\)"),
    ({"scenarios": {"merge": NAN, "straight": 1.0}}, r"EnvConfig\.scenario_weights"),
    ({"scenarios": {"merge": 1e308, "straight": 1e308}}, r"EnvConfig\.scenario_weights"),  # the sum overflows
    ({"scenarios": {"merge": 0.0}}, r"EnvConfig\.scenario_weights"),
    ({"time_limit": {"straight": -5.0}}, r"EnvConfig\.time_limit\['straight'\] .*got -5\.0"),
    ({"time_limit": {"straight": 0}}, r"EnvConfig\.time_limit\['straight'\] .*\[1 / policy_frequency = 0\.2"),
    ({"time_limit": {"merge": 0.1}}, r"EnvConfig\.time_limit\['merge'\]"),  # under one step: truncated at step 1
    ({"time_limit": {"straight": NAN}}, r"EnvConfig\.time_limit\['straight'\] .*got nan"),
    ({"time_limit": {"highway": 10.0}}, r"EnvConfig\.time_limit: unknown scenario\(s\) \['highway'\]"),
    ({"time_limit": 10.0}, r"EnvConfig\.time_limit must be a mapping"),
    ({"reward": {"arrival": NAN}}, r"RewardConfig\.arrival .*got nan"),
    ({"reward": {"control": -INF}}, r"RewardConfig\.control"),
    ({"reward": {"speed_reference": 0.0}}, r"RewardConfig\.speed_reference .*\(0, inf\)"),
    ({"behaviour": {"target_speed": (9.0, 4.0)}}, r"BehaviourRanges\.target_speed .*low <= high.*got \(9\.0, 4\.0\)"),
    ({"behaviour": {"target_speed": (-3.0, 4.0)}}, r"BehaviourRanges\.target_speed .*\[0, inf\)"),
    ({"behaviour": {"time_wanted": (1.0, NAN)}}, r"BehaviourRanges\.time_wanted"),
    ({"behaviour": {"distance_wanted": (2.0, 4.0)}}, r"BehaviourRanges\.distance_wanted .*\[5, inf\)"),
    ({"behaviour": {"comfort_acc_min": (-3.0, 0.0)}}, r"BehaviourRanges\.comfort_acc_min .*\(-inf, 0\)"),
    ({"behaviour": {"politeness": 0.2}}, r"BehaviourRanges\.politeness .*a fixed value v is \(v, v\)"),
    ({"meta_action": {"speed_grid": (-4.5, 0.0, 4.5)}}, r"MetaActionConfig\.speed_grid"),
    ({"meta_action": {"speed_grid": (0.0, INF)}}, r"MetaActionConfig\.speed_grid"),
    ({"meta_action": {"speed_gain": NAN}}, r"MetaActionConfig\.speed_gain"),
    ({"meta_action": {"max_steer": 2.0}}, r"MetaActionConfig\.max_steer .*\(0, pi/2\)"),
    ({"policy_frequency": NAN}, r"EnvConfig\.policy_frequency .*\[1, 200\] Hz"),
    ({"policy_frequency": 1e-6}, r"EnvConfig\.policy_frequency"),  # 1.5e7 substeps per step
    ({"simulation_frequency": INF}, r"EnvConfig\.simulation_frequency .*\[5, 200\] Hz"),
    ({"simulation_frequency": 7.0}, r"EnvConfig\.simulation_frequency must be a whole multiple"),
    ({"arrival_radius": NAN}, r"EnvConfig\.arrival_radius"),
    ({"perception_range": -1.0}, r"EnvConfig\.perception_range .*\(0, inf\)"),
    ({"max_accel": INF}, r"EnvConfig\.max_accel"),
    ({"max_steer": math.pi / 2}, r"EnvConfig\.max_steer .*\(0, pi/2\) rad"),
    ({"image_scale": 0.01}, r"EnvConfig\.image_scale .*\[0\.25, 10\] m/px"),
    ({"image_size": 80.0}, r"EnvConfig\.image_size must be an int in \[8, 1024\] px, got 80\.0"),
    ({"max_vehicles": True}, r"EnvConfig\.max_vehicles must be an int"),
    ({"reward": 3}, r"EnvConfig\.reward must be a RewardConfig"),
])
def test_bad_config_values_raise_at_make(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("holo/MultiScenario-v0", **kwargs)


@pytest.mark.parametrize("kwargs", [
    {"traffic_density": 0},
    {"traffic_density": 10.0},
    {"time_limit": {"straight": 0.2}},  # exactly one step
    {"scenarios": {"merge": 0.0, "straight": 1.0}},
    {"behaviour": {"target_speed": [5, 5], "politeness": (1.0, 1.0)}},
    {"reward": {"arrival": -1.0, "lane": 0.0}},
    {"meta_action": {"speed_grid": [0.0, 9.0]}},
    {"policy_frequency": 10.0, "simulation_frequency": 30.0},
    {"simulation_frequency": np.float64(5.0), "image_size": np.int64(64)},
])
def test_good_edge_values_still_work(kwargs):
    env = gym.make("holo/Straight-v0", **kwargs)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
    assert env.observation_space.contains(obs) and np.isfinite(reward)
    env.close()


def test_sequences_are_normalised_to_tuples():
    config = EnvConfig.from_kwargs(behaviour={"target_speed": [3, 6]}, meta_action={"speed_grid": [0, 5]})
    assert config.behaviour.target_speed == (3.0, 6.0) and config.meta_action.speed_grid == (0.0, 5.0)
    hash(config.behaviour), hash(config.meta_action)


# ---------------------------------------------------------------------------------------- actions
@pytest.fixture(scope="module")
def envs():
    made = {t: gym.make("holo/Straight-v0", action_type=t, traffic_density=0.0)
            for t in ("high", "low", "mppi", "mppi-high", "mppi-low")}
    for env in made.values():
        env.reset(seed=0)
    yield made
    for env in made.values():
        env.close()


BAD_DISCRETE = [1.5, -0.5, 4.9, 2.0, np.float32(2.0), "1", True, np.bool_(True), None, 5, -1, np.int64(7),
                np.array([1, 2]), np.array([[1]]), np.array(1.0), np.array([True]), [1]]


@pytest.mark.parametrize("action", BAD_DISCRETE, ids=repr)
@pytest.mark.parametrize("action_type,wrapper", [("high", "HighLevelAction"), ("mppi-high", "MPPIAction")])
def test_bad_meta_actions_raise(envs, action_type, wrapper, action):
    with pytest.raises(ValueError, match=rf"{wrapper}: expected a meta-action in 0\.\.4 .*got"):
        envs[action_type].step(action)


@pytest.mark.parametrize("action,name", [(1, "IDLE"), (MetaAction.FASTER, "FASTER"), (np.int64(2), "LANE_RIGHT"),
                                         (np.int32(4), "SLOWER"), (np.array(2), "LANE_RIGHT"),
                                         (np.array([0], dtype=np.int8), "LANE_LEFT")], ids=repr)
def test_meta_action_forms_accepted(envs, action, name):
    _, _, _, _, info = envs["high"].step(action)
    assert info["meta_action"] == name


@pytest.mark.parametrize("action", [1, 0.0, None, True, "0", np.array([0, 0]), np.array(0.0)], ids=repr)
def test_vanilla_mppi_accepts_only_zero(envs, action):
    with pytest.raises(ValueError, match=r"MPPIAction: expected 0, the only action of vanilla MPPI's Discrete\(1\)"):
        envs["mppi"].step(action)


BAD_BOX = [0.5, np.zeros(3), np.zeros((1, 2)), [0.1], [0.1, 0.2, 0.3], [[0.1, 0.2]], np.array([np.inf, -np.inf]),
           np.array([np.nan, 0.0]), [np.inf, 0.0], [True, 0.5], np.array([True, False]), ["0.1", "0.2"], None, "ab"]


@pytest.mark.parametrize("action", BAD_BOX, ids=repr)
@pytest.mark.parametrize("action_type,wrapper", [("low", "LowLevelAction"), ("mppi-low", "MPPIAction")])
def test_bad_box_actions_raise(envs, action_type, wrapper, action):
    with pytest.raises(ValueError, match=rf"{wrapper}: expected a finite action of shape \(2,\).*got"):
        envs[action_type].step(action)


@pytest.mark.parametrize("action", [[0.5, -1.0], (0.5, -1), np.array([0.5, -1.0]), np.array([0.5, -1.0], np.float32)],
                         ids=repr)
def test_box_forms_accepted_and_scaled(envs, action):
    _, _, _, _, info = envs["low"].step(action)
    np.testing.assert_allclose(info["action"], [2.5, -np.pi / 3], rtol=1e-6)


def test_finite_out_of_range_low_level_actions_are_clipped(envs):
    _, _, _, _, info = envs["low"].step([3.0, -1e39])  # -1e39 overflows float32: clipped first
    np.testing.assert_allclose(info["action"], [5.0, -np.pi / 3], rtol=1e-6)


def test_mppi_interfaces_accept_what_their_space_holds(envs):
    for action_type, action in (("mppi", 0), ("mppi", np.int64(0)), ("mppi-high", np.array([3])),
                                ("mppi-low", [0.2, 0.0])):
        env = envs[action_type]
        assert env.action_space.contains(env.action_space.sample())
        _, _, _, _, info = env.step(action)
        assert "mppi" in info
