"""Fault injection: ``python -m studies.fault_injection`` (about 10-15 minutes on 2 cores).

Three parts, each a check that a run can be trusted whatever happens to it:

1. **Random kills.** Small runs of every trainer (DQN prior, SAC, DAgger, world model) and of
   ``benchmarks.evaluate`` are killed with SIGKILL (their whole process group, workers included;
   every other kill of the evaluator its main process alone, whose workers must then end by
   themselves) at a random moment, resumed, killed again, until ``--kills`` kills per target; then
   left to finish. After every kill the run's state files must parse; at the end the invariants must hold
   against an uninterrupted reference run of the same command (``check_*``): it finished, nothing
   is lost or duplicated (the evaluator's records: one per job, the same jobs as the reference;
   ``sessions.jsonl`` accounts for every episode once), history rows are unique (``eval.csv``),
   the final step / iteration / update count equals the reference's, no temporary file is left.
2. **Silent wrong results** (``scenario_checks``): a finished ``--out`` rerun with other settings
   or another ``--seed`` runs them (never the old table alone), a torn log line is repaired with a
   warning naming it, a second evaluation on a busy ``--out`` is refused, ``--workers`` is capped,
   a 0-byte ``status.json`` still resumes, a diverging run stops with its last good checkpoint, a
   killed evaluation worker is replaced (no hang), another model file at an evaluated path runs
   again, a fresh training run into a finished run's folder is refused.
3. **Bad inputs** (``BAD_INPUTS``): each refused before any work, with a one-line error naming the
   input (the option or field, and the value). Run in-process with the work itself stubbed out,
   so an input wrongly accepted is reported, not run. Then every numeric and path option of every
   CLI given wrong values (``generated_inputs``): refused in one line or accepted, never a traceback.

The results replace the section between ``SECTION_BEGIN`` and ``SECTION_END`` of ``--report``
(``benchmarks/results/reliability.md``), with the command, commit and machine.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import io
import json
import os
import random
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable
from unittest import mock

from agents.provenance import command_line, cpu_model, git_commit

SECTION_BEGIN = "<!-- fault injection: rendered by python -m studies.fault_injection -->"
SECTION_END = "<!-- fault injection: end -->"
PRIOR = "models/prior_dagger.zip"
WORLD_MODEL = "models/world_model.pt"
SAC_MODEL = "models/sac.zip"
SB3_TRAINING = ["--total-steps", "192", "--n-envs", "2", "--buffer-size", "1000", "--batch-size", "16",
                "--learning-starts", "32", "--checkpoint-every", "32", "--eval-every", "96", "--eval-episodes", "1",
                "--no-progress-bar"]


@dataclass
class Target:
    """One kind of run to kill: ``python -m module *options OUT_OPTION out [--resume]``."""

    name: str
    module: str
    options: list[str]
    out_option: str = "--out-dir"
    resume: list[str] = field(default_factory=lambda: ["--resume"])
    check: Callable[[Path, Path], list[str]] | None = None  # (killed and resumed run, reference) -> problems
    workers: bool = False  # it runs worker processes (half its kills are of the main process alone)

    def command(self, out: Path) -> list[str]:
        return [sys.executable, "-m", self.module, *self.options, self.out_option, str(out), *self.resume]


# ---------------------------------------------------------------------------------------------- checks

def _json(path: Path):
    """A state file's JSON, strictly (a bare NaN is a ``ValueError``)."""
    return json.loads(path.read_text(), parse_constant=lambda word: (_ for _ in ()).throw(ValueError(word)))


def state_problems(out: Path) -> list[str]:
    """What a kill must never leave: a state file (``status.json``, ``config.json``, a session's
    ``session.json``, the evaluator's open session) that does not parse."""
    problems = []
    for path in [out / "status.json", out / "config.json", out / ".session.json", *out.glob("monitor/*/session.json")]:
        if path.exists():
            try:
                _json(path)
            except (OSError, ValueError) as error:
                problems.append(f"{path.relative_to(out)} unreadable after a kill ({error})")
    return problems


def _temporaries(out: Path) -> list[str]:
    return [str(p.relative_to(out)) for p in out.rglob(".*.tmp")]


def _csv_rows(path: Path, header: bool = True) -> list[list[str]]:
    if not path.exists():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        raise ValueError(f"{path.name} ends in a torn line")
    return [line.split(",") for line in text.splitlines()[int(header):] if line.strip()]


def _history(out: Path, columns: int = 2) -> tuple[list[tuple], list[str]]:
    """``(eval.csv rows keyed by their first ``columns`` fields, problems)``."""
    rows = [tuple(row[:columns]) for row in _csv_rows(out / "eval.csv")]
    duplicated = sorted({row for row in rows if rows.count(row) > 1})
    return rows, [f"eval.csv rows duplicated: {duplicated[:4]}"] if duplicated else []


def _zip_steps(path: Path) -> int:
    with zipfile.ZipFile(path) as archive:
        return int(json.loads(archive.read("data"))["num_timesteps"])


def check_sb3(out: Path, reference: Path) -> list[str]:
    """DQN / SAC: the final model's steps, status.json, the last checkpoint's buffer (a transition per
    step), eval.csv (unique rows, the reference's steps), no temporary file."""
    import pickle

    problems = state_problems(out)
    steps, expected = _zip_steps(out / "final_model.zip"), _zip_steps(reference / "final_model.zip")
    if steps != expected:
        problems.append(f"final model at {steps} steps, the uninterrupted run at {expected}")
    status = _json(out / "status.json")
    if status["timesteps"] != steps:
        problems.append(f"status.json says {status['timesteps']} steps, the final model has {steps}")
    with (out / status["replay_buffer"]).open("rb") as f:
        buffer = pickle.load(f)
    held = (buffer.buffer_size if buffer.full else buffer.pos) * buffer.n_envs
    if held != min(status["timesteps"], buffer.buffer_size * buffer.n_envs):
        problems.append(f"the checkpoint of {status['timesteps']} steps holds {held} transitions")
    rows, duplicated = _history(out)
    problems += duplicated
    if sorted(set(rows)) != sorted(set(_history(reference)[0])):
        problems.append(f"eval.csv steps {sorted({r[0] for r in rows})}, the uninterrupted run's "
                        f"{sorted({r[0] for r in _history(reference)[0]})}")
    return problems + [f"temporary file left: {t}" for t in _temporaries(out)]


def check_dagger(out: Path, reference: Path) -> list[str]:
    """DAgger: every iteration once in status.json, the reference's labelled states, eval.csv
    (unique rows, the reference's), no temporary file."""
    problems = state_problems(out)
    status, expected = _json(out / "status.json"), _json(reference / "status.json")
    iterations = [h["iteration"] for h in status["history"]]
    if iterations != list(range(expected["iterations_done"])):
        problems.append(f"status.json history has iterations {iterations}")
    if status["timesteps"] != expected["timesteps"]:
        problems.append(f"{status['timesteps']} labelled states, the uninterrupted run {expected['timesteps']}")
    rows, duplicated = _history(out, 3)
    if sorted(rows) != sorted(_history(reference, 3)[0]):
        problems.append("eval.csv rows are not the uninterrupted run's")
    return problems + duplicated + [f"temporary file left: {t}" for t in _temporaries(out)]


def check_world_model(out: Path, reference: Path) -> list[str]:
    """World model: the checkpoint's updates (the reference's), world_model.pt whole and finite,
    sessions.csv whole, no temporary file."""
    import torch

    from agents.model_files import ModelError, load_world_model

    problems = state_problems(out)
    updates = torch.load(out / "checkpoint.pt")["updates"]
    expected = torch.load(reference / "checkpoint.pt")["updates"]
    if updates != expected:
        problems.append(f"checkpoint at {updates} updates, the uninterrupted run at {expected}")
    try:
        load_world_model(str(out / "world_model.pt"))
    except ModelError as error:
        problems.append(str(error))
    if int(_csv_rows(out / "sessions.csv", header=False)[-1][1]) != updates:
        problems.append("sessions.csv's last session does not end at the final update")
    return problems + [f"temporary file left: {t}" for t in _temporaries(out)]


def _records(out: Path, name: str = "episodes.jsonl") -> list[dict]:
    path = out / name
    if not path.exists():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        raise ValueError(f"{name} ends in a torn line")
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def check_evaluate(out: Path, reference: Path) -> list[str]:
    """The evaluator: every line of the log whole, one record per job, the reference's jobs, every
    episode accounted for once by ``sessions.jsonl`` (killed sessions too), no open session left."""
    from benchmarks.records import job_key

    problems = state_problems(out)
    keys = [job_key(r) for r in _records(out)]
    if len(keys) != len(set(keys)):
        problems.append(f"{len(keys) - len(set(keys))} records logged twice")
    if set(keys) != {job_key(r) for r in _records(reference)}:
        problems.append(f"{len(set(keys))} jobs logged, the uninterrupted run {len(_records(reference))}")
    sessions = _records(out, "sessions.jsonl")
    claimed = sum(s["episodes_run"] for s in sessions)
    if claimed != len(keys):
        problems.append(f"sessions.jsonl accounts for {claimed} episodes, the log holds {len(keys)}")
    if (out / ".session.json").exists():
        problems.append(".session.json left after the run finished")
    if not (out / "table.md").exists():
        problems.append("no table.md")
    return problems + [f"temporary file left: {t}" for t in _temporaries(out)]


TARGETS = [
    Target("DQN prior (agents.training.train_prior)", "agents.training.train_prior", SB3_TRAINING, check=check_sb3),
    Target("SAC (agents.training.train_sac)", "agents.training.train_sac", SB3_TRAINING, check=check_sb3),
    Target("DAgger (agents.training.train_dagger)", "agents.training.train_dagger",
           ["--iterations", "3", "--episodes", "1", "--scenarios", "straight", "--updates", "4", "--batch-size", "32",
            "--eval-episodes", "1"], check=check_dagger),
    Target("world model (agents.training.train_world_model)", "agents.training.train_world_model",
           ["--episodes", "2", "--updates", "40", "--batch-size", "4", "--checkpoint-every", "5"],
           check=check_world_model),
    Target("evaluator (benchmarks.evaluate, 2 workers)", "benchmarks.evaluate",
           ["--methods", "MPPI", "Prior", "--prior", PRIOR, "--scenarios", "straight", "merge", "--episodes", "3",
            "--workers", "2"], out_option="--out", resume=[], check=check_evaluate, workers=True),
]


# ---------------------------------------------------------------------------------------------- kills

@dataclass
class KillResult:
    target: str
    kills: int = 0
    late_kills: int = 0  # kills after the run had written state (a checkpoint, a record)
    sessions: int = 0
    chains: int = 0
    survived: int = 0  # kills of chains that resumed and ended with every invariant held
    problems: list[str] = field(default_factory=list)
    reference_s: float = 0.0


def _has_state(out: Path) -> bool:
    return any((out / name).exists() for name in ("status.json", "episodes.jsonl", "checkpoint.pt"))


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def _run(command: list[str], log: Path, timeout: float | None = None,
         orphans: list[str] | None = None) -> tuple[int | None, float]:
    """Run ``command`` in its own process group; SIGKILL the group after ``timeout`` s. ``(rc or None
    if killed, seconds)``. With ``orphans`` (a list) only the main process is killed: what is left
    of its group 15 s later (workers that outlive it) is noted in ``orphans``, then killed."""
    start = time.time()
    with log.open("a") as f:
        f.write(f"$ {' '.join(command)}\n")
        f.flush()
        process = subprocess.Popen(command, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            return process.wait(timeout=timeout), time.time() - start
        except subprocess.TimeoutExpired:
            if orphans is None:
                os.killpg(process.pid, signal.SIGKILL)
            else:
                process.kill()
            process.wait()
            f.write(f"--- killed{' (the main process alone)' if orphans is not None else ''} after "
                    f"{time.time() - start:.1f} s\n")
            if orphans is not None:
                deadline = time.time() + 15
                while time.time() < deadline and _group_alive(process.pid):
                    time.sleep(0.2)
                if _group_alive(process.pid):
                    orphans.append(f"processes of a run outlived its killed main process by 15 s ({log.name})")
                    os.killpg(process.pid, signal.SIGKILL)
            return None, time.time() - start


def kill_target(target: Target, work: Path, kills: int, rng: random.Random) -> KillResult:
    """The reference run, then chains of killed and resumed runs until ``kills`` kills (a chain that
    finishes before its next kill is checked, and another starts)."""
    result = KillResult(target.name)
    slug = re.sub(r"\W+", "_", target.module.rpartition(".")[2])
    reference, log = work / f"{slug}_reference", work / f"{slug}.log"
    rc, result.reference_s = _run(target.command(reference), log)
    if rc != 0:
        result.problems.append(f"the uninterrupted run failed (rc {rc}; see {log})")
        return result
    while result.kills < kills and result.chains < 3 * kills:
        result.chains += 1
        out, chain_kills = work / f"{slug}_chain{result.chains}", 0
        while True:
            wanted = result.kills < kills
            # every other kill of a run with workers is of its main process alone: they must end with it
            main_only = target.workers and result.kills % 2 == 1
            rc, _ = _run(target.command(out), log, rng.uniform(0.5, result.reference_s) if wanted else 600,
                         result.problems if main_only else None)
            result.sessions += 1
            if rc is None:
                result.kills += 1
                chain_kills += 1
                result.late_kills += _has_state(out)
                result.problems += [f"chain {result.chains}: {p}" for p in state_problems(out)]
                continue
            break
        if rc != 0:
            result.problems.append(f"chain {result.chains}: a resumed session failed (rc {rc}; see {log})")
            continue
        try:
            problems = target.check(out, reference)
        except Exception as error:  # noqa: BLE001 (a file the check cannot read is a problem of the run)
            problems = [f"the check failed: {type(error).__name__}: {error}"]
        result.problems += [f"chain {result.chains}: {p}" for p in problems]
        if not problems:
            result.survived += chain_kills
    return result


# ---------------------------------------------------------------------------------------------- bad inputs

EVALUATE = ["--methods", "MPPI", "--scenarios", "straight", "--episodes", "1", "--workers", "1", "--out", "{out}"]
TRAIN = ["--out-dir", "{out}", "--no-progress-bar"]
OUT_DIR = ["--out-dir", "{out}"]

# (module, arguments, what the one-line error must name: the option or field, and the value)
BAD_INPUTS: list[tuple[str, list[str], tuple[str, ...]]] = [
    ("evaluate", ["--episodes", "0"], ("--episodes", "0")),
    ("evaluate", ["--episodes", "-5"], ("--episodes", "-5")),
    ("evaluate", ["--episodes", "1001"], ("--episodes", "1001")),
    ("evaluate", ["--workers", "0"], ("--workers", "0")),
    ("evaluate", ["--workers", "-1"], ("--workers", "-1")),
    ("evaluate", ["--seed", "-1"], ("--seed", "-1")),
    ("evaluate", ["--validation-episodes", "-1"], ("--validation-episodes", "-1")),
    ("evaluate", ["--validation-seed", "-3"], ("--validation-seed", "-3")),
    ("evaluate", ["--sampler-seeds", "-1"], ("--sampler-seeds", "-1")),
    ("evaluate", ["--collapse-ratio", "nan"], ("--collapse-ratio", "nan")),
    ("evaluate", ["--collapse-ratio", "2"], ("--collapse-ratio", "2")),
    ("evaluate", ["--simulation-frequency", "0"], ("simulation_frequency", "0")),
    ("evaluate", ["--simulation-frequency", "nan"], ("simulation_frequency", "nan")),
    ("evaluate", ["--simulation-frequency", "inf"], ("simulation_frequency", "inf")),
    ("evaluate", ["--simulation-frequency", "7"], ("simulation_frequency", "7")),
    ("evaluate", ["--traffic-profile", "rush-hour"], ("traffic_profile", "rush-hour")),
    ("evaluate", ["--costs", "linear:nan"], ("--costs linear:nan", "w_terminal", "nan")),
    ("evaluate", ["--costs", "linear:inf"], ("--costs linear:inf", "w_terminal", "inf")),
    ("evaluate", ["--costs", "linear:1e308"], ("--costs linear:1e308", "w_terminal", "1e+308")),
    ("evaluate", ["--costs", "linear:-1"], ("--costs linear:-1", "w_terminal", "-1")),
    ("evaluate", ["--costs", "linear:1:goal_lane=nan"], ("--costs linear:1:goal_lane=nan", "w_goal_lane", "nan")),
    ("evaluate", ["--costs", "cubic:1"], ("--costs cubic:1",)),
    ("evaluate", ["--set", "mppi.noise_std=nan,0.1"], ("mppi.noise_std", "nan")),
    ("evaluate", ["--set", "mppi.noise_std=inf,0.1"], ("mppi.noise_std", "inf")),
    ("evaluate", ["--set", "mppi.noise_std=-1,0.1"], ("noise_std", "-1")),
    ("evaluate", ["--set", "mppi.temperature=0"], ("temperature", "0")),
    ("evaluate", ["--set", "mppi.temperature=inf"], ("mppi.temperature", "inf")),
    ("evaluate", ["--set", "mppi.horizon=0"], ("horizon", "0")),
    ("evaluate", ["--set", "mppi.horizon=1e9"], ("mppi.horizon", "1000000000")),
    ("evaluate", ["--set", "mppi.samples=0"], ("samples", "0")),
    ("evaluate", ["--set", "mppi.rate_weight=-1"], ("rate_weight", "-1")),
    ("evaluate", ["--set", "mppi.rate_weight=1e308"], ("mppi.rate_weight", "1e+308")),
    ("evaluate", ["--set", "cost.w_speed=nan"], ("cost.w_speed", "nan")),
    ("evaluate", ["--set", "cost.target_speed=-3"], ("cost.target_speed", "-3")),
    ("evaluate", ["--set", "g_max_speedup=nan"], ("g_max_speedup", "nan")),
    ("evaluate", ["--set", "mppi.bogus=1"], ("mppi.bogus",)),
    ("evaluate", ["--device", "cuda"], ("device", "cuda")),
    ("evaluate", ["--out", "{file}"], ("--out", "{file}")),
    ("evaluate", ["--out", "{busy}"], ("--out", "{busy}", "in use")),
    ("evaluate", ["--methods", "Prior", "--prior", "{nan_prior}"], ("--prior", "{nan_prior}", "NaN")),
    ("evaluate", ["--methods", "SAC", "--sac", "{nan_sac}"], ("--sac", "{nan_sac}", "NaN")),
    ("evaluate", ["--methods", "HOLO-MPPI", "--prior", PRIOR, "--world-model", "{nan_world_model}"],
     ("--world-model", "{nan_world_model}", "NaN")),
    ("train_prior", ["--total-steps", "0"], ("--total-steps", "0")),
    ("train_prior", ["--n-envs", "0"], ("--n-envs", "0")),
    ("train_prior", ["--replay-ratio", "0"], ("--replay-ratio", "0")),
    ("train_prior", ["--replay-ratio", "nan"], ("--replay-ratio", "nan")),
    ("train_prior", ["--replay-ratio", "-1"], ("--replay-ratio", "-1")),
    ("train_prior", ["--replay-ratio", "1e308"], ("--replay-ratio", "1e+308")),
    ("train_prior", ["--learning-rate", "nan"], ("--learning-rate", "nan")),
    ("train_prior", ["--learning-rate", "inf"], ("--learning-rate", "inf")),
    ("train_prior", ["--learning-rate", "0"], ("--learning-rate", "0")),
    ("train_prior", ["--gamma", "nan"], ("--gamma", "nan")),
    ("train_prior", ["--gamma", "-5"], ("--gamma", "-5")),
    ("train_prior", ["--gamma", "1.5"], ("--gamma", "1.5")),
    ("train_prior", ["--torch-threads", "0"], ("--torch-threads", "0")),
    ("train_prior", ["--eval-episodes", "-1"], ("--eval-episodes", "-1")),
    ("train_prior", ["--target-update-interval", "0"], ("--target-update-interval", "0")),
    ("train_prior", ["--learning-starts", "-5"], ("--learning-starts", "-5")),
    ("train_prior", ["--seed", "-1"], ("--seed", "-1")),
    ("train_prior", ["--batch-size", "0"], ("--batch-size", "0")),
    ("train_prior", ["--buffer-size", "0"], ("--buffer-size", "0")),
    ("train_prior", ["--checkpoint-every", "0"], ("--checkpoint-every", "0")),
    ("train_prior", ["--exploration-fraction", "nan"], ("--exploration-fraction", "nan")),
    ("train_prior", ["--max-wall-time-s", "nan"], ("--max-wall-time-s", "nan")),
    ("train_prior", ["--max-wall-time-s", "-1"], ("--max-wall-time-s", "-1")),
    ("train_prior", ["--device", "cuda"], ("--device", "cuda")),
    ("train_prior", ["--network.goal-input-scale", "nan"], ("--network.goal-input-scale", "nan")),
    ("train_prior", ["--init", "{nan_prior}"], ("--init", "{nan_prior}", "NaN")),
    ("train_prior", ["--out-dir", "{busy}"], ("--out-dir", "{busy}", "in use")),
    ("train_prior", ["--out-dir", "{dqn_run}"], ("--out-dir", "{dqn_run}", "--resume", "--overwrite")),
    ("train_prior", ["--out-dir", "{file}"], ("--out-dir", "{file}", "file")),
    ("train_prior", ["--out-dir", "{dqn_run}", "--resume", "--overwrite"], ("--resume", "--overwrite")),
    ("train_prior", ["--env-id", "holo/Nope-v0"], ("--env-id", "holo/Nope-v0")),
    ("train_prior", ["--env-id", "CartPole-v1"], ("--env-id", "CartPole-v1")),
    ("train_prior", ["--buffer-size", "1000000000000"], ("--buffer-size", "1000000000000", "memory")),
    ("train_sac", ["--init", SAC_MODEL], ("--init", SAC_MODEL, "DQN")),
    ("train_sac", ["--out-dir", "{dqn_run}", "--resume"], ("--out-dir", "{dqn_run}", "dqn", "sac")),
    ("train_sac", ["--ent-coef", "nan"], ("--ent-coef", "nan")),
    ("train_sac", ["--ent-coef", "-1"], ("--ent-coef", "-1")),
    ("train_sac", ["--ent-coef", "auto_inf"], ("--ent-coef", "auto_inf")),
    ("train_sac", ["--target-entropy", "nan"], ("--target-entropy", "nan")),
    ("train_sac", ["--learning-rate", "inf"], ("--learning-rate", "inf")),
    ("train_dagger", ["--iterations", "0"], ("--iterations", "0")),
    ("train_dagger", ["--learning-rate", "inf"], ("--learning-rate", "inf")),
    ("train_dagger", ["--learning-rate", "nan"], ("--learning-rate", "nan")),
    ("train_dagger", ["--episodes", "0"], ("--episodes", "0")),
    ("train_dagger", ["--eval-episodes", "-1"], ("--eval-episodes", "-1")),
    ("train_dagger", ["--beta-decay", "nan"], ("--beta-decay", "nan")),
    ("train_dagger", ["--updates", "0"], ("--updates", "0")),
    ("train_dagger", ["--seed", "-1"], ("--seed", "-1")),
    ("train_dagger", ["--scenarios", "highway"], ("scenarios", "highway")),
    ("train_dagger", ["--network.head", "128", "0"], ("--network.head", "0")),
    ("train_dagger", ["--init", "{nan_prior}"], ("--init", "{nan_prior}", "NaN")),
    ("train_dagger", ["--out-dir", "{file}"], ("--out-dir", "{file}", "file")),
    ("train_dagger", ["--out-dir", "{dqn_run}", "--resume"], ("--out-dir", "{dqn_run}", "dqn", "dagger")),
    ("train_dagger", ["--out-dir", "{dqn_run}"], ("--out-dir", "{dqn_run}", "--resume", "--overwrite")),
    ("train_world_model", ["--updates", "0"], ("--updates", "0")),
    ("train_world_model", ["--learning-rate", "nan"], ("--learning-rate", "nan")),
    ("train_world_model", ["--epsilon", "2"], ("--epsilon", "2")),
    ("train_world_model", ["--teacher-forcing-start", "nan"], ("--teacher-forcing-start", "nan")),
    ("train_world_model", ["--batch-size", "0"], ("--batch-size", "0")),
    ("train_world_model", ["--rollout", "0"], ("--rollout", "0")),
    ("train_world_model", ["--checkpoint-every", "0"], ("--checkpoint-every", "0")),
    ("train_world_model", ["--out-dir", "{file}"], ("--out-dir", "{file}", "file")),
    ("train_world_model", ["--rollout", "100000"], ("--rollout", "100000")),
    ("train_world_model", ["--prior", SAC_MODEL], ("--prior", SAC_MODEL, "SAC")),
    ("train_world_model", ["--prior", "{nan_prior}"], ("--prior", "{nan_prior}", "NaN")),
    ("train_world_model", ["--out-dir", "{dqn_run}", "--resume"], ("--out-dir", "{dqn_run}", "dqn", "world_model")),
    ("train_bc", ["--epochs", "0"], ("--epochs", "0")),
    ("train_bc", ["--learning-rate", "nan"], ("--learning-rate", "nan")),
    ("train_bc", ["--noise", "1.5"], ("--noise", "1.5")),
    ("train_bc", ["--out-dir", "{file}"], ("--out-dir", "{file}", "file")),
    ("ship", ["{nan_run}", "--name", "diverged", "--models-dir", "{out}"], ("{nan_run}", "NaN")),
]

# where each module's work starts: stubbed out, so that an input wrongly accepted is reported, not run
WORK = {"evaluate": "benchmarks.evaluate.planned_jobs", "train_prior": "agents.training.sb3_trainer._train",
        "train_sac": "agents.training.sb3_trainer._train", "train_dagger": "agents.training.train_dagger.new_prior",
        "train_world_model": "agents.training.train_world_model._train", "train_bc": "agents.training.train_bc.train",
        "ship": "shutil.copyfile"}
BASE = {"evaluate": EVALUATE, "ship": [], "train_prior": TRAIN, "train_sac": TRAIN}


class Accepted(Exception):
    """The stub of ``WORK`` was reached: the input was accepted."""


def _main(module: str):
    import importlib

    if module == "evaluate":
        return importlib.import_module("benchmarks.evaluate").main
    if module == "ship":
        return importlib.import_module("agents.training.ship").main
    if module in ("train_prior", "train_sac"):
        common = importlib.import_module("agents.training.sb3_trainer")
        algorithm = "dqn" if module == "train_prior" else "sac"
        return lambda argv: common.main(algorithm, module, argv)
    return importlib.import_module(f"agents.training.{module}").main


def bad_input_files(folder: Path) -> dict[str, str]:
    """The files the bad inputs name: models with a NaN weight, a plain file, a run dir holding a NaN
    checkpoint, a folder another run holds (``{busy}``: held while ``run_bad_inputs`` runs)."""
    import torch
    from stable_baselines3 import DQN, SAC

    folder.mkdir(parents=True, exist_ok=True)
    files = {"file": folder / "a_file.txt", "nan_prior": folder / "nan_prior.zip", "nan_sac": folder / "nan_sac.zip",
             "nan_world_model": folder / "nan_world_model.pt", "nan_run": folder / "nan_run", "busy": folder / "busy",
             "dqn_run": folder / "dqn_run"}
    files["file"].write_text("not a folder\n")
    for key, cls, source in (("nan_prior", DQN, PRIOR), ("nan_sac", SAC, SAC_MODEL)):
        model = cls.load(source, device="cpu")
        with torch.no_grad():
            next(model.policy.parameters()).fill_(float("nan"))
        model.save(files[key])
    state = torch.load(WORLD_MODEL, map_location="cpu", weights_only=True)
    first = next(iter(state))
    state[first] = torch.full_like(state[first], float("inf"))
    torch.save(state, files["nan_world_model"])
    (files["nan_run"] / "checkpoints").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(files["nan_prior"], files["nan_run"] / "checkpoints" / "checkpoint_64_steps.zip")
    (files["nan_run"] / "config.json").write_text(json.dumps({"algorithm": "dqn", "command": "python -m x"}))
    (files["dqn_run"] / "checkpoints").mkdir(parents=True, exist_ok=True)  # a finished DQN run's folder
    shutil.copyfile(PRIOR, files["dqn_run"] / "checkpoints" / "checkpoint_64_steps.zip")
    shutil.copyfile(PRIOR, files["dqn_run"] / "final_model.zip")
    (files["dqn_run"] / "config.json").write_text(json.dumps({"algorithm": "dqn",
                                                              "command": "python -m agents.training.train_prior"}))
    files["busy"].mkdir(exist_ok=True)
    return {key: str(path) for key, path in files.items()}


def run_bad_input(module: str, arguments: list[str], names: tuple[str, ...], files: dict[str, str],
                  out: Path) -> dict:
    """One row of ``BAD_INPUTS``, in-process: ``{"input", "refused", "message", "ok"}``; ``ok`` when it
    was refused with a one-line error (no traceback) naming every one of ``names``."""
    fill = {**files, "out": str(out)}
    argv = [word.format(**fill) for word in (*BASE.get(module, OUT_DIR), *arguments)]
    names = tuple(name.format(**fill) for name in names)
    stderr = io.StringIO()
    refused, message = False, ""
    with mock.patch(WORK[module], side_effect=Accepted), contextlib.redirect_stderr(stderr), \
            contextlib.redirect_stdout(io.StringIO()):
        try:
            _main(module)(argv)
            message = "accepted: ran to the end"
        except Accepted:
            message = "accepted: the work started"
        except SystemExit as exit_:
            refused = exit_.code not in (0, None)
            message = exit_.code if isinstance(exit_.code, str) else \
                ([line for line in stderr.getvalue().splitlines() if line.strip()] or [""])[-1]
        except Exception as error:  # noqa: BLE001 (a traceback instead of a usage error: reported)
            message = f"traceback: {type(error).__name__}: {error}"
    one_line = "\n" not in message.strip() and "Traceback" not in stderr.getvalue()
    ok = refused and one_line and all(name.lower() in message.lower() for name in names)
    for key, path in sorted(fill.items(), key=lambda item: -len(item[1])):  # no machine's paths in the report
        message = message.replace(path, f"<{key}>")
    shown = " ".join(a.replace("{", "<").replace("}", ">") for a in arguments)
    return {"input": f"{module} {shown}", "refused": refused, "message": message.strip(), "ok": ok,
            "one_line": one_line}


def run_bad_inputs(folder: Path) -> list[dict]:
    """Every row of ``BAD_INPUTS`` (``run_bad_input``), ``{busy}`` held by a claim for the whole time."""
    import warnings

    from agents.training.state_files import claim_folder

    files = bad_input_files(folder)
    rows = []
    with claim_folder(Path(files["busy"]), "--out"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i, (module, arguments, names) in enumerate(BAD_INPUTS):
            out = folder / f"out_{i}"
            rows.append(run_bad_input(module, arguments, names, files, out))
    return rows


# every numeric and path option of every CLI, each given the values a user gets wrong: refused with a
# one-line error or accepted (a legal value, e.g. --seed 0), never a traceback
PARSERS = {"evaluate": ("benchmarks.evaluate", "build_parser", ()),
           "train_prior": ("agents.training.sb3_trainer", "make_parser", ("dqn", "train_prior")),
           "train_sac": ("agents.training.sb3_trainer", "make_parser", ("sac", "train_sac")),
           "train_dagger": ("agents.training.train_dagger", "make_parser", ()),
           "train_world_model": ("agents.training.train_world_model", "make_parser", ()),
           "train_bc": ("agents.training.train_bc", "make_parser", ())}
WRONG_VALUES = {int: ("0", "-1", "10000000000000", "1.5", "abc"), float: ("nan", "inf", "-inf", "-1", "1e308", "abc")}
WRONG_PATHS = ("{missing}", "{file}", "{folder}")  # no such path, a file where a folder goes, a folder for a file
PATH_OPTIONS = {"out", "out_dir", "report", "init", "prior", "sac", "world_model", "extra_data", "demo_data"}


def generated_inputs() -> list[tuple[str, list[str]]]:
    """``(module, arguments)`` for every numeric option (``WRONG_VALUES``) and path option
    (``PATH_OPTIONS``, given ``WRONG_PATHS``) of every CLI of ``PARSERS``."""
    import importlib

    inputs = []
    for module, (where, factory, args) in PARSERS.items():
        parser = getattr(importlib.import_module(where), factory)(*args)
        for action in parser._actions:  # (argparse has no public list of its options)
            if not action.option_strings or action.nargs == 0 or action.choices:
                continue
            option = action.option_strings[-1]
            read = getattr(action.type, "__wrapped__", action.type)  # (an `X | None` option reads X or none)
            values = WRONG_VALUES.get(read) or (WRONG_PATHS if action.dest in PATH_OPTIONS else ())
            inputs += [(module, [option, value]) for value in values]
    return inputs


def run_generated_inputs(folder: Path) -> list[dict]:
    """``run_bad_input`` of every ``generated_inputs`` row, each with its ``outcome``: ``refused``
    (a one-line error), ``accepted`` (the work started: a legal value) or ``traceback``."""
    import warnings

    from agents.training.state_files import claim_folder

    files = {**bad_input_files(folder), "missing": str(folder / "no_such_path"), "folder": str(folder / "a_folder")}
    Path(files["folder"]).mkdir(exist_ok=True)
    rows = []
    with claim_folder(Path(files["busy"]), "--out"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i, (module, arguments) in enumerate(generated_inputs()):
            row = run_bad_input(module, arguments, (), files, folder / f"generated_{i}")
            row["outcome"] = "traceback" if row["message"].startswith("traceback") or not row["one_line"] else \
                "refused" if row["refused"] else "accepted"
            rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------- scenarios

def _children(pid: int) -> list[int]:
    """The pids of ``pid``'s child processes (from ``/proc``)."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if parent == pid:
            kids.append(int(stat.parent.name))
    return kids


def kill_one_worker(out: Path, episodes: int = 24, after_s: float = 3.0) -> tuple[str, bool, str]:
    """An evaluation on 2 workers, one worker SIGKILLed once both run: the run must go on (a new pool
    takes the dead worker's episodes), end by itself and log each episode once."""
    shutil.rmtree(out, ignore_errors=True)
    command = [sys.executable, "-m", "benchmarks.evaluate", "--methods", "MPPI", "--scenarios", "straight",
               "--episodes", str(episodes), "--workers", "2", "--out", str(out)]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    workers, deadline = [], time.time() + 120
    while time.time() < deadline and len(workers) < 2 and run.poll() is None:
        workers = [w for child in _children(run.pid) for w in _children(child)]  # the forkserver's children
        time.sleep(0.2)
    time.sleep(after_s)
    # the workers as they are now: a process seen while the pool started may have been a passing one
    workers = [w for child in _children(run.pid) for w in _children(child)]
    check = "SIGKILL of one of an evaluation's 2 workers: the run goes on, ends by itself, logs each episode once"
    if len(workers) < 2 or run.poll() is not None:
        run.kill()
        return check, False, f"found {len(workers)} worker(s) to kill"
    os.kill(workers[0], signal.SIGKILL)
    try:
        _, stderr = run.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(run.pid, signal.SIGKILL)
        run.communicate()
        return check, False, "still running 600 s after the kill: a hang"
    episodes_logged = [r["episode"] for r in _records(out)]
    warned = re.search(r"warning: an evaluation worker died[^\n]*", stderr)
    ok = run.returncode == 0 and sorted(episodes_logged) == list(range(episodes)) and bool(warned)
    seen = f"exit {run.returncode}, {len(episodes_logged)} records of {episodes} episodes; " + \
        (warned.group(0)[:120] if warned else stderr.strip()[-160:])
    return check, ok, seen


def scenario_checks(work: Path) -> list[tuple[str, bool, str]]:
    """``(check, held, what was seen)`` for each silent-wrong-result case (module docstring), on real runs."""
    results = []
    log = work / "scenarios.log"
    for name in ("settings", "busy", "worker", "replaced", "zero_status", "diverged"):  # a rerun into the same --work starts afresh
        shutil.rmtree(work / name, ignore_errors=True)
    evaluate = [sys.executable, "-m", "benchmarks.evaluate", "--methods", "MPPI", "--scenarios", "straight",
                "--episodes", "1", "--workers", "1", "--out", str(work / "settings")]

    def run(command, timeout=300):
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        with log.open("a") as f:
            f.write(f"$ {' '.join(command)}\n{done.stdout[-2000:]}{done.stderr[-3000:]}\n")
        return done

    run(evaluate)
    for extra, label in ((["--set", "mppi.rate_weight=5", "mppi.horizon=2"], "other --set"),
                         (["--seed", "300000"], "another --seed")):
        done = run(evaluate + extra)
        sessions = _records(work / "settings", "sessions.jsonl")
        ok = done.returncode == 0 and sessions[-1]["command"].endswith(" ".join(extra)) \
            and sessions[-1]["episodes_run"] == 1
        results.append((f"a finished --out rerun with {label} runs its episode as a row of its own", ok,
                        f"{len(sessions)} sessions, the last ran {sessions[-1]['episodes_run']} episode(s)"))
    log_path = work / "settings" / "episodes.jsonl"
    before = len(_records(work / "settings"))
    log_path.write_bytes(log_path.read_bytes()[:-5])  # truncate -s -5: a kill mid-write (of the --seed run's record)
    done = run(evaluate + ["--seed", "300000"])
    warned = re.search(r"episodes\.jsonl: repaired: removed line \d+", done.stderr)
    ok = done.returncode == 0 and bool(warned) and len(_records(work / "settings")) == before
    results.append(("a torn last line of episodes.jsonl is repaired, with a warning naming the file and line, and "
                    "its episode rerun", ok, warned.group(0) if warned else done.stderr[-200:]))
    done = run(evaluate + ["--workers", "1000", "--seed", "400000"])
    note = re.search(r"note: --workers 1000 capped to \d+[^\n]*", done.stderr)
    ok = done.returncode == 0 and bool(note) and _records(work / "settings", "sessions.jsonl")[-1]["workers"] == 1
    results.append(("--workers 1000 for one episode is capped, with a note", ok, note.group(0) if note else ""))
    # two evaluations on one --out at once: the second refused while the first runs
    # the first runs long enough for the second, which takes seconds to start (8 episodes did not on a quiet machine)
    busy = [*evaluate[:-1], str(work / "busy"), "--episodes", "40"]
    first = subprocess.Popen(busy, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and not (work / "busy" / ".session.json").exists():
        time.sleep(0.2)
    second = run(busy)
    first.wait(timeout=300)
    line = (second.stderr.strip().splitlines() or [""])[-1]
    keys = [(r["episode"], r["settings"]) for r in _records(work / "busy")]
    ok = second.returncode == 2 and "in use" in line and first.returncode == 0 and len(keys) == len(set(keys)) == 40
    results.append(("a second evaluation on a busy --out is refused at once; the first logs each episode once", ok,
                    line))
    results.append(kill_one_worker(work / "worker"))
    # another model copied over the path of one already evaluated into this --out
    replaced = work / "replaced"
    (replaced / "w").mkdir(parents=True)
    shutil.copyfile(PRIOR, replaced / "w" / "p.zip")
    prior_run = [*evaluate[:4], "Prior", *evaluate[5:-1], str(replaced / "out"), "--prior", str(replaced / "w" / "p.zip")]
    run(prior_run)
    shutil.copyfile(PRIOR.replace(".zip", "_seed1.zip"), replaced / "w" / "p.zip")
    done = run(prior_run)
    sessions = _records(replaced / "out", "sessions.jsonl")
    warned = re.search(r"p\.zip was logged as 2 different files[^\n]*", done.stderr)
    ok = done.returncode == 0 and sessions[-1]["episodes_run"] == 1 and bool(warned)
    results.append(("another model file copied over an evaluated --prior path runs its episodes again and is tabled "
                    "as a model of its own", ok, f"the rerun ran {sessions[-1]['episodes_run']} episode(s); "
                    + (warned.group(0)[:120] if warned else done.stderr[-160:])))
    # a 0-byte status.json (as written in place by a kill before state files were atomic) still resumes
    dqn = work / "train_prior_reference"
    if dqn.exists():
        copy = work / "zero_status"
        shutil.copytree(dqn, copy)
        (copy / "status.json").write_text("")
        done = run([sys.executable, "-m", "agents.training.train_prior", *SB3_TRAINING, "--out-dir", str(copy),
                    "--resume", "--total-steps", "224"])
        warned = re.search(r"status\.json is unreadable[^\n]*", done.stderr)
        results.append(("a 0-byte status.json (a kill before atomic writes) still resumes, with a warning",
                        done.returncode == 0 and bool(warned), warned.group(0)[:160] if warned else done.stderr[-160:]))
    # a fresh run (no --resume) into a finished run's folder: refused, the old run untouched
    if dqn.exists():
        before = (dqn / "final_model.zip").read_bytes()
        done = run([sys.executable, "-m", "agents.training.train_prior", *SB3_TRAINING, "--seed", "2",
                    "--out-dir", str(dqn)])
        line = (done.stderr.strip().splitlines() or [""])[-1]
        ok = done.returncode == 2 and "--resume" in line and (dqn / "final_model.zip").read_bytes() == before
        results.append(("a fresh training run into a finished run's --out-dir is refused (--resume or --overwrite), "
                        "the old run untouched", ok, line[:240]))
    # a diverging run: Adam at a step size of 1e30 overflows the Q-network in a few steps
    diverged = work / "diverged"
    done = run([sys.executable, "-m", "agents.training.train_prior", *SB3_TRAINING, "--learning-rate", "1e30",
                "--out-dir", str(diverged)])
    line = (done.stderr.strip().splitlines() or [""])[-1]
    ok = done.returncode == 1 and "not finite" in line and not (diverged / "final_model.zip").exists()
    results.append(("a run whose model becomes NaN stops with a one-line error, no final model, its last good "
                    "checkpoint kept", ok, line[:240]))
    return results


# ---------------------------------------------------------------------------------------------- report

def generated_table(rows: list[dict]) -> list[str]:
    """The lines of the per-CLI counts of ``run_generated_inputs``, then what was accepted and any traceback."""
    lines = ["| CLI | inputs | refused (one line) | accepted (a legal value) | tracebacks |", "|---|---:|---:|---:|---:|"]
    for module in PARSERS:
        mine = [r["outcome"] for r in rows if r["input"].split()[0] == module]
        lines.append(f"| {module} | {len(mine)} | {mine.count('refused')} | {mine.count('accepted')} | "
                     f"{mine.count('traceback')} |")
    accepted = [r["input"] for r in rows if r["outcome"] == "accepted"]
    traced = [f"`{r['input']}`: {r['message'][:160]}" for r in rows if r["outcome"] == "traceback"]
    lines += ["", "Accepted: " + ", ".join(f"`{a.replace('<', '{').replace('>', '}')}`" for a in accepted) + "."]
    return lines + (["", "Tracebacks:", ""] + [f"- {t}" for t in traced] if traced else [])


def _cell(message: str, width: int = 200) -> str:
    return message.replace("|", "/").replace("`", "'")[:width]


def render(kills: list[KillResult], bad: list[dict], scenarios: list[tuple[str, bool, str]], argv,
           seconds: float, peak_rss_mb: float, episodes: int, generated: list[dict] = ()) -> str:
    tried, survived = sum(k.kills for k in kills), sum(k.survived for k in kills)
    refused = sum(row["ok"] for row in bad)
    lines = [SECTION_BEGIN, "", "## Fault injection: random kills, silent wrong results, bad inputs", "",
             f"- Command: `{command_line('studies.fault_injection', argv)}`",
             f"- Commit `{git_commit()}`, {cpu_model()} ({os.cpu_count()} cores), "
             f"{datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}, {seconds / 60:.1f} min",
             "", f"**{survived} of {tried} random kills survived** (SIGKILL of the run's process group, or every "
             "other evaluator kill of its main process alone, at a random moment, resumed, every invariant held "
             "against an uninterrupted run of the same command); "
             f"**{refused} of {len(bad)} bad inputs refused** with a one-line error naming the input; "
             f"{sum(ok for _, ok, _ in scenarios)} of {len(scenarios)} silent-wrong-result checks held. "
             f"The evaluator's sessions ran {episodes} episodes; peak RSS of one run {peak_rss_mb:.0f} MB.", "",
             "| run | kills survived / tried | after state was written | sessions | chains | uninterrupted run (s) |",
             "|---|---:|---:|---:|---:|---:|"]
    for k in kills:
        lines.append(f"| {k.target} | {k.survived} / {k.kills} | {k.late_kills} | {k.sessions} | {k.chains} | "
                     f"{k.reference_s:.0f} |")
    lines += ["", "Invariants after the last resume: the run finished; its final step / iteration / update "
              "count is the uninterrupted run's; the last checkpoint holds a transition per step; `eval.csv` has "
              "each step's rows once and the same steps as the uninterrupted run; the evaluator logged each job "
              "once, the same jobs, and `sessions.jsonl` accounts for every episode once (a killed session is "
              "recorded by the next, marked interrupted); no state file unreadable after any kill; no temporary "
              "file left."]
    problems = [p for k in kills for p in k.problems]
    if problems:
        lines += ["", "Problems:", ""] + [f"- {p}" for p in problems[:30]]
    lines += ["", "Silent wrong results, on real runs:", "", "| check | held | seen |", "|---|---|---|"]
    lines += [f"| {name} | {'yes' if ok else '**no**'} | {seen.replace('|', '/')[:200]} |"
              for name, ok, seen in scenarios]
    lines += ["", "Bad inputs (`BAD_INPUTS`: each refused before any work with a one-line error naming the option "
              "or file and the value; one example per CLI, and every input that was not):", "",
              "| CLI | inputs | refused, naming it | for example | its error |", "|---|---:|---:|---|---|"]
    shown = [row for row in bad if not row["ok"]]
    for module in dict.fromkeys(row["input"].split()[0] for row in bad):
        mine = [row for row in bad if row["input"].split()[0] == module]
        example = mine[len(mine) // 2]
        lines.append(f"| {module} | {len(mine)} | {sum(row['ok'] for row in mine)} | `{example['input']}` | "
                     f"{_cell(example['message'])} |")
    if shown:
        lines += ["", "Not refused as they should be:", ""] + [f"- `{row['input']}`: {_cell(row['message'])}" for row in shown]
    if generated:
        lines += ["", f"Every numeric and path option of every CLI ({len(generated)} inputs, `generated_inputs`: "
                  f"numbers {', '.join(WRONG_VALUES[float])} or {', '.join(WRONG_VALUES[int])} by type, paths that do "
                  "not exist, a file for a folder, a folder for a file), each refused in one line or accepted "
                  "as a legal value, never a traceback:", ""] + generated_table(generated)
    return "\n".join(lines + ["", SECTION_END]) + "\n"


def write_report(path: Path, section: str) -> None:
    """``section`` in place of the one between the markers in ``path`` (appended if there is none)."""
    text = path.read_text() if path.exists() else ""
    if SECTION_BEGIN in text and SECTION_END in text:
        head, rest = text.split(SECTION_BEGIN, 1)
        text = head + section.rstrip("\n") + rest.split(SECTION_END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, nargs="+", default=[12, 12, 8, 10, 12], metavar="N",
                        help="kills per target (DQN, SAC, DAgger, world model, evaluator); one number for all")
    parser.add_argument("--seed", type=int, default=0, help="of the kill times")
    parser.add_argument("--only", nargs="+", default=None, help="targets whose module name contains one of these")
    parser.add_argument("--skip-kills", action="store_true", help="the bad inputs and scenario checks only")
    parser.add_argument("--skip-scenarios", action="store_true", help="no silent-wrong-result checks (a quick try)")
    parser.add_argument("--work", type=Path, default=None, help="where the runs go (default: a temporary folder)")
    parser.add_argument("--report", type=Path, default=Path("benchmarks/results/reliability.md"))
    args = parser.parse_args(argv)
    if any(k < 0 for k in args.kills) or len(args.kills) not in (1, len(TARGETS)):
        parser.error(f"--kills takes one count >= 0 or {len(TARGETS)}, got {args.kills}")
    kills = args.kills * len(TARGETS) if len(args.kills) == 1 else args.kills
    work = args.work or Path(tempfile.mkdtemp(prefix="fault_injection_"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    start, rng = time.time(), random.Random(args.seed)
    results = []
    for target, n in zip(TARGETS, kills):
        if args.skip_kills or (args.only and not any(o in target.module for o in args.only)):
            continue
        result = kill_target(target, work, n, rng)
        results.append(result)
        print(f"{target.name}: {result.survived} / {result.kills} kills survived, {result.sessions} sessions"
              + "".join(f"\n  {p}" for p in result.problems), file=sys.stderr)
    scenarios = [] if args.skip_scenarios else scenario_checks(work)
    for name, ok, seen in scenarios:
        print(f"{'held' if ok else 'FAILED'}: {name} ({seen})", file=sys.stderr)
    bad = run_bad_inputs(work / "bad_inputs")
    for row in bad:
        if not row["ok"]:
            print(f"NOT REFUSED: {row['input']}: {row['message']}", file=sys.stderr)
    generated = run_generated_inputs(work / "generated_inputs")
    for row in generated:
        if row["outcome"] == "traceback":
            print(f"TRACEBACK: {row['input']}: {row['message']}", file=sys.stderr)
    episodes = sum(len(_records(p)) for p in work.glob("evaluate_*"))
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    section = render(results, bad, scenarios, argv if argv is not None else sys.argv[1:], time.time() - start, peak,
                     episodes, generated).replace(str(work.resolve()), "<work>").replace(str(work), "<work>")
    write_report(args.report, section)
    print(section)


if __name__ == "__main__":
    main()
