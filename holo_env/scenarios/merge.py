"""Merge: a highway of 1-3 lanes joined by an on-ramp; the ego merges from the ramp or yields to it."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType, SineLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.objects import Obstacle

from holo_env.config import EnvConfig
from holo_env.lanes import FastStraightLane
from holo_env.scenarios.base import (LANE_WIDTH, SPEED_LIMIT, Scenario, cached_layout, draw_goal, make_road,
                                     paper_count, paper_traffic, place_ego, spawn_traffic, start_inflow,
                                     traffic_count)

# [m] section lengths of the default profile (highway-env's merge_env.py: 150 / 80 / 80 / 150, the
# paper profile's ``PaperTraffic.merge_sections``)
RAMP, CONVERGE, MERGE, AFTER = 100.0, 60.0, 60.0, 100.0
RAMP_OFFSET = 6.5  # [m] lateral distance of the ramp's straight part from the merge lane
X_B, X_C, X_D = RAMP + CONVERGE, RAMP + CONVERGE + MERGE, RAMP + CONVERGE + MERGE + AFTER  # [m] nodes


def _network(n_lanes: int, sections: tuple[float, float, float, float] = (RAMP, CONVERGE, MERGE, AFTER)) -> RoadNetwork:
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    RAMP, CONVERGE, MERGE, AFTER = sections  # noqa: N806  (the module's names, this layout's values)
    x_b, x_c, x_d = RAMP + CONVERGE, RAMP + CONVERGE + MERGE, RAMP + CONVERGE + MERGE + AFTER
    net = RoadNetwork()
    for i in range(n_lanes):
        y = i * LANE_WIDTH
        left = c if i == 0 else n
        right = c if i == n_lanes - 1 else s
        kw = dict(speed_limit=SPEED_LIMIT)
        net.add_lane("a", "b", FastStraightLane([0, y], [x_b, y], line_types=[left, right], **kw))
        net.add_lane("b", "c", FastStraightLane([x_b, y], [x_c, y], line_types=[left, s if i == n_lanes - 1 else right], **kw))
        net.add_lane("c", "d", FastStraightLane([x_c, y], [x_d, y], line_types=[left, right], **kw))
    y_merge = n_lanes * LANE_WIDTH
    amplitude = RAMP_OFFSET / 2
    ramp = FastStraightLane([0, y_merge + RAMP_OFFSET], [RAMP, y_merge + RAMP_OFFSET],
                        line_types=[c, c], forbidden=True, speed_limit=SPEED_LIMIT)
    converge = SineLane(ramp.position(RAMP, -amplitude), ramp.position(x_b, -amplitude), amplitude,
                        2 * np.pi / (2 * CONVERGE), np.pi / 2, line_types=[c, c], forbidden=True,
                        speed_limit=SPEED_LIMIT)
    merge_lane = FastStraightLane(converge.position(CONVERGE, 0), [x_c, y_merge], line_types=[n, c],
                              forbidden=True, speed_limit=SPEED_LIMIT)
    net.add_lane("j", "k", ramp)
    net.add_lane("k", "b", converge)
    net.add_lane("b", "c", merge_lane)
    return net


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """Highway a->b->c->d; ramp j->k (straight) -> b (sine) -> c (merge lane, ends at c).

    Half of the episodes spawn the ego on the ramp (manoeuvre ``merge``), half on the highway
    before the merge zone with ramp traffic timed to merge in front of it (``yield``). The goal
    lies on a highway lane 15-50 m after the merge zone.
    """
    if config.traffic_profile == "paper":
        return _build_paper(rng, config)
    n_lanes = int(rng.integers(1, 4))
    road = make_road(cached_layout(_network, n_lanes), rng)
    merge_lane = road.network.get_lane(("b", "c", n_lanes))
    # The merge lane ends at c: a fixed obstacle stops IDM traffic there, as in highway-env.
    road.objects.append(Obstacle(road, merge_lane.position(MERGE, 0)))

    speed = rng.uniform(3.0, 9.0)
    goal_lane = ("c", "d", int(rng.integers(n_lanes)))
    goal, region = draw_goal(road, rng, goal_lane, 15.0, 50.0)
    ramp_slots = [(("j", "k", 0), 0.0, RAMP), (("k", "b", 0), 0.0, CONVERGE)]
    if rng.uniform() < 0.5:
        manoeuvre = "merge"
        ego = place_ego(road, ("j", "k", 0), rng.uniform(40.0, 90.0), speed)
    else:
        manoeuvre = "yield"
        ego = place_ego(road, ("a", "b", n_lanes - 1), rng.uniform(70.0, 120.0), speed)
        # A ramp vehicle about as far from the merge as the ego: the ego must let it in.
        ego_to_merge = X_B - ego.position[0]
        ramp_slots = [(("k", "b", 0), max(0.0, CONVERGE - ego_to_merge - 10.0), CONVERGE - 5.0)]
        spawn_traffic(road, rng, config, ramp_slots, traffic_count(rng, 1, 1, config), keep_clear=ego.position)

    highway_slots = [(("a", "b", i), 0.0, X_B) for i in range(n_lanes)]
    highway_slots += [(("c", "d", i), 0.0, AFTER - 40.0) for i in range(n_lanes)]
    spawn_traffic(road, rng, config, highway_slots, traffic_count(rng, n_lanes, 3 * n_lanes, config),
                  keep_clear=ego.position)
    spawn_traffic(road, rng, config, ramp_slots, traffic_count(rng, 0, 2, config),
                  keep_clear=ego.position)
    return Scenario("merge", road, road.lane_graph, ego, goal, region, manoeuvre,
                    {"lanes": n_lanes})


def _build_paper(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """As the default, on highway-env's section lengths (ego and goal as far from the merge zone),
    with highway-env's IDM / MOBIL, ``initial_count`` per highway lane, and inflow at the start of
    every highway lane and of the ramp."""
    traffic = paper_traffic(config, "merge")
    sections = tuple(float(x) for x in config.paper_traffic.merge_sections)
    ramp, converge, merge, after = sections
    x_b = ramp + converge
    n_lanes = int(rng.integers(1, 4))
    road = make_road(cached_layout(_network, n_lanes, sections), rng, priority_only=config.paper_traffic.priority_only)
    merge_lane = road.network.get_lane(("b", "c", n_lanes))
    road.objects.append(Obstacle(road, merge_lane.position(merge, 0)))
    speed = rng.uniform(*traffic.ego_speed)
    goal_lane = ("c", "d", int(rng.integers(n_lanes)))
    goal, region = draw_goal(road, rng, goal_lane, 15.0, 50.0)
    ramp_slots = [(("j", "k", 0), 0.0, ramp), (("k", "b", 0), 0.0, converge)]
    behaviour = traffic.behaviour
    if rng.uniform() < 0.5:
        manoeuvre = "merge"
        ego = place_ego(road, ("j", "k", 0), ramp - rng.uniform(10.0, 60.0), speed)  # as the default's 40-90 of 100 m
    else:
        manoeuvre = "yield"
        ego = place_ego(road, ("a", "b", n_lanes - 1), x_b - rng.uniform(40.0, 90.0), speed)
        ego_to_merge = x_b - ego.position[0]
        ramp_slots = [(("k", "b", 0), max(0.0, converge - ego_to_merge - 10.0), converge - 5.0)]
        spawn_traffic(road, rng, config, ramp_slots, traffic_count(rng, 1, 1, config), keep_clear=ego.position,
                      behaviour=behaviour)
    highway_slots = [(("a", "b", i), 0.0, x_b) for i in range(n_lanes)]
    highway_slots += [(("c", "d", i), 0.0, after - 40.0) for i in range(n_lanes)]
    spawn_traffic(road, rng, config, highway_slots, sum(paper_count(rng, traffic, config) for _ in range(n_lanes)),
                  keep_clear=ego.position, behaviour=behaviour)
    spawn_traffic(road, rng, config, ramp_slots, traffic_count(rng, 0, 2, config), keep_clear=ego.position,
                  behaviour=behaviour)
    start_inflow(road, rng, traffic, [(("a", "b", i), ()) for i in range(n_lanes)] + [(("j", "k", 0), ())])
    return Scenario("merge", road, road.lane_graph, ego, goal, region, manoeuvre,
                    {"lanes": n_lanes, "sections": sections})
