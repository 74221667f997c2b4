"""Success of trained policies per scenario: ``python -m agents.training.evaluate --model models/prior_dqn.zip``.

Runs the trained model and two reference policies on the same seeded episodes (``--episodes``
per scenario, seeds ``--seed`` onwards: a paired comparison), and prints a markdown table of
success rate and mean return per scenario. The references are on the model's own interface: a
high-level DQN prior meets uniformly random and IDLE-only meta-actions; a low-level SAC policy
meets uniformly random and zero normalised controls ``[a, delta]``.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import holo_env
from agents.cli import option, parse_config
from holo_env.meta_actions import MetaAction


def run_episodes(policy, scenario: str, episodes: int, seed: int, action_type: str = "high",
                 env_kwargs: dict | None = None) -> dict[str, float]:
    """``policy(obs, rng) -> action`` on ``episodes`` seeded episodes of one scenario (``env_kwargs``:
    ``gym.make`` options, e.g. ``{"traffic_profile": "paper"}``)."""
    env = gym.make(holo_env.scenario_env_id(scenario), action_type=action_type, **(env_kwargs or {}))
    rng = np.random.default_rng(seed)
    successes, returns = 0, []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs, rng))
            total += reward
            done = terminated or truncated
        successes += info["is_success"]
        returns.append(total)
    env.close()
    return {"success": successes / episodes, "return": float(np.mean(returns))}


def reference_policies(model, label: str = "trained prior", action_type: str = "high") -> dict:
    """The model and its two references on the ``action_type`` interface (``"high"`` or ``"low"``)."""
    policies = {label: lambda obs, rng: model.predict(obs, deterministic=True)[0]}
    if action_type == "high":
        policies["uniform random"] = lambda obs, rng: int(rng.integers(len(MetaAction)))
        policies["IDLE only"] = lambda obs, rng: int(MetaAction.IDLE)
    else:
        policies["uniform random"] = lambda obs, rng: rng.uniform(-1.0, 1.0, 2).astype(np.float32)
        policies["zero control"] = lambda obs, rng: np.zeros(2, dtype=np.float32)
    return policies


def load_model(path: Path):
    """An SB3 DQN (high-level) or SAC (low-level) model and its interface, told apart by the saved policy class."""
    import zipfile

    if not path.exists():
        raise SystemExit(f"no model at {path}")
    module = json.loads(zipfile.ZipFile(path).read("data"))["policy_class"].get("__module__", "")
    from agents.model_files import ModelError, load_sb3_model

    for algorithm, kind, interface in (("dqn", "prior", "high"), ("sac", "sac", "low")):
        if f".{algorithm}." in module:
            try:  # checked as the benchmark checks it: a NaN weight is refused, naming the file
                return load_sb3_model(kind, str(path), option="--model"), interface
            except ModelError as error:
                raise SystemExit(f"error: {error}") from None
    raise SystemExit(f"{path}: expected an SB3 DQN or SAC model, its policy is from {module!r}")


@dataclass(frozen=True)
class EvaluateModelOptions:
    """The command line of ``agents.training.evaluate``."""

    model: Path = option()  # the trained model (an SB3 zip)
    episodes: int = option(100, low=1, high=10**6)  # per scenario
    seed: int = option(100_000, low=0, high=2**31)  # first episode seed (held out from training)
    label: str = "trained prior"  # the model's row name, e.g. 'Prior (DQN)'
    out: Path | None = None  # also write the table to this file
    append: bool = False  # append to --out instead of replacing it


def main(argv=None) -> None:
    args, _ = parse_config(EvaluateModelOptions, argv, __doc__)
    import torch

    torch.set_num_threads(1)
    model, action_type = load_model(args.model)
    results = {}
    start = time.time()
    policies = reference_policies(model, args.label, action_type)
    jobs = [(name, s) for name in policies for s in holo_env.SCENARIOS]
    for name, scenario in tqdm(jobs, file=sys.stderr):
        results.setdefault(name, {})[scenario] = run_episodes(policies[name], scenario, args.episodes, args.seed,
                                                              action_type)
    lines = [f"| policy | {' | '.join(holo_env.SCENARIOS)} | overall |", "|---" * (len(holo_env.SCENARIOS) + 2) + "|"]
    for name, per in results.items():
        overall = np.mean([r["success"] for r in per.values()])
        cells = [f"{100 * per[s]['success']:.0f}% ({per[s]['return']:+.2f})" for s in holo_env.SCENARIOS]
        lines.append(f"| {name} | {' | '.join(cells)} | {100 * overall:.1f}% |")
    table = "\n".join(lines)
    note = (f"Success rate (mean return) over {args.episodes} episodes per scenario, seeds {args.seed}.."
            f"{args.seed + args.episodes - 1}, model `{args.model}`, {time.time() - start:.0f} s.")
    print(table + "\n\n" + note)
    if args.out:
        section = report_section(args, table + "\n\n" + note)
        mode = "a" if args.append else "w"
        with args.out.open(mode) as f:
            f.write(section)


def report_section(args, body: str) -> str:
    """A markdown section: the model's training record (``models/<name>.json``), how it was evaluated."""
    from agents.provenance import cpu_model, git_commit

    lines = [f"## {args.label}: `{args.model}`", ""]
    record_path = args.model.with_suffix(".json")
    if record_path.exists():
        record = json.loads(record_path.read_text())
        wall = record.get("wall_time_s")
        lines.append(f"- Trained by `{record['command']}`: {record['timesteps']} steps "
                     f"({'demonstration transitions' if record['config'].get('algorithm') == 'bc' else 'env steps'}), "
                     f"wall time {wall / 3600:.2f} h" if wall else f"- Trained by `{record['command']}`")
    argv = shlex.join(sys.argv[1:])
    lines += [f"- Evaluated by `python -m agents.training.evaluate {argv}` at commit `{git_commit()}`, "
              f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {cpu_model()}", "", body, "", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
