"""Paired benchmark episodes as a library: the jobs, the models, the policies and the episode runner.

``benchmarks.evaluate`` (the command line), ``benchmarks.ray_backend``, ``benchmarks.plan_time`` and
``benchmarks.figures`` import this; it imports none of them.

An episode ``i`` of scenario ``s`` is reset with seed ``base + 1000 * s + i`` (``episode_seed``),
so every method drives the same initial scene. A ``Job`` is one episode of one method with one
model (``""`` for vanilla MPPI), cost setting and sampler seed, under one set of settings named by
its ``settings`` digest (``settings_digest``: the planner setup for the MPPI methods and the env's
options), which is part of the resume key (``benchmarks.records.job_key``): episodes of other
settings are other jobs, never mixed with these or skipped as done.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

import holo_env
from agents.model_files import file_digest, load_sb3_model, load_world_model, model_family
from agents.provenance import relative_path  # noqa: F401 (its home for the benchmarks: paths as records write them)
from agents.planning.driving_cost import GOAL_DISTANCES, NEIGHBOUR_PREDICTIONS, TERMINAL_COSTS, DrivingCostConfig
from agents.planning.setup import DEFAULT_SETUP, PlannerSetup, resolve_setup
from agents.planning.setup import settings_digest as digest_of
from benchmarks.records import MODEL_KIND, NO_COST, PLANNING_METHODS

# a cost setting's name=value fields
COST_FIELDS = {"goal_lane": "w_goal_lane", "distance": "goal_distance"}
# the env options a benchmark run sets (EnvConfig fields), in every record's settings digest
ENV_OPTIONS = ("simulation_frequency", "traffic_profile")
WORLD_MODEL_METHODS = ("HOLO-MPPI", "SAC+MPPI")  # the methods whose prior is rolled out through the world model


def parse_cost(setting: str, base: DrivingCostConfig = DrivingCostConfig()) -> DrivingCostConfig:
    """``"saturated:5"`` -> ``base`` (the setup's cost) with that terminal form and weight. More
    fields, in any order, set more of it: the neighbours' prediction by name (``"linear:1:lanes"``),
    ``goal_lane=W`` (the weight of the lateral way left to the goal's lane) and ``distance=road`` /
    ``road_forks`` (the terminal distance along the road)."""
    try:
        form, weight, *extras = setting.split(":")  # a ValueError on fewer than two fields
        options = {"terminal": form, "w_terminal": float(weight)}
        for extra in extras:  # "name=value", or a bare name: the neighbours' prediction
            name, _, value = extra.partition("=")
            key = COST_FIELDS.get(name) if value else "neighbour_prediction"
            if key is None or key in options:
                raise ValueError(f"unknown or repeated field {extra!r}")
            options[key] = (float(value) if key == "w_goal_lane" else value) if value else name
        return replace(base, **options)
    except ValueError as error:
        raise ValueError(f"a cost setting is 'form:w_term[:prediction][:goal_lane=W][:distance=D]' with "
                         f"form in {TERMINAL_COSTS}, prediction in {NEIGHBOUR_PREDICTIONS} "
                         f"and D in {GOAL_DISTANCES}, got {setting!r} ({error})") from error


def episode_seed(base: int, scenario: str | int, episode: int) -> int:
    """The reset seed of episode ``episode`` of ``scenario`` (a name of ``holo_env.SCENARIOS``, or the
    index of a run's env ID, ``benchmarks.unseen``): ``base + 1000 * index + episode``."""
    index = scenario if isinstance(scenario, int) else holo_env.SCENARIOS.index(scenario)
    return base + 1000 * index + episode


def control_metrics(controls: np.ndarray) -> tuple[float, float]:
    """``(effort, comfort)`` of a ``(T, 2)`` sequence of executed ``[a, delta]``.

    effort = mean_t ||u_t||^2, comfort = mean_t ||u_t - u_{t-1}||^2 with ``u_{-1} = 0``.
    """
    controls = np.asarray(controls, dtype=float).reshape(-1, 2)
    if len(controls) == 0:
        return 0.0, 0.0
    differences = np.diff(np.vstack([np.zeros((1, 2)), controls]), axis=0)
    return float((controls**2).sum(1).mean()), float((differences**2).sum(1).mean())


def env_differences(env_kwargs: dict) -> dict[str, object]:
    """The env options of ``env_kwargs`` that differ from ``EnvConfig``'s defaults, as ``env.<field>``."""
    defaults = holo_env.EnvConfig()
    return {f"env.{k}": float(v) if isinstance(getattr(defaults, k), float) and not isinstance(v, bool) else v
            for k, v in sorted(env_kwargs.items()) if k in ENV_OPTIONS and getattr(defaults, k, None) != v}


def settings_digest(method: str, setup: PlannerSetup, env_kwargs: dict, world_model: str = "",
                    seed_base: int | None = None) -> str:
    """12 hex digits naming what, besides the job's key fields, decides how an episode of ``method``
    ends: the env options (``env_differences``), for the MPPI methods the planner setup (on the
    default env and without a world model, the setup's own ``digest``), for those with a world
    model its file, and the base of the episode seeds where it is not its log's default
    (``seed_base``; None: the default ``--seed`` or ``--validation-seed``): episode 3 of another
    ``--seed`` is another episode."""
    parts = {**env_differences(env_kwargs), **(setup.differences() if method in PLANNING_METHODS else {})}
    if world_model and method in WORLD_MODEL_METHODS:
        parts["world_model"] = world_model
    if seed_base is not None:
        parts["seed"] = int(seed_base)
    return digest_of(parts)


@dataclass(frozen=True)
class Job:
    method: str
    scenario: str
    episode: int
    seed: int
    cost: str = NO_COST  # the terminal-cost setting of a method with MPPI
    model: str = ""  # the path of the learned model that drives it ("" for MPPI)
    sampler_seed: int = 0  # added to the episode's seed to seed the MPPI sampler (--sampler-seeds)
    settings: str = ""  # settings_digest of the run's settings for this method
    seed_base: int | None = None  # the base of its log's episode seeds where not the default (in the digest)
    model_sha: str = ""  # the content digest of its models (model_sha), so another file at one path is a new job

    @property
    def key(self) -> tuple:
        """The resume key (``benchmarks.records.job_key`` of its record)."""
        return (self.method, self.scenario, self.episode, self.cost, self.model, self.sampler_seed, self.settings,
                self.model_sha)


def model_sha(method: str, model: str, models: dict) -> str:
    """The content digest of what a job of ``method`` with ``model`` (a path, ``""``: none) runs:
    the file's (``models["sha"]``), and for the methods that plan with the world model ``+`` its
    file's; ``""`` for a method without a learned model."""
    if not model:
        return ""
    sha = models.get("sha", {}).get(model, "")
    world = models.get("world_model_sha", "") if method in WORLD_MODEL_METHODS else ""
    return sha + (f"+{world}" if world else "")


def model_paths(value) -> list[str]:
    """The model paths of an option that takes one path or several (``""``: none)."""
    return [value] if isinstance(value, str) and value else [str(v) for v in value or []]


def load_models(args) -> dict:
    """The models and settings named in ``args`` (the parsed command line, or any namespace with some of
    ``prior``, ``sac``, ``world_model``, ``setup``, ``set``, ``device`` and the ``ENV_OPTIONS``).

    ``"prior"`` / ``"sac"``: the first model of each kind (what ``make_policy`` uses);
    ``"by_path"``: every learned model by its path (``run_job`` puts the job's one in its kind's place);
    ``"setup"``: the resolved ``PlannerSetup``; ``"env_kwargs"``: the env options.
    Every model is checked as it loads: ``agents.model_files.ModelError`` names the path and the problem.
    """
    setup = resolve_setup(getattr(args, "setup", DEFAULT_SETUP), getattr(args, "set", None) or ())
    if getattr(args, "name", None):
        setup = replace(setup, name=args.name)
    device = getattr(args, "device", "cpu") or "cpu"
    if device != "cpu":
        setup = replace(setup, mppi=replace(setup.mppi, device=device))
    defaults = holo_env.EnvConfig()
    env_kwargs = {name: getattr(args, name, None) for name in ENV_OPTIONS}
    env_kwargs = {k: v for k, v in env_kwargs.items() if v is not None and v != getattr(defaults, k, None)}
    models = {"setup": setup, "env_kwargs": env_kwargs}
    for kind in ("prior", "sac"):
        paths = model_paths(getattr(args, kind, ""))
        if paths:
            models.setdefault("by_path", {}).update({path: load_sb3_model(kind, path) for path in paths})
            models.setdefault("family", {}).update({path: model_family(path) for path in paths})
            models.setdefault("sha", {}).update({path: file_digest(path) for path in paths})
            models[kind] = models["by_path"][paths[0]]
    if getattr(args, "world_model", ""):
        models["world_model"] = load_world_model(args.world_model)
        models["world_model_path"] = args.world_model
        models["world_model_sha"] = file_digest(args.world_model)
    return models


def make_policy(method: str, env, models: dict, cost: DrivingCostConfig | None = None, sampler_seed: int = 0):
    """``policy(obs) -> physical [a, delta]`` for one method on one env: the MPPI methods plan with
    ``models["setup"]`` (default ``"ours"``), its cost replaced by ``cost`` when given, their sampler
    seeded with ``s + sampler_seed`` for an episode of seed ``s``."""
    import torch

    torch.set_num_threads(1)
    u = env.unwrapped
    setup = models.get("setup") or resolve_setup()
    if cost is not None:
        setup = replace(setup, cost=cost)
    if method == "MPPI":
        from agents.planning.mppi_policy import MPPIPolicy

        planner = MPPIPolicy(None, env, setup=setup, seed=sampler_seed)
        return lambda obs: planner.predict(obs)[0]
    if method == "Prior":
        from holo_env.history import MotionTracker, history_frames

        model, tracker = models["prior"], MotionTracker(history_frames(models["prior"]))  # (a new episode's)
        return lambda obs: u.meta_action_control(int(model.predict(tracker.observe(env, obs), deterministic=True)[0]))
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
    planner = HoloMPPI(policy, env, world_model=models.get("world_model"), setup=setup, seed=sampler_seed)
    return lambda obs: planner.predict(obs)[0]


def run_job(job: Job, models: dict) -> dict:
    """One episode of one method; the record appended to ``episodes.jsonl``."""
    import gymnasium as gym

    kind = MODEL_KIND.get(job.method)
    if kind and job.model:
        models = {**models, kind: models["by_path"][job.model]}
    env = gym.make(holo_env.scenario_env_id(job.scenario), **models.get("env_kwargs", {}))
    obs, info = env.reset(seed=job.seed)
    setup = models.get("setup") or resolve_setup()
    cost = parse_cost(job.cost, setup.cost) if job.cost != NO_COST else None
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
    record = {"method": job.method, "scenario": job.scenario, "episode": job.episode, "seed": job.seed,
              "cost": job.cost, "model": job.model, "sampler_seed": job.sampler_seed}
    if job.method in PLANNING_METHODS:
        record["setup"] = setup.name
    # what the episode ran with, whatever the job claimed (a job built by hand may leave it empty)
    settings = settings_digest(job.method, setup, models.get("env_kwargs", {}), models.get("world_model_path", ""),
                               job.seed_base)
    if job.settings and job.settings != settings:
        raise ValueError(f"run_job: the job's settings {job.settings} are not the models' {settings}")
    record["settings"] = settings
    sha = model_sha(job.method, job.model, models)
    if job.model_sha and sha and job.model_sha != sha:  # the file changed between planning and running
        raise ValueError(f"run_job: {job.model} holds other contents ({sha}) than when the job was planned "
                         f"({job.model_sha})")
    if sha or job.model_sha:
        record["model_sha"] = sha or job.model_sha
    record.update({"family": models.get("family", {}).get(job.model, ""),
                   "success": bool(info["is_success"]), "crashed": bool(info["crashed"]),
                   "offroad": bool(info["offroad"]), "steps": len(controls), "return": total, "effort": effort,
                   "comfort": comfort, "manoeuvre": info["manoeuvre"], "initial_ego_state": initial, "path": path,
                   "step_ms": step_ms})
    return record




