import gymnasium as gym
import numpy as np
import pytest
import torch

from agents import GoalSearchPolicy
from holo_env import MetaAction, meta_action_control
from holo_env.meta_actions import MetaActionConfig, target_acceleration

from conftest import SCENARIO_IDS, place_ego


@pytest.mark.parametrize("name", list(SCENARIO_IDS))
def test_g_is_bounded_and_finite_on_random_states(make_env, name):
    env = make_env(SCENARIO_IDS[name])
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    rng = np.random.default_rng(0)
    lo, hi = graph.bounds
    n = 2000
    speed = np.concatenate([rng.uniform(-5, 15, n - 400), rng.uniform(-1e-3, 1e-3, 200), np.zeros(200)])
    states = np.stack([rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n),
                       rng.uniform(-np.pi, np.pi, n), speed], -1)
    for h in MetaAction:
        u = meta_action_control(graph, states, np.full(n, int(h)))
        assert u.shape == (n, 2) and np.all(np.isfinite(u))
        assert np.all(np.abs(u[:, 0]) <= 5.0) and np.all(np.abs(u[:, 1]) <= np.pi / 3 + 1e-12)


@pytest.mark.parametrize("speed,action,expected_target", [
    (4.4, MetaAction.FASTER, 9.0), (8.8, MetaAction.IDLE, 9.0), (2.0, MetaAction.IDLE, 0.0),
    (2.3, MetaAction.IDLE, 4.5), (0.1, MetaAction.SLOWER, 0.0), (9.5, MetaAction.FASTER, 9.0),
    (6.0, MetaAction.SLOWER, 0.0), (-1.0, MetaAction.FASTER, 4.5), (3.0, MetaAction.LANE_LEFT, 4.5),
])
def test_speed_targets_on_the_grid(speed, action, expected_target):
    a = target_acceleration(np.array([speed]), np.array([int(action)]))[0]
    assert a == pytest.approx(np.clip((expected_target - speed) / 0.6, -5, 5))


def test_max_speedup_bounds_the_acceleration_and_leaves_the_braking():
    """FASTER from 4.4 m/s asks (9 - 4.4) / 0.6 = 7.7, clipped at a_max = 5, or at max_speedup 1.5;
    SLOWER from 6 m/s still brakes at -a_max."""
    soft = MetaActionConfig(max_speedup=1.5)
    speed, actions = np.array([4.4, 6.0, 8.5]), np.array([int(MetaAction.FASTER), int(MetaAction.SLOWER),
                                                          int(MetaAction.IDLE)])
    np.testing.assert_allclose(target_acceleration(speed, actions), [5.0, -5.0, 0.5 / 0.6])
    np.testing.assert_allclose(target_acceleration(speed, actions, soft), [1.5, -5.0, 0.5 / 0.6])
    with pytest.raises(ValueError, match="max_speedup"):
        MetaActionConfig(max_speedup=0.0)


def test_repeated_lane_left_reaches_the_adjacent_lane_and_stops_at_the_edge(make_env):
    env = make_env("holo/Straight-v0", action_type="high", traffic_density=0.0)
    env.reset(seed=0)
    u = env.unwrapped
    place_ego(env, [30.0, 4.0], 0.0, 8.0)  # lane 1 of at least 2
    for _ in range(20):
        env.step(MetaAction.LANE_LEFT)
    proj = u.lane_graph.project(u.ego.position[None], np.array([u.ego.heading]))
    assert u.lane_graph.lane_ids[proj.lane[0]] == ("a", "b", 0) and abs(proj.d[0]) < 0.5
    for _ in range(15):  # no lane left of lane 0: keep it, stay on the road
        _, _, terminated, _, info = env.step(MetaAction.LANE_LEFT)
        assert not terminated
    proj = u.lane_graph.project(u.ego.position[None], np.array([u.ego.heading]))
    assert proj.lane[0] == 0 and abs(proj.d[0]) < 0.2


def test_branch_choices_at_the_intersection(make_env):
    env = make_env("holo/Intersection-v0")
    env.reset(seed=0)
    g = env.unwrapped.lane_graph
    n = g.lane_number
    straight, left, right = n[("ir0", "il2", 0)], n[("ir0", "il1", 0)], n[("ir0", "il3", 0)]
    assert (g.left_choice[straight], g.right_choice[straight]) == (left, right)
    assert (g.left_choice[left], g.right_choice[left]) == (left, straight)
    assert (g.left_choice[right], g.right_choice[right]) == (straight, right)
    approach = n[("o0", "ir0", 0)]
    assert g.left_choice[approach] == approach == g.right_choice[approach]


def test_g_is_markov(make_env):
    a = make_env("holo/Roundabout-v0")
    b = make_env("holo/Roundabout-v0")
    a.reset(seed=4)
    b.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(6):  # different histories ...
        a.step(np.array([1.0, 0.02], dtype=np.float32))
        b.step(rng.uniform([-3, -0.1], [3, 0.1]).astype(np.float32))
    state = a.unwrapped.ego_state()
    place_ego(b, state[:2], state[2], state[3])  # ... the same state
    for h in MetaAction:
        np.testing.assert_array_equal(a.unwrapped.meta_action_control(int(h)), b.unwrapped.meta_action_control(int(h)))


def test_g_numpy_and_torch_agree(make_env):
    env = make_env("holo/Intersection-v0")
    env.reset(seed=1)
    graph = env.unwrapped.lane_graph
    rng = np.random.default_rng(1)
    lanes = rng.integers(graph.num_lanes, size=300)
    xy = graph.position(lanes, rng.uniform(0, 50, 300), rng.uniform(-1.5, 1.5, 300))
    heading = graph.lane_heading(lanes, rng.uniform(0, 50, 300)) + rng.normal(0, 0.2, 300)
    states = np.concatenate([xy, heading[:, None], rng.uniform(0, 10, (300, 1))], -1)
    actions = rng.integers(5, size=300)
    u_np = meta_action_control(graph, states, actions)
    u_t = meta_action_control(graph, torch.as_tensor(states), torch.as_tensor(actions))
    np.testing.assert_allclose(u_t.numpy(), u_np, atol=1e-9)


def test_g_rejects_bad_input(make_env):
    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    graph = env.unwrapped.lane_graph
    with pytest.raises(ValueError, match=r"states must have shape \(B, 4\)"):
        meta_action_control(graph, np.zeros((3, 3)), np.zeros(3, int))
    with pytest.raises(ValueError, match="meta-actions must be integers in 0..4"):
        meta_action_control(graph, np.zeros((2, 4)), np.array([1, 7]))
    with pytest.raises(ValueError, match="meta-actions must be integers"):
        meta_action_control(graph, np.zeros((2, 4)), np.array([1.0, 3.7]))
    with pytest.raises(ValueError, match="states must be finite"):
        meta_action_control(graph, np.full((1, 4), np.nan), np.array([1]))
    with pytest.raises(ValueError, match="expected a meta-action in 0..4"):
        env.unwrapped.meta_action_control(5)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIO_IDS))
def test_meta_actions_can_reach_every_goal(name):
    """The scripted goal search (meta-actions only, empty roads) succeeds in >= 95% of episodes."""
    env = gym.make(SCENARIO_IDS[name], action_type="high", traffic_density=0.0)
    policy = GoalSearchPolicy(env)
    episodes, successes, manoeuvres = 20, 0, set()
    for seed in range(episodes):
        _, info = env.reset(seed=1000 + seed)
        manoeuvres.add(info["manoeuvre"])
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(policy())
        successes += info["is_success"]
    env.close()
    assert successes >= 0.95 * episodes, f"{name}: {successes}/{episodes}"
    assert len(manoeuvres) >= 2
