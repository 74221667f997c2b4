"""The held-out scenario types: contract, determinism, solvability and their isolation from the four."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import holo_env
from holo_env.config import DEFAULT_TIME_LIMITS, UNSEEN_SCENARIOS, UNSEEN_TIME_LIMITS, EnvConfig

TYPE_IDS = {scenarios[0]: env_id for env_id, scenarios in holo_env.UNSEEN_ENV_IDS.items() if len(scenarios) == 1}
MANOEUVRES = {
    "tjunction": {"minor_left", "minor_right", "major_left"},
    "exit": {"exit_2_changes", "exit_3_changes", "exit_4_changes"},
    "lane_drop": {"zip_left", "zip_right"},
}
LAYOUT_KEYS = {"tjunction": ("stem", "access_length"), "exit": ("lanes", "deceleration_length"),
               "lane_drop": ("lanes", "side", "drop", "closure")}


def test_every_type_has_an_id_and_none_is_in_the_default_draw():
    assert set(TYPE_IDS) == set(UNSEEN_SCENARIOS) == set(MANOEUVRES)
    assert not set(UNSEEN_SCENARIOS) & set(holo_env.SCENARIOS)
    assert EnvConfig().scenarios == holo_env.SCENARIOS
    assert set(holo_env.UNSEEN_ENV_IDS) == {"holo/Unseen-v0", "holo/TJunction-v0", "holo/Exit-v0", "holo/LaneDrop-v0"}


@pytest.mark.parametrize("env_id", list(holo_env.UNSEEN_ENV_IDS))
def test_check_env_and_the_step_contract(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert info["scenario"] in UNSEEN_SCENARIOS and info["manoeuvre"] in MANOEUVRES[info["scenario"]]
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
        assert {"is_success", "crashed", "offroad", "reward_terms"} <= set(info)
        if terminated or truncated:
            break
    assert env.unwrapped.max_steps == round(UNSEEN_TIME_LIMITS[info["scenario"]] * env.unwrapped.config.policy_frequency)
    env.close()


def _trace(env_id: str, seed: int, **kwargs) -> list:
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [obs, env.unwrapped.goal.copy(), [v.position.copy() for v in env.unwrapped.road.vehicles]]
    for _ in range(15):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform([-2.0, -0.05], [2.0, 0.05]).astype(np.float32))
        trace += [obs, reward]
        if terminated or truncated:
            break
    env.close()
    return trace


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return np.array_equal(a, b)


@pytest.mark.parametrize("profile", ["default", "paper"])
@pytest.mark.parametrize("env_id", list(TYPE_IDS.values()))
def test_determinism_by_seed(env_id, profile):
    assert _same(_trace(env_id, 3, traffic_profile=profile), _trace(env_id, 3, traffic_profile=profile))
    assert not _same(_trace(env_id, 3, traffic_profile=profile), _trace(env_id, 4, traffic_profile=profile))


@pytest.mark.parametrize("name", list(TYPE_IDS))
def test_randomisation_and_the_lane_graph_connects_start_to_goal(name):
    """Over 40 seeds every manoeuvre and layout parameter varies, the goal lies on its lane's centre-line,
    and the lane graph leads from the ego's lane to the goal's (successors and crossable lane changes)."""
    env = gym.make(TYPE_IDS[name])
    manoeuvres, layouts, counts, goals, speeds = set(), {k: set() for k in LAYOUT_KEYS[name]}, set(), [], []
    for seed in range(40):
        _, info = env.reset(seed=seed)
        u = env.unwrapped
        manoeuvres.add(info["manoeuvre"])
        for key in layouts:
            layouts[key].add(u._scenario.layout[key])
        counts.add(len(u.road.vehicles))
        goals.append(u.goal.copy())
        speeds.append(u.ego.speed)
        graph = u.lane_graph
        goal_lane = u._scenario.goal_region[0]
        assert abs(graph.project_on_lane(u.goal[None], goal_lane).d[0]) < 0.05
        assert graph.on_road(u.goal[None])[0] and graph.on_road(u.ego.position[None])[0]
        ego_lane = graph.lane_number[u.ego.lane_index]
        assert np.isfinite(graph.lane_changes_to(goal_lane)[ego_lane]), (seed, u.ego.lane_index, graph.lane_ids[goal_lane])
    env.close()
    assert manoeuvres == MANOEUVRES[name]
    assert all(len(values) >= 2 for values in layouts.values()), layouts
    assert len(counts) >= 3 and np.std(speeds) > 0.5
    assert np.std(np.asarray(goals), axis=0).max() > 1.0


def test_lane_drop_ends_the_lane_and_exit_needs_the_deceleration_lane():
    """The ego's lane ends (obstacles at its end) before the goal, which lies in another lane; the
    ramp is reached only through the deceleration lane, itself reached by lane changes."""
    env = gym.make(TYPE_IDS["lane_drop"])
    for seed in range(4):
        env.reset(seed=seed)
        u = env.unwrapped
        graph, drop = u.lane_graph, u._scenario.layout["drop"]
        ending, goal_lane = graph.lane_number[u.ego.lane_index], u._scenario.goal_region[0]
        assert graph.lengths[ending] == pytest.approx(drop)
        assert graph.project_on_lane(u.goal[None], goal_lane).s[0] > drop
        assert goal_lane != ending and graph.lane_changes_to(goal_lane)[ending] >= 1
        assert max(o.position[0] for o in u.road.objects) == pytest.approx(drop)  # the barrier or the works zone
    env = gym.make(TYPE_IDS["exit"])
    env.reset(seed=0)
    u = env.unwrapped
    graph, layout = u.lane_graph, u._scenario.layout
    goal_lane = u._scenario.goal_region[0]
    assert graph.lane_changes_to(goal_lane)[graph.lane_number[u.ego.lane_index]] == layout["lane_changes"] >= 2


@pytest.mark.parametrize("name", list(TYPE_IDS))
def test_the_expert_reaches_the_goal_on_an_empty_road(name):
    """One episode per manoeuvre, no traffic (the lane drop keeps its obstacles)."""
    from agents.training.expert import TrafficAwareExpert

    env = gym.make(TYPE_IDS[name], traffic_density=0.0)
    u = env.unwrapped
    todo = set(MANOEUVRES[name])
    for seed in range(100):
        _, info = env.reset(seed=seed)
        if info["manoeuvre"] not in todo:
            continue
        todo.discard(info["manoeuvre"])
        expert = TrafficAwareExpert(env)
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(u.meta_action_control(expert()))
            done = terminated or truncated
        assert info["is_success"], (seed, info["manoeuvre"], u._scenario.layout, info)
        if not todo:
            break
    assert not todo
    env.close()


def test_the_default_draw_never_gives_a_new_type_and_unseen_draws_each():
    for env_id in ("holo/MultiScenario-v0", "holo/MultiScenario-PaperTraffic-v0"):
        env = gym.make(env_id)
        drawn = {env.reset(seed=s)[1]["scenario"] for s in range(60)}
        assert drawn == set(holo_env.SCENARIOS)
        assert env.unwrapped.config.scenarios == holo_env.SCENARIOS
    env = gym.make("holo/Unseen-v0")
    drawn = [env.reset(seed=s)[1]["scenario"] for s in range(30)]
    assert set(drawn) == set(UNSEEN_SCENARIOS)
    assert env.unwrapped.config.time_limit.keys() >= set(UNSEEN_SCENARIOS)


def test_time_limits_join_only_the_configs_that_draw_a_new_type():
    assert EnvConfig().time_limit == DEFAULT_TIME_LIMITS  # the four's configs as before
    assert EnvConfig(traffic_profile="paper").time_limit.keys() == DEFAULT_TIME_LIMITS.keys()
    config = EnvConfig.from_kwargs(scenarios="exit")
    assert config.time_limit == {**DEFAULT_TIME_LIMITS, "exit": UNSEEN_TIME_LIMITS["exit"]}
    assert EnvConfig.from_kwargs(scenarios="exit", time_limit={"exit": 10.0}).time_limit["exit"] == 10.0
    paper = EnvConfig.from_kwargs(config, traffic_profile="paper")
    assert paper.time_limit["exit"] == UNSEEN_TIME_LIMITS["exit"] and paper.time_limit == paper.profile_time_limits()
    with pytest.raises(ValueError, match=r"unknown or empty \['highway'\]; valid names are .*'lane_drop'"):
        EnvConfig.from_kwargs(scenarios="highway")


def test_run_episodes_returns_one_record_per_episode_on_the_seed_scheme():
    from benchmarks.episodes import episode_seed
    from benchmarks.unseen import UNSEEN_SEED, markdown_table, run_episodes

    brake = lambda env: (lambda obs: np.array([-5.0, 0.0]))  # noqa: E731  (stops: the episode times out)
    records = run_episodes(brake, ["holo/LaneDrop-v0", "holo/Exit-v0"], episodes=2, seed=UNSEEN_SEED,
                           env_kwargs={"time_limit": {"lane_drop": 1.0, "exit": 1.0}})
    assert [(r["env_id"], r["episode"], r["seed"]) for r in records] == [
        ("holo/LaneDrop-v0", 0, UNSEEN_SEED), ("holo/LaneDrop-v0", 1, UNSEEN_SEED + 1),
        ("holo/Exit-v0", 0, episode_seed(UNSEEN_SEED, 1, 0)), ("holo/Exit-v0", 1, UNSEEN_SEED + 1001)]
    assert all(r["timeout"] and not r["success"] and r["steps"] == 5 for r in records)
    assert "| lane_drop | 2 | 0.0 | 0 | 0 | 2 |" in markdown_table(records)
    with pytest.raises(ValueError, match=r"episodes must be in \[1, 1000\]"):
        run_episodes(brake, ["holo/Exit-v0"], episodes=0)


def test_forcing_a_held_out_type_on_an_env_that_does_not_draw_it_is_refused_at_reset():
    env = gym.make("holo/MultiScenario-v0")
    with pytest.raises(ValueError, match="no time limit for 'exit'"):
        env.reset(seed=0, options={"scenario": "exit"})
    env.close()


def test_tabulate_keeps_the_last_record_of_an_episode_and_pairs_the_setups():
    from benchmarks.unseen import tabulate

    def record(method, episode, success, setup=None, detail=""):
        return {"method": method, **({"setup": setup} if setup else {}), "model": "models/p.zip",
                "env_id": "holo/Exit-v0", "scenario": "exit", "manoeuvre": "exit_2_changes", "episode": episode,
                "seed": 700000 + episode, "success": success, "crashed": not success, "offroad": False,
                "timeout": False, "detail": detail}

    old = [record("Prior", 0, False), record("Prior", 1, True)]
    rerun = [record("Prior", 0, False, detail="crossing / side")]
    planners = [record(m, e, ok, "ours") for m, oks in (("MPPI", (False, True)), ("HOLO-MPPI", (True, True)))
                for e, ok in enumerate(oks)]
    text = tabulate(old + rerun + planners)
    assert "| Prior | p.zip | 50.0 | **50.0** | 1 / 0 / 0 |" in text  # 2 episodes, not 3
    assert "crash: crossing / side 1" in text
    assert "## HOLO-MPPI - MPPI, setup 'ours'" in text and "| exit | 2 | 1 / 1 | 50.0 | 100.0 | +50.0 |" in text
