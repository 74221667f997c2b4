"""A high-level prior by imitation of the scripted goal search: ``python -m agents.training.train_bc --help``.

A stated improvement over plain DQN (reported under its own name, "Prior (BC)"): the
privileged ``agents.training.scripted.GoalSearchPolicy`` drives ``holo/MultiScenario-v0`` with traffic;
with probability ``--noise`` a random meta-action is executed instead, so the data also covers
recoveries, but every state is labelled with the oracle's choice (DAgger-style). The paper's
network (``agents.networks.policy``, as an SB3 DQN ``q_net``) is trained with cross-entropy on the
labels, and saved as an SB3 DQN model, so ``DQN.load``, ``agents.training.evaluate``, ``MPPIPolicy`` and
``HoloMPPI`` take it as they take the DQN prior, and ``train_prior --init`` can start DQN from it.
"""

from __future__ import annotations

import argparse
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

from agents.cli import add_config_options
from agents.networks.policy import NetworkConfig, policy_kwargs
from agents.training.scripted import GoalSearchPolicy


@dataclass
class BCConfig:
    """One behaviour-cloning run (``python -m agents.training.train_bc --help``)."""

    out_dir: str = "runs/prior_bc"  # the model, config.json and status.json (with the loss history)
    episodes: int = 300  # demonstration episodes (episode i is seeded seed + i)
    noise: float = 0.2  # share of executed random meta-actions
    seed: int = 0  # random seed of the demonstrations, the noise, the network and the batch order
    epochs: int = 20  # passes over the demonstrations
    batch_size: int = 256  # labelled states per gradient step
    learning_rate: float = 3e-4  # Adam's step size

    def __post_init__(self):
        """Every number checked (finite, in range) before a run starts: ``ValueError`` naming the field."""
        from holo_env.validation import check_int, check_real

        for name in ("episodes", "epochs", "batch_size"):
            check_int("BCConfig", name, getattr(self, name), 1, 10**9)
        check_int("BCConfig", "seed", self.seed, 0, 2**32 - 1 - self.episodes)  # episode i: seed + i
        check_real("BCConfig", "noise", self.noise, 0.0, 1.0)
        check_real("BCConfig", "learning_rate", self.learning_rate, 0.0, low_open=True)


def collect(config: BCConfig) -> tuple[dict[str, np.ndarray], np.ndarray]:
    env = gym.make("holo/MultiScenario-v0", action_type="high")
    oracle = GoalSearchPolicy(env)
    rng = np.random.default_rng(config.seed)
    observations, labels = {"kinematics": [], "image": [], "goal": []}, []
    for episode in tqdm(range(config.episodes), desc="demonstrations", file=sys.stderr):
        obs, _ = env.reset(seed=config.seed + episode)
        done = False
        while not done:
            label = oracle()
            for key in observations:
                observations[key].append(obs[key])
            labels.append(label)
            action = int(rng.integers(5)) if rng.uniform() < config.noise else label
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.close()
    return {k: np.asarray(v) for k, v in observations.items()}, np.asarray(labels)


def new_prior(env, seed: int, learning_rate: float, network: NetworkConfig = NetworkConfig()):
    """An untrained SB3 DQN with the paper's network (``network``'s sizes), the container every
    meta-action prior ships in."""
    from stable_baselines3 import DQN

    return DQN("MultiInputPolicy", env, policy_kwargs=policy_kwargs(network), learning_rate=learning_rate,
               buffer_size=1, learning_starts=0, seed=seed, device="cpu")


def fit_labels(model, observations: dict[str, np.ndarray], labels: np.ndarray, epochs: int, batch_size: int,
               optimiser: torch.optim.Optimizer, generator: torch.Generator, desc: str = "epochs",
               class_weight: np.ndarray | None = None) -> list[dict]:
    """Cross-entropy of ``model``'s Q-values (as logits) on meta-action labels, ``epochs`` passes.

    :param observations: the Dict observation's arrays, each ``(N, ...)``; ``labels``: ``(N,)``
        meta-actions, or ``(N, 5)`` probabilities over them (several teachers' labels mixed).
    :param class_weight: ``(5,)`` the loss weight of each meta-action's label (None: all 1).
    :return: per epoch ``{"epoch", "loss", "accuracy"}`` (accuracy against the most probable label).
        The target network is synced at the end and exploration switched off, so the model acts
        greedily as saved.
    """
    q_net = model.policy.q_net
    data = {k: torch.as_tensor(v) for k, v in observations.items()}
    target = torch.as_tensor(labels)
    hard = target if target.ndim == 1 else target.argmax(-1)
    weight = None if class_weight is None else torch.as_tensor(class_weight, dtype=torch.float32)
    history = []
    for epoch in tqdm(range(epochs), desc=desc, file=sys.stderr, leave=False):
        order = torch.randperm(len(target), generator=generator)
        correct, total_loss = 0, 0.0
        for i in range(0, len(order), batch_size):
            idx = order[i:i + batch_size]
            batch = model.policy.obs_to_tensor({k: v[idx].numpy() for k, v in data.items()})[0]
            logits = q_net(batch)
            loss = torch.nn.functional.cross_entropy(logits, target[idx], weight=weight)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total_loss += loss.item() * len(idx)
            correct += int((logits.argmax(-1) == hard[idx]).sum())
        history.append({"epoch": epoch, "loss": total_loss / len(target), "accuracy": correct / len(target)})
    model.policy.q_net_target.load_state_dict(q_net.state_dict())
    model.exploration_rate = 0.0
    return history


def train(config: BCConfig):
    torch.set_num_threads(1)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.time()
    observations, labels = collect(config)
    env = gym.make("holo/MultiScenario-v0", action_type="high")
    model = new_prior(env, config.seed, config.learning_rate)
    optimiser = torch.optim.Adam(model.policy.q_net.parameters(), lr=config.learning_rate)
    history = fit_labels(model, observations, labels, config.epochs, config.batch_size, optimiser,
                         torch.Generator().manual_seed(config.seed))
    from agents.training.runs import NonFiniteTraining, non_finite
    from agents.training.state_files import write_atomically, write_json_atomically

    if problem := (f"its loss is {history[-1]['loss']}" if not np.isfinite(history[-1]["loss"]) else non_finite(model)):
        raise NonFiniteTraining(f"behaviour cloning gave a model that is not finite ({problem}): not saved. "
                                "Lower --learning-rate")
    write_atomically(out / "final_model.zip", model.save)
    elapsed = time.time() - start
    record = {**asdict(config), "algorithm": "bc", "demonstrations": int(len(labels)),
              "command": shlex.join(["python", "-m", "agents.training.train_bc", *sys.argv[1:]])}
    write_json_atomically(out / "config.json", record)
    write_json_atomically(out / "status.json", {"timesteps": int(len(labels)), "wall_time_s": round(elapsed, 1),
                                                "history": history})
    env.close()
    return model, history


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_options(parser, BCConfig())
    return parser


def main(argv=None) -> None:
    from agents.cli import config_or_usage_error
    from agents.training.runs import run_errors_exit

    parser = make_parser()
    config = config_or_usage_error(parser, BCConfig, vars(parser.parse_args(argv)))
    if Path(config.out_dir).exists() and not Path(config.out_dir).is_dir():
        parser.error(f"--out-dir {config.out_dir} is a file, not a folder: give a folder for the model and its records")
    with run_errors_exit():
        _, history = train(config)
    print(json.dumps(history[-1]))


if __name__ == "__main__":
    main()
