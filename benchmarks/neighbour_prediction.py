"""How well the planner's neighbour prediction foresees the traffic: ``python -m benchmarks.neighbour_prediction``.

For every other vehicle at every step of vanilla-MPPI episodes (the paper's cost), the position
each model of ``holo_env.prediction`` predicts ``--steps`` control steps ahead (8 x 0.2 s: the
planner's horizon) against where the simulator then put it. Models: the paper's constant velocity
in the world frame and ours along the vehicle's route at constant speed (its first hypothesis;
the braking one is a bound, not a guess, and is not scored). Median, mean, 90th and 99th
percentile of the error [m] per scenario.
"""

from __future__ import annotations

import argparse
import shlex
import sys

import gymnasium as gym
import numpy as np

import holo_env
from agents.planning.mppi_policy import MPPIPolicy
from agents.provenance import cpu_model, git_commit
from holo_env.limits import LIMITS
from holo_env.prediction import predict_paths

MODELS = ("constant_velocity", "route")


def prediction_errors(scenario: str, episodes: int, steps: int, dt: float) -> dict[str, np.ndarray]:
    """``{model: errors (P,)}`` [m] over the vehicle-steps of ``episodes`` vanilla-MPPI episodes (seeds 0..)."""
    env = gym.make(f"holo/{scenario.capitalize()}-v0")
    u = env.unwrapped
    planner = MPPIPolicy(None, env)
    times = dt * np.arange(1, steps + 1)
    errors = {model: [] for model in MODELS}
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        history, done = [], False  # per step: ({vehicle: position now}, {vehicle: {model: predicted}})
        while not done:
            others = [v for v in u._others() if hasattr(v, "target_lane_index")]
            predicted = {model: predict_paths(others, times, model)[-1, :, 0, :2] for model in MODELS}
            history.append(({v: v.position.copy() for v in others},
                            {v: {m: predicted[m][i] for m in MODELS} for i, v in enumerate(others)}))
            obs, _, terminated, truncated, _ = env.step(planner.predict(obs)[0])
            done = terminated or truncated
        for step, (_, guesses) in enumerate(history[:-steps]):
            actual = history[step + steps][0]
            for vehicle, guess in guesses.items():
                if vehicle in actual:  # still on the road (vehicles leave at the map's ends)
                    for model in MODELS:
                        errors[model].append(np.linalg.norm(guess[model] - actual[vehicle]))
    env.close()
    return {model: np.asarray(e) for model, e in errors.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=4, help="per scenario")
    parser.add_argument("--steps", type=int, default=8, help="how far ahead, in control steps")
    args = parser.parse_args(argv)
    dt = LIMITS.control_period
    print(f"`python -m benchmarks.neighbour_prediction {shlex.join(sys.argv[1:] if argv is None else argv)}` "
          f"at commit `{git_commit()}` on {cpu_model()}: the error of each model's position "
          f"{args.steps * dt:.1f} s ahead [m], over every vehicle-step of {args.episodes} vanilla-MPPI episodes.\n")
    print("| scenario | model | vehicle-steps | median | mean | p90 | p99 |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for scenario in args.scenarios:
        for model, e in prediction_errors(scenario, args.episodes, args.steps, dt).items():
            print(f"| {scenario} | {model} | {len(e)} | {np.median(e):.2f} | {e.mean():.2f} | "
                  f"{np.percentile(e, 90):.2f} | {np.percentile(e, 99):.2f} |", flush=True)


if __name__ == "__main__":
    main()
