"""The traffic profiles: "default" is frozen (recorded episodes), "paper" has inflow and priority-only yielding."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import holo_env

FIXTURE = Path(__file__).parent / "data" / "default_traffic_episodes.npz"
RECORD_STEPS = 40  # 8 s per episode: long enough for traffic to reach the junctions
# Both profiles, every scenario type, 40 s each (time limits lifted): the traffic step held to the
# per-vehicle simulation it replaced (kinematics and flags only: the images are held above).
LONG_FIXTURE = Path(__file__).parent / "data" / "traffic_episodes.npz"
LONG_STEPS = 200
LONG_RECORDED = [(holo_env.scenario_env_id(scenario), seed, driver, profile)
                 for profile in ("default", "paper") for scenario in holo_env.SCENARIO_ENV_IDS
                 for seed, driver in ((0, "brake"), (1, "meta"), (2, "brake"))]
# (env id, seed, driver): "brake" stops the ego at once, so the traffic runs the whole record on its
# own; "meta" drives meta-actions drawn from the seed, so the ego also meets the traffic.
RECORDED = [(env_id, seed, driver)
            for env_id in ("holo/Straight-v0", "holo/Merge-v0", "holo/Roundabout-v0", "holo/Intersection-v0")
            for seed, driver in ((0, "brake"), (1, "meta"), (2, "brake"), (3, "meta"), (11, "meta"))] + [
    ("holo/MultiScenario-v0", seed, "meta") for seed in (5, 6, 7, 8)]
# What a recorded episode may differ by on another CPU. numpy's SIMD kernels (AVX-512 against AVX2)
# round trigonometry in the last bit, and 40 steps of traffic carry that on: measured on one AMD EPYC
# with AVX-512, both paths (NPY_DISABLE_CPU_FEATURES), the largest difference of a vehicle's position
# or speed was below 1e-12 m and no pixel of any image differed (docs/environment.md, "Recorded episodes").
# A real change of the traffic moves a vehicle by centimetres within the record.
STATE_ATOL = 1e-6  # [m, rad, m/s]
OBSERVATION_ATOL = 1e-5  # the kinematics and goal observations (float32, scaled to [-1, 1])
PIXELS_ALLOWED = 8  # per image of 6400: an edge pixel a last-bit shift may move across a border


def record_episode(env_id: str, seed: int, driver: str, steps: int = RECORD_STEPS, images: bool = True,
                   **kwargs) -> dict[str, np.ndarray]:
    """An episode's record, step by step: every vehicle's ``[x, y, heading, speed, crashed]``
    (``vehicles``, rows of all steps one after the other, ``counts`` per step), every observation
    (the images only if ``images``), reward and flag (``terminated``, ``truncated``)."""
    env = gym.make(env_id, **kwargs)
    u = env.unwrapped
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    observed = ("kinematics", "image", "goal") if images else ("kinematics", "goal")
    frames = {key: [] for key in (*observed, "vehicles", "counts")}

    def add_state(obs) -> None:
        for key in observed:
            frames[key].append(np.array(obs[key]))
        rows = [[*v.position, v.heading, v.speed, float(v.crashed)] for v in u.road.vehicles]
        frames["vehicles"].append(np.array(rows, dtype=np.float64).reshape(-1, 5))
        frames["counts"].append(len(rows))

    add_state(obs)
    rewards, flags = [], []
    for _ in range(steps):
        if driver == "brake":
            action = np.array([-min(5.0, max(u.ego.speed, 0.0) / 0.2), 0.0])  # to a stop, never reversing
        else:
            action = u.meta_action_control(int(rng.choice([1, 1, 3, 4, 0, 2])))
        obs, reward, terminated, truncated, info = env.step(action)
        add_state(obs)
        rewards.append(reward)
        flags.append((terminated, truncated))
        if terminated or truncated:
            break
    env.close()
    record = {key: np.stack(frames[key]) for key in observed}
    if images:
        record["image"] = record["image"][:, 0]
    record.update(vehicles=np.concatenate(frames["vehicles"]), counts=np.array(frames["counts"]),
                  rewards=np.array(rewards, dtype=np.float64), flags=np.array(flags, dtype=bool),
                  scenario=np.array(info["scenario"]))
    return record


def load_recorded(fixture: Path = FIXTURE, count: int = len(RECORDED)) -> list[dict[str, np.ndarray]]:
    """A fixture's episodes, in the order of its list (``RECORDED``, ``LONG_RECORDED``)."""
    with np.load(fixture) as data:
        return [{key.split("/", 1)[1]: data[key] for key in data.files if key.startswith(f"{i}/")}
                for i in range(count)]


def record_long(env_id: str, seed: int, driver: str, profile: str) -> dict[str, np.ndarray]:
    """An episode of ``LONG_RECORDED``: ``LONG_STEPS`` steps unless it ends earlier (a crash, off-road)."""
    scenario = holo_env.ENV_IDS.get(env_id) or holo_env.UNSEEN_ENV_IDS[env_id][0]
    return record_episode(env_id, seed, driver, steps=LONG_STEPS, images=False, traffic_profile=profile,
                          time_limit={scenario: LONG_STEPS * 0.2 + 1.0})


def differences(got: dict, want: dict) -> str | None:
    """What ``got`` differs from ``want`` by beyond the tolerances, or ``None``."""
    for key in ("scenario", "counts", "flags"):
        if got[key].shape != want[key].shape or not np.array_equal(got[key], want[key]):
            return f"{key}: {got[key].tolist()} against {want[key].tolist()}"
    if not np.array_equal(got["vehicles"][:, 4], want["vehicles"][:, 4]):
        return "a vehicle crashed at another step"
    checks = (("vehicles", STATE_ATOL), ("rewards", STATE_ATOL), ("kinematics", OBSERVATION_ATOL), ("goal", OBSERVATION_ATOL))
    for key, atol in checks:
        error = np.abs(got[key] - want[key]).max(initial=0.0)
        if not error <= atol:
            return f"{key}: differs by up to {error:.3g} (allowed {atol:g})"
    if "image" not in want:
        return None
    pixels = (got["image"] != want["image"]).reshape(len(got["image"]), -1).sum(axis=1)
    if pixels.max(initial=0) > PIXELS_ALLOWED:
        return f"image: up to {pixels.max()} pixels differ in one frame (allowed {PIXELS_ALLOWED})"
    return None


def test_default_profile_replays_the_recorded_episodes():
    """Every recorded episode (taken from the env before the profiles existed) is replayed to the tolerances."""
    expected = load_recorded()
    assert len(expected) == len(RECORDED)
    for (env_id, seed, driver), want in zip(RECORDED, expected):
        problem = differences(record_episode(env_id, seed, driver), want)
        assert problem is None, f"{env_id} seed {seed}: the default profile changed ({problem})"


@pytest.mark.parametrize("profile", ["default", "paper"])
def test_both_profiles_replay_the_long_recorded_episodes(profile):
    """Every scenario type, 200 steps (40 s), recorded from the per-vehicle traffic step that the
    batched one replaced: every vehicle's pose and speed to 1e-6 at every step, the same vehicles,
    crashes and flags."""
    expected = load_recorded(LONG_FIXTURE, len(LONG_RECORDED))
    for record, want in zip(LONG_RECORDED, expected):
        if record[3] == profile:
            problem = differences(record_long(*record), want)
            assert problem is None, f"{record}: the traffic changed ({problem})"


@pytest.mark.parametrize("batch_min", [0, 10**9], ids=["all-batched", "all-per-vehicle"])
def test_both_traffic_paths_replay_the_long_recorded_episodes(batch_min, monkeypatch):
    """The batched sub-step and the per-vehicle one (``FastRoad.BATCH_MIN`` picks by the vehicle
    count) each alone give the recorded episodes: one of each scenario type, both profiles."""
    from holo_env.traffic import FastRoad

    monkeypatch.setattr(FastRoad, "BATCH_MIN", batch_min)
    expected = load_recorded(LONG_FIXTURE, len(LONG_RECORDED))
    for record, want in zip(LONG_RECORDED, expected):
        if record[1] == 0:  # the braking driver of seed 0: the traffic runs all 200 steps
            problem = differences(record_long(*record), want)
            assert problem is None, f"{record}: the traffic changed ({problem})"


@pytest.mark.parametrize("change", ["idm", "vehicle"])
def test_a_real_change_of_the_traffic_fails_the_replay(change, monkeypatch):
    """The tolerances leave room for last-bit rounding only: IDM's time headway 1.5 -> 1.6 s, or one
    vehicle more, is caught."""
    index = 3  # Straight, meta-actions: the ego meets the traffic
    env_id, seed, driver = RECORDED[index]
    kwargs = {}
    if change == "idm":
        kwargs["behaviour"] = {"time_wanted": (1.6, 1.6)}  # the same random draws as the default's (1.5, 1.5)
    else:
        import holo_env.scenarios.straight as straight

        count = straight.traffic_count
        monkeypatch.setattr(straight, "traffic_count", lambda *args: count(*args) + 1)
    problem = differences(record_episode(env_id, seed, driver, **kwargs), load_recorded()[index])
    assert problem is not None and problem.startswith("vehicles" if change == "idm" else "counts"), problem


@pytest.mark.slow
def test_the_replay_holds_on_numpy_without_its_avx512_kernels():
    """The same replay in a process where numpy uses its AVX2 kernels (on a CPU without AVX-512 this
    is the plain path again): both SIMD paths are checked on any machine that has AVX-512."""
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": "AVX512_ICL AVX512_SKX AVX512F AVX512CD X86_V4"}
    test = f"{Path(__file__)}::test_default_profile_replays_the_recorded_episodes"
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test],
                         env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]


# ------------------------------------------------------------------ the paper profile
from conftest import clear_traffic, place_ego  # noqa: E402

from holo_env.config import EnvConfig  # noqa: E402
from holo_env.geometry import rectangles_overlap  # noqa: E402
from holo_env.traffic import PaperTraffic, TrafficVehicle, spawn_vehicle  # noqa: E402


def stop(u) -> np.ndarray:
    """Brake to a stop and hold it (never reversing)."""
    return np.array([-min(5.0, max(u.ego.speed, 0.0) / 0.2), 0.0])


def test_profile_names_and_ids():
    with pytest.raises(ValueError, match=r"traffic_profile: unknown profile 'hard'; valid names are \['default', 'paper'\]"):
        EnvConfig.from_kwargs(traffic_profile="hard")
    paper = gym.make("holo/Intersection-v0", traffic_profile="paper").unwrapped
    assert paper.config.traffic_profile == "paper"
    assert paper.config.time_limit == PaperTraffic().time_limits
    for env_id, scenario in holo_env.PAPER_TRAFFIC_IDS.items():
        env = gym.make(env_id).unwrapped
        assert env.config.traffic_profile == "paper"
        assert env.config.scenarios == ((scenario,) if scenario else holo_env.SCENARIOS)
    # the time limits follow the profile unless given
    assert EnvConfig.from_kwargs(traffic_profile="paper", time_limit={"merge": 5.0}).time_limit["intersection"] == \
        PaperTraffic().intersection.time_limit
    assert EnvConfig.from_kwargs(traffic_profile="paper", time_limit={"merge": 5.0}).time_limit["merge"] == 5.0
    assert EnvConfig.from_kwargs(EnvConfig(traffic_profile="paper"), traffic_profile="default").time_limit == \
        EnvConfig().time_limit
    with pytest.raises(ValueError, match="Unknown paper_traffic key"):
        EnvConfig.from_kwargs(traffic_profile="paper", paper_traffic={"inflow": 1.0})


@pytest.mark.parametrize("env_id", ["holo/MultiScenario-PaperTraffic-v0", "holo/Intersection-PaperTraffic-v0"])
def test_paper_traffic_ids_pass_the_env_checker(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_merge_paper_profile_has_highway_env_sections():
    env = gym.make("holo/Merge-v0", traffic_profile="paper").unwrapped
    env.reset(seed=0)
    network = env.road.network
    lengths = [network.get_lane(i).length for i in (("j", "k", 0), ("a", "b", 0), ("b", "c", 0), ("c", "d", 0))]
    assert lengths == pytest.approx([150.0, 230.0, 80.0, 150.0])


def test_inflow_enters_at_the_configured_rate_without_overlap():
    rate, seconds = 0.1, 120.0
    env = gym.make("holo/Straight-v0", traffic_profile="paper", time_limit={"straight": seconds},
                   paper_traffic={"straight": {"inflow_rate": rate, "behaviour": {"target_speed": (8.0, 9.0)}}})
    u = env.unwrapped
    env.reset(seed=3)
    u.road.vehicles.remove(u.ego)  # the traffic alone: a stopped ego would queue a lane back to its start
    lanes = len(u.road.inflow.sources)
    seen = {id(v) for v in u.road.vehicles}
    entered_late = 0
    for step in range(u.max_steps):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        assert not any(v.crashed for v in u.road.vehicles)
        for v in u.road.vehicles:
            if id(v) not in seen:  # entered during this step: clear of every other vehicle's box
                seen.add(id(v))
                entered_late += step > u.max_steps * 2 // 3
                others = [o for o in u.road.vehicles if o is not v]
                assert not rectangles_overlap(
                    v.position[None], np.array([v.heading]), np.array([[v.LENGTH, v.WIDTH]]),
                    np.array([o.position for o in others]), np.array([o.heading for o in others]),
                    np.array([[o.LENGTH, o.WIDTH] for o in others])).any()
                assert min(np.hypot(*(o.position - v.position)) for o in others
                           if abs(o.position[1] - v.position[1]) < 1.0) >= 15.0 - 9.0 * 0.2  # the gap, less a step
        if terminated or truncated:
            break
    inflow = u.road.inflow
    # a Bernoulli draw per source and simulation step: Binomial(n, rate * dt), mean rate * seconds * lanes
    n, p = lanes * seconds / u.config.simulation_dt, rate * u.config.simulation_dt
    assert abs(inflow.attempts - n * p) < 4 * np.sqrt(n * p * (1 - p)), (inflow.attempts, n * p)
    assert inflow.spawned >= 0.7 * inflow.attempts  # dropped only within the gap of another vehicle
    assert entered_late > 0  # the inflow keeps going


def test_spawn_is_dropped_near_any_vehicle():
    env = gym.make("holo/Straight-v0", traffic_profile="paper").unwrapped
    env.reset(seed=0)
    clear_traffic(env)
    traffic = env.config.paper_traffic.straight
    lane = env.ego.lane_index
    s = env.ego.lane.local_coordinates(env.ego.position)[0]
    rng = np.random.default_rng(0)
    assert spawn_vehicle(env.road, rng, traffic, lane, s + 10.0, gap=15.0) is None  # near the ego
    assert spawn_vehicle(env.road, rng, traffic, lane, s + 20.0, gap=15.0) is not None
    assert spawn_vehicle(env.road, rng, traffic, lane, s + 30.0, gap=15.0) is None  # near that one


def test_inflow_vehicles_leave_the_map_and_the_list_does_not_grow():
    # its own rate, so that the calibration of the profile does not move this test
    env = gym.make("holo/Intersection-v0", traffic_profile="paper", time_limit={"intersection": 100.0},
                   paper_traffic={"intersection": {"inflow_rate": 0.15}})
    u = env.unwrapped
    env.reset(seed=2)  # traffic that flows for 100 s (in 4 of seeds 0-7 a crash or a standstill
    # between traffic vehicles blocks the junction within 100 s: docs/environment.md)
    u.road.vehicles.remove(u.ego)  # the traffic alone (a stopped ego would queue its approach full)
    counts = []
    for _ in range(u.max_steps):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        counts.append(len(u.road.vehicles))
        graph = u.lane_graph
        for v in u.road.vehicles:  # no vehicle lingers past the end of a map exit
            if isinstance(v, TrafficVehicle) and not graph.successors[graph.lane_number[v.lane_index]]:
                assert not v.lane.after_end(v.position)
        if terminated or truncated:
            break
    assert truncated
    entered, now = counts[0] + u.road.inflow.spawned, counts[-1]
    assert entered - now >= 20  # many left the map ...
    half = len(counts) // 2
    assert max(counts[half:]) <= max(counts[:half]) + 4, counts  # ... and the list stays bounded


def _crossing(env, minor, major):
    """The point where lane ``minor`` crosses lane ``major``, and its coordinate along ``minor``."""
    a, b = env.road.network.get_lane(minor), env.road.network.get_lane(major)
    s = np.linspace(0.0, a.length, 400)
    points = np.array([a.position(x, 0.0) for x in s])
    lateral = np.array([abs(b.local_coordinates(p)[1]) for p in points])
    k = int(np.argmin(lateral))
    return points[k], s[k]


@pytest.mark.parametrize("profile", ["paper", "default"])
def test_main_road_traffic_gives_way_to_an_ego_against_priority_only_on_the_default_profile(profile):
    """The ego enters from the minor road (priority 1 < 3) at 2 m/s, 6 m before the main road's path,
    as a main-road car comes at 8 m/s, 25 m before its stop line: both would be there in ~3 s."""
    env = gym.make("holo/Intersection-v0", traffic_profile=profile, traffic_density=0.0)
    u = env.unwrapped
    env.reset(seed=0)
    clear_traffic(u)
    minor, major = ("ir0", "il2", 0), ("ir1", "il3", 0)
    _, s = _crossing(u, minor, major)
    lane = u.road.network.get_lane(minor)
    place_ego(env, lane.position(s - 6.0, 0.0), lane.heading_at(s - 6.0), 2.0)
    assert u.ego.lane_index == minor and u.ego.lane.priority < u.road.network.get_lane(major).priority
    approach = u.road.network.get_lane(("o1", "ir1", 0))
    car = TrafficVehicle(u.road, approach.position(approach.length - 25.0, 0.0), approach.heading_at(0.0), 8.0)
    car.set_behaviour(np.random.default_rng(0), u.config.paper_traffic.intersection.behaviour)
    car.target_speed = car.cruise_speed = car.speed = 8.0
    car.lane_index = car.target_lane_index = ("o1", "ir1", 0)
    car.lane = approach
    car.plan_route_to("o3")
    u.road.vehicles.append(car)
    yielded, lowest_on_approach = False, car.speed
    # until 5 m before its stop line (closer, its IDM sees the ego in the lane it enters)
    while car.lane_index[0] == "o1" and approach.local_coordinates(car.position)[0] < approach.length - 5.0:
        env.step(np.zeros(2))  # the ego drives on at 2 m/s
        yielded |= bool(getattr(car, "is_yielding", False))
        lowest_on_approach = min(lowest_on_approach, car.speed)
    if profile == "default":  # the ego past the fork is "committed": the main road gives way
        assert yielded and lowest_on_approach < 6.0
    else:  # priority only, as highway-env: the car keeps its speed (its IDM brakes only for a vehicle in its lane)
        assert not yielded and lowest_on_approach > 7.5


if __name__ == "__main__" and sys.argv[1:] == ["--record-long"]:
    arrays = {f"{i}/{key}": value for i, r in enumerate(LONG_RECORDED) for key, value in record_long(*r).items()}
    np.savez_compressed(LONG_FIXTURE, **arrays)

if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    # the episodes as recorded before the profiles existed (a sha256 of their bits checked them at the
    # change from digests to values: docs/environment.md, "Recorded episodes")
    arrays = {f"{i}/{key}": value for i, r in enumerate(RECORDED) for key, value in record_episode(*r).items()}
    np.savez_compressed(FIXTURE, **arrays)
