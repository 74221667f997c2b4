"""``StockEnvView``: one of highway-env's own envs seen as a planner sees ours.

A planner (``agents.planning.mppi_policy.MPPIRefiner``) plans for an env through a handful of
fields: ``planning_state()``, ``config.dt`` / ``config.arrival_radius``, the physical control box
``action_space``, and ``episode`` / ``reset_seed`` to tell episodes apart. This view gives them for
any highway-env env (``highway_env.envs.common.abstract.AbstractEnv``: ``highway-v0``, ``merge-v0``,
``roundabout-v0``, ``intersection-v0``, ``racetrack-v0``...), read from what a car observes:

- the lane graph of the env's ``RoadNetwork`` (rebuilt when the env builds a new road);
- the ego's pose and speed, every other vehicle's and every solid object's pose, speed and size
  (no route, target lane or driver parameter: the no-oracle rule of ``holo_env.planning_state``);
- the ego's own goal: the end of its planned route where it has one (the roundabout's and the
  intersection's destinations), otherwise a point ``GOAL_AHEAD`` beyond the reach of the plans along
  the lane the ego is on, moved at every call ("keep going along the road");
- the control box: ours, without acceleration where the env's own action steers only (a
  lateral-only ``ContinuousAction`` / ``DiscreteAction``: ``racetrack-v0`` holds the ego's speed);
- ``g``'s speed grid: the target speeds of the env's ``DiscreteMetaAction`` (highway-env's meaning of
  FASTER / SLOWER), else ours;
- ``holo_observation()``: our own ``Dict`` observation (``holo_env.observation.observe``) drawn from
  the same fields and the env's lane graph, for a prior trained on our envs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from gymnasium import spaces

from holo_env.bev import BirdsEyeView
from holo_env.config import EnvConfig
from holo_env.lane_graph import LaneGraph
from holo_env.limits import LIMITS
from holo_env.meta_actions import DEFAULT_CONFIG as DEFAULT_META, MetaActionConfig
from holo_env.observation import observe
from holo_env.planning_state import PlanningState, kinematic_states, road_users, vehicle_state

PLAN_PERIOD = LIMITS.control_period  # [s] the planner's step: the paper's 5 Hz
GOAL_AHEAD = 150.0  # [m] a moving goal this far ahead, beyond the reach of any plan (30 m/s x 1.6 s = 48 m)


@dataclass(frozen=True)
class StockPlanConfig:
    """The fields of ``holo_env.EnvConfig`` a planner reads, for a stock env."""

    dt: float  # [s] the planner's step: a whole number of the env's simulation steps, close to 0.2 s
    arrival_radius: float = LIMITS.arrival_radius  # [m]
    meta_action: MetaActionConfig = DEFAULT_META


def require_highway_env(env) -> object:
    """``env.unwrapped`` if it is a highway-env env, else ``TypeError`` naming what it is (the road
    network, built at reset, is checked by ``StockEnvView.new_episode``)."""
    from highway_env.envs.common.abstract import AbstractEnv

    inner = getattr(env, "unwrapped", env)
    if not isinstance(inner, AbstractEnv):
        raise TypeError(f"expected a highway-env env (highway_env.envs.common.abstract.AbstractEnv, e.g. "
                        f"gym.make('highway-fast-v0')), got {type(inner).__name__}")
    return inner


class StockEnvView:
    """What a planner reads of a highway-env env (see the module docstring).

    :param env: a highway-env env (any wrapper of one).
    """

    def __init__(self, env):
        self.env = require_highway_env(env)
        sim = float(self.env.config["simulation_frequency"])
        self.frames_per_plan = max(1, round(sim * PLAN_PERIOD))  # 3 at 15 Hz, 1 at 5 Hz
        speeds = getattr(self.env.action_type, "target_speeds", None)
        meta = DEFAULT_META if speeds is None else replace(DEFAULT_META, speed_grid=tuple(float(v) for v in speeds))
        self.config = StockPlanConfig(dt=self.frames_per_plan / sim, meta_action=meta)
        low, high = np.array(LIMITS.control_low, np.float32), np.array(LIMITS.control_high, np.float32)
        if getattr(self.env.action_type, "longitudinal", True) is False:
            low[0] = high[0] = 0.0  # a steering-only env (racetrack-v0): the speed is the env's, not the planner's
        self.action_space = spaces.Box(low, high)
        self.episode = 0
        self.reset_seed: int | None = None
        self._graph: LaneGraph | None = None
        self._network = None
        self._bev = None  # (the lane graph it was drawn for, its BirdsEyeView)

    @property
    def unwrapped(self) -> StockEnvView:
        return self  # what MPPIRefiner reads its env's fields from

    def new_episode(self, seed: int | None) -> None:
        """Call after each reset of the env: a new episode (the planner forgets its plan)."""
        self.episode += 1
        self.reset_seed = seed
        if self.env.road is None or not self.env.road.network.graph:
            raise ValueError(f"{type(self.env).__name__} has no road network after reset: nothing to plan on")
        self.lane_graph  # built now, once per road, not inside the first control step

    @property
    def lane_graph(self) -> LaneGraph:
        network = self.env.road.network
        if network is not self._network:  # most envs build a new road at every reset
            self._graph, self._network = LaneGraph(network), network
        return self._graph

    def target_speed(self) -> float:
        """[m/s] the speed the env rewards fully: the top of ``reward_speed_range``, else the top
        target speed of its ``DiscreteMetaAction``, else the ego's speed at the start."""
        speeds = self.env.config.get("reward_speed_range")
        if speeds:
            return float(max(speeds))
        targets = getattr(self.env.action_type, "target_speeds", None)
        if targets is not None:
            return float(max(targets))
        return float(self.env.vehicle.speed)

    @property
    def has_destination(self) -> bool:
        """The ego has a route of its own (a destination), not only "keep going"."""
        route = getattr(self.env.vehicle, "route", None)
        return bool(route)

    def goal(self, graph: LaneGraph, ego: np.ndarray) -> tuple[np.ndarray, int]:
        """``(2,)`` the goal [m] and its lane number (the module docstring's rule)."""
        if self.has_destination:
            start, end, lane_id = self.env.vehicle.route[-1]
            lane = graph.lane_number[(start, end, lane_id or 0)]
            s = graph.lengths[lane]
        else:
            at = graph.project(ego[None, :2], ego[None, 2])
            lane = int(at.lane[0])
            # the ego's lane, or the side lane that goes on where it ends (a merge's acceleration lane)
            ends = [_along(graph, side, graph.project_on_lane(ego[None, :2], side).s[0] + GOAL_AHEAD)
                    for side in [lane, *graph.side_lanes(lane)]]
            lane, s, _ = next((end for end in ends if end[2]), ends[0])
        return graph.position(np.array([lane]), np.array([s]))[0], int(lane)

    def holo_observation(self, config: EnvConfig = EnvConfig()) -> dict[str, np.ndarray]:
        """Our observation of the env now (``holo_env.observation.observation_space(config)``): what a
        prior trained on holo's envs reads, its goal ``goal()``'s, its image drawn on the env's lanes."""
        graph = self.lane_graph
        if self._bev is None or self._bev[0] is not graph:
            self._bev = (graph, BirdsEyeView(graph, config.image_size, config.image_scale))
        vehicle = self.env.vehicle
        ego = vehicle_state(vehicle)
        others, sizes = kinematic_states(road_users(self.env.road, vehicle))
        goal, _ = self.goal(graph, ego)
        return observe(ego, (vehicle.LENGTH, vehicle.WIDTH), others, sizes, goal, self._bev[1], config)

    def planning_state(self) -> PlanningState:
        graph = self.lane_graph
        ego = vehicle_state(self.env.vehicle)
        neighbours, sizes = kinematic_states(road_users(self.env.road, self.env.vehicle))
        goal, goal_lane = self.goal(graph, ego)
        return PlanningState(ego, neighbours, sizes, goal, graph, self.config.meta_action, goal_lane=goal_lane)


def _along(graph: LaneGraph, lane: int, s: float) -> tuple[int, float, bool]:
    """Arc length ``s`` [m] measured along ``lane`` and on along its first successors: the lane and
    the arc length on it, and whether the road went on that far (else: the end of the last lane)."""
    while s > graph.lengths[lane] and graph.successors[lane]:
        s, lane = s - graph.lengths[lane], graph.successors[lane][0]
    return lane, min(float(s), float(graph.lengths[lane])), bool(s <= graph.lengths[lane])
