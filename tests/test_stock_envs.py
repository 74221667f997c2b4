"""The planner on highway-env's own envs: the lane graph of their networks, the observed planning state,
``wrappers.MPPIWrapper`` and its composition with Gymnasium's and SB3's wrappers."""

from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401 (registers the stock IDs)
import numpy as np
import pytest
from gymnasium.wrappers import RecordEpisodeStatistics, TimeLimit

from agents.training.train_highway_dqn import STOCK_ENVS, make_stock_env
from holo_env.stock_view import GOAL_AHEAD, StockEnvView
from wrappers.stock import MPPIWrapper, discrete_controls, speed_scaled

warnings.filterwarnings("ignore", module="highway_env")


@pytest.mark.parametrize("env_id", STOCK_ENVS)
def test_the_lane_graph_of_a_stock_network_puts_the_ego_on_highway_envs_lane(env_id):
    env = make_stock_env(env_id)
    env.reset(seed=3)
    u = env.unwrapped
    view = StockEnvView(env)
    view.new_episode(3)
    graph, network = view.lane_graph, u.road.network
    rng = np.random.default_rng(0)
    lanes = list(network.lanes_dict().items())
    points, headings, expected = [], [], []
    for _ in range(200):  # a random pose on a random lane, within its surface, heading near the lane's
        index, lane = lanes[rng.integers(len(lanes))]
        s = rng.uniform(0, lane.length)
        d = rng.uniform(-0.45, 0.45) * lane.width_at(s)
        points.append(lane.position(s, d))
        headings.append(lane.heading_at(s) + rng.normal(0, 0.1))
        expected.append(network.get_closest_lane_index(points[-1], headings[-1]))
    ours = graph.project(np.array(points), np.array(headings)).lane
    touching = 0
    for point, heading, theirs, mine in zip(points, headings, expected, ours):
        mine = graph.lane_ids[int(mine)]
        if mine == theirs:
            continue
        # the only other answer: where the two lanes touch (a seam, a merge, a fork), on both surfaces
        for index in (mine, theirs):
            lane = network.get_lane(index)
            along, across = lane.local_coordinates(point)
            assert -2.0 < along < lane.length + 2.0 and abs(across) < 0.5 * lane.width_at(along) + 0.5, \
                (env_id, point, mine, theirs)
        touching += 1
    assert touching <= 4  # of 200 (measured: 0, 0, 1, 0 and 3 for the five envs)


@pytest.mark.parametrize("env_id", STOCK_ENVS)
def test_the_planning_state_of_a_stock_env_is_what_a_car_observes(env_id):
    env = make_stock_env(env_id)
    env.reset(seed=1)
    view = StockEnvView(env)
    view.new_episode(1)
    state = view.planning_state()
    u = env.unwrapped
    others = [v for v in u.road.vehicles if v is not u.vehicle] + [o for o in u.road.objects if o.solid]
    assert state.neighbours.shape == (len(others), 4) and state.sizes.shape == (len(others), 2)
    assert state.neighbour_paths is None  # the planner predicts them from the poses
    np.testing.assert_allclose(state.ego[:2], u.vehicle.position)
    if view.has_destination:  # the ego's own route: its goal is the end of the route's last lane
        assert env_id in ("roundabout-v0", "intersection-v0")
    else:  # "keep going": a point on the road GOAL_AHEAD along it (on a bend, nearer in a straight line)
        assert state.lane_graph.on_road(state.goal[None])[0]
        distance = np.hypot(*(state.goal - state.ego[:2]))
        assert 30.0 < distance <= GOAL_AHEAD + 1e-6
        if env_id == "highway-fast-v0":  # a straight road
            assert distance == pytest.approx(GOAL_AHEAD, abs=1.0)


def test_a_scrambled_route_of_another_driver_leaves_the_planning_state_unchanged():
    env = make_stock_env("intersection-v0")
    env.reset(seed=2)
    view = StockEnvView(env)
    view.new_episode(2)
    before = view.planning_state()
    u = env.unwrapped
    for v in u.road.vehicles:
        if v is not u.vehicle:
            v.route, v.target_speed = list(reversed(v.route or [])), 0.0
    after = view.planning_state()
    np.testing.assert_allclose(after.neighbours, before.neighbours)
    np.testing.assert_allclose(after.goal, before.goal)


def test_the_wrapper_refuses_an_env_that_is_not_highway_envs():
    with pytest.raises(TypeError, match="expected a highway-env env"):
        MPPIWrapper(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="action must be one of"):
        MPPIWrapper(make_stock_env("highway-fast-v0"), action="mpc")
    racetrack = gym.make("racetrack-v0")  # its stock action is a continuous steering angle
    with pytest.raises(ValueError, match="takes the env's own discrete action"):
        MPPIWrapper(racetrack, action="high")


def test_step_before_reset_and_a_bad_action_are_refused():
    env = MPPIWrapper(make_stock_env("highway-fast-v0"), action="high")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="MPPIWrapper"):
        env.step(7)
    with pytest.raises(ValueError, match="MPPIWrapper"):
        env.step(1.5)


def test_the_wrapper_drives_the_ego_with_planned_controls_at_5_hz():
    env = MPPIWrapper(make_stock_env("highway-fast-v0"), action="high")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    u = env.unwrapped
    ego = u.vehicle
    from highway_env.vehicle.controller import MDPVehicle

    assert isinstance(ego, MDPVehicle) and type(ego).__name__ == "PlannedMDPVehicle"
    obs, reward, terminated, truncated, info = env.step(3)  # FASTER
    # highway-fast-v0: 1 Hz agent steps, 5 Hz simulation: one plan per simulation step
    assert info["mppi"]["plans"] == 5 and info["mppi"]["plan_time_s"] > 0
    assert isinstance(ego.action, dict) and set(ego.action) == {"acceleration", "steering"}
    assert ego.target_lane_index == ego.lane_index  # the stock reward's lane reads what the ego does
    assert env.observation_space.contains(obs) and np.isfinite(reward)


def test_an_intersection_meta_action_is_read_by_its_name():
    env = MPPIWrapper(make_stock_env("intersection-v0"), action="high")
    env.reset(seed=0)
    assert env.action_space == gym.spaces.Discrete(3)  # 0 SLOWER, 1 IDLE, 2 FASTER
    assert env._agent_prior(0) == 4 and env._agent_prior(1) == 1 and env._agent_prior(2) == 3
    assert env.view.config.meta_action.speed_grid == (0.0, 4.5, 9.0)


def test_the_meta_mode_gives_our_prior_our_observation_and_the_env_its_action_of_the_same_name():
    from stable_baselines3 import DQN

    from holo_env.bev import EGO
    from holo_env.meta_actions import MetaAction

    env = MPPIWrapper(make_stock_env("intersection-v0"), action="meta")
    obs, info = env.reset(seed=2)
    assert env.action_space == gym.spaces.Discrete(5) and env.observation_space.contains(obs)
    assert info["env_observation"].shape == env.env.observation_space.shape  # the env's own, kept
    ego = env.unwrapped.vehicle
    assert obs["kinematics"][0, 3] == pytest.approx(ego.speed / 20.0)  # row 0: the ego, v / speed_scale
    goal, _ = env.view.goal(env.view.lane_graph, np.r_[ego.position, ego.heading, ego.speed])
    heading = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    assert obs["goal"][0] == pytest.approx(heading @ (goal - ego.position) / 100.0, abs=1e-5)  # the route's end
    assert obs["image"][0, 40, 40] == EGO  # the ego at the centre of its bird's-eye view
    names = env.view.env.action_type.actions_indexes  # intersection-v0: SLOWER, IDLE, FASTER
    assert env._env_action(int(MetaAction.FASTER)) == names["FASTER"]
    assert env._env_action(int(MetaAction.LANE_LEFT)) == names["IDLE"]  # no lane change here: IDLE
    assert env._agent_prior(int(MetaAction.SLOWER)) == MetaAction.SLOWER
    with pytest.raises(ValueError, match="meta-action"):
        env.step(5)
    prior = DQN.load(Path(__file__).resolve().parents[1] / "models" / "prior_dagger.zip", device="cpu")
    obs, reward, terminated, truncated, info = env.step(int(prior.predict(obs, deterministic=True)[0]))
    assert env.observation_space.contains(obs) and info["mppi"]["plans"] == 5 and np.isfinite(reward)


def test_a_discrete_steering_action_is_the_control_it_stands_for():
    env = MPPIWrapper(make_stock_env("racetrack-v0"), action="high")
    env.reset(seed=0)
    grid = discrete_controls(env.unwrapped.action_type)
    assert grid.shape == (5, 1)
    np.testing.assert_allclose(env._agent_prior(2), [0.0, 0.0], atol=1e-6)  # the middle: straight on
    left, right = env._agent_prior(0), env._agent_prior(4)
    assert left[1] == pytest.approx(-right[1]) and left[1] < 0
    vanilla = MPPIWrapper(make_stock_env("racetrack-v0"), action="none")
    assert vanilla._env_action(0) == 2  # what the env's own action type is given: its straight-on index


def test_speed_scaling_leaves_the_paper_speeds_alone_and_scales_highway_speeds():
    from agents.planning.setup import resolve_setup

    ours = resolve_setup("ours")
    assert speed_scaled(ours, 9.0) is ours and speed_scaled(ours, 5.0) is ours
    fast = speed_scaled(ours, 30.0)
    assert fast.mppi.noise_std[1] == pytest.approx(ours.mppi.noise_std[1] * 0.3, rel=1e-4)
    assert fast.cost.w_speed == pytest.approx(ours.cost.w_speed * 0.09, rel=1e-4)


def test_the_wrapper_composes_with_gymnasium_and_sb3_wrappers():
    from stable_baselines3.common.vec_env import DummyVecEnv

    inside = MPPIWrapper(RecordEpisodeStatistics(TimeLimit(make_stock_env("highway-fast-v0"), 3)), action="none")
    outside = RecordEpisodeStatistics(TimeLimit(MPPIWrapper(make_stock_env("highway-fast-v0"), action="low"), 3))
    for env, action in ((inside, 0), (outside, np.zeros(2, np.float32))):
        env.reset(seed=0)
        for _ in range(3):
            _, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert terminated or truncated
        assert "episode" in info  # RecordEpisodeStatistics saw the episode end
    vec = DummyVecEnv([lambda: MPPIWrapper(make_stock_env("highway-fast-v0"), action="high")])
    obs = vec.reset()
    obs, rewards, dones, infos = vec.step(np.array([1]))
    assert obs.shape[0] == 1 and np.isfinite(rewards).all() and "mppi" in infos[0]


def test_a_new_episode_gets_a_new_lane_graph_and_a_reseeded_planner():
    env = MPPIWrapper(make_stock_env("highway-fast-v0"), action="none")
    env.reset(seed=0)
    first = env.view.lane_graph
    a = [env.step(0)[4]["speed"] for _ in range(2)]
    env.reset(seed=0)
    assert env.view.lane_graph is not first  # highway-env builds a new road at every reset
    b = [env.step(0)[4]["speed"] for _ in range(2)]
    np.testing.assert_allclose(a, b, atol=1e-6)  # same seed, same episode
