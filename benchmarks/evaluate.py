"""The paper's Table I on paired episodes: ``python -m benchmarks.evaluate --help``.

Every method drives the same episodes: episode ``i`` of scenario ``s`` is reset with seed
``--seed + 1000 * s + i`` (``episode_seed``), so the initial scene is identical across methods.
Per episode: success (goal reached without collision or leaving the road), control effort (mean
per step of ``a^2 + delta^2``, physical units) and control comfort (mean per step of the squared
first difference of the control, the first step against zero). Each finished episode is appended
to ``<out>/episodes.jsonl``; a rerun skips what is there (resume after an interruption). Episodes
run in ``--workers`` processes with a progress bar; the table is written to ``<out>/table.md``,
every episode to ``<out>/episodes.csv`` and a bar chart of success to ``<out>/success.png``.

Methods (``--methods``): ``MPPI`` (vanilla), ``Prior`` (the DQN prior through ``g``), ``SAC``,
``SAC+MPPI`` and ``HOLO-MPPI`` (``agents.holo_mppi.HoloMPPI``; with ``--world-model`` the learned
residual, else the shift map alone). A method whose model is not given is skipped. One model per
method: the paper's mean +- std over 10 trained models, and its FHP rows (collapsed prior runs),
need several trained seeds, which this harness does not take yet.

Terminal costs (the paper's Table II): ``--costs linear:1 saturated:5 ...`` (form ``:`` w_term),
or ``--sweep`` for all six; the methods with MPPI run every setting, the others once. Table I
uses the first setting; Table II gives, per method, the overall success of every setting, their
mean and the best. Each record also keeps the time of every control step (Table III as measured
in the episodes, with both workers busy: ``benchmarks.plan_time`` is the controlled measurement)
and the ego's path (``benchmarks.figures`` draws it).
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import holo_env
from agents.driving_cost import TERMINAL_COSTS, DrivingCostConfig
from agents.mppi import MPPIConfig

METHODS = ("MPPI", "SAC", "Prior", "SAC+MPPI", "HOLO-MPPI")
PLANNING_METHODS = ("MPPI", "SAC+MPPI", "HOLO-MPPI")  # the ones a terminal cost applies to
SWEEP = tuple(f"{form}:{w}" for form in TERMINAL_COSTS for w in (1, 5, 10))  # Table II
DEFAULT_COST = "linear:1"
NO_COST = "-"  # the cost field of a method without MPPI


def parse_cost(setting: str) -> DrivingCostConfig:
    """``"saturated:5"`` -> the driving cost with that terminal form and weight."""
    form, _, weight = setting.partition(":")
    try:
        return DrivingCostConfig(terminal=form, w_terminal=float(weight))
    except ValueError as error:
        raise ValueError(f"a cost setting is 'form:w_term' with form in {TERMINAL_COSTS}, got {setting!r}") from error


def episode_seed(base: int, scenario: str, episode: int) -> int:
    return base + 1000 * holo_env.SCENARIOS.index(scenario) + episode


def control_metrics(controls: np.ndarray) -> tuple[float, float]:
    """``(effort, comfort)`` of a ``(T, 2)`` sequence of executed ``[a, delta]``.

    effort = mean_t ||u_t||^2, comfort = mean_t ||u_t - u_{t-1}||^2 with ``u_{-1} = 0``.
    """
    controls = np.asarray(controls, dtype=float).reshape(-1, 2)
    if len(controls) == 0:
        return 0.0, 0.0
    differences = np.diff(np.vstack([np.zeros((1, 2)), controls]), axis=0)
    return float((controls**2).sum(1).mean()), float((differences**2).sum(1).mean())


@dataclass(frozen=True)
class Job:
    method: str
    scenario: str
    episode: int
    seed: int
    cost: str = NO_COST  # the terminal-cost setting of a method with MPPI


def make_policy(method: str, env, models: dict, cost: DrivingCostConfig = DrivingCostConfig()):
    """``policy(obs) -> physical [a, delta]`` for one method on one env (``cost`` for the MPPI ones)."""
    import torch

    torch.set_num_threads(1)
    u = env.unwrapped
    if method == "MPPI":
        from agents.mppi_policy import MPPIPolicy

        planner = MPPIPolicy(None, env, cost_config=cost)
        return lambda obs: planner.predict(obs)[0]
    if method == "Prior":
        model = models["prior"]
        return lambda obs: u.meta_action_control(int(model.predict(obs, deterministic=True)[0]))
    if method == "SAC":
        model = models["sac"]
        scale = u.action_space.high
        return lambda obs: np.asarray(model.predict(obs, deterministic=True)[0]) * scale
    from agents.holo_mppi import HoloMPPI

    policy = models["prior"] if method == "HOLO-MPPI" else models["sac"]
    planner = HoloMPPI(policy, env, world_model=models.get("world_model"), cost_config=cost,
                       mppi_config=models.get("mppi_config", MPPIConfig()))
    return lambda obs: planner.predict(obs)[0]


def load_models(args) -> dict:
    """The models named in ``args``, and the MPPI config of the prior-driven planners."""
    models = {}
    if getattr(args, "previous_plan_share", 0.0):
        models["mppi_config"] = MPPIConfig(previous_plan_share=args.previous_plan_share)
    if args.prior:
        from stable_baselines3 import DQN

        models["prior"] = DQN.load(args.prior, device="cpu")
    if args.sac:
        from stable_baselines3 import SAC

        models["sac"] = SAC.load(args.sac, device="cpu")
    if args.world_model:
        import torch

        from agents.world_model import ImageResidualNet

        net = ImageResidualNet().eval()
        net.load_state_dict(torch.load(args.world_model))
        models["world_model"] = net
    return models


_MODELS: dict = {}


def _init_worker(args) -> None:
    global _MODELS
    _MODELS = load_models(args)


def run_job(job: Job, models: dict | None = None) -> dict:
    """One episode of one method; the record appended to ``episodes.jsonl``."""
    import gymnasium as gym

    models = _MODELS if models is None else models
    env = gym.make(f"holo/{job.scenario.capitalize()}-v0")
    obs, info = env.reset(seed=job.seed)
    cost = parse_cost(job.cost) if job.cost != NO_COST else DrivingCostConfig()
    policy = make_policy(job.method, env, models, cost)
    controls, path, step_ms, total, done = [], [], [], 0.0, False
    initial = env.unwrapped.ego_state().tolist()
    while not done:
        path.append(env.unwrapped.ego.position.round(2).tolist())
        start = time.perf_counter()
        action = np.asarray(policy(obs), dtype=np.float32)
        step_ms.append(round(1e3 * (time.perf_counter() - start), 3))
        obs, reward, terminated, truncated, info = env.step(action)
        controls.append(info["action"])
        total += reward
        done = terminated or truncated
    path.append(env.unwrapped.ego.position.round(2).tolist())
    env.close()
    effort, comfort = control_metrics(np.asarray(controls))
    return {"method": job.method, "scenario": job.scenario, "episode": job.episode, "seed": job.seed,
            "cost": job.cost, "success": bool(info["is_success"]), "crashed": bool(info["crashed"]),
            "offroad": bool(info["offroad"]), "steps": len(controls), "return": total, "effort": effort,
            "comfort": comfort, "manoeuvre": info["manoeuvre"], "initial_ego_state": initial, "path": path,
            "step_ms": step_ms}


def cost_setting(record: dict) -> str:
    """A record's cost setting (records written before the sweep existed have none: the default)."""
    return record.get("cost", DEFAULT_COST if record["method"] in PLANNING_METHODS else NO_COST)


def at_cost(records: list[dict], cost: str) -> list[dict]:
    """The records of the MPPI methods at setting ``cost`` and those of the methods without MPPI."""
    return [r for r in records if cost_setting(r) in (cost, NO_COST)]


def job_key(record: dict) -> tuple[str, str, int, str]:
    return record["method"], record["scenario"], record["episode"], cost_setting(record)


def read_log(path: Path) -> list[dict]:
    """The records of ``episodes.jsonl``, one per job: a job logged twice (two runs merged into one
    log) counts once, as first logged."""
    if not path.exists():
        return []
    records, seen = [], set()
    for line in path.read_text().splitlines():
        if line.strip():
            record = json.loads(line)
            if job_key(record) not in seen:
                seen.add(job_key(record))
                records.append(record)
    return records


def done_jobs(path: Path) -> set[tuple[str, str, int, str]]:
    return {job_key(r) for r in read_log(path)}


def summarise(records: list[dict], cost: str = DEFAULT_COST) -> str:
    """Table I layout: per scenario (and overall) and method, success %, effort, comfort; the MPPI
    methods at terminal-cost setting ``cost``."""
    lines = ["| scenario | method | episodes | success (%) | ctrl effort | ctrl comfort |", "|---|---|---:|---:|---:|---:|"]
    records = at_cost(records, cost)
    methods = [m for m in METHODS if any(r["method"] == m for r in records)]
    for scenario in ("overall", *holo_env.SCENARIOS):
        for method in methods:
            rows = [r for r in records if r["method"] == method and scenario in ("overall", r["scenario"])]
            if not rows:
                continue
            success = 100 * np.mean([r["success"] for r in rows])
            effort, comfort = (np.mean([r[k] for r in rows]) for k in ("effort", "comfort"))
            lines.append(f"| {scenario} | {method} | {len(rows)} | {success:.1f} | {effort:.2f} | {comfort:.2f} |")
    return "\n".join(lines) + "\n"


def sweep_table(records: list[dict]) -> str:
    """Table II layout: overall success (%) per method and terminal-cost setting, with the mean and
    best over the settings, on the episodes that every setting of the method ran (a method without
    MPPI: on the episodes some planning method ran in every setting); empty unless some MPPI
    method ran more than one setting."""
    costs = sorted({cost_setting(r) for r in records} - {NO_COST}, key=lambda c: (SWEEP + (c,)).index(c))
    if len(costs) < 2:
        return ""
    lines = ["| method | episodes | " + " | ".join(costs) + " | mean | best |", "|---|---:|" + "---:|" * (len(costs) + 2)]
    ran = {(r["method"], r["scenario"], r["episode"], cost_setting(r)) for r in records}
    swept = {(s, e) for m, s, e, c in ran if c != NO_COST and all((m, s, e, other) in ran for other in costs)}
    for method in [m for m in METHODS if any(r["method"] == m for r in records)]:
        rows = [r for r in records if r["method"] == method]
        if method not in PLANNING_METHODS:
            rows = [r for r in rows if (r["scenario"], r["episode"]) in swept] or rows
            success = 100 * np.mean([r["success"] for r in rows])
            lines.append(f"| {method} | {len(rows)} | " + " | ".join("" for _ in costs) + f" | {success:.1f} | {success:.1f} |")
            continue
        # paired: only the episodes that every setting of this method ran
        ran = {c: {(r["scenario"], r["episode"]) for r in rows if cost_setting(r) == c} for c in costs}
        common = set.intersection(*[keys for keys in ran.values() if keys])
        per_cost = {c: [r["success"] for r in rows if cost_setting(r) == c and (r["scenario"], r["episode"]) in common]
                    for c in costs}
        rates = {c: 100 * np.mean(v) for c, v in per_cost.items() if v}
        cells = [f"{rates[c]:.1f}" if c in rates else "" for c in costs]
        lines.append(f"| {method} | {len(common)} | " + " | ".join(cells) + f" | {np.mean(list(rates.values())):.1f} | "
                     f"{max(rates.values()):.1f} |")
    return "\n".join(lines) + "\n"


def timing_table(records: list[dict], cost: str = DEFAULT_COST) -> str:
    """Table III as measured in the episodes: median +- std of one control step per method [ms]."""
    lines = ["| method | steps | median ± std (ms) |", "|---|---:|---:|"]
    records = [r for r in at_cost(records, cost) if r.get("step_ms")]
    for method in [m for m in METHODS if any(r["method"] == m for r in records)]:
        ms = np.concatenate([r["step_ms"] for r in records if r["method"] == method])
        lines.append(f"| {method} | {len(ms)} | {np.median(ms):.2f} ± {np.std(ms):.2f} |")
    return "\n".join(lines) + "\n"


def record_session(args, jobs: int, wall_time_s: float, argv=None) -> None:
    """Append this invocation (command, commit, machine, models, wall time) to ``<out>/sessions.jsonl``."""
    import datetime
    import shlex

    from benchmarks._report import cpu_model, git_commit

    command = "python -m benchmarks.evaluate " + shlex.join(sys.argv[1:] if argv is None else argv)
    session = {"command": command, "commit": git_commit(), "cpu": cpu_model(), "workers": args.workers,
               "episodes_run": jobs, "wall_time_s": round(wall_time_s, 1),
               "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "models": {k: getattr(args, k) for k in ("prior", "sac", "world_model") if getattr(args, k)}}
    if args.previous_plan_share:
        session["previous_plan_share"] = args.previous_plan_share
    with (args.out / "sessions.jsonl").open("a") as f:
        f.write(json.dumps(session) + "\n")


def report_header(out: Path) -> str:
    """Where the episodes of ``out`` came from: every invocation that added some."""
    path = out / "sessions.jsonl"
    sessions = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    if not sessions:
        return ""
    lines = ["# Paired evaluation (the paper's Table I layout)", "",
             f"Episodes from {len(sessions)} invocation(s), {sum(s['wall_time_s'] for s in sessions) / 60:.1f} min "
             "of wall time in all:", ""]
    for s in sessions:
        models = ", ".join(f"{k} `{v}`" for k, v in s["models"].items()) or "none"
        if s.get("previous_plan_share"):
            models += f"; previous_plan_share {s['previous_plan_share']}"
        lines.append(f"- `{s['command']}`: {s['episodes_run']} episodes, {s['wall_time_s'] / 60:.1f} min, "
                     f"{s['workers']} worker(s), commit `{s['commit']}`, {s['finished']}, {s['cpu']}; models: {models}")
    return "\n".join(lines) + "\n\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=100, help="per scenario")
    parser.add_argument("--seed", type=int, default=200_000)
    parser.add_argument("--prior", default="", help="SB3 DQN model of the high-level prior")
    parser.add_argument("--sac", default="", help="SB3 SAC model of the low-level baseline")
    parser.add_argument("--world-model", default="", help="ImageResidualNet state dict")
    parser.add_argument("--costs", nargs="+", default=[DEFAULT_COST],
                        help="terminal-cost settings form:w_term for the MPPI methods; Table I uses the first")
    parser.add_argument("--sweep", action="store_true", help=f"all six settings of Table II: {' '.join(SWEEP)}")
    parser.add_argument("--previous-plan-share", type=float, default=0.0,
                        help="SAC+MPPI and HOLO-MPPI: share of samples around the shifted previous plan "
                             "(an extension, agents.mppi; the paper: 0). Use its own --out")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/evaluate"))
    parser.add_argument("--report", type=Path, default=None, help="also write the tables here (e.g. benchmarks/results/)")
    args = parser.parse_args(argv)
    costs = list(SWEEP) if args.sweep else args.costs
    for setting in costs:
        try:
            parse_cost(setting)
        except ValueError as error:
            parser.error(str(error))
    needs = {"Prior": "prior", "HOLO-MPPI": "prior", "SAC": "sac", "SAC+MPPI": "sac"}
    methods = [m for m in args.methods if m not in needs or getattr(args, needs[m])]
    for skipped in sorted(set(args.methods) - set(methods)):
        print(f"skipping {skipped}: no --{needs[skipped]} model given", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "episodes.jsonl"
    finished = done_jobs(log)
    jobs = [Job(m, s, i, episode_seed(args.seed, s, i), c) for s in args.scenarios for i in range(args.episodes)
            for m in methods for c in (costs if m in PLANNING_METHODS else [NO_COST]) if (m, s, i, c) not in finished]
    started = time.time()
    with log.open("a") as f, tqdm(total=len(jobs), desc="episodes", file=sys.stderr) as bar:
        if args.workers > 1 and len(jobs) > 1:
            with mp.get_context("forkserver").Pool(args.workers, initializer=_init_worker, initargs=(args,)) as pool:
                for record in pool.imap_unordered(run_job, jobs):
                    f.write(json.dumps(record) + "\n")
                    f.flush()
                    bar.update()
        else:
            models = load_models(args)
            for job in jobs:
                f.write(json.dumps(run_job(job, models)) + "\n")
                f.flush()
                bar.update()
    if jobs:
        record_session(args, len(jobs), time.time() - started, argv)
    records = read_log(log)
    table = report_header(args.out) + summarise(records, costs[0])
    sweep = sweep_table(records)
    if sweep:
        table += f"\nTerminal-cost sweep (Table II), overall success (%):\n\n{sweep}"
    table += f"\nTime of one control step in these episodes (Table III; MPPI methods at {costs[0]}):\n\n" \
        + timing_table(records, costs[0])
    (args.out / "table.md").write_text(table)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(table)
    from benchmarks.figures import plot_success

    plot_success(records, args.out / "success.png", costs[0])
    with (args.out / "episodes.csv").open("w", newline="") as f:
        fields = [k for k in records[0] if k not in ("initial_ego_state", "path", "step_ms")] if records else []
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(records)
    print(table)


if __name__ == "__main__":
    main()
