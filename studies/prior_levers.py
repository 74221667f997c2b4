"""What moves the prior on hard traffic: whose labels it fits, a loss that weighs the rare decisions,
and a motion history, each fitted on the same DAgger states and driven on the same episodes.

One DAgger collection labels every state with both experts (``--also-label observed``) and records
``holo_env.history.MotionHistory``'s past blocks (``--history-frames 4``), so that the variants differ
in what they fit only. Each variant starts from the shipped prior (``models/prior_dagger.zip``; a
history prior from the same weights, its new input columns zero, so it starts as that prior's
function) and takes the same number of gradient steps on all of the collection's states:

    python -m agents.training.train_dagger --out-dir runs/dagger_levers --seed 50 --init models/prior_dagger.zip \\
        --beta-start 0 --iterations 3 --episodes 800 --updates 2000 --scenarios roundabout roundabout \\
        intersection intersection merge straight --traffic-profiles default paper --also-label observed \\
        --history-frames 4 --workers 2 --eval-episodes 0
    python -m studies.prior_levers fit runs/dagger_levers --variant privileged --out runs/levers
    python -m studies.prior_levers report runs/levers --episodes 50 --workers 2

Variants: labels ``privileged`` (the expert's that reads the other drivers' routes and IDM
accelerations), ``observed`` (the same search on observed poses and speeds), ``mixed`` (each state's
target half one, half the other: one label where they agree); ``+weights``: the loss weighted by
the inverse square root of each label's frequency (SLOWER and the lane changes are rare);
``+history``: the prior sees the motion blocks. The report drives each on the validation seeds of
``benchmarks.evaluate`` (100_000 onwards, never the benchmark's) on both traffic profiles.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from agents.provenance import cpu_model, git_commit

INIT = "models/prior_dagger.zip"
VARIANTS = ("privileged", "observed", "mixed", "privileged+weights", "observed+weights",
            "privileged+history", "observed+history", "mixed+history")
SCENARIOS = ("straight", "merge", "roundabout", "intersection")
PROFILES = ("default", "paper")
VALIDATION_SEED = 100_000  # benchmarks.evaluate's validation episodes


def widened(model, like) -> dict:
    """``model``'s weights for the network of ``like``, whose first kinematics layers read more
    columns: the extra columns zero, so the wider network computes ``model``'s function."""
    import torch

    state, target = model.policy.state_dict(), like.policy.state_dict()
    out = {}
    for key, value in target.items():
        old = state[key]
        if old.shape == value.shape:
            out[key] = old.clone()
        else:  # (out, 7) -> (out, 7 k)
            out[key] = torch.zeros_like(value)
            out[key][:, :old.shape[1]] = old
    return out


def fit(run: str, variant: str, out: Path, updates: int, batch_size: int, learning_rate: float, seed: int,
        init: str = INIT, name: str = "") -> None:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN

    from agents.training.dagger_data import data_files, fit_targets, read_npz
    from agents.training.train_bc import fit_labels, new_prior
    from agents.training.runs import prior_network
    from holo_env.history import MotionHistory

    torch.set_num_threads(1)
    labels, *extensions = variant.split("+")
    parts = {file: read_npz(file) for file in data_files(run)}
    # (N,) one teacher's labels, (N, 5) mixed: each file's own, as its teacher (0-d) says
    target = np.concatenate([fit_targets(part, labels, file) for file, part in parts.items()])
    data = {key: np.concatenate([part[key] for part in parts.values()]) for key in next(iter(parts.values()))
            if key != "teacher"}
    observations = {"kinematics": data["kinematics"], "image": data["image"], "goal": data["goal"]}
    frames = 1
    if "history" in extensions:
        observations["kinematics"] = np.concatenate([data["kinematics"], data["motion"]], -1)
        frames = observations["kinematics"].shape[-1] // data["kinematics"].shape[-1]
    hard = target if target.ndim == 1 else target.argmax(-1)
    weight = None
    if "weights" in extensions:
        frequency = np.bincount(hard, minlength=5) / len(hard)
        weight = 1.0 / np.sqrt(np.maximum(frequency, 1e-3))
        weight /= (weight * frequency).sum()  # the mean weight of a state is 1
    start_from = DQN.load(init, device="cpu")
    env = MotionHistory(gym.make("holo/MultiScenario-v0", action_type="high"), frames=frames)
    model = new_prior(env, seed, learning_rate, prior_network(start_from))
    model.policy.load_state_dict(widened(start_from, model))
    optimiser = torch.optim.Adam(model.policy.q_net.parameters(), lr=learning_rate)
    epochs = max(1, round(updates / np.ceil(len(hard) / batch_size)))
    start = time.time()
    history = fit_labels(model, observations, target, epochs, batch_size, optimiser,
                         torch.Generator().manual_seed(seed), desc=variant, class_weight=weight)
    out.mkdir(parents=True, exist_ok=True)
    name = name or variant
    model.save(out / f"{name}.zip")
    record = {"variant": variant, "run": run, "states": int(len(hard)), "epochs": epochs, "updates": updates,
              "batch_size": batch_size, "learning_rate": learning_rate, "seed": seed, "init": init,
              "class_weight": None if weight is None else weight.round(3).tolist(),
              "label_shares": (np.bincount(hard, minlength=5) / len(hard)).round(3).tolist(),
              "teachers_agree": float((data["label"] == data["label_observed"]).mean()),
              "final_accuracy": history[-1]["accuracy"], "final_loss": history[-1]["loss"],
              "wall_time_s": round(time.time() - start, 1), "commit": git_commit(),
              "command": " ".join(["python", "-m", "studies.prior_levers", *sys.argv[1:]])}
    (out / f"{name}.json").write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({k: record[k] for k in ("variant", "states", "epochs", "final_accuracy", "wall_time_s")}))


_MODELS: dict = {}


def drive(job: tuple[str, str, str, int]) -> dict:
    """Validation episode ``i`` of ``scenario`` on ``profile``, driven by the prior at ``path``."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN

    import holo_env
    from benchmarks.episodes import episode_seed
    from holo_env.history import MotionHistory

    torch.set_num_threads(1)
    path, scenario, profile, i = job
    model = _MODELS.get(path) or _MODELS.setdefault(path, DQN.load(path, device="cpu"))
    frames = model.observation_space["kinematics"].shape[-1] // 7
    env = MotionHistory(gym.make(holo_env.scenario_env_id(scenario), action_type="high", traffic_profile=profile),
                        frames=frames)
    obs, info = env.reset(seed=episode_seed(VALIDATION_SEED, scenario, i))
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(int(model.predict(obs, deterministic=True)[0]))
        done = terminated or truncated
    env.close()
    return {"model": path, "scenario": scenario, "profile": profile, "episode": i,
            "success": bool(info["is_success"]), "crashed": bool(info["crashed"])}


def report(folder: Path, episodes: int, workers: int, out: Path, also: tuple[str, ...] = ()) -> str:
    paths = [INIT, *also] + [str(folder / f"{v}.zip") for v in VARIANTS if (folder / f"{v}.zip").exists()]
    # every model's episodes interleaved: a report cut short compares the models on the same episodes
    jobs = [(p, s, f, i) for i in range(episodes) for f in PROFILES for s in SCENARIOS for p in paths]
    start = time.time()
    log = folder / "episodes.jsonl"  # every episode driven, kept: a report run again drives only the missing
    results = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    done = {(r["model"], r["scenario"], r["profile"], r["episode"]) for r in results}
    with ProcessPoolExecutor(workers) as pool, log.open("a") as f:
        for result in pool.map(drive, [j for j in jobs if j not in done], chunksize=4):
            f.write(json.dumps(result) + "\n")
            f.flush()
            results.append(result)
    wanted = set(jobs)
    results = [r for r in results if (r["model"], r["scenario"], r["profile"], r["episode"]) in wanted]
    rows = ["| prior | " + " | ".join(SCENARIOS) + " | **default** | " + " | ".join(SCENARIOS)
            + " | **paper** | crashes (paper) | fit accuracy |",
            "|---|" + "---|" * (2 * len(SCENARIOS) + 4)]
    for path in paths:
        mine = [r for r in results if r["model"] == path]
        cells = []
        for profile in PROFILES:
            here = [r for r in mine if r["profile"] == profile]
            cells += [f"{100 * np.mean([r['success'] for r in here if r['scenario'] == s]):.0f}" for s in SCENARIOS]
            rate = np.mean([r["success"] for r in here])
            cells.append(f"**{100 * rate:.1f}** ± {196 * np.sqrt(rate * (1 - rate) / len(here)):.1f}")
        crashes = np.mean([r["crashed"] for r in mine if r["profile"] == "paper"])
        record = Path(path).with_suffix(".json")
        accuracy = json.loads(record.read_text()).get("final_accuracy") if record.exists() else None
        accuracy = "-" if accuracy is None else f"{accuracy:.3f}"
        name = f"`{path}`" + (" (the start)" if path == INIT else "") if path in (INIT, *also) else Path(path).stem
        rows.append(f"| {name} | " + " | ".join(cells) + f" | {100 * crashes:.0f}% | {accuracy} |")
    fits = [json.loads(Path(p).with_suffix(".json").read_text()) for p in paths[1 + len(also):]]
    lines = [
        "# What moves the prior: teacher, loss weights, motion history",
        "",
        f"Commit `{git_commit()}`, {cpu_model()}, {workers} workers, {time.time() - start:.0f} s. Remade by "
        f"`python -m studies.prior_levers report {folder} --episodes {episodes} --workers {workers}"
        + "".join(f" --also {a}" for a in also) + "`; the fits "
        "and the collection: the module docstring. Success in % of "
        f"{episodes} validation episodes per scenario and profile (seeds {VALIDATION_SEED} + 1000 * scenario + i, "
        "not the benchmark's); the prior alone, greedy, on the high-level interface; the first four columns the "
        "default traffic, the next four the paper's; ± the normal 95% interval of the profile's rate.",
        "",
        *rows,
        "",
    ]
    if fits:
        first = fits[0]
        lines += [f"Each fit: {first['states']} labelled states ({first['run']}), {first['updates']} gradient steps "
                  f"of {first['batch_size']} ({first['epochs']} passes), Adam {first['learning_rate']}, from "
                  f"`{INIT}`. The two teachers agree on {100 * first['teachers_agree']:.1f}% of the states; label "
                  f"shares (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) of the privileged labels: "
                  f"{first['label_shares']}.", ""]
    out.write_text("\n".join(lines))
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit")
    f.add_argument("run")
    f.add_argument("--variant", choices=VARIANTS, required=True)
    f.add_argument("--out", type=Path, default=Path("runs/levers"))
    f.add_argument("--updates", type=int, default=3000)
    f.add_argument("--batch-size", type=int, default=256)
    f.add_argument("--learning-rate", type=float, default=3e-4)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--init", default=INIT, help="the prior the fit starts from")
    f.add_argument("--name", default="", help="the saved model's name (default: the variant's)")
    r = sub.add_parser("report")
    r.add_argument("folder", type=Path)
    r.add_argument("--episodes", type=int, default=50)
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--also", action="append", default=[], help="another prior to drive beside the variants")
    r.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "prior_levers.md")
    args = parser.parse_args(argv)
    if args.command == "fit":
        fit(args.run, args.variant, args.out, args.updates, args.batch_size, args.learning_rate, args.seed,
            args.init, args.name)
    else:
        print(report(args.folder, args.episodes, args.workers, args.out, tuple(args.also)))


if __name__ == "__main__":
    main()
