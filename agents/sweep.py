"""One training run per seed, here or on a Ray cluster: ``python -m agents.sweep --help``.

    python -m agents.sweep --algorithm dagger --seeds 0 1 2 3 --out-dir runs/sweep_dagger
    python -m agents.sweep --algorithm sac --seeds 0 1 --backend ray --address auto -- --total-steps 200000

Each seed runs the algorithm's own CLI (``agents.training.train_prior`` for dqn, ``train_sac``,
``train_dagger``) with ``--out-dir <out-dir>/<algorithm>_s<seed> --seed <seed> --resume`` and the
options after ``--``; so a run has its checkpoints and resumes from them, and a sweep submitted
again continues each run where it stopped (a finished one just reloads). ``--backend local``
runs ``--jobs`` seeds at a time in subprocesses; ``--backend ray`` makes each seed a Ray task
of one CPU, retried (``--resume`` again) when its worker dies. On a cluster the out-dir must be
on a file system every node sees. At the end, ``<out-dir>/sweep.md``: the last held-out
evaluation of each seed per scenario, its steps and its wall time.
"""

from __future__ import annotations

import csv
import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.cli import option, parse_config
from agents.provenance import REPO_ROOT
from holo_env import SCENARIOS

MODULES = {"dqn": "agents.training.train_prior", "sac": "agents.training.train_sac",
           "dagger": "agents.training.train_dagger"}


def seed_command(algorithm: str, seed: int, out_dir: Path, options: list[str]) -> list[str]:
    """The CLI call of one seed; ``--resume`` always: a run with nothing to resume starts afresh."""
    progress = [] if algorithm == "dagger" else ["--no-progress-bar"]  # DAgger's bars go to its log
    return [sys.executable, "-m", MODULES[algorithm], "--out-dir", str(out_dir), "--seed", str(seed),
            "--resume", *progress, *options]


def run_commands(commands: dict[str, list[str]], logs: dict[str, Path], jobs: int, cwd: Path = REPO_ROOT) -> dict[str, int]:
    """Run every command (``name -> argv``), ``jobs`` at a time, each with its output in ``logs[name]``;
    returns every exit status (a failed run does not stop the others)."""
    pending, running, status = list(commands), {}, {}
    while pending or running:
        while pending and len(running) < jobs:
            name = pending.pop(0)
            logs[name].parent.mkdir(parents=True, exist_ok=True)
            with logs[name].open("a") as log:
                print(f"starting {name}: {shlex.join(commands[name])}", file=sys.stderr)
                running[name] = subprocess.Popen(commands[name], stdout=log, stderr=subprocess.STDOUT, cwd=cwd)
        time.sleep(1)
        for name, process in list(running.items()):
            if process.poll() is not None:
                status[name] = process.returncode
                del running[name]
                print(f"{name} ended (exit {process.returncode})", file=sys.stderr)
    return status


def _run_seed_task(command: list[str], log: str, cwd: str) -> int:
    """A Ray task: one seed's CLI in a subprocess on whichever node runs it."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        return subprocess.run(command, stdout=f, stderr=subprocess.STDOUT, cwd=cwd).returncode


def run_on_ray(commands: dict[str, list[str]], logs: dict[str, Path], address: str | None, cpus: int) -> dict[str, int]:
    """``run_commands`` with each command a Ray task of one CPU (retried after its worker's death)."""
    import ray

    from agents.ray_cluster import MAX_RETRIES, connect

    started = connect(address, cpus)
    try:
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_run_seed_task)
        refs = {name: task.remote(command, str(logs[name].resolve()), str(REPO_ROOT))
                for name, command in commands.items()}
        return dict(zip(refs, ray.get(list(refs.values()))))
    finally:
        if started:
            ray.shutdown()


def last_evaluation(run_dir: Path) -> tuple[int, dict[str, float]]:
    """``(timesteps, {scenario: success})`` of the last row group of ``eval.csv`` (DQN, SAC or DAgger)."""
    path = Path(run_dir) / "eval.csv"
    if not path.exists():
        return 0, {}
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return 0, {}
    last = max(int(r["timesteps"]) for r in rows)
    return last, {r["scenario"]: float(r["success_rate"]) for r in rows if int(r["timesteps"]) == last}


def summary(runs: dict[int, Path], status: dict[int, int]) -> str:
    """The sweep's markdown table: per seed its last evaluation, steps and wall time."""
    lines = ["| seed | exit | steps | wall time (min) | " + " | ".join(SCENARIOS) + " | overall |",
             "|---:|---:|---:|---:|" + "---:|" * (len(SCENARIOS) + 1)]
    overall = []
    for seed, run_dir in runs.items():
        steps, success = last_evaluation(run_dir)
        state = Path(run_dir) / "status.json"
        wall = json.loads(state.read_text()).get("wall_time_s", 0.0) / 60 if state.exists() else 0.0
        cells = [f"{100 * success[s]:.0f}%" if s in success else "-" for s in SCENARIOS]
        mean = np.mean([success[s] for s in SCENARIOS]) if set(SCENARIOS) <= set(success) else None
        if mean is not None:
            overall.append(mean)
        lines.append(f"| {seed} | {status.get(seed, '-')} | {steps:,} | {wall:.1f} | " + " | ".join(cells)
                     + f" | {'-' if mean is None else f'{100 * mean:.1f}%'} |")
    if overall:
        lines.append(f"\nOverall over {len(overall)} seeds: {100 * np.mean(overall):.1f} ± {100 * np.std(overall):.1f}% "
                     "(held-out evaluation of each run's eval.csv, 10 episodes per scenario by default).")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class SweepOptions:
    """The command line of ``agents.sweep``."""

    algorithm: str = option(choices=list(MODULES))  # the trainer of every seed
    seeds: tuple[int, ...] = option(nargs="+")  # one run per seed
    out_dir: Path | None = None  # default: runs/sweep_<algorithm>
    backend: str = option("local", choices=("local", "ray"))  # local: processes here; ray: tasks on a cluster
    address: str | None = None  # --backend ray: the cluster to join (auto: this machine's)
    jobs: int = option(2, low=1, high=4096)  # seeds at once (local; ray without --address: its CPUs)


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    options = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    args, parser = parse_config(SweepOptions, own, __doc__, epilog="Options after -- go to every seed's training CLI.")
    if len(set(args.seeds)) < len(args.seeds):
        parser.error("--seeds names a seed twice")
    if args.backend == "local" and args.address:
        parser.error("--address is for --backend ray")
    out = args.out_dir or Path(f"runs/sweep_{args.algorithm}")
    runs = {seed: out / f"{args.algorithm}_s{seed}" for seed in args.seeds}
    commands = {f"seed {s}": seed_command(args.algorithm, s, d.resolve(), options) for s, d in runs.items()}
    logs = {f"seed {s}": out / f"{args.algorithm}_s{s}.log" for s in runs}
    if args.backend == "ray":
        exits = run_on_ray(commands, logs, args.address, args.jobs)
    else:
        exits = run_commands(commands, logs, args.jobs)
    status = {int(name.split()[1]): code for name, code in exits.items()}
    text = f"# Sweep: {args.algorithm}, seeds {' '.join(map(str, args.seeds))}\n\n" \
           f"Command: `{shlex.join(['python', '-m', 'agents.sweep', *argv])}`\n\n" + summary(runs, status)
    (out / "sweep.md").write_text(text)
    print(text)
    if any(status.values()):
        raise SystemExit(f"{sum(1 for c in status.values() if c)} run(s) failed: see the logs in {out}")


if __name__ == "__main__":
    main()
