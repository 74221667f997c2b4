"""Our planner on highway-env's own envs: an SB3 DQN alone, refined by ``MPPIWrapper``, MPPI alone, our prior.

``python -m benchmarks.stock_envs --out runs/stock_bench --episodes 100 --workers 2`` plays, on each of
``agents.training.train_highway_dqn.STOCK_ENVS`` (with its ``STOCK_OVERRIDES``), the episodes of seeds
``0..N-1`` for every method (``METHODS``, paired: the same seeds): ``dqn`` (``models/dqn_<env>.zip``,
highway-env's SB3 recipe) untouched; ``dqn+mppi`` its actions as the prior of
``MPPIWrapper(env, action="high")``; ``mppi`` vanilla MPPI (``action="none"``); ``prior+mppi`` our
DAgger prior zero-shot on our observation drawn from the stock state (``action="meta"``). Each
episode is a line of ``<out>/episodes.jsonl`` (resumed); ``--report PATH`` writes the tables: crash
rate, mean speed, return, arrival, paired differences with 95% intervals, time per control step.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import statistics
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.cli import option, parse_config
from agents.provenance import command_line, cpu_model, git_commit, package_version
from agents.training.state_files import append_line, claim_folder, read_lines
from agents.training.train_highway_dqn import STOCK_ENVS, STOCK_OVERRIDES, make_stock_env

METHODS = ("dqn", "dqn+mppi", "mppi", "prior+mppi")
WRAPPER_ACTION = {"dqn+mppi": "high", "mppi": "none", "prior+mppi": "meta"}  # MPPIWrapper(action=) of each
MODELS = Path(__file__).resolve().parents[1] / "models"
PRIOR = MODELS / "prior_dagger.zip"


def model_path(env_id: str, method: str = "dqn") -> Path | None:
    """The model a method's agent is: the env's DQN, our prior, or none (vanilla MPPI)."""
    return {"mppi": None, "prior+mppi": PRIOR}.get(method, MODELS / f"dqn_{env_id}.zip")


def play(env_id: str, method: str, seeds: list[int], sets: tuple[str, ...] = ()) -> list[dict]:
    """One record per episode of ``seeds``; ``sets``: planner overrides after ``STOCK_PLANNER``."""
    import torch
    from stable_baselines3 import DQN

    from wrappers.stock import STOCK_PLANNER, MPPIWrapper

    warnings.filterwarnings("ignore", module="highway_env")
    torch.set_num_threads(1)
    env = make_stock_env(env_id)
    if method != "dqn":
        env = MPPIWrapper(env, action=WRAPPER_ACTION[method], planner_overrides=STOCK_PLANNER + sets)
    path = model_path(env_id, method)
    model = DQN.load(path, device="cpu") if path is not None else None
    records = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        done, total, speeds, plans, plan_time, arrived = False, 0.0, [], 0, 0.0, False
        start = time.perf_counter()
        while not done:
            action = int(model.predict(obs, deterministic=True)[0]) if model is not None else 0
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            speeds.append(float(info["speed"]))
            arrived = arrived or bool(info.get("rewards", {}).get("arrived_reward", False))
            if "mppi" in info:
                plans += info["mppi"]["plans"]
                plan_time += info["mppi"]["plan_time_s"]
            done = terminated or truncated
        records.append({"env": env_id, "method": method, "setting": setting_label(method, sets), "seed": seed, "crashed": bool(info["crashed"]),
                        "arrived": arrived if env_id.startswith("intersection") else None, "return": total,
                        "mean_speed": float(np.mean(speeds)), "steps": len(speeds),
                        "plan_ms": 1000 * plan_time / plans if plans else None,
                        "wall_s": time.perf_counter() - start})
    env.close()
    return records


def setting_label(method: str, sets) -> str:
    return "" if method == "dqn" or not sets else " ".join(sets)


def _play(job):
    return play(*job)


def run(args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "episodes.jsonl"
    sets = tuple(args.set)
    done = {(r["env"], r["method"], r["setting"], r["seed"]) for r in read_lines(log)} if log.exists() else set()
    for env_id in args.envs:
        for method in args.methods:
            path = model_path(env_id, method)
            if path is not None and not path.exists():
                hint = f"python -m agents.training.train_highway_dqn --env {env_id} --ship dqn_{env_id}" \
                    if method != "prior+mppi" else "a source checkout has it"
                raise SystemExit(f"error: no model for {method} on {env_id}: {path} is missing ({hint})")
    jobs = []
    for env_id in args.envs:
        for method in args.methods:
            label = setting_label(method, sets)
            seeds = range(args.first_seed, args.first_seed + args.episodes)
            todo = [s for s in seeds if (env_id, method, label, s) not in done]
            jobs += [(env_id, method, todo[i:i + args.chunk], sets) for i in range(0, len(todo), args.chunk)]
    if not jobs:
        print("every episode is played already", flush=True)
        return
    meta = {"command": command_line("benchmarks.stock_envs", None), "commit": git_commit(), "cpu": cpu_model(),
            "highway_env": package_version("highway-env"), "started": time.strftime("%Y-%m-%d %H:%M")}
    append_line(out / "sessions.jsonl", json.dumps(meta))
    from tqdm import tqdm

    total = sum(len(job[2]) for job in jobs)
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool, tqdm(total=total, unit="episode") as bar:
        for records in pool.imap_unordered(_play, jobs):
            for record in records:
                append_line(log, json.dumps(record))
            bar.update(len(records))


def wilson(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson interval of a rate, in percent."""
    if n == 0:
        return math.nan, math.nan
    z, p = 1.96, successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, 100 * (centre - half)), min(100.0, 100 * (centre + half))


def paired_difference(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """Mean of ``b - a`` over pairs and its 95% normal interval."""
    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    half = 1.96 * d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else math.nan
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


def report(out: Path) -> str:
    records = list(read_lines(out / "episodes.jsonl"))
    sessions = list(read_lines(out / "sessions.jsonl"))
    by = {}
    for r in records:
        by.setdefault((r["env"], r["method"], r["setting"]), {})[r["seed"]] = r
    envs = [e for e in STOCK_ENVS if any(k[0] == e for k in by)]
    lines = ["# Our planner on highway-env's own envs", "",
             f"Made by `python -m benchmarks.stock_envs --out {out} --report <this file>` from the runs of "
             + ", ".join(f"`{s['command']}` (`{s['commit']}`, {s['started']})" for s in sessions[-3:])
             + f"; CPU: {sessions[-1]['cpu'] if sessions else 'unknown'}, highway-env "
             + f"{sessions[-1]['highway_env'] if sessions else '?'}.", "",
             "Episodes of seeds 0..N-1 on each env, the same seeds for every method (paired). `dqn`: "
             "`models/dqn_<env>.zip` alone; `dqn+mppi`: its actions as the prior of "
             "`wrappers.MPPIWrapper(env, action=\"high\")`; `mppi`: `MPPIWrapper(env, action=\"none\")`; "
             "`prior+mppi`: our DAgger prior `models/prior_dagger.zip` zero-shot, its meta-actions refined by "
             "`MPPIWrapper(env, action=\"meta\")` (the section at the end). "
             "Rates in %, with 95% Wilson intervals; speed in m/s (the env's `info[\"speed\"]` per agent step); "
             "return: the env's own reward summed; plan: the median over episodes of the planner's mean time per "
             "control step (5 Hz, one core each; the workers share the machine, so these times are loaded).", "",
             "| env | method | episodes | crashes % | mean speed | return | arrived % | plan ms |",
             "|---|---|---:|---|---:|---:|---:|---:|"]
    for env_id in envs:
        for env_, method, setting in sorted(k for k in by if k[0] == env_id):
            rows = list(by[(env_, method, setting)].values())
            name = f"{method} ({setting})" if setting else method
            n, crashes = len(rows), sum(r["crashed"] for r in rows)
            low, high = wilson(crashes, n)
            arrived = [r["arrived"] for r in rows if r["arrived"] is not None]
            plan = [r["plan_ms"] for r in rows if r["plan_ms"] is not None]
            arrival = f"{100 * statistics.fmean(arrived):.0f}" if arrived else "-"
            plan_ms = f"{statistics.median(plan):.1f}" if plan else "-"
            lines.append(f"| {env_id} | {name} | {n} | {100 * crashes / n:.0f} [{low:.0f}, {high:.0f}] | "
                         f"{statistics.fmean(r['mean_speed'] for r in rows):.1f} | "
                         f"{statistics.fmean(r['return'] for r in rows):.2f} | {arrival} | {plan_ms} |")
    lines += ["", "Paired differences against the DQN alone (same seeds; 95% normal interval of the mean "
              "difference): crash rate in points, mean speed in m/s.", "",
              "| env | method | pairs | crashes, points | mean speed |", "|---|---|---:|---|---|"]
    for env_id in envs:
        base = by.get((env_id, "dqn", ""), {})
        for env_, method, setting in sorted(k for k in by if k[0] == env_id and k[1] != "dqn"):
            other = by[(env_, method, setting)]
            seeds = sorted(set(base) & set(other))
            if len(seeds) < 2:
                continue
            crash = paired_difference([100 * base[s]["crashed"] for s in seeds], [100 * other[s]["crashed"] for s in seeds])
            speed = paired_difference([base[s]["mean_speed"] for s in seeds], [other[s]["mean_speed"] for s in seeds])
            name = f"{method} ({setting})" if setting else method
            lines.append(f"| {env_id} | {name} | {len(seeds)} | {crash[0]:+.0f} [{crash[1]:+.0f}, {crash[2]:+.0f}] | "
                         f"{speed[0]:+.1f} [{speed[1]:+.1f}, {speed[2]:+.1f}] |")
    lines += ["", "## Against the goals", "",
              "With the wrapper the DQN should crash at most half as often as alone at a mean speed no lower "
              "(the paired interval of the crash difference excluding zero where the DQN crashes in more than "
              "10%); vanilla MPPI should crash in at most 5% of `highway-fast-v0` episodes at >= 90% of the "
              "DQN's mean speed; a control step (the planner's call) should take <= 5 ms.", "",
              "| env | DQN crashes % | with the wrapper | at most half | speed no lower | interval excludes 0 | plan ms |",
              "|---|---:|---:|---|---|---|---:|"]
    for env_id in envs:
        base, refined = by.get((env_id, "dqn", ""), {}), by.get((env_id, "dqn+mppi", ""), {})
        seeds = sorted(set(base) & set(refined))
        if len(seeds) < 2:
            continue
        a = [100 * base[s]["crashed"] for s in seeds]
        b = [100 * refined[s]["crashed"] for s in seeds]
        crash = paired_difference(a, b)
        speed = paired_difference([base[s]["mean_speed"] for s in seeds], [refined[s]["mean_speed"] for s in seeds])
        plan = statistics.median(refined[s]["plan_ms"] for s in seeds)
        needs_ci = statistics.fmean(a) > 10
        lines.append(f"| {env_id} | {statistics.fmean(a):.0f} | {statistics.fmean(b):.0f} | "
                     f"{_yes(statistics.fmean(b) <= 0.5 * statistics.fmean(a))} | {_yes(speed[0] >= 0)} ({speed[0]:+.1f}) | "
                     f"{_yes(crash[2] < 0) if needs_ci else 'not needed'} | {plan:.1f} |")
    vanilla, base = by.get(("highway-fast-v0", "mppi", ""), {}), by.get(("highway-fast-v0", "dqn", ""), {})
    if vanilla and base:
        crashes = 100 * statistics.fmean(r["crashed"] for r in vanilla.values())
        ratio = statistics.fmean(r["mean_speed"] for r in vanilla.values()) / statistics.fmean(
            r["mean_speed"] for r in base.values())
        lines += ["", f"Vanilla MPPI on `highway-fast-v0`: {crashes:.0f}% crashes ({_yes(crashes <= 5)}), "
                      f"{100 * ratio:.0f}% of the DQN's mean speed ({_yes(ratio >= 0.9)})."]
    lines += ["", "## Our prior, zero-shot", "",
              "`prior+mppi` is the prior of HOLO-MPPI, trained by DAgger on our four scenarios at up to 9 m/s, "
              "never on a stock env: the wrapper draws our observation from the stock state "
              "(`StockEnvView.holo_observation`: the 10 x 7 ego-frame kinematics, the 80 x 80 bird's-eye view of "
              "the env's lanes, the goal: the intersection's and roundabout's destinations, else a point 150 m ahead "
              "along the lane) and its meta-actions go through `g` with the env's target speeds, refined by MPPI as "
              "the DQN's are. It is not HOLO-MPPI: the prior is asked once per agent step (1 Hz on four of the envs; "
              "ours ask it at 5 Hz), not rolled out through the world model over the horizon. Our speeds are scaled "
              "by 20 m/s: at highway speeds the ego's own reads 1-1.5, where the prior "
              "saw at most 0.45, and every relative speed clips at 20 m/s; at `intersection-v0`'s speeds (0 / 4.5 / "
              "9 m/s, our grid) it sees what it was trained on."]
    overrides = "; ".join(f"`{k}`: `{json.dumps(v)}`" for k, v in STOCK_OVERRIDES.items())
    lines += ["", f"Env configs: the stock ones, except {overrides} (`agents.training.train_highway_dqn.STOCK_OVERRIDES` says why)."]
    return "\n".join(lines) + "\n"


def _yes(ok: bool) -> str:
    return "yes" if ok else "**no**"


@dataclass(frozen=True)
class StockEnvsOptions:
    """The command line of ``benchmarks.stock_envs``."""

    out: str = option()  # folder of episodes.jsonl (resumed when it exists)
    envs: tuple[str, ...] = option(tuple(STOCK_ENVS), choices=STOCK_ENVS, nargs="+")  # the highway-env IDs to play
    methods: tuple[str, ...] = option(METHODS, choices=METHODS, nargs="+")  # the agents to play them with
    episodes: int = option(100, low=1, high=10**6)  # episodes per env and method
    first_seed: int = option(0, low=0, high=2**31)  # seeds first..first+N-1 (tuning: not the benchmark's)
    workers: int = option(1, low=1, high=4096)  # processes (one core each)
    chunk: int = option(10, low=1, high=10**6)  # episodes per job
    set: tuple[str, ...] = option((), extend=True, metavar="FIELD=VALUE")
    """planner overrides after wrappers.stock.STOCK_PLANNER (an ablation: its own rows)"""
    report: str | None = None  # write the report here (from every episode in --out) and play nothing


def main(argv=None) -> None:
    args, _ = parse_config(StockEnvsOptions, argv, __doc__)
    if args.report:
        text = report(Path(args.out))
        Path(args.report).write_text(text)
        print(text)
        return
    Path(args.out).mkdir(parents=True, exist_ok=True)
    with claim_folder(Path(args.out)):
        run(args)


if __name__ == "__main__":
    main()
