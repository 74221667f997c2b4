"""How well the planner's neighbour prediction foresees the traffic: ``python -m studies.neighbour_prediction``.

``--closed-loop DIR`` tabulates what each prediction is worth to the planners instead: the
``benchmarks.evaluate`` runs ``DIR/{profile}_{cv,lanes,route}`` (setup "ours" with
``cost.neighbour_prediction`` set to each model, the seed-0 prior and MPPI sampler seed 0), success per
method and profile, and the paired differences with their 95% bootstrap intervals
(``benchmarks.compare.method_difference``).

For every other vehicle at every step of vanilla-MPPI episodes (the paper's cost), the position
each model of ``holo_env.prediction`` predicts ``--steps`` control steps ahead (8 x 0.2 s: the
planner's horizon) against where the simulator then put it. Models: the paper's constant velocity
in the world frame; ours along the lane graph from the observed pose (``lanes``), scored twice: its
first hypothesis (the lane the pose fits best, the first branch) and the closest of its hypotheses
(what a perfect choice among them, an intent model's ceiling, would give); and the privileged route
oracle (the vehicle's route read from the simulator). The braking hypotheses are a bound, not a
guess, and are not scored. Median, mean, 90th and 99th percentile of the error [m] per scenario,
and the mean number of kept-speed hypotheses per vehicle.

``--branch-choice`` asks whether what a car observes picks the branch a vehicle will take, i.e.
whether an intent model could drop or weigh the lane hypotheses: over every vehicle-step with two
or more distinct hypotheses, a conditional logit on each hypothesis' features from the observed
pose and the last step's heading change (``branch_features``), fitted by maximum likelihood on
training seeds and scored on held-out seeds (accuracy of its most likely branch and mean
log-likelihood of the branch taken: the hypothesis closest to where the vehicle was 1.6 s later),
against the first hypothesis, the uniform choice and the privileged route oracle's pick.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import holo_env
from agents.planning.mppi_policy import MPPIPolicy
from agents.provenance import cpu_model, git_commit
from benchmarks.compare import method_difference
from benchmarks.records import read_log
from holo_env.limits import LIMITS
from holo_env.geometry import wrap_to_pi
from holo_env.prediction import SAME_PATH, lane_paths, predict_paths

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


BRANCH_FEATURES = ("gap to the observed turn, 0.6 s", "heading gap, 0.6 s", "left turn", "right turn")


def branch_features(state: np.ndarray, rate: float, paths: np.ndarray, times: np.ndarray) -> np.ndarray:
    """``(G, 4)`` features of one vehicle's ``paths`` ``(T, G, 3)`` (``BRANCH_FEATURES``): how far each
    hypothesis is, 0.6 s ahead, from the vehicle kept at its observed speed and turn rate ``rate``
    [rad/s] (the last step's heading change: a short history), in position [m] and heading [rad],
    and how much it turns left and right over the horizon [rad]."""
    k = int(np.searchsorted(times, 0.6 - 1e-9))
    t = times[k]
    psi, v = state[2] + rate * t, state[3]
    if abs(rate) < 1e-6:
        ahead = state[:2] + v * t * np.array([math.cos(state[2]), math.sin(state[2])])
    else:
        ahead = state[:2] + v / rate * np.array([math.sin(psi) - math.sin(state[2]), math.cos(state[2]) - math.cos(psi)])
    turn = wrap_to_pi(paths[-1, :, 2] - state[2])
    return np.stack([np.linalg.norm(paths[k, :, :2] - ahead, axis=-1), np.abs(wrap_to_pi(paths[k, :, 2] - psi)),
                     np.maximum(turn, 0.0), np.maximum(-turn, 0.0)], -1)


def branch_samples(scenario: str, seeds, steps: int, dt: float, profile: str) -> list[tuple[np.ndarray, int, int]]:
    """``[(features (G, 4), branch taken, the route oracle's branch)]`` over the vehicle-steps with
    G >= 2 distinct kept-speed hypotheses of the episodes ``seeds`` (the ego holds IDLE: the others'
    choices are what is scored)."""
    env = gym.make(f"holo/{scenario.capitalize()}-v0", traffic_profile=profile, action_type="high")
    u = env.unwrapped
    times = dt * np.arange(1, steps + 1)
    samples = []
    for seed in seeds:
        env.reset(seed=seed)
        history, done = [], False
        while not done:
            others = [v for v in u._others() if hasattr(v, "target_lane_index")]
            states = np.array([[*v.position, v.heading, v.speed] for v in others]).reshape(-1, 4)
            before = history[-1][0] if history else {}
            rates = [float(wrap_to_pi(v.heading - before[v][2])) / dt if v in before else 0.0 for v in others]
            oracle = predict_paths(others, times, "route")[-1, :, 0, :2]
            history.append(({v: np.array([*v.position, v.heading]) for v in others}, others, states, rates,
                            lane_paths(u.lane_graph, states, times), oracle))
            _, _, terminated, truncated, _ = env.step(1)
            done = terminated or truncated
        for step, (_, others, states, rates, paths, oracle) in enumerate(history[:-steps]):
            later = history[step + steps][0]
            for i, vehicle in enumerate(others):
                distinct = [0]
                for g in range(1, paths.shape[2]):
                    if all(np.abs(paths[:, i, g, :2] - paths[:, i, j, :2]).max() > SAME_PATH for j in distinct):
                        distinct.append(g)
                if vehicle not in later or len(distinct) < 2:
                    continue
                ends = paths[-1, i, distinct, :2]
                samples.append((branch_features(states[i], rates[i], paths[:, i, distinct], times),
                                int(np.linalg.norm(ends - later[vehicle][:2], axis=-1).argmin()),
                                int(np.linalg.norm(ends - oracle[i], axis=-1).argmin())))
    env.close()
    return samples


def fit_branch_logit(samples) -> np.ndarray:
    """``(4,)`` weights of the conditional logit ``P(branch g) = softmax_g(features_g . w)``, maximum
    likelihood (L-BFGS)."""
    x = [torch.as_tensor(f, dtype=torch.float64) for f, _, _ in samples]
    weights = torch.zeros(len(BRANCH_FEATURES), dtype=torch.float64, requires_grad=True)
    solver = torch.optim.LBFGS([weights], max_iter=200, line_search_fn="strong_wolfe")

    def loss():
        solver.zero_grad()
        value = -sum(torch.log_softmax(f @ weights, 0)[taken] for f, (_, taken, _) in zip(x, samples)) / len(x)
        value.backward()
        return value
    solver.step(loss)
    return weights.detach().numpy()


def branch_choice(scenarios, profile: str, train: range, test: range, steps: int, dt: float) -> None:
    """Print the branch-choice table of ``--branch-choice`` (the module docstring)."""
    fitted = {s: branch_samples(s, train, steps, dt, profile) for s in scenarios}
    weights = fit_branch_logit([x for s in scenarios for x in fitted[s]])
    print(f"\nBranch choice on the {profile} profile: a conditional logit over ({', '.join(BRANCH_FEATURES)}), "
          f"weights {np.round(weights, 2).tolist()}, fitted on seeds {train.start}-{train.stop - 1}, scored on "
          f"seeds {test.start}-{test.stop - 1} (vehicle-steps with 2+ distinct hypotheses):\n")
    print("| scenario | vehicle-steps | hypotheses | accuracy: logit | first | uniform | route oracle (privileged) "
          "| log-likelihood: logit | uniform |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for scenario in scenarios:
        held = branch_samples(scenario, test, steps, dt, profile)
        logits = [torch.log_softmax(torch.as_tensor(f @ weights), 0).numpy() for f, _, _ in held]
        taken = np.array([t for _, t, _ in held])
        sizes = np.array([len(f) for f, _, _ in held])
        print(f"| {scenario} | {len(held)} | {sizes.mean():.2f} | "
              f"{np.mean([lp.argmax() == t for lp, t in zip(logits, taken)]):.3f} | {np.mean(taken == 0):.3f} | "
              f"{np.mean(1 / sizes):.3f} | {np.mean([o == t for _, t, o in held]):.3f} | "
              f"{np.mean([lp[t] for lp, t in zip(logits, taken)]):.3f} | {np.mean(-np.log(sizes)):.3f} |", flush=True)


CLOSED_LOOP = {"constant_velocity": "cv", "lanes": "lanes", "privileged_route": "route"}  # prediction: folder suffix


def _interval(d: dict) -> str:
    return f"{d['difference']:+.1f} [{d['ci_episodes'][0]:+.1f}, {d['ci_episodes'][1]:+.1f}]"


def closed_loop(folder: Path, profiles, methods=("MPPI", "HOLO-MPPI"), model: str = "models/prior_dagger.zip") -> None:
    """Print the closed-loop tables of ``--closed-loop`` (the module docstring)."""
    def name(method, prediction):
        return f"{method}, ours, cost.neighbour_prediction={prediction}"

    rows, gaps = [], []
    for profile in profiles:
        records = [r for prediction, suffix in CLOSED_LOOP.items()
                   if (log := folder / f"{profile}_{suffix}" / "episodes.jsonl").exists() for r in read_log(log)
                   if r.get("model", "") in ("", model) and r.get("sampler_seed", 0) == 0]
        present = {f"{r['method']}, {r.get('setup')}" for r in records}
        for method in methods:
            if not {name(method, p) for p in CLOSED_LOOP} <= present:
                continue
            gained = method_difference(records, name(method, "constant_velocity"), name(method, "lanes"))
            oracle = method_difference(records, name(method, "lanes"), name(method, "privileged_route"))
            rows.append(f"| {profile} | {method} | {gained['overall']['success_a']:.1f} | "
                        f"**{gained['overall']['success_b']:.1f}** | {oracle['overall']['success_b']:.1f} | "
                        f"{_interval(gained['overall'])} | {_interval(oracle['overall'])} | "
                        + " / ".join(f"{gained[s]['success_b']:.0f}" for s in holo_env.SCENARIOS) + " |")
        for prediction in CLOSED_LOOP:
            if {name(m, prediction) for m in methods} <= present:
                d = method_difference(records, *(name(m, prediction) for m in methods))
                gaps.append(f"| {profile} | {prediction} | {_interval(d['overall'])} | "
                            + " | ".join(_interval(d[s]) for s in holo_env.SCENARIOS) + " |")
    print("\nSuccess (%) on the 400 benchmark episodes of each profile (seeds from 200000), setup \"ours\" with each "
          "prediction, paired differences with 95% bootstrap intervals over the episodes:\n")
    print("| profile | method | constant velocity | lanes | privileged route | lanes - constant velocity | "
          "privileged route - lanes | lanes: S / M / R / I |")
    print("|---|---|---:|---:|---:|---:|---:|---|")
    print("\n".join(rows))
    print(f"\n{methods[1]} - {methods[0]} on the same episodes, per prediction:\n")
    print("| profile | prediction | overall | " + " | ".join(holo_env.SCENARIOS) + " |")
    print("|---|---|---:|" + "---:|" * len(holo_env.SCENARIOS))
    print("\n".join(gaps))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(holo_env.SCENARIOS), choices=holo_env.SCENARIOS)
    parser.add_argument("--episodes", type=int, default=4, help="per scenario")
    parser.add_argument("--steps", type=int, default=8, help="how far ahead, in control steps")
    parser.add_argument("--traffic-profiles", nargs="+", default=list(holo_env.TRAFFIC_PROFILES),
                        choices=holo_env.TRAFFIC_PROFILES)
    parser.add_argument("--branch-choice", action="store_true",
                        help="only the branch-choice study (the module docstring), on the scenarios with forks")
    parser.add_argument("--train-episodes", type=int, default=12, help="--branch-choice: fitting episodes per scenario")
    parser.add_argument("--test-episodes", type=int, default=6, help="--branch-choice: held-out episodes per scenario")
    parser.add_argument("--closed-loop", type=Path, default=None, metavar="DIR",
                        help="only tabulate the evaluate runs DIR/{profile}_{cv,lanes,route} (the module docstring)")
    args = parser.parse_args(argv)
    dt = LIMITS.control_period
    if args.closed_loop is not None:
        print(f"`python -m studies.neighbour_prediction {shlex.join(sys.argv[1:] if argv is None else argv)}` "
              f"at commit `{git_commit()}`")
        closed_loop(args.closed_loop, args.traffic_profiles)
        return
    if args.branch_choice:
        print(f"`python -m studies.neighbour_prediction {shlex.join(sys.argv[1:] if argv is None else argv)}` "
              f"at commit `{git_commit()}` on {cpu_model()}")
        scenarios = [s for s in args.scenarios if s in ("roundabout", "intersection")] or args.scenarios
        for profile in args.traffic_profiles:
            branch_choice(scenarios, profile, range(300000, 300000 + args.train_episodes),
                          range(310000, 310000 + args.test_episodes), args.steps, dt)
        return
    print(f"`python -m studies.neighbour_prediction {shlex.join(sys.argv[1:] if argv is None else argv)}` "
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
