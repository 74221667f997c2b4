"""Env throughput on one CPU core: ``holo_env`` vs. stock highway-env, run as ``python -m benchmarks.env_speed``.

What is measured: environment steps per second of wall-clock time for a loop of N ``env.step`` calls
with uniformly random low-level actions (``env.action_space.sample()``, drawn before the clock
starts), calling ``env.reset()`` whenever an episode is terminated or truncated. Resets are inside
the timed loop, so the figure is what a training loop collecting random-policy experience would see.
Each env is made with ``gym.make`` (so both sides carry the same Gymnasium wrappers), reset with
``--seed``, stepped ``--warmup`` times untimed, then timed ``--repeats`` times; the reported figure
is the median of the repeats (the machine is noisy).

Envs:

1. ours: ``holo/{Straight,Merge,Roundabout,Intersection}-v0`` with the full ``Dict`` observation
   (kinematics 10x7, 1x80x80 uint8 bird's-eye image, goal) and the ``Box(2)`` ``[a, delta]`` action.
   One env step holds the action for 0.2 s over ``EnvConfig.simulation_frequency / policy_frequency``
   substeps of ego and traffic (15 Hz: 3, as highway-env's own default).
2. stock highway-env ``highway-fast-v0``, ``merge-v0``, ``roundabout-v0``, ``intersection-v0``
   configured as close to ours as it allows: ``TupleObservation`` of ``Kinematics`` (its defaults) and
   an 80x80 ``GrayscaleObservation`` (stack 1, ITU-R 601 weights; it renders with pygame),
   ``ContinuousAction``, ``policy_frequency`` 5. ``simulation_frequency`` is left at each env's
   default (15 Hz, but 5 Hz for ``highway-fast-v0``), so one env step is 3 simulator sub-steps
   (1 for ``highway-fast-v0``); the table lists it.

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
import platform
import shlex
import statistics
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from agents.cli import option, parse_config
from agents.provenance import REPO_ROOT, cpu_model, git_commit, package_version, pin_to_one_core

DEFAULT_OUT = REPO_ROOT / "benchmarks" / "results" / "env_speed.md"
REQUIRED_STEPS_PER_S = 300.0  # in every scenario, one core
GOAL_MEAN_STEPS_PER_S = 1000.0  # averaged over the four scenarios

# (scenario, our env id, the stock highway-env env it is compared with)
PAIRS: tuple[tuple[str, str, str], ...] = (
    ("straight", "holo/Straight-v0", "highway-fast-v0"),
    ("merge", "holo/Merge-v0", "merge-v0"),
    ("roundabout", "holo/Roundabout-v0", "roundabout-v0"),
    ("intersection", "holo/Intersection-v0", "intersection-v0"),
)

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


def make_ours(env_id: str) -> gym.Env:
    return gym.make(env_id)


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


def time_env(label: str, env_id: str, make: Callable[[str], gym.Env], image_of: Callable[[Any], np.ndarray],
             steps: int, repeats: int, warmup: int, seed: int, bar: tqdm) -> Result:
    """Warm up, then time ``repeats`` loops of ``steps`` random-action steps (resets included)."""
    env = make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    result = Result(label, env_id, simulation_substeps(env), steps)
    images = [image_of(obs)]
    episode_length = 0

    def run(n: int, record: bool) -> None:
        nonlocal obs, episode_length
        actions = [env.action_space.sample() for _ in range(n)]
        reset_seconds = 0.0
        start = time.perf_counter()
        for action in actions:
            obs, _, terminated, truncated, info = env.step(action)
            episode_length += 1
            if terminated or truncated:
                if record:
                    result.episode_lengths.append(episode_length)
                    result.end_reasons[end_reason(info, truncated)] += 1
                episode_length = 0
                reset_start = time.perf_counter()
                obs, _ = env.reset()
                reset_seconds += time.perf_counter() - reset_start
        elapsed = time.perf_counter() - start
        if record:
            result.rates.append(n / elapsed)
            result.total_seconds += elapsed
            result.reset_seconds += reset_seconds
        images.append(image_of(obs))

    run(warmup, record=False)
    episode_length = 0
    for _ in range(repeats):
        run(steps, record=True)
        bar.set_postfix_str(f"{env_id}: {result.rates[-1]:.0f} steps/s")
        bar.update()
    env.close()
    result.image_nonzero = all(bool(np.any(image)) for image in images)
    result.image_mean = float(np.mean([np.mean(image) for image in images]))
    return result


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


def render_report(ours: list[Result], stock: list[Result], header: list[str]) -> str:
    lines = ["# Env speed: holo_env vs. stock highway-env (one core, random actions)", ""]
    lines += [f"- {item}" for item in header]
    lines += ["", "Targets: **required** >= 300 steps/s in every scenario on one core; "
              "**goal** 1,000 steps/s averaged over the four scenarios.", ""]

    lines += ["## Per env", "",
              "| scenario | env | sim Hz / sub-steps | steps x repeats | steps/s (median) | min - max "
              "| resets: share of time (ms each) | episodes ended | image non-zero (mean px) |",
              "|---|---|---|---|---:|---:|---:|---|---|"]
    for r in ours + stock:
        lines.append(f"| {r.label} | `{r.env_id}` | {r.sim} | {r.steps} x {len(r.rates)} | {r.median:.0f} "
                     f"| {min(r.rates):.0f} - {max(r.rates):.0f} | {reset_text(r)} "
                     f"| {episodes_text(r)} | {'yes' if r.image_nonzero else 'NO'} ({r.image_mean:.0f}) |")

    lines += ["", "## Ours vs. stock", "",
              "| scenario | ours steps/s | stock steps/s | ours / stock | ours >= 300 |",
              "|---|---:|---:|---:|---|"]
    stock_by_label = {r.label: r for r in stock}
    for r in ours:
        s = stock_by_label.get(r.label)
        stock_cells = f"{s.median:.0f} | {r.median / s.median:.1f}x" if s else "- | -"
        lines.append(f"| {r.label} | {r.median:.0f} | {stock_cells} "
                     f"| {'yes' if r.median >= REQUIRED_STEPS_PER_S else 'NO'} |")
    mean = statistics.fmean(r.median for r in ours)
    harmonic = statistics.harmonic_mean([r.median for r in ours])
    lines += ["", f"Mean over the four scenarios (ours): **{mean:.0f} steps/s** (harmonic mean, i.e. equal "
              f"steps per scenario: {harmonic:.0f})."]
    required_met = all(r.median >= REQUIRED_STEPS_PER_S for r in ours)
    lines += [f"- Required (>= {REQUIRED_STEPS_PER_S:.0f} steps/s in every scenario): "
              f"**{'met' if required_met else 'NOT met'}**",
              f"- Goal ({GOAL_MEAN_STEPS_PER_S:,.0f} steps/s mean): "
              f"**{'met' if mean >= GOAL_MEAN_STEPS_PER_S else 'not met'}**"]

    lines += ["", "## Notes", "",
              "- Timed: N `env.step` calls with actions pre-drawn from `env.action_space.sample()`, plus an "
              "`env.reset()` whenever an episode ends (\"reset share\" = fraction of the time spent in "
              "those resets, and the mean cost of one). Median over repeats after an untimed warm-up; one env instance per row.",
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

    steps: int = option(2000, low=1, high=10**7)  # timed steps per repeat for our envs
    stock_steps: int = option(300, low=1, high=10**7)  # timed steps per repeat for stock envs
    repeats: int = option(5, low=1, high=10**4)  # timed repeats per env (median reported)
    warmup: int = option(20, low=0, high=10**7)  # untimed steps before the first repeat
    seed: int = 0  # the seed of every env's reset
    cpu: int | None = None  # core to pin the process to (default: the first core it may run on)
    no_stock: bool = False  # time our envs only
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

    jobs = [(label, ours_id, True) for label, ours_id, _ in PAIRS]
    if not args.no_stock:
        jobs += [(label, stock_id, False) for label, _, stock_id in PAIRS]
    ours: list[Result] = []
    stock: list[Result] = []
    with tqdm(total=len(jobs) * args.repeats, desc="env speed", unit="repeat", file=sys.stderr) as bar:
        for label, env_id, is_ours in jobs:
            result = time_env(label, env_id, make_ours if is_ours else make_stock,
                              image_ours if is_ours else image_stock, args.steps if is_ours else args.stock_steps,
                              args.repeats, args.warmup, args.seed, bar)
            (ours if is_ours else stock).append(result)

    report = render_report(ours, stock, header)
    print(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
