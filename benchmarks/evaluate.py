"""The paper's Table I on paired episodes: ``python -m benchmarks.evaluate --help``.

Every method drives the same episodes: episode ``i`` of scenario ``s`` is reset with seed
``--seed + 1000 * s + i`` (``episode_seed``). Per episode: success (goal reached without collision
or leaving the road), control effort (mean of ``a^2 + delta^2`` per step) and comfort (mean squared
first difference of the control). Each finished episode is appended to ``<out>/episodes.jsonl``; a
rerun skips what is there. The MPPI methods plan with a named setup (``--setup``, ``--set
FIELD=VALUE``; ``agents.planning.setup``) whose digest, with the env options', is part of each
record's key, so other settings into one ``--out`` are rows of their own. Episodes run in
``--workers`` processes or as Ray tasks (``benchmarks.ray_backend``); the tables go to
``<out>/table.md``, every episode to ``<out>/episodes.csv``, a bar chart to ``<out>/success.png``.

Several models per method (``--prior a.zip b.zip``): success is the mean ± std over models, as in the
paper (``benchmarks.tables.summarise``); collapsed priors are the paper's FHP rows, decided before
the benchmark on validation episodes of their own seeds (``--validation-episodes``,
``--collapse-ratio``). ``--sampler-seeds`` gives vanilla MPPI a spread of its own (each offset counts
as a model). ``--costs`` / ``--sweep``: the terminal costs of Table II. Each record also keeps the
time of every control step and the ego's path (``benchmarks.figures``).

What a run can trust (``benchmarks/results/reliability.md``): every option checked before any work;
one invocation at a time holds ``--out``; a torn log line is cut off with a warning and its episode
runs again; a killed invocation is recorded in ``sessions.jsonl`` as interrupted; a dead worker's
episodes go to a new pool; a model is keyed by its file's contents; a model with a NaN weight is
refused (``agents.model_files``).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from tqdm import tqdm

import holo_env
from agents.cli import check_ranges, make_parser, option
from agents.model_files import ModelError
from agents.planning.setup import DEFAULT_SETUP, SETUPS, PlannerSetup, resolve_setup
from agents.provenance import command_line, cpu_model, git_commit
from agents.training.state_files import FolderBusy, claim_folder, write_json_atomically
from benchmarks.episodes import (Job, env_differences, episode_seed, load_models, model_paths, model_sha, parse_cost,
                                 relative_path, run_job, settings_digest)
from benchmarks.figures import plot_success
from benchmarks.ray_backend import run_on_ray  # imports Ray only when it runs (an optional extra)
from benchmarks.records import (DEFAULT_COST, METHODS, MODEL_KIND, NO_COST, PAPER_METHODS, PLANNING_METHODS, SWEEP,
                                check_report, distinct_models, done_jobs, read_log, record_session, repair_logs,
                                report_header, write_report)
from benchmarks.tables import (collapsed_priors, labelled, model_table, outcome_table, summarise, sweep_table,
                               timing_table, validation_success)

DEFAULT_SEED, DEFAULT_VALIDATION_SEED = 200_000, 100_000
OPEN_SESSION = ".session.json"  # <out>/: the account of the invocation running now (sessions.jsonl once it ends)
_MODELS: dict = {}
_INIT_ERROR: str = ""  # why this worker could not load the models ("" once it did)


class WorkersDied(RuntimeError):
    """The worker pool broke twice in a row before any episode finished: an episode that kills its
    worker (out of memory, a crash in native code), not a kill from outside."""


def _init_worker(args) -> None:
    # An initializer that raises breaks the pool without a word on why: catch it here and let every
    # job fail with it instead, so that the parent sees the error.
    global _MODELS, _INIT_ERROR
    if (parent := mp.parent_process()) is not None:  # the evaluation itself, not the forkserver
        threading.Thread(target=_exit_with, args=(parent,), daemon=True).start()
    try:
        _MODELS, _INIT_ERROR = load_models(args), ""
    except Exception as error:  # noqa: BLE001
        _MODELS, _INIT_ERROR = {}, f"{type(error).__name__}: {error}"


def _exit_with(parent) -> None:
    """Wait for the evaluation that started this worker to end, then end this worker: a killed
    evaluation must not leave workers behind that hold cores and memory for ever."""
    parent.join()
    os._exit(1)


def _worker_job(job: Job) -> dict:
    if _INIT_ERROR:
        raise RuntimeError(f"the worker could not load the models: {_INIT_ERROR}")
    return run_job(job, _MODELS)


def job_records(jobs: list[Job], args, models: dict | None = None):
    """The record of every job as it finishes: as Ray tasks (``args.backend``), in ``args.workers``
    processes, or here; ``models``: ``load_models(args)`` if the caller has them (one local worker
    uses them, not a reload)."""
    if getattr(args, "backend", "local") == "ray":
        yield from run_on_ray(jobs, args)
    elif args.workers > 1 and len(jobs) > 1:
        yield from pool_records(jobs, args)
    else:
        models = load_models(args) if models is None else models
        for job in jobs:
            yield run_job(job, models)


def pool_records(jobs: list[Job], args):
    """The record of every job as it finishes, from ``args.workers`` processes. A worker that dies
    (killed, out of memory) breaks the pool: the jobs it had not finished go to a new pool, with a
    warning, so a run never waits for a dead worker; ``WorkersDied`` if a new pool breaks before it
    finishes one (the episode itself kills its worker)."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    left, fruitless = list(jobs), 0
    while left:
        pool = ProcessPoolExecutor(min(args.workers, len(left)), mp_context=mp.get_context("forkserver"),
                                   initializer=_init_worker, initargs=(args,))
        finished, broken = set(), None
        try:
            futures = {pool.submit(_worker_job, job): i for i, job in enumerate(left)}
            for future in as_completed(futures):
                try:
                    record = future.result()
                except BrokenProcessPool as error:
                    broken = error
                    continue
                finished.add(futures[future])
                yield record
        finally:  # a caller that stops early does not wait for the running episodes; no queued one starts
            pool.shutdown(wait=broken is not None or len(finished) == len(left), cancel_futures=True)
        left = [job for i, job in enumerate(left) if i not in finished]
        if not left:
            return
        fruitless = 0 if finished else fruitless + 1
        first = left[0]
        if fruitless >= 2:
            raise WorkersDied(f"evaluation workers died twice in a row before finishing an episode ({len(left)} left, "
                              f"first {first.method} {first.scenario} episode {first.episode}): an episode that kills "
                              "its worker (memory?); the episodes logged so far are kept, the same command resumes")
        print(f"warning: an evaluation worker died ({broken}); its {len(left)} unfinished episode(s) go to a new "
              "pool of workers", file=sys.stderr, flush=True)


def run_jobs(jobs: list[Job], log: Path, args, desc: str, models: dict | None = None, done=None) -> None:
    """Run ``jobs`` (``job_records``), appending each record to ``log`` as it finishes (one write
    per record, flushed), then calling ``done()`` if given."""
    if not jobs:
        return
    with log.open("a") as f, tqdm(total=len(jobs), desc=desc, file=sys.stderr) as bar:
        for record in job_records(jobs, args, models):
            f.write(json.dumps(record, allow_nan=False) + "\n")
            f.flush()
            bar.update()
            if done is not None:
                done()


@dataclass(frozen=True)
class EvaluateOptions:
    """The command line of ``benchmarks.evaluate``."""

    methods: tuple[str, ...] = option(PAPER_METHODS, choices=METHODS, nargs="+")
    """the methods to run (the paper's five by default; Expert is the privileged TrafficAwareExpert)"""
    scenarios: tuple[str, ...] = option(tuple(holo_env.SCENARIOS), choices=holo_env.SCENARIOS, nargs="+")
    """the scenarios to drive"""
    episodes: int = option(100, low=1, high=1000)
    """per scenario (at most 1000: the seeds of the next scenario start 1000 further on)"""
    seed: int = option(DEFAULT_SEED, low=0, high=2**31)
    """the episode seeds' base (episode i of scenario s: seed + 1000 s + i)"""
    setup: str = option(DEFAULT_SETUP, choices=tuple(SETUPS))
    """the MPPI methods' planner setup (agents.planning.setup): ours, our measured best, or paper, the
    paper's algorithm and cost"""
    set: tuple[str, ...] = option((), nargs="+", extend=True, metavar="FIELD=VALUE", doc=(
        "override fields of the setup, e.g. mppi.rate_weight=0.3 mppi.horizon=12 g_max_speedup=none; the fields: "
        + ", ".join(PlannerSetup.field_names())))
    name: str | None = None  # the setup's name in records and reports (default: the preset and its overrides)
    sampler_seeds: tuple[int, ...] = option((0,), low=0, high=2**31, metavar="OFFSET", nargs="+")
    """vanilla MPPI drives every episode once per offset, its sampler seeded with the episode's seed plus
    it (runs counted as models in the success ±; the methods with a learned model vary their models)"""
    prior: tuple[str, ...] = option((), nargs="+")  # SB3 DQN model(s) of the high-level prior; several: mean ± std and FHP rows
    sac: tuple[str, ...] = option((), nargs="+")  # SB3 SAC model(s) of the low-level baseline
    world_model: str = ""  # ImageResidualNet state dict
    costs: tuple[str, ...] = option((DEFAULT_COST,), nargs="+")
    """terminal-cost settings form:w_term[:prediction][:goal_lane=W][:distance=road] over the setup's cost,
    for the MPPI methods; Table I uses the first"""
    sweep: bool = option(False, doc=f"all six settings of Table II: {' '.join(SWEEP)}")
    simulation_frequency: float | None = option(None, doc=(
        f"[Hz] the env's simulation rate (default EnvConfig's, {holo_env.EnvConfig.simulation_frequency:g})"))
    traffic_profile: str | None = None  # the env's traffic (EnvConfig.traffic_profile; default: its default)
    validation_episodes: int = option(25, low=1, high=1000)  # per scenario, for the FHP rule (several priors only)
    validation_seed: int = option(DEFAULT_VALIDATION_SEED, low=0, high=2**31)  # the validation episodes' seeds' base
    collapse_ratio: float = option(0.5, low=0.0, high=1.0)
    """FHP rule: collapsed below this share of the best prior's validation success"""
    device: str = "cpu"  # torch device of the MPPI samples and cost (cuda: the torch path)
    workers: int = option(2, low=1, high=4096)
    """local worker processes (with --backend ray and no --address: the CPUs of the Ray instance started here)"""
    backend: str = option("local", choices=("local", "ray"))
    """local: worker processes here; ray: one Ray task per episode (pip install -e ".[ray]")"""
    address: str | None = None  # --backend ray: the cluster to join (auto: the one on this machine)
    out: Path = Path("runs/evaluate")  # the run's folder: its logs, tables and figure
    report: Path | None = None  # also write the tables to this file (e.g. benchmarks/results/table1.md)


def build_parser() -> argparse.ArgumentParser:
    return make_parser(EvaluateOptions, __doc__)


def checked_args(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """The parsed command line, every usage error raised before an episode runs; paths inside the
    working directory made relative (records and reports carry no machine's paths)."""
    args = parser.parse_args(argv)
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            parser.error('--backend ray needs Ray: pip install -e ".[ray]"')
    elif args.address:
        parser.error("--address is for --backend ray")
    args.costs = list(SWEEP) if args.sweep else list(args.costs)
    check_ranges(parser, EvaluateOptions, args)
    try:
        setup = resolve_setup(args.setup, args.set)
        if args.device != "cpu":  # a CUDA device without CUDA fails here, not in a worker
            setup = replace(setup, mppi=replace(setup.mppi, device=args.device))
        for setting in args.costs:  # each setting's numbers checked as a whole setup (finite, in range)
            try:
                replace(setup, cost=parse_cost(setting, setup.cost))
            except ValueError as error:
                raise ValueError(f"--costs {setting}: {error}") from None
        if args.traffic_profile is not None or args.simulation_frequency is not None:
            holo_env.EnvConfig(**{k: v for k, v in (("traffic_profile", args.traffic_profile),
                                                    ("simulation_frequency", args.simulation_frequency))
                                  if v is not None})
    except (TypeError, ValueError) as error:
        parser.error(" ".join(str(error).split()))
    check_out(parser, args.out)
    check_report(parser, args.report)
    try:
        device = torch.device(args.device)
    except (RuntimeError, ValueError) as error:
        parser.error(f"--device {args.device!r} is not a torch device ({error})")
    if device.type not in ("cpu", "cuda") or (device.type == "cuda" and not torch.cuda.is_available()):
        parser.error(f"--device {args.device}: the planners run on cpu or cuda"
                     + (", and this machine has no CUDA device" if device.type == "cuda" else ""))
    args.prior, args.sac = ([relative_path(p) for p in model_paths(getattr(args, k))] for k in ("prior", "sac"))
    args.world_model, args.out = relative_path(args.world_model) if args.world_model else "", Path(relative_path(args.out))
    for kind in ("prior", "sac"):
        if len({str(Path(p).resolve()) for p in getattr(args, kind)}) < len(getattr(args, kind)):
            parser.error(f"--{kind} names a model twice")
    if len(set(args.sampler_seeds)) < len(args.sampler_seeds):
        parser.error(f"--sampler-seeds names an offset twice: {args.sampler_seeds}")
    args.run_methods = [m for m in args.methods if m not in MODEL_KIND or getattr(args, MODEL_KIND[m])]
    if skipped := sorted(set(args.methods) - set(args.run_methods)):
        if not args.run_methods:  # nothing would run: an error, not an empty table
            parser.error(f"{', '.join(skipped)} need{'s' if len(skipped) == 1 else ''} a model: pass "
                         + " and ".join(sorted({f'--{MODEL_KIND[m]}' for m in skipped})))
        for method in skipped:
            print(f"skipping {method}: no --{MODEL_KIND[method]} model given", file=sys.stderr)
    args.validate = len(args.prior) > 1 and bool({"Prior", "HOLO-MPPI"} & set(args.run_methods))
    gap = 1000 * len(holo_env.SCENARIOS)
    if args.validate and abs(args.validation_seed - args.seed) < gap:
        parser.error(f"--validation-seed must be at least {gap} away from --seed: the validation episodes "
                     "have to be others than the benchmark's")
    return args


def check_out(parser: argparse.ArgumentParser, out: Path) -> None:
    """A usage error unless ``out`` is a folder this process can write (made if missing)."""
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=out).close()
    except OSError as error:
        parser.error(f"--out {out} cannot be written ({type(error).__name__}: {error.strerror or error})")


def capped_workers(args, jobs: int) -> int:
    """``--workers`` capped by the jobs to run and this machine's cores (a note when capped): more
    processes than either only wait, and each loads every model."""
    if args.backend != "local":
        return args.workers
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(args.workers, jobs, cores))
    if workers < args.workers:
        print(f"note: --workers {args.workers} capped to {workers} ({jobs} episode(s) to run, {cores} core(s))",
              file=sys.stderr)
    return workers


def planned_jobs(args, models: dict) -> tuple[list[Job], list[Job]]:
    """``(validation jobs, benchmark jobs)`` of this run that its logs do not hold yet."""
    setup, env, world_model = models["setup"], models["env_kwargs"], models.get("world_model_path", "")
    # the seeds' base is part of the settings where it is not the default: another --seed, other episodes
    base = None if args.seed == DEFAULT_SEED else args.seed
    validation_base = None if args.validation_seed == DEFAULT_VALIDATION_SEED else args.validation_seed
    digest = {m: settings_digest(m, setup, env, world_model, base) for m in args.run_methods}
    validation_digest = settings_digest("Prior", setup, env, world_model, validation_base)
    validation = [Job("Prior", s, i, episode_seed(args.validation_seed, s, i), NO_COST, p, 0, validation_digest,
                      validation_base, model_sha("Prior", p, models))
                  for s in args.scenarios for i in range(args.validation_episodes) for p in args.prior] \
        if args.validate else []
    jobs = [Job(m, s, i, episode_seed(args.seed, s, i), c, p, k, digest[m], base, model_sha(m, p, models))
            for s in args.scenarios for i in range(args.episodes) for m in args.run_methods
            for c in (args.costs if m in PLANNING_METHODS else [NO_COST])
            for p in (getattr(args, MODEL_KIND[m]) if m in MODEL_KIND else [""])
            for k in (args.sampler_seeds if m == "MPPI" else [0])]
    return (not_done(validation, args.out / "validation.jsonl"), not_done(jobs, args.out / "episodes.jsonl"))


def not_done(jobs: list[Job], log: Path) -> list[Job]:
    """The jobs ``log`` holds no record of: one of the same key, the same model contents included
    (a model replaced at its path runs again). A record from before contents were logged stands for
    its path's file as it is now, with a warning: nothing can tell what file it ran."""
    done = done_jobs(log)
    todo, assumed = [], 0
    for job in jobs:
        if job.key in done:
            continue
        if job.model_sha and job.key[:-1] + ("",) in done:
            assumed += 1
            continue
        todo.append(job)
    if assumed:
        print(f"warning: {log}: {assumed} episode record(s) name their model by path only (logged before records "
              "kept its contents): taken as the file now at that path; give another --out to be sure",
              file=sys.stderr)
    return todo


def session_record(args, models: dict, jobs: int, validation_jobs: int, wall_time_s: float, argv, commit: str) -> dict:
    """What ``sessions.jsonl`` keeps of this invocation (paths as given, relative inside the working directory)."""
    setup = models["setup"]
    session = {"command": command_line("benchmarks.evaluate", argv), "commit": commit, "cpu": cpu_model(),
               "workers": args.workers, "methods": list(args.run_methods), "episodes_run": jobs,
               "wall_time_s": round(wall_time_s, 1),
               "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "models": {k: getattr(args, k) for k in ("prior", "sac", "world_model") if getattr(args, k)}}
    if any(m in PLANNING_METHODS for m in args.run_methods):
        session.update(setup=setup.name, setup_digest=setup.digest,
                       setup_settings={k: list(v) if isinstance(v, tuple) else v
                                       for k, v in setup.differences().items()})
    if env := env_differences(models["env_kwargs"]):
        session["env"] = env
    if validation_jobs:
        session.update(validation_episodes_run=validation_jobs, collapse_ratio=args.collapse_ratio)
    if list(args.sampler_seeds) != [0]:
        session["sampler_seeds"] = list(args.sampler_seeds)
    if args.seed != DEFAULT_SEED:
        session["seed"] = args.seed
    if args.backend != "local":
        session["backend"] = args.backend + (f" at {args.address}" if args.address else "")
    return session


def render_report(out: Path, costs: list[str], collapse_ratio: float, validation_seed: int) -> str:
    """The tables of the run in ``out`` (Table I, II if swept, outcomes, step times, every model)."""
    records = distinct_models(read_log(out / "episodes.jsonl"), out / "episodes.jsonl")
    validation = distinct_models(read_log(out / "validation.jsonl"), out / "validation.jsonl")
    unnamed = sorted({r["method"] for r in records if r["method"] in MODEL_KIND and not r.get("model")})
    if unnamed:
        print(f"warning: {out / 'episodes.jsonl'} has {', '.join(unnamed)} episodes that name no model "
              "(logged before records named theirs): the tables count them as a model of their own", file=sys.stderr)
    collapsed = collapsed_priors(validation, collapse_ratio)
    rows = labelled(records, collapsed)
    table = report_header(out) + summarise(rows, costs[0])
    if sweep := sweep_table(rows):
        table += f"\nTerminal-cost sweep (Table II), overall success (%):\n\n{sweep}"
    table += f"\nHow the episodes ended (MPPI methods at {costs[0]}):\n\n" + outcome_table(rows, costs[0])
    table += f"\nTime of one control step in these episodes (Table III; MPPI methods at {costs[0]}):\n\n" \
        + timing_table(rows, costs[0])
    if len({r.get("model", "") for r in records} - {""}) > 1:
        per_prior = len(validation) // max(1, len(validation_success(validation)))
        rule = (f"FHP rule: a prior is collapsed when its success on its {per_prior} validation episodes "
                f"(seeds from {validation_seed}) is below {collapse_ratio:g} x the best prior's"
                if validation else "no validation episodes: no FHP rule applied")
        table += f"\nEvery model ({rule}; MPPI methods at {costs[0]}):\n\n" \
            + model_table(records, validation, collapsed, costs[0])
    plot_success(rows, out / "success.png", costs[0])
    with (out / "episodes.csv").open("w", newline="") as f:
        fields = [k for k in dict.fromkeys(k for r in records for k in r) if k not in ("initial_ego_state", "path",
                                                                                         "step_ms")]
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(records)
    return table


def main(argv=None) -> None:
    parser = build_parser()
    args = checked_args(parser, argv)
    try:  # one invocation at a time per --out: a second would run every job again into the same logs
        with claim_folder(args.out, "--out"):
            run(parser, args, argv)
    except FolderBusy as error:
        parser.error(str(error))
    except WorkersDied as error:
        raise SystemExit(f"error: {error}") from None


def close_open_session(out: Path) -> None:
    """The account of an invocation that was killed (``OPEN_SESSION`` left behind) appended to
    ``sessions.jsonl``, marked interrupted, its episodes counted from the logs (what it added)."""
    path = out / OPEN_SESSION
    if not path.exists():
        return
    try:
        session = json.loads(path.read_text())
        logged = {name: len(read_log(out / name)) for name in ("episodes.jsonl", "validation.jsonl")}
        session.update(interrupted=True, episodes_run=logged["episodes.jsonl"] - session.pop("episodes_before"),
                       validation_episodes_run=logged["validation.jsonl"] - session.pop("validation_before"))
        if session["episodes_run"] or session["validation_episodes_run"]:
            record_session(out, session)
    except (OSError, ValueError, KeyError) as error:
        print(f"warning: {path} is unreadable ({error}): the killed run it describes is not in sessions.jsonl",
              file=sys.stderr)
    path.unlink(missing_ok=True)


def run(parser: argparse.ArgumentParser, args, argv) -> None:
    """The body of ``main`` while it holds ``--out``: models, jobs, episodes, the session, the tables."""
    try:  # every model once, here, before a worker starts: a bad path fails now, with the path as given
        models = load_models(args)
    except ModelError as error:
        parser.error(str(error))
    models.setdefault("setup", resolve_setup(args.setup, args.set))  # (a test's stand-in load_models has none)
    models.setdefault("env_kwargs", {})
    repair_logs(args.out)  # a line a killed run tore, cut off (with a warning naming it) before appending
    close_open_session(args.out)
    validation, jobs = planned_jobs(args, models)
    args.workers = capped_workers(args, max(len(jobs), len(validation), 1))
    started, commit = time.time(), git_commit()
    before = {"episodes_before": len(read_log(args.out / "episodes.jsonl")),
              "validation_before": len(read_log(args.out / "validation.jsonl"))}

    def account(ran: int = 0, validated: int = 0) -> dict:
        return session_record(args, models, ran, validated, time.time() - started, argv, commit)

    if jobs or validation:  # kept up to date, so that a kill still leaves an account (close_open_session)
        progress = lambda: write_json_atomically(args.out / OPEN_SESSION, {**account(), **before})  # noqa: E731
        progress()
    else:
        progress = None
    run_jobs(validation, args.out / "validation.jsonl", args, "validation episodes (the FHP rule)", models, progress)
    run_jobs(jobs, args.out / "episodes.jsonl", args, "episodes", models, progress)
    if jobs or validation:
        record_session(args.out, account(len(jobs), len(validation)))
        (args.out / OPEN_SESSION).unlink(missing_ok=True)
    table = render_report(args.out, args.costs, args.collapse_ratio, args.validation_seed)
    (args.out / "table.md").write_text(table)
    write_report(table, args.report)


if __name__ == "__main__":
    main()
