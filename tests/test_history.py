"""``holo_env.history.MotionHistory``: each kinematics row beside its vehicle's recent past."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import holo_env  # noqa: F401  (registers the envs)
from holo_env.history import MotionHistory
from holo_env.meta_actions import MetaAction

W = 7  # features per block


def history_env(frames=3, stride=2, env_id="holo/Intersection-PaperTraffic-v0"):
    return MotionHistory(gym.make(env_id, action_type="high"), frames=frames, stride=stride)


def test_the_first_observation_repeats_its_frame_and_block_0_is_the_envs_own():
    env = history_env()
    obs, _ = env.reset(seed=3)
    plain = gym.make("holo/Intersection-PaperTraffic-v0", action_type="high")
    want, _ = plain.reset(seed=3)
    k = obs["kinematics"]
    assert k.shape == (10, 3 * W) and env.observation_space.contains(obs)
    np.testing.assert_array_equal(k[:, :W], want["kinematics"])
    for j in (1, 2):  # the others' rows: the same state in the same frame
        np.testing.assert_allclose(k[1:, j * W:(j + 1) * W], k[1:, :W], atol=1e-6)
    np.testing.assert_allclose(k[0, W:2 * W], [1, 0, 0, 0, 0, 1, 0], atol=1e-6)  # the ego relative to itself
    for _ in range(4):
        obs, *_ = env.step(int(MetaAction.IDLE))
        want, *_ = plain.step(int(MetaAction.IDLE))
    np.testing.assert_array_equal(obs["kinematics"][:, :W], want["kinematics"])


def test_the_past_blocks_hold_each_vehicles_state_stride_steps_back_in_the_frame_of_now():
    """Block j of a row is its vehicle's state j * stride steps ago, relative to the ego now: checked
    against states recorded step by step; absent rows stay zero in every block."""
    from holo_env.observation import relative_rows
    from holo_env.planning_state import road_users, vehicle_state

    env = history_env(frames=3, stride=2)
    env.reset(seed=5)
    u = env.unwrapped
    past = []
    for _ in range(6):
        obs, _, terminated, truncated, _ = env.step(int(MetaAction.FASTER))
        past.append({v: vehicle_state(v) for v in [u.ego, *road_users(u.road, u.ego)]})
        assert not (terminated or truncated)
    users = road_users(u.road, u.ego)
    ego = vehicle_state(u.ego)
    k = obs["kinematics"]
    rows = [r for r in range(1, 10) if k[r, 0] > 0]
    assert rows, "no vehicle in view: pick another seed"
    for r in rows:  # find each row's vehicle by its current block
        (vehicle,) = [v for v in users if np.allclose(relative_rows(ego, vehicle_state(v)[None], u.config)[0], k[r, :W],
                                                         atol=1e-6)]
        for j in (1, 2):
            want = relative_rows(ego, past[-1 - 2 * j][vehicle][None], u.config)[0]
            np.testing.assert_allclose(k[r, j * W:(j + 1) * W], want, atol=1e-6)
    np.testing.assert_allclose(k[0, 2 * W:3 * W], relative_rows(ego, past[-5][u.ego][None], u.config)[0], atol=1e-6)
    assert not k[[r for r in range(1, 10) if r not in rows]].any()


def test_reset_clears_the_history_and_episodes_repeat_exactly():
    env = history_env()
    first, _ = env.reset(seed=11)
    for _ in range(5):
        env.step(int(MetaAction.SLOWER))
    again, _ = env.reset(seed=11)
    np.testing.assert_array_equal(again["kinematics"], first["kinematics"])
    assert len(env.tracker._past) == 1


def test_one_frame_is_the_env_unchanged_and_bad_sizes_are_refused():
    env = history_env(frames=1)
    obs, _ = env.reset(seed=0)
    assert obs["kinematics"].shape == (10, W)
    for bad in (0, -1, 1.5, True, 101):
        with pytest.raises(ValueError, match="frames"):
            history_env(frames=bad)
        with pytest.raises(ValueError, match="stride"):
            history_env(stride=bad)


def test_a_prior_network_reads_the_history_observation():
    """The paper's network embeds rows of any width: an SB3 DQN on the wrapped env acts in Discrete(5)."""
    from agents.training.train_bc import new_prior

    env = history_env(frames=4)
    model = new_prior(env, 0, 1e-3)
    obs, _ = env.reset(seed=1)
    assert env.action_space.contains(int(model.predict(obs, deterministic=True)[0]))


def test_the_benchmark_feeds_a_history_prior_its_history():
    """``benchmarks.episodes``' Prior tracks the motion of the episode it drives: what the prior reads
    equals MotionHistory's observation of the same episode."""
    from agents.training.train_bc import new_prior
    from benchmarks.episodes import make_policy

    wrapped = MotionHistory(gym.make("holo/Merge-v0"), frames=4)  # the default stride, as the benchmark's
    model = new_prior(MotionHistory(gym.make("holo/Merge-v0", action_type="high"), frames=4), 0, 1e-3)
    seen = []
    real_predict = model.predict
    model.predict = lambda obs, **kw: seen.append(obs["kinematics"]) or real_predict(obs, **kw)
    plain = gym.make("holo/Merge-v0")
    obs, _ = plain.reset(seed=2)
    want = [wrapped.reset(seed=2)[0]["kinematics"]]
    policy = make_policy("Prior", plain, {"prior": model}, None, 0)
    for _ in range(5):
        control = policy(obs)
        obs, *_ = plain.step(control)
        want.append(wrapped.step(control)[0]["kinematics"])
    assert len(seen) == 5 and seen[0].shape == (10, 28)
    for got, expected in zip(seen, want):
        np.testing.assert_allclose(got, expected, atol=1e-6)


def test_holo_mppi_rolls_a_history_prior_out_on_the_real_past_then_its_predictions():
    """The roll-out's first query is the prior on MotionHistory's real observation; later ones see
    the world model's predicted states in the newest blocks; a second episode starts a new history."""
    from agents.holo_mppi import HoloMPPI
    from agents.training.train_bc import new_prior

    wrapped = MotionHistory(gym.make("holo/Roundabout-v0"), frames=4)
    model = new_prior(MotionHistory(gym.make("holo/Roundabout-v0", action_type="high"), frames=4), 0, 1e-3)
    planner = HoloMPPI(model, wrapped.env, num_threads=1)
    queries = []
    egos = []  # the world model's ego at each query

    def prior(obs, deterministic):
        queries.append(obs["kinematics"])
        egos.append(planner.world.ego.copy())
        return np.asarray(1)

    planner._agent_action = prior
    obs, _ = wrapped.reset(seed=4)
    for _ in range(4):
        queries.clear(), egos.clear()
        control = planner.predict(obs, deterministic=False)[0]
        np.testing.assert_allclose(queries[0], obs["kinematics"], atol=1e-5)
        obs, *_ = wrapped.step(control)
    horizon = planner.refiner.mppi_config.horizon
    assert len(queries) == horizon and all(q.shape == (10, 28) for q in queries)
    from holo_env.observation import relative_rows

    config = wrapped.unwrapped.config
    for t in range(2, horizon):  # the ego row's block 1 (2 steps back): its own prediction at t - 2
        np.testing.assert_allclose(queries[t][0, W:2 * W], relative_rows(egos[t], egos[t - 2][None], config)[0],
                                   atol=1e-5)
    assert not np.allclose(egos[horizon - 1], egos[0])  # (the ego moved in the prediction)
    assert len(planner.tracker._past) == 4  # one snapshot per planned step
    obs, _ = wrapped.reset(seed=5)
    queries.clear()
    planner.predict(obs, deterministic=False)
    np.testing.assert_allclose(queries[0], obs["kinematics"], atol=1e-5)
    assert len(planner.tracker._past) == 1
