"""Calibrate and check a traffic profile: vanilla MPPI (the paper's setup), the expert, a stopping ego.

    python -m studies.paper_traffic --step "step 1: ..." --out runs/paper_traffic/step1 \\
        --methods MPPI --episodes 40 [--env-kwargs '{"paper_traffic": {"intersection": {"inflow_rate": 0.3}}}']

Methods:

- ``MPPI``: ``MPPIPolicy(None, env, mppi_config=MPPIConfig(), cost_config=DrivingCostConfig())``,
  the paper's planner and cost, named explicitly so that a change of the library's defaults does
  not change what this calibrates against (the paper's Table I: 85 / 59 / 56 / 31).
- ``Expert``: the privileged ``agents.training.expert.TrafficAwareExpert`` through ``g``: is the
  profile solvable?
- ``Stop``: the ego brakes to a stop at once and holds there: is every collision avoidable? (A
  stopped ego before the conflict point must never be hit; what does hit it is tallied by kind.)

Each episode is one line of ``--out``/episodes.jsonl (a rerun skips the episodes it holds); the
step's summary (success per scenario, collisions by kind, time-outs stuck / missed goal / slow)
is printed and written, with the command, the commit and the CPU, into ``--report`` as the block
of ``--step`` (a rerun of a step replaces its block; the text around the blocks is kept).
Seeds: ``--seed`` + 1000 * scenario index + episode; calibration uses 400000 on (never the
benchmark's 200000-203999).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
import time
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np

import holo_env
from agents.provenance import cpu_model, git_commit
from benchmarks.episodes import episode_seed
from benchmarks.failures import collision_kind, timeout_kind

METHODS = ("MPPI", "Expert", "Stop")
PAPER_MPPI = {"straight": 85.0, "merge": 59.0, "roundabout": 56.0, "intersection": 31.0}  # Table I
REPORT = Path(__file__).resolve().parent / "results" / "paper_traffic.md"


def make_driver(method: str, env: gym.Env):
    """``driver(obs) -> physical [a, delta]``."""
    u = env.unwrapped
    if method == "MPPI":
        from agents.planning.driving_cost import DrivingCostConfig
        from agents.planning.mppi import MPPIConfig
        from agents.planning.mppi_policy import MPPIPolicy

        planner = MPPIPolicy(None, env, mppi_config=MPPIConfig(), cost_config=DrivingCostConfig())
        return lambda obs: planner.predict(obs)[0]
    if method == "Expert":
        from agents.training.expert import TrafficAwareExpert

        expert = TrafficAwareExpert(env)
        return lambda obs: u.meta_action_control(expert())
    if method == "Stop":
        dt = u.config.dt
        return lambda obs: np.array([-min(u.config.max_accel, max(u.ego.speed, 0.0) / dt), 0.0])
    raise ValueError(f"unknown method {method!r}; valid names are {list(METHODS)}")


def run_episode(method: str, env: gym.Env, scenario: str, seed: int) -> dict:
    u = env.unwrapped
    obs, info = env.reset(seed=seed)
    driver = make_driver(method, env)  # per episode: no state carried between episodes
    distances, speeds = [], []
    start = time.perf_counter()
    while True:
        obs, _, terminated, truncated, info = env.step(driver(obs))
        distances.append(float(np.linalg.norm(u.ego.position - u.goal)))
        speeds.append(float(u.ego.speed))
        if terminated or truncated:
            break
    outcome = "success" if info["is_success"] else "crash" if info["crashed"] else "offroad" if info["offroad"] \
        else "timeout" if truncated else "arrived-unsafe"
    detail = ""
    if outcome == "crash":
        detail = collision_kind(u)
    elif outcome == "timeout":
        detail = timeout_kind(speeds, distances, u.config.dt)
    return {"method": method, "scenario": scenario, "seed": seed, "manoeuvre": u.manoeuvre,
            "success": bool(info["is_success"]), "outcome": outcome, "detail": detail, "steps": len(speeds),
            "final_distance": round(distances[-1], 2), "min_distance": round(min(distances), 2),
            "mean_speed": round(float(np.mean(speeds)), 2), "vehicles_end": len(u.road.vehicles),
            "inflow_spawned": getattr(u.road.inflow, "spawned", 0), "seconds": round(time.perf_counter() - start, 2)}


def summarise(rows: list[dict], methods, scenarios) -> str:
    lines = ["| method | scenario | n | success % | paper MPPI | collisions (by kind) | off-road | time-outs "
             "stuck / missed / slow |", "|---|---|---|---|---|---|---|---|"]
    for method in methods:
        for scenario in scenarios:
            rs = [r for r in rows if r["method"] == method and r["scenario"] == scenario]
            if not rs:
                continue
            n = len(rs)
            success = 100.0 * sum(r["success"] for r in rs) / n
            kinds = Counter(r["detail"] for r in rs if r["outcome"] == "crash")
            timeouts = Counter(r["detail"] for r in rs if r["outcome"] == "timeout")
            paper = f"{PAPER_MPPI[scenario]:.0f} ({success - PAPER_MPPI[scenario]:+.1f})" if method == "MPPI" else ""
            crash_text = ", ".join(f"{k} {c}" for k, c in kinds.most_common()) or "0"
            lines.append(f"| {method} | {scenario} | {n} | {success:.1f} | {paper} | {sum(kinds.values())}: "
                         f"{crash_text} | {sum(r['outcome'] == 'offroad' for r in rs)} | {timeouts['stuck']} / "
                         f"{timeouts['missed goal']} / {timeouts['slow']} |")
        rs = [r for r in rows if r["method"] == method]
        if rs and len(scenarios) > 1:
            lines.append(f"| {method} | overall | {len(rs)} | {100.0 * sum(r['success'] for r in rs) / len(rs):.1f} "
                         f"| {'57.8' if method == 'MPPI' else ''} | {sum(r['outcome'] == 'crash' for r in rs)} | "
                         f"{sum(r['outcome'] == 'offroad' for r in rs)} | {sum(r['outcome'] == 'timeout' for r in rs)} |")
    return "\n".join(lines)


def write_report(path: Path, step: str, body: str) -> None:
    begin, end = f"<!-- step: {step} -->", f"<!-- /step: {step} -->"
    text = path.read_text() if path.exists() else "# The paper traffic profile: calibration and checks\n\n"
    block = f"{begin}\n{body}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m studies.paper_traffic", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--step", required=True, help="name of this calibration step (its block in the report)")
    parser.add_argument("--out", required=True, help="folder of the resumable episodes.jsonl (under runs/)")
    parser.add_argument("--methods", nargs="+", default=["MPPI"], choices=METHODS)
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=40, help="per scenario and method")
    parser.add_argument("--seed", type=int, default=400000, help="seed base (never the benchmark's 200000-203999)")
    parser.add_argument("--profile", default="paper", help="EnvConfig.traffic_profile")
    parser.add_argument("--env-kwargs", default="{}", help="JSON of further EnvConfig overrides (gym.make kwargs)")
    parser.add_argument("--note", default="", help="what this step changed (written into the report)")
    parser.add_argument("--report", default=str(REPORT), help="the markdown report ('' for none)")
    args = parser.parse_args(argv)
    seeds = [episode_seed(args.seed, s, e) for s in args.scenarios for e in range(args.episodes)]
    if any(200000 <= seed <= 203999 for seed in seeds):
        parser.error("--seed: the episodes would use the benchmark's seeds 200000-203999; calibrate on others "
                     "(400000 on)")
    env_kwargs = {"traffic_profile": args.profile, **json.loads(args.env_kwargs)}

    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "episodes.jsonl"
    key_of = lambda r: (r["method"], r["scenario"], r["seed"], r["env"])  # noqa: E731
    env_key = hashlib.sha256(json.dumps(env_kwargs, sort_keys=True).encode()).hexdigest()[:12]
    done = {}
    if log.exists():
        for line in log.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                done[key_of(row)] = row
    jobs = [(m, s, episode_seed(args.seed, s, e)) for m in args.methods for s in args.scenarios
            for e in range(args.episodes)]
    todo = [j for j in jobs if (*j, env_key) not in done]
    envs = {}
    with log.open("a") as handle, tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=args.step) as bar:
        for method, scenario, seed in todo:
            if scenario not in envs:
                envs[scenario] = gym.make(holo_env.scenario_env_id(scenario), **env_kwargs)
            row = {**run_episode(method, envs[scenario], scenario, seed), "env": env_key}
            handle.write(json.dumps(row) + "\n")
            handle.flush()
            done[key_of(row)] = row
            bar.update()
            bar.set_postfix_str(f"{method} {scenario} {row['outcome']}")
    rows = [done[(*j, env_key)] for j in jobs]
    table = summarise(rows, args.methods, args.scenarios)
    print(table)
    if args.report:
        command = "python -m studies.paper_traffic " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
        seconds = sum(r["seconds"] for r in rows)
        body = (f"### {args.step}\n\n{args.note + chr(10) + chr(10) if args.note else ''}"
                f"`{command}`  \ncommit {git_commit()}, {cpu_model()}, one thread; seeds {args.seed} + 1000 * "
                f"scenario index + 0..{args.episodes - 1}; env {json.dumps(env_kwargs, sort_keys=True)}; "
                f"{seconds / max(len(rows), 1):.1f} s per episode\n\n{table}")
        write_report(Path(args.report), args.step, body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
