"""Straight: a multi-lane road; the goal lies in another lane, so reaching it takes lane changes."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from holo_env.config import EnvConfig
from holo_env.lanes import FastStraightLane
from holo_env.scenarios.base import (LANE_WIDTH, SPEED_LIMIT, Scenario, cached_layout, draw_goal, make_road,
                                     paper_count, paper_traffic, place_ego, spawn_traffic, start_inflow,
                                     traffic_count)

ROAD_LENGTH = 260.0  # [m]


def _network(n_lanes: int) -> RoadNetwork:
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    net = RoadNetwork()
    for i in range(n_lanes):
        line_types = [c if i == 0 else n, c if i == n_lanes - 1 else s]
        net.add_lane("a", "b", FastStraightLane([0.0, i * LANE_WIDTH], [ROAD_LENGTH, i * LANE_WIDTH],
                                            line_types=line_types, speed_limit=SPEED_LIMIT))
    return net


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """2-4 lanes; ego in a random lane 20-60 m from the start; goal 70-120 m ahead in another lane."""
    if config.traffic_profile == "paper":
        return _build_paper(rng, config)
    n_lanes = int(rng.integers(2, 5))
    road = make_road(cached_layout(_network, n_lanes), rng)

    ego_lane = int(rng.integers(n_lanes))
    ego_s = rng.uniform(20.0, 60.0)
    ego = place_ego(road, ("a", "b", ego_lane), ego_s, rng.uniform(3.0, 9.0))
    goal_lane = int(rng.choice([i for i in range(n_lanes) if i != ego_lane]))
    goal, region = draw_goal(road, rng, ("a", "b", goal_lane), ego_s + 70.0, ego_s + 120.0)
    manoeuvre = "lane_change_left" if goal_lane < ego_lane else "lane_change_right"

    slots = [(("a", "b", i), 0.0, ROAD_LENGTH - 60.0) for i in range(n_lanes)]
    spawn_traffic(road, rng, config, slots, traffic_count(rng, n_lanes, 3 * n_lanes, config),
                  keep_clear=ego.position)
    return Scenario("straight", road, road.lane_graph, ego, goal, region, manoeuvre,
                    {"lanes": n_lanes, "lane_changes": abs(goal_lane - ego_lane)})


def _build_paper(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """The default layout and goal; highway-env's IDM / MOBIL, ``initial_count`` per lane, inflow
    at the start of every lane (highway-v0 places its traffic once, over a far longer road)."""
    traffic = paper_traffic(config, "straight")
    n_lanes = int(rng.integers(2, 5))
    road = make_road(cached_layout(_network, n_lanes), rng, priority_only=config.paper_traffic.priority_only)
    ego_lane = int(rng.integers(n_lanes))
    ego_s = rng.uniform(20.0, 60.0)
    ego = place_ego(road, ("a", "b", ego_lane), ego_s, rng.uniform(*traffic.ego_speed))
    goal_lane = int(rng.choice([i for i in range(n_lanes) if i != ego_lane]))
    goal, region = draw_goal(road, rng, ("a", "b", goal_lane), ego_s + 70.0, ego_s + 120.0)
    manoeuvre = "lane_change_left" if goal_lane < ego_lane else "lane_change_right"
    slots = [(("a", "b", i), 0.0, ROAD_LENGTH - 60.0) for i in range(n_lanes)]
    spawn_traffic(road, rng, config, slots, sum(paper_count(rng, traffic, config) for _ in range(n_lanes)),
                  keep_clear=ego.position, behaviour=traffic.behaviour)
    start_inflow(road, rng, traffic, [(("a", "b", i), ()) for i in range(n_lanes)])
    return Scenario("straight", road, road.lane_graph, ego, goal, region, manoeuvre,
                    {"lanes": n_lanes, "lane_changes": abs(goal_lane - ego_lane)})
