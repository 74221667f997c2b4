"""T-junction (held out): the Intersection's crossing with one minor arm removed; the ego turns off
the minor road into priority traffic, or turns left off the major road across oncoming traffic."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from highway_env.road.road import RoadNetwork

from holo_env.config import EnvConfig
from holo_env.scenarios import intersection
from holo_env.scenarios.base import (Scenario, cached_layout, clear_around, draw_goal, make_road, paper_count,
                                     paper_traffic, place_ego, spawn_traffic, start_inflow, traffic_count, warm_up)

STEMS = (0, 2)  # the minor arm kept (0 south, 2 north): the east-west road keeps its priority
# manoeuvre -> (entry corner, exit corner) relative to the stem m, (corner - m) % 4
MANOEUVRES = {"minor_left": (0, 1), "minor_right": (0, 3), "major_left": (3, 0)}


def _network(access_length: float, stem: int) -> RoadNetwork:
    """The Intersection's network (``intersection._network``: nodes ``o{k}``, ``ir{k}``, ``il{k}``)
    without the arm opposite ``stem``: every lane that starts or ends on that arm is removed."""
    network = intersection._network(access_length)
    gone = {f"{node}{(stem + 2) % 4}" for node in ("o", "ir", "il")}
    for _from in list(network.graph):
        if _from in gone:
            del network.graph[_from]
            continue
        for _to in [t for t in network.graph[_from] if t in gone]:
            del network.graph[_from][_to]
    return network


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """Stem north or south; ego 10-40 m before the stop line (on the paper profile 30-40 m, after a
    warm-up of the traffic), turning left or right off the stem or left off the major road into it;
    goal 10-35 m down the exit. Traffic on every approach with a route to another arm."""
    paper = config.traffic_profile == "paper"
    access_length = float(rng.choice(intersection.ACCESS_LENGTHS))
    stem = int(rng.choice(STEMS))
    road = make_road(cached_layout(_network, access_length, stem), rng, regulate=True,
                     priority_only=paper and config.paper_traffic.priority_only)
    manoeuvre = str(rng.choice(list(MANOEUVRES)))
    entry, exit_ = ((stem + k) % 4 for k in MANOEUVRES[manoeuvre])
    arms = [k for k in range(4) if k != (stem + 2) % 4]
    routes = {k: [f"o{j}" for j in arms if j != k] for k in arms}
    approach = {k: (f"o{k}", f"ir{k}", 0) for k in arms}
    if paper:
        # the Intersection's paper traffic (intersection_env.py), three quarters of its count for three arms
        traffic = paper_traffic(config, "intersection")
        low, high = traffic.initial_count
        traffic = replace(traffic, initial_count=(3 * low // 4, 3 * high // 4))
        for k, share in zip(arms, rng.multinomial(paper_count(rng, traffic, config), [1 / 3] * 3)):
            spawn_traffic(road, rng, config, [(approach[k], 0.0, access_length - 15.0)], share,
                          destinations=routes[k], min_gap=traffic.inflow_gap, behaviour=traffic.behaviour)
        warm_up(road, traffic.warmup, config)
        road.vehicles = [v for v in road.vehicles if not v.crashed]
        distance = rng.uniform(*config.paper_traffic.intersection_ego_distance)
        ego = place_ego(road, approach[entry], access_length - distance, rng.uniform(*traffic.ego_speed))
        clear_around(road, ego.position, 20.0, keep=(ego,))
        start_inflow(road, rng, traffic, [(approach[k], routes[k]) for k in arms])
    else:
        ego = place_ego(road, approach[entry], access_length - rng.uniform(10.0, 40.0), rng.uniform(3.0, 9.0))
        # the Intersection's shares (22% per approach, 12% on the exits, just leaving) over three arms
        count = traffic_count(rng, 3, 8, config)
        for k, share in zip(arms + [None], rng.multinomial(count, [0.28] * 3 + [0.16])):
            if k is None:
                slots = [((f"il{j}", f"o{j}", 0), 0.0, 30.0) for j in arms]
                spawn_traffic(road, rng, config, slots, share, keep_clear=ego.position, clear_radius=20.0)
            else:
                spawn_traffic(road, rng, config, [(approach[k], 0.0, access_length - 2.0)], share,
                              destinations=routes[k], keep_clear=ego.position, clear_radius=20.0)
    goal, region = draw_goal(road, rng, (f"il{exit_}", f"o{exit_}", 0), 10.0, 35.0)
    return Scenario("tjunction", road, road.lane_graph, ego, goal, region, manoeuvre,
                    {"access_length": access_length, "stem": stem, "corner": entry})
