"""Training throughput (env steps per second of wall time, learning included): ``python -m studies.train_speed``.

Each configuration fills its buffer past ``learning_starts`` untimed, then times ``--steps``
more steps of ``model.learn``: environment steps, replay sampling and gradient steps at the
configured replay ratio. All run in this process, one after the other, on this machine's cores.

Configurations:

- ``sb3-default``: SB3's ``MultiInputPolicy`` defaults for the Dict observation (``CombinedExtractor``:
  NatureCNN 32/64/64 on the image), batch 256, 1 env, ``train_freq`` 4 (SB3's default; replay
  ratio 64), torch's default threads: the baseline;
- ``ours``: ``agents.training.sb3_trainer.TrainConfig`` defaults (the paper's network with a lean CNN,
  8 envs, batch 1024, the paper's replay ratio 6.4, one torch thread), DQN and SAC.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from agents.training.sb3_trainer import TrainConfig, make_envs, make_model
from agents.provenance import REPO_ROOT, cpu_model, git_commit, package_version

REQUIRED, GOAL = 150, 300  # DQN env steps/s on 2 cores


def sb3_default_dqn(out: str):
    import gymnasium as gym
    from stable_baselines3 import DQN

    env = gym.make("holo/MultiScenario-v0", action_type="high")
    return env, DQN("MultiInputPolicy", env, buffer_size=20_000, batch_size=256, learning_starts=300,
                    train_freq=4, verbose=0, seed=0)


def ours(algorithm: str, out: str):
    config = TrainConfig(algorithm=algorithm, buffer_size=20_000, learning_starts=1_000, out_dir=out)
    torch.set_num_threads(config.torch_threads)
    env = make_envs(config)
    return env, make_model(config, env)


def measure(make, steps: int, warm: int) -> float:
    threads = torch.get_num_threads()
    env, model = make()
    model.learn(warm)
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    rate = steps / (time.perf_counter() - start)
    env.close()
    torch.set_num_threads(threads)
    return rate


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "studies/results/training_speed.md")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="holo_train_speed_") as tmp:  # the runs' folders, not kept
        results = _measure_all(args.steps, tmp)
    _report(results, args.out, argv)


def _measure_all(steps_arg: int, tmp: str) -> list[tuple[str, int, float]]:
    rows = [
        ("sb3-default DQN (NatureCNN, batch 256, 1 env, train_freq 4)", lambda: sb3_default_dqn(tmp), min(steps_arg, 1000), 400),
        ("ours DQN (paper network, lean CNN, 8 envs, batch 1024, replay ratio 6.4)", lambda: ours("dqn", tmp), steps_arg, 1200),
        ("ours SAC (same network and schedule)", lambda: ours("sac", tmp), steps_arg // 3, 1200),
    ]
    results = []
    for name, make, steps, warm in rows:
        rate = measure(make, steps, warm)
        print(f"{name}: {rate:.0f} env steps/s", file=sys.stderr)
        results.append((name, steps, rate))
    return results


def _report(results: list[tuple[str, int, float]], out: Path, argv) -> None:
    dqn = results[1][2]
    lines = ["# Training throughput", "",
             f"- Command: `python -m studies.train_speed{' ' + ' '.join(argv or sys.argv[1:]) if (argv or sys.argv[1:]) else ''}`",
             f"- Commit: `{git_commit()}`",
             f"- Date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
             f"- CPU: {cpu_model()}, torch {torch.__version__}, stable-baselines3 {package_version('stable-baselines3')}, "
             f"Python {platform.python_version()}", "",
             "| configuration | timed steps | env steps/s (learning included) |", "|---|---:|---:|"]
    lines += [f"| {name} | {steps} | {rate:.0f} |" for name, steps, rate in results]
    lines += ["", f"- Required: >= {REQUIRED} env steps/s of DQN training on 2 cores: "
              f"**{'met' if dqn >= REQUIRED else 'not met'}** ({dqn:.0f}).",
              f"- Goal: {GOAL}: **{'met' if dqn >= GOAL else 'not met'}**.",
              f"- Speed-up of our DQN setup over SB3's defaults: {dqn / results[0][2]:.1f}x."]
    report = "\n".join(lines) + "\n"
    print(report)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report)


if __name__ == "__main__":
    main()
