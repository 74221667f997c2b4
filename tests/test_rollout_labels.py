"""``agents.training.rollout_labels`` (issue 39): a prior's failure retried with every other
meta-action gives labels that the reward chose, exactly replayable; a collection resumes; and
``train_dagger``'s fit weighs a data file's states by its ``weight``."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import DQN

import holo_env
from agents.training.rollout_labels import RolloutLabelConfig, collect, finish, main, retry_failure
from agents.training.train_bc import fit_labels, new_prior
from agents.training.train_dagger import labelled_states

INIT = str(Path(__file__).resolve().parent.parent / "models" / "prior_dagger.zip")
FAILING_SEED = 500_002  # the DAgger prior crashes in this Intersection of the paper profile; LANE_RIGHT 3 steps before does not


@pytest.fixture(scope="module")
def prior():
    torch.set_num_threads(1)
    model = DQN.load(INIT, device="cpu")
    return lambda obs: int(model.predict(obs, deterministic=True)[0])


def drive(env, seed, policy):
    obs, _ = env.reset(seed=seed)
    observations, actions, done = [], [], False
    while not done:
        observations.append(obs)
        actions.append(policy(obs))
        obs, _, terminated, truncated, info = env.step(actions[-1])
        done = terminated or truncated
    return observations, actions, info


def test_a_retried_failure_gives_a_state_and_a_meta_action_that_reach_the_goal(prior):
    env = gym.make(holo_env.scenario_env_id("intersection"), action_type="high", traffic_profile="paper")
    observations, actions, info = drive(env, FAILING_SEED, prior)
    assert not info["is_success"]
    found = retry_failure(env, FAILING_SEED, actions, [o["kinematics"] for o in observations], 10, prior)
    assert found, "no other meta-action saves this episode"
    for step, action in found:
        assert len(actions) - 10 <= step < len(actions) and action != actions[step]
        # the label, executed in a fresh episode at that step, reaches the goal with the prior driving on
        env.reset(seed=FAILING_SEED)
        for taken in actions[:step]:
            env.step(taken)
        assert finish(env, action, prior)[0]
    env.close()


def test_a_replay_that_leaves_the_recorded_episode_is_refused(prior):
    env = gym.make(holo_env.scenario_env_id("intersection"), action_type="high", traffic_profile="paper")
    observations, actions, _ = drive(env, FAILING_SEED, prior)
    recorded = [o["kinematics"] for o in observations]
    recorded[len(actions) - 2] = recorded[len(actions) - 2] + 1.0
    with pytest.raises(RuntimeError, match="not deterministic"):
        retry_failure(env, FAILING_SEED, actions, recorded, 2, prior)
    env.close()


def test_a_collection_resumes_after_the_last_episode_written(tmp_path):
    options = ["--init", INIT, "--out-dir", str(tmp_path / "run"), "--scenarios", "intersection", "--last-steps", "2",
               "--save-every", "1", "--weight", "7"]
    main([*options, "--episodes", "2"])
    first = json.loads((tmp_path / "run" / "status.json").read_text())
    assert first["episodes_done"] == 2 and first["episodes"] == {"intersection": 2}
    main(["--resume", "--out-dir", str(tmp_path / "run"), "--episodes", "3"])
    status = json.loads((tmp_path / "run" / "status.json").read_text())
    assert status["episodes_done"] == 3 and status["episodes"] == {"intersection": 3}
    assert status["failures"]["intersection"] >= first["failures"]["intersection"]
    record = json.loads((tmp_path / "run" / "config.json").read_text())
    assert record["weight"] == 7 and record["episodes"] == 3
    data = tmp_path / "run" / "data" / "iteration_0.npz"
    if status["labelled_states"]["intersection"]:
        states = labelled_states(data)
        assert len(states["label"]) == status["labelled_states"]["intersection"] and np.all(states["weight"] == 7)


def test_a_collection_config_rejects_bad_values():
    with pytest.raises(ValueError, match="scenarios"):
        RolloutLabelConfig(scenarios=("nowhere",))
    with pytest.raises(ValueError, match="weight"):
        RolloutLabelConfig(weight=0.0)
    with pytest.raises(ValueError, match="traffic_profile"):
        RolloutLabelConfig(traffic_profile="rush")


def test_the_fit_weighs_each_state_by_its_weight():
    """Two copies of each state with conflicting labels: the label of weight 1 wins over weight 0.01."""
    env = gym.make("holo/MultiScenario-v0", action_type="high")
    obs, _ = env.reset(seed=0)
    states = {key: np.stack([obs[key]] * 4) for key in obs}
    labels = np.array([1, 4, 1, 4])
    for heavy, weights in ((1, [1.0, 0.01, 1.0, 0.01]), (4, [0.01, 1.0, 0.01, 1.0])):
        model = new_prior(env, 0, 1e-3)
        optimiser = torch.optim.Adam(model.policy.q_net.parameters(), lr=1e-3)
        fit_labels(model, states, labels, 60, 4, optimiser, torch.Generator().manual_seed(0), weights=np.array(weights))
        assert int(model.predict(obs, deterministic=True)[0]) == heavy
    env.close()


def test_collect_refuses_a_missing_init(tmp_path):
    from agents.model_files import ModelError

    with pytest.raises(ModelError):
        collect(RolloutLabelConfig(init=str(tmp_path / "none.zip"), out_dir=str(tmp_path / "run"), episodes=1))
