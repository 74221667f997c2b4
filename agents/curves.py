"""Learning curves of a training run (like the paper's figure): ``python -m agents.curves RUN_DIR``.

Top: training episode return (rolling mean over 100 episodes, from SB3's monitor files) and
overall evaluation success. Bottom: evaluation success per scenario (``eval.csv``).
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

import holo_env


def training_episodes(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timesteps, returns)`` of every training episode, in the order they ended."""
    rows = []
    for path in sorted((run_dir / "monitor").glob("*.monitor.csv")):
        with path.open() as f:
            first = f.readline()
            start = json.loads(first[1:]).get("t_start", 0.0) if first.startswith("#") else 0.0
            for row in csv.DictReader(f):
                rows.append((start + float(row["t"]), float(row["r"]), int(row["l"])))
    if not rows:
        return np.zeros(0), np.zeros(0)
    rows.sort()
    _, returns, lengths = map(np.asarray, zip(*rows))
    return np.cumsum(lengths), returns


def evaluations(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per scenario: ``(timesteps, success_rate)`` from ``eval.csv``."""
    data = defaultdict(list)
    path = run_dir / "eval.csv"
    if path.exists():
        with path.open() as f:
            for row in csv.DictReader(f):
                data[row["scenario"]].append((int(row["timesteps"]), float(row["success_rate"])))
    return {k: tuple(map(np.asarray, zip(*sorted(v)))) for k, v in data.items()}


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
    evals = evaluations(run_dir)
    ax = axes[0, 1]
    if evals:
        t = next(iter(evals.values()))[0]
        overall = np.mean([evals[k][1] for k in evals], axis=0)
        ax.plot(t, 100 * overall, marker="o")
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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    out = args.out or args.run_dir / "learning_curves.png"
    plot_learning_curves(args.run_dir, out)
    print(f"saved {out}")


if __name__ == "__main__":
    main()
