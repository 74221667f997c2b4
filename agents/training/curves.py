"""Learning curves of a training run (like the paper's figure): ``python -m agents.training.curves RUN_DIR``.

With several runs (``RUN_DIR RUN_DIR ... --out FILE``, e.g. the seeds of one recipe): their
evaluation success overlaid, and per scenario averaged over them.

Top: training episode return (rolling mean over 100 episodes, from SB3's monitor files) and
overall evaluation success. Bottom: evaluation success per scenario (``eval.csv``).

Each training session (the first run and every ``--resume``) has its monitor files in
``monitor/session_<n>/`` (``agents.training.sb3_trainer``); a run from before that has them in ``monitor/``
itself, read as the first session. The sessions are merged in order into one step axis.
"""

from __future__ import annotations

import csv
import json
import re
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import holo_env
from agents.cli import option, parse_config


def session_rows(paths) -> list[tuple[float, float, int]]:
    """``(end time, return, length)`` of the episodes in one session's monitor files, in the order they ended."""
    rows = []
    for path in paths:
        with path.open() as f:
            first = f.readline()
            start = json.loads(first[1:]).get("t_start", 0.0) if first.startswith("#") else 0.0
            for row in csv.DictReader(f):
                try:
                    rows.append((start + float(row["t"]), float(row["r"]), int(row["l"])))
                except (TypeError, ValueError):  # the row a kill tore (SB3's Monitor writes in place)
                    warnings.warn(f"{path}: a torn row left out ({row})", stacklevel=2)
    return sorted(rows)


def monitor_sessions(run_dir: Path) -> list[tuple[int | None, list[Path]]]:
    """``(start timestep or None, monitor files)`` of every training session, in order. The start is
    the model's step count when the session began (its ``session.json``); None where it is not known."""
    monitor = Path(run_dir) / "monitor"
    sessions = []
    legacy = sorted(monitor.glob("*.monitor.csv"))
    if legacy:  # one directory for every session, each rewriting the files of the one before
        sessions.append((0, legacy))
    numbered = sorted((int(m.group(1)), p) for p in monitor.glob("session_*")
                      if p.is_dir() and (m := re.fullmatch(r"session_(\d+)", p.name)))
    for _, directory in numbered:
        info = directory / "session.json"
        start = json.loads(info.read_text()).get("start_timesteps") if info.exists() else None
        sessions.append((start, sorted(directory.glob("*.monitor.csv"))))
    return sessions


def training_episodes(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timesteps, returns)`` of every training episode, in the order they ended, over all sessions.

    A session's steps count from where its model started (a resume: its checkpoint's steps). The
    episodes a previous session ended past that point were undone with the rest of its progress
    after the checkpoint, so they are dropped: the axis is the model's, as in ``eval.csv``, and it
    only increases (a fresh run, starting at 0, supersedes every session before it). A session with
    no recorded start continues from where the previous one stopped.
    """
    steps, returns = np.zeros(0, dtype=int), np.zeros(0)
    for start, paths in monitor_sessions(run_dir):
        rows = session_rows(paths)
        end = steps[-1] if len(steps) else 0
        start = end if start is None else start
        kept = steps <= start
        steps, returns = steps[kept], returns[kept]
        if rows:
            _, session_returns, lengths = map(np.asarray, zip(*rows))
            steps = np.concatenate([steps, start + np.cumsum(lengths)])
            returns = np.concatenate([returns, session_returns])
    return steps, returns


def evaluations(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per scenario: ``(timesteps, success_rate)`` from ``eval.csv``, one point per step: where a
    run from before resumes trimmed its history has a step twice, the last row written counts."""
    from agents.training.runs import history_row
    from agents.training.state_files import read_lines

    path = Path(run_dir) / "eval.csv"
    if not path.exists():
        return {}
    header = path.read_text().split("\n", 1)[0].split(",")
    points: dict[str, dict[int, float]] = defaultdict(dict)
    for row in read_lines(path, history_row if header[0] == "timesteps" else lambda line: line.split(","), skip=1,
                          strict_tail=True):
        row = dict(zip(header, row))
        points[row["scenario"]][int(row["timesteps"])] = float(row["success_rate"])
    return {k: tuple(map(np.asarray, zip(*sorted(v.items())))) for k, v in points.items()}


def plot_learning_curves(run_dir: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    steps, returns = training_episodes(run_dir)
    ax = axes[0, 0]
    if len(returns):
        window = min(100, len(returns))
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1:], smooth)
        ax.set(title="episode return (training, rolling 100)", xlabel="env steps")
    else:  # no monitor files: a run without RL episodes (agents.training.train_dagger)
        ax.axis("off")
    evals = evaluations(run_dir)
    ax = axes[0, 1]
    if evals:  # over the steps every scenario was evaluated at (a torn last row leaves one short)
        common = sorted(set.intersection(*(set(t.tolist()) for t, _ in evals.values())))
        at = [dict(zip(t.tolist(), rate.tolist())) for t, rate in evals.values()]
        ax.plot(common, [100 * np.mean([rates[step] for rates in at]) for step in common], marker="o")
    ax.set(title="success rate, all scenarios (evaluation)", xlabel="env steps", ylabel="%", ylim=(-5, 105))
    ax = axes[1, 0]
    for name in holo_env.SCENARIOS:
        if name in evals:
            ax.plot(evals[name][0], 100 * evals[name][1], marker="o", label=name)
    ax.set(title="success rate per scenario (evaluation)", xlabel="env steps", ylabel="%", ylim=(-5, 105))
    ax.legend()
    axes[1, 1].axis("off")
    fig.suptitle(run_dir.name)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


def plot_seed_curves(run_dirs: list[Path], out: Path) -> None:
    """Several runs (seeds) of one recipe: evaluation success against the step axis of ``eval.csv``,
    overall for each run (left) and per scenario averaged over the runs (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    per_scenario: dict[str, list[np.ndarray]] = defaultdict(list)
    steps = None
    for run_dir in map(Path, run_dirs):
        evals = evaluations(run_dir)
        if not evals:
            continue
        t = next(iter(evals.values()))[0]
        left.plot(t, 100 * np.mean([evals[k][1] for k in evals], axis=0), marker="o", ms=3, label=run_dir.name)
        for name, (_, rate) in evals.items():
            per_scenario[name].append(rate)
        steps = t if steps is None or len(t) < len(steps) else steps
    left.set(title="success, all scenarios (evaluation)", xlabel="steps (eval.csv)", ylabel="%", ylim=(-5, 105))
    left.legend(fontsize=8)
    for name in holo_env.SCENARIOS:
        if per_scenario.get(name):
            n = min(len(r) for r in per_scenario[name])
            right.plot(steps[:n], 100 * np.mean([r[:n] for r in per_scenario[name]], axis=0), marker="o", ms=3,
                       label=name)
    right.set(title=f"success per scenario, mean over {len(run_dirs)} runs", xlabel="steps (eval.csv)",
              ylabel="%", ylim=(-5, 105))
    right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    plt.close(fig)


@dataclass(frozen=True)
class CurvesOptions:
    """The command line of ``agents.training.curves``."""

    run_dirs: tuple[Path, ...] = option(positional=True, nargs="+")  # one run, or several runs (seeds) to overlay
    out: Path | None = None  # the figure (default, one run: <run>/learning_curves.png)


def main(argv=None) -> None:
    args, parser = parse_config(CurvesOptions, argv, __doc__)
    if len(args.run_dirs) == 1:
        out = args.out or args.run_dirs[0] / "learning_curves.png"
        plot_learning_curves(args.run_dirs[0], out)
    else:
        if args.out is None:
            parser.error("--out is needed with several runs")
        out = args.out
        plot_seed_curves(args.run_dirs, out)
    print(f"saved {out}")


if __name__ == "__main__":
    main()
