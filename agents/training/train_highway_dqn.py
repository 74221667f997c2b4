"""An SB3 DQN on one of highway-env's own envs, with highway-env's documented settings.

``python -m agents.training.train_highway_dqn --env highway-fast-v0 --out-dir runs/dqn_highway-fast``
trains the agent a highway-env user brings to ``wrappers.MPPIWrapper``: the recipe of highway-env's
README ("Training > Stable Baselines3", ``DQN('MlpPolicy', net_arch=[256, 256], learning_rate=5e-4,
buffer_size=15000, learning_starts=200, batch_size=32, gamma=0.8, train_freq=1, gradient_steps=1,
target_update_interval=50)``, ``learn(2e4)``), the env's own observation, reward and action (the
meta-actions of ``DiscreteMetaAction``). The only env changes are ``STOCK_OVERRIDES`` (each says why).

A kill leaves a run that ``--resume`` continues from its last checkpoint (model and replay buffer,
every ``--checkpoint-every`` steps). The end of a run writes ``final_model.zip`` and ``record.json``
(the command, the commit, the steps, the wall time): ``--ship NAME`` copies the model to
``models/NAME.zip`` and the record beside it.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import highway_env  # noqa: F401 (registers the stock IDs)
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import CheckpointCallback

from agents import cli
from agents.cli import option
from agents.provenance import command_line, git_commit, package_version
from agents.training.state_files import claim_folder, write_json_atomically

STOCK_ENVS = ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0", "racetrack-v0")
# What the benchmark changes of a stock config, and why (everything else is the env's own).
STOCK_OVERRIDES = {
    # a DQN needs a discrete action: the stock racetrack steers with a continuous lateral-only one, so
    # it is discretised (highway-env's DiscreteAction; the track builds no meta-action vehicle); 30 s,
    # not 300: 1500 agent steps an episode is more than this machine can benchmark 100 times a method
    "racetrack-v0": {"action": {"type": "DiscreteAction", "longitudinal": False, "lateral": True,
                                "actions_per_axis": 5}, "duration": 30},
}
DQN_SETTINGS = dict(policy_kwargs=dict(net_arch=[256, 256]), learning_rate=5e-4, buffer_size=15000,
                    learning_starts=200, batch_size=32, gamma=0.8, train_freq=1, gradient_steps=1,
                    target_update_interval=50)  # highway-env's README
CHECKPOINT = re.compile(r"dqn_(\d+)_steps\.zip$")


def make_stock_env(env_id: str, **kwargs) -> gym.Env:
    """``gym.make(env_id)`` with ``STOCK_OVERRIDES[env_id]`` (the benchmark's config of that env)."""
    if env_id not in gym.registry:
        raise ValueError(f"unknown env {env_id!r}; highway-env's are e.g. {list(STOCK_ENVS)}")
    return gym.make(env_id, config=STOCK_OVERRIDES.get(env_id, {}), **kwargs)


class TimedCheckpoint(CheckpointCallback):
    """SB3's checkpoints (model and replay buffer) with the wall time so far beside them."""

    def __init__(self, every: int, out_dir: Path, wall_time):
        super().__init__(every, str(out_dir), name_prefix="dqn", save_replay_buffer=True)
        self.out_dir, self.wall_time = out_dir, wall_time

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            write_json_atomically(self.out_dir / "wall_time.json", {"seconds": self.wall_time()})
        return super()._on_step()


def latest_checkpoint(out_dir: Path) -> Path | None:
    found = [(int(m.group(1)), p) for p in out_dir.glob("dqn_*_steps.zip") if (m := CHECKPOINT.search(p.name))]
    return max(found)[1] if found else None


def train(args) -> Path:
    torch.set_num_threads(1)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = make_stock_env(args.env)
    start = time.time()
    checkpoint = latest_checkpoint(out_dir) if args.resume else None
    if args.resume and checkpoint is None:
        sys.exit(f"--resume: no checkpoint in {out_dir}; start without --resume")
    if not args.resume and latest_checkpoint(out_dir) is not None:
        sys.exit(f"{out_dir} holds a run already: --resume it, or give another --out-dir")
    if checkpoint is not None:
        model = DQN.load(checkpoint, env=env, device="cpu")
        buffer = checkpoint.with_name(checkpoint.name.replace("dqn_", "dqn_replay_buffer_").replace(".zip", ".pkl"))
        if buffer.exists():
            model.load_replay_buffer(buffer)
        print(f"resumed from {checkpoint.name} at {model.num_timesteps} steps", flush=True)
    else:
        model = DQN("MlpPolicy", env, seed=args.seed, device="cpu", verbose=0, **DQN_SETTINGS)
    wall_file = out_dir / "wall_time.json"  # of the sessions before, up to their last checkpoint
    previous = json.loads(wall_file.read_text())["seconds"] if checkpoint and wall_file.exists() else 0.0
    callback = TimedCheckpoint(args.checkpoint_every, out_dir, lambda: previous + time.time() - start)
    remaining = args.steps - model.num_timesteps
    model.learn(remaining, callback=callback, reset_num_timesteps=checkpoint is None, progress_bar=args.progress)
    wall = previous + time.time() - start
    final = out_dir / "final_model.zip"
    model.save(final)
    record = {"command": command_line("agents.training.train_highway_dqn", None), "commit": git_commit(),
              "env": args.env, "env_config": STOCK_OVERRIDES.get(args.env, {}), "steps": int(model.num_timesteps),
              "wall_time_s": round(wall, 1), "seed": args.seed, "dqn": DQN_SETTINGS,
              "highway_env": package_version("highway-env"), "stable_baselines3": package_version("stable-baselines3")}
    write_json_atomically(out_dir / "record.json", record)
    write_json_atomically(out_dir / "wall_time.json", {"seconds": wall})
    print(f"{args.env}: {model.num_timesteps} steps in {wall / 60:.1f} min -> {final}", flush=True)
    return final


@dataclass(frozen=True)
class HighwayDQNOptions:
    """The command line of ``agents.training.train_highway_dqn``."""

    env: str = option(doc=f"a highway-env ID, e.g. {', '.join(STOCK_ENVS)}")
    out_dir: str = option()  # checkpoints, final_model.zip and record.json
    steps: int = option(20_000, low=1, high=10**9)  # env steps (highway-env's README: 2e4)
    seed: int = option(0, low=0, high=2**31)  # seed of the DQN (exploration, initial weights)
    checkpoint_every: int = option(5_000, low=1, high=10**9)  # env steps between checkpoints
    resume: bool = False  # continue from the last checkpoint of --out-dir
    ship: str | None = option(None, metavar="NAME")  # copy the final model to models/NAME.zip, the record beside it
    progress: bool = False  # a progress bar (tqdm)


def make_parser() -> argparse.ArgumentParser:
    return cli.make_parser(HighwayDQNOptions, __doc__)


def main(argv=None) -> None:
    args, _ = cli.parse_config(HighwayDQNOptions, argv, __doc__)
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    with claim_folder(Path(args.out_dir), "--out-dir"):
        final = train(args)
    if args.ship:
        models = Path(__file__).resolve().parents[2] / "models"
        shutil.copyfile(final, models / f"{args.ship}.zip")
        shutil.copyfile(final.with_name("record.json"), models / f"{args.ship}.json")
        print(f"shipped models/{args.ship}.zip", flush=True)


if __name__ == "__main__":
    main()
