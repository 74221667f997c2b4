"""What the training CLIs share: config, vectorised envs, callbacks (checkpoints, per-scenario
evaluation, learning curves), resume. ``agents.train_prior`` (DQN) and ``agents.train_sac`` (SAC)
are thin wrappers around ``train``.

Replay ratio instead of the literal ``train_freq``: the paper trains with 40 envs, batch 1024
and (SB3's default) one gradient step every 4 vec steps, i.e. ``1024 / (40 * 4) = 6.4`` sampled
transitions per collected one. This machine runs few envs and smaller batches, so the config
fixes that ratio and derives how often to take a gradient step.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import holo_env
from agents.cli import add_config_options, command_line  # noqa: F401 (command_line: its former home)
from agents.networks import NetworkConfig, policy_kwargs

CHECKPOINT_PATTERN = re.compile(r"checkpoint_(\d+)_steps\.zip$")


@dataclass
class TrainConfig:
    """One training run. Paper values unless the comment says why not."""

    algorithm: str = "dqn"  # "dqn" (high-level prior) or "sac" (low-level baseline)
    env_id: str = "holo/MultiScenario-v0"  # Gymnasium id of the training env
    total_steps: int = 7_000_000  # [env steps] in all (paper); a run here is stopped far earlier (see training.md)
    n_envs: int = 8  # parallel envs (paper 40: 2 cores here)
    vec_env: str = "dummy"  # "dummy" or "subproc"; on 2 cores the env is cheap enough that IPC costs more
    seed: int = 0  # random seed of the model and the envs (env i gets seed + i)
    out_dir: str = "runs/prior"  # checkpoints, logs, eval.csv and the final model
    device: str = "cpu"  # torch device of the networks
    buffer_size: int = 200_000  # [transitions] paper 0.5M: at ~13 KB per transition that is 6.7 GB; 200k is 2.7 GB
    batch_size: int = 1024  # transitions per gradient step (paper)
    learning_rate: float = 3e-4  # Adam's step size
    gamma: float = 0.99  # discount factor
    replay_ratio: float = 6.4  # sampled / collected transitions, the paper's (see module docstring)
    learning_starts: int = 10_000  # [env steps] collected before the first gradient step
    exploration_fraction: float = 0.2  # DQN: share of the training over which epsilon decays from 1 to its final value
    exploration_final_eps: float = 0.05  # DQN: epsilon after the decay
    target_update_interval: int = 10_000  # DQN: [env steps] between target network updates, SB3's default
    checkpoint_every: int = 100_000  # [env steps] between checkpoints (the replay buffer is saved too: ~2.6 GB)
    eval_every: int = 50_000  # [env steps] between evaluations on every scenario (eval.csv)
    eval_episodes: int = 10  # per scenario and evaluation
    torch_threads: int = 1  # torch.set_num_threads
    init: str = ""  # DQN only: start from this model's network (e.g. the BC prior, agents.train_bc)
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self):
        if self.algorithm not in ("dqn", "sac"):
            raise ValueError(f"TrainConfig.algorithm must be 'dqn' or 'sac', got {self.algorithm!r}")
        if self.vec_env not in ("subproc", "dummy"):
            raise ValueError(f"TrainConfig.vec_env must be 'subproc' or 'dummy', got {self.vec_env!r}")
        for name in ("total_steps", "n_envs", "buffer_size", "batch_size", "checkpoint_every", "eval_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def action_type(self) -> str:
        return "high" if self.algorithm == "dqn" else "low"

    def gradient_schedule(self) -> tuple[int, int]:
        """``(train_freq, gradient_steps)`` in vec steps that realise ``replay_ratio``: sampled per
        collected transition is ``batch_size * gradient_steps / (train_freq * n_envs)``. Both are
        whole numbers, so the gradient steps per vec step (``replay_ratio * n_envs / batch_size``)
        are rounded to the nearest integer when >= 1, else the vec steps per gradient step are."""
        per_vec_step = self.replay_ratio * self.n_envs / self.batch_size  # gradient steps per vec step
        if per_vec_step >= 1:
            return 1, int(round(per_vec_step))
        return max(1, int(round(1 / per_vec_step))), 1


def make_envs(config: TrainConfig):
    kwargs = {"action_type": config.action_type}
    cls = SubprocVecEnv if config.vec_env == "subproc" and config.n_envs > 1 else DummyVecEnv
    monitor = {"info_keywords": ("is_success", "scenario")}
    return make_vec_env(config.env_id, n_envs=config.n_envs, seed=config.seed, vec_env_cls=cls,
                        env_kwargs=kwargs, monitor_dir=str(Path(config.out_dir) / "monitor"),
                        monitor_kwargs=monitor)


def make_model(config: TrainConfig, env):
    from stable_baselines3 import DQN, SAC

    train_freq, gradient_steps = config.gradient_schedule()
    common = dict(learning_rate=config.learning_rate, buffer_size=config.buffer_size,
                  batch_size=config.batch_size, gamma=config.gamma, learning_starts=config.learning_starts,
                  train_freq=train_freq, gradient_steps=gradient_steps, seed=config.seed, device=config.device,
                  policy_kwargs=policy_kwargs(config.network), tensorboard_log=str(Path(config.out_dir) / "tb"),
                  verbose=0)
    if config.algorithm == "dqn":
        model = DQN("MultiInputPolicy", env, exploration_fraction=config.exploration_fraction,
                    exploration_final_eps=config.exploration_final_eps,
                    # in env steps: SB3 divides by n_envs itself (DQN._on_step)
                    target_update_interval=config.target_update_interval, **common)
        if config.init:
            model.policy.load_state_dict(DQN.load(config.init, device=config.device).policy.state_dict())
        return model
    if config.init:
        raise ValueError("TrainConfig.init is for DQN priors only")
    return SAC("MultiInputPolicy", env, **common)


def latest_checkpoint(out_dir: Path) -> tuple[Path, int] | None:
    found = [(p, int(m.group(1))) for p in (out_dir / "checkpoints").glob("checkpoint_*_steps.zip")
             if (m := CHECKPOINT_PATTERN.search(p.name))]
    return max(found, key=lambda x: x[1]) if found else None


def evaluate(model, config: TrainConfig, episodes: int, seed: int = 10_000) -> dict[str, dict[str, float]]:
    """Success rate and mean return per scenario over ``episodes`` seeded episodes each (deterministic)."""
    from agents.evaluate import run_episodes

    policy = lambda obs, rng: model.predict(obs, deterministic=True)[0]  # noqa: E731
    return {name: dict(zip(("success_rate", "mean_return"),
                           run_episodes(policy, name, episodes, seed, config.action_type).values()))
            for name in holo_env.SCENARIOS}


class TrainingCallback(BaseCallback):
    """Periodic checkpoints (model + replay buffer), per-scenario evaluation to ``eval.csv``,
    the learning-curve plot, and a ``status.json`` of where the run stands."""

    def __init__(self, config: TrainConfig):
        super().__init__()
        self.config = config
        self.out = Path(config.out_dir)
        self._next_checkpoint = self._next_eval = 0
        self._start = time.time()
        status = self.out / "status.json"
        self._previous_wall = json.loads(status.read_text()).get("wall_time_s", 0.0) if status.exists() else 0.0

    def _on_training_start(self) -> None:
        done = self.model.num_timesteps
        self._next_checkpoint = (done // self.config.checkpoint_every + 1) * self.config.checkpoint_every
        self._next_eval = (done // self.config.eval_every + 1) * self.config.eval_every

    def _on_step(self) -> bool:
        steps = self.model.num_timesteps
        if steps >= self._next_eval:
            self._next_eval += self.config.eval_every
            self.record_evaluation(steps)
        if steps >= self._next_checkpoint:
            self._next_checkpoint += self.config.checkpoint_every
            self.save_checkpoint(steps)
        return True

    def save_checkpoint(self, steps: int) -> None:
        directory = self.out / "checkpoints"
        directory.mkdir(parents=True, exist_ok=True)
        self.model.save(directory / f"checkpoint_{steps}_steps.zip")
        if hasattr(self.model, "replay_buffer"):
            self.model.save_replay_buffer(directory / "replay_buffer.pkl")
        for old, n in [(p, int(m.group(1))) for p in directory.glob("checkpoint_*_steps.zip")
                       if (m := CHECKPOINT_PATTERN.search(p.name))]:
            if n < steps - 2 * self.config.checkpoint_every:
                old.unlink()  # keep the last few
        self._write_status(steps)

    def record_evaluation(self, steps: int) -> None:
        results = evaluate(self.model, self.config, self.config.eval_episodes)
        path = self.out / "eval.csv"
        new = not path.exists()
        with path.open("a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(["timesteps", "scenario", "success_rate", "mean_return", "episodes"])
            for name, r in results.items():
                writer.writerow([steps, name, r["success_rate"], r["mean_return"], self.config.eval_episodes])
                self.logger.record(f"eval/success_{name}", r["success_rate"])
        overall = float(np.mean([r["success_rate"] for r in results.values()]))
        self.logger.record("eval/success_overall", overall)
        from agents.curves import plot_learning_curves

        plot_learning_curves(self.out, self.out / "learning_curves.png")

    def _write_status(self, steps: int) -> None:
        status = {"timesteps": steps, "total_steps": self.config.total_steps,
                  "wall_time_s": round(self._previous_wall + time.time() - self._start, 1),
                  "checkpoint": f"checkpoints/checkpoint_{steps}_steps.zip"}
        (self.out / "status.json").write_text(json.dumps(status, indent=2))


def train(config: TrainConfig, resume: bool = False, progress_bar: bool = True):
    """Train (or resume) and save ``final_model.zip`` in ``config.out_dir``. Returns the model."""
    torch.set_num_threads(config.torch_threads)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = make_envs(config)
    checkpoint = latest_checkpoint(out) if resume else None
    if checkpoint is not None:
        from stable_baselines3 import DQN, SAC

        cls = DQN if config.algorithm == "dqn" else SAC
        model = cls.load(checkpoint[0], env=env, device=config.device)
        buffer = out / "checkpoints" / "replay_buffer.pkl"
        if buffer.exists():
            model.load_replay_buffer(buffer)
        print(f"resumed from {checkpoint[0]} at {model.num_timesteps} steps")
    else:
        if resume:
            print(f"no checkpoint in {out / 'checkpoints'}: starting from scratch")
        model = make_model(config, env)
    module = f"agents.train_{'prior' if config.algorithm == 'dqn' else 'sac'}"
    record = {**asdict(config), "command": shlex.join(["python", "-m", module, *sys.argv[1:]])}
    (out / "config.json").write_text(json.dumps(record, indent=2, default=str))
    remaining = config.total_steps - model.num_timesteps
    start = time.time()
    if remaining > 0:
        model.learn(remaining, callback=CallbackList([TrainingCallback(config)]), progress_bar=progress_bar,
                    reset_num_timesteps=checkpoint is None, tb_log_name=config.algorithm)
    model.save(out / "final_model.zip")
    elapsed = time.time() - start
    with (out / "sessions.csv").open("a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')},{model.num_timesteps},{elapsed:.1f}\n")
    env.close()
    return model


def default_config(algorithm: str) -> TrainConfig:
    """The CLI's defaults: ``TrainConfig``'s, writing to ``runs/prior`` (DQN) or ``runs/sac``."""
    return TrainConfig(algorithm=algorithm, out_dir=f"runs/{'prior' if algorithm == 'dqn' else 'sac'}")


def make_parser(algorithm: str, description: str) -> argparse.ArgumentParser:
    """CLI: every ``TrainConfig`` field is an option (``--total-steps``, ``--n-envs``...)."""
    parser = argparse.ArgumentParser(description=description)
    add_config_options(parser, default_config(algorithm), skip=("algorithm",))
    parser.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out-dir")
    parser.add_argument("--no-progress-bar", action="store_true", help="no tqdm bar (e.g. when logging to a file)")
    return parser


def parse_config(algorithm: str, description: str, argv=None) -> tuple[TrainConfig, bool, bool]:
    """``(config, resume, progress_bar)`` from the command line (``make_parser``)."""
    args = vars(make_parser(algorithm, description).parse_args(argv))
    resume, no_bar = args.pop("resume"), args.pop("no_progress_bar")
    return TrainConfig(algorithm=algorithm, **args), resume, not no_bar


def main(algorithm: str, description: str, argv=None) -> None:
    config, resume, progress_bar = parse_config(algorithm, description, argv)
    train(config, resume=resume, progress_bar=progress_bar)


__all__ = ["TrainConfig", "train", "evaluate", "latest_checkpoint", "main"]
