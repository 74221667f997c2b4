"""Roll out every scenario and save a picture of each: ``python -m holo_env.rollout``.

For each scenario one episode is driven by a simple lane-keeping controller (a proportional
tracker of the closest lane centre-line, hold ~7 m/s); the figure shows the colour render and the
80 x 80 BEV observation a few steps in, with the goal drawn in red and its region in yellow.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np

from holo_env import scenario_env_id  # (importing holo_env registers the env IDs)
from holo_env.config import SCENARIOS
from holo_env.geometry import HALF_WHEELBASE, wrap_to_pi


def lane_keeping_action(env: gym.Env, target_speed: float = 7.0, lookahead: float = 6.0) -> np.ndarray:
    """``[a, delta]`` that tracks the closest lane a few metres ahead at ``target_speed``."""
    u = env.unwrapped
    px, py, psi, v = u.ego_state()
    graph = u.lane_graph
    here = graph.project(np.array([[px, py]]), np.array([psi]))
    ahead = graph.lane_heading(here.lane, here.s + lookahead)[0]
    heading_ref = ahead - np.arctan2(here.d[0], lookahead)
    steer = np.arctan(2 * HALF_WHEELBASE * np.sin(wrap_to_pi(heading_ref - psi)) / lookahead)
    accel = np.clip((target_speed - v) / 0.6, -5, 5)
    return np.array([accel, np.clip(steer, -np.pi / 3, np.pi / 3)], dtype=np.float32)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images/scenarios.png"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=8, help="steps driven before the snapshot")
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(SCENARIOS), figsize=(4 * len(SCENARIOS), 8))
    for col, name in enumerate(SCENARIOS):
        env = gym.make(scenario_env_id(name), render_mode="rgb_array")
        obs, info = env.reset(seed=args.seed)
        total, snapshot = 0.0, None
        for t in range(env.unwrapped.max_steps):
            obs, reward, terminated, truncated, info = env.step(lane_keeping_action(env))
            total += reward
            if t + 1 == args.steps:
                snapshot = (env.render(), obs["image"][0])
            if terminated or truncated:
                break
        if snapshot is None:
            snapshot = (env.render(), obs["image"][0])
        outcome = "success" if info["is_success"] else ("crash" if info["crashed"] else
                                                        "off-road" if info["offroad"] else "time-out"
                                                        if truncated else "arrived")
        print(f"{name:13s} manoeuvre={info['manoeuvre']:18s} steps={t + 1:4d} return={total:7.2f} "
              f"end={outcome}")
        axes[0, col].imshow(snapshot[0])
        axes[0, col].set_title(f"{name}: {info['manoeuvre']}")
        axes[1, col].imshow(snapshot[1], cmap="gray", vmin=0, vmax=255)
        axes[1, col].set_title("observation image (80x80, 1 m/px)")
        for ax in axes[:, col]:
            ax.set_xticks([])
            ax.set_yticks([])
        env.close()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
