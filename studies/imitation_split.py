"""How much of the expert's lead over the prior an observation-only student could learn.

The DAgger prior imitates ``TrafficAwareExpert``, which decides on what the prior cannot see: the
other drivers' routes and IDM accelerations, read from the simulator. ``ObservedStateExpert`` runs
the same search on what a car observes of the traffic (poses and speeds along the lane graph).
On the same benchmark episodes (``benchmarks.episodes.episode_seed``, Table I's seeds) of both
traffic profiles this study drives the privileged expert, the observed-state expert and the
shipped prior (``models/prior_dagger.zip``, seed 0), and splits the gap:

- privileged - observed: what seeing the others' intentions is worth (no observation-only student
  can learn it from this teacher);
- observed - prior: what is left to learn from observations alone.

``python -m studies.imitation_split --episodes 50 --workers 2`` (resumable: ``--out`` holds the records).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from agents.provenance import cpu_model, git_commit

SCENARIOS = ("straight", "merge", "roundabout", "intersection")
PROFILES = ("default", "paper")
SEED_BASE = 200000  # Table I's episode seeds (benchmarks.evaluate's default --seed), both profiles
METHODS = ("Expert (privileged)", "Expert (observed)", "Prior")
PRIOR = "models/prior_dagger.zip"


def run_episode(job: tuple[str, str, str, int]) -> dict:
    """One episode of ``method`` on ``scenario`` of ``profile``, episode ``i`` of Table I's seeds."""
    import gymnasium as gym
    import torch

    import holo_env
    from agents.training.expert import ObservedStateExpert, TrafficAwareExpert
    from benchmarks.episodes import episode_seed

    torch.set_num_threads(1)
    method, profile, scenario, i = job
    env = gym.make(holo_env.scenario_env_id(scenario), traffic_profile=profile)
    seed = episode_seed(SEED_BASE, scenario, i)
    obs, info = env.reset(seed=seed)
    u = env.unwrapped
    if method == "Prior":
        from stable_baselines3 import DQN

        model = DQN.load(PRIOR, device="cpu")
        decide = lambda obs: int(model.predict(obs, deterministic=True)[0])  # noqa: E731
    else:
        expert = (TrafficAwareExpert if method == "Expert (privileged)" else ObservedStateExpert)(env)
        decide = lambda obs: expert()  # noqa: E731
    done, steps, start = False, 0, time.perf_counter()
    while not done:
        obs, _, terminated, truncated, info = env.step(u.meta_action_control(decide(obs)))
        steps += 1
        done = terminated or truncated
    env.close()
    return {"method": method, "profile": profile, "scenario": scenario, "episode": i, "seed": seed, "commit": git_commit(),
            "success": bool(info["is_success"]), "crashed": bool(info["crashed"]), "steps": steps,
            "seconds": round(time.perf_counter() - start, 2)}


def report(records: list[dict], episodes: int, command: str) -> str:
    commits = ", ".join(f"`{c}`" for c in sorted({r.get("commit", "?") for r in records}))
    lines = ["# The imitation gap split: privileged expert, observed-state expert, prior", "",
             f"Made by `{command}` at {commits} on {cpu_model()}; {episodes} episodes per scenario and profile, the first of "
             "Table I's benchmark seeds; the prior is `models/prior_dagger.zip` (seed 0). Success % "
             "(crashes % in brackets); ± is the binomial standard error of the mean over all scenarios.", ""]
    for profile in PROFILES:
        lines += [f"## {profile} traffic", "",
                  "| method | mean | " + " | ".join(SCENARIOS) + " |", "|---|---:|" + "---:|" * len(SCENARIOS)]
        for method in METHODS:
            cells, wins, count = [], 0, 0
            for scenario in SCENARIOS:
                rows = [r for r in records if (r["method"], r["profile"], r["scenario"]) == (method, profile, scenario)]
                ok = sum(r["success"] for r in rows)
                crashes = sum(r["crashed"] for r in rows)
                wins, count = wins + ok, count + len(rows)
                cells.append(f"{100 * ok / len(rows):.0f} ({100 * crashes / len(rows):.0f})" if rows else "-")
            p = wins / count if count else math.nan
            mean = f"{100 * p:.1f} ± {100 * math.sqrt(p * (1 - p) / count):.1f}" if count else "-"
            lines.append(f"| {method} | {mean} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies.imitation_split", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50, help="per scenario and profile")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/imitation_split.jsonl"))
    parser.add_argument("--report", type=Path, default=Path("studies/results/imitation_split.md"))
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.workers < 1:
        parser.error("--episodes and --workers must be at least 1")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    records = [json.loads(line) for line in args.out.read_text().splitlines()] if args.out.exists() else []
    done = {(r["method"], r["profile"], r["scenario"], r["episode"]) for r in records}
    jobs = [(m, p, s, i) for p in PROFILES for s in SCENARIOS for i in range(args.episodes) for m in METHODS
            if (m, p, s, i) not in done]
    from tqdm import tqdm

    with ProcessPoolExecutor(args.workers) as pool, args.out.open("a") as out:
        for record in tqdm(pool.map(run_episode, jobs), total=len(jobs), desc="episodes"):
            out.write(json.dumps(record) + "\n")
            out.flush()
            records.append(record)
    records = [r for r in records if r["episode"] < args.episodes]
    command = f"python -m studies.imitation_split --episodes {args.episodes} --workers {args.workers}"
    args.report.write_text(report(records, args.episodes, command) + "\n")
    print(args.report.read_text())


if __name__ == "__main__":
    main()
