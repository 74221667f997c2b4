"""What every training run shares, whatever trains it: the files of a run's folder beyond the
checkpoints (``eval.csv``, ``sessions.csv``, ``status.json``), whole-model checks, the non-finite
stop, the one-line exit of a run that cannot go on, and the prior a run starts from.

A library: it imports no trainer and no command line, so the trainers (``sb3_trainer``,
``train_dagger``, ``train_bc``, ``train_world_model``), ``keep_prior`` and ``curves`` all import it
and none of them another's CLI.
"""

from __future__ import annotations

import csv
import json
import time
import warnings
import zipfile
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from agents.networks.policy import NetworkConfig
from agents.training.state_files import append_line, repair_log, write_text_atomically
from holo_env.validation import check_int, check_real


def zip_problem(path: Path) -> str:
    """Why ``path`` is not a whole SB3 model zip ("" when it is): a kill while it was written truncates it."""
    try:
        with zipfile.ZipFile(path) as archive:
            names, corrupt = archive.namelist(), archive.testzip()  # testzip: every member's CRC
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError) as error:
        return f"{type(error).__name__}: {error}"
    if corrupt is not None:
        return f"its member {corrupt} is corrupt"
    missing = {"data", "policy.pth"} - set(names)
    return f"no {', '.join(sorted(missing))} in it: not an SB3 model" if missing else ""


class NonFiniteTraining(RuntimeError):
    """A loss or a parameter of the model became NaN or infinite: the run stops, keeping its last good checkpoint."""


# the losses SB3 logs per gradient step (DQN: loss; SAC: the other three)
LOSS_KEYS = ("train/loss", "train/actor_loss", "train/critic_loss", "train/ent_coef_loss")


def non_finite(model) -> str:
    """What of an SB3 model is not finite ("" when all is): a logged loss of the last gradient step,
    a policy parameter, SAC's entropy coefficient."""
    logged = getattr(getattr(model, "logger", None), "name_to_value", {}) or {}
    for key in LOSS_KEYS:
        if key in logged and not np.isfinite(logged[key]):
            return f"its {key.removeprefix('train/')} is {logged[key]}"
    tensors = [(f"parameter {name}", p) for name, p in model.policy.named_parameters()]
    if getattr(model, "log_ent_coef", None) is not None:
        tensors.append(("entropy coefficient", model.log_ent_coef))
    for name, tensor in tensors:
        if not bool(torch.isfinite(tensor).all()):
            return f"its {name} holds NaN or infinite values"
    return ""


class BufferTooLarge(ValueError):
    """``--buffer-size`` asks for a replay buffer larger than the machine's memory."""


@contextmanager
def run_errors_exit():
    """A training command line's body: a run that cannot go on (another holds its folder, the model
    became NaN) ends it as ``SystemExit("error: ...")``, one line, instead of a traceback."""
    from agents.training.state_files import FolderBusy

    try:
        yield
    except (FolderBusy, NonFiniteTraining, BufferTooLarge) as error:
        raise SystemExit(f"error: {error}") from None


EVAL_COLUMNS = ["timesteps", "scenario", "success_rate", "mean_return", "episodes", "wall_time_s"]


def history_row(line: str) -> list[str]:
    """One row of ``eval.csv`` (``EVAL_COLUMNS``), checked: a row a kill tore is a ``ValueError``."""
    row = next(csv.reader([line]))
    int(row[0]), float(row[2]), float(row[3])
    return row


def trim_history(path: Path, steps: int) -> None:
    """``eval.csv`` as a run resumed at ``steps`` finds it: rows after ``steps`` (written after the
    checkpoint it resumes from, by the session a kill ended) removed, so that they are not written
    twice; a torn last row removed with a warning. Atomic."""
    if not path.exists():
        return
    repair_log(path, history_row, skip=1, strict_tail=True)
    header, *rows = path.read_text().splitlines()
    kept = [row for row in rows if row.strip() and int(history_row(row)[0]) <= steps]
    if len(kept) < len(rows):
        write_text_atomically(path, "".join(line + "\n" for line in [header, *kept]))


def read_status(out: Path) -> dict:
    """``<out>/status.json`` ({} if none); one a kill left unreadable (written in place before
    status files were atomic) is ``{}`` with a warning naming it, never a run that cannot resume."""
    path = Path(out) / "status.json"
    if not path.exists():
        return {}
    try:
        status = json.loads(path.read_text())
        return status if isinstance(status, dict) else {}
    except (OSError, ValueError) as error:
        warnings.warn(f"{path} is unreadable ({type(error).__name__}: {error}): its wall time is lost, the run "
                      "resumes from its checkpoints", stacklevel=2)
        return {}


SESSION_COLUMNS = 3  # sessions.csv: finished, timesteps (or updates), wall time [s]


def session_row(line: str) -> list[str]:
    """One row of a training run's ``sessions.csv``, checked (a torn one is a ``ValueError``)."""
    row = line.split(",")
    if len(row) != SESSION_COLUMNS:
        raise ValueError(f"{len(row)} fields, not {SESSION_COLUMNS}")
    int(row[1]), float(row[2])
    return row


def append_session(out: Path, steps: int, elapsed: float) -> None:
    """One row of ``<out>/sessions.csv`` for a session that finished (a torn row of a killed one repaired first)."""
    path = Path(out) / "sessions.csv"
    repair_log(path, session_row, strict_tail=True)
    append_line(path, f"{time.strftime('%Y-%m-%dT%H:%M:%S')},{steps},{elapsed:.1f}")


def initial_prior(config):
    """The meta-action prior ``config.init`` names (a ``TrainConfig``), checked (``agents.model_files.ModelError``
    naming ``--init``, the file and the problem: missing, corrupt, not a DQN, not Discrete(5))."""
    from agents.model_files import load_sb3_model

    return load_sb3_model("prior", config.init, option="--init")


def prior_network(model) -> NetworkConfig:
    """The ``NetworkConfig`` an SB3 model with ``HoloFeaturesExtractor`` was built with."""
    saved = model.policy_kwargs.get("features_extractor_kwargs", {}).get("config", {})
    saved = saved if isinstance(saved, dict) else asdict(saved)
    return NetworkConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})


def check_network(owner: str, network: NetworkConfig) -> None:
    """Every size of the policy network a whole number in range and its goal scale finite (beyond
    ``NetworkConfig``'s own checks): ``ValueError`` naming ``owner.network.<field>`` and the value."""
    name = f"{owner}.network"
    for field_name, low in (("kinematics_features", 1), ("attention_heads", 1), ("image_features", 0),
                            ("goal_features", 1)):
        check_int(name, field_name, getattr(network, field_name), low, 4096)
    for field_name in ("image_channels", "head"):
        for size in getattr(network, field_name):
            check_int(name, field_name, size, 1, 4096)
    check_real(name, "goal_input_scale", network.goal_input_scale, 0.0, 1e6, low_open=True)
