"""Success against wall-clock time on this machine: ``python -m studies.training_efficiency``.

The question a user with one small machine asks: which algorithm and which update ratio reach
the highest success in a given number of hours? Each configuration of ``STUDY`` is trained from
scratch with the repo's CLI for the same wall-clock budget (``--budget-min``; the run stops itself,
``TrainConfig.max_wall_time_s``), ``--jobs`` runs at a time, and its held-out evaluations
(``eval.csv``: 10 seeded episodes per scenario every ``--eval-every`` steps, the run's wall time
included) are plotted against hours. A run already in ``--out`` is resumed to the budget, or just
read when it has spent it. ``--include NAME=RUN_DIR`` adds a run trained elsewhere (e.g. the
shipped SAC run, or a DAgger run of ``agents.training.train_dagger``, timed by its iterations),
cut at the same budget.

Update ratio: sampled per collected transition (``TrainConfig.replay_ratio``); gradient steps per
env step are that over the batch size. DQN runs decay epsilon over their first 50k steps (the
CLI's schedule spans 7M steps, which no budget here reaches); every run keeps its
algorithm's other defaults (``agents.training.sb3_trainer.default_config``).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import shlex
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from agents.provenance import REPO_ROOT, cpu_model, git_commit
from agents.training.curves import monitor_sessions, session_rows
from holo_env import SCENARIOS

DQN_SCHEDULE = ["--total-steps", "2000000", "--exploration-fraction", "0.025"]  # epsilon 1 -> 0.05 over 50k steps
# name -> (algorithm, CLI options); DQN at batch 1024 (the paper's), SAC at batch 64 (its default here)
STUDY = {
    "dqn_ratio6.4": ("dqn", [*DQN_SCHEDULE, "--replay-ratio", "6.4"]),
    "dqn_ratio25.6": ("dqn", [*DQN_SCHEDULE, "--replay-ratio", "25.6"]),
    "dqn_ratio128": ("dqn", [*DQN_SCHEDULE, "--replay-ratio", "128"]),
    "sac_ratio64": ("sac", ["--total-steps", "2000000", "--replay-ratio", "64"]),
    "sac_ratio16": ("sac", ["--total-steps", "2000000", "--replay-ratio", "16"]),
}


def command(name: str, out_dir: Path, budget_s: float, eval_every: int, resume: bool) -> list[str]:
    """The training CLI call of ``STUDY[name]``, stopped after ``budget_s`` of wall time."""
    algorithm, options = STUDY[name]
    module = "agents.training.train_prior" if algorithm == "dqn" else "agents.training.train_sac"
    return [sys.executable, "-m", module, "--out-dir", str(out_dir), "--max-wall-time-s", str(budget_s),
            "--eval-every", str(eval_every), "--no-progress-bar", *options, *(["--resume"] if resume else [])]


def spent(run_dir: Path, budget_s: float) -> bool:
    status = run_dir / "status.json"
    return status.exists() and json.loads(status.read_text()).get("wall_time_s", 0.0) >= budget_s \
        and (run_dir / "final_model.zip").exists()


def run_study(names: list[str], out: Path, budget_s: float, eval_every: int, jobs: int) -> None:
    """Train each of ``names`` for ``budget_s``, at most ``jobs`` at a time (logs in ``out/<name>.log``)."""
    from agents.sweep import run_commands

    pending = [n for n in names if not spent(out / n, budget_s)]
    commands = {n: command(n, out / n, budget_s, eval_every, (out / n / "checkpoints").exists()) for n in pending}
    failed = {n: code for n, code in run_commands(commands, {n: out / f"{n}.log" for n in pending}, jobs).items()
              if code}
    if failed:
        raise SystemExit(f"failed: {failed} (see the logs in {out})")


def monitor_clock(run_dir: Path):
    """``timesteps -> wall seconds`` of a one-session run from its monitor files (for an
    ``eval.csv`` without ``wall_time_s``): every env's episodes in the order they ended, timed from
    the session's start (its ``session.json``)."""
    sessions = monitor_sessions(run_dir)
    if len(sessions) != 1:
        raise ValueError(f"{run_dir}: its eval.csv has no wall_time_s and it ran in {len(sessions)} sessions")
    rows = session_rows(sessions[0][1])  # (end time, return, length), end times absolute
    info = sessions[0][1][0].parent / "session.json" if sessions[0][1] else None
    started = time.mktime(time.strptime(json.loads(info.read_text())["started"], "%Y-%m-%dT%H:%M:%S")) \
        if info is not None and info.exists() else 0.0
    times = np.array([0.0] + [t - started for t, _, _ in rows])
    steps = np.cumsum([0] + [length for _, _, length in rows])
    return lambda timesteps: float(np.interp(timesteps, steps, times))


def dagger_curve(run_dir: Path) -> list[tuple[float, int, dict[str, float]]]:
    """A DAgger run (``agents.training.train_dagger``): one evaluation per iteration, at the sum of
    the iterations' wall times so far (``status.json``'s history); timesteps: the states driven."""
    history = json.loads((Path(run_dir) / "status.json").read_text())["history"]
    clock = np.cumsum([h["wall_time_s"] for h in history])
    return [(t / 3600, h["timesteps"], h["eval_success"]) for t, h in zip(clock, history)]


def success_curve(run_dir: Path) -> list[tuple[float, int, dict[str, float]]]:
    """``(wall hours, timesteps, {scenario: success})`` per evaluation of ``run_dir/eval.csv``."""
    if run_settings(run_dir)["algorithm"] == "dagger":
        return dagger_curve(run_dir)
    with (Path(run_dir) / "eval.csv").open() as f:
        rows = list(csv.DictReader(f))
    clock = None if rows and "wall_time_s" in rows[0] else monitor_clock(Path(run_dir))
    by_step: dict[int, dict[str, float]] = defaultdict(dict)
    wall: dict[int, float] = {}
    for row in rows:
        steps = int(row["timesteps"])
        by_step[steps][row["scenario"]] = float(row["success_rate"])
        wall[steps] = float(row["wall_time_s"]) if clock is None else clock(steps)
    return [(wall[s] / 3600, s, by_step[s]) for s in sorted(by_step)]


def at_budget(curve, budget_h: float, last: int = 2):
    """Mean success per scenario over the ``last`` evaluations within the budget (fewer at hand: those)."""
    within = [c for c in curve if c[0] <= budget_h + 1e-9]
    if not within:
        return None, {}
    tail = within[-last:]
    return within[-1][1], {s: float(np.mean([c[2].get(s, np.nan) for c in tail])) for s in SCENARIOS}


def run_settings(run_dir: Path) -> dict:
    """Algorithm, batch, update ratio (``None`` for DAgger: supervised steps on expert labels) and image input."""
    config = json.loads((Path(run_dir) / "config.json").read_text())
    return {"algorithm": config["algorithm"], "batch": config["batch_size"], "ratio": config.get("replay_ratio"),
            "image": config.get("network", {}).get("image_features", 64) != 0}


def plot(curves: dict[str, list], budget_h: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(20, 3.8), sharey=True)
    for name, curve in curves.items():
        within = [c for c in curve if c[0] <= budget_h + 1e-9]
        hours = [c[0] for c in within]
        axes[0].plot(hours, [100 * np.mean([c[2][s] for s in SCENARIOS]) for c in within], label=name)
        for ax, scenario in zip(axes[1:], SCENARIOS):
            ax.plot(hours, [100 * c[2][scenario] for c in within], label=name)
    for ax, title in zip(axes, ("all scenarios", *SCENARIOS)):
        ax.set(title=title, xlabel="wall-clock hours (this machine)", ylim=(-5, 105))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out success, %")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(runs: dict[str, Path], budget_h: float, figure: Path, report_path: Path, argv: list[str]) -> str:
    curves = {name: success_curve(d) for name, d in runs.items()}
    plot(curves, budget_h, figure)
    lines = ["# Training efficiency: success against wall-clock time", "",
             f"- Command: `{shlex.join(['python', '-m', 'studies.training_efficiency', *argv])}`",
             f"- Commit: `{git_commit()}`",
             f"- Date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
             f"- Machine: {cpu_model()}, Python {platform.python_version()}",
             f"- Budget: {budget_h * 60:.0f} min of wall time per run; success = mean of the last two held-out "
             "evaluations within it (10 episodes per scenario each, seeds 10000+)", "",
             f"![success against wall-clock hours]({os.path.relpath(figure, report_path.resolve().parent)})", "",
             "| run | algorithm | batch | update ratio (sampled / collected) | gradient steps per env step | image "
             "| env steps in budget | " + " | ".join(SCENARIOS) + " | overall |",
             "|---|---|---:|---:|---:|---|---:|" + "---:|" * (len(SCENARIOS) + 1)]
    for name, run_dir in runs.items():
        settings = run_settings(run_dir)
        steps, success = at_budget(curves[name], budget_h)
        cells = [f"{100 * success[s]:.0f}%" for s in SCENARIOS] if success else ["-"] * len(SCENARIOS)
        overall = f"**{100 * np.mean(list(success.values())):.1f}%**" if success else "-"
        ratio = settings["ratio"]
        schedule = f"{ratio:g} | {ratio / settings['batch']:.3g}" if ratio is not None else "- | -"
        lines.append(f"| {name} | {settings['algorithm']} | {settings['batch']} | {schedule} | "
                     f"{'yes' if settings['image'] else 'no'} | {steps or 0:,} | " + " | ".join(cells) + f" | {overall} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget-min", type=float, default=20.0, help="wall-clock minutes per run")
    parser.add_argument("--runs", nargs="*", default=list(STUDY), choices=list(STUDY), help="which of STUDY to train")
    parser.add_argument("--include", nargs="*", default=[], metavar="NAME=RUN_DIR",
                        help="runs trained elsewhere, cut at the budget")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once")
    parser.add_argument("--eval-every", type=int, default=10_000, help="[env steps] between evaluations")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "runs/efficiency")
    parser.add_argument("--report", type=Path, default=REPO_ROOT / "studies/results/training_efficiency.md")
    parser.add_argument("--figure", type=Path, default=REPO_ROOT / "docs/images/training_efficiency.png")
    args = parser.parse_args(argv)
    budget_s = 60 * args.budget_min
    included = dict(item.split("=", 1) for item in args.include)
    run_study(args.runs, args.out, budget_s, args.eval_every, args.jobs)
    runs = {name: args.out / name for name in args.runs} | {name: Path(d) for name, d in included.items()}
    text = report(runs, budget_s / 3600, args.figure.resolve(), args.report, argv)
    print(text)
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(text)


if __name__ == "__main__":
    main()
