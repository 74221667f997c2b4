"""A training run's folder on the command line: ``--resume`` (go on with the run in ``--out-dir``,
its own options unless given) and ``--overwrite`` (start afresh over it); without either, a folder
that holds a run is refused. The options themselves come from the config dataclasses (``agents.cli``).
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

from agents.cli import add_config_options, config_or_usage_error, value_at


def resumable_parser(defaults, resume_help: str, description: str = "", skip: tuple[str, ...] = ()) -> argparse.ArgumentParser:
    """A trainer's command line: one option per field of the config ``defaults`` (``skip``: not
    those), plus ``--resume`` (``resume_help``) and ``--overwrite``."""
    parser = argparse.ArgumentParser(description=description)
    add_config_options(parser, defaults, skip=skip)
    add_resume_options(parser, resume_help)
    return parser


def parse_run(parser: argparse.ArgumentParser, config_cls: type, kind: str, argv=None, extra: tuple[str, ...] = (),
              fixed: dict | None = None) -> tuple[object, bool, dict]:
    """``(config, resume, {extra option: value})`` of a trainer's command line (``parse_resumable``;
    ``extra``: its options that are no config field; ``fixed``: config fields the command cannot set)."""
    options = parse_resumable(parser, argv, kind=kind)  # --resume: the run's own options unless given
    resume, _ = options.pop("resume"), options.pop("overwrite")
    others = {name: options.pop(name) for name in extra}
    return config_or_usage_error(parser, config_cls, {**(fixed or {}), **options}), resume, others


def add_resume_options(parser: argparse.ArgumentParser, resume_help: str) -> None:
    """``--resume`` (continue the run in ``--out-dir``) and ``--overwrite`` (start afresh over it):
    without either, ``parse_resumable`` refuses an ``--out-dir`` that holds a run."""
    parser.add_argument("--resume", action="store_true", help=resume_help)
    parser.add_argument("--overwrite", action="store_true",
                        help="start afresh in an --out-dir that holds another run, deleting that run's files first")


# what a training run leaves in its --out-dir (any trainer); the state a later --resume would pick up
RUN_FILES = {"config.json", "status.json", "eval.csv", "agreement.csv", "sessions.csv", "checkpoints", "checkpoint.pt",
             "data", "data.npz", "iterations", "demonstrations", "monitor", "tb", "final_model.zip", "world_model.pt",
             "learning_curves.png", "record.json", "wall_time.json"}
RUN_STATE = {"config.json", "status.json", "checkpoints", "checkpoint.pt", "data", "data.npz", "iterations",
             "final_model.zip", "world_model.pt", "eval.csv"}
KINDS = {"agents.training.train_prior": "dqn", "agents.training.train_sac": "sac",
         "agents.training.train_dagger": "dagger", "agents.training.train_world_model": "world_model"}


def run_kind(config: dict) -> str | None:
    """The trainer a run's ``config.json`` came from (``dqn``, ``sac``, ``dagger``, ``world_model``):
    its ``algorithm``, else the module of its ``command``; ``None`` if neither says."""
    if isinstance(config.get("algorithm"), str):
        return config["algorithm"]
    words = str(config.get("command", "")).split()
    module = words[words.index("-m") + 1] if "-m" in words[:-1] else ""
    return KINDS.get(module)


def _fresh_out_dir(parser: argparse.ArgumentParser, folder: Path, overwrite: bool, option: str) -> None:
    """A run that does not resume must not start in a folder that holds another run's state
    (``RUN_STATE``): a later ``--resume`` would continue that run's checkpoints under this run's
    config. Refused, or with ``overwrite`` the run's files (``RUN_FILES``; nothing else) deleted
    first, under the folder's claim, so a live run's files are never deleted."""
    import shutil

    from agents.training.state_files import FolderBusy, claim_folder

    held = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []
    state = [name for name in held if name in RUN_STATE]
    if not state:
        return
    if not overwrite:
        parser.error(f"{option} {folder} holds another run ({', '.join(state)}): pass --resume to continue it, "
                     f"--overwrite to delete it and start afresh, or another {option}")
    try:
        with claim_folder(folder, option):
            for name in held:
                path = folder / name
                if name in RUN_FILES:
                    shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    except FolderBusy as error:
        parser.error(str(error))


def parse_resumable(parser: argparse.ArgumentParser, argv=None, out_dir_dest: str = "out_dir",
                    kind: str | None = None) -> dict:
    """``vars(parser.parse_args(argv))``, where with ``--resume`` every option the command line does
    not name takes the value in the run's ``config.json`` (``<out dir>/config.json``) instead of its
    default: ``--resume --out-dir D`` continues D's run as configured, and an option given (a larger
    ``--total-steps``) overrides it. Options the record lacks (older runs) keep their defaults.

    Usage errors: ``--resume`` on another trainer's run (``kind``: this trainer's, ``run_kind``); a
    run without ``--resume`` into an ``--out-dir`` that holds one, unless ``--overwrite`` (which
    deletes it first); an ``--out-dir`` that is a file."""
    options = vars(parser.parse_args(argv))
    folder = Path(options[out_dir_dest])
    option = "--" + out_dir_dest.replace("_", "-")
    if folder.exists() and not folder.is_dir():
        parser.error(f"{option} {folder} is a file, not a folder: give a folder for the run's files")
    if options.get("resume") and options.get("overwrite"):
        parser.error("--resume continues the run in --out-dir, --overwrite deletes it: give one of them")
    record = folder / "config.json"
    if not options.get("resume"):
        _fresh_out_dir(parser, folder, bool(options.get("overwrite")), option)
        return options
    if not record.exists():
        return options
    try:
        saved = json.loads(record.read_text())
        if not isinstance(saved, dict):
            raise ValueError(f"holds a {type(saved).__name__}, not a run's config")
    except (OSError, ValueError) as error:
        parser.error(f"--resume: cannot read {record} ({error})")
    found = run_kind(saved)
    if kind is not None and found is not None and found != kind:
        parser.error(f"--resume: {option} {folder} holds a {found} run ({saved.get('command', '')}), not a {kind} "
                     f"one: resume it with its own trainer, or give another {option}")
    unset = object()  # (not a str: argparse would run a str default through the option's type)
    probe = copy.deepcopy(parser)  # the same options defaulting to `unset`: which ones argv names
    probe.set_defaults(**dict.fromkeys(options, unset))
    given = {dest for dest, value in vars(probe.parse_args(argv)).items() if value is not unset}
    for dest in options:
        if dest in given:
            continue
        try:
            value = value_at(saved, dest)
        except (KeyError, AttributeError, TypeError):
            continue
        options[dest] = tuple(value) if isinstance(options[dest], tuple) and isinstance(value, list) else value
    return options
