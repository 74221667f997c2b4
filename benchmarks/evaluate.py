"""The paper's Table I on paired episodes: ``python -m benchmarks.evaluate --help``.

Every method drives the same episodes: episode ``i`` of scenario ``s`` is reset with seed
``--seed + 1000 * s + i`` (``episode_seed``), so the initial scene is identical across methods.
Per episode: success (goal reached without collision or leaving the road), control effort (mean
per step of ``a^2 + delta^2``, physical units) and control comfort (mean per step of the squared
first difference of the control, the first step against zero). Each finished episode is appended
to ``<out>/episodes.jsonl``; a rerun skips what is there (resume after an interruption). Episodes
run in ``--workers`` processes with a progress bar; the table is written to ``<out>/table.md``
and every episode to ``<out>/episodes.csv``.

Methods (``--methods``): ``MPPI`` (vanilla), ``Prior`` (the DQN prior through ``g``), ``SAC``,
``SAC+MPPI`` and ``HOLO-MPPI`` (``agents.holo_mppi.HoloMPPI``; with ``--world-model`` the learned
residual, else the shift map alone). A method whose model is not given is skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import holo_env

METHODS = ("MPPI", "SAC", "Prior", "SAC+MPPI", "HOLO-MPPI")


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


def make_policy(method: str, env, models: dict):
    """``policy(obs) -> physical [a, delta]`` for one method on one env."""
    import torch

    torch.set_num_threads(1)
    u = env.unwrapped
    if method == "MPPI":
        from agents.mppi_policy import MPPIPolicy

        planner = MPPIPolicy(None, env)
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
    planner = HoloMPPI(policy, env, world_model=models.get("world_model"))
    return lambda obs: planner.predict(obs)[0]


def load_models(args) -> dict:
    models = {}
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
    policy = make_policy(job.method, env, models)
    controls, total, done = [], 0.0, False
    initial = env.unwrapped.ego_state().tolist()
    while not done:
        obs, reward, terminated, truncated, info = env.step(np.asarray(policy(obs), dtype=np.float32))
        controls.append(info["action"])
        total += reward
        done = terminated or truncated
    env.close()
    effort, comfort = control_metrics(np.asarray(controls))
    return {"method": job.method, "scenario": job.scenario, "episode": job.episode, "seed": job.seed,
            "success": bool(info["is_success"]), "crashed": bool(info["crashed"]), "offroad": bool(info["offroad"]),
            "steps": len(controls), "return": total, "effort": effort, "comfort": comfort,
            "manoeuvre": info["manoeuvre"], "initial_ego_state": initial}


def done_jobs(path: Path) -> set[tuple[str, str, int]]:
    if not path.exists():
        return set()
    keys = set()
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            keys.add((r["method"], r["scenario"], r["episode"]))
    return keys


def summarise(records: list[dict]) -> str:
    """Table I layout: per scenario (and overall) and method, success %, effort, comfort."""
    lines = ["| scenario | method | episodes | success (%) | ctrl effort | ctrl comfort |", "|---|---|---:|---:|---:|---:|"]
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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=100, help="per scenario")
    parser.add_argument("--seed", type=int, default=200_000)
    parser.add_argument("--prior", default="", help="SB3 DQN model of the high-level prior")
    parser.add_argument("--sac", default="", help="SB3 SAC model of the low-level baseline")
    parser.add_argument("--world-model", default="", help="ImageResidualNet state dict")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/evaluate"))
    args = parser.parse_args(argv)
    needs = {"Prior": "prior", "HOLO-MPPI": "prior", "SAC": "sac", "SAC+MPPI": "sac"}
    methods = [m for m in args.methods if m not in needs or getattr(args, needs[m])]
    for skipped in sorted(set(args.methods) - set(methods)):
        print(f"skipping {skipped}: no --{needs[skipped]} model given", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "episodes.jsonl"
    finished = done_jobs(log)
    jobs = [Job(m, s, i, episode_seed(args.seed, s, i)) for s in args.scenarios for i in range(args.episodes)
            for m in methods if (m, s, i) not in finished]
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
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    table = summarise(records)
    (args.out / "table.md").write_text(table)
    with (args.out / "episodes.csv").open("w", newline="") as f:
        fields = [k for k in records[0] if k != "initial_ego_state"] if records else []
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(records)
    print(table)


if __name__ == "__main__":
    main()
