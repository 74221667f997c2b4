"""Intersection: highway-env's four-way crossing with priorities; the goal is left, straight or right."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import RoadNetwork

from holo_env.config import EnvConfig
from holo_env.lanes import FastCircularLane, FastStraightLane
from holo_env.geometry import VEHICLE_LENGTH
from holo_env.scenarios.base import (LANE_WIDTH, SPEED_LIMIT, Scenario, cached_layout, clear_around, draw_goal,
                                     make_road, paper_count, paper_traffic, place_ego, spawn_traffic, start_inflow,
                                     traffic_count, warm_up)
from holo_env.traffic import spawn_vehicle

RIGHT_TURN_RADIUS = LANE_WIDTH + 5.0  # [m]
LEFT_TURN_RADIUS = RIGHT_TURN_RADIUS + LANE_WIDTH  # [m]
OUTER_DISTANCE = RIGHT_TURN_RADIUS + LANE_WIDTH / 2  # [m] from the centre to the stop line
ACCESS_LENGTHS = (70.0, 80.0, 90.0, 100.0)  # [m] approach lengths drawn per episode
EGO_REFERENCE_SPEED = 9.0  # [m/s] v*, the paper's top target speed (speed grid 0 / 4.5 / 9): the challenger's timing
TURNS = {"right": -1, "left": 1, "straight": 2}  # exit corner = (entry corner + shift) % 4


def _network(access_length: float) -> RoadNetwork:
    """highway-env's intersection (one lane per direction); the east-west road has priority.

    Nodes: ``o{k}`` map edge, ``ir{k}`` entry stop line, ``il{k}`` exit, for corners k = 0..3
    (0 south, 1 west, 2 north, 3 east).
    """
    n, c, s = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
    net = RoadNetwork()
    for corner in range(4):
        angle = np.radians(90 * corner)
        priority = 3 if corner % 2 else 1
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        kw = dict(priority=priority, speed_limit=SPEED_LIMIT)
        net.add_lane(f"o{corner}", f"ir{corner}", FastStraightLane(
            rot @ [LANE_WIDTH / 2, access_length + OUTER_DISTANCE], rot @ [LANE_WIDTH / 2, OUTER_DISTANCE],
            line_types=[s, c], **kw))
        net.add_lane(f"ir{corner}", f"il{(corner - 1) % 4}", FastCircularLane(
            rot @ [OUTER_DISTANCE, OUTER_DISTANCE], RIGHT_TURN_RADIUS, angle + np.radians(180),
            angle + np.radians(270), line_types=[n, c], **kw))
        net.add_lane(f"ir{corner}", f"il{(corner + 1) % 4}", FastCircularLane(
            rot @ [-LEFT_TURN_RADIUS + LANE_WIDTH / 2, LEFT_TURN_RADIUS - LANE_WIDTH / 2],
            LEFT_TURN_RADIUS, angle, angle + np.radians(-90), clockwise=False,
            line_types=[n, n], priority=priority - 1, speed_limit=SPEED_LIMIT))
        net.add_lane(f"ir{corner}", f"il{(corner + 2) % 4}", FastStraightLane(
            rot @ [LANE_WIDTH / 2, OUTER_DISTANCE], rot @ [LANE_WIDTH / 2, -OUTER_DISTANCE],
            line_types=[s, n], **kw))
        net.add_lane(f"il{(corner - 1) % 4}", f"o{(corner - 1) % 4}", FastStraightLane(
            rot @ np.flip([LANE_WIDTH / 2, OUTER_DISTANCE]),
            rot @ np.flip([LANE_WIDTH / 2, access_length + OUTER_DISTANCE]), line_types=[n, c], **kw))
    return net


def build(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """Ego 10-40 m before the stop line of a random corner; goal 10-35 m down the chosen exit."""
    if config.traffic_profile == "paper":
        return _build_paper(rng, config)
    access_length = float(rng.choice(ACCESS_LENGTHS))
    road = make_road(cached_layout(_network, access_length), rng, regulate=True)
    corner = int(rng.integers(4))
    turn = str(rng.choice(list(TURNS)))
    exit_corner = (corner + TURNS[turn]) % 4
    ego = place_ego(road, (f"o{corner}", f"ir{corner}", 0), access_length - rng.uniform(10.0, 40.0),
                    rng.uniform(3.0, 9.0))
    goal, region = draw_goal(road, rng, (f"il{exit_corner}", f"o{exit_corner}", 0), 10.0, 35.0)

    # Approaching traffic gets a route to another corner; traffic on the exits just leaves.
    count = traffic_count(rng, 3, 10, config)
    for k, share in enumerate(rng.multinomial(count, [0.22] * 4 + [0.12])):
        if k == 4:
            slots = [((f"il{j}", f"o{j}", 0), 0.0, 30.0) for j in range(4)]
            spawn_traffic(road, rng, config, slots, share, keep_clear=ego.position, clear_radius=20.0)
        else:
            spawn_traffic(road, rng, config, [((f"o{k}", f"ir{k}", 0), 0.0, access_length - 2.0)],
                          share, destinations=[f"o{j}" for j in range(4) if j != k],
                          keep_clear=ego.position, clear_radius=20.0)
    return Scenario("intersection", road, road.lane_graph, ego, goal, region, turn,
                    {"access_length": access_length, "corner": corner})


def _build_paper(rng: np.random.Generator, config: EnvConfig) -> Scenario:
    """highway-env's ``IntersectionEnv._make_vehicles`` on this layout: traffic on the approaches only
    (none on exits), a warm-up without the ego, the traffic within 20 m of the ego removed, a
    challenger timed to meet the ego, then inflow on every approach; ego 30-40 m before the stop line."""
    traffic = paper_traffic(config, "intersection")
    profile = config.paper_traffic
    access_length = float(rng.choice(ACCESS_LENGTHS))
    road = make_road(cached_layout(_network, access_length), rng, regulate=True, priority_only=profile.priority_only)
    corner = int(rng.integers(4))
    turn = str(rng.choice(list(TURNS)))
    exit_corner = (corner + TURNS[turn]) % 4
    count = paper_count(rng, traffic, config)
    for k, share in enumerate(rng.multinomial(count, [0.25] * 4)):
        # up to 15 m before the stop line, as intersection_env.py (5 + linspace(0, 80) of 100 m)
        spawn_traffic(road, rng, config, [((f"o{k}", f"ir{k}", 0), 0.0, access_length - 15.0)], share,
                      destinations=[f"o{j}" for j in range(4) if j != k], min_gap=traffic.inflow_gap,
                      behaviour=traffic.behaviour)
    warm_up(road, traffic.warmup, config)
    # a placement that crashed while warming up is not part of the episode (it would block the junction)
    road.vehicles = [v for v in road.vehicles if not v.crashed]
    ego_distance = rng.uniform(*profile.intersection_ego_distance)
    ego = place_ego(road, (f"o{corner}", f"ir{corner}", 0), access_length - ego_distance,
                    rng.uniform(*traffic.ego_speed))
    clear_around(road, ego.position, 20.0, keep=(ego,))  # intersection_env.py: "Prevent early collisions"
    if profile.intersection_challenger:
        # Straight on, from an approach with priority over the ego: on the minor road from the next
        # corner (its path crosses the ego's straight and left turns and joins its right-turn exit),
        # on the main road from the opposite corner (it has priority over the ego's left turn). As
        # far from its stop line as it drives in the time the ego needs at v* (intersection_env.py:
        # both ~35 m out, at 8 and ~9 m/s; its challenger's approach is drawn at random).
        source = (corner + 1) % 4 if corner % 2 == 0 else (corner + 2) % 4
        target_speed = rng.uniform(*traffic.behaviour.target_speed)
        distance = ego_distance * target_speed / EGO_REFERENCE_SPEED + rng.normal(0.0, 1.0)
        s = float(np.clip(access_length - distance, 0.0, access_length - VEHICLE_LENGTH))
        # it takes its place: traffic within the gap of it on its approach makes way (highway-env
        # drops the challenger instead, which in this denser traffic left 36 of 40 episodes without one)
        lane = road.network.get_lane((f"o{source}", f"ir{source}", 0))
        clear_around(road, lane.position(s, 0.0), traffic.inflow_gap, keep=(ego,))
        challenger = spawn_vehicle(road, rng, traffic, (f"o{source}", f"ir{source}", 0), s,
                                   (f"o{(source + 2) % 4}",), gap=traffic.inflow_gap, speed_share=1.0)
        if challenger is not None:
            challenger.target_speed = challenger.cruise_speed = target_speed
            challenger.speed = target_speed
    goal, region = draw_goal(road, rng, (f"il{exit_corner}", f"o{exit_corner}", 0), 10.0, 35.0)
    start_inflow(road, rng, traffic, [((f"o{k}", f"ir{k}", 0), [f"o{j}" for j in range(4) if j != k])
                                      for k in range(4)])
    return Scenario("intersection", road, road.lane_graph, ego, goal, region, turn,
                    {"access_length": access_length, "corner": corner})
