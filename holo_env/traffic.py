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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from holo_env.geometry import VEHICLE_LENGTH, VEHICLE_WIDTH, rectangles_overlap
from holo_env.lane_graph import LaneGraph


@dataclass(frozen=True)
class BehaviourRanges:
    """Uniform ranges of per-vehicle IDM / MOBIL parameters (highway-env's names, set per instance).

    Centred on highway-env's defaults, scaled to the 0-10 m/s speeds of these urban scenarios.
    """

    target_speed: tuple[float, float] = (4.0, 9.0)  # [m/s]
    time_wanted: tuple[float, float] = (1.0, 2.0)  # [s] IDM time headway
    distance_wanted: tuple[float, float] = (6.0, 10.0)  # [m] IDM jam distance (incl. 5 m length)
    comfort_acc_max: tuple[float, float] = (2.0, 4.0)  # [m/s^2]
    comfort_acc_min: tuple[float, float] = (-5.0, -3.0)  # [m/s^2]
    delta: tuple[float, float] = (3.5, 4.5)  # IDM velocity exponent
    politeness: tuple[float, float] = (0.0, 0.5)  # MOBIL
    lane_change_min_acc_gain: tuple[float, float] = (0.1, 0.3)  # [m/s^2] MOBIL


class EgoVehicle(Vehicle):
    """The controlled vehicle: highway-env's kinematic bicycle, with its lane found by the lane graph."""

    def on_state_update(self) -> None:
        if self.road is None:
            return
        graph: LaneGraph = self.road.lane_graph
        self.projection = graph.project(self.position[None], np.array([self.heading]))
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
            lane = candidates[int(np.argmin(distances))]
        self.lane_index = graph.lane_ids[lane]
        self.lane = graph.lanes[lane]


class FastRoad(Road):
    """highway-env ``Road`` with batched collisions, optional yielding, and removal at dead ends.

    :param lane_graph: the scenario's lane graph (vehicles use it for their lane search).
    :param regulate: resolve predicted conflicts by making the lower-priority vehicle yield
        (intersection, roundabout), as highway-env's ``RegulatedRoad`` but vectorised.
    """

    YIELD_HORIZON = np.arange(0.25, 3.0, 0.25)  # [s] constant-velocity prediction times
    REGULATION_PERIOD = 2  # [steps] between conflict checks (0.4 s at 5 Hz, as highway-env's 2 Hz)

    def __init__(self, network, lane_graph: LaneGraph, np_random, regulate: bool = False):
        super().__init__(network=network, np_random=np_random)
        self.lane_graph = lane_graph
        self.regulate = regulate
        self.steps = 0

    def step(self, dt: float) -> None:
        self.steps += 1
        if self.regulate and self.steps % self.REGULATION_PERIOD == 0:
            self.enforce_road_rules()
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self.check_collisions()
        self.remove_finished_vehicles()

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
        position, heading, size = self._poses(objects)
        near = np.linalg.norm(position[:, None] - position[None], axis=-1) < 0.5 * (
            np.hypot(size[:, None, 0], size[:, None, 1]) + np.hypot(size[None, :, 0], size[None, :, 1]))
        i, j = np.nonzero(np.triu(near, k=1))
        if len(i) == 0:
            return
        hit = rectangles_overlap(position[i], heading[i], size[i], position[j], heading[j], size[j])
        for a, b in zip(i[hit], j[hit]):
            objects[a].crashed = True
            objects[b].crashed = True

    def remove_finished_vehicles(self) -> None:
        """Traffic that drove past the end of a dead-end lane (map exit) leaves the map."""
        graph = self.lane_graph
        kept = []
        for v in self.vehicles:
            if isinstance(v, TrafficVehicle):
                lane = graph.lane_number[v.lane_index]
                if not graph.successors[lane] and v.lane.local_coordinates(v.position)[0] > v.lane.length:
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
        position, heading, _ = self._poses(vehicles)
        velocity = np.array([v.velocity for v in vehicles])
        future = position[:, None, :] + velocity[:, None, :] * self.YIELD_HORIZON[None, :, None]  # (N, T, 2)
        close = np.linalg.norm(future[:, None] - future[None], axis=-1) < VEHICLE_LENGTH  # (N, N, T)
        size = np.array([1.5 * VEHICLE_LENGTH, 0.9 * VEHICLE_WIDTH])
        i, j = np.nonzero(np.triu(close.any(-1), k=1))
        if len(i) == 0:
            return
        heading_t = heading[:, None] + 0.0 * self.YIELD_HORIZON[None]
        overlap = rectangles_overlap(future[i], heading_t[i], size, future[j], heading_t[j], size).any(-1)
        for a, b in zip(i[overlap], j[overlap]):
            yielding = self._yielding_vehicle(vehicles[a], vehicles[b])
            if isinstance(yielding, TrafficVehicle):
                yielding.target_speed = 0.0
                yielding.is_yielding = True

    @staticmethod
    def _yielding_vehicle(v1: Vehicle, v2: Vehicle) -> Vehicle:
        p1, p2 = v1.lane.priority, v2.lane.priority
        if p1 != p2:
            return v2 if p1 > p2 else v1
        return v1 if v1.front_distance_to(v2) > v2.front_distance_to(v1) else v2
