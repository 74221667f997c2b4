"""The batched traffic step against highway-env's per-vehicle methods, on perturbed states of every scenario.

The recorded episodes (``test_traffic_profile.py``) hold whole episodes; these hold each part on
states no episode reaches: vehicles pushed off their lanes, turned, at any speed."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

import holo_env
from holo_env.neighbours import NeighbourIndex
from holo_env.traffic import TrafficVehicle
from holo_env.traffic_step import move, steer_and_accelerate

SCENARIO_IDS = sorted(holo_env.SCENARIO_ENV_IDS.values())


def perturbed_road(env_id: str, seed: int, profile: str = "paper"):
    """The road of a reset episode with every traffic vehicle moved, turned and given a random speed."""
    env = gym.make(env_id, traffic_profile=profile)
    env.reset(seed=seed)
    road = env.unwrapped.road
    rng = np.random.default_rng(seed)
    for v in road.vehicles:
        if isinstance(v, TrafficVehicle):
            v.position = v.position + rng.normal(0.0, 1.5, 2)
            v.heading += rng.normal(0.0, 0.3)
            v.speed = float(rng.uniform(0.0, 12.0))
    return env, road, rng


@pytest.mark.parametrize("lane_queries", ["compiled", "numpy"])
@pytest.mark.parametrize("env_id", SCENARIO_IDS)
def test_the_neighbour_index_finds_the_vehicles_highway_env_finds(env_id, lane_queries):
    """Front and rear of every vehicle on every lane of the map, as highway-env's scan (the same objects);
    also with ``LaneTable``'s numpy queries, which a road with lanes of another kind takes."""
    for seed in (0, 1):
        env, road, _ = perturbed_road(env_id, seed)
        road.lane_table.has_other = lane_queries == "numpy"
        index = NeighbourIndex(road, road.lane_table, road.lane_graph.lane_number)
        for vehicle in road.vehicles:
            for lane_index in road.lane_graph.lane_ids:
                theirs = Road.neighbour_vehicles(road, vehicle, lane_index)
                ours = index.neighbours(vehicle, lane_index)
                assert ours[0] is theirs[0] and ours[1] is theirs[1], (env_id, seed, lane_index)
        env.close()


@pytest.mark.parametrize("env_id", SCENARIO_IDS)
def test_batched_steering_and_idm_equal_highway_envs_per_vehicle_methods(env_id):
    """Steering to the target lane and IDM behind the leader (both lanes while changing), clipped."""
    env, road, rng = perturbed_road(env_id, 2)
    traffic = [v for v in road.vehicles if type(v) is TrafficVehicle and not v.crashed]
    for v in traffic[::2]:  # half of them mid-way through a lane change, where a side lane exists
        side = road.network.side_lanes(v.lane_index)
        if side:
            v.target_lane_index = side[0]
    want = []
    for v in traffic:
        steering = np.clip(ControlledVehicle.steering_control(v, v.target_lane_index),
                           -v.MAX_STEERING_ANGLE, v.MAX_STEERING_ANGLE)
        front, rear = Road.neighbour_vehicles(road, v, v.lane_index)
        acceleration = IDMVehicle.acceleration(v, v, front, rear)
        if v.lane_index != v.target_lane_index:
            front, rear = Road.neighbour_vehicles(road, v, v.target_lane_index)
            acceleration = min(acceleration, IDMVehicle.acceleration(v, v, front, rear))
        want.append((steering, np.clip(acceleration, -v.ACC_MAX, v.ACC_MAX)))
    steer_and_accelerate(traffic, NeighbourIndex(road, road.lane_table, road.lane_graph.lane_number),
                         road.lane_table, road.lane_graph.lane_number)
    got = [(v.action["steering"], v.action["acceleration"]) for v in traffic]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    env.close()


@pytest.mark.parametrize("env_id", SCENARIO_IDS)
def test_batched_move_and_lane_search_equal_highway_envs_vehicle_step(env_id):
    """The bicycle model (crashed vehicles braking, speeds kept >= 0) and the lane each vehicle is on after it."""
    env, road, rng = perturbed_road(env_id, 3)
    traffic = [v for v in road.vehicles if type(v) is TrafficVehicle]
    for i, v in enumerate(traffic):
        v.action = {"steering": float(rng.uniform(-1.0, 1.0)), "acceleration": float(rng.uniform(-6.0, 6.0))}
        v.crashed = i % 4 == 0
    reference = [copy.copy(v) for v in traffic]
    for v in reference:
        v.position, v.action = v.position.copy(), dict(v.action)
        speed = v.speed
        Vehicle.step(v, 1 / 15)  # highway-env's bicycle; its lane search there is map-wide
        v.speed = max(v.speed, 0.0) if speed >= 0 else v.speed
    road.stepping = True
    move(traffic, 1 / 15)
    road.stepping = False
    road.update_traffic_lanes()
    for v, want in zip(traffic, reference):
        np.testing.assert_allclose([*v.position, v.heading, v.speed], [*want.position, want.heading, want.speed],
                                   rtol=0, atol=1e-12)
        want_lane = TrafficVehicle.on_state_update  # the per-vehicle local search, on a copy
        probe = copy.copy(v)
        want_lane(probe)
        assert v.lane_index == probe.lane_index
    env.close()


def test_a_vehicle_acts_and_steps_alone_as_in_the_batch():
    """``TrafficVehicle.act`` / ``step`` outside the road's batched loop give the batch's numbers."""
    env, road, _ = perturbed_road("holo/Intersection-v0", 4)
    alone = copy.deepcopy(road)
    road.act()
    road.step(1 / 15)
    for v in alone.vehicles:
        v.act()
    for v in alone.vehicles:
        v.step(1 / 15)
    for a, b in zip(road.vehicles, alone.vehicles):
        np.testing.assert_allclose([*a.position, a.heading, a.speed], [*b.position, b.heading, b.speed],
                                   rtol=0, atol=1e-12)
        assert a.lane_index == b.lane_index
    env.close()
