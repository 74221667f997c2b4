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
existed: 0), ``success``, ``effort``,
``comfort``, ``step_ms`` (time of every control step) and ``path``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from agents.model_files import FAMILY_NAMES
from agents.planning.driving_cost import TERMINAL_COSTS  # the one list of terminal forms (this imports torch)

METHODS = ("MPPI", "SAC", "Prior", "SAC+MPPI", "HOLO-MPPI", "Expert")
PAPER_METHODS = METHODS[:5]  # the paper's Table I; "Expert" (the privileged TrafficAwareExpert) on request
MODEL_KIND = {"Prior": "prior", "HOLO-MPPI": "prior", "SAC": "sac", "SAC+MPPI": "sac"}  # the model a method needs
PLANNING_METHODS = ("MPPI", "SAC+MPPI", "HOLO-MPPI")  # the ones a terminal cost applies to
SWEEP = tuple(f"{form}:{w}" for form in TERMINAL_COSTS for w in (1, 5, 10))  # Table II
DEFAULT_COST = "linear:1"
NO_COST = "-"  # the cost field of a method without MPPI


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


def job_key(record: dict) -> tuple[str, str, int, str, str, int]:
    """``(method, scenario, episode, cost, model, sampler seed)``: what identifies one job of a log."""
    return (record["method"], record["scenario"], record["episode"], cost_setting(record), record.get("model", ""),
            record.get("sampler_seed", 0))


def read_log(path: Path) -> list[dict]:
    """The records of a log (``episodes.jsonl``, ``validation.jsonl``), one per job: a job logged
    twice (two runs merged into one log) counts once, as first logged."""
    if not path.exists():
        return []
    records, seen = [], set()
    for line in path.read_text().splitlines():
        if line.strip():
            record = json.loads(line)
            if job_key(record) not in seen:
                seen.add(job_key(record))
                records.append(record)
    return records
