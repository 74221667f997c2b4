"""The paper's Table I on paired episodes: ``python -m benchmarks.evaluate --help``.

Every method drives the same episodes: episode ``i`` of scenario ``s`` is reset with seed
``--seed + 1000 * s + i`` (``episode_seed``), so the initial scene is identical across methods.
Per episode: success (goal reached without collision or leaving the road), control effort (mean
per step of ``a^2 + delta^2``, physical units) and control comfort (mean per step of the squared
first difference of the control, the first step against zero). Each finished episode is appended
to ``<out>/episodes.jsonl``; a rerun skips what is there (resume after an interruption), and one
whose settings outside that key (simulation rate, the speed gain and acceleration bound of ``g``,
MPPI noise, previous-plan share, brake and meta-action samples, control rate and effort weights)
differ from an earlier invocation's there is refused (``settings_conflict``). Episodes run in
``--workers`` processes (or as Ray tasks on a cluster: ``--backend ray``,
``benchmarks.ray_backend``) with a progress bar; the table is written to ``<out>/table.md``,
every episode to ``<out>/episodes.csv`` and a bar chart of success to ``<out>/success.png``.

Methods (``--methods``): ``MPPI`` (vanilla), ``Prior`` (the meta-action prior through ``g``), ``SAC``,
``SAC+MPPI`` and ``HOLO-MPPI`` (``agents.holo_mppi.HoloMPPI``; with ``--world-model`` the learned
residual, else the shift map alone), and on request ``Expert`` (the privileged
``agents.training.expert.TrafficAwareExpert`` through ``g``: the teacher of the DAgger prior). A
method whose model is not given is skipped; every model given is loaded and checked (kind, action
space) once before an episode runs, a bad one is a usage error. Rows name how their prior was
trained (``agents.model_files.model_family``, logged as each record's ``family``): ``Prior (BC)``,
``HOLO-MPPI (DAgger prior)``...

Several trained models (``--prior a.zip b.zip ...``, ``--sac ...``): every method runs every
episode with each of its models; as the paper does, Table I gives success as the mean +- std over
models and effort and comfort as the mean +- std over episodes (``benchmarks.tables.summarise``),
Table II the mean +- std over models. With several priors, the collapsed ones are reported apart
as the paper's **FHP** rows (``Prior`` driven by them) and **FHP+MPPI** (``HOLO-MPPI`` with
them). The rule is decided before the benchmark, as the paper's "identified and excluded before
deployment" asks: each prior first drives ``--validation-episodes`` episodes per scenario on seeds
of their own (``--validation-seed``, disjoint from the benchmark's), logged to
``<out>/validation.jsonl``; a prior whose validation success is below ``--collapse-ratio`` (0.5)
times the best prior's is collapsed.

Several sampler seeds (``--sampler-seeds 0 1 2 3``; extension): vanilla MPPI drives every
episode once per offset, the sampler of an episode of seed ``s`` seeded with ``s + offset``, and
each offset counts as a model in the success ± (``benchmarks.records.run_id``). It has no learned
model, so its row is otherwise one draw of the sampling noise beside rows averaged over four
priors; this gives it a spread of its own (``0`` alone is the paper's single run). The methods
with a learned model keep one run per model.

Terminal costs (the paper's Table II): ``--costs linear:1 saturated:5 ...`` (form ``:`` w_term),
or ``--sweep`` for all six; the methods with MPPI run every setting, the others once. Table I
uses the first setting; Table II gives, per method, the overall success of every setting, their
mean, the best and the best's expected upward bias (``benchmarks.tables.best_bias``). Each record
also keeps the time of every control step (Table III as measured in the episodes, with both
workers busy: ``benchmarks.plan_time`` is the controlled measurement) and the ego's path
(``benchmarks.figures`` draws it). ``benchmarks.tables`` renders the tables and
``benchmarks.records`` holds the record keys and reads a log; neither imports this module.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

import holo_env
from agents.planning.driving_cost import (GOAL_DISTANCES, LANE_REFERENCES, NEIGHBOUR_PREDICTIONS, TERMINAL_COSTS,
                                          DrivingCostConfig)
from agents.model_files import ModelError, load_sb3_model, load_world_model, model_family  # noqa: F401 (former home)
from agents.planning.mppi import META_ACTION_SITES, MPPIConfig
from holo_env.meta_actions import MetaAction, MetaActionConfig
# the record schema lives in benchmarks.records (so that benchmarks.tables need not import this
# module); its names stay importable from here, as tests and older scripts import them
from benchmarks.records import (DEFAULT_COST, METHODS, MODEL_KIND, NO_COST, PAPER_METHODS, PLANNING_METHODS,  # noqa: F401
                                SWEEP, at_cost, cost_setting, job_key, read_log)
from benchmarks.tables import (collapsed_priors, labelled, model_table, outcome_table, summarise, sweep_table,
                               timing_table, validation_success)


# a cost setting's name=value fields
COST_FIELDS = {"goal_lane": "w_goal_lane", "lanes": "lane_reference", "distance": "goal_distance"}


def parse_cost(setting: str) -> DrivingCostConfig:
    """``"saturated:5"`` -> the driving cost with that terminal form and weight. More fields, in any
    order: the neighbours' prediction by name (``"linear:1:route"``; default the paper's constant
    velocity), ``goal_lane=W``, the weight of the lateral way left to the goal's lane
    (``"linear:1:route:goal_lane=2"``; default 0, the paper), ``lanes=forward``, the lateral
    offset never to an oncoming lane (default ``closest``, the paper) and ``distance=road``, the
    terminal distance along the road (default ``euclidean``, the paper)."""
    try:
        form, weight, *extras = setting.split(":")  # a ValueError on fewer than two fields
        options = {"terminal": form, "w_terminal": float(weight)}
        for extra in extras:  # "name=value", or a bare name: the neighbours' prediction
            name, _, value = extra.partition("=")
            key = COST_FIELDS.get(name) if value else "neighbour_prediction"
            if key is None or key in options:
                raise ValueError(f"unknown or repeated field {extra!r}")
            options[key] = (float(value) if key == "w_goal_lane" else value) if value else name
        return DrivingCostConfig(**options)
    except ValueError as error:
        raise ValueError(f"a cost setting is 'form:w_term[:prediction][:goal_lane=W][:lanes=L][:distance=D]' with "
                         f"form in {TERMINAL_COSTS}, prediction in {NEIGHBOUR_PREDICTIONS}, L in {LANE_REFERENCES} "
                         f"and D in {GOAL_DISTANCES}, got {setting!r}") from error


def episode_seed(base: int, scenario: str, episode: int) -> int:
    return base + 1000 * holo_env.SCENARIOS.index(scenario) + episode


def control_metrics(controls: np.ndarray) -> tuple[float, float]:
    """``(effort, comfort)`` of a ``(T, 2)`` sequence of executed ``[a, delta]``.

    effort = mean_t ||u_t||^2, comfort = mean_t ||u_t - u_{t-1}||^2 with ``u_{-1} = 0``.
    """
    controls = np.asarray(controls, dtype=float).reshape(-1, 2)
    if len(controls) == 0:
        return 0.0, 0.0
    differences = np.diff(np.vstack([np.zeros((1, 2)), controls]), axis=0)
    return float((controls**2).sum(1).mean()), float((differences**2).sum(1).mean())


@dataclass(frozen=True)
class Job:
    method: str
    scenario: str
    episode: int
    seed: int
    cost: str = NO_COST  # the terminal-cost setting of a method with MPPI
    model: str = ""  # the path of the learned model that drives it ("" for MPPI)
    sampler_seed: int = 0  # added to the episode's seed to seed the MPPI sampler (--sampler-seeds)


def make_policy(method: str, env, models: dict, cost: DrivingCostConfig = DrivingCostConfig(), sampler_seed: int = 0):
    """``policy(obs) -> physical [a, delta]`` for one method on one env (``cost`` for the MPPI ones,
    whose sampler an episode of seed ``s`` seeds with ``s + sampler_seed``)."""
    import torch

    torch.set_num_threads(1)
    u = env.unwrapped
    if method == "MPPI":
        from agents.planning.mppi_policy import MPPIPolicy

        planner = MPPIPolicy(None, env, cost_config=cost, seed=sampler_seed,
                             mppi_config=replace(models.get("mppi_config", MPPIConfig()), previous_plan_share=0.0))
        return lambda obs: planner.predict(obs)[0]
    if method == "Prior":
        model = models["prior"]
        return lambda obs: u.meta_action_control(int(model.predict(obs, deterministic=True)[0]))
    if method == "Expert":
        from agents.training.expert import TrafficAwareExpert

        expert = TrafficAwareExpert(env)
        return lambda obs: u.meta_action_control(expert())
    if method == "SAC":
        model = models["sac"]
        scale = u.action_space.high
        return lambda obs: np.asarray(model.predict(obs, deterministic=True)[0]) * scale
    from agents.holo_mppi import HoloMPPI

    policy = models["prior"] if method == "HOLO-MPPI" else models["sac"]
    planner = HoloMPPI(policy, env, world_model=models.get("world_model"), cost_config=cost, seed=sampler_seed,
                       mppi_config=models.get("mppi_config", MPPIConfig()))
    return lambda obs: planner.predict(obs)[0]


def model_paths(value) -> list[str]:
    """The model paths of an option that takes one path or several (``""``: none)."""
    return [value] if isinstance(value, str) and value else [str(v) for v in value or []]


# the MPPIConfig fields the command line sets for the MPPI methods; none of them is in the resume key
PLANNER_FIELDS = ("horizon", "previous_plan_share", "noise_std", "brake_levels", "brake_share", "brake_share_level",
                  "meta_action_samples", "meta_action_sites", "goal_branch_at_forks", "rate_weight", "effort_weight")


def planner_overrides(source) -> dict:
    """The ``PLANNER_FIELDS`` that ``source`` sets (the parsed args, or a session of ``sessions.jsonl``),
    as ``MPPIConfig`` keyword arguments; a field unset or empty keeps ``MPPIConfig``'s, the paper's."""
    values = dict(source if isinstance(source, dict) else vars(source))
    if values.get("meta_action_branches_only"):  # sessions of 2026-12-18 logged the first form of the sites
        values["meta_action_sites"] = "branches"
    def typed(field, value):
        if field == "horizon":
            return int(value)
        if field == "goal_branch_at_forks":
            return bool(value)
        return tuple(value) if isinstance(value, (list, tuple)) else value if isinstance(value, str) else float(value)
    return {field: typed(field, value) for field in PLANNER_FIELDS if (value := values.get(field))}


# the MetaActionConfig fields (g's, in the env) the command line sets; none of them is in the resume key
META_ACTION_FIELDS = ("speed_gain", "max_speedup")


def meta_action_overrides(source) -> dict:
    """The ``META_ACTION_FIELDS`` that ``source`` (the parsed args, or a session) sets, as
    ``MetaActionConfig`` keyword arguments (unset: the paper's)."""
    values = dict(source if isinstance(source, dict) else vars(source))
    return {field: float(value) for field in META_ACTION_FIELDS if (value := values.get(field)) is not None}


def meta_action_index(text: str) -> int:
    """A meta-action named on the command line (``LANE_LEFT`` or ``0``) as its index."""
    try:
        return int(MetaAction[text.upper()]) if not text.isdigit() else int(MetaAction(int(text)))
    except (KeyError, ValueError):
        raise argparse.ArgumentTypeError(f"not a meta-action: {text!r} (one of "
                                         f"{', '.join(f'{a.value} {a.name}' for a in MetaAction)})") from None


def load_models(args) -> dict:
    """The models named in ``args``, and the MPPI config of the prior-driven planners.

    ``"prior"`` / ``"sac"``: the first model of each kind (what ``make_policy`` uses);
    ``"by_path"``: every learned model by its path (``run_job`` puts the job's one in its kind's place).
    Every model is checked as it loads: ``ModelError`` names the path and the problem.
    """
    models = {"env_kwargs": {"simulation_frequency": getattr(args, "simulation_frequency",
                                                             holo_env.EnvConfig.simulation_frequency)}}
    if meta_action := meta_action_overrides(args):
        models["env_kwargs"]["meta_action"] = meta_action
    device = getattr(args, "device", "cpu")
    overrides = planner_overrides(args)
    if overrides or device != "cpu":
        models["mppi_config"] = MPPIConfig(device=device, **overrides)
    for kind in ("prior", "sac"):
        paths = model_paths(getattr(args, kind))
        if paths:
            models.setdefault("by_path", {}).update({path: load_sb3_model(kind, path) for path in paths})
            models.setdefault("family", {}).update({path: model_family(path) for path in paths})
            models[kind] = models["by_path"][paths[0]]
    if args.world_model:
        models["world_model"] = load_world_model(args.world_model)
    return models


_MODELS: dict = {}
_INIT_ERROR: str = ""  # why this worker could not load the models ("" once it did)


def _init_worker(args) -> None:
    # An initializer that raises kills its worker, and the pool starts another in its place, for
    # ever: catch it here and let every job fail instead, so that the parent sees the error.
    global _MODELS, _INIT_ERROR
    try:
        _MODELS, _INIT_ERROR = load_models(args), ""
    except Exception as error:  # noqa: BLE001
        _MODELS, _INIT_ERROR = {}, f"{type(error).__name__}: {error}"


def run_job(job: Job, models: dict | None = None) -> dict:
    """One episode of one method; the record appended to ``episodes.jsonl``."""
    import gymnasium as gym

    if models is None:
        if _INIT_ERROR:
            raise RuntimeError(f"the worker could not load the models: {_INIT_ERROR}")
        models = _MODELS
    kind = MODEL_KIND.get(job.method)
    if kind and job.model:
        models = {**models, kind: models["by_path"][job.model]}
    env = gym.make(f"holo/{job.scenario.capitalize()}-v0", **models.get("env_kwargs", {}))
    obs, info = env.reset(seed=job.seed)
    cost = parse_cost(job.cost) if job.cost != NO_COST else DrivingCostConfig()
    policy = make_policy(job.method, env, models, cost, job.sampler_seed)
    controls, path, step_ms, total, done = [], [], [], 0.0, False
    initial = env.unwrapped.ego_state().tolist()
    while not done:
        path.append(env.unwrapped.ego.position.round(2).tolist())
        start = time.perf_counter()
        action = np.asarray(policy(obs), dtype=np.float32)
        step_ms.append(round(1e3 * (time.perf_counter() - start), 3))
        obs, reward, terminated, truncated, info = env.step(action)
        controls.append(info["action"])
        total += reward
        done = terminated or truncated
    path.append(env.unwrapped.ego.position.round(2).tolist())
    env.close()
    effort, comfort = control_metrics(np.asarray(controls))
    return {"method": job.method, "scenario": job.scenario, "episode": job.episode, "seed": job.seed,
            "cost": job.cost, "model": job.model, "sampler_seed": job.sampler_seed,
            "family": models.get("family", {}).get(job.model, ""),
            "success": bool(info["is_success"]), "crashed": bool(info["crashed"]),
            "offroad": bool(info["offroad"]), "steps": len(controls), "return": total, "effort": effort,
            "comfort": comfort, "manoeuvre": info["manoeuvre"], "initial_ego_state": initial, "path": path,
            "step_ms": step_ms}


def done_jobs(path: Path) -> set[tuple[str, str, int, str, str, int]]:
    return {job_key(r) for r in read_log(path)}


def run_settings(record: dict, planning: bool = True) -> dict:
    """The settings that change how episodes end, none of them in the resume key: the simulation rate,
    ``g``'s (``META_ACTION_FIELDS``) and, with ``planning``, the MPPI methods' (``record``: a session of
    ``sessions.jsonl`` or ``vars(args)``; a field it lacks was the default then: 5 Hz before #12, the
    paper's ``g`` and MPPI)."""
    settings = {"simulation frequency": float(record.get("simulation_frequency") or 5.0)}
    meta_action = MetaActionConfig(**meta_action_overrides(record))
    settings.update({field.replace("_", " "): getattr(meta_action, field) for field in META_ACTION_FIELDS})
    if planning:
        config = MPPIConfig(**planner_overrides(record))
        settings.update({field.replace("_", " "): getattr(config, field) for field in PLANNER_FIELDS})
    return settings


def settings_conflict(out: Path, args, planning: bool) -> str | None:
    """Why this run must not add episodes to ``out`` (``None``: it may): an earlier invocation there
    ran with other settings, and the resume key (method, scenario, episode, cost, model) would mix
    its episodes with these, or skip these as done. ``planning``: this run has MPPI-method jobs."""
    path = out / "sessions.jsonl"
    for line in path.read_text().splitlines() if path.exists() else []:
        session = json.loads(line)
        tokens = session["command"].split()
        # sessions before "methods" was recorded: the paper's five unless the command named others
        ran = session.get("methods") or ([m for m in PLANNING_METHODS if m in tokens] if "--methods" in tokens
                                         else PLANNING_METHODS)
        both = planning and any(m in PLANNING_METHODS for m in ran)
        before, now = run_settings(session, both), run_settings(vars(args), both)
        if before != now:
            changed = ", ".join(f"{k} {before[k]} there, {now[k]} now" for k in before if before[k] != now[k])
            return (f"--out {out} holds episodes of `{session['command']}` with other settings ({changed}); "
                    "give this run an --out of its own")
    return None


def record_session(args, jobs: int, wall_time_s: float, argv=None, validation_jobs: int = 0,
                   commit: str | None = None) -> None:
    """Append this invocation (command, commit, machine, models, wall time) to ``<out>/sessions.jsonl``;
    ``commit``: the one checked out when it started (default: now)."""
    import datetime
    import shlex

    from agents.provenance import cpu_model, git_commit

    command = "python -m benchmarks.evaluate " + shlex.join(sys.argv[1:] if argv is None else argv)
    session = {"command": command, "commit": commit or git_commit(), "cpu": cpu_model(), "workers": args.workers,
               "methods": list(args.methods), "episodes_run": jobs, "wall_time_s": round(wall_time_s, 1),
               "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "models": {k: getattr(args, k) for k in ("prior", "sac", "world_model") if getattr(args, k)}}
    if validation_jobs:
        session["validation_episodes_run"] = validation_jobs
        session["collapse_ratio"] = args.collapse_ratio
    session.update({field: list(value) if isinstance(value, tuple) else value
                    for field, value in planner_overrides(args).items()})
    if list(getattr(args, "sampler_seeds", [0])) != [0]:
        session["sampler_seeds"] = list(args.sampler_seeds)
    if getattr(args, "backend", "local") != "local":
        session["backend"] = args.backend + (f" at {args.address}" if args.address else "")
    session["simulation_frequency"] = args.simulation_frequency
    session.update(meta_action_overrides(args))
    if getattr(args, "device", "cpu") != "cpu":
        session["device"] = args.device
    with (args.out / "sessions.jsonl").open("a") as f:
        f.write(json.dumps(session) + "\n")


def _numbers(values) -> str:
    return ", ".join(f"{v:g}" for v in values)


def _meta_action_samples_label(held, session: dict) -> str:
    sites = planner_overrides(session).get("meta_action_sites", "anywhere")
    return (f"MPPI samples of the held {', '.join(MetaAction(h).name for h in held)}" +
            {"anywhere": "", "junctions": " (only near a fork)",
             "branches": " (LANE_LEFT / LANE_RIGHT only where they choose a branch at a fork)"}[sites])


# how a session's planner and g settings read in a report's header, in this order: (field, label of
# its value and the session), for the fields a session sets
SETTING_LABELS = (
    ("horizon", lambda v, s: f"MPPI horizon {v} steps"),
    ("previous_plan_share", lambda v, s: f"previous_plan_share {v}"),
    ("noise_std", lambda v, s: f"MPPI noise std {_numbers(v)}"),
    ("brake_levels", lambda v, s: f"MPPI brake samples at {_numbers(v)} of a_max"),
    ("brake_share", lambda v, s: f"MPPI samples around braking at {s.get('brake_share_level') or 0.5:g} of a_max: {v:g}"),
    ("meta_action_samples", _meta_action_samples_label),
    ("goal_branch_at_forks", lambda v, s: "the planner's g on a fork's branch to the goal follows it"),
    ("rate_weight", lambda v, s: f"MPPI control rate weight {v:g}"),
    ("effort_weight", lambda v, s: f"MPPI control effort weight {v:g}"),
    ("speed_gain", lambda v, s: f"the speed gain of g K_a {v:g} 1/s"),
    ("max_speedup", lambda v, s: f"g's acceleration at most {v:g} m/s^2"),
    ("sampler_seeds", lambda v, s: f"MPPI sampler seeds the episode's + {_numbers(v)}"),
)


def report_header(out: Path) -> str:
    """Where the episodes of ``out`` came from: every invocation that added some, then the text of
    ``<out>/NOTES.md`` if there is one (what was done by hand, e.g. logs of other runs merged in)."""
    path = out / "sessions.jsonl"
    sessions = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    if not sessions:
        return ""
    lines = ["# Paired evaluation (the paper's Table I layout)", "",
             f"Episodes from {len(sessions)} invocation(s), {sum(s['wall_time_s'] for s in sessions) / 60:.1f} min "
             "of wall time in all:", ""]
    for s in sessions:
        models = ", ".join(f"{k} " + ", ".join(f"`{path}`" for path in model_paths(v))
                           for k, v in s["models"].items()) or "none"
        models += "".join(f"; {label(s[field], s)}" for field, label in SETTING_LABELS if s.get(field))
        # sessions logged before the 15 Hz simulation (#12) ran at 5 Hz
        models += f"; simulation at {s.get('simulation_frequency', 5.0):g} Hz"
        lines.append(f"- `{s['command']}`: {s['episodes_run']} episodes, {s['wall_time_s'] / 60:.1f} min, "
                     f"{s['workers']} worker(s), commit `{s['commit']}`, {s['finished']}, {s['cpu']}; models: {models}")
    if (out / "NOTES.md").exists():
        lines += ["", (out / "NOTES.md").read_text().strip()]
    return "\n".join(lines) + "\n\n"


def job_records(jobs: list[Job], args, models: dict | None = None):
    """The record of every job as it finishes: as Ray tasks (``args.backend``), in ``args.workers``
    processes, or here; ``models``: ``load_models(args)`` if the caller has them (one local worker
    uses them, not a reload)."""
    if getattr(args, "backend", "local") == "ray":
        from benchmarks.ray_backend import run_on_ray

        yield from run_on_ray(jobs, args)
    elif args.workers > 1 and len(jobs) > 1:
        with mp.get_context("forkserver").Pool(args.workers, initializer=_init_worker, initargs=(args,)) as pool:
            yield from pool.imap_unordered(run_job, jobs)
    else:
        models = load_models(args) if models is None else models
        for job in jobs:
            yield run_job(job, models)


def run_jobs(jobs: list[Job], log: Path, args, desc: str, models: dict | None = None) -> None:
    """Run ``jobs`` (``job_records``), appending each record to ``log`` as it finishes."""
    if not jobs:
        return
    with log.open("a") as f, tqdm(total=len(jobs), desc=desc, file=sys.stderr) as bar:
        for record in job_records(jobs, args, models):
            f.write(json.dumps(record) + "\n")
            f.flush()
            bar.update()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(PAPER_METHODS), choices=METHODS,
                        help="default: the paper's five; Expert is the privileged TrafficAwareExpert")
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=100, help="per scenario")
    parser.add_argument("--seed", type=int, default=200_000)
    parser.add_argument("--sampler-seeds", type=int, nargs="+", default=[0], metavar="OFFSET",
                        help="vanilla MPPI drives every episode once per offset, its sampler seeded with the "
                             "episode's seed plus it: repeated runs of the same episodes with other sampling noise, "
                             "counted as models in the success ± (it has no learned model to vary; the methods with "
                             "one vary their models)")
    parser.add_argument("--prior", nargs="+", default=[],
                        help="SB3 DQN model(s) of the high-level prior; several: mean ± std and the FHP rows")
    parser.add_argument("--sac", nargs="+", default=[], help="SB3 SAC model(s) of the low-level baseline")
    parser.add_argument("--world-model", default="", help="ImageResidualNet state dict")
    parser.add_argument("--costs", nargs="+", default=[DEFAULT_COST],
                        help="cost settings form:w_term[:prediction][:goal_lane=W][:lanes=forward][:distance=road] "
                             "for the MPPI methods; Table I uses the first")
    parser.add_argument("--sweep", action="store_true", help=f"all six settings of Table II: {' '.join(SWEEP)}")
    parser.add_argument("--horizon", type=int, default=None, metavar="H",
                        help="the MPPI methods' horizon in control steps (the paper's H = 8, 1.6 s), also the prior's "
                             "roll-out through the world model. Use its own --out")
    parser.add_argument("--previous-plan-share", type=float, default=0.0,
                        help="SAC+MPPI and HOLO-MPPI: share of samples around the shifted previous plan "
                             "(an extension, agents.planning.mppi; the paper: 0). Use its own --out")
    parser.add_argument("--noise-std", type=float, nargs=2, metavar=("ACCEL", "STEER"), default=None,
                        help="the MPPI methods' sampling std sqrt(diag(Sigma)) [m/s^2] [rad] (default the paper's "
                             "0.8 0.157). Use its own --out")
    parser.add_argument("--brake-levels", type=float, nargs="+", metavar="SHARE", default=None,
                        help="the MPPI methods: noise-free samples braking at these shares of a_max over the horizon, "
                             "steering as the prior (an extension, agents.planning.mppi; the paper: none). "
                             "Use its own --out")
    parser.add_argument("--brake-share", type=float, default=0.0,
                        help="the MPPI methods: share of the samples drawn around a braking nominal, "
                             "--brake-share-level of a_max with the prior's steering (an extension, "
                             "agents.planning.mppi; the paper: 0). Use its own --out")
    parser.add_argument("--brake-share-level", type=float, default=None, metavar="SHARE",
                        help="with --brake-share: the nominal's deceleration as a share of a_max (default 0.5)")
    parser.add_argument("--meta-action-samples", type=meta_action_index, nargs="+", metavar="META_ACTION", default=None,
                        help="the MPPI methods: the plans of these meta-actions (names or indices, e.g. LANE_LEFT "
                             "LANE_RIGHT), each held over the horizon, as noise-free samples (an extension, "
                             "agents.planning.mppi_policy; the paper: none). Use its own --out")
    parser.add_argument("--meta-action-sites", choices=META_ACTION_SITES, default=None,
                        help="with --meta-action-samples, where: anywhere (default); branches: LANE_LEFT / LANE_RIGHT "
                             "only where they choose another branch at a fork, not a lane change; junctions: all only "
                             "where the ego's lane or a successor starts at a fork (MPPIConfig.meta_action_sites)")
    parser.add_argument("--meta-action-branches-only", dest="meta_action_sites", action="store_const",
                        const="branches", help=argparse.SUPPRESS)  # the first form (runs of 2026-12-18)
    parser.add_argument("--goal-branch-at-forks", action="store_true",
                        help="the MPPI methods: the planner's meta-action model (the prior's roll-out, the held "
                             "meta-action samples) follows the branch of a fork that leads to the goal while the ego "
                             "is on its surface, not the closest lane (an extension, MPPIConfig.goal_branch_at_forks; "
                             "the paper: the closest lane). Use its own --out")
    parser.add_argument("--rate-weight", type=float, default=0.0,
                        help="the MPPI methods: cost per squared change of the control between steps, the first "
                             "against the last executed (an extension, agents.planning.mppi; the paper: 0). "
                             "Use its own --out")
    parser.add_argument("--effort-weight", type=float, default=0.0,
                        help="the MPPI methods: cost per squared control, sum_t ||u_t||^2 (an extension, "
                             "agents.planning.mppi; the paper: 0). Use its own --out")
    parser.add_argument("--speed-gain", type=float, default=None, metavar="K_A",
                        help="[1/s] the speed gain of the meta-action model g, a = K_a (v* - v) "
                             "(EnvConfig.meta_action.speed_gain; the paper's 1/0.6): the controls of Prior, "
                             "Expert, HOLO-MPPI's nominal and the meta-action samples. Use its own --out")
    parser.add_argument("--max-speedup", type=float, default=None, metavar="ACCEL",
                        help="[m/s^2] g's bound on a > 0 (EnvConfig.meta_action.max_speedup; the paper: a_max, 5), "
                             "braking still at a_max; the same methods as --speed-gain. Use its own --out")
    parser.add_argument("--simulation-frequency", type=float, default=holo_env.EnvConfig.simulation_frequency,
                        help="[Hz] the env's simulation rate (EnvConfig.simulation_frequency; 5: the planner's "
                             "own model is the simulator). Use its own --out")
    parser.add_argument("--validation-episodes", type=int, default=25,
                        help="per scenario, for the FHP rule (several priors only)")
    parser.add_argument("--validation-seed", type=int, default=100_000)
    parser.add_argument("--collapse-ratio", type=float, default=0.5,
                        help="FHP rule: collapsed below this share of the best prior's validation success")
    parser.add_argument("--device", default="cpu",
                        help="torch device of the MPPI samples and cost (cuda: the torch path; the batch-1 "
                             "networks stay on the CPU, where they are faster)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes (with --backend ray and "
                        "no --address: the CPUs of the Ray instance started here)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local: worker processes here; ray: one Ray task per episode (benchmarks.ray_backend, "
                             'pip install -e ".[ray]")')
    parser.add_argument("--address", default=None,
                        help="--backend ray: the cluster to join (ray start --head prints it; auto: the one on this "
                             "machine); default: start Ray here")
    parser.add_argument("--out", type=Path, default=Path("runs/evaluate"))
    parser.add_argument("--report", type=Path, default=None, help="also write the tables here (e.g. benchmarks/results/)")
    args = parser.parse_args(argv)
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            parser.error('--backend ray needs Ray: pip install -e ".[ray]"')
    elif args.address:
        parser.error("--address is for --backend ray")
    costs = list(SWEEP) if args.sweep else args.costs
    for setting in costs:
        try:
            parse_cost(setting)
        except ValueError as error:
            parser.error(str(error))
    try:
        MPPIConfig(**planner_overrides(args))  # its own checks, before any worker starts
        MetaActionConfig(**meta_action_overrides(args))
    except ValueError as error:
        parser.error(str(error))
    if args.episodes > 1000 or args.validation_episodes > 1000:
        parser.error("at most 1000 episodes per scenario: the seeds of the next scenario start 1000 further on")
    models = {kind: model_paths(getattr(args, kind)) for kind in ("prior", "sac")}
    for kind, paths in models.items():
        if len({str(Path(p).resolve()) for p in paths}) < len(paths):
            parser.error(f"--{kind} names a model twice")
    if args.horizon is not None and args.horizon < 1:
        parser.error(f"--horizon must be >= 1 control step, got {args.horizon}")
    if len(set(args.sampler_seeds)) < len(args.sampler_seeds):
        parser.error(f"--sampler-seeds names an offset twice: {args.sampler_seeds}")
    methods = [m for m in args.methods if m not in MODEL_KIND or models[MODEL_KIND[m]]]
    for skipped in sorted(set(args.methods) - set(methods)):
        print(f"skipping {skipped}: no --{MODEL_KIND[skipped]} model given", file=sys.stderr)
    validate = len(models["prior"]) > 1 and bool({"Prior", "HOLO-MPPI"} & set(methods))
    gap = 1000 * len(holo_env.SCENARIOS)
    if validate and abs(args.validation_seed - args.seed) < gap:
        parser.error(f"--validation-seed must be at least {gap} away from --seed: the validation episodes "
                     "have to be others than the benchmark's")
    args.out.mkdir(parents=True, exist_ok=True)
    log, validation_log = args.out / "episodes.jsonl", args.out / "validation.jsonl"
    finished = done_jobs(validation_log)
    validation = [Job("Prior", s, i, episode_seed(args.validation_seed, s, i), NO_COST, p)
                  for s in args.scenarios for i in range(args.validation_episodes) for p in models["prior"]
                  if ("Prior", s, i, NO_COST, p, 0) not in finished] if validate else []
    finished = done_jobs(log)
    jobs = [Job(m, s, i, episode_seed(args.seed, s, i), c, p, k) for s in args.scenarios for i in range(args.episodes)
            for m in methods for c in (costs if m in PLANNING_METHODS else [NO_COST])
            for p in (models[MODEL_KIND[m]] if m in MODEL_KIND else [""])
            for k in (args.sampler_seeds if m == "MPPI" else [0]) if (m, s, i, c, p, k) not in finished]
    conflict = settings_conflict(args.out, args, any(job.method in PLANNING_METHODS for job in jobs)) \
        if jobs or validation else None
    if conflict:
        parser.error(conflict)
    from agents.provenance import git_commit

    started, commit = time.time(), git_commit()
    loaded = None
    if jobs or validation:
        # every model once, here, before a worker starts: a bad path fails now, with the path as given
        try:
            loaded = load_models(args)
        except ModelError as error:
            parser.error(str(error))
    run_jobs(validation, validation_log, args, "validation episodes (the FHP rule)", loaded)
    run_jobs(jobs, log, args, "episodes", loaded)
    if jobs or validation:
        record_session(args, len(jobs), time.time() - started, argv, len(validation), commit)
    records, validation = read_log(log), read_log(validation_log)
    unnamed = sorted({r["method"] for r in records if r["method"] in MODEL_KIND and not r.get("model")})
    if unnamed:
        print(f"warning: {args.out / 'episodes.jsonl'} has {', '.join(unnamed)} episodes that name no model "
              "(logged before records named theirs): the tables count them as a model of their own", file=sys.stderr)
    collapsed = collapsed_priors(validation, args.collapse_ratio)
    rows = labelled(records, collapsed)
    table = report_header(args.out) + summarise(rows, costs[0])
    sweep = sweep_table(rows)
    if sweep:
        table += f"\nTerminal-cost sweep (Table II), overall success (%):\n\n{sweep}"
    table += f"\nHow the episodes ended (MPPI methods at {costs[0]}):\n\n" + outcome_table(rows, costs[0])
    table += f"\nTime of one control step in these episodes (Table III; MPPI methods at {costs[0]}):\n\n" \
        + timing_table(rows, costs[0])
    if len({r.get("model", "") for r in records} - {""}) > 1:
        per_prior = len(validation) // max(1, len(validation_success(validation)))
        rule = (f"FHP rule: a prior is collapsed when its success on its {per_prior} validation episodes "
                f"(seeds from {args.validation_seed}) is below {args.collapse_ratio:g} x the best prior's"
                if validation else "no validation episodes: no FHP rule applied")
        table += f"\nEvery model ({rule}; MPPI methods at {costs[0]}):\n\n" \
            + model_table(records, validation, collapsed, costs[0])
    (args.out / "table.md").write_text(table)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(table)
    from benchmarks.figures import plot_success

    plot_success(rows, args.out / "success.png", costs[0])
    with (args.out / "episodes.csv").open("w", newline="") as f:
        fields = [k for k in dict.fromkeys(k for r in records for k in r)
                  if k not in ("initial_ego_state", "path", "step_ms")]
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(records)
    print(table)


if __name__ == "__main__":
    main()
