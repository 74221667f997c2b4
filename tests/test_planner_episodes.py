"""A planner reused across episodes starts each one afresh, and seeded episodes replay exactly."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agents.holo_mppi import HoloMPPI
from holo_env import ENV_IDS
from agents.planning.mppi import MPPIConfig


def _record_previous(planner):
    """Wrap the solver so that each call's ``last_control`` (the previous plan's first) is recorded."""
    seen = []
    solve = planner.refiner.solver.solve

    def spy(*args, last_control=None, **kwargs):
        seen.append(last_control)
        return solve(*args, last_control=last_control, **kwargs)

    planner.refiner.solver.solve = spy
    return seen


@pytest.mark.parametrize("how", ["env_reset", "episode_start"])
def test_holo_mppi_forgets_the_previous_plan_at_an_episode_start(make_env, how):
    env = make_env("holo/Straight-v0")
    planner = HoloMPPI(lambda obs: 1, env, prior_type="high",
                       mppi_config=MPPIConfig(samples=64))
    seen = _record_previous(planner)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        action, _ = planner.predict(obs, episode_start=np.array([False]))
        obs, *_ = env.step(action)
    assert seen[0] is None and all(p is not None for p in seen[1:])
    if how == "env_reset":
        obs, _ = env.reset(seed=1)
        planner.predict(obs)
    else:  # SB3's convention: the caller says a new episode starts
        planner.predict(obs, episode_start=np.array([True]))
    assert seen[-1] is None


def _actions(env, seed, steps=6):
    env.reset(seed=seed)
    actions = []
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(0)
        actions.append(info["action"])
        if terminated or truncated:
            break
    return np.array(actions)


def test_mppi_env_is_reproducible_from_the_reset_seed():
    env = gym.make("holo/Merge-v0", action_type="mppi")
    first = _actions(env, seed=7)
    _actions(env, seed=8)  # an episode in between must not change the next one
    np.testing.assert_array_equal(_actions(env, seed=7), first)
    env.close()


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version")
@pytest.mark.parametrize("action_type", ["mppi", "mppi-high", "mppi-low"])
@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_check_env_passes_for_the_mppi_interfaces(env_id, action_type):
    env = gym.make(env_id, action_type=action_type)
    check_env(env, skip_render_check=True)
    env.close()


def test_the_planner_plans_on_a_logged_state_as_on_the_live_env(make_env):
    """``PlanningState`` carries all the planner reads: a state kept from step 0 plans, later and
    on a fresh planner, exactly what the live env planned."""
    import copy

    from agents.planning.mppi_policy import MPPIRefiner

    env = make_env("holo/Intersection-v0")
    env.reset(seed=5)
    live = MPPIRefiner(env, "high", mppi_config=MPPIConfig(samples=200), seed=3)
    logged = copy.deepcopy(live.observe())  # with the neighbours' paths that the setup's cost reads
    live.start_step()
    action = live(1)
    for _ in range(4):
        env.step(action)
    replay = MPPIRefiner(env, "high", mppi_config=MPPIConfig(samples=200), seed=3)
    replay.solver.generator.manual_seed(5 + 3)  # the live planner was reseeded by the env's reset seed + its own
    np.testing.assert_array_equal(replay.plan(replay.prior(1, logged), logged), action)


def test_a_planning_state_rejects_malformed_arrays(make_env):
    from holo_env import PlanningState

    env = make_env("holo/Straight-v0")
    env.reset(seed=0)
    state = env.unwrapped.planning_state()
    with pytest.raises(ValueError, match="PlanningState.ego"):
        PlanningState(np.array([0.0, 0.0, np.nan, 1.0]), state.neighbours, state.sizes, state.goal, state.lane_graph)
    with pytest.raises(ValueError, match="neighbours must be"):
        PlanningState(state.ego, np.zeros((2, 3)), np.zeros((2, 2)), state.goal, state.lane_graph)
