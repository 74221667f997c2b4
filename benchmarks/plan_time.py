"""Planning time of one MPPI call, ours vs. pytorch-mppi on the same problem: ``python -m benchmarks.plan_time``.

Problem, per scenario: the state of a seeded episode, its lane graph and goal, exactly 10 neighbours
(the nearest, topped up with cars parked on lanes within 40 m), K = 1000 samples, H = 8, the paper's
cost. One call of ours is what ``MPPIRefiner`` does each step (build the driving cost, ``MPPI.solve``):
"ours" the compiled path (``agents.planning.compiled_cost``), "ours (torch)" the torch ``DrivingCost``
(also the path of ``--device cuda``). The reference, ``pytorch-mppi`` (a benchmark-only dependency),
runs the same dynamics, stage and terminal terms through ``step_dependent_dynamics``; it has no
per-sample early termination, so it does slightly less work. All on one thread pinned to one core,
interleaved call by call; median and 90th percentile over ``--calls`` calls after a warm-up.

Second table, the paper's Table III: one whole control step of every method on the same problems,
with the default setup "ours", again with the paper's (", paper setup") and on each reference path
("(reference)": torch cost, TorchScript networks, batched ``g``); a method whose model file is missing
is left out. Third table: each fast path against the path it replaces (a tool stays only for the gain
measured here).
"""

from __future__ import annotations

import datetime
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import holo_env
from agents.cli import option, parse_config
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig, terminal_cost
from agents.planning.mppi import MPPIConfig
from agents.planning.mppi_policy import MPPIRefiner, planning_reach
from agents.planning.setup import PAPER
from benchmarks.episodes import load_models, make_policy
from benchmarks.records import write_report
from agents.provenance import REPO_ROOT, command_line, cpu_model, git_commit, package_version, pin_to_one_core
from holo_env.geometry import bicycle_step

NEIGHBOURS = 10
REQUIRED_MS, GOAL_MS, GOAL_RATIO = 20.0, 3.0, 3.0
HOLO_GOAL_MS = 10.0  # a whole HOLO-MPPI step with the default setup, "ours"; the paper: 169 ms
PAPER_SETUP = ", paper setup"  # the planner methods again with the paper's setup (the others plan with "ours")
STEP_METHODS = ("SAC", "Prior", "MPPI", "SAC+MPPI", "HOLO-MPPI", "MPPI" + PAPER_SETUP, "SAC+MPPI" + PAPER_SETUP,
                "HOLO-MPPI" + PAPER_SETUP, "MPPI (reference)", "SAC+MPPI (reference)", "HOLO-MPPI (reference)")
PAPER_STEP_MS = {"SAC": "1.96 ± 0.29", "Prior": "1.64 ± 0.18", "MPPI": "130 ± 16", "SAC+MPPI": "157 ± 16",
                 "HOLO-MPPI": "169 ± 28"}
REFERENCE = " (reference)"


def ten_neighbours(env: gym.Env, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The episode's 10 nearest neighbours, topped up with cars parked on lanes within 40 m."""
    u = env.unwrapped
    states, sizes = u.neighbour_states()
    ego = u.ego_state()
    order = list(np.argsort(np.linalg.norm(states[:, :2] - ego[:2], axis=1))[:NEIGHBOURS]) if len(states) else []
    states, sizes = states[order], sizes[order]
    graph = u.lane_graph
    while len(states) < NEIGHBOURS:
        lane = int(rng.integers(graph.num_lanes))
        s = rng.uniform(0, graph.lengths[lane])
        xy = graph.position(np.array([lane]), np.array([s]))[0]
        if np.linalg.norm(xy - ego[:2]) > 40.0 or np.linalg.norm(xy - ego[:2]) < 8.0:
            continue
        heading = graph.lane_heading(np.array([lane]), np.array([s]))[0]
        states = np.vstack([states, [xy[0], xy[1], heading, 0.0]])
        sizes = np.vstack([sizes, [5.0, 2.0]])
    return states, sizes


class Problem:
    """One scenario's planning problem and the two planners timed on it."""

    def __init__(self, name: str, seed: int, device: str = "cpu"):
        self.name = name
        self.env = gym.make(holo_env.scenario_env_id(name))
        self.obs, _ = self.env.reset(seed=seed)
        self.neighbours, self.sizes = ten_neighbours(self.env, np.random.default_rng(seed))
        u = self.env.unwrapped
        u.neighbour_states = lambda: (self.neighbours, self.sizes)  # the planner sees exactly these 10
        self.state = u.ego_state()
        self.config = MPPIConfig(device=device)
        self.cost_config = DrivingCostConfig()
        self.refiner = MPPIRefiner(self.env, "none", setup=PAPER, mppi_config=self.config,
                                   cost_config=self.cost_config, seed=seed, num_threads=None)
        self.torch_refiner = MPPIRefiner(self.env, "none", setup=PAPER, mppi_config=self.config,
                                         cost_config=self.cost_config, seed=seed, num_threads=None, compiled=False)
        self.reference = self._pytorch_mppi()

    def step_functions(self, models: dict) -> dict[str, Callable[[], None]]:
        """One control step of every method whose models are given (``benchmarks.episodes.make_policy``)."""
        from agents.holo_mppi import HoloMPPI
        from agents.planning.mppi_policy import MPPIPolicy

        obs = self.obs
        steps = {}
        for method in STEP_METHODS:
            base = method.removesuffix(REFERENCE).removesuffix(PAPER_SETUP)
            needs = {"SAC": ("sac",), "Prior": ("prior",), "SAC+MPPI": ("sac", "world_model"),
                     "HOLO-MPPI": ("prior", "world_model")}.get(base, ())
            if not all(k in models for k in needs):
                continue
            if method == "MPPI (reference)":
                planner = MPPIPolicy(None, self.env, compiled=False)
                steps[method] = lambda planner=planner: planner.predict(obs)
            elif method.endswith(REFERENCE):
                planner = HoloMPPI(models["prior" if base == "HOLO-MPPI" else "sac"], self.env,
                                   world_model=models["world_model"], inference_backend="torchscript", compiled=False)
                steps[method] = lambda planner=planner: planner.predict(obs)
            else:
                setup = {"setup": PAPER} if method.endswith(PAPER_SETUP) else {}
                policy = make_policy(base, self.env, {**models, **setup})
                steps[method] = lambda policy=policy: policy(obs)
        return steps

    def ours(self) -> None:
        self.refiner.reset()
        self.refiner()

    def ours_torch(self) -> None:
        self.torch_refiner.reset()
        self.torch_refiner()

    def tool_functions(self, models: dict) -> dict[str, tuple[Callable[[], None], Callable[[], None]]]:
        """``{tool: (reference call, fast call)}`` on this problem's state: the roll-out cost of K
        samples, ``g`` of one state, and each batch-1 network the HOLO-MPPI roll-out calls."""
        from agents.networks.inference import compiled_policy, compiled_residual
        from agents.networks.world_model import HybridWorldModel
        from agents.planning.compiled_cost import CompiledDrivingCost
        from agents.planning.compiled_meta_action import meta_action_control_one
        from agents.planning.mppi import MPPI
        from holo_env.meta_actions import meta_action_control

        u = self.env.unwrapped
        solver = MPPI(lambda x, v: bicycle_step(x, v, self.cost_config.dt), None, MPPIConfig(), seed=0)
        samples = solver.sample(torch.zeros(self.config.horizon, 2))
        state = torch.as_tensor(self.state, dtype=torch.float32)
        reference = self._cost("cpu")
        fast = CompiledDrivingCost(reference.graph, u.goal, self.neighbours, self.sizes, self.cost_config)
        graph, ego, action = u.lane_graph, self.state, np.array([1])
        tools = {"roll-outs + driving cost, K = 1000 (torch -> numba)":
                 (lambda: reference(solver.rollout(state, samples), samples), lambda: fast.rollout_cost(state, samples)),
                 "g, one state (numpy -> numba)":
                 (lambda: meta_action_control(graph, ego[None], action), lambda: meta_action_control_one(graph, ego, 1))}
        worlds = [HybridWorldModel(None, u.config, compiled=c) for c in (False, True)]  # the analytic half only
        moment = u.planning_state()

        def world_step(world):
            world.reset(self.obs, moment.ego, moment.neighbours, moment.goal)
            world.advance(np.array([1.0, 0.1]))

        tools["world-model step without the network: states, image shift, observations (numpy/torch -> numba)"] = (
            lambda: world_step(worlds[0]), lambda: world_step(worlds[1]))
        obs = [torch.as_tensor(np.asarray(self.obs[k], dtype=np.float32))[None] for k in ("kinematics", "image", "goal")]
        obs[1] = obs[1] / 255.0
        if "prior" in models:
            prior_script, prior_onnx = (compiled_policy(models["prior"], b) for b in ("torchscript", "onnx"))
            tools["prior network, batch 1 (TorchScript -> ONNX Runtime)"] = (lambda: prior_script(*obs),
                                                                             lambda: prior_onnx(*obs))
        if "world_model" in models:
            control = torch.zeros(1, 2)
            residual_script, residual_onnx = (compiled_residual(models["world_model"], b) for b in ("torchscript", "onnx"))
            tools["image residual network, batch 1 (TorchScript -> ONNX Runtime)"] = (
                lambda: residual_script(*obs, control), lambda: residual_onnx(*obs, control))
        return tools

    def _cost(self, device: str | None = None) -> DrivingCost:
        u = self.env.unwrapped
        graph = u.lane_graph.local(self.state[:2], planning_reach(self.state[3], self.config, self.cost_config.dt))
        return DrivingCost(graph, u.goal, self.neighbours, self.sizes, self.cost_config,
                           device=device or self.config.device)

    def _pytorch_mppi(self) -> Callable[[], None]:
        from pytorch_mppi import MPPI as ReferenceMPPI

        cfg, weights = self.config, self.cost_config
        holder = {}

        def running_cost(state, action, t):
            terms = holder["cost"].step_terms(state[:, None], action[:, None], torch.tensor([t + 1], device=state.device))
            total = terms["speed"] + terms["accel"] + terms["steer"] + terms["lateral"]
            total = total + weights.w_offroad * terms["offroad"] + weights.w_collision * terms["collision"]
            return total[:, 0]

        def final_cost(states, actions):
            return terminal_cost(torch.linalg.norm(states[0, :, -1, :2] - holder["cost"].goal, dim=-1), weights)

        controller = ReferenceMPPI(
            lambda s, u, t: bicycle_step(s, u, weights.dt), running_cost, nx=4,
            noise_sigma=torch.diag(torch.tensor(cfg.noise_std) ** 2), num_samples=cfg.samples,
            horizon=cfg.horizon, lambda_=cfg.temperature, u_min=torch.tensor(cfg.control_low),
            u_max=torch.tensor(cfg.control_high), terminal_state_cost=final_cost, step_dependent_dynamics=True,
            device=cfg.device)
        state = torch.as_tensor(self.state, dtype=torch.float32, device=cfg.device)

        def call() -> None:
            holder["cost"] = self._cost()
            controller.command(state)

        return call


def median_p90(times: list[float]) -> tuple[float, float]:
    ms = 1e3 * np.asarray(times)
    return float(np.median(ms)), float(np.percentile(ms, 90))


def time_interleaved(fns: dict[str, Callable[[], None]], calls: int, warmup: int) -> dict[str, list[float]]:
    """``{name: [seconds per call]}``, the functions called in turn so that all see the same machine load."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(calls):
        for key, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - start)
    return times


def measure(problem: Problem, calls: int, warmup: int) -> dict[str, tuple[float, float]]:
    times = time_interleaved({"ours": problem.ours, "ours (torch)": problem.ours_torch,
                              "pytorch-mppi": problem.reference}, calls, warmup)
    return {k: median_p90(v) for k, v in times.items()}


def measure_tools(problem: Problem, models: dict, calls: int, warmup: int) -> dict[str, dict[str, list[float]]]:
    """``{tool: {"reference": [s], "fast": [s]}}``, the two calls interleaved."""
    with torch.no_grad():
        return {tool: time_interleaved({"reference": slow, "fast": fast}, calls, warmup)
                for tool, (slow, fast) in problem.tool_functions(models).items()}


def render_tools(times: dict[str, dict[str, dict[str, list[float]]]]) -> str:
    """The tools table: per tool, median of each path over every scenario's calls, and the ratio."""
    tools = list(next(iter(times.values()), {}))
    if not tools:
        return ""
    lines = ["", "## The fast paths, one call each (pooled over the scenarios)", "",
             "| tool | reference median (ms) | fast median (ms) | speed-up |", "|---|---:|---:|---:|"]
    for tool in tools:
        slow = np.median(1e3 * np.concatenate([times[n][tool]["reference"] for n in times]))
        fast = np.median(1e3 * np.concatenate([times[n][tool]["fast"] for n in times]))
        lines.append(f"| {tool} | {slow:.3f} | {fast:.3f} | {slow / fast:.1f}x |")
    return "\n".join(lines) + "\n"


def measure_steps(problem: Problem, models: dict, calls: int, warmup: int) -> dict[str, list[float]]:
    """``{method: [seconds per call]}`` of whole control steps, interleaved call by call."""
    return time_interleaved(problem.step_functions(models), calls, warmup)


def render_steps(times: dict[str, dict[str, list[float]]], model_paths: dict[str, str]) -> str:
    """Table III: per method, median +- std over every scenario's calls, and per-scenario medians."""
    methods = [m for m in STEP_METHODS if any(m in t for t in times.values())]
    if not methods:
        return ""
    names = list(times)
    lines = ["", "## One whole control step per method (the paper's Table III)", "",
             "- Models: " + ", ".join(f"{k} `{v}`" for k, v in model_paths.items()),
             "", "| method | median ± std (ms) | " + " | ".join(f"{n} median" for n in names) + " | paper (ms) |",
             "|---|---:|" + "---:|" * len(names) + "---:|"]
    for method in methods:
        pooled = 1e3 * np.concatenate([times[n][method] for n in names])
        cells = [f"{1e3 * np.median(times[n][method]):.2f}" for n in names]
        lines.append(f"| {method} | {np.median(pooled):.2f} ± {np.std(pooled):.2f} | " + " | ".join(cells)
                     + f" | {PAPER_STEP_MS.get(method, '-')} |")
    lines.append("")
    for method in ("HOLO-MPPI", "SAC+MPPI"):
        if method in methods:
            worst = max(np.median(1e3 * np.asarray(times[n][method])) for n in names)
            lines.append(f"- Goal: a whole {method} step <= {HOLO_GOAL_MS:.0f} ms median in every scenario: "
                         f"**{'met' if worst <= HOLO_GOAL_MS else 'not met'}** (worst {worst:.2f} ms).")
        if method in methods and method + REFERENCE in methods:
            ratios = [np.median(times[n][method + REFERENCE]) / np.median(times[n][method]) for n in names]
            lines.append(f"- {method} against its reference path in the same run: {min(ratios):.1f}x to "
                         f"{max(ratios):.1f}x faster per scenario.")
    return "\n".join(lines) + "\n"


def load_step_models(args) -> tuple[dict, dict[str, str]]:
    """The models of the step table that exist on disk, and their paths."""
    from types import SimpleNamespace

    paths = {"prior": args.prior, "sac": args.sac, "world_model": args.world_model}
    found = {k: v for k, v in paths.items() if v and Path(v).exists()}
    for k, v in paths.items():
        if k not in found:
            print(f"step table: no {k} model at {v!r}, leaving out the methods that need it", file=sys.stderr)
    return load_models(SimpleNamespace(**{k: found.get(k, "") for k in paths})), found


def render(results: dict[str, dict[str, tuple[float, float]]], header: list[str]) -> str:
    lines = ["# Table III: time of one control step", "",
             "The paper's Table III: one whole control step, observation in and control out, one thread pinned to one "
             "core, the same 10-neighbour problems for every method (the planners with the default setup, \"ours\", "
             "and again with the paper's), and one MPPI call against the `pytorch-mppi` package "
             "(`pip install -e \".[bench]\"`) on the same problem. The machine's load moves these numbers: compare "
             "ratios within one run, and machines only by the CPU named below.", "",
             "## One MPPI call (K = 1000, H = 8, 10 neighbours, one CPU thread)", ""]
    lines += [f"- {h}" for h in header] + [""]
    lines += ["| scenario | ours median (ms) | ours p90 | ours (torch) median | pytorch-mppi median (ms) | "
              "pytorch-mppi p90 | speed-up vs pytorch-mppi | vs ours (torch) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in results.items():
        (om, op), (tm, _), (rm, rp) = r["ours"], r["ours (torch)"], r["pytorch-mppi"]
        lines.append(f"| {name} | {om:.2f} | {op:.2f} | {tm:.2f} | {rm:.2f} | {rp:.2f} | {rm / om:.1f}x | {tm / om:.1f}x |")
    worst = max(r["ours"][0] for r in results.values())
    ratio = min(r["pytorch-mppi"][0] / r["ours"][0] for r in results.values())
    lines += ["", f"- Required: median <= {REQUIRED_MS:.0f} ms in every scenario: "
              f"**{'met' if worst <= REQUIRED_MS else 'not met'}** (worst {worst:.2f} ms).",
              f"- Goal: median <= {GOAL_MS:.0f} ms and >= {GOAL_RATIO:.0f}x pytorch-mppi: "
              f"**{'met' if worst <= GOAL_MS and ratio >= GOAL_RATIO else 'not met'}** "
              f"(worst {worst:.2f} ms, smallest speed-up {ratio:.1f}x).",
              "- The paper reports 130 ms per MPPI step (its Table III, other hardware)."]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class PlanTimeOptions:
    """The command line of ``benchmarks.plan_time``."""

    calls: int = option(50, low=1, high=10**6)  # timed calls per planner and scenario
    warmup: int = option(5, low=0, high=10**6)  # untimed calls before them
    seed: int = option(0, low=0, high=2**31)  # the episode seed of each scenario's problem
    cpu: int | None = None  # core to pin to (default: the lowest allowed)
    out: Path = REPO_ROOT / "benchmarks/results/table3.md"  # the report
    prior: str = "models/prior_dagger.zip"  # high-level prior (Prior, HOLO-MPPI)
    sac: str = "models/sac.zip"  # low-level SAC (SAC, SAC+MPPI)
    world_model: str = "models/world_model.pt"  # image residual (the +MPPI methods)
    no_steps: bool = False  # skip the per-method step and tools tables
    device: str = "cpu"  # torch device of the MPPI-call table (both planners); cuda runs our torch path


def main(argv: Sequence[str] | None = None) -> None:
    args, _ = parse_config(PlanTimeOptions, argv, __doc__)
    core = pin_to_one_core(args.cpu)
    torch.set_num_threads(1)
    models, model_paths = ({}, {}) if args.no_steps else load_step_models(args)
    results, step_times, tool_times = {}, {}, {}
    for name in tqdm(holo_env.SCENARIOS, desc="scenarios", file=sys.stderr):
        problem = Problem(name, args.seed, args.device)
        results[name] = measure(problem, args.calls, args.warmup)
        if not args.no_steps:
            step_times[name] = measure_steps(problem, models, args.calls, args.warmup)
            tool_times[name] = measure_tools(problem, models, args.calls, args.warmup)
    header = [f"Command: `{command_line('benchmarks.plan_time', argv)}`",
              f"Commit: `{git_commit()}`", f"Date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
              f"CPU: {cpu_model()}, pinned to core {core}, torch {torch.__version__} with 1 thread, "
              f"pytorch-mppi {package_version('pytorch-mppi')}, Python {platform.python_version()}",
              f"{args.calls} timed calls per planner and scenario after {args.warmup} warm-up calls, interleaved"]
    report = render(results, header) + render_steps(step_times, model_paths) + render_tools(tool_times)
    write_report(report, args.out)


if __name__ == "__main__":
    main()
