"""Methods on the held-out scenario types: success per type on episodes no benchmark uses.

``python -m benchmarks.unseen --methods Expert --episodes 50`` drives each method on every held-out
type (``holo_env.UNSEEN_ENV_IDS``) and prints its success per type; ``--out`` writes one JSON line per
episode; ``--figure docs/images/unseen_scenarios.png --seed 0`` draws the types instead.
``run_episodes`` is the library call: a policy factory, the env IDs, the episode count and the base
seed in, one record per episode out (the zero-shot table builds on it).

Episode ``i`` of the ``k``-th ID is reset with seed ``seed + 1000 * k + i`` (``episode_seed``), the
benchmark's scheme on a base, ``UNSEEN_SEED``, that no other run uses: the benchmark's episodes start
at 200000, the held-out checks at 100000, 400000 and 500000 (``docs/experiments.md``).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np

import holo_env
from agents.cli import option, parse_config
from benchmarks.episodes import episode_seed
from benchmarks.failures import collision_kind, timeout_kind

UNSEEN_SEED = 700000
TYPE_IDS = tuple(env_id for env_id, scenarios in holo_env.UNSEEN_ENV_IDS.items() if len(scenarios) == 1)
"""The single-type IDs (``holo/TJunction-v0``, ``holo/Exit-v0``, ``holo/LaneDrop-v0``)."""

Policy = Callable[[dict], np.ndarray]  # observation -> physical [a, delta]


def run_episode(env: gym.Env, policy_factory: Callable[[gym.Env], Policy], seed: int) -> dict:
    """One episode from ``env.reset(seed=seed)``; ``policy_factory(env)`` is called after the reset."""
    obs, info = env.reset(seed=seed)
    policy = policy_factory(env)
    u = env.unwrapped
    total, terminated, truncated, speeds, distances = 0.0, False, False, [], []
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(np.asarray(policy(obs), dtype=np.float32))
        total += reward
        speeds.append(float(u.ego.speed))
        distances.append(float(np.linalg.norm(u.ego.position - u.goal)))
    crashed, timeout = bool(info["crashed"]), bool(truncated)
    detail = collision_kind(u) if crashed else timeout_kind(speeds, distances, u.config.dt) if timeout else ""
    return {"scenario": info["scenario"], "manoeuvre": info["manoeuvre"], "seed": seed,
            "success": bool(info["is_success"]), "crashed": crashed, "offroad": bool(info["offroad"]),
            "timeout": timeout, "detail": detail, "steps": len(speeds), "return": round(float(total), 6),
            "layout": {k: v for k, v in u._scenario.layout.items() if isinstance(v, (int, float, str))}}


def run_episodes(policy_factory: Callable[[gym.Env], Policy], env_ids: Sequence[str] = TYPE_IDS,
                 episodes: int = 50, seed: int = UNSEEN_SEED, env_kwargs: dict | None = None,
                 log: Callable[[str], None] | None = None) -> list[dict]:
    """``episodes`` episodes of each env ID, driven by ``policy_factory(env)`` (made once per episode).

    :param env_ids: registered IDs (any, the four's included); the ``k``-th gets seeds ``episode_seed(seed, k, i)``.
    :param env_kwargs: ``gym.make`` overrides (``traffic_profile``, ``simulation_frequency``, ...).
    :return: one record per episode: ``env_id``, ``episode``, ``scenario``, ``manoeuvre``, ``seed``,
        ``success``, ``crashed``, ``offroad``, ``timeout``, ``detail`` (``benchmarks.failures``: the
        collision's kind, the time-out's stuck / missed goal / slow), ``steps``, ``return``, ``layout``.
    """
    if episodes < 1 or episodes > 1000:
        raise ValueError(f"run_episodes: episodes must be in [1, 1000] (seeds of one ID stay below the next's), got {episodes}")
    records = []
    for index, env_id in enumerate(env_ids):
        env = gym.make(env_id, **(env_kwargs or {}))
        for episode in range(episodes):
            record = run_episode(env, policy_factory, episode_seed(seed, index, episode))
            records.append({"env_id": env_id, "episode": episode, **record})
            if log is not None:
                log(f"{env_id} {episode}: {'success' if record['success'] else failure_kind(record)}")
        env.close()
    return records


def failure_kind(record: dict) -> str:
    return ("success" if record["success"] else "crash" if record["crashed"] else "off-road" if record["offroad"]
            else "time-out" if record["timeout"] else "other")


def summary(records: Sequence[dict]) -> dict[tuple[str, str], dict]:
    """``(method, scenario) -> {"episodes", "success" [%], "crash", "offroad", "timeout"}``; a record
    without ``method`` counts as ``""``; ``scenario`` ``"overall"`` pools a method's episodes."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        for scenario in (r["scenario"], "overall"):
            groups.setdefault((r.get("method", ""), scenario), []).append(r)
    return {key: {"episodes": len(rs), "success": 100.0 * np.mean([r["success"] for r in rs]),
                  **{kind: sum(failure_kind(r) == kind for r in rs) for kind in ("crash", "off-road", "time-out")}}
            for key, rs in groups.items()}


def markdown_table(records: Sequence[dict]) -> str:
    lines = ["| method | scenario | episodes | success [%] | crash | off-road | time-out |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for (method, scenario), row in sorted(summary(records).items(), key=lambda kv: (kv[0][0], kv[0][1] == "overall")):
        lines.append(f"| {method} | {scenario} | {row['episodes']} | {row['success']:.1f} | {row['crash']} | "
                     f"{row['off-road']} | {row['time-out']} |")
    return "\n".join(lines)


def row_name(record: dict) -> str:
    """A record's row in the zero-shot table: the method, with its setup when it plans."""
    return f"{record['method']}, {record['setup']}" if record.get("setup") else record["method"]


def zero_shot_table(records: Sequence[dict]) -> str:
    """Success per held-out type and overall, one row per method (and setup, model), with the
    failures of all types counted by kind (crash / off-road / time-out)."""
    types = [s for s in holo_env.UNSEEN_SCENARIOS if any(r["scenario"] == s for r in records)]
    rows: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        rows.setdefault((row_name(r), Path(r.get("model", "")).name), []).append(r)
    lines = ["| method | model | " + " | ".join(types) + " | **overall** | crash / off-road / time-out |",
             "|---|---|" + "---:|" * (len(types) + 2)]
    for (name, model), rs in rows.items():
        cells = [f"{100 * np.mean([r['success'] for r in rs if r['scenario'] == t]):.1f}" for t in types]
        kinds = [sum(failure_kind(r) == kind for r in rs) for kind in ("crash", "off-road", "time-out")]
        lines.append(f"| {name} | {model or '-'} | " + " | ".join(cells) +
                     f" | **{100 * np.mean([r['success'] for r in rs]):.1f}** | {' / '.join(map(str, kinds))} |")
    return "\n".join(lines) + "\n"


def failure_tally(records: Sequence[dict]) -> str:
    """Per type and manoeuvre: episodes, successes and the failures by ``detail`` (collision kind,
    time-out stuck / missed goal / slow), most frequent first."""
    from collections import Counter

    lines = ["| scenario | manoeuvre | episodes | success | failures by kind |", "|---|---|---:|---:|---|"]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        groups.setdefault((r["scenario"], r["manoeuvre"]), []).append(r)
    order = holo_env.SCENARIOS + holo_env.UNSEEN_SCENARIOS
    for (scenario, manoeuvre), rs in sorted(groups.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1])):
        kinds = Counter(f"{failure_kind(r)}: {r['detail']}" if r.get("detail") else failure_kind(r)
                        for r in rs if not r["success"])
        lines.append(f"| {scenario} | {manoeuvre} | {len(rs)} | {sum(r['success'] for r in rs)} | "
                     + (", ".join(f"{k} {n}" for k, n in kinds.most_common()) or "-") + " |")
    return "\n".join(lines) + "\n"


def tabulate(records: Sequence[dict]) -> str:
    """``--tabulate``: the zero-shot table, HOLO-MPPI - MPPI per setup, and the tallies per method."""
    from benchmarks.compare import method_table

    # one record per episode of a row: a later file's replaces an earlier's (a rerun, say with details)
    unique = {(row_name(r), r.get("model", ""), r.get("traffic_profile", "default"), r["env_id"], r["episode"],
               r["seed"]): r for r in records}
    records = list(unique.values())
    parts = ["## Success per held-out type\n", zero_shot_table(records)]
    for setup in dict.fromkeys(r["setup"] for r in records if r.get("setup")):
        names = {f"MPPI, {setup}", f"HOLO-MPPI, {setup}"}
        if names <= {row_name(r) for r in records}:
            parts += [f"\n## HOLO-MPPI - MPPI, setup {setup!r} (paired episodes)\n",
                      method_table(records, f"MPPI, {setup}", f"HOLO-MPPI, {setup}")]
    for name in dict.fromkeys(row_name(r) for r in records):
        parts += [f"\n## Failures of {name}\n", failure_tally([r for r in records if row_name(r) == name])]
    return "".join(parts)


def method_factory(method: str, models: dict) -> Callable[[gym.Env], Policy]:
    """A policy factory for a benchmark method (``benchmarks.episodes.make_policy``: Expert, MPPI,
    Prior, SAC, HOLO-MPPI, SAC+MPPI with the models ``models`` holds)."""
    from benchmarks.episodes import make_policy

    return lambda env: make_policy(method, env, models)


PLANNERS = ("MPPI", "HOLO-MPPI", "SAC+MPPI")  # the methods that plan with a setup


def method_labels(method: str, args) -> dict:
    """What identifies a method's episodes besides its name: the planner setup (the planners), the
    prior / SAC model (the learned methods), the traffic profile; ``summary`` groups by them."""
    labels = {"setup": args.setup} if method in PLANNERS else {}
    paths = args.prior if method in ("Prior", "HOLO-MPPI") else args.sac if method in ("SAC", "SAC+MPPI") else ""
    if paths:
        labels["model"] = paths if isinstance(paths, str) else paths[0]  # the one make_policy uses
    return {**labels, "traffic_profile": args.traffic_profile or "default"}


def plot_types(path: Path, seed: int = 0, env_ids: Sequence[str] = TYPE_IDS, view_m: float = 50.0) -> None:
    """The README's picture of the held-out types (as ``holo_env.rollout``'s of the four): per type the
    colour render and the 80 x 80 observation image, the expert driving, when the goal first comes
    within ``view_m`` [m] of the ego (the render's window is 120 m), with the goal red, its region yellow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agents.training.expert import TrafficAwareExpert

    fig, axes = plt.subplots(2, len(env_ids), figsize=(4 * len(env_ids), 8))
    for col, env_id in enumerate(env_ids):
        env = gym.make(env_id, render_mode="rgb_array")
        obs, info = env.reset(seed=seed)
        u, expert = env.unwrapped, TrafficAwareExpert(env)
        while np.linalg.norm(u.ego.position - u.goal) > view_m:
            obs, _, terminated, truncated, info = env.step(u.meta_action_control(expert()))
            if terminated or truncated:
                break
        panels = ((env.render(), f"{info['scenario']}: {info['manoeuvre']}"),
                  (obs["image"][0], "observation image (80x80, 1 m/px)"))
        for ax, (image, title) in zip(axes[:, col], panels):
            ax.imshow(image, cmap="gray", vmin=0, vmax=255)  # the colour map is for the grey image only
            ax.set(title=title, xticks=[], yticks=[])
        env.close()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)


@dataclass(frozen=True)
class UnseenOptions:
    """The command line of ``benchmarks.unseen``."""

    methods: tuple[str, ...] = option(("Expert",), nargs="+")  # the methods to drive (benchmarks.evaluate's)
    env_ids: tuple[str, ...] = option(TYPE_IDS, nargs="+")  # registered IDs to drive
    episodes: int = option(50, low=1, high=1000)  # per env ID
    seed: int = option(UNSEEN_SEED, low=0, high=2**31)  # base seed (episode_seed)
    traffic_profile: str | None = option(None, choices=holo_env.TRAFFIC_PROFILES)  # the env's traffic (default: its default)
    simulation_frequency: float | None = None  # [Hz] the env's simulation rate (default: EnvConfig's)
    prior: tuple[str, ...] = ()  # prior model(s) (Prior, HOLO-MPPI)
    sac: tuple[str, ...] = ()  # SAC model(s) (SAC, SAC+MPPI)
    world_model: str = ""  # HOLO-MPPI's world model (default: the shift map alone)
    setup: str | None = None  # planner setup of the MPPI methods (agents.planning.setup; default: its default)
    out: Path | None = None  # write one JSON record per episode here
    quiet: bool = False  # no line per episode on stderr
    tabulate: tuple[Path, ...] | None = option(None, nargs="+", metavar="JSONL")
    """only table the records of earlier --out files: the zero-shot table, the paired HOLO-MPPI - MPPI per
    setup (benchmarks.compare) and each method's failure tally"""
    figure: Path | None = None  # only draw the types (docs/images/unseen_scenarios.png), reset with --seed


def main(argv: list[str] | None = None) -> None:
    args, _ = parse_config(UnseenOptions, argv, __doc__)
    if args.tabulate:
        print(tabulate([json.loads(line) for path in args.tabulate for line in path.read_text().splitlines()
                        if line.strip()]))
        return
    if args.figure is not None:
        plot_types(args.figure, args.seed, args.env_ids)
        print(f"saved {args.figure}")
        return

    import torch

    torch.set_num_threads(1)
    from agents.planning.setup import DEFAULT_SETUP
    from agents.provenance import command_line, cpu_model, git_commit
    from benchmarks.episodes import load_models

    args = replace(args, setup=args.setup or DEFAULT_SETUP)
    models = load_models(args)
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    commit = git_commit()  # before the run: what it ran, even if the tree moves on meanwhile
    records, start = [], time.perf_counter()
    for method in args.methods:
        labels = {"method": method, **method_labels(method, args)}
        records += [{**labels, **r} for r in run_episodes(method_factory(method, models), args.env_ids,
                                                          args.episodes, args.seed, models["env_kwargs"], log)]
    minutes = (time.perf_counter() - start) / 60
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("".join(json.dumps(r) + "\n" for r in records))
    print(f"`{command_line('benchmarks.unseen', argv)}`: {len(records)} episodes in {minutes:.1f} min, commit {commit}, "
          f"{cpu_model()}, seeds from {args.seed}, env options {models['env_kwargs'] or 'default'}")
    print(markdown_table(records))


if __name__ == "__main__":
    main()
