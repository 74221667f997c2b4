"""Env throughput on one CPU core: ``holo_env`` vs. stock highway-env, run as ``python -m benchmarks.env_speed``.

What is measured: environment steps per second of wall-clock time for a loop of N ``env.step`` calls
with uniformly random low-level actions (``env.action_space.sample()``, drawn before the clock
starts), calling ``env.reset()`` whenever an episode is terminated or truncated. Resets are inside
the timed loop, so the figure is what a training loop collecting random-policy experience would see.
Each env is made with ``gym.make`` (so both sides carry the same Gymnasium wrappers), reset with
``--seed``, stepped ``--warmup`` times untimed, then timed ``--repeats`` times; the reported figure
is the median of the repeats (the machine is noisy).

Envs:

1. ours: every scenario type (the four and the held-out three) on both traffic profiles, with the
   full ``Dict`` observation (kinematics 10x7, 1x80x80 uint8 bird's-eye image, goal) and the
   ``Box(2)`` ``[a, delta]`` action. One env step holds the action for 0.2 s over
   ``EnvConfig.simulation_frequency / policy_frequency`` substeps of ego and traffic (15 Hz: 3, as
   highway-env's own default).
2. stock highway-env ``highway-fast-v0``, ``merge-v0``, ``roundabout-v0``, ``intersection-v0``
   configured as close to ours as it allows: ``TupleObservation`` of ``Kinematics`` (its defaults) and
   an 80x80 ``GrayscaleObservation`` (stack 1, ITU-R 601 weights; it renders with pygame),
   ``ContinuousAction``, ``policy_frequency`` 5. ``simulation_frequency`` is left at each env's
   default (15 Hz, but 5 Hz for ``highway-fast-v0``), so one env step is 3 simulator sub-steps
   (1 for ``highway-fast-v0``); the table lists it.

Also: the traffic sub-step alone at 1-80 vehicles on the Straight (``--vehicles``: its cost per
vehicle, which a leader search of O(N) per vehicle would grow with N), compiled against the
per-vehicle reference; SB3's ``SubprocVecEnv`` against ``DummyVecEnv`` on the multi-scenario envs
(``--vector-envs`` processes, unpinned); and with ``--evaluate-baseline DIR`` (a checkout of
another commit, e.g. a ``git worktree``), ``benchmarks.evaluate`` with MPPI and HOLO-MPPI on the
paper traffic run end to end from that checkout and from this one, alternately (episodes per minute).

The process is pinned to one core (``--cpu``) and BLAS/OpenMP/torch are limited to one thread
(``torch.set_num_threads(1)`` is called if anything imported torch; neither ``holo_env`` nor this
script does).

Headless rendering: ``GrayscaleObservation`` always draws on an offscreen pygame surface, and we also
pass ``"offscreen_rendering": True``. With ``SDL_VIDEODRIVER=dummy`` highway-env's ``EnvViewer``
disables drawing altogether and the images are all zeros (cheaper than real rendering); the script
checks the images and reports whether they are non-zero.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported

import copy
import datetime
import math
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from agents.cli import option, parse_config
from agents.provenance import REPO_ROOT, cpu_model, git_commit, package_version, pin_to_one_core
from benchmarks.records import write_report

DEFAULT_OUT = REPO_ROOT / "benchmarks" / "results" / "env_speed.md"
PROFILES = ("default", "paper")
GOAL_PAPER_STEPS_PER_S = 600.0  # in every scenario of the paper profile, one core
GOAL_DEFAULT_MEAN_STEPS_PER_S = 1000.0  # averaged over the scenarios of the default profile
# the stock highway-env env each of our scenarios is compared with
STOCK = {"straight": "highway-fast-v0", "merge": "merge-v0", "roundabout": "roundabout-v0",
         "intersection": "intersection-v0"}

STOCK_CONFIG: dict[str, Any] = {
    "observation": {
        "type": "TupleObservation",
        "observation_configs": [
            {"type": "Kinematics"},
            {"type": "GrayscaleObservation", "observation_shape": (80, 80), "stack_size": 1,
             "weights": [0.2989, 0.5870, 0.1140]},
        ],
    },
    "action": {"type": "ContinuousAction"},
    "policy_frequency": 5,
    "offscreen_rendering": True,
}

END_FLAGS = ("arrived", "crashed", "offroad")  # info keys naming why an episode ended, where present


# ---------------------------------------------------------------------------------------- env setup
def patch_stock_lane_change_reward() -> None:
    """Benchmark-only workaround: ``MergeEnv._rewards`` and ``RoundaboutEnv._rewards`` compute
    ``"lane_change_reward": action in [0, 2]``, which raises on a ``ContinuousAction`` array
    ("truth value of an array is ambiguous"). ``action`` is used nowhere else in them, so the patched
    method calls the original with ``action=None`` and sets that term to 0 (there are no discrete
    lane changes under continuous control). Nothing outside this process is affected."""
    from highway_env.envs.merge_env import MergeEnv
    from highway_env.envs.roundabout_env import RoundaboutEnv

    for cls in (MergeEnv, RoundaboutEnv):
        original = cls._rewards
        if getattr(original, "_benchmark_patched", False):
            continue

        def _rewards(self: Any, action: Any, _original: Callable = original) -> dict[str, float]:
            rewards = _original(self, None)
            rewards["lane_change_reward"] = 0.0
            return rewards

        _rewards._benchmark_patched = True  # type: ignore[attr-defined]
        cls._rewards = _rewards  # type: ignore[method-assign]


def make_ours(env_id: str, profile: str = "default") -> gym.Env:
    return gym.make(env_id, traffic_profile=profile)


def make_stock(env_id: str) -> gym.Env:
    return gym.make(env_id, config=copy.deepcopy(STOCK_CONFIG))


def image_ours(obs: Any) -> np.ndarray:
    return obs["image"]


def image_stock(obs: Any) -> np.ndarray:
    return obs[1]


def simulation_substeps(env: gym.Env) -> str:
    """Simulator sub-steps per env step, as ``"<sim Hz> Hz / <substeps>"``."""
    config = getattr(env.unwrapped, "config", None)
    if isinstance(config, dict):  # highway-env
        sim, policy = config["simulation_frequency"], config["policy_frequency"]
        return f"{sim:g} Hz / {sim // policy:g}"
    ours = env.unwrapped.config
    return f"{ours.simulation_frequency:g} Hz / {ours.substeps}"


# ---------------------------------------------------------------------------------------- timing
@dataclass
class Result:
    """Timing of one env: ``rates`` [steps/s] per repeat, plus what the episodes looked like."""

    label: str
    env_id: str
    sim: str
    steps: int
    profile: str = "stock"
    rates: list[float] = field(default_factory=list)
    reset_seconds: float = 0.0
    total_seconds: float = 0.0
    episode_lengths: list[int] = field(default_factory=list)
    end_reasons: Counter[str] = field(default_factory=Counter)
    image_nonzero: bool = True
    image_mean: float = 0.0

    @property
    def median(self) -> float:
        return statistics.median(self.rates)

    @property
    def ms_per_reset(self) -> float:
        return 1000 * self.reset_seconds / len(self.episode_lengths) if self.episode_lengths else 0.0

    @property
    def reset_share(self) -> float:
        return self.reset_seconds / self.total_seconds if self.total_seconds else 0.0


def end_reason(info: dict[str, Any], truncated: bool) -> str:
    for flag in END_FLAGS:
        if info.get(flag):
            return flag
    return "truncated" if truncated else "terminated"


class EnvTimer:
    """One env warmed up (``warmup`` random-action steps, untimed), then timed one repeat at a time:
    ``repeat()`` runs ``steps`` random-action steps (resets included); ``finish()`` closes it and
    returns the ``Result``. The benchmark runs the repeats of all envs in turn, so that a slow phase
    of the machine (this VM's speed drifts by tens of percent over minutes) hits every env alike."""

    def __init__(self, label: str, env_id: str, make: Callable[[], gym.Env], image_of: Callable[[Any], np.ndarray],
                 steps: int, warmup: int, seed: int, profile: str = "stock"):
        self.env = make()
        self.env.action_space.seed(seed)
        self.obs, _ = self.env.reset(seed=seed)
        self.image_of, self.steps = image_of, steps
        self.result = Result(label, env_id, simulation_substeps(self.env), steps, profile)
        self.images = [image_of(self.obs)]
        self.episode_length = 0
        self._run(warmup, record=False)
        self.episode_length = 0

    def _run(self, n: int, record: bool) -> None:
        env, result = self.env, self.result
        actions = [env.action_space.sample() for _ in range(n)]
        reset_seconds = 0.0
        start = time.perf_counter()
        for action in actions:
            self.obs, _, terminated, truncated, info = env.step(action)
            self.episode_length += 1
            if terminated or truncated:
                if record:
                    result.episode_lengths.append(self.episode_length)
                    result.end_reasons[end_reason(info, truncated)] += 1
                self.episode_length = 0
                reset_start = time.perf_counter()
                self.obs, _ = env.reset()
                reset_seconds += time.perf_counter() - reset_start
        elapsed = time.perf_counter() - start
        if record:
            result.rates.append(n / elapsed)
            result.total_seconds += elapsed
            result.reset_seconds += reset_seconds
        self.images.append(self.image_of(self.obs))

    def repeat(self) -> float:
        """One timed repeat; its steps per second."""
        self._run(self.steps, record=True)
        return self.result.rates[-1]

    def finish(self) -> Result:
        self.env.close()
        self.result.image_nonzero = all(bool(np.any(image)) for image in self.images)
        self.result.image_mean = float(np.mean([np.mean(image) for image in self.images]))
        return self.result


def time_traffic(count: int, substeps: int, repeats: int, seed: int) -> tuple[float, float, float]:
    """Traffic sub-steps per second (median of ``repeats``) of ``count`` vehicles on the 4-lane
    Straight (paper profile, no inflow), spread evenly over its first 230 m: batched and per vehicle
    (``FastRoad.BATCH_MIN`` forced each way), and their mean count (vehicles leave at the road's end).
    The ego is taken off the road: only traffic is timed."""
    from holo_env.traffic import PaperTraffic, add_vehicle

    no_inflow = replace(PaperTraffic(), straight=replace(PaperTraffic().straight, inflow_rate=0.0))
    env = gym.make("holo/Straight-PaperTraffic-v0", paper_traffic=no_inflow)
    env.reset(seed=seed)
    while len(env.unwrapped.road.lane_graph.lane_ids) < 4:  # the widest layout, for room
        seed += 1
        env.reset(seed=seed)
    u = env.unwrapped
    road, rng, behaviour = u.road, np.random.default_rng(seed), u.config.paper_traffic.straight.behaviour
    road.vehicles = []
    for i in range(count):
        lane_index = road.lane_graph.lane_ids[i % 4]
        lane = road.network.get_lane(lane_index)
        s = 230.0 * (i // 4 + 0.5 * (i % 2)) / -(-count // 4)
        add_vehicle(road, rng, lane_index, lane, lane.position(s, 0.0), lane.heading_at(s), behaviour, (0.6, 1.0))
    start_state = copy.deepcopy(road.vehicles, memo={id(road): road})
    rates, counts, dt = {0: [], math.inf: []}, [], u.config.simulation_dt
    for _ in range(repeats):
        for batch_min in rates:  # interleaved, so that the machine's drift hits both alike
            road.BATCH_MIN = batch_min
            road.vehicles = copy.deepcopy(start_state, memo={id(road): road})
            start = time.perf_counter()
            for _ in range(substeps):
                road.act()
                road.step(dt)
                counts.append(len(road.vehicles))
            rates[batch_min].append(substeps / (time.perf_counter() - start))
    env.close()
    return statistics.median(rates[0]), statistics.median(rates[math.inf]), float(np.mean(counts))


def time_vector(env_id: str, n_envs: int, steps: int, seed: int) -> tuple[float, float]:
    """Env steps per second of SB3's ``DummyVecEnv`` (1 env) and ``SubprocVecEnv`` (``n_envs``
    processes) on ``env_id``, random actions, auto-reset: the rate a vectorised rollout collects."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    rates = []
    for n, vec_cls in ((1, DummyVecEnv), (n_envs, SubprocVecEnv)):
        vec = make_vec_env(env_id, n_envs=n, seed=seed, vec_env_cls=vec_cls)
        vec.action_space.seed(seed)
        vec.reset()
        actions = [np.stack([vec.action_space.sample() for _ in range(n)]) for _ in range(steps)]
        for a in actions[:20]:  # warm-up (the processes' imports)
            vec.step(a)
        start = time.perf_counter()
        for a in actions:
            vec.step(a)
        rates.append(n * steps / (time.perf_counter() - start))
        vec.close()
    return rates[0], rates[1]


# MPPI and HOLO-MPPI ("ours", the no-oracle prediction) on the paper traffic, as Table I's report runs them
EVALUATE_ARGS = ("--methods", "MPPI", "HOLO-MPPI", "--prior", "models/prior_dagger.zip", "--world-model",
                 "models/world_model.pt", "--setup", "ours", "--traffic-profile", "paper", "--set",
                 "cost.neighbour_prediction=lanes")


def time_evaluate(tree: Path, episodes: int, workers: int) -> float:
    """Wall-clock seconds of ``python -m benchmarks.evaluate`` (``EVALUATE_ARGS``, ``episodes`` per
    scenario, ``workers`` processes) run from the checkout ``tree``, its run folder thrown away."""
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, "-m", "benchmarks.evaluate", *EVALUATE_ARGS, "--episodes", str(episodes),
                   "--workers", str(workers), "--out", str(Path(out) / "run")]
        start = time.perf_counter()
        done = subprocess.run(command, cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)},
                              capture_output=True, text=True)
        seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"benchmarks.evaluate failed in {tree}:\n{done.stderr[-3000:]}")
    return seconds


# ---------------------------------------------------------------------------------------- report
def machine_info(cpu: int | None) -> list[str]:
    import pygame

    pygame.display.init()
    driver = pygame.display.get_driver()
    affinity = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return [
        f"CPU: {cpu_model()}; {os.cpu_count()} logical cores; pinned to core {cpu} "
        f"(process affinity {affinity})",
        f"Python {platform.python_version()} on {platform.platform()}",
        "highway-env {}, gymnasium {}, numpy {}, pygame {} (SDL video driver {!r}, SDL_VIDEODRIVER={!r})".format(
            package_version("highway-env"), package_version("gymnasium"), np.__version__,
            pygame.version.ver, driver, os.environ.get("SDL_VIDEODRIVER")),
    ]


def reset_text(result: Result) -> str:
    if not result.episode_lengths:
        return "-"
    return f"{100 * result.reset_share:.0f}% ({result.ms_per_reset:.1f} ms)"


def episodes_text(result: Result) -> str:
    if not result.episode_lengths:
        return "0 (none ended)"
    reasons = ", ".join(f"{name} {count}" for name, count in result.end_reasons.most_common())
    return f"{len(result.episode_lengths)}, mean len {np.mean(result.episode_lengths):.1f} ({reasons})"


def render_report(ours: list[Result], stock: list[Result], header: list[str], traffic: list[tuple[int, float, float, float]],
                  vector: list[tuple[str, float, float]], vector_envs: int, evaluate: dict | None = None) -> str:
    lines = ["# Env speed: holo_env vs. stock highway-env (one core, random actions)", ""]
    lines += [f"- {item}" for item in header]
    lines += ["", f"Goals: >= {GOAL_PAPER_STEPS_PER_S:.0f} steps/s in every scenario on the paper profile, "
              f">= {GOAL_DEFAULT_MEAN_STEPS_PER_S:,.0f} steps/s mean on the default profile, one core.", ""]
    lines += ["## Per env", "",
              "| scenario | profile | env | sim Hz / sub-steps | steps x repeats | steps/s (median) | min - max "
              "| resets: share of time (ms each) | episodes ended | image non-zero (mean px) |",
              "|---|---|---|---|---|---:|---:|---:|---|---|"]
    for r in ours + stock:
        lines.append(f"| {r.label} | {r.profile} | `{r.env_id}` | {r.sim} | {r.steps} x {len(r.rates)} | {r.median:.0f} "
                     f"| {min(r.rates):.0f} - {max(r.rates):.0f} | {reset_text(r)} "
                     f"| {episodes_text(r)} | {'yes' if r.image_nonzero else 'NO'} ({r.image_mean:.0f}) |")

    stock_by_label = {r.label: r for r in stock}
    lines += ["", "## Ours vs. stock", "", "| scenario | " + " | ".join(f"{p} steps/s" for p in PROFILES)
              + " | stock steps/s | " + " | ".join(f"{p} / stock" for p in PROFILES) + " |",
              "|---|" + "---:|" * (2 * len(PROFILES) + 1)]
    by_key = {(r.label, r.profile): r for r in ours}
    for label in dict.fromkeys(r.label for r in ours):
        rates = [by_key[(label, p)].median if (label, p) in by_key else math.nan for p in PROFILES]
        s = stock_by_label.get(label)
        ratios = [f"{rate / s.median:.1f}x" if s else "-" for rate in rates]
        lines.append(f"| {label} | " + " | ".join(f"{rate:.0f}" for rate in rates)
                     + f" | {f'{s.median:.0f}' if s else '-'} | " + " | ".join(ratios) + " |")
    paper = [r.median for r in ours if r.profile == "paper"]
    default = [r.median for r in ours if r.profile == "default"]
    lines += [""]
    if paper:
        lines.append(f"- Paper profile, slowest scenario: **{min(paper):.0f} steps/s** (goal >= "
                     f"{GOAL_PAPER_STEPS_PER_S:.0f} in every one: **{'met' if min(paper) >= GOAL_PAPER_STEPS_PER_S else 'not met'}**)")
    if default:
        mean = statistics.fmean(default)
        lines.append(f"- Default profile, mean: **{mean:.0f} steps/s** (goal >= {GOAL_DEFAULT_MEAN_STEPS_PER_S:,.0f}: "
                     f"**{'met' if mean >= GOAL_DEFAULT_MEAN_STEPS_PER_S else 'not met'}**)")
    if traffic:
        lines += ["", "## Traffic alone against its vehicle count", "",
                  "The traffic sub-step (`FastRoad.act` + `FastRoad.step`, 1/15 s) of N vehicles on the 4-lane "
                  "Straight of the paper profile (no inflow, no ego), spread evenly over its first 230 m; the "
                  "mean count over the timed sub-steps (vehicles leave at the road's end).", "",
                  "Compiled: the road's sub-step (`holo_env.traffic_step`, `holo_env.traffic_kernels`); per "
                  "vehicle: `TrafficVehicle`'s methods (highway-env's, in scalar math), the reference the tests "
                  "hold it to (`FastRoad.BATCH_MIN` forced past the count).", "",
                  "| vehicles | mean count | compiled sub-steps/s (median) | µs per vehicle and sub-step | per vehicle "
                  "sub-steps/s | compiled / per vehicle |", "|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {n} | {mean:.1f} | {rate:.0f} | {1e6 / rate / mean:.0f} | {scalar:.0f} | {rate / scalar:.2f}x |"
                  for n, rate, scalar, mean in traffic]
    if vector:
        lines += ["", f"## Vectorised: SB3 `SubprocVecEnv` ({vector_envs} processes)", "",
                  "Env steps per second summed over the envs (random actions, auto-reset), the process unpinned.", "",
                  f"| env | `DummyVecEnv`, 1 env | `SubprocVecEnv`, {vector_envs} envs | ratio |", "|---|---:|---:|---:|"]
        lines += [f"| `{env_id}` | {one:.0f} | {many:.0f} | {many / one:.2f}x |" for env_id, one, many in vector]

    if evaluate:
        episodes = 2 * 4 * evaluate["episodes"]  # two methods, four scenarios
        lines += ["", "## End to end: `benchmarks.evaluate` on the paper traffic", "",
                  f"`python -m benchmarks.evaluate {' '.join(EVALUATE_ARGS)} --episodes {evaluate['episodes']} "
                  f"--workers {evaluate['workers']}` ({episodes} episodes), from a checkout of `{evaluate['commit']}` "
                  f"and from this one, alternately, {len(evaluate['ours'])} times each; wall-clock, every core.", "",
                  "| checkout | runs (s) | episodes / min (median) |", "|---|---|---:|"]
        for name, key in ((f"`{evaluate['commit']}` (before)", "baseline"), ("this one", "ours")):
            runs = evaluate[key]
            lines.append(f"| {name} | {', '.join(f'{s:.0f}' for s in runs)} | {60 * episodes / statistics.median(runs):.1f} |")
        ratio = statistics.median(evaluate["baseline"]) / statistics.median(evaluate["ours"])
        lines += ["", f"- Speed-up: **{ratio:.2f}x** (goal >= 1.5x: **{'met' if ratio >= 1.5 else 'not met'}**)"]
    lines += ["", "## Notes", "",
              "- Timed: N `env.step` calls with actions pre-drawn from `env.action_space.sample()`, plus an "
              "`env.reset()` whenever an episode ends (\"reset share\" = fraction of the time spent in "
              "those resets, and the mean cost of one). Median over repeats after an untimed warm-up; one env instance per row; "
              "the repeats run in turn over all envs (each repeat of every env, then the next), so that a slow phase "
              "of the machine hits every env alike.",
              "- Stock config: `TupleObservation(Kinematics (its defaults: 5 vehicles x 5 features), GrayscaleObservation 80x80, stack 1)`, "
              "`ContinuousAction`, `policy_frequency` 5, `offscreen_rendering` True, `simulation_frequency` "
              "left at the env default (15 Hz; `highway-fast-v0` defaults to 5 Hz). Env ids the v0 ones "
              "our users train on; gymnasium notes newer versions of `merge`, `roundabout` (v1) and `intersection` (v1/v2).",
              "- `merge-v0` and `roundabout-v0` crash under `ContinuousAction` (`action in [0, 2]` in "
              "`_rewards`); the benchmark patches `_rewards` in-process to set `lane_change_reward` to 0.",
              "- \"image non-zero\": every image checked (after reset, after warm-up, after each repeat) has a "
              "non-zero pixel. With `SDL_VIDEODRIVER=dummy` highway-env skips drawing and its images are "
              "all zeros, which makes the stock envs look cheaper than they are."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------- main
@dataclass(frozen=True)
class EnvSpeedOptions:
    """The command line of ``benchmarks.env_speed``."""

    steps: int = option(1000, low=1, high=10**7)  # timed steps per repeat for our envs
    stock_steps: int = option(300, low=1, high=10**7)  # timed steps per repeat for stock envs
    repeats: int = option(5, low=1, high=10**4)  # timed repeats per env (median reported)
    warmup: int = option(20, low=0, high=10**7)  # untimed steps before the first repeat
    seed: int = 0  # the seed of every env's reset
    cpu: int | None = None  # core to pin the process to (default: the first core it may run on)
    no_stock: bool = False  # time our envs only
    profiles: tuple[str, ...] = option(PROFILES, choices=PROFILES)  # the traffic profiles of our envs
    vehicles: tuple[int, ...] = option((1, 3, 6, 10, 20, 40, 80), low=1, high=1000)  # traffic counts timed alone (none: skip)
    traffic_substeps: int = option(45, low=1, high=10**6)  # timed traffic sub-steps per repeat (3 s at 15 Hz)
    vector_envs: int = option(2, low=0, high=64)  # SubprocVecEnv processes (0: skip the vectorised rows)
    vector_steps: int = option(1000, low=1, high=10**7)  # timed vectorised steps
    evaluate_baseline: Path | None = None  # a checkout of the commit to time benchmarks.evaluate against (none: skip)
    evaluate_episodes: int = option(10, low=1, high=1000)  # per scenario, for the end-to-end timing
    evaluate_repeats: int = option(2, low=1, high=100)  # runs of each checkout, alternating
    evaluate_workers: int = option(2, low=1, high=64)  # benchmarks.evaluate --workers
    out: Path = DEFAULT_OUT  # markdown report to write


def parse_args(argv: Sequence[str] | None = None) -> EnvSpeedOptions:
    return parse_config(EnvSpeedOptions, argv, __doc__, prog="python -m benchmarks.env_speed")[0]


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    command = shlex.join(["python", "-m", "benchmarks.env_speed", *(sys.argv[1:] if argv is None else argv)])
    core = pin_to_one_core(args.cpu)

    import highway_env  # noqa: F401  (registers the stock envs)

    import holo_env  # noqa: F401  (registers our env IDs)

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    patch_stock_lane_change_reward()
    # gym.make warns that merge-v0 / roundabout-v0 / intersection-v0 have newer versions; the older
    # ids are the ones compared here on purpose.
    warnings.filterwarnings("ignore", message=r".*is out of date\. You should consider upgrading")

    if os.environ.get("SDL_VIDEODRIVER") == "dummy":
        print("warning: SDL_VIDEODRIVER=dummy: highway-env will not draw, stock images will be all zeros",
              file=sys.stderr)
    header = [f"Command: `{command}`", f"Commit: `{git_commit()}`",
              f"Date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
              *machine_info(core)]

    jobs = [(label, env_id, profile) for profile in args.profiles for label, env_id in holo_env.SCENARIO_ENV_IDS.items()]
    if not args.no_stock:
        jobs += [(label, stock_id, "stock") for label, stock_id in STOCK.items()]
    timers = [EnvTimer(label, env_id, (lambda env_id=env_id: make_stock(env_id)) if profile == "stock"
                       else (lambda env_id=env_id, profile=profile: make_ours(env_id, profile)),
                       image_stock if profile == "stock" else image_ours,
                       args.stock_steps if profile == "stock" else args.steps, args.warmup, args.seed, profile)
              for label, env_id, profile in tqdm(jobs, desc="making envs", unit="env", file=sys.stderr)]
    with tqdm(total=len(jobs) * args.repeats, desc="env speed", unit="repeat", file=sys.stderr) as bar:
        for _ in range(args.repeats):  # in turn: each repeat of every env, then the next
            for (_, env_id, _), timer in zip(jobs, timers):
                bar.set_postfix_str(f"{env_id}: {timer.repeat():.0f} steps/s")
                bar.update()
    results = [timer.finish() for timer in timers]
    ours = [r for r in results if r.profile != "stock"]
    stock = [r for r in results if r.profile == "stock"]
    traffic = [(n, *time_traffic(n, args.traffic_substeps, args.repeats, args.seed)) for n in args.vehicles]
    vector = []
    if args.vector_envs:
        if hasattr(os, "sched_setaffinity"):  # the vectorised runs use every core
            os.sched_setaffinity(0, range(os.cpu_count() or 1))
        vector = [(env_id, *time_vector(env_id, args.vector_envs, args.vector_steps, args.seed))
                  for env_id in ("holo/MultiScenario-v0", "holo/MultiScenario-PaperTraffic-v0")]

    evaluate = None
    if args.evaluate_baseline is not None:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, range(os.cpu_count() or 1))
        baseline = args.evaluate_baseline.resolve()
        evaluate = {"episodes": args.evaluate_episodes, "workers": args.evaluate_workers, "baseline": [], "ours": [],
                    "commit": git_commit(baseline)}
        for _ in tqdm(range(args.evaluate_repeats), desc="benchmarks.evaluate", unit="pair", file=sys.stderr):
            for key, tree in (("baseline", baseline), ("ours", REPO_ROOT)):
                evaluate[key].append(time_evaluate(tree, args.evaluate_episodes, args.evaluate_workers))

    report = render_report(ours, stock, header, traffic, vector, args.vector_envs, evaluate)
    write_report(report, args.out)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
