"""Image prediction error of the world model over 1-8 step roll-outs: ``python -m agents.training.evaluate_world_model``.

Held-out episodes (seeds apart from the training data) of every scenario, collected as in
``agents.training.train_world_model``; from every start with 8 steps ahead in the same episode, three
predictors run open loop (each step fed its own previous prediction) on the inputs the planner
gives them (``planner_inputs``: predicted ego, neighbours, kinematics, goal and shift): the
learned model ``T + F_img``, the shift map ``T`` alone, and the copy baseline (the start
image). Reported: mean absolute pixel error (images in [0, 1]) per horizon and scenario.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

import holo_env
from agents.cli import option, parse_config
from holo_env.config import TRAFFIC_PROFILES
from agents.training.train_world_model import WorldModelTrainConfig, collect, planner_inputs, start_indices
from agents.networks.world_model import ImageResidualNet, shift_image

HORIZON = 8


@torch.no_grad()
def horizon_errors(net: ImageResidualNet | None, data: dict[str, np.ndarray], horizon: int = HORIZON) -> dict[str, np.ndarray]:
    """``{"model", "shift", "copy"}``: ``(horizon,)`` mean absolute error per step ahead."""
    starts_np = start_indices(data["episode"], horizon)
    inputs = {k: torch.as_tensor(v) for k, v in planner_inputs(data, starts_np, horizon).items()}
    image, action = torch.as_tensor(data["image"]), torch.as_tensor(data["action"]).float()
    starts = torch.as_tensor(starts_np)
    first = image[starts].float() / 255.0
    images = {"model": first, "shift": first}
    errors = {k: [] for k in ("model", "shift", "copy")}
    for k in range(horizon):
        i = starts + k
        target = image[i + 1].float() / 255.0
        images["shift"] = shift_image(images["shift"], inputs["shift"][:, k])
        if net is not None:
            images["model"] = net.predict_image(inputs["kinematics"][:, k], images["model"], inputs["goal"][:, k],
                                                action[i], inputs["shift"][:, k])
        errors["shift"].append(float((images["shift"] - target).abs().mean()))
        errors["model"].append(float((images["model"] - target).abs().mean()) if net is not None else np.nan)
        errors["copy"].append(float((first - target).abs().mean()))
    return {k: np.asarray(v) for k, v in errors.items()}


@torch.no_grad()
def rollout_frames(net: ImageResidualNet, data: dict[str, np.ndarray], start: int,
                   horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """``(true, predicted)``, each ``(horizon + 1, 80, 80)`` in [0, 1]: frame ``start`` and the open-loop roll-out."""
    inputs = {k: torch.as_tensor(v) for k, v in planner_inputs(data, np.array([start]), horizon).items()}
    images = torch.as_tensor(data["image"])
    image = images[start:start + 1].float() / 255.0
    predicted = [image[0, 0]]
    for k in range(horizon):
        i = start + k
        image = net.predict_image(inputs["kinematics"][:, k], image, inputs["goal"][:, k],
                                  torch.as_tensor(data["action"][i:i + 1]).float(), inputs["shift"][:, k])
        predicted.append(image[0, 0])
    true = images[start:start + horizon + 1, 0].float() / 255.0
    return true.numpy(), torch.stack(predicted).numpy()


def plot_rollouts(rollouts: dict[str, tuple[np.ndarray, np.ndarray]], path: Path) -> None:
    """The paper's figure: per scenario a row of true frames over a row of predicted ones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = next(iter(rollouts.values()))[0].shape[0]
    fig, axes = plt.subplots(2 * len(rollouts), steps, figsize=(1.3 * steps, 2.8 * len(rollouts)), squeeze=False)
    for r, (name, (true, predicted)) in enumerate(rollouts.items()):
        for row, (label, frames) in enumerate((("true", true), ("predicted", predicted))):
            for k in range(steps):
                ax = axes[2 * r + row, k]
                ax.imshow(frames[k], cmap="gray", vmin=0.0, vmax=1.0)
                ax.set_xticks([])
                ax.set_yticks([])
                if 2 * r + row == 0:
                    ax.set_title(f"t+{k}" if k else "t", fontsize=9)
            axes[2 * r + row, 0].set_ylabel(f"{name}\n{label}", fontsize=9)
    fig.suptitle("World model: open-loop BEV roll-out (T + learned residual) against the env", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def busiest_start(data: dict[str, np.ndarray], horizon: int = HORIZON) -> int:
    """The roll-out start whose next frames change most (moving traffic): a telling example for the figure."""
    starts = start_indices(data["episode"], horizon)
    image = data["image"].astype(np.float32) / 255.0
    change = np.abs(image[starts + horizon] - image[starts]).mean(axis=(1, 2, 3))
    return int(starts[np.argmax(change)])


@dataclass(frozen=True)
class EvaluateWorldModelOptions:
    """The command line of ``agents.training.evaluate_world_model``."""

    model: Path = Path("models/world_model.pt")  # the world model's image residual
    prior: str = "models/prior_bc.zip"  # the data policy, as in training (empty: the scripted goal search)
    episodes: int = option(20, low=1, high=10**6)  # held-out episodes per scenario
    seed: int = option(500_000, low=0, high=2**31)  # first data seed (training used 0..)
    out: Path | None = None  # write the report (markdown) here
    figure: Path | None = None  # save the roll-out figure here
    traffic_profile: str | None = option(None, choices=TRAFFIC_PROFILES)
    """the env's traffic (EnvConfig.traffic_profile; default: its default)"""


def main(argv=None) -> None:
    import datetime
    import shlex
    import time

    from agents.provenance import cpu_model, git_commit

    args, parser = parse_config(EvaluateWorldModelOptions, argv, __doc__)
    torch.set_num_threads(1)
    from agents.model_files import ModelError, load_world_model

    try:  # checked: not a state dict, another network's, a NaN weight: refused, naming the file
        net = load_world_model(str(args.model))
    except ModelError as error:
        parser.error(str(error))
    started = time.time()
    lines = ["| scenario | predictor | " + " | ".join(f"{k} step" for k in range(1, HORIZON + 1)) + " |",
             "|---|---|" + "---:|" * HORIZON]
    beats, rollouts = [], {}
    for name in holo_env.SCENARIOS:
        config = replace(WorldModelTrainConfig(), episodes=args.episodes, seed=args.seed, prior=args.prior)
        env_kwargs = {"traffic_profile": args.traffic_profile} if args.traffic_profile else {}
        data = collect(config, env_id=holo_env.scenario_env_id(name), env_kwargs=env_kwargs)
        errors = horizon_errors(net, data)
        for predictor in ("model", "shift", "copy"):
            lines.append(f"| {name} | {predictor} | " + " | ".join(f"{e:.4f}" for e in errors[predictor]) + " |")
        beats.append(bool(np.all(errors["model"] < errors["shift"]) and np.all(errors["model"] < errors["copy"])))
        if name in ("intersection", "roundabout"):
            rollouts[name.capitalize()] = rollout_frames(net, data, busiest_start(data))
        print(f"{name} done", file=sys.stderr)
    extra = shlex.join(sys.argv[1:] if argv is None else argv)
    header = [f"Command: `python -m agents.training.evaluate_world_model{' ' + extra if extra else ''}`",
              f"Commit: `{git_commit()}`; date {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}; "
              f"CPU: {cpu_model()}; wall time {time.time() - started:.0f} s",
              f"Model: `{args.model}`; data policy: `{args.prior or 'scripted goal search'}` with the training "
              f"epsilon; {args.episodes} held-out episodes per scenario from seed {args.seed}, traffic profile "
              f"{args.traffic_profile or 'default'}",
              "Mean absolute pixel error (images in [0, 1]) of open-loop roll-outs from every start with 8 "
              "steps ahead: model = T + learned residual, shift = T alone, copy = the start frame",
              f"The model beats both baselines at every horizon in {sum(beats)} of {len(beats)} scenarios"]
    report = "# World model: image prediction error over 1-8 steps\n\n" + "\n".join(f"- {h}" for h in header) \
        + "\n\n" + "\n".join(lines) + "\n"
    print(report)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(report)
    if args.figure:
        plot_rollouts(rollouts, args.figure)


if __name__ == "__main__":
    main()
