"""Copy a run's latest checkpoint to ``models/`` with a record of how it was trained.

``python -m agents.training.ship runs/prior_s0 --name prior_dqn`` writes ``models/prior_dqn.zip`` (the
SB3 model, policy weights without the replay buffer) and ``models/prior_dqn.json``: the training
command, the steps, the wall time, the config and the source checkpoint. A world-model run
(``agents.training.train_world_model``: ``world_model.pt``) ships as ``models/<name>.pt`` the same way,
its steps being gradient updates.
"""

from __future__ import annotations

import datetime
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from agents.cli import option, parse_config
from agents.training.train_world_model import WorldModelTrainConfig, command_line as world_model_command
from agents.cli import command_line
from agents.training.runs import read_status, session_row
from agents.training.sb3_trainer import default_config, latest_checkpoint
from agents.training.state_files import read_lines
from agents.provenance import git_commit

MAX_ARTIFACT_BYTES = 20 * 2**20


def reconstructed_command(config: dict) -> str:
    """The CLI call that gives ``config`` (for runs whose config.json predates the ``command`` key)."""
    module = "agents.training.train_prior" if config["algorithm"] == "dqn" else "agents.training.train_sac"
    return command_line(module, config, default_config(config["algorithm"]), skip=("algorithm",))


def training_sessions(run_dir: Path) -> list[dict]:
    """Each session of a run (the first and every ``--resume``) with its command, oldest first:
    ``{"start_timesteps", "command"}`` for a DQN / SAC run (``monitor/session_<n>/session.json``),
    ``{"iterations", "command"}`` for a DAgger run (``status.json``'s history). A session recorded
    before commands were logged has ``command`` None."""
    sessions = []
    folders = sorted((run_dir / "monitor").glob("session_*"), key=lambda p: int(p.name.rpartition("_")[2]))
    for folder in folders:
        info = json.loads((folder / "session.json").read_text()) if (folder / "session.json").exists() else {}
        sessions.append({"start_timesteps": info.get("start_timesteps"), "command": info.get("command")})
    status = run_dir / "status.json"
    for entry in (json.loads(status.read_text()).get("history", []) if status.exists() else []):
        if sessions and "iterations" in sessions[-1] and sessions[-1]["command"] == entry.get("command"):
            sessions[-1]["iterations"].append(entry["iteration"])
        else:
            sessions.append({"iterations": [entry["iteration"]], "command": entry.get("command")})
    return sessions


@dataclass(frozen=True)
class ShipOptions:
    """The command line of ``agents.training.ship``."""

    run_dir: Path = option(positional=True)  # the run's --out-dir
    name: str = option()  # the shipped files' name: models/<name>.zip (or .pt) and .json
    models_dir: Path = Path("models")  # where to ship to


def main(argv=None) -> None:
    args, _ = parse_config(ShipOptions, argv, __doc__)
    if (args.run_dir / "world_model.pt").exists():
        return ship_world_model(args)
    found = latest_checkpoint(args.run_dir)
    final = args.run_dir / "final_model.zip"
    config = json.loads((args.run_dir / "config.json").read_text())
    status = read_status(args.run_dir)
    if found is None and not final.exists():
        raise SystemExit(f"no checkpoint or final model in {args.run_dir}")
    source, steps = found if found is not None else (final, None)
    check_shippable(source, "sac" if config.get("algorithm") == "sac" else "prior")
    if source.stat().st_size > MAX_ARTIFACT_BYTES:
        raise SystemExit(f"{source} is {source.stat().st_size / 2**20:.1f} MB, over the 20 MB limit for shipped models")
    args.models_dir.mkdir(parents=True, exist_ok=True)
    target = args.models_dir / f"{args.name}.zip"
    shutil.copyfile(source, target)
    record = {
        "model": str(target), "source": str(source), "timesteps": steps if steps is not None else status.get("timesteps"),
        # (runs started before status.json had the cumulative figure recorded this session's only)
        "wall_time_s": status.get("wall_time_s", status.get("wall_time_s_this_session")),
        "command": config.get("command") or reconstructed_command(config),
        "sessions": training_sessions(args.run_dir),  # a resumed run: every session's command
        "config": config, "shipped": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": git_commit(),
    }
    (args.models_dir / f"{args.name}.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps({k: record[k] for k in ("model", "timesteps", "wall_time_s", "command")}, indent=2))


def check_shippable(source: Path, kind: str) -> None:
    """``SystemExit`` naming ``source`` unless it loads as a model of ``kind`` (``"prior"``, ``"sac"``,
    ``"world_model"``) with every weight finite: no NaN model reaches ``models/``."""
    from agents.model_files import ModelError, load_sb3_model, load_world_model

    try:
        load_world_model(str(source)) if kind == "world_model" else load_sb3_model(kind, str(source), option="ship")
    except ModelError as error:
        raise SystemExit(f"error: not shipped: {error}") from None


def ship_world_model(args) -> None:
    """``world_model.pt`` plus its record: the command, updates, data and wall time over all sessions."""
    source = args.run_dir / "world_model.pt"
    check_shippable(source, "world_model")
    config = json.loads((args.run_dir / "config.json").read_text())
    sessions = read_lines(args.run_dir / "sessions.csv", session_row, strict_tail=True)  # a torn row of a killed session left out
    args.models_dir.mkdir(parents=True, exist_ok=True)
    target = args.models_dir / f"{args.name}.pt"
    shutil.copyfile(source, target)
    record = {
        "model": str(target), "source": str(source), "updates": int(sessions[-1][1]),
        "wall_time_s": round(sum(float(s[2]) for s in sessions), 1),
        "command": config.get("command") or world_model_command(WorldModelTrainConfig(**config)),
        "config": config, "shipped": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": git_commit(),
    }
    (args.models_dir / f"{args.name}.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps({k: record[k] for k in ("model", "updates", "wall_time_s", "command")}, indent=2))


if __name__ == "__main__":
    main()
