"""Labels that the reward chose: one step of rollout policy iteration on a prior's own failures
(``python -m agents.training.rollout_labels --help``; docs/training.md#labels-from-roll-outs).

Rollout classification policy iteration (Lagoudakis & Parr 2003): the improved policy takes at a
state the meta-action whose Monte-Carlo value ``Q^pi(s, a)`` (take ``a``, then follow ``pi``) is
best, and a classifier is fitted to those choices. Here ``pi`` is the prior (greedy) and the
simulator is highway-env itself: an env copy (``copy.deepcopy``, RNG included) continues from any
state exactly, so one roll-out per meta-action gives ``Q^pi`` of that episode.

Why on failures only, and near their end: the DAgger data already labels the prior's states with
the expert's choice; what a reward can add is where that choice was not enough. Each episode the
prior fails (crash, off-road, time-out), the last ``--last-steps`` decisions are tried again with
every other meta-action, the prior driving on from there; where one of them reaches the goal, that
state is labelled with it (the highest return among those that succeed). Roll-outs from late states
are short, so the cost is a few seconds per failure rather than per state.

The labelled states are written as a DAgger data file (``data/iteration_0.npz``: ``kinematics``,
``image``, ``goal``, ``label`` and a per-state ``weight``, ``--weight``), so ``train_dagger
--extra-data RUN_DIR`` fits them beside the expert's labels; ``status.json`` counts the failures
and the corrections per scenario. ``--resume`` continues after the last episode written (the file
is rewritten every ``--save-every`` episodes).
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import holo_env
from agents.training.cli import add_config_options, config_or_usage_error, parse_resumable
from agents.training.state_files import claim_folder, remove_stale_temporaries, write_atomically, write_json_atomically
from holo_env.meta_actions import MetaAction
from holo_env.validation import check_int, check_real

OBSERVATION_KEYS = ("kinematics", "image", "goal")


@dataclass
class RolloutLabelConfig:
    """One collection of roll-out labels (``python -m agents.training.rollout_labels --help``)."""

    init: str = "models/prior_dagger.zip"  # the prior pi whose failures are retried (a DAgger / DQN zip)
    out_dir: str = "runs/rollout_labels"  # data/iteration_0.npz, status.json, config.json
    seed: int = 0  # the episodes' seeds (episode_seed)
    episodes: int = 300  # episodes the prior drives, cycling through --scenarios
    scenarios: tuple[str, ...] = ("roundabout", "intersection", "merge", "straight")  # one named twice: 2x the episodes
    traffic_profile: str = "paper"  # holo_env.TRAFFIC_PROFILES: the profile where the expert is weaker
    last_steps: int = 10  # decisions retried before each failure's end (roll-outs from them are short)
    weight: float = 10.0  # each labelled state's weight in train_dagger's fit (an expert-labelled state: 1)
    save_every: int = 10  # episodes between rewrites of the data file (what a kill can lose)

    def __post_init__(self):
        check_int("RolloutLabelConfig", "seed", self.seed, 0, 4000)
        check_int("RolloutLabelConfig", "episodes", self.episodes, 1, 100_000)
        check_int("RolloutLabelConfig", "last_steps", self.last_steps, 1, 1000)
        check_int("RolloutLabelConfig", "save_every", self.save_every, 1, 100_000)
        check_real("RolloutLabelConfig", "weight", self.weight, 0.0, low_open=True)
        known = holo_env.SCENARIOS + holo_env.UNSEEN_SCENARIOS
        unknown = [name for name in self.scenarios if name not in known]
        if unknown or not self.scenarios:
            raise ValueError(f"RolloutLabelConfig.scenarios must name some of {', '.join(known)}, "
                             f"got {' '.join(self.scenarios) or 'none'}")
        if self.traffic_profile not in holo_env.TRAFFIC_PROFILES:
            raise ValueError(f"RolloutLabelConfig.traffic_profile must be one of {', '.join(holo_env.TRAFFIC_PROFILES)}, "
                             f"got {self.traffic_profile!r}")
        if not self.init:
            raise ValueError("RolloutLabelConfig.init must name the prior whose failures are retried")


def episode_seed(config: RolloutLabelConfig, episode: int) -> int:
    """Apart from the evaluation (10_000+), validation (100_000+) and benchmark (200_000+) seeds,
    and from DAgger's first 500 iterations (``train_dagger.episode_seed``)."""
    return 1_000_000 * (config.seed + 1) + 500_000 + episode


def finish(env: gym.Env, first_action: int, policy) -> tuple[bool, float]:
    """``(success, return)`` of ``env`` driven from its current state by ``first_action``, then by
    ``policy(obs) -> meta-action`` to the episode's end."""
    action, total, done = first_action, 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        done = terminated or truncated
        action = policy(obs)
    return bool(info["is_success"]), total


def retry_failure(env: gym.Env, seed: int, actions: list[int], kinematics: list[np.ndarray], last_steps: int,
                  policy) -> list[tuple[int, int]]:
    """The states of a failed episode where another meta-action succeeds, as ``(step, action)``.

    The episode is replayed from ``env.reset(seed=seed)`` with its ``actions`` (highway-env is
    deterministic given the seed; ``RuntimeError`` if a replayed observation is not the recorded
    ``kinematics[t]``); at each of the last ``last_steps`` steps ``t``, every meta-action other than
    ``actions[t]`` is tried on a copy of the env, ``policy`` driving on; ``action`` is the one with
    the highest return among those that reach the goal."""
    obs, _ = env.reset(seed=seed)
    first = max(0, len(actions) - last_steps)
    found = []
    for t, taken in enumerate(actions):
        if t >= first:
            if not np.array_equal(obs["kinematics"], kinematics[t]):
                raise RuntimeError(f"the replay of episode seed {seed} left the recorded one at step {t}: "
                                   "the env is not deterministic given its seed")
            results = [(finish(copy.deepcopy(env), a, policy), a) for a in MetaAction if a != taken]
            successes = [(total, -int(a)) for (success, total), a in results if success]
            if successes:
                found.append((t, -max(successes)[1]))  # ties: the lower index
        obs, *_ = env.step(taken)
    return found


class RolloutLabels:
    """The run's labelled states and counts, written as a DAgger data file and ``status.json``."""

    def __init__(self, config: RolloutLabelConfig, resume: bool):
        self.config, self.out = config, Path(config.out_dir)
        self.rows = {key: [] for key in (*OBSERVATION_KEYS, "label", "scenario", "step")}
        self.status = {"episodes_done": 0, "failures": {}, "corrected_failures": {}, "labelled_states": {},
                       "episodes": {}, "wall_time_s": 0.0}
        if resume and (self.out / "status.json").exists():
            self.status = json.loads((self.out / "status.json").read_text())
            if self.data_path.exists():  # none until a state is labelled
                with np.load(self.data_path) as data:
                    for key in self.rows:
                        self.rows[key] = list(data[key])

    @property
    def data_path(self) -> Path:
        return self.out / "data" / "iteration_0.npz"

    def add(self, scenario: str, observations: list[dict], found: list[tuple[int, int]], failed: bool) -> None:
        count = lambda key, n=1: self.status[key].__setitem__(scenario, self.status[key].get(scenario, 0) + n)  # noqa: E731
        count("episodes")
        if failed:
            count("failures")
            count("corrected_failures", int(bool(found)))
        count("labelled_states", len(found))
        for step, action in found:
            for key in OBSERVATION_KEYS:
                self.rows[key].append(observations[step][key])
            self.rows["label"].append(action)
            self.rows["scenario"].append(holo_env.SCENARIOS.index(scenario) if scenario in holo_env.SCENARIOS else -1)
            self.rows["step"].append(step)

    def save(self, episodes_done: int, wall_time_s: float) -> None:
        if self.rows["label"]:
            arrays = {key: np.asarray(value) for key, value in self.rows.items()}
            arrays["weight"] = np.full(len(arrays["label"]), self.config.weight, np.float32)
            write_atomically(self.data_path, lambda f: np.savez(f, **arrays))
        self.status.update(episodes_done=episodes_done, wall_time_s=round(wall_time_s, 1))
        write_json_atomically(self.out / "status.json", self.status)


def collect(config: RolloutLabelConfig, resume: bool = False, argv: list[str] | None = None) -> RolloutLabels:
    """Drive ``config.episodes`` episodes with the greedy ``config.init`` and retry its failures
    (module docstring); returns the run's labels (also written to ``config.out_dir``)."""
    from agents.model_files import load_sb3_model

    torch.set_num_threads(1)
    out = Path(config.out_dir)
    (out / "data").mkdir(parents=True, exist_ok=True)
    with claim_folder(out, "--out-dir"):
        remove_stale_temporaries(out, out / "data")
        model = load_sb3_model("prior", config.init, option="--init")
        policy = lambda obs: int(model.predict(obs, deterministic=True)[0])  # noqa: E731
        labels = RolloutLabels(config, resume)
        record = {**asdict(config), "algorithm": "rollout_labels",
                  "command": shlex.join(["python", "-m", "agents.training.rollout_labels",
                                         *(sys.argv[1:] if argv is None else argv)])}
        write_json_atomically(out / "config.json", record)
        envs = {name: gym.make(holo_env.scenario_env_id(name), action_type="high",
                               traffic_profile=config.traffic_profile) for name in dict.fromkeys(config.scenarios)}
        start, spent = time.time(), labels.status["wall_time_s"]
        done = labels.status["episodes_done"]
        for episode in tqdm(range(done, config.episodes), desc="episodes", file=sys.stderr,
                            initial=done, total=config.episodes):
            name = config.scenarios[episode % len(config.scenarios)]
            env, seed = envs[name], episode_seed(config, episode)
            obs, _ = env.reset(seed=seed)
            observations, actions, finished = [], [], False
            while not finished:
                observations.append(obs)
                actions.append(policy(obs))
                obs, _, terminated, truncated, info = env.step(actions[-1])
                finished = terminated or truncated
            failed = not info["is_success"]
            found = (retry_failure(env, seed, actions, [o["kinematics"] for o in observations], config.last_steps, policy)
                     if failed else [])
            labels.add(name, observations, found, failed)
            if (episode + 1) % config.save_every == 0 or episode + 1 == config.episodes:
                labels.save(episode + 1, spent + time.time() - start)
        for env in envs.values():
            env.close()
        return labels


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_options(parser, RolloutLabelConfig())
    parser.add_argument("--resume", action="store_true", help="continue after the last episode written")
    return parser


def main(argv=None) -> None:
    from agents.model_files import model_errors_exit
    from agents.training.common import run_errors_exit

    parser = make_parser()
    args = parse_resumable(parser, argv)
    resume = args.pop("resume")
    config = config_or_usage_error(parser, RolloutLabelConfig, args)
    with model_errors_exit(), run_errors_exit():
        labels = collect(config, resume=resume, argv=argv)
    status = labels.status
    print(json.dumps({key: status[key] for key in ("episodes", "failures", "corrected_failures", "labelled_states")}))


if __name__ == "__main__":
    main()
