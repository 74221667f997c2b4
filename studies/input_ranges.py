"""Which observation inputs the prior sees out of its training range on the held-out types.

``python -m studies.input_ranges --prior models/prior_dagger.zip --episodes 30`` drives the greedy
prior on the four scenarios (the states it was trained on: DAgger labels the prior's own roll-outs)
and on each held-out type, and prints, per input feature, the four's range (0.5th to 99.5th
percentile) and the share of each type's states outside it, for all states and for those of failed
episodes; and the prior's meta-action shares per scenario.

Features (``FEATURES``): the goal's distance and bearing, the ego's speed and world heading, the
vehicles in view and the nearest one's position, the image's road share and its novelty (the L2
distance of its 20 x 20 average-pooled image to the nearest of the four's, against the four's own
99th percentile of that distance: 1% of the four's held-out states count as novel by construction).

Seeds: the four ``SEEN_SEED`` + 1000 k + i, the types ``benchmarks.unseen``'s (700000 on); no
benchmark uses either.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import holo_env
from holo_env.meta_actions import MetaAction

SEEN_SEED = 750000
FEATURES = {  # name -> (unit, what)
    "goal_distance": ("m", "the goal's distance"),
    "goal_bearing": ("deg", "the goal's bearing in the ego frame (0 ahead, + right)"),
    "ego_speed": ("m/s", "the ego's speed"),
    "ego_heading": ("deg", "the ego's world heading"),
    "vehicles_in_view": ("", "other vehicles and obstacles in the kinematics rows"),
    "nearest_x": ("m", "the nearest one's position ahead"),
    "nearest_y": ("m", "the nearest one's position to the right"),
    "road_share": ("%", "the image's non-black pixels"),
    "image_novelty": ("x p99", "the pooled image's distance to the nearest of the four's, / their p99"),
}
POOL = 4  # 80 x 80 -> 20 x 20 for the novelty distance


def state_features(obs: dict, config) -> dict[str, float]:
    """The scalar features of one observation (``image_novelty`` is added by ``add_novelty``)."""
    kin, goal, image = obs["kinematics"], obs["goal"] * config.position_scale, obs["image"][0]
    others = kin[1:][kin[1:, 0] > 0.5]
    nearest = others[0, 1:3] * config.position_scale if len(others) else (np.nan, np.nan)
    return {"goal_distance": float(np.hypot(*goal)), "goal_bearing": float(np.degrees(np.arctan2(goal[1], goal[0]))),
            "ego_speed": float(kin[0, 3] * config.speed_scale),
            "ego_heading": float(np.degrees(np.arctan2(kin[0, 6], kin[0, 5]))),
            "vehicles_in_view": float(len(others)), "nearest_x": float(nearest[0]), "nearest_y": float(nearest[1]),
            "road_share": float(100.0 * np.mean(image > 0))}


def pooled(image: np.ndarray) -> np.ndarray:
    """``(80, 80)`` uint8 -> ``(400,)`` float32 block means / 255."""
    h, w = image.shape
    return image.reshape(h // POOL, POOL, w // POOL, POOL).mean(axis=(1, 3)).ravel().astype(np.float32) / 255.0


def roll_out(model, scenario: str, episodes: int, seed: int) -> list[dict]:
    """The greedy prior's states on ``episodes`` episodes: one dict per state (features, ``pooled``
    image, ``action``, ``episode``, ``success`` of its episode)."""
    env = gym.make(holo_env.scenario_env_id(scenario), action_type="high")
    config, states = env.unwrapped.config, []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, rows = False, []
        while not done:
            action = int(model.predict(obs, deterministic=True)[0])
            rows.append({**state_features(obs, config), "pooled": pooled(obs["image"][0]), "action": action,
                         "episode": episode})
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        states += [{**r, "success": bool(info["is_success"])} for r in rows]
    env.close()
    return states


def nearest_distance(queries: np.ndarray, reference: np.ndarray, chunk: int = 512) -> np.ndarray:
    """``(Q,)`` L2 distance of each ``(Q, D)`` query to its nearest ``(R, D)`` reference row."""
    out = []
    ref_sq = (reference ** 2).sum(1)
    for start in range(0, len(queries), chunk):
        q = queries[start:start + chunk]
        d2 = (q ** 2).sum(1)[:, None] + ref_sq[None, :] - 2.0 * q @ reference.T
        out.append(np.sqrt(np.maximum(d2.min(1), 0.0)))
    return np.concatenate(out)


def add_novelty(seen: list[dict], by_type: dict[str, list[dict]], rng: np.random.Generator,
                reference_size: int = 4000) -> None:
    """``image_novelty`` of every state: its nearest distance to a reference half of the four's
    states (split by episode, so that a state's own neighbours in time are not its reference), over
    the 99th percentile of the other half's."""
    episodes = sorted({(s["scenario"], s["episode"]) for s in seen})
    reference_episodes = {e for i, e in enumerate(episodes) if i % 2 == 0}
    reference = [s for s in seen if (s["scenario"], s["episode"]) in reference_episodes]
    held = [s for s in seen if (s["scenario"], s["episode"]) not in reference_episodes]
    pick = rng.choice(len(reference), min(reference_size, len(reference)), replace=False)
    ref = np.stack([reference[i]["pooled"] for i in pick])
    held_distance = nearest_distance(np.stack([s["pooled"] for s in held]), ref)
    scale = float(np.percentile(held_distance, 99))
    for s, d in zip(held, held_distance):
        s["image_novelty"] = float(d / scale)
    for s in reference:
        s["image_novelty"] = None  # its own reference: not scored
    for states in by_type.values():
        for s, d in zip(states, nearest_distance(np.stack([s["pooled"] for s in states]), ref)):
            s["image_novelty"] = float(d / scale)


def out_of_range(seen: list[dict], states: list[dict], feature: str) -> tuple[float, float, float]:
    """``(low, high, share %)``: the four's 0.5th-99.5th percentile of ``feature`` and the share of
    ``states`` outside it (``image_novelty``: above 1, the four's own p99)."""
    values = np.array([np.nan if s[feature] is None else s[feature] for s in states], float)
    values = values[np.isfinite(values)]
    if feature == "image_novelty":
        return 0.0, 1.0, 100.0 * float(np.mean(values > 1.0)) if len(values) else float("nan")
    reference = np.array([s[feature] for s in seen], float)
    low, high = np.nanpercentile(reference, [0.5, 99.5])
    return float(low), float(high), 100.0 * float(np.mean((values < low) | (values > high))) if len(values) else float("nan")


def report(seen: list[dict], by_type: dict[str, list[dict]]) -> str:
    types = list(by_type)
    lines = ["| input | the four's range | " + " | ".join(f"{t}: all / failed [% out]" for t in types) + " |",
             "|---|---|" + "---:|" * len(types)]
    for feature, (unit, _) in FEATURES.items():
        cells = []
        for t in types:
            low, high, share = out_of_range(seen, by_type[t], feature)
            _, _, failed = out_of_range(seen, [s for s in by_type[t] if not s["success"]], feature)
            cells.append(f"{share:.1f} / {failed:.1f}")
        span = "> 1 novel" if feature == "image_novelty" else f"{low:.1f} to {high:.1f}"
        lines.append(f"| {feature} [{unit}] | {span} | " + " | ".join(cells) + " |")
    lines += ["", "| scenario | states | " + " | ".join(a.name for a in MetaAction) + " |",
              "|---|---:|" + "---:|" * len(MetaAction)]
    groups = {"the four": seen, **by_type}
    for name, states in groups.items():
        actions = np.array([s["action"] for s in states])
        lines.append(f"| {name} | {len(states)} | " + " | ".join(f"{100 * np.mean(actions == a):.1f}"
                                                                for a in range(len(MetaAction))) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prior", required=True, help="the meta-action prior (an SB3 DQN zip)")
    parser.add_argument("--episodes", type=int, default=30, help="per scenario and type")
    parser.add_argument("--seed", type=int, default=0, help="of the novelty reference's subsample")
    parser.add_argument("--out", type=Path, default=None, help="write the per-state features here (JSON lines)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from agents.model_files import load_sb3_model, model_errors_exit
    from agents.provenance import command_line, cpu_model, git_commit
    from benchmarks.episodes import episode_seed
    from benchmarks.unseen import UNSEEN_SEED

    with model_errors_exit():
        model = load_sb3_model("prior", args.prior, option="--prior")
    commit = git_commit()
    seen = []
    for k, name in enumerate(holo_env.SCENARIOS):
        seen += [{**s, "scenario": name} for s in roll_out(model, name, args.episodes, episode_seed(SEEN_SEED, k, 0))]
        print(f"{name}: {len(seen)} states so far", file=sys.stderr, flush=True)
    by_type = {}
    for k, name in enumerate(holo_env.UNSEEN_SCENARIOS):  # benchmarks.unseen's order of the type IDs
        by_type[name] = [{**s, "scenario": name} for s in roll_out(model, name, args.episodes,
                                                                   episode_seed(UNSEEN_SEED, k, 0))]
    add_novelty(seen, by_type, np.random.default_rng(args.seed))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("w") as f:
            for s in seen + [s for states in by_type.values() for s in states]:
                f.write(json.dumps({k: v for k, v in s.items() if k != "pooled"}) + "\n")
    print(f"`{command_line('studies.input_ranges', argv)}`: commit {commit}, {cpu_model()}, "
          f"{len(seen)} states of the four, " + ", ".join(f"{len(v)} of {k}" for k, v in by_type.items()))
    print(report(seen, by_type))


if __name__ == "__main__":
    main()
