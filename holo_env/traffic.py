"""Traffic on highway-env: a faster ``Road``, IDM/MOBIL vehicles with per-instance behaviour, the ego.

highway-env is the base here, overridden only where it is slow or leaks state:

- ``Vehicle.on_state_update`` searches *every* lane of the map for the closest one, each frame,
  for each vehicle. A vehicle that follows lanes can only be on its lane, the side lanes or the
  successors, so ``TrafficVehicle`` searches those (the ego uses the vectorised lane graph).
- ``Road.step`` tests collisions pair by pair with polygon clipping; ``FastRoad`` runs the batched
  SAT test of ``holo_env.geometry`` (the planner's own collision model) over all pairs at once.
- ``RegulatedRoad.is_conflict_possible`` deep-copies vehicles to predict them; ``FastRoad``
  predicts all vehicles at constant velocity at once and lets the lower-priority one yield.
- ``IntersectionEnv`` sets IDM parameters on the *class*, for the whole process. Here every
  behaviour parameter is an instance attribute drawn per vehicle (``BehaviourRanges``).
- ``Road.act`` / ``Road.step`` call each vehicle in turn and ``Road.neighbour_vehicles`` scans every
  vehicle per query (O(N^2) per sub-step). From ``FastRoad.BATCH_MIN`` traffic vehicles up the
  sub-step runs over arrays of all of them in compiled loops (``holo_env.traffic_step``,
  ``holo_env.traffic_kernels``, leaders from ``holo_env.neighbours``), with the same results bit for
  bit as ``TrafficVehicle``'s per-vehicle methods (highway-env's, in scalar math), which run below.

Two traffic profiles (``EnvConfig.traffic_profile``): ``"default"``, this project's traffic since
its start (placed once, gentle, with a "committed" right of way), and ``"paper"``
(``PaperTraffic``): highway-env's own envs as the paper used them, continuous inflow
(``Inflow``), priority-only yielding and highway-env's IDM / MOBIL parameters, calibrated with
vanilla MPPI against the paper's Table I (``studies/results/paper_traffic.md``).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, replace

import numpy as np
from highway_env.road.road import Road
from highway_env.utils import not_zero
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from holo_env import traffic_kernels as kernels
from holo_env.geometry import HALF_WHEELBASE, VEHICLE_LENGTH, VEHICLE_WIDTH, rectangles_overlap
from holo_env.lane_graph import LaneGraph
from holo_env.lane_table import LaneTable
from holo_env.lanes import FastCircularLane, FastStraightLane
from holo_env.neighbours import NeighbourIndex
from holo_env.traffic_step import move, steer_and_accelerate
from holo_env.validation import is_finite_real


@dataclass(frozen=True)
class BehaviourRanges:
    """Uniform ranges of per-vehicle IDM / MOBIL parameters (highway-env's names, set per instance).

    The defaults are the "default" traffic profile's: gentler than highway-env's (its IDMVehicle has
    comfort acceleration 3 / -5 m/s^2, jam distance 10 m, time headway 1.5 s, politeness 0, MOBIL
    gain 0.2 m/s^2; ``IntersectionEnv`` sets 6 / -3 m/s^2 and 7 m), with target speeds for the
    0-10 m/s of these urban scenarios. ``HIGHWAY_ENV_BEHAVIOUR`` is highway-env's own.
    """

    target_speed: tuple[float, float] = (4.0, 9.0)  # [m/s]
    time_wanted: tuple[float, float] = (1.0, 2.0)  # [s] IDM time headway
    distance_wanted: tuple[float, float] = (6.0, 10.0)  # [m] IDM jam distance (incl. 5 m length)
    comfort_acc_max: tuple[float, float] = (2.0, 4.0)  # [m/s^2]
    comfort_acc_min: tuple[float, float] = (-5.0, -3.0)  # [m/s^2]
    delta: tuple[float, float] = (3.5, 4.5)  # IDM velocity exponent
    politeness: tuple[float, float] = (0.0, 0.5)  # MOBIL
    lane_change_min_acc_gain: tuple[float, float] = (0.1, 0.3)  # [m/s^2] MOBIL

    def __post_init__(self):
        for name, (inside, interval, why) in _BEHAVIOUR_BOUNDS.items():
            pair = getattr(self, name)
            values = tuple(pair) if isinstance(pair, (tuple, list, np.ndarray)) else ()
            if not (len(values) == 2 and all(is_finite_real(v) and inside(v) for v in values)
                    and values[0] <= values[1]):
                raise ValueError(f"BehaviourRanges.{name} must be a range (low, high) with low <= high, both "
                                 f"finite and in {interval} ({why}), got {pair!r}; a fixed value v is (v, v)")
            object.__setattr__(self, name, (float(values[0]), float(values[1])))  # hashable, as the defaults


# name -> (test of both ends of the range, the valid interval in words, why)
_BEHAVIOUR_BOUNDS = {
    "target_speed": (lambda v: v >= 0, "[0, inf)", "m/s; traffic never reverses"),
    "time_wanted": (lambda v: v >= 0, "[0, inf)", "s, IDM's time headway"),
    # highway-env's IDM gap is centre to centre: a shorter jam distance queues inside the vehicle ahead
    "distance_wanted": (lambda v: v >= VEHICLE_LENGTH, f"[{VEHICLE_LENGTH:g}, inf)",
                        "m, IDM's jam distance centre to centre: at least a vehicle length"),
    # IDM's desired gap divides by sqrt(-comfort_acc_max * comfort_acc_min)
    "comfort_acc_max": (lambda v: v > 0, "(0, inf)", "m/s^2, IDM's acceleration"),
    "comfort_acc_min": (lambda v: v < 0, "(-inf, 0)", "m/s^2, IDM's deceleration"),
    "delta": (lambda v: v > 0, "(0, inf)", "IDM's velocity exponent"),
    "politeness": (lambda v: 0 <= v <= 1, "[0, 1]", "MOBIL's politeness factor"),
    "lane_change_min_acc_gain": (lambda v: v >= 0, "[0, inf)", "m/s^2, MOBIL's threshold"),
}


# highway-env 1.12.1 ``vehicle/behavior.py`` ``IDMVehicle`` class defaults (DELTA is drawn in
# DELTA_RANGE by ``randomize_behavior``); target speeds are the scenario's, set by ``ScenarioTraffic``.
HIGHWAY_ENV_BEHAVIOUR = BehaviourRanges(
    target_speed=(7.0, 9.0),  # highway-env's intersection-v0 spawns at 8 +- 1 m/s; see ScenarioTraffic
    time_wanted=(1.5, 1.5),  # TIME_WANTED = 1.5 s
    distance_wanted=(10.0, 10.0),  # DISTANCE_WANTED = 5 + LENGTH = 10 m
    comfort_acc_max=(3.0, 3.0),  # COMFORT_ACC_MAX = 3 m/s^2
    comfort_acc_min=(-5.0, -5.0),  # COMFORT_ACC_MIN = -5 m/s^2
    delta=(3.5, 4.5),  # DELTA_RANGE = [3.5, 4.5]
    politeness=(0.0, 0.0),  # POLITENESS = 0
    lane_change_min_acc_gain=(0.2, 0.2),  # LANE_CHANGE_MIN_ACC_GAIN = 0.2 m/s^2
)


@dataclass(frozen=True)
class ScenarioTraffic:
    """One scenario's traffic on the "paper" profile (``PaperTraffic``).

    Inflow is a Poisson process per source (an approach, a ring entry, a highway lane or the ramp):
    each simulation step a source spawns with probability ``inflow_rate * dt`` a vehicle at
    ``inflow_s`` of its lane, dropped when it would come closer than ``inflow_gap`` to any vehicle
    (highway-env's ``IntersectionEnv._spawn_vehicle``: p = 0.6 per 1 Hz step, dropped within 15 m).
    Vehicles leave the map at the end of a dead-end lane (``FastRoad.remove_finished_vehicles``).
    """

    behaviour: BehaviourRanges = HIGHWAY_ENV_BEHAVIOUR
    """IDM / MOBIL ranges of this scenario's traffic (highway-env's, see each scenario's profile)."""
    initial_count: tuple[int, int] = (0, 0)
    """Vehicles placed at reset, drawn uniformly in the range (before ``warmup``); per lane in
    Straight and Merge (on the highway; the ramp has 0-2), in all in the Roundabout and the Intersection."""
    inflow_rate: float = 0.0
    """[1/s] spawn rate per source."""
    inflow_gap: float = 15.0
    """[m] a spawn closer than this to any vehicle (the ego included) is dropped (highway-env: 15 m)."""
    inflow_s: float = 5.0
    """[m] where on its source lane a vehicle enters (highway-env: 5 m into the approach)."""
    entry_speed: tuple[float, float] = (0.8, 1.0)
    """Speed of a new vehicle as a share of its target speed, drawn uniformly."""
    warmup: float = 0.0
    """[s] traffic simulated before the ego appears (highway-env's intersection: 3 s)."""
    ego_speed: tuple[float, float] = (3.0, 9.0)
    """[m/s] the ego's initial speed, drawn uniformly (the default profile's 3-9 m/s)."""
    time_limit: float = 20.0
    """[s] episode truncation on this profile."""

    def __post_init__(self):
        for name in ("initial_count", "entry_speed", "ego_speed"):  # lists (from JSON, gym.make kwargs) become tuples: hashable
            value = getattr(self, name)
            if not (isinstance(value, (tuple, list)) and len(value) == 2):
                raise ValueError(f"ScenarioTraffic.{name} must be a pair (low, high), got {value!r}")
            object.__setattr__(self, name, tuple(value))
        low, high = self.initial_count
        if not (isinstance(low, (int, np.integer)) and isinstance(high, (int, np.integer))
                and not isinstance(low, bool) and 0 <= low <= high <= 40):
            raise ValueError(f"ScenarioTraffic.initial_count must be (low, high) integers with "
                             f"0 <= low <= high <= 40, got {self.initial_count!r}")
        for name, low_bound in (("inflow_rate", 0.0), ("inflow_s", 0.0), ("warmup", 0.0)):
            value = getattr(self, name)
            if not (is_finite_real(value) and low_bound <= value <= 100.0):
                raise ValueError(f"ScenarioTraffic.{name} must be in [{low_bound:g}, 100], got {value!r}")
        if not (is_finite_real(self.inflow_gap) and VEHICLE_LENGTH <= self.inflow_gap <= 100.0):
            raise ValueError(f"ScenarioTraffic.inflow_gap must be in [{VEHICLE_LENGTH:g}, 100] m (at least "
                             f"a vehicle length, so no spawn overlaps), got {self.inflow_gap!r}")
        lo, hi = self.entry_speed
        if not (is_finite_real(lo) and is_finite_real(hi) and 0.0 <= lo <= hi <= 1.0):
            raise ValueError(f"ScenarioTraffic.entry_speed must be (low, high) in [0, 1], got {self.entry_speed!r}")
        lo, hi = self.ego_speed
        if not (is_finite_real(lo) and is_finite_real(hi) and 0.0 <= lo <= hi <= 10.0):
            raise ValueError(f"ScenarioTraffic.ego_speed must be (low, high) in [0, 10] m/s, got {self.ego_speed!r}")
        if not (is_finite_real(self.time_limit) and self.time_limit > 0):
            raise ValueError(f"ScenarioTraffic.time_limit must be > 0 s, got {self.time_limit!r}")


def _behaviour(**changes) -> BehaviourRanges:
    return replace(HIGHWAY_ENV_BEHAVIOUR, **changes)


@dataclass(frozen=True)
class PaperTraffic:
    """The "paper" traffic profile: highway-env 1.12.1's envs at the paper's ego speeds.

    Each value says where it comes from: a highway-env file and default, or "calibrated" with the
    step of ``studies/results/paper_traffic.md`` that set it (vanilla MPPI with the paper's
    setup against the paper's Table I: Straight 85, Merge 59, Roundabout 56, Intersection 31).
    Stock highway and merge traffic drives at 20-31 m/s, which the paper's ego (v* = 9 m/s) could
    never keep up with: there the target speeds stay under the 10 m/s limit of these roads.
    """

    straight: ScenarioTraffic = ScenarioTraffic(
        behaviour=_behaviour(target_speed=(4.0, 9.0)),  # the default profile's speeds
        initial_count=(2, 4),  # per lane; calibrated (step 2: 1-3 gave MPPI 95, 2-12 gave 67.5)
        inflow_rate=0.1,  # [1/s] per lane, at the road's start; calibrated (step 2)
        inflow_s=0.0,
        time_limit=20.0)  # the default's: farthest goal ~120 m, 13 s at 9 m/s (highway-v0: 40 s at 20-30 m/s)
    merge: ScenarioTraffic = ScenarioTraffic(
        # under the 10 m/s limit (merge-v0: 29-31.5 m/s); calibrated (step 17): the default profile's
        # 4-9 m/s, as Straight's (8-10 m/s made it far easier, step 15)
        behaviour=_behaviour(target_speed=(4.0, 9.0)),
        initial_count=(4, 8),  # per highway lane; calibrated (step 17; merge-v0: 3 on 2 lanes)
        inflow_rate=0.3,  # [1/s] per highway lane and the ramp, at their start; calibrated (step 17)
        inflow_s=0.0,
        time_limit=36.0)  # farthest goal ~270 m at 9 m/s: 30 s (merge-v0: 40 s)
    roundabout: ScenarioTraffic = ScenarioTraffic(
        behaviour=_behaviour(target_speed=(7.0, 9.0)),  # under the limit (roundabout-v0: 16 +- 2 m/s)
        initial_count=(2, 8),  # the default profile's (roundabout-v0: 4-5)
        inflow_rate=0.1,  # [1/s] per approach, at its start; step 0's value, kept (MPPI 52.5 at steps 0, 1, 6)
        inflow_s=0.0,
        time_limit=25.0)  # farthest goal (exit 3) ~180 m: 20 s at 9 m/s (roundabout-v0: 11-17 s)
    intersection: ScenarioTraffic = ScenarioTraffic(
        # intersection_env.py _make_vehicles: DISTANCE_WANTED 7, COMFORT_ACC_MAX 6, COMFORT_ACC_MIN -3;
        # target speeds 7-9 m/s (its spawns: 8 +- 1 m/s)
        behaviour=_behaviour(distance_wanted=(7.0, 7.0), comfort_acc_max=(6.0, 6.0), comfort_acc_min=(-3.0, -3.0)),
        initial_count=(14, 20),  # calibrated (steps 5-12; intersection-v0: 9 draws with p = 0.6, + the challenger)
        inflow_rate=0.3,  # [1/s] per approach; calibrated (step 1; intersection-v0: p = 0.6 per 1 Hz step, 4 approaches)
        inflow_gap=15.0,  # intersection_env.py _spawn_vehicle: dropped within 15 m
        inflow_s=5.0,  # intersection_env.py _spawn_vehicle: longitudinal 5 + N(0, 1) m
        warmup=3.0,  # intersection_env.py _make_vehicles: simulation_steps = 3 [s]
        ego_speed=(7.0, 9.0),  # calibrated (step 3; intersection-v0: the lane's limit, 10 m/s)
        time_limit=18.0)  # calibrated (step 7; intersection-v0: 13 s): the farthest goal, ~97 m, is 10.8 s at 9 m/s
    intersection_challenger: bool = True
    """intersection_env.py ``_make_vehicles``: a "challenger" on a crossing approach, going straight,
    timed to meet the ego at the conflict point (here: from the approach whose straight path crosses
    every turn of the ego, as far from the junction as the ego at v*)."""
    intersection_ego_distance: tuple[float, float] = (30.0, 40.0)
    """[m] ego before the stop line (intersection-v0: 60 + 5 N(1, 1) m into a 100 m approach, ~35 m)."""
    merge_sections: tuple[float, float, float, float] = (150.0, 80.0, 80.0, 150.0)
    """[m] ramp, converge, merge, after (merge_env.py ``_make_road``: ends = [150, 80, 80, 150])."""
    priority_only: bool = True
    """Yield by lane priority, then the one behind (highway-env's ``RegulatedRoad.respect_priorities``):
    no "committed" right of way for a vehicle (the ego) that entered against priority."""

    def __post_init__(self):
        for name in ("straight", "merge", "roundabout", "intersection"):
            if not isinstance(getattr(self, name), ScenarioTraffic):
                raise ValueError(f"PaperTraffic.{name} must be a ScenarioTraffic, got {getattr(self, name)!r}")
        for name in ("intersection_ego_distance", "merge_sections"):
            value = getattr(self, name)
            if not isinstance(value, (tuple, list)):
                raise ValueError(f"PaperTraffic.{name} must be a tuple, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        lo, hi = self.intersection_ego_distance
        if not (is_finite_real(lo) and is_finite_real(hi) and 5.0 <= lo <= hi <= 60.0):
            raise ValueError(f"PaperTraffic.intersection_ego_distance must be (low, high) in [5, 60] m, "
                             f"got {self.intersection_ego_distance!r}")
        sections = tuple(self.merge_sections)
        if not (len(sections) == 4 and all(is_finite_real(x) and 20.0 <= x <= 500.0 for x in sections)):
            raise ValueError(f"PaperTraffic.merge_sections must be 4 lengths in [20, 500] m (ramp, converge, "
                             f"merge, after), got {self.merge_sections!r}")

    def scenario(self, name: str) -> ScenarioTraffic:
        return getattr(self, name)

    @property
    def time_limits(self) -> dict[str, float]:
        """[s] the profile's time limit per scenario (``EnvConfig.time_limit`` when not given)."""
        return {name: self.scenario(name).time_limit for name in ("straight", "merge", "roundabout", "intersection")}


class Inflow:
    """Continuous inflow: vehicles entering at ``ScenarioTraffic.inflow_s`` of each source lane.

    :param sources: ``(lane_index, destinations)`` per source; ``destinations`` the nodes a new
        vehicle plans a route to (one drawn), ``()`` for none (it follows the road).
    :param rng: the inflow's own generator (drawn from the episode's at reset).
    ``attempts`` / ``spawned`` count the Poisson arrivals and the vehicles that entered (in all,
    and per source in ``attempts_by_source`` / ``spawned_by_source``).
    """

    def __init__(self, road: "FastRoad", sources, traffic: ScenarioTraffic, rng: np.random.Generator):
        self.sources = [(lane_index, tuple(destinations)) for lane_index, destinations in sources]
        self.traffic = traffic
        self.rng = rng
        self.attempts_by_source = [0] * len(self.sources)
        self.spawned_by_source = [0] * len(self.sources)

    @property
    def attempts(self) -> int:
        return sum(self.attempts_by_source)

    @property
    def spawned(self) -> int:
        return sum(self.spawned_by_source)

    def step(self, road: "FastRoad", dt: float) -> None:
        p = self.traffic.inflow_rate * dt
        if p <= 0:
            return
        for i, (lane_index, destinations) in enumerate(self.sources):
            if self.rng.random() < p:  # uniform() on [0, 1): the same draw, a quarter of its cost
                self.attempts_by_source[i] += 1
                if spawn_vehicle(road, self.rng, self.traffic, lane_index, self.traffic.inflow_s,
                                 destinations, self.traffic.inflow_gap) is not None:
                    self.spawned_by_source[i] += 1


def spawn_vehicle(road: "FastRoad", rng: np.random.Generator, traffic: ScenarioTraffic, lane_index,
                  s: float, destinations=(), gap: float = 15.0, speed_share=None):
    """One IDM vehicle at ``s`` on a lane, unless a vehicle (the ego included) is in the way (then ``None``).

    In the way: within ``gap`` and in this lane or overlapping it (highway-env drops a spawn within
    15 m of any vehicle; its approaches are far apart, here the neighbour lanes of a multi-lane road
    are 4 m away), or, anywhere else, overlapping the new vehicle's box grown by 1 m on each side.
    """
    lane = road.network.get_lane(lane_index)
    position = lane.position(s, 0.0)
    heading = lane.heading_at(s)
    band = 0.5 * lane.width_at(s) + 0.5 * VEHICLE_WIDTH  # a vehicle centred closer overlaps the lane
    for v in road.vehicles:
        distance = float(np.hypot(*(v.position - position)))
        if distance >= gap:
            continue
        if abs(lane.local_coordinates(v.position)[1]) < band or rectangles_overlap(
                position[None], np.array([heading]), np.array([[VEHICLE_LENGTH + 2.0, VEHICLE_WIDTH + 2.0]]),
                v.position[None], np.array([v.heading]), np.array([[v.LENGTH, v.WIDTH]]))[0]:
            return None
    return add_vehicle(road, rng, lane_index, lane, position, heading, traffic.behaviour, traffic.entry_speed,
                       destinations, speed_share)


def add_vehicle(road: "FastRoad", rng: np.random.Generator, lane_index, lane, position, heading, behaviour,
                speed_range, destinations=(), speed_share=None) -> "TrafficVehicle":
    """An IDM vehicle on ``lane`` at ``position``, added to ``road``: its behaviour drawn from
    ``behaviour``, its speed a share of its target speed (``speed_share``, else drawn from
    ``speed_range``), its route to one of ``destinations`` (drawn) if any. The draws come in that
    order, whichever scenario places it (the recorded default episodes depend on it)."""
    # made off the road: its lane is given, not searched; IDMVehicle's timer (np.sum(position) * pi
    # % LANE_CHANGE_DELAY) on floats, numpy's sum of two being their sum
    x, y = float(position[0]), float(position[1])
    timer = ((x + y) * np.pi) % TrafficVehicle.LANE_CHANGE_DELAY
    vehicle = TrafficVehicle(None, position, heading, 0.0, timer=timer)
    vehicle.road = road
    vehicle.set_behaviour(rng, behaviour)
    share = rng.uniform(*speed_range) if speed_share is None else speed_share
    vehicle.speed = share * vehicle.target_speed
    vehicle.lane_index = lane_index
    vehicle.lane = lane
    vehicle.target_lane_index = lane_index
    if destinations:
        vehicle.plan_route_to(destinations[rng.integers(len(destinations))])
    road.vehicles.append(vehicle)
    return vehicle


LOCAL_SEARCH_LIMIT = 4.0  # [m] beyond this lane distance a vehicle's lane is searched map-wide


class EgoVehicle(Vehicle):
    """The controlled vehicle: highway-env's kinematic bicycle, with its lane found by the lane graph.

    ``between_controls``: set by the env on the substeps before the last of a control step. Then,
    while the ego is well inside its current (straight or circular) lane, that lane's own closed
    form proves it on the road, and the lane-graph search (a sixth of a 15 Hz env step) is skipped;
    anywhere else, and always at the end of a control step, the full search runs.
    """

    between_controls = False
    QUICK_MARGIN = 0.1  # [m] inside the lane border, where "on the road" needs no search

    def on_state_update(self) -> None:
        if self.road is None:
            return
        if self.between_controls and isinstance(self.lane, (FastStraightLane, FastCircularLane)):
            s, d = self.lane.local_coordinates(self.position)
            if 0.0 <= s <= self.lane.length and abs(d) < 0.5 * self.lane.width - self.QUICK_MARGIN:
                self.is_on_road = True  # projection and lane are refreshed at the control step's end
                return
        graph: LaneGraph = self.road.lane_graph
        self.projection, on_road = graph.project_point(self.position, self.heading)
        self.is_on_road = bool(on_road)  # the env's off-road rule, from the same lane search
        lane = int(self.projection.lane[0])
        self.lane_index = graph.lane_ids[lane]
        self.lane = graph.lanes[lane]


class TrafficVehicle(IDMVehicle):
    """highway-env's IDM + MOBIL vehicle with per-instance behaviour and a local lane search."""

    def set_behaviour(self, rng: np.random.Generator, ranges: BehaviourRanges) -> None:
        """Draw this vehicle's IDM / MOBIL parameters as *instance* attributes."""
        self.target_speed = rng.uniform(*ranges.target_speed)
        self.TIME_WANTED = rng.uniform(*ranges.time_wanted)
        self.DISTANCE_WANTED = rng.uniform(*ranges.distance_wanted)
        self.COMFORT_ACC_MAX = rng.uniform(*ranges.comfort_acc_max)
        self.COMFORT_ACC_MIN = rng.uniform(*ranges.comfort_acc_min)
        self.DELTA = rng.uniform(*ranges.delta)
        self.POLITENESS = rng.uniform(*ranges.politeness)
        self.LANE_CHANGE_MIN_ACC_GAIN = rng.uniform(*ranges.lane_change_min_acc_gain)
        self.cruise_speed = self.target_speed

    def plan_route_to(self, destination: str) -> "TrafficVehicle":
        """highway-env's ``ControlledVehicle.plan_route_to``, its breadth-first shortest path looked up
        once per map and pair of nodes (a search was a fifth of placing a vehicle)."""
        try:
            path = _shortest_path(self.road.network, self.lane_index[1], destination)
        except KeyError:
            path = ()
        self.route = [self.lane_index] + [(path[i], path[i + 1], None) for i in range(len(path) - 1)]
        return self

    def steering_control(self, target_lane_index) -> float:
        """highway-env's ``ControlledVehicle.steering_control``, steps 1-4 unchanged, in scalar math
        (its numpy calls on scalars were a tenth of the env step); ``traffic_kernels.steer_and_accelerate`` is the
        same for many vehicles at once."""
        lane = self.road.network.get_lane(target_lane_index)
        s, lateral = lane.local_coordinates(self.position)
        heading_ahead = lane.heading_at(s + self.speed * self.TAU_PURSUIT)
        speed = not_zero(self.speed)
        heading_command = math.asin(min(max(-self.KP_LATERAL * lateral / speed, -1.0), 1.0))
        heading_ref = heading_ahead + min(max(heading_command, -math.pi / 4), math.pi / 4)
        error = (heading_ref - self.heading + math.pi) % (2 * math.pi) - math.pi
        slip = math.asin(min(max(self.LENGTH / 2 / speed * self.KP_HEADING * error, -1.0), 1.0))
        steering = math.atan(2 * math.tan(slip))
        return min(max(steering, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE)

    def act(self, action=None) -> None:
        """highway-env's ``IDMVehicle.act`` (MOBIL, then IDM on the current and the target lane),
        with scalar clipping: at 15 Hz its ``np.clip`` calls on floats were a tenth of the env step."""
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = self.steering_control(self.target_lane_index)
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        if self.lane_index != self.target_lane_index:  # changing lane: mind both lanes
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(ego_vehicle=self, front_vehicle=front,
                                                               rear_vehicle=rear))
        self.action = {"steering": steering, "acceleration": min(max(float(acceleration), -self.ACC_MAX), self.ACC_MAX)}

    def step(self, dt: float) -> None:
        """highway-env's ``IDMVehicle.step`` / ``Vehicle.step`` (bicycle model, impacts, crash
        braking) in scalar math, plus no reversing (``traffic_step.move`` is the same for many
        vehicles at once). On a ``FastRoad`` stepping all its vehicles the lane search is the road's."""
        self.timer += dt
        self.clip_actions()
        beta = math.atan(0.5 * math.tan(self.action["steering"]))
        self.position += (self.speed * dt) * np.array([math.cos(self.heading + beta), math.sin(self.heading + beta)])
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading += self.speed * math.sin(beta) / (self.LENGTH / 2) * dt
        # IDM asked to stop (yielding, target speed 0) brakes at up to ACC_MAX and highway-env lets
        # the speed go negative: traffic would reverse into the vehicles behind it.
        self.speed = max(self.speed + self.action["acceleration"] * dt, 0.0)
        if not getattr(self.road, "stepping", False):
            self.on_state_update()

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        """highway-env's ``IDMVehicle.acceleration`` in scalar math (IDM and MOBIL ask it up to eight
        times per vehicle and sub-step; its numpy calls on floats were most of its cost)."""
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            target_speed = min(max(target_speed, 0), ego_vehicle.lane.speed_limit)
        # numpy's power, as highway-env's: its SIMD kernel rounds otherwise than ``**``
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(not_zero(target_speed)), self.DELTA))
        if front_vehicle:
            gap = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * (self.desired_gap(ego_vehicle, front_vehicle) / not_zero(gap)) ** 2
        return acceleration

    def desired_gap(self, ego_vehicle, front_vehicle=None, projected: bool = True) -> float:
        """highway-env's ``IDMVehicle.desired_gap`` in scalar math."""
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        if projected:
            cos, sin = math.cos(ego_vehicle.heading), math.sin(ego_vehicle.heading)
            front_cos, front_sin = math.cos(front_vehicle.heading), math.sin(front_vehicle.heading)
            dv = ((ego_vehicle.speed * cos - front_vehicle.speed * front_cos) * cos
                  + (ego_vehicle.speed * sin - front_vehicle.speed * front_sin) * sin)
        else:
            dv = ego_vehicle.speed - front_vehicle.speed
        return self.DISTANCE_WANTED + ego_vehicle.speed * self.TIME_WANTED + ego_vehicle.speed * dv / (2 * math.sqrt(ab))

    def decide_lane(self, past_end: bool) -> None:
        """The lane decisions of ``act``: highway-env's ``follow_road`` (``past_end``: the vehicle is
        past its target lane's ``after_end``, tested for the whole road at once), then MOBIL."""
        if past_end:
            self.target_lane_index = self.road.network.next_lane(
                self.target_lane_index, route=self.route, position=self.position, np_random=self.road.np_random)
        if self.enable_lane_change:
            self.change_lane_policy()

    def change_lane_policy(self) -> None:
        """MOBIL, plus one route rule highway-env lacks: move to a side lane that connects to the
        next road of the route when the current lane does not (e.g. exit a 2-lane ring from its
        outer lane instead of cutting across it)."""
        # highway-env's policy does nothing unless a lane change is under way or its timer is due
        if self.lane_index != self.target_lane_index or self.LANE_CHANGE_DELAY < self.timer:
            super().change_lane_policy()
        if self.lane_index != self.target_lane_index or not self.route:
            return
        next_road = self._next_road()
        if next_road is None:
            return
        graph: LaneGraph = self.road.lane_graph
        lane = graph.lane_number[self.lane_index]
        if next_road in graph.successor_roads[lane]:
            return
        for side in (graph.left_neighbour[lane], graph.right_neighbour[lane]):
            if side >= 0 and next_road in graph.successor_roads[side]:
                self.target_lane_index = graph.lane_ids[side]
                return

    def next_lane_number(self) -> int:
        """Lane-graph number of the lane this vehicle takes after its current one (-1: none)."""
        graph: LaneGraph = self.road.lane_graph
        successors = graph.successors[graph.lane_number[self.lane_index]]
        if not successors:
            return -1
        next_road = self._next_road()
        on_route = [j for j in successors if graph.lane_ids[j][:2] == next_road]
        return (on_route or list(successors))[0]

    def lanes_ahead(self, count: int) -> list[int]:
        """Lane-graph numbers of the current lane and up to ``count`` lanes after it on the route
        (the first as ``next_lane_number``; then the successor on a road of the route, else the first)."""
        graph: LaneGraph = self.road.lane_graph
        lanes = [graph.lane_number[self.lane_index]]
        route = {(_from, _to) for _from, _to, _ in self.route or ()}
        nxt = self.next_lane_number() if count > 0 else -1
        while nxt >= 0:
            lanes.append(nxt)
            successors = graph.successors[nxt]
            if len(lanes) > count or not successors:
                break
            nxt = ([j for j in successors if graph.lane_ids[j][:2] in route] or list(successors))[0]
        return lanes

    def _next_road(self) -> tuple[str, str] | None:
        """``(from, to)`` of the road the route takes after the current one, if planned."""
        _, to, _ = self.lane_index
        for _from, _to, _ in self.route or ():
            if _from == to:
                return _from, _to
        return None

    def on_state_update(self) -> None:
        road = self.road
        if road is None:
            return
        graph: LaneGraph = road.lane_graph
        if getattr(self, "lane_index", None) is None or self.lane_index not in graph.lane_number:
            lane = int(graph.closest_lane(self.position[None], np.array([self.heading]))[0])
        else:
            lane = graph.lane_number[self.lane_index]
            candidates = graph.local_candidates[lane]
            distances = [graph.lanes[c].distance_with_heading(self.position, self.heading)
                         for c in candidates]
            best = int(np.argmin(distances))
            if distances[best] < LOCAL_SEARCH_LIMIT:
                lane = candidates[best]
            else:  # lost its lane (pushed by a crash, teleported by a user): search the whole map
                lane = int(graph.closest_lane(self.position[None], np.array([self.heading]))[0])
        self.lane_index = graph.lane_ids[lane]
        self.lane = graph.lanes[lane]


# road network -> {(start, goal): the shortest path}: a map's roads do not change once built
_PATHS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _shortest_path(network, start: str, goal: str) -> tuple[str, ...]:
    """``RoadNetwork.shortest_path(start, goal)``, remembered per network."""
    paths = _PATHS.setdefault(network, {})
    if (start, goal) not in paths:
        paths[start, goal] = tuple(network.shortest_path(start, goal))
    return paths[start, goal]


def predict_along_route(graph: LaneGraph, vehicles: list[TrafficVehicle], times: np.ndarray,
                        lanes_ahead: int = 1, accelerate: bool = False,
                        speeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Traffic predicted along its lane and the next ``lanes_ahead`` lanes of its route, on the centre-line.

    :param vehicles: F traffic vehicles; ``times``: ``(T,)`` increasing prediction times > 0 [s].
    :param accelerate: hold each vehicle's current IDM acceleration, the speed kept within
        ``[0, max(speed, target_speed)]`` (a braking leader stops); else constant speed.
    :param speeds: ``(F,)`` the speeds to predict at instead of the current ones (constant speed only).
    :return: positions ``(F, T, 2)`` and headings ``(F, T)``. Past the last lane known the
        vehicle stays at its end.
    """
    chains = [v.lanes_ahead(lanes_ahead) for v in vehicles]
    width = max(len(c) for c in chains)
    lanes = np.array([c + [c[-1]] * (width - len(c)) for c in chains], dtype=np.int64)  # (F, C)
    # highway-env's own longitudinal coordinate: equal to the polyline's for straight and circular lanes
    s0 = np.array([v.lane.local_coordinates(v.position)[0] for v in vehicles])
    speed = np.array([max(v.speed, 0.0) for v in vehicles]) if speeds is None else np.asarray(speeds, float)
    if accelerate:
        accel = np.array([float(v.action.get("acceleration", 0.0)) if v.action else 0.0 for v in vehicles])
        cap = np.maximum(speed, [getattr(v, "target_speed", 0.0) for v in vehicles])
        t = np.r_[0.0, times]
        speeds = np.clip(speed[:, None] + accel[:, None] * t[None], 0.0, cap[:, None])  # (F, T + 1)
        distance = np.cumsum(0.5 * (speeds[:, 1:] + speeds[:, :-1]) * np.diff(t)[None], axis=1)
    else:
        distance = speed[:, None] * times[None]
    return kernels.route_poses(*(getattr(graph, name) for name in _LANE_POSE_ARRAYS), lanes,
                               np.array([len(c) for c in chains], dtype=np.int64), s0[:, None] + distance)


# LaneGraph's arrays in the argument order of traffic_kernels.route_poses (its position and lane_heading)
_LANE_POSE_ARRAYS = ("seg_start", "seg_dir", "seg_len", "seg_s0", "seg_heading", "seg_heading_change", "seg_is_arc",
                     "seg_centre", "seg_radius", "seg_phase", "seg_sense", "seg_global_s0", "lengths", "lane_offset",
                     "lane_first_segment")


class FastRoad(Road):
    """highway-env ``Road`` with batched collisions, optional yielding, and removal at dead ends.

    :param lane_graph: the scenario's lane graph (vehicles use it for their lane search).
    :param regulate: resolve predicted conflicts by making the lower-priority vehicle yield
        (intersection, roundabout), as highway-env's ``RegulatedRoad`` but vectorised.
    :param priority_only: a conflict with the ego is resolved by lane priority, then the one behind
        (highway-env's ``RegulatedRoad.respect_priorities``); else (the default profile) a vehicle
        past a fork, the ego included, is committed and the other yields.
    ``inflow``: an ``Inflow`` the road steps after its vehicles (``None``: no inflow).
    """

    # From this many traffic vehicles the sub-step runs on arrays in compiled loops
    # (holo_env.traffic_step); below, TrafficVehicle's methods, the reference the tests set it past
    # any count to compare with (tests/test_traffic_step.py, tests/test_traffic_profile.py). Both
    # cost the same at 3 vehicles, one or two run faster per vehicle (benchmarks.env_speed --vehicles).
    BATCH_MIN = 3
    YIELD_STEP = 0.25  # [s] prediction step of the conflict check
    YIELD_HORIZON = np.arange(YIELD_STEP, 3.0, YIELD_STEP)  # [s] prediction times, as highway-env's
    REGULATION_INTERVAL = 0.4  # [s] between conflict checks (highway-env's 2 Hz gives 0.4 s at 5 Hz)

    def __init__(self, network, lane_graph: LaneGraph, np_random, regulate: bool = False,
                 priority_only: bool = False):
        super().__init__(network=network, np_random=np_random)
        self.lane_graph = lane_graph
        self.regulate = regulate
        self.priority_only = priority_only
        self.inflow: Inflow | None = None
        self.steps = 0
        self.lane_table = LaneTable(lane_graph.lanes)
        self._candidates = [np.array(c, dtype=int) for c in lane_graph.local_candidates]
        width = max(len(c) for c in lane_graph.local_candidates)
        self._candidate_table = np.array([list(c) + [0] * (width - len(c)) for c in lane_graph.local_candidates],
                                         dtype=np.int64)  # (L, C): each lane's candidates, padded
        self._candidate_count = np.array([len(c) for c in lane_graph.local_candidates], dtype=np.int64)
        self.neighbour_index: NeighbourIndex | None = None  # set while the traffic decides
        self.stepping = False  # set while the vehicles move: their lane search is the road's

    def act(self) -> None:
        """Every vehicle decides (highway-env's ``Road.act``); nothing moves meanwhile, so the
        leader / follower queries of IDM and MOBIL are answered from one snapshot."""
        traffic = [v for v in self.vehicles if type(v) is TrafficVehicle and not v.crashed]
        if len(traffic) < self.BATCH_MIN:  # the per-vehicle reference
            for vehicle in self.vehicles:
                vehicle.act()
            return
        numbers = self.lane_graph.lane_number
        index = self.neighbour_index = NeighbourIndex(self, self.lane_table, numbers)
        try:
            lanes = [v.lane_index for v in traffic]  # the decisions change target lanes only
            targets = [v.target_lane_index for v in traffic]
            index.prefetch(lanes + targets)
            rows = [index.row[id(v)] for v in traffic]
            # highway-env's follow_road test (after_end of the target lane) for all at once
            s = index.own_s[[index.slot[t] for t in targets], rows]
            past_end = iter((s > self.lane_table.end_s[[numbers[t] for t in targets]]).tolist())
            for vehicle in self.vehicles:  # lane decisions in road order: each reads those before it
                if type(vehicle) is TrafficVehicle and not vehicle.crashed:
                    vehicle.decide_lane(next(past_end))
                else:
                    vehicle.act()
            if traffic:
                steer_and_accelerate(traffic, index, self.lane_table, numbers, rows=rows, lanes=lanes)
        finally:
            self.neighbour_index = None

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """highway-env's ``Road.neighbour_vehicles``: from the snapshot while the traffic decides."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        found = self.neighbour_index.neighbours(vehicle, lane_index) if self.neighbour_index else None
        return super().neighbour_vehicles(vehicle, lane_index) if found is None else found

    def step(self, dt: float) -> None:
        self.steps += 1
        # time-based, so that the rule runs every 0.4 s whatever the simulation frequency
        period = max(1, int(round(self.REGULATION_INTERVAL / dt)))
        if self.regulate and self.steps % period == 0:
            self.enforce_road_rules()
        traffic = [v for v in self.vehicles if type(v) is TrafficVehicle]
        if traffic and len(traffic) >= self.BATCH_MIN:
            self.stepping = True
            try:
                for vehicle in self.vehicles:
                    if type(vehicle) is not TrafficVehicle:
                        vehicle.step(dt)
                poses = move(traffic, dt)
            finally:
                self.stepping = False
            self.update_traffic_lanes(traffic, poses)
            others = [v for v in self.vehicles if isinstance(v, TrafficVehicle) and type(v) is not TrafficVehicle]
            if others:  # subclasses, which stepped themselves
                self.update_traffic_lanes(others)
        else:
            for vehicle in self.vehicles:
                vehicle.step(dt)
        self.check_collisions()
        self.remove_finished_vehicles()
        if self.inflow is not None:
            self.inflow.step(self, dt)

    def update_traffic_lanes(self, traffic=None, poses: np.ndarray | None = None) -> None:
        """``TrafficVehicle.on_state_update`` for every traffic vehicle at once (or for ``traffic``,
        at ``poses`` ``(N, 3)`` ``[x, y, heading]`` if given): the closest of its lane's local
        candidates by highway-env's ``distance_with_heading``, else a map-wide search."""
        graph = self.lane_graph
        if traffic is None:
            traffic = [v for v in self.vehicles if isinstance(v, TrafficVehicle)]
        known, own, rows = [], [], []
        for i, v in enumerate(traffic):
            lane = graph.lane_number.get(getattr(v, "lane_index", None))
            if lane is None:
                v.on_state_update()
            else:
                known.append(v)
                own.append(lane)
                rows.append(i)
        if not known:
            return
        own = np.array(own)
        if poses is None:
            state = np.empty((len(known), 3))
            state[:, :2] = [v.position for v in known]
            state[:, 2] = [v.heading for v in known]
        else:
            state = poses[rows]
        table = self.lane_table
        if table.has_sine or table.has_other:  # headings of numpy's arctan, or lanes of their own
            best = self._closest_candidates_numpy(own, state)
        else:
            best = kernels.closest_candidates(*table.kernel_arrays, table.heading,
                                              table.length, self._candidate_table[own], self._candidate_count[own],
                                              np.ascontiguousarray(state[:, :2]), state[:, 2].copy(),
                                              LOCAL_SEARCH_LIMIT).tolist()
        for v, lane in zip(known, best):
            if lane >= 0:
                v.lane_index = graph.lane_ids[lane]
                v.lane = graph.lanes[lane]
            else:
                v.on_state_update()  # lost its lane: the map-wide search

    def _closest_candidates_numpy(self, own: np.ndarray, state: np.ndarray) -> list[int]:
        """``traffic_kernels.closest_candidates`` on ``LaneTable``'s numpy queries."""
        candidates = [self._candidates[lane] for lane in own.tolist()]
        counts = [len(c) for c in candidates]
        owner = np.repeat(np.arange(len(own)), counts)
        lanes = np.concatenate(candidates)
        distance = self.lane_table.distance_with_heading(lanes, state[owner, :2], state[owner, 2]).tolist()
        best, start = [], 0
        for count in counts:
            mine = distance[start:start + count]
            k = mine.index(min(mine))  # the first of equal distances, as np.argmin
            best.append(int(lanes[start + k]) if mine[k] < LOCAL_SEARCH_LIMIT else -1)
            start += count
        return best

    def _poses(self, objects):
        position = np.array([o.position for o in objects]).reshape(-1, 2)
        heading = np.array([o.heading for o in objects])
        size = np.array([[o.LENGTH, o.WIDTH] for o in objects]).reshape(-1, 2)
        return position, heading, size

    def check_collisions(self) -> None:
        """Mark every overlapping pair of solid objects as crashed (batched SAT)."""
        objects = [o for o in self.vehicles + self.objects if o.collidable and o.solid]
        if len(objects) < 2:
            return
        for a, b in kernels.overlapping_pairs(*self._poses(objects)).tolist():
            objects[a].crashed = True
            objects[b].crashed = True

    def remove_finished_vehicles(self) -> None:
        """Traffic that drove past the end of a dead-end lane (map exit) leaves the map."""
        graph = self.lane_graph
        kept = []
        for v in self.vehicles:
            if isinstance(v, TrafficVehicle):
                lane = graph.lane_number[v.lane_index]
                # highway-env's follow_road retargets at LENGTH/2 before a lane's end, which at a
                # map exit would steer the vehicle towards an unrelated lane: leave just before.
                if not graph.successors[lane] and v.lane.after_end(v.position):
                    continue
            kept.append(v)
        self.vehicles = kept

    def enforce_road_rules(self) -> None:
        """Predict everyone at constant velocity; of each conflicting pair the lower-priority one yields."""
        vehicles = self.vehicles
        for v in vehicles:
            if getattr(v, "is_yielding", False):
                v.target_speed = v.cruise_speed
                v.is_yielding = False
        if len(vehicles) < 2:
            return
        xy, heading_t = self.predict(vehicles, self.YIELD_STEP, len(self.YIELD_HORIZON),
                                     at_cruise_speed=self.priority_only)
        # pairs that come within a vehicle length, then whose grown boxes overlap, at some time
        for a, b in kernels.conflicting_pairs(xy, heading_t, VEHICLE_LENGTH, 1.5 * VEHICLE_LENGTH,
                                              0.9 * VEHICLE_WIDTH).tolist():
            yielding = self._yielding_vehicle(vehicles[a], vehicles[b])
            if isinstance(yielding, TrafficVehicle):
                yielding.target_speed = 0.0
                yielding.is_yielding = True

    def predict(self, vehicles, step: float, count: int,
                at_cruise_speed: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(N, T, 2)`` and headings ``(N, T)`` at times ``step * (1..T)``, ``T = count``,
        at constant speed (the yielding rule's prediction, also the expert's in ``agents.training.expert``).

        ``at_cruise_speed`` (the paper profile's yielding rule): traffic is predicted at least at its
        cruise speed, "if it went now". At its current speed a vehicle waiting at the stop line is
        predicted to stay there, so it is released, pulls out at 6 m/s^2 and meets the main road:
        with that, 17 of 40 Intersection episodes of traffic alone (14-20 vehicles) had a crash
        between traffic vehicles and 18 of 40 a standstill inside the junction.

        Traffic is predicted along its lane and the next lane of its route (highway-env predicts
        at constant steering, which misses every turn that has not started yet); other vehicles
        (the ego) at constant speed and steering with the bicycle model.
        """
        graph = self.lane_graph
        n, times = len(vehicles), step * np.arange(1, count + 1)
        xy = np.empty((n, len(times), 2))
        heading = np.empty((n, len(times)))
        follows = [i for i, v in enumerate(vehicles) if isinstance(v, TrafficVehicle)]
        others = [i for i, v in enumerate(vehicles) if not isinstance(v, TrafficVehicle)]
        if others:
            # bicycle_step repeated at constant speed and steering, in closed form over the horizon:
            # the heading grows linearly and the position is the cumulative sum of the moves.
            state = np.array([[vehicles[i].position[0], vehicles[i].position[1], vehicles[i].heading,
                               vehicles[i].speed] for i in others])
            beta = np.arctan(0.5 * np.tan(np.array([vehicles[i].action["steering"] for i in others])))
            dt, speed = step, state[:, 3:4]
            k = np.arange(len(times) + 1)[None]
            psi = state[:, 2:3] + k * (speed * np.sin(beta)[:, None] / HALF_WHEELBASE * dt)  # (O, T + 1)
            moves = speed[..., None] * dt * np.stack([np.cos(psi[:, :-1] + beta[:, None]),
                                                       np.sin(psi[:, :-1] + beta[:, None])], -1)
            xy[others] = state[:, None, :2] + np.cumsum(moves, 1)
            heading[others] = psi[:, 1:]
        if follows:
            traffic = [vehicles[i] for i in follows]
            speeds = [max(v.speed, v.cruise_speed) for v in traffic] if at_cruise_speed else None
            xy[follows], heading[follows] = predict_along_route(graph, traffic, times, speeds=speeds)
        return xy, heading

    def _yielding_vehicle(self, v1: Vehicle, v2: Vehicle) -> Vehicle | None:
        """Which of a conflicting pair yields (``None``: neither).

        Default profile: a vehicle past a fork (inside the intersection, on the ring past an exit),
        the ego included, is committed and the other yields; otherwise lane priority decides, then
        the one behind yields.

        ``priority_only`` (paper profile): only *traffic* past a fork is committed (of two such, the
        one behind waits); the ego is never committed, so traffic gives way to it by lane priority
        only, then the one behind yields, as highway-env's ``RegulatedRoad.respect_priorities``.
        Measured on 60 Intersection episodes of traffic alone (seeds 500000 on): with priority
        deciding inside the junction too, vehicles yielded across others' paths (crashes between
        traffic in 2 of 3 runs of 100 s); with neither of two inside vehicles yielding, 20 of 60
        episodes had a crash between traffic; with the one behind waiting, 5 of 60 (and 4 of 60 a
        standstill inside the junction); also treating traffic too close to stop before its stop
        line as committed gave 7 and 9.
        """
        graph = self.lane_graph
        if self.priority_only:
            c1, c2 = (isinstance(v, TrafficVehicle) and graph.after_fork[graph.lane_number[v.lane_index]]
                      for v in (v1, v2))
            if c1 and c2:  # both inside: the one behind waits
                return v1 if v1.front_distance_to(v2) > v2.front_distance_to(v1) else v2
        else:
            c1 = graph.after_fork[graph.lane_number[v1.lane_index]]
            c2 = graph.after_fork[graph.lane_number[v2.lane_index]]
        if c1 != c2:
            return v2 if c1 else v1
        p1, p2 = v1.lane.priority, v2.lane.priority
        if p1 != p2:
            return v2 if p1 > p2 else v1
        return v1 if v1.front_distance_to(v2) > v2.front_distance_to(v1) else v2

