"""highway-env's ``StraightLane`` and ``CircularLane`` with a scalar ``local_coordinates``.

Traffic calls ``local_coordinates`` ~60 times per vehicle and step (neighbour search, MOBIL,
lane tracking); highway-env's versions spend most of that in numpy calls on 2-vectors
(``np.dot``, ``np.linalg.norm``). Same formulas, in plain floats.
"""

from __future__ import annotations

import math

from highway_env.road.lane import CircularLane, StraightLane


class _ScalarQueries:
    """``on_lane`` and ``distance_with_heading`` (the lane search of every traffic vehicle at every
    substep, and the neighbour search of IDM) as highway-env writes them, in plain floats."""

    def on_lane(self, position, longitudinal=None, lateral=None, margin: float = 0) -> bool:
        if longitudinal is None or lateral is None:
            longitudinal, lateral = self.local_coordinates(position)
        return (abs(lateral) <= self.width / 2 + margin
                and -self.VEHICLE_LENGTH <= longitudinal < self.length + self.VEHICLE_LENGTH)

    def distance_with_heading(self, position, heading, heading_weight: float = 1.0) -> float:
        if heading is None:
            return self.distance(position)
        s, r = self.local_coordinates(position)
        angle = (float(heading) - self.heading_at(s) + math.pi) % (2 * math.pi) - math.pi  # wrap_to_pi
        return abs(r) + max(s - self.length, 0.0) + max(-s, 0.0) + heading_weight * abs(angle)


class FastCircularLane(_ScalarQueries, CircularLane):
    def local_coordinates(self, position) -> tuple[float, float]:
        dx = float(position[0]) - float(self.center[0])
        dy = float(position[1]) - float(self.center[1])
        turned = math.atan2(dy, dx) - self.start_phase
        turned = (turned + math.pi) % (2 * math.pi) - math.pi  # highway-env's wrap_to_pi
        return self.direction * turned * self.radius, self.direction * (self.radius - math.hypot(dx, dy))


class FastStraightLane(_ScalarQueries, StraightLane):
    def local_coordinates(self, position) -> tuple[float, float]:
        dx = float(position[0]) - float(self.start[0])
        dy = float(position[1]) - float(self.start[1])
        ux, uy = float(self.direction[0]), float(self.direction[1])
        return dx * ux + dy * uy, dx * -uy + dy * ux  # along direction, along direction_lateral
