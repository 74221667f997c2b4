"""Image prediction error of the world model over 1-8 step roll-outs: ``python -m agents.evaluate_world_model``.

Held-out episodes (seeds apart from the training data) of every scenario, collected as in
``agents.train_world_model``; from every start with 8 steps ahead in the same episode, three
predictors run open loop (each step fed its own previous prediction): the learned model
``T + F_img``, the shift map ``T`` alone, and the copy baseline (the last true image). Reported:
mean absolute pixel error (images in [0, 1]) per horizon and scenario.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

import holo_env
from agents.train_world_model import WorldModelTrainConfig, collect, start_indices
from agents.world_model import ImageResidualNet, shift_image

HORIZON = 8


@torch.no_grad()
def horizon_errors(net: ImageResidualNet | None, data: dict[str, np.ndarray], horizon: int = HORIZON) -> dict[str, np.ndarray]:
    """``{"model", "shift", "copy"}``: ``(horizon,)`` mean absolute error per step ahead."""
    t = {k: torch.as_tensor(v) for k, v in data.items()}
    for key in ("kinematics", "goal", "action"):
        t[key] = t[key].float()
    starts = torch.as_tensor(start_indices(data["episode"], horizon))
    first = t["image"][starts].float() / 255.0
    images = {"model": first, "shift": first}
    errors = {k: [] for k in ("model", "shift", "copy")}
    for k in range(horizon):
        i = starts + k
        target = t["image"][i + 1].float() / 255.0
        images["shift"] = shift_image(images["shift"], t["shift"][i])
        if net is not None:
            images["model"] = net.predict_image(t["kinematics"][i], images["model"], t["goal"][i], t["action"][i],
                                                t["shift"][i])
        errors["shift"].append(float((images["shift"] - target).abs().mean()))
        errors["model"].append(float((images["model"] - target).abs().mean()) if net is not None else np.nan)
        errors["copy"].append(float((first - target).abs().mean()))
    return {k: np.asarray(v) for k, v in errors.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("models/world_model.pt"))
    parser.add_argument("--episodes", type=int, default=20, help="held-out episodes per scenario")
    parser.add_argument("--seed", type=int, default=500_000)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    net = ImageResidualNet().eval()
    net.load_state_dict(torch.load(args.model))
    lines = ["| scenario | predictor | " + " | ".join(f"{k} step" for k in range(1, HORIZON + 1)) + " |",
             "|---|---|" + "---:|" * HORIZON]
    for name in holo_env.SCENARIOS:
        config = replace(WorldModelTrainConfig(), episodes=args.episodes, seed=args.seed, epsilon=0.3)
        data = collect(config, env_id=f"holo/{name.capitalize()}-v0")
        errors = horizon_errors(net, data)
        for predictor in ("model", "shift", "copy"):
            lines.append(f"| {name} | {predictor} | " + " | ".join(f"{e:.4f}" for e in errors[predictor]) + " |")
        print(f"{name} done", file=sys.stderr)
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.write_text(table + "\n")


if __name__ == "__main__":
    main()
