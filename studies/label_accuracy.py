"""How well the prior network generalises from DAgger labels: ``python -m studies.label_accuracy --help``.

Fits a fresh prior network (``agents.training.train_bc.new_prior``, cross-entropy as DAgger fits
it) to the labelled states of some DAgger iterations and scores it, every ~1000 updates, on the
states of others (a later learner's visits: the states it must get right). A question about the
network and the data, asked in minutes instead of a DAgger run and a benchmark:

    python -m studies.label_accuracy --train runs/dagger_g20_s0:0-7 --test runs/dagger_g20_s0:8-9
    python -m studies.label_accuracy --train runs/dagger_g20_s0:0-7 runs/dagger_g20_s1 \\
        runs/dagger_g20_s2 runs/dagger_g20_s3 --test runs/dagger_g20_s0:8-9 --updates 8000
    python -m studies.label_accuracy --init models/prior_dagger.zip --train runs/dagger_paper_s0:0 \\
        --test runs/dagger_paper_s0:1 --updates 1500 --evaluate-every 150

``--init`` fine-tunes a trained prior instead (its network; the first line, at 0 updates, scores
it as given): how many updates, at which step size, a DAgger round from it can take before it
forgets more than it learns.

A data set is ``RUN_DIR`` (all its ``data/iteration_*.npz``) or ``RUN_DIR:A-B`` (iterations A to B).
``--network.*`` options change the network (``NetworkConfig``; default: the DAgger priors'). Prints
one line per evaluation and writes them to ``--out`` (JSON, with the command and the commit).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

def load(specs: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The observations ``{key: (N, ...)}`` and labels ``(N,)`` of the data sets ``specs``."""
    from agents.training.dagger_data import OBSERVATION_KEYS, load_data

    parts = load_data(specs)
    return ({k: np.concatenate([p[k] for p in parts]) for k in OBSERVATION_KEYS},
            np.concatenate([p["label"] for p in parts]))


def predictions(model, observations: dict[str, np.ndarray], batch: int = 1024) -> np.ndarray:
    import torch

    out = []
    with torch.no_grad():
        for i in range(0, len(observations["goal"]), batch):
            tensors = model.policy.obs_to_tensor({k: v[i:i + batch] for k, v in observations.items()})[0]
            out.append(model.policy.q_net(tensors).argmax(-1).numpy())
    return np.concatenate(out)


def main(argv=None) -> None:
    import gymnasium as gym
    import torch

    import holo_env  # noqa: F401 (registers the envs)
    from agents.networks.policy import NetworkConfig
    from agents.provenance import git_commit
    from agents.cli import add_config_options, config_from_options
    from agents.training.train_bc import fit_labels, new_prior
    from agents.training.train_dagger import DaggerConfig
    from holo_env.meta_actions import MetaAction

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", nargs="+", required=True, help="data sets to fit: RUN_DIR or RUN_DIR:A-B")
    parser.add_argument("--test", nargs="+", required=True, help="data sets to score on")
    parser.add_argument("--updates", type=int, default=4000, help="gradient steps of --batch-size")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--learning-rate", type=float, default=3e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", default="", help="fine-tune this prior (its network) instead of a fresh one")
    parser.add_argument("--evaluate-every", type=int, default=1000, help="[updates] between scores (rounded to epochs)")
    parser.add_argument("--out", type=Path, help="JSON of the evaluations (default: print only)")
    add_config_options(parser, DaggerConfig().network)  # --goal-input-scale, --image-features ...
    args = vars(parser.parse_args(argv))
    fixed = {k: args.pop(k) for k in ("train", "test", "updates", "batch_size", "learning_rate", "seed", "out", "init",
                                      "evaluate_every")}
    network = config_from_options(NetworkConfig, args)
    initial = None
    if fixed["init"]:
        from agents.model_files import load_sb3_model
        from agents.training.runs import prior_network

        initial = load_sb3_model("prior", fixed["init"], option="--init")
        network = prior_network(initial)

    torch.set_num_threads(1)
    train_obs, train_labels = load(fixed["train"])
    test_obs, test_labels = load(fixed["test"])
    model = new_prior(gym.make("holo/MultiScenario-v0", action_type="high"), fixed["seed"], fixed["learning_rate"],
                      network)
    if initial is not None:
        model.policy.load_state_dict(initial.policy.state_dict())
    optimiser = torch.optim.Adam(model.policy.q_net.parameters(), lr=fixed["learning_rate"])
    generator = torch.Generator().manual_seed(fixed["seed"])
    batches = math.ceil(len(train_labels) / fixed["batch_size"])
    epochs_per_evaluation = max(1, round(fixed["evaluate_every"] / batches))
    history, updates, start = [], 0, time.time()
    slower = test_labels == MetaAction.SLOWER  # the braking the priors miss before crashes (docs/training.md)
    print(f"{len(train_labels)} training states, {len(test_labels)} test states", file=sys.stderr)

    def score(train_accuracy):
        predicted = predictions(model, test_obs)
        history.append({"updates": updates, "train_accuracy": train_accuracy,
                        "test_accuracy": round(float((predicted == test_labels).mean()), 4),
                        "slower_recall": round(float((predicted[slower] == MetaAction.SLOWER).mean()), 4) if slower.any() else None,
                        "wall_time_s": round(time.time() - start, 1)})
        print(json.dumps(history[-1]), flush=True)

    if initial is not None:  # the prior as given
        score(round(float((predictions(model, train_obs) == train_labels).mean()), 4))
    while updates < fixed["updates"]:
        fit = fit_labels(model, train_obs, train_labels, epochs_per_evaluation, fixed["batch_size"], optimiser,
                         generator, desc="epochs")
        updates += epochs_per_evaluation * batches
        score(round(fit[-1]["accuracy"], 4))
    if fixed["out"]:
        record = {"command": shlex.join(["python", "-m", "studies.label_accuracy", *argv]), "commit": git_commit(),
                  "train_states": int(len(train_labels)), "test_states": int(len(test_labels)),
                  "network": asdict(network), "history": history}
        fixed["out"].parent.mkdir(parents=True, exist_ok=True)
        fixed["out"].write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
