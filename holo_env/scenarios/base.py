"""What every scenario builder returns, and the spawning helpers they share."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Callable

import numpy as np
from highway_env.road.road import RoadNetwork

from holo_env.config import EnvConfig
from holo_env.geometry import VEHICLE_LENGTH
from holo_env.lane_graph import LaneGraph, LaneIndex
from holo_env.traffic import BehaviourRanges, EgoVehicle, FastRoad, Inflow, ScenarioTraffic, add_vehicle

SPEED_LIMIT = 10.0  # [m/s] urban roads: the paper's speed grid tops at 9 m/s
LANE_WIDTH = 4.0  # [m] highway-env's default


@dataclass
class Scenario:
    """One randomised episode layout.

    :param name: scenario name (one of ``holo_env.config.SCENARIOS``).
    :param manoeuvre: what the goal asks of the ego, e.g. ``"lane_change_left"``, ``"merge"``,
        ``"exit_2"``, ``"left"``; the test suite checks every kind is drawn.
    :param goal: ``(2,)`` world goal position [m] (on a lane centre-line).
    :param goal_region: ``(lane_number, s_min, s_max)``: the marked region the goal was drawn in.
    """

    name: str
    road: FastRoad
    lane_graph: LaneGraph
    ego: EgoVehicle
    goal: np.ndarray
    goal_region: tuple[int, float, float]
    manoeuvre: str
    layout: dict


@lru_cache(maxsize=64)
def cached_layout(build_network: Callable[..., RoadNetwork], *args) -> tuple[RoadNetwork, LaneGraph]:
    """The road network and lane graph of a layout, built once per process and shared.

    Lanes and networks are immutable geometry (no vehicle state lives in them), so episodes and
    env instances can share them; this keeps resets cheap and the BEV static layer cached.
    """
    network = build_network(*args)
    return network, LaneGraph(network)


def make_road(layout: tuple[RoadNetwork, LaneGraph], rng: np.random.Generator,
              regulate: bool = False, priority_only: bool = False) -> FastRoad:
    """A fresh road (no vehicles) on a layout from ``cached_layout``."""
    network, graph = layout
    return FastRoad(network, graph, rng, regulate=regulate, priority_only=priority_only)


def place_ego(road: FastRoad, lane_index: LaneIndex, s: float, speed: float) -> EgoVehicle:
    lane = road.network.get_lane(lane_index)
    ego = EgoVehicle(road, lane.position(s, 0.0), lane.heading_at(s), speed)
    ego.on_state_update()
    road.vehicles.append(ego)
    return ego


def draw_goal(road: FastRoad, rng: np.random.Generator, lane_index: LaneIndex,
              s_min: float, s_max: float) -> tuple[np.ndarray, tuple[int, float, float]]:
    """A goal drawn uniformly in ``[s_min, s_max]`` of a lane (highway-env coordinates)."""
    lane = road.network.get_lane(lane_index)
    s = rng.uniform(s_min, s_max)
    graph = road.lane_graph
    region = (graph.lane_number[lane_index], s_min, s_max)
    return np.asarray(lane.position(s, 0.0), dtype=float), region


def traffic_count(rng: np.random.Generator, low: int, high: int, config: EnvConfig) -> int:
    """Random vehicle count in ``[low, high]`` scaled by ``config.traffic_density``."""
    return int(round(rng.integers(low, high + 1) * config.traffic_density))


def spawn_traffic(road: FastRoad, rng: np.random.Generator, config: EnvConfig,
                  slots: list[tuple[LaneIndex, float, float]], count: int,
                  destinations: list[str] | None = None, min_gap: float = 12.0,
                  keep_clear: np.ndarray | None = None, clear_radius: float = 15.0,
                  behaviour: BehaviourRanges | None = None) -> None:
    """Spawn ``count`` IDM vehicles, each on a random slot ``(lane, s_min, s_max)``.

    Vehicles keep ``min_gap`` [m] from each other and ``clear_radius`` from ``keep_clear`` (the
    ego) so that no episode starts in a collision; a draw that cannot satisfy it is skipped.
    ``behaviour``: their IDM / MOBIL ranges (``None``: ``config.behaviour``, the default profile's).
    """
    placed = [(float(v.position[0]), float(v.position[1])) for v in road.vehicles]
    for _ in range(count):
        for _attempt in range(10):
            lane_index, s_min, s_max = slots[rng.integers(len(slots))]
            lane = road.network.get_lane(lane_index)
            s = rng.uniform(s_min, s_max)
            position = lane.position(s, 0.0)
            x, y = float(position[0]), float(position[1])
            # the distances as np.linalg.norm computes them, on floats
            if any(math.sqrt((x - px) * (x - px) + (y - py) * (y - py)) < min_gap for px, py in placed):
                continue
            if keep_clear is not None and np.linalg.norm(position - keep_clear) < clear_radius:
                continue
            add_vehicle(road, rng, lane_index, lane, position, lane.heading_at(s),
                        config.behaviour if behaviour is None else behaviour, (0.6, 1.0), destinations)
            placed.append((x, y))
            break


# ---------------------------------------------------------------- the "paper" traffic profile
def paper_traffic(config: EnvConfig, name: str) -> ScenarioTraffic:
    """The scenario's ``PaperTraffic`` entry with its inflow rate scaled by ``traffic_density``."""
    traffic = config.paper_traffic.scenario(name)
    return replace(traffic, inflow_rate=traffic.inflow_rate * config.traffic_density)


def paper_count(rng: np.random.Generator, traffic: ScenarioTraffic, config: EnvConfig) -> int:
    """Initial vehicle count: uniform in ``traffic.initial_count``, scaled by ``traffic_density``."""
    return traffic_count(rng, *traffic.initial_count, config)


def start_inflow(road: FastRoad, rng: np.random.Generator, traffic: ScenarioTraffic, sources) -> None:
    """Attach an ``Inflow`` with its own generator, drawn from the episode's (one draw)."""
    road.inflow = Inflow(road, sources, traffic, np.random.default_rng(int(rng.integers(2**62))))


def warm_up(road: FastRoad, seconds: float, config: EnvConfig) -> None:
    """Simulate the traffic alone for ``seconds`` (before the ego is placed), as highway-env's intersection."""
    for _ in range(int(round(seconds / config.simulation_dt))):
        road.act()
        road.step(config.simulation_dt)


def clear_around(road: FastRoad, position: np.ndarray, radius: float, keep=()) -> None:
    """Remove the traffic within ``radius`` of ``position`` (highway-env: "Prevent early collisions")."""
    road.vehicles = [v for v in road.vehicles if any(v is k for k in keep)
                     or np.linalg.norm(v.position - position) >= radius]


__all__ = ["Scenario", "cached_layout", "make_road", "place_ego", "draw_goal", "spawn_traffic", "traffic_count",
           "SPEED_LIMIT", "LANE_WIDTH", "VEHICLE_LENGTH", "paper_traffic", "paper_count", "start_inflow", "warm_up",
           "clear_around"]
