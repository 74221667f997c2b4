"""Planning time of one MPPI call, ours vs. pytorch-mppi on the same problem: ``python -m benchmarks.plan_time``.

Problem, per scenario: the state of a seeded episode, its real lane graph and goal, and exactly
10 neighbours (the nearest ones of the episode, topped up with vehicles parked on lanes within
40 m when the episode has fewer), K = 1000 samples, H = 8, the paper's cost and hyperparameters.
One call of ours is what ``agents.planning.mppi_policy.MPPIRefiner`` does each step: build the driving
cost of the state (local lane graph, neighbour predictions) and run ``MPPI.solve``.

Reference: the ``pytorch-mppi`` package (benchmark-only dependency) with the same dynamics
(``bicycle_step``), the same stage terms per step (``DrivingCost.step_terms``: speed, controls,
lateral offset, off-road, SAT collision) and the same terminal cost, through its
``step_dependent_dynamics`` interface, and ``command()``. It has no per-sample early termination,
so it does slightly less work than ours. Its timed call includes building the cost too.

Both run on one thread (``torch.set_num_threads(1)``) pinned to one core, interleaved call by
call in this process; figures are the median and 90th percentile over ``--calls`` calls after a
warm-up.

Second table, the paper's Table III: one whole control step (observation in, control out) of
every method on the same problems, interleaved: SAC and Prior (the network, plus ``g`` for the
prior), MPPI, SAC + MPPI and HOLO-MPPI (``agents.holo_mppi.HoloMPPI``: the prior rolled out H
steps through the world model, then MPPI). Median +- std over all scenarios' calls, and the
median per scenario. A method whose model file is missing is left out.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import holo_env
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig, terminal_cost
from agents.planning.mppi import MPPIConfig
from agents.planning.mppi_policy import MPPIRefiner, planning_reach
from agents.provenance import REPO_ROOT, cpu_model, git_commit, package_version, pin_to_one_core
from holo_env.geometry import bicycle_step

NEIGHBOURS = 10
REQUIRED_MS, GOAL_MS, GOAL_RATIO = 20.0, 3.0, 3.0
HOLO_GOAL_MS = 10.0  # a whole HOLO-MPPI step (issue 6); the paper: 169 ms
STEP_METHODS = ("SAC", "Prior", "MPPI", "SAC+MPPI", "HOLO-MPPI")
PAPER_STEP_MS = {"SAC": "1.96 ± 0.29", "Prior": "1.64 ± 0.18", "MPPI": "130 ± 16", "SAC+MPPI": "157 ± 16",
                 "HOLO-MPPI": "169 ± 28"}


def ten_neighbours(env: gym.Env, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The episode's 10 nearest neighbours, topped up with cars parked on lanes within 40 m."""
    u = env.unwrapped
    states, sizes = u.neighbour_states()
    ego = u.ego_state()
    order = np.argsort(np.linalg.norm(states[:, :2] - ego[:2], axis=1)) if len(states) else []
    states, sizes = states[order][:NEIGHBOURS], sizes[order][:NEIGHBOURS]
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

    def __init__(self, name: str, seed: int):
        self.name = name
        self.env = gym.make(f"holo/{name.capitalize()}-v0")
        self.obs, _ = self.env.reset(seed=seed)
        self.neighbours, self.sizes = ten_neighbours(self.env, np.random.default_rng(seed))
        u = self.env.unwrapped
        u.neighbour_states = lambda: (self.neighbours, self.sizes)  # the planner sees exactly these 10
        self.state = u.ego_state()
        self.config = MPPIConfig()
        self.cost_config = DrivingCostConfig()
        self.refiner = MPPIRefiner(self.env, "none", self.config, self.cost_config, seed=seed, num_threads=None)
        self.reference = self._pytorch_mppi()

    def step_functions(self, models: dict) -> dict[str, Callable[[], None]]:
        """One control step of every method whose models are given (``benchmarks.evaluate.make_policy``)."""
        from benchmarks.evaluate import make_policy

        obs = self.obs
        steps = {}
        for method in STEP_METHODS:
            needs = {"SAC": ("sac",), "Prior": ("prior",), "SAC+MPPI": ("sac", "world_model"),
                     "HOLO-MPPI": ("prior", "world_model")}.get(method, ())
            if all(k in models for k in needs):
                policy = make_policy(method, self.env, models)
                steps[method] = lambda policy=policy: policy(obs)
        return steps

    def ours(self) -> None:
        self.refiner.reset()
        self.refiner()

    def _cost(self) -> DrivingCost:
        u = self.env.unwrapped
        graph = u.lane_graph.local(self.state[:2], planning_reach(self.state[3], self.config, self.cost_config.dt))
        return DrivingCost(graph, u.goal, self.neighbours, self.sizes, self.cost_config)

    def _pytorch_mppi(self) -> Callable[[], None]:
        from pytorch_mppi import MPPI as ReferenceMPPI

        cfg, weights = self.config, self.cost_config
        holder = {}

        def running_cost(state, action, t):
            terms = holder["cost"].step_terms(state[:, None], action[:, None], torch.tensor([t + 1]))
            total = terms["speed"] + terms["accel"] + terms["steer"] + terms["lateral"]
            total = total + weights.w_offroad * terms["offroad"] + weights.w_collision * terms["collision"]
            return total[:, 0]

        def final_cost(states, actions):
            return terminal_cost(torch.linalg.norm(states[0, :, -1, :2] - holder["cost"].goal, dim=-1), weights)

        controller = ReferenceMPPI(
            lambda s, u, t: bicycle_step(s, u, weights.dt), running_cost, nx=4,
            noise_sigma=torch.diag(torch.tensor(cfg.noise_std) ** 2), num_samples=cfg.samples,
            horizon=cfg.horizon, lambda_=cfg.temperature, u_min=torch.tensor(cfg.control_low),
            u_max=torch.tensor(cfg.control_high), terminal_state_cost=final_cost, step_dependent_dynamics=True)
        state = torch.as_tensor(self.state, dtype=torch.float32)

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
    times = time_interleaved({"ours": problem.ours, "pytorch-mppi": problem.reference}, calls, warmup)
    return {k: median_p90(v) for k, v in times.items()}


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
                     + f" | {PAPER_STEP_MS[method]} |")
    if "HOLO-MPPI" in methods:
        worst = max(np.median(1e3 * np.asarray(times[n]["HOLO-MPPI"])) for n in names)
        lines += ["", f"- Goal: a whole HOLO-MPPI step <= {HOLO_GOAL_MS:.0f} ms median in every scenario: "
                  f"**{'met' if worst <= HOLO_GOAL_MS else 'not met'}** (worst {worst:.2f} ms)."]
    return "\n".join(lines) + "\n"


def load_step_models(args) -> tuple[dict, dict[str, str]]:
    """The models of the step table that exist on disk, and their paths."""
    from types import SimpleNamespace

    from benchmarks.evaluate import load_models

    paths = {"prior": args.prior, "sac": args.sac, "world_model": args.world_model}
    found = {k: v for k, v in paths.items() if v and Path(v).exists()}
    for k, v in paths.items():
        if k not in found:
            print(f"step table: no {k} model at {v!r}, leaving out the methods that need it", file=sys.stderr)
    return load_models(SimpleNamespace(**{k: found.get(k, "") for k in paths})), found


def render(results: dict[str, dict[str, tuple[float, float]]], header: list[str]) -> str:
    lines = ["# Planning time: one MPPI call (K = 1000, H = 8, 10 neighbours, one CPU thread)", ""]
    lines += [f"- {h}" for h in header] + [""]
    lines += ["| scenario | ours median (ms) | ours p90 | pytorch-mppi median (ms) | pytorch-mppi p90 | speed-up |",
              "|---|---:|---:|---:|---:|---:|"]
    for name, r in results.items():
        (om, op), (rm, rp) = r["ours"], r["pytorch-mppi"]
        lines.append(f"| {name} | {om:.2f} | {op:.2f} | {rm:.2f} | {rp:.2f} | {rm / om:.1f}x |")
    worst = max(r["ours"][0] for r in results.values())
    ratio = min(r["pytorch-mppi"][0] / r["ours"][0] for r in results.values())
    lines += ["", f"- Required: median <= {REQUIRED_MS:.0f} ms in every scenario: "
              f"**{'met' if worst <= REQUIRED_MS else 'not met'}** (worst {worst:.2f} ms).",
              f"- Goal: median <= {GOAL_MS:.0f} ms and >= {GOAL_RATIO:.0f}x pytorch-mppi: "
              f"**{'met' if worst <= GOAL_MS and ratio >= GOAL_RATIO else 'not met'}** "
              f"(worst {worst:.2f} ms, smallest speed-up {ratio:.1f}x).",
              "- The paper reports 130 ms per MPPI step (its Table III, other hardware)."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cpu", type=int, default=None, help="core to pin to (default: the lowest allowed)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "benchmarks/results/plan_time.md")
    parser.add_argument("--prior", default="models/prior_bc.zip", help="high-level prior (Prior, HOLO-MPPI)")
    parser.add_argument("--sac", default="models/sac.zip", help="low-level SAC (SAC, SAC+MPPI)")
    parser.add_argument("--world-model", default="models/world_model.pt", help="image residual (the +MPPI methods)")
    parser.add_argument("--no-steps", action="store_true", help="skip the per-method step table")
    args = parser.parse_args(argv)
    core = pin_to_one_core(args.cpu)
    torch.set_num_threads(1)
    models, model_paths = ({}, {}) if args.no_steps else load_step_models(args)
    results, step_times = {}, {}
    for name in tqdm(holo_env.SCENARIOS, desc="scenarios", file=sys.stderr):
        problem = Problem(name, args.seed)
        results[name] = measure(problem, args.calls, args.warmup)
        step_times[name] = measure_steps(problem, models, args.calls, args.warmup) if not args.no_steps else {}
    extra = shlex.join(sys.argv[1:] if argv is None else argv)
    header = [f"Command: `python -m benchmarks.plan_time{' ' + extra if extra else ''}`",
              f"Commit: `{git_commit()}`", f"Date: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')}",
              f"CPU: {cpu_model()}, pinned to core {core}, torch {torch.__version__} with 1 thread, "
              f"pytorch-mppi {package_version('pytorch-mppi')}, Python {platform.python_version()}",
              f"{args.calls} timed calls per planner and scenario after {args.warmup} warm-up calls, interleaved"]
    report = render(results, header) + render_steps(step_times, model_paths)
    print(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report)


if __name__ == "__main__":
    main()
