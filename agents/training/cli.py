"""Command lines from config dataclasses: one ``--option`` per field, its help the field's doc.

A field is documented either by an attribute docstring on the line(s) after it (``EnvConfig``)
or by a trailing ``# comment`` on its line (``TrainConfig``); ``field_docs`` reads both from the
source, so the docs live in one place. ``command_line`` writes a config back as the call that
gives it, and parsing that call gives the same config again (``tests/test_cli.py``): a shipped
record's command reproduces its run.
"""

from __future__ import annotations

import argparse
import ast
import copy
import functools
import inspect
import io
import json
import re
import shlex
import textwrap
import tokenize
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path

TRUE, FALSE = ("true", "1", "yes"), ("false", "0", "no")


def parse_bool(text: str) -> bool:
    """``true|false|1|0|yes|no`` (any case). ``type=bool`` would make ``--flag false`` true."""
    if text.lower() in TRUE + FALSE:
        return text.lower() in TRUE
    raise argparse.ArgumentTypeError(f"expected one of {', '.join(TRUE + FALSE)}, got {text!r}")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: doc}`` for the dataclass ``cls`` and its dataclass bases: the attribute docstring
    after a field, else the trailing comments on its line(s). Undocumented fields are absent."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if is_dataclass(klass):
            docs.update(_own_field_docs(klass))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source to read (e.g. defined in a REPL): options without docs
        return {}
    comments = {token.start[0]: token.string.lstrip("#").strip()
                for token in tokenize.generate_tokens(io.StringIO(source).readline) if token.type == tokenize.COMMENT}
    body = ast.parse(source).body[0].body
    docs = {}
    for node, after in zip(body, [*body[1:], None]):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
            doc = after.value.value
        else:
            doc = " ".join(comments[line] for line in range(node.lineno, node.end_lineno + 1) if line in comments)
        if doc.strip():
            docs[node.target.id] = " ".join(doc.split())  # argparse re-wraps help anyway
    return docs


class _StoreTuple(argparse.Action):
    """``nargs`` collects a list; the config's field (and its ``==``) wants a tuple."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, tuple(values))


def _word_type(hint):
    """The ``type=`` that reads one word of a field of type ``hint``; None if none does."""
    return parse_bool if hint is bool else hint if hint in (int, float, str) else None


def _metavar(hint) -> str:
    return "{true,false}" if hint is bool else hint.__name__.upper()


def _argument_kwargs(cls: type, name: str, hint) -> dict:
    """``add_argument`` keywords that parse the field ``name`` of type ``hint``."""
    if _word_type(hint):
        return {"type": _word_type(hint), "metavar": _metavar(hint)}
    args = typing.get_args(hint)
    elements = set(args) - {Ellipsis}
    if typing.get_origin(hint) is tuple and len(elements) == 1 and _word_type(element := next(iter(elements))):
        return {"type": _word_type(element), "nargs": "*" if Ellipsis in args else len(args), "action": _StoreTuple,
                "metavar": _metavar(element)}
    raise TypeError(f"add_config_options: {cls.__name__}.{name} has type {hint}, which has no option; valid types "
                    f"are int, float, str, bool, tuples of one of them, or a dataclass (left out); "
                    f"pass skip=({name!r},) to leave it out")


def _words(value) -> list[str]:
    """``value`` as the command-line words that parse back to it."""
    if isinstance(value, bool):
        return ["true" if value else "false"]
    if isinstance(value, (tuple, list)):  # (a list: a tuple read back from config.json)
        return [word for item in value for word in _words(item)]
    return [str(value)]  # str(float) is its repr: exact


def _options(defaults, skip: tuple[str, ...], prefix: str = ""):
    """``(option name, dest, owning class, field, default value)`` for each field of ``defaults`` that
    ``add_config_options`` makes an option of; a field holding a dataclass gives one option per field
    of it, named ``<field>.<its field>`` (``--network.image-features``), recursively."""
    for f in fields(defaults):
        if not f.init or f.name in skip:
            continue
        value = getattr(defaults, f.name)
        if is_dataclass(value):
            yield from _options(value, (), f"{prefix}{f.name}.")
        else:
            yield "--" + (prefix + f.name).replace("_", "-"), prefix + f.name, type(defaults), f.name, value


def add_config_options(parser: argparse.ArgumentParser, defaults, skip: tuple[str, ...] = ()) -> None:
    """One ``--option`` per field of the dataclass instance ``defaults`` (``_`` becomes ``-``), its
    help the field's doc (``field_docs``) and default. A field holding a dataclass (``network``)
    gives ``--network.<field>`` options (``config_from_options`` nests them back); fields named in
    ``skip`` are left out."""
    for option, dest, cls, name, value in _options(defaults, skip):
        shown = shlex.join(_words(value)) or "empty"
        doc = field_docs(cls).get(name, "")
        help_text = f"{doc} (default: {shown})".strip().replace("%", "%%")  # % is argparse's
        parser.add_argument(option, dest=dest, default=value, help=help_text,
                            **_argument_kwargs(cls, name, typing.get_type_hints(cls)[name]))


def config_from_options(cls: type, options: dict):
    """``cls(**options)`` where the dotted keys of ``add_config_options`` (``network.image_features``)
    become the dataclass fields they name (a ``NetworkConfig`` for ``network``)."""
    flat, nested = {}, {}
    for key, value in options.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    hints = typing.get_type_hints(cls)
    for head, values in nested.items():
        flat[head] = config_from_options(hints[head], values)
    return cls(**flat)


def config_or_usage_error(parser: argparse.ArgumentParser, cls: type, options: dict):
    """``config_from_options(cls, options)``, a bad value (the config's ``ValueError``, e.g.
    ``TrainConfig.gamma must be a finite number in [0, 1], got nan``) a usage error naming its option
    (``--gamma``), before any work starts."""
    try:
        return config_from_options(cls, options)
    except (TypeError, ValueError, ArithmeticError) as error:
        message = re.sub(r"\b[A-Z]\w*Config\.([a-z_.]+[a-z_])\b",
                         lambda m: f"--{m.group(1).replace('_', '-')} ({m.group(0)})", str(error), count=1)
        parser.error(message)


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
            value = _value_at(saved, dest)
        except (KeyError, AttributeError, TypeError):
            continue
        options[dest] = tuple(value) if isinstance(options[dest], tuple) and isinstance(value, list) else value
    return options


def _value_at(config: dict, dest: str):
    """``config["a"]["b"]`` for ``dest`` ``"a.b"`` (a config.json nests dataclasses as dicts); KeyError if absent."""
    for key in dest.split("."):
        config = config[key] if isinstance(config, dict) else getattr(config, key)
    return config


def command_line(module: str, config: dict, defaults, skip: tuple[str, ...] = ()) -> str:
    """The ``python -m module`` call that gives ``config`` (a dict of the dataclass ``defaults``'
    fields, e.g. a run's config.json): the options of ``add_config_options`` whose value differs
    from the default, as ``--name value`` words quoted for a POSIX shell."""
    words = ["python", "-m", module]
    for option, dest, _, _, default in _options(defaults, skip):
        try:
            value = _value_at(config, dest)
        except (KeyError, AttributeError):  # a record from before the field existed
            continue
        if _words(value) != _words(default):
            words += [option, *_words(value)]
    return shlex.join(words)
