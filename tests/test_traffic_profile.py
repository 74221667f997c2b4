"""The traffic profiles: "default" is frozen (recorded episodes), "paper" has inflow and priority-only yielding."""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import holo_env

FIXTURE = Path(__file__).parent / "data" / "default_traffic_episodes.json"
RECORD_STEPS = 40  # 8 s per episode: long enough for traffic to reach the junctions
# (env id, seed, driver): "brake" stops the ego at once, so the traffic runs the whole record on its
# own; "meta" drives meta-actions drawn from the seed, so the ego also meets the traffic.
RECORDED = [(env_id, seed, driver)
            for env_id in ("holo/Straight-v0", "holo/Merge-v0", "holo/Roundabout-v0", "holo/Intersection-v0")
            for seed, driver in ((0, "brake"), (1, "meta"), (2, "brake"), (3, "meta"), (11, "meta"))] + [
    ("holo/MultiScenario-v0", seed, "meta") for seed in (5, 6, 7, 8)]


def record_episode(env_id: str, seed: int, driver: str, **kwargs) -> dict:
    """An episode's digest: every vehicle's exact state and every reward, flag and observation, step by step."""
    env = gym.make(env_id, **kwargs)
    u = env.unwrapped
    obs, info = env.reset(seed=seed)
    digest = hashlib.sha256()
    rng = np.random.default_rng(seed)

    def add_state(obs) -> None:
        for key in sorted(obs):
            digest.update(np.ascontiguousarray(obs[key]).tobytes())
        for v in u.road.vehicles:
            digest.update(np.array([*v.position, v.heading, v.speed, float(v.crashed)], dtype=np.float64).tobytes())
        digest.update(str(len(u.road.vehicles)).encode())

    add_state(obs)
    steps, rewards, end = 0, [], "running"
    for steps in range(1, RECORD_STEPS + 1):
        if driver == "brake":
            action = np.array([-min(5.0, max(u.ego.speed, 0.0) / 0.2), 0.0])  # to a stop, never reversing
        else:
            action = u.meta_action_control(int(rng.choice([1, 1, 3, 4, 0, 2])))
        obs, reward, terminated, truncated, info = env.step(action)
        add_state(obs)
        digest.update(np.array([reward, terminated, truncated], dtype=np.float64).tobytes())
        rewards.append(float(reward))
        if terminated or truncated:
            end = "terminated" if terminated else "truncated"
            break
    record = {"env_id": env_id, "seed": seed, "driver": driver, "scenario": info["scenario"], "steps": steps,
              "end": end, "vehicles": len(u.road.vehicles), "return": round(sum(rewards), 9),
              "ego": [round(float(x), 6) for x in u.ego_state()], "sha256": digest.hexdigest()}
    env.close()
    return record


def test_default_profile_is_bit_identical_to_the_recorded_episodes():
    """Every recorded episode (taken from the env before the profiles existed) is replayed exactly."""
    expected = json.loads(FIXTURE.read_text())["episodes"]
    assert len(expected) == len(RECORDED)
    for want in expected:
        got = record_episode(want["env_id"], want["seed"], want["driver"])
        assert got == want, f"{want['env_id']} seed {want['seed']}: the default profile changed"


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    FIXTURE.write_text(json.dumps({
        "about": "Episodes of the default traffic profile, recorded by `python tests/test_traffic_profile.py "
                 "--record` before the profiles existed; the default profile must replay them bit for bit.",
        "episodes": [record_episode(*r) for r in RECORDED]}, indent=1) + "\n")
