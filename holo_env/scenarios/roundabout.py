"""Roundabout: highway-env's four-way ring (1-2 lanes) with tangent entry/exit arcs; the goal is on any exit."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from holo_env.config import EnvConfig
from holo_env.lanes import FastCircularLane, FastStraightLane
from holo_env.scenarios.base import (LANE_WIDTH, SPEED_LIMIT, Scenario, cached_layout, draw_goal, make_road,
                                     paper_count, paper_traffic, place_ego, spawn_traffic, start_inflow,
                                     traffic_count)

RADIUS = 20.0  # [m] inner ring lane
ALPHA = 24.0  # [deg] half-angle of an entry / exit on the ring
ACCESS = 110.0  # [m] distance of the map's edge from the centre
DIRECTIONS = ("s", "e", "n", "w")  # in the ring's driving order
# Ring nodes in driving order; the angles at which each ring arc starts [deg]
RING_NODES = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")
RING_ANGLES = (90 - ALPHA, ALPHA, -ALPHA, -90 + ALPHA, -90 - ALPHA, -180 + ALPHA, -180 - ALPHA,
               -270 + ALPHA, -270 - ALPHA)
# (x, y) -> rotated (x, y) taking the south approach to each direction
ROTATIONS = {"s": np.array([[1, 0], [0, 1]]), "e": np.array([[0, 1], [-1, 0]]),
             "n": np.array([[-1, 0], [0, -1]]), "w": np.array([[0, -1], [1, 0]])}


def _connector_radius(ring_radius: float) -> float:
    """Radius [m] of the arc tangent to the ring at an entry/exit node and to the access road.

    highway-env joins its ring to the access roads with sine lanes that start ~6 m away from the
    ring (a gap that is neither lane); here a circular arc leaves the outer ring tangentially at
    the node and meets the access road (x = -2 m) tangentially: ``R (1 - sin(alpha)) = x_node - 2``.
    """
    return (ring_radius * np.sin(np.deg2rad(ALPHA)) - 2.0) / (1.0 - np.sin(np.deg2rad(ALPHA)))


def _network(n_ring: int) -> RoadNetwork:
    c, s, n = LineType.CONTINUOUS, LineType.STRIPED, LineType.NONE
    ring_lines = [[c, c]] if n_ring == 1 else [[c, s], [n, c]]
    net = RoadNetwork()
    for lane in range(n_ring):
        for k in range(8):
            net.add_lane(RING_NODES[k], RING_NODES[(k + 1) % 8], FastCircularLane(
                [0.0, 0.0], RADIUS + LANE_WIDTH * lane, np.deg2rad(RING_ANGLES[k]),
                np.deg2rad(RING_ANGLES[k + 1]), clockwise=False, line_types=ring_lines[lane],
                speed_limit=SPEED_LIMIT))
    outer = RADIUS + LANE_WIDTH * (n_ring - 1)
    radius = _connector_radius(outer)
    alpha = np.deg2rad(ALPHA)
    # South approach; the others are rotations of it. Exit node at 90 + alpha, entry at 90 - alpha.
    exit_node = outer * np.array([np.cos(np.pi / 2 + alpha), np.sin(np.pi / 2 + alpha)])
    join_y = exit_node[1] + radius * np.cos(alpha)  # [m] where the arcs meet the access road
    exit_centre = np.array([-2.0 - radius, join_y])
    entry_centre = np.array([2.0 + radius, join_y])
    kw = dict(speed_limit=SPEED_LIMIT)
    for d, angle in zip(DIRECTIONS, (0.0, -90.0, 180.0, 90.0)):
        rot, phase = ROTATIONS[d], np.deg2rad(angle)
        net.add_lane(f"{d}er", f"{d}es", FastStraightLane(rot @ [2, ACCESS], rot @ [2, join_y],
                                                      line_types=(s, c), **kw))
        net.add_lane(f"{d}es", f"{d}e", FastCircularLane(rot @ entry_centre, radius, np.pi + phase,
                                                     1.5 * np.pi - alpha + phase, clockwise=True,
                                                     line_types=(n, c), **kw))
        net.add_lane(f"{d}x", f"{d}xs", FastCircularLane(rot @ exit_centre, radius, alpha - np.pi / 2 + phase,
                                                     phase, clockwise=True, line_types=(n, c), **kw))
        net.add_lane(f"{d}xs", f"{d}xr", FastStraightLane(rot @ [-2, join_y], rot @ [-2, ACCESS],
                                                      line_types=(n, c), **kw))
    return net


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """Ego on a random approach 15-45 m before the entry arc; goal 5-30 m down exit 1, 2 or 3."""
    if config.traffic_profile == "paper":
        return _build_paper(rng, config)
    n_ring = int(rng.integers(1, 3))
    road = make_road(cached_layout(_network, n_ring), rng, regulate=True)
    entry = int(rng.integers(4))
    exit_number = int(rng.integers(1, 4))
    d_in, d_out = DIRECTIONS[entry], DIRECTIONS[(entry + exit_number) % 4]
    entry_length = road.network.get_lane((f"{d_in}er", f"{d_in}es", 0)).length
    ego = place_ego(road, (f"{d_in}er", f"{d_in}es", 0),
                    entry_length - rng.uniform(15.0, 45.0), rng.uniform(3.0, 9.0))
    goal, region = draw_goal(road, rng, (f"{d_out}xs", f"{d_out}xr", 0), 5.0, 30.0)

    ring = [((RING_NODES[k], RING_NODES[(k + 1) % 8], lane), 0.0, 10.0)
            for k in range(8) for lane in range(n_ring)]
    approaches = [((f"{d}er", f"{d}es", 0), 0.0, entry_length - 5.0) for d in DIRECTIONS if d != d_in]
    exits = [f"{d}xr" for d in DIRECTIONS]
    spawn_traffic(road, rng, config, ring + approaches, traffic_count(rng, 2, 8, config),
                  destinations=exits, keep_clear=ego.position, clear_radius=20.0)
    return Scenario("roundabout", road, road.lane_graph, ego, goal, region, f"exit_{exit_number}",
                    {"ring_lanes": n_ring, "entry": d_in, "exit": d_out})


def _build_paper(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """The default layout, ego and goal; highway-env's IDM / MOBIL, priority-only yielding, and
    inflow at the start of every approach (roundabout-v0 places 4-5 vehicles once)."""
    traffic = paper_traffic(config, "roundabout")
    n_ring = int(rng.integers(1, 3))
    road = make_road(cached_layout(_network, n_ring), rng, regulate=True,
                     priority_only=config.paper_traffic.priority_only)
    entry = int(rng.integers(4))
    exit_number = int(rng.integers(1, 4))
    d_in, d_out = DIRECTIONS[entry], DIRECTIONS[(entry + exit_number) % 4]
    entry_length = road.network.get_lane((f"{d_in}er", f"{d_in}es", 0)).length
    ego = place_ego(road, (f"{d_in}er", f"{d_in}es", 0), entry_length - rng.uniform(15.0, 45.0),
                    rng.uniform(*traffic.ego_speed))
    goal, region = draw_goal(road, rng, (f"{d_out}xs", f"{d_out}xr", 0), 5.0, 30.0)
    ring = [((RING_NODES[k], RING_NODES[(k + 1) % 8], lane), 0.0, 10.0)
            for k in range(8) for lane in range(n_ring)]
    approaches = [((f"{d}er", f"{d}es", 0), 0.0, entry_length - 5.0) for d in DIRECTIONS if d != d_in]
    exits = [f"{d}xr" for d in DIRECTIONS]
    spawn_traffic(road, rng, config, ring + approaches, paper_count(rng, traffic, config), destinations=exits,
                  keep_clear=ego.position, clear_radius=20.0, behaviour=traffic.behaviour)
    start_inflow(road, rng, traffic, [((f"{d}er", f"{d}es", 0), exits) for d in DIRECTIONS])
    return Scenario("roundabout", road, road.lane_graph, ego, goal, region, f"exit_{exit_number}",
                    {"ring_lanes": n_ring, "entry": d_in, "exit": d_out})
