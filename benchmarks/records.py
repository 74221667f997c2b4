"""The episode records of ``benchmarks.evaluate``: their methods, cost settings and keys, and reading a log.

Its own module so that the dependency is one-way: ``benchmarks.evaluate`` (runs episodes) and
``benchmarks.tables`` / ``benchmarks.figures`` (records in, tables and figures out) both import
this, and ``benchmarks.tables`` never imports ``benchmarks.evaluate``.

A record (one line of ``episodes.jsonl`` / ``validation.jsonl``) has at least ``method`` (one of
``METHODS``, or a row name of ``benchmarks.tables.labelled``), ``scenario``, ``episode`` (index
within the scenario), ``seed``, ``cost`` (``form:w_term`` for a method with MPPI, ``NO_COST``
otherwise; absent in records older than the sweep), ``model`` (the path of the learned model,
``""`` for MPPI; absent in records older than several models), ``sampler_seed`` (what the MPPI
sampler's seed adds to the episode's, ``benchmarks.evaluate --sampler-seeds``; absent before it
existed: 0), ``settings`` (the digest of the run's settings) and, for the MPPI methods, ``setup``
(the planner setup's name, e.g. ``"ours"``; both absent before named setups), ``model_sha`` (the
content digest of the learned model's file, ``agents.model_files.file_digest``, with the world
model's after a ``+`` for the methods that plan with it; absent before it was logged and for MPPI),
``success``, ``effort``, ``comfort``, ``step_ms`` (time of every control step) and ``path``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from agents.model_files import FAMILY_NAMES
from agents.training.state_files import append_line, read_lines, repair_log
from agents.planning.driving_cost import TERMINAL_COSTS  # the one list of terminal forms (this imports torch)

METHODS = ("MPPI", "SAC", "Prior", "SAC+MPPI", "HOLO-MPPI", "Expert")
PAPER_METHODS = METHODS[:5]  # the paper's Table I; "Expert" (the privileged TrafficAwareExpert) on request
MODEL_KIND = {"Prior": "prior", "HOLO-MPPI": "prior", "SAC": "sac", "SAC+MPPI": "sac"}  # the model a method needs
PLANNING_METHODS = ("MPPI", "SAC+MPPI", "HOLO-MPPI")  # the ones a terminal cost applies to
SWEEP = tuple(f"{form}:{w}" for form in TERMINAL_COSTS for w in (1, 5, 10))  # Table II
DEFAULT_COST = "linear:1"
NO_COST = "-"  # the cost field of a method without MPPI
LOGS = ("episodes.jsonl", "validation.jsonl", "sessions.jsonl")  # what a run appends to in its --out


def cost_setting(record: dict) -> str:
    """A record's cost setting (records written before the sweep existed have none: the default)."""
    return record.get("cost", DEFAULT_COST if record["method"] in PLANNING_METHODS else NO_COST)


def at_cost(records: list[dict], cost: str) -> list[dict]:
    """The records of the MPPI methods at setting ``cost`` and those of the methods without MPPI."""
    return [r for r in records if cost_setting(r) in (cost, NO_COST)]


def record_family(record: dict) -> str:
    """How the record's learned model was trained (``agents.model_files.model_family``): the record's
    ``family``, or for records from before families were logged, read off the shipped file's name
    (``prior_bc*``, ``prior_dagger*``, ``prior_dqn*``); ``""`` when unknown or without a model."""
    if record.get("family"):
        return record["family"]
    match = re.match(r"prior_(bc|dagger|dqn)", Path(record.get("model", "")).name)
    return FAMILY_NAMES[match.group(1)] if match else ""


def run_id(record: dict) -> str:
    """Which run of its method a record belongs to, the unit a row's success ± is over: the learned
    model's path, with ``@sampler-seed N`` after it when the MPPI sampler's seed was moved by N
    (``""`` for vanilla MPPI at the episode's own seed)."""
    offset = record.get("sampler_seed", 0)
    return record.get("model", "") + (f"@sampler-seed {offset}" if offset else "")


def job_key(record: dict) -> tuple[str, str, int, str, str, int, str, str]:
    """``(method, scenario, episode, cost, model, sampler seed, settings, model sha)``: what identifies
    one job of a log; ``settings`` is the digest of the run's settings
    (``benchmarks.episodes.settings_digest``), ``""`` in records from before the named planner setups
    (their settings are in the command line that ``sessions.jsonl`` keeps); ``model sha`` the content
    digest of its models (``""`` without one, or in records from before it was logged)."""
    return (record["method"], record["scenario"], record["episode"], cost_setting(record), record.get("model", ""),
            record.get("sampler_seed", 0), record.get("settings", ""), record.get("model_sha", ""))


def _record(line: str) -> dict:
    """One line of a log, parsed and checked to have a key (a torn or foreign line: ``ValueError``)."""
    record = json.loads(line)
    if not isinstance(record, dict):
        raise ValueError(f"a {type(record).__name__}, not a record")
    job_key(record)  # KeyError without the key fields
    return record


def read_log(path: Path) -> list[dict]:
    """The records of a log (``episodes.jsonl``, ``validation.jsonl``), one per job: a job logged
    twice (two runs merged into one log) counts once, as first logged. A line a kill tore (the
    last, or one a later run appended after) is left out with a warning naming the file and the
    line (``agents.training.state_files.read_lines``): its job is not done and runs again."""
    records, seen = [], set()
    for record in read_lines(Path(path), _record):
        if job_key(record) not in seen:
            seen.add(job_key(record))
            records.append(record)
    return records


def distinct_models(records: list[dict], log: Path | str = "the log") -> list[dict]:
    """The records, where one model path was logged with files of different contents (a model
    replaced at its path between runs into one ``--out``), each content its own model:
    ``model`` becomes ``path@sha`` (with a warning naming the path), so no table pools two
    models' episodes under one name. Records from before contents were logged keep the path."""
    import warnings

    shas: dict[str, set[str]] = {}
    for r in records:
        if r.get("model") and r.get("model_sha"):
            shas.setdefault(r["model"], set()).add(r["model_sha"])
    replaced = {path for path, found in shas.items() if len(found) > 1}
    for path in sorted(replaced):
        warnings.warn(f"{log}: {path} was logged as {len(shas[path])} different files (contents "
                      f"{', '.join(sorted(shas[path]))}): the tables count each as a model of its own, named "
                      "path@contents; give a new model its own path or --out", stacklevel=2)
    return [{**r, "model": f"{r['model']}@{r['model_sha']}"} if r.get("model") in replaced and r.get("model_sha")
            else r for r in records]


def repair_logs(out: Path) -> None:
    """Before a run appends to ``out``'s logs: a torn line of each cut off, with a warning naming the
    file and the line (``agents.training.state_files.repair_log``)."""
    for name in LOGS:
        repair_log(Path(out) / name, _record if name != "sessions.jsonl" else json.loads)


def done_jobs(path: Path) -> set[tuple]:
    return {job_key(r) for r in read_log(path)}


def record_session(out: Path, session: dict) -> None:
    """Append one invocation's account (command, commit, machine, setup, models, wall time) to
    ``<out>/sessions.jsonl``."""
    append_line(out / "sessions.jsonl", json.dumps(session))


def read_sessions(out: Path) -> list[dict]:
    return read_lines(Path(out) / "sessions.jsonl")


def report_header(out: Path) -> str:
    """Where the episodes of ``out`` came from: every invocation that added some (its command, setup,
    models, commit and machine), then the text of ``<out>/NOTES.md`` if there is one (what was done by
    hand, e.g. logs of other runs merged in). Sessions from before the named setups name their
    settings in their command line."""
    sessions = read_sessions(out)
    if not sessions:
        return ""
    lines = ["# Paired evaluation (the paper's Table I layout)", "",
             f"Episodes from {len(sessions)} invocation(s), {sum(s['wall_time_s'] for s in sessions) / 60:.1f} min "
             "of wall time in all:", ""]
    for s in sessions:
        models = ", ".join(f"{k} " + ", ".join(f"`{path}`" for path in ([v] if isinstance(v, str) else v))
                           for k, v in s["models"].items()) or "none"
        setup = f"planner setup {s['setup']} (`{s['setup_digest']}`); " if s.get("setup") else ""
        env = "".join(f"; {k.removeprefix('env.').replace('_', ' ')} {v}" for k, v in s.get("env", {}).items())
        ended = " (interrupted: the run was killed; recorded by the next)" if s.get("interrupted") else ""
        lines.append(f"- `{s['command']}`{ended}: {s['episodes_run']} episodes, {s['wall_time_s'] / 60:.1f} min, "
                     f"{s['workers']} worker(s), commit `{s['commit']}`, {s['finished']}, {s['cpu']}; {setup}"
                     f"models: {models}{env}")
    if (out / "NOTES.md").exists():
        lines += ["", (out / "NOTES.md").read_text().strip()]
    return "\n".join(lines) + "\n\n"


def write_report(text: str, path: Path | None, echo: bool = True) -> None:
    """Print the report ``text`` (``echo``) and write it to ``path``, its folder made, when given."""
    if echo:
        print(text)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def check_report(parser, path: Path | None) -> None:
    """A usage error now, before any episode runs, unless ``--report`` ``path`` is a file that can be
    written (its folder is made if missing)."""
    if path is None:
        return
    if path.is_dir() or str(path).endswith(("/", "\\")):
        parser.error(f"--report {path} is a folder: name the report's file (e.g. {Path(path) / 'report.md'})")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        parser.error(f"--report {path}: its folder cannot be made ({type(error).__name__}: {error.strerror or error})")
