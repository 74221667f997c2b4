"""Exit (held out): a 2-4 lane highway with an off-ramp on the right; the ego starts two to four lanes
from it and must cross the traffic into the deceleration lane before the ramp leaves."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from holo_env.config import EnvConfig
from holo_env.lanes import FastCircularLane, FastStraightLane
from holo_env.scenarios.base import (LANE_WIDTH, SPEED_LIMIT, Scenario, cached_layout, draw_goal, make_road,
                                     paper_count, paper_traffic, place_ego, spawn_traffic, start_inflow,
                                     traffic_count)

APPROACH = 80.0  # [m] highway before the deceleration lane (node b)
DECELERATION_LENGTHS = (50.0, 80.0)  # [m] deceleration lane b->c, drawn per episode
AFTER = 100.0  # [m] highway after the ramp leaves (c->d)
RAMP_RADIUS = 40.0  # [m] the ramp's arc c->e ...
RAMP_ANGLE = np.deg2rad(30.0)  # ... turning right by this much (5.4 m off the highway at its end)
RAMP_OUT = 50.0  # [m] the straight ramp e->f, where the goal lies


def _network(n_lanes: int, deceleration: float) -> RoadNetwork:
    """Highway a->b->c->d (lane 0 leftmost), deceleration lane b->c (lane ``n_lanes``), ramp c->e->f.

    The deceleration lane is ``forbidden`` to traffic's MOBIL (highway-env's flag, as the Merge's ramp),
    so only the traffic placed on it exits; the ego may change into it (the lane graph's lines decide).
    """
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    x_b, x_c = APPROACH, APPROACH + deceleration
    net = RoadNetwork()
    kw = dict(speed_limit=SPEED_LIMIT)
    for i in range(n_lanes):
        y = i * LANE_WIDTH
        left, right = c if i == 0 else n, c if i == n_lanes - 1 else s
        net.add_lane("a", "b", FastStraightLane([0.0, y], [x_b, y], line_types=[left, right], **kw))
        net.add_lane("b", "c", FastStraightLane([x_b, y], [x_c, y], line_types=[left, s], **kw))
        net.add_lane("c", "d", FastStraightLane([x_c, y], [x_c + AFTER, y], line_types=[left, right], **kw))
    y = n_lanes * LANE_WIDTH
    net.add_lane("b", "c", FastStraightLane([x_b, y], [x_c, y], line_types=[n, c], forbidden=True, **kw))
    arc = FastCircularLane([x_c, y + RAMP_RADIUS], RAMP_RADIUS, -np.pi / 2, -np.pi / 2 + RAMP_ANGLE,
                           clockwise=True, line_types=[c, c], forbidden=True, **kw)
    net.add_lane("c", "e", arc)
    end = arc.position(arc.length, 0.0)
    net.add_lane("e", "f", FastStraightLane(end, end + RAMP_OUT * np.array([np.cos(RAMP_ANGLE), np.sin(RAMP_ANGLE)]),
                                            line_types=[c, c], forbidden=True, **kw))
    return net


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """2-4 lanes; ego 10-40 m into the highway, in a lane two or more changes from the deceleration
    lane; goal 5-30 m down the straight ramp. Through traffic on every highway lane, 0-2 vehicles
    exiting; on the paper profile the Straight's traffic (count per lane, inflow on every lane)."""
    paper = config.traffic_profile == "paper"
    traffic = paper_traffic(config, "straight") if paper else None
    n_lanes = int(rng.integers(2, 5))
    deceleration = float(rng.choice(DECELERATION_LENGTHS))
    road = make_road(cached_layout(_network, n_lanes, deceleration), rng,
                     priority_only=paper and config.paper_traffic.priority_only)
    # highway-env's IDM / MOBIL see the vehicles of the next and the previous section too: else a
    # vehicle that just crossed node b or c changes lanes blind to those behind it, before the node
    # (3 of 100 expert episodes ended in such a cut-in, into the ego or into another vehicle). The
    # price: near c the ramp's vehicles count as ahead in every lane (highway-env connects each lane
    # to every next road), so through traffic may brake for a vehicle on the ramp.
    road.neighbour_vehicles_connected_lanes = True
    ego_lane = int(rng.integers(n_lanes - 1))
    ego = place_ego(road, ("a", "b", ego_lane), rng.uniform(10.0, 40.0),
                    rng.uniform(*traffic.ego_speed) if paper else rng.uniform(3.0, 9.0))
    goal, region = draw_goal(road, rng, ("e", "f", 0), 5.0, 30.0)
    changes = n_lanes - ego_lane  # into the deceleration lane

    highway = [(("a", "b", i), 0.0, APPROACH) for i in range(n_lanes)]
    highway += [(("b", "c", i), 0.0, deceleration) for i in range(n_lanes)]
    highway += [(("c", "d", i), 0.0, AFTER - 40.0) for i in range(n_lanes)]
    exiting = [(("b", "c", n_lanes), 0.0, deceleration - 5.0), (("c", "e", 0), 0.0, RAMP_RADIUS * RAMP_ANGLE)]
    behaviour = traffic.behaviour if paper else None
    count = sum(paper_count(rng, traffic, config) for _ in range(n_lanes)) if paper else \
        traffic_count(rng, n_lanes, 3 * n_lanes, config)
    spawn_traffic(road, rng, config, highway, count, keep_clear=ego.position, behaviour=behaviour)
    through = len(road.vehicles)
    spawn_traffic(road, rng, config, exiting, traffic_count(rng, 0, 2, config), keep_clear=ego.position,
                  behaviour=behaviour)
    for vehicle in road.vehicles[through:]:  # placed to exit: it keeps to the deceleration lane
        vehicle.enable_lane_change = False
    if paper:
        start_inflow(road, rng, traffic, [(("a", "b", i), ()) for i in range(n_lanes)])
    return Scenario("exit", road, road.lane_graph, ego, goal, region, f"exit_{changes}_changes",
                    {"lanes": n_lanes, "deceleration_length": deceleration, "lane_changes": changes})
