"""``PlanningState``: everything a planner needs of one moment of an episode, in one value.

The env offers it in one call (``HoloDrivingEnv.planning_state()``); the planners
(``agents.planning.mppi_policy.MPPIRefiner``, ``agents.holo_mppi.HoloMPPI``) take it instead of reading
the env's internals, so a planner can run on logged or hand-made states as well as on a live env.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from holo_env.lane_graph import LaneGraph
from holo_env.meta_actions import DEFAULT_CONFIG as DEFAULT_META, MetaActionConfig


@dataclass(frozen=True)
class PlanningState:
    """One planning moment (world frame, highway-env's: x right, y down): what a car observes
    (poses, speeds and sizes, the lane graph, its own goal), no simulator internals.

    :param ego: ``(4,)`` ``[px, py, psi, v]`` [m, m, rad, m/s].
    :param neighbours: ``(M, 4)`` the other vehicles and obstacles, same layout (obstacles: v = 0).
    :param sizes: ``(M, 2)`` their ``[length, width]`` [m].
    :param goal: ``(2,)`` [m].
    :param lane_graph: the episode's lane graph (``holo_env.lane_graph.LaneGraph``).
    :param meta_action: the gains of ``g`` (to roll meta-actions out).
    :param neighbour_paths: ``(T, M, G, 3)`` ``[px, py, psi]`` of the neighbours predicted at
        ``dt, 2 dt, ... T dt``, G hypotheses each (``holo_env.prediction``), or ``None`` (the env
        gives none: a planner predicts them from the fields above, ``MPPIRefiner.neighbour_paths``).
    :param goal_lane: the lane number of the goal (the env's own; ``None``: the lane closest to
        ``goal``), what a cost with ``w_goal_lane > 0`` measures the way to.
    """

    ego: np.ndarray
    neighbours: np.ndarray
    sizes: np.ndarray
    goal: np.ndarray
    lane_graph: LaneGraph
    meta_action: MetaActionConfig = DEFAULT_META
    neighbour_paths: np.ndarray | None = None
    goal_lane: int | None = None

    def __post_init__(self):
        shapes = {"ego": (self.ego, (4,)), "goal": (self.goal, (2,))}
        for name, (value, shape) in shapes.items():
            if np.shape(value) != shape or not np.all(np.isfinite(value)):
                raise ValueError(f"PlanningState.{name}: expected a finite array of shape {shape}, "
                                 f"got {np.asarray(value).tolist()!r}")
        m = len(self.neighbours)
        if np.shape(self.neighbours) != (m, 4) or np.shape(self.sizes) != (m, 2):
            raise ValueError(f"PlanningState: neighbours must be (M, 4) and sizes (M, 2), got "
                             f"{np.shape(self.neighbours)} and {np.shape(self.sizes)}")
        paths = self.neighbour_paths
        if paths is not None and (np.ndim(paths) != 4 or np.shape(paths)[1] != m or np.shape(paths)[3] != 3
                                  or not np.all(np.isfinite(paths))):
            raise ValueError(f"PlanningState.neighbour_paths: expected a finite (T, {m}, G, 3) array for the {m} "
                             f"neighbours, got shape {np.shape(paths)}")
        if self.goal_lane is None:  # frozen: set once, as if passed
            object.__setattr__(self, "goal_lane", int(self.lane_graph.closest_lane(np.reshape(self.goal, (1, 2)))[0]))
        elif not 0 <= int(self.goal_lane) < self.lane_graph.num_lanes:
            raise ValueError(f"PlanningState.goal_lane: {self.goal_lane} is not one of the "
                             f"{self.lane_graph.num_lanes} lanes")


def vehicle_state(vehicle) -> np.ndarray:
    """``(4,)`` ``[px, py, psi, v]`` [m, m, rad, m/s] of a highway-env vehicle or object."""
    return np.array([vehicle.position[0], vehicle.position[1], vehicle.heading, vehicle.speed], dtype=float)


def road_users(road, ego) -> list:
    """Every vehicle of a highway-env ``road`` but ``ego``, then its solid objects (obstacles): the
    order of ``PlanningState.neighbours``."""
    return [v for v in road.vehicles if v is not ego] + [o for o in road.objects if o.solid]


def kinematic_states(users: list) -> tuple[np.ndarray, np.ndarray]:
    """``(M, 4)`` ``[px, py, psi, v]`` and ``(M, 2)`` ``[length, width]`` [m] of ``users``
    (obstacles have speed 0): what a car observes of them."""
    if not users:
        return np.zeros((0, 4)), np.zeros((0, 2))
    return np.stack([vehicle_state(u) for u in users]), np.array([[u.LENGTH, u.WIDTH] for u in users], dtype=float)
