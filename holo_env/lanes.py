"""highway-env's ``CircularLane`` with a scalar ``local_coordinates``.

Traffic calls ``local_coordinates`` ~60 times per vehicle and step (neighbour search, MOBIL,
lane tracking); highway-env's version spends most of that in ``np.linalg.norm`` and numpy scalar
ufuncs on a 2-vector. Same formula, in ``math``.
"""

from __future__ import annotations

import math

from highway_env.road.lane import CircularLane


class FastCircularLane(CircularLane):
    def local_coordinates(self, position) -> tuple[float, float]:
        dx = float(position[0]) - float(self.center[0])
        dy = float(position[1]) - float(self.center[1])
        turned = math.atan2(dy, dx) - self.start_phase
        turned = (turned + math.pi) % (2 * math.pi) - math.pi  # highway-env's wrap_to_pi
        return self.direction * turned * self.radius, self.direction * (self.radius - math.hypot(dx, dy))
