"""Lane drop (held out): a 2-3 lane road loses its left or right lane; the ego, in the ending lane,
must zip into the traffic of the lane beside it before the barrier or the works zone."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.objects import Obstacle

from holo_env.config import EnvConfig
from holo_env.lanes import FastStraightLane
from holo_env.scenarios.base import (LANE_WIDTH, SPEED_LIMIT, Scenario, cached_layout, draw_goal, make_road,
                                     paper_count, paper_traffic, place_ego, spawn_traffic, start_inflow,
                                     traffic_count)

DROP_POSITIONS = (100.0, 130.0)  # [m] where the lane ends (node b), drawn per episode
AFTER = 100.0  # [m] the narrower road after the drop
SIDES = ("left", "right")  # which lane ends
CLOSURES = ("barrier", "works")  # one obstacle at the lane's end, or a works zone closing its last metres
WORKS_LENGTH = 20.0  # [m] the works zone: an obstacle every WORKS_SPACING over the lane's last metres
WORKS_SPACING = 5.0  # [m]
# [m] the goal's region past the drop: room for a second lane change after the zip (at 15-50 m the
# expert missed a goal two lanes from the ending one in 1 of 100 episodes)
GOAL_AFTER = (25.0, 70.0)


def _network(n_lanes: int, side: str, drop: float) -> RoadNetwork:
    """One road a->b of ``n_lanes`` lanes (0 leftmost), of which lane 0 (``side="left"``) or the last
    ends at ``drop`` and the others run ``AFTER`` metres on.

    One road, not a road per section: highway-env's IDM and MOBIL look for neighbours on the vehicle's
    own road only, so at a node traffic that just crossed it changes lanes blind to the vehicles
    behind it on the section before (with a road per section, 2 of 100 episodes had the expert hit
    by such a cut-in at the drop). Lanes of a road share their longitudinal coordinate, as the lane
    graph's lane changes assume. The ending lane is ``forbidden`` to traffic's MOBIL (highway-env's
    flag, as the Merge's ramp): traffic leaves it but never enters it.
    """
    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    ending = 0 if side == "left" else n_lanes - 1
    net = RoadNetwork()
    for i in range(n_lanes):
        y = i * LANE_WIDTH
        net.add_lane("a", "b", FastStraightLane([0.0, y], [drop if i == ending else drop + AFTER, y],
                                                line_types=[c if i == 0 else n, c if i == n_lanes - 1 else s],
                                                forbidden=i == ending, speed_limit=SPEED_LIMIT))
    return net


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """2-3 lanes, the left or the right one ending 100 or 130 m in (closed by a barrier at its end or a
    20 m works zone); ego 20-60 m in, in the ending lane; goal 25-70 m past the drop in any lane left;
    traffic in those lanes. On the paper profile the Merge's traffic (count per lane, inflow at the start
    of every lane that goes on)."""
    paper = config.traffic_profile == "paper"
    traffic = paper_traffic(config, "merge") if paper else None
    n_lanes = int(rng.integers(2, 4))
    side = str(rng.choice(SIDES))
    drop = float(rng.choice(DROP_POSITIONS))
    closure = str(rng.choice(CLOSURES))
    road = make_road(cached_layout(_network, n_lanes, side, drop), rng,
                     priority_only=paper and config.paper_traffic.priority_only)
    ending = ("a", "b", 0 if side == "left" else n_lanes - 1)
    lane = road.network.get_lane(ending)
    # The closure: fixed obstacles in the planner's neighbours (the lane graph only shows the lane end).
    stops = [drop] if closure == "barrier" else np.arange(drop - WORKS_LENGTH, drop + 1e-6, WORKS_SPACING)
    road.objects.extend(Obstacle(road, lane.position(float(x), 0.0)) for x in stops)

    ego = place_ego(road, ending, rng.uniform(20.0, 60.0), rng.uniform(*traffic.ego_speed) if paper else rng.uniform(3.0, 9.0))
    kept = [i for i in range(n_lanes) if i != ending[2]]
    goal, region = draw_goal(road, rng, ("a", "b", int(rng.choice(kept))), drop + GOAL_AFTER[0], drop + GOAL_AFTER[1])
    # Traffic in the lanes that go on only: in the ending lane it queued at the closure and, pulling
    # out at a standstill, stuck across both lanes (highway-env's bicycle cannot turn in place), which
    # froze the road in 1 of 100 expert episodes. The ego zips into these lanes' traffic.
    slots = [(("a", "b", i), 0.0, drop - WORKS_LENGTH - 10.0) for i in kept]
    slots += [(("a", "b", i), drop, drop + AFTER - 40.0) for i in kept]
    count = sum(paper_count(rng, traffic, config) for _ in kept) if paper else \
        traffic_count(rng, n_lanes, 3 * n_lanes, config)
    spawn_traffic(road, rng, config, slots, count, keep_clear=ego.position,
                  behaviour=traffic.behaviour if paper else None)
    if paper:
        start_inflow(road, rng, traffic, [(("a", "b", i), ()) for i in kept])
    return Scenario("lane_drop", road, road.lane_graph, ego, goal, region, "zip_right" if side == "left" else "zip_left",
                    {"lanes": n_lanes, "side": side, "drop": drop, "closure": closure})
