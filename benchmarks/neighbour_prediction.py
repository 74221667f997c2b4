"""How well the planner's neighbour prediction foresees the traffic: ``python -m benchmarks.neighbour_prediction``.

For every other vehicle at every step of vanilla-MPPI episodes (the paper's cost), the position
each model of ``holo_env.prediction`` predicts ``--steps`` control steps ahead (8 x 0.2 s: the
planner's horizon) against where the simulator then put it. Models: the paper's constant velocity
in the world frame; ours along the lane graph from the observed pose (``lanes``), scored twice: its
first hypothesis (the lane the pose fits best, the first branch) and the closest of its hypotheses
(what a perfect choice among them, an intent model's ceiling, would give); and the privileged route
oracle (the vehicle's route read from the simulator). The braking hypotheses are a bound, not a
guess, and are not scored. Median, mean, 90th and 99th percentile of the error [m] per scenario,
and the mean number of kept-speed hypotheses per vehicle.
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
from holo_env.prediction import lane_paths, predict_paths

MODELS = ("constant_velocity", "lanes, first", "lanes, closest", "privileged_route")


def prediction_errors(scenario: str, episodes: int, steps: int, dt: float,
                      profile: str = "default") -> tuple[dict[str, np.ndarray], float]:
    """``{model: errors (P,)}`` [m] over the vehicle-steps of ``episodes`` vanilla-MPPI episodes (seeds 0..),
    and the mean number of lane hypotheses per vehicle."""
    env = gym.make(f"holo/{scenario.capitalize()}-v0", traffic_profile=profile)
    u = env.unwrapped
    planner = MPPIPolicy(None, env)
    times = dt * np.arange(1, steps + 1)
    errors = {model: [] for model in MODELS}
    hypotheses = []
    for seed in range(episodes):
        obs, _ = env.reset(seed=seed)
        history, done = [], False  # per step: ({vehicle: position now}, {vehicle: {model: predicted}})
        while not done:
            others = [v for v in u._others() if hasattr(v, "target_lane_index")]
            states = np.array([[*v.position, v.heading, v.speed] for v in others]).reshape(-1, 4)
            lanes = lane_paths(u.lane_graph, states, times)[-1, :, :, :2]  # (M, G, 2), a vehicle's first repeated
            hypotheses += [len(np.unique(g.round(6), axis=0)) for g in lanes]
            predicted = {"constant_velocity": predict_paths(others, times, "constant_velocity")[-1, :, 0, :2],
                         "lanes, first": lanes[:, 0], "lanes, closest": lanes,
                         "privileged_route": predict_paths(others, times, "route")[-1, :, 0, :2]}
            history.append(({v: v.position.copy() for v in others},
                            {v: {m: predicted[m][i] for m in MODELS} for i, v in enumerate(others)}))
            obs, _, terminated, truncated, _ = env.step(planner.predict(obs)[0])
            done = terminated or truncated
        for step, (_, guesses) in enumerate(history[:-steps]):
            actual = history[step + steps][0]
            for vehicle, guess in guesses.items():
                if vehicle in actual:  # still on the road (vehicles leave at the map's ends)
                    for model in MODELS:
                        errors[model].append(np.linalg.norm(guess[model] - actual[vehicle], axis=-1).min())
    env.close()
    return {model: np.asarray(e) for model, e in errors.items()}, float(np.mean(hypotheses))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=4, help="per scenario")
    parser.add_argument("--steps", type=int, default=8, help="how far ahead, in control steps")
    parser.add_argument("--traffic-profiles", nargs="+", default=list(holo_env.TRAFFIC_PROFILES),
                        choices=holo_env.TRAFFIC_PROFILES)
    args = parser.parse_args(argv)
    dt = LIMITS.control_period
    print(f"`python -m benchmarks.neighbour_prediction {shlex.join(sys.argv[1:] if argv is None else argv)}` "
          f"at commit `{git_commit()}` on {cpu_model()}: the error of each model's position "
          f"{args.steps * dt:.1f} s ahead [m], over every vehicle-step of {args.episodes} vanilla-MPPI episodes.\n")
    print("| profile | scenario | model | vehicle-steps | median | mean | p90 | p99 |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    counts = []
    for profile in args.traffic_profiles:
        for scenario in args.scenarios:
            errors, hypotheses = prediction_errors(scenario, args.episodes, args.steps, dt, profile)
            counts.append(f"{profile} {scenario} {hypotheses:.2f}")
            for model, e in errors.items():
                print(f"| {profile} | {scenario} | {model} | {len(e)} | {np.median(e):.2f} | {e.mean():.2f} | "
                      f"{np.percentile(e, 90):.2f} | {np.percentile(e, 99):.2f} |", flush=True)
    print("\nLane hypotheses per vehicle (kept speed), mean: " + "; ".join(counts) + ".")


if __name__ == "__main__":
    main()
