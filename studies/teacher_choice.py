"""Which teacher a DAgger prior learns more from on the paper traffic: the privileged expert or the
observed-state one (``agents.training.expert``), at the same budget and seed.

``studies.imitation_split`` shows the observed-state expert below the privileged one (82.0 against 90.5
on the paper traffic) but never crashing, where the prior crashes often: a teacher the student can
follow may teach it more. Each run is ``agents.training.train_dagger --teacher`` from scratch; the
final priors then drive the same benchmark episodes as ``studies.imitation_split``.

    python -m studies.teacher_choice train --teacher observed --out-dir runs/teacher_observed
    python -m studies.teacher_choice train --teacher privileged --out-dir runs/teacher_privileged
    python -m studies.teacher_choice report runs/teacher_privileged runs/teacher_observed --episodes 50
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from agents.provenance import cpu_model, git_commit

# the pilot's budget: a short DAgger run on the paper traffic (the shipped priors had ten iterations of both)
DAGGER_OPTIONS = ["--traffic-profiles", "paper", "--episodes", "48", "--eval-episodes", "5"]
SCENARIOS = ("straight", "merge", "roundabout", "intersection")


def train(teacher: str, out_dir: str, seed: int, iterations: int, resume: bool) -> None:
    import agents.training.train_dagger as dagger

    dagger.main(["--out-dir", out_dir, "--seed", str(seed), "--iterations", str(iterations), "--teacher", teacher,
                 *DAGGER_OPTIONS] + (["--resume"] if resume else []))


def run_prior(job: tuple[str, str, int]) -> dict:
    """Episode ``i`` of Table I's seeds of ``scenario`` on the paper traffic, driven by the prior ``path``."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN

    import holo_env
    from benchmarks.episodes import episode_seed

    torch.set_num_threads(1)
    path, scenario, i = job
    env = gym.make(holo_env.scenario_env_id(scenario), traffic_profile="paper")
    obs, info = env.reset(seed=episode_seed(200000, scenario, i))
    model, u, done = DQN.load(path, device="cpu"), env.unwrapped, False
    while not done:
        obs, _, terminated, truncated, info = env.step(u.meta_action_control(int(model.predict(obs, deterministic=True)[0])))
        done = terminated or truncated
    env.close()
    return {"model": path, "scenario": scenario, "episode": i, "success": bool(info["is_success"]),
            "crashed": bool(info["crashed"])}


def report(runs: list[str], episodes: int, workers: int, out: Path) -> str:
    jobs = [(str(Path(run) / "final_model.zip"), s, i) for run in runs for s in SCENARIOS for i in range(episodes)]
    with ProcessPoolExecutor(workers) as pool:
        records = list(pool.map(run_prior, jobs))
    lines = ["# Which teacher: DAgger on the privileged expert or on the observed-state expert", "",
             f"`python -m studies.teacher_choice report {' '.join(runs)} --episodes {episodes}` at `{git_commit()}` "
             f"on {cpu_model()}; each run `train_dagger {' '.join(DAGGER_OPTIONS)}` from scratch, its teacher "
             "swapped (iterations and states: the run's `config.json` and `eval.csv`); the paper traffic, "
             f"the first {episodes} of Table I's seeds per scenario. Success % (crashes %).", "",
             "| run | teacher | mean | " + " | ".join(SCENARIOS) + " |", "|---|---|---:|" + "---:|" * len(SCENARIOS)]
    for run in runs:
        rows = [r for r in records if r["model"].startswith(str(Path(run)))]
        teacher = json.loads((Path(run) / "teacher.json").read_text())["teacher"] if (Path(run) / "teacher.json").exists() else "?"
        cells = []
        for s in SCENARIOS:
            mine = [r for r in rows if r["scenario"] == s]
            cells.append(f"{100 * sum(r['success'] for r in mine) / len(mine):.0f} "
                         f"({100 * sum(r['crashed'] for r in mine) / len(mine):.0f})")
        mean = 100 * sum(r["success"] for r in rows) / len(rows)
        lines.append(f"| `{run}` | {teacher} | {mean:.1f} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    out.write_text(text)
    return text


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m studies.teacher_choice", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("train", help="one DAgger run with the given teacher")
    run.add_argument("--teacher", choices=("privileged", "observed"), required=True)
    run.add_argument("--out-dir", required=True)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--iterations", type=int, default=4)
    run.add_argument("--resume", action="store_true", help="go on with the run in --out-dir (to more --iterations)")
    tab = commands.add_parser("report", help="drive the runs' final priors on the benchmark episodes")
    tab.add_argument("runs", nargs="+")
    tab.add_argument("--episodes", type=int, default=50)
    tab.add_argument("--workers", type=int, default=2)
    tab.add_argument("--out", type=Path, default=Path("studies/results/teacher_choice.md"))
    args = parser.parse_args(argv)
    if args.command == "train":
        train(args.teacher, args.out_dir, args.seed, args.iterations, args.resume)
        (Path(args.out_dir) / "teacher.json").write_text(json.dumps({"teacher": args.teacher}))
    else:
        missing = [r for r in args.runs if not (Path(r) / "final_model.zip").exists()]
        if missing:
            parser.error(f"no final_model.zip in {missing}: train them first")
        print(report(args.runs, args.episodes, args.workers, args.out))


if __name__ == "__main__":
    sys.exit(main())
