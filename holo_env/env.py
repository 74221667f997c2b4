"""``HoloDrivingEnv``: the multi-scenario driving env of the paper, on highway-env.

Observation ``Dict`` (frames as in ``holo_env.geometry``: world x right, y down):

- ``kinematics`` ``Box(-1, 1, (10, 7), float32)``, rows ``[presence, x, y, vx, vy, cos psi, sin psi]``.
  Row 0 is the ego: ``[1, 0, 0, v / 20, 0, cos psi, sin psi]`` with its *world* heading, so a
  network can relate the world-aligned image to the ego frame. Rows 1-9 are the other vehicles
  (and fixed obstacles) within 100 m, nearest first, in the **ego frame** (x forward, y to the
  ego's right): position relative to the ego / 100 m, velocity relative to the ego / 20 m/s,
  heading relative to the ego's. Absent rows are all zero. Values are clipped to [-1, 1].
- ``image`` ``Box(0, 255, (1, 80, 80), uint8)``: the bird's-eye view of ``holo_env.bev``
  (1 m/px, ego-centred on its pixel, world-axis aligned).
- ``goal`` ``Box(-10, 10, (2,), float32)``: the goal in the ego frame / 100 m (a goal straight
  ahead has y = 0, one to the left y < 0).

Action: ``Box([-5, -pi/3], [5, pi/3])`` ``[a, delta]`` in [m/s^2, rad]. Values outside the box are
clipped to it (the clipped value is what is executed and what the control reward sees); NaN,
inf or a shape other than ``(2,)`` raise ``ValueError``. As in highway-env, the action is held
for the control period 0.2 s while the ego (the bicycle model of ``holo_env.geometry.bicycle_step``,
which is highway-env's ``Vehicle.step``) and the IDM traffic are integrated at
``EnvConfig.simulation_frequency`` (15 Hz: three substeps of 1/15 s). Arrival, collision and
leaving the road are checked at every substep, and the step ends at the first substep where one
happens. The planner's model ``f`` takes one 0.2 s step: a model of this simulator, not the same
integration (``simulation_frequency=5`` makes them one).

Reward (paper): ``10*1{arrived} - 5*1{accident} + 0.02*r_speed - 0.01*(r_lane + r_control)``.
Termination: arrival (the goal within 1.5 m of the segment the ego swept during the step),
collision, or leaving the road (ego centre farther than half a lane width from every lane
centre-line). Truncation: ``EnvConfig.time_limit`` per scenario (20 / 30 / 35 / 25 s for
straight / merge / roundabout / intersection).

Planner-facing access (not in the observation): ``planning_state()`` (all of the following in
one ``holo_env.PlanningState``), ``lane_graph``, ``ego_state()``, ``neighbour_states()``,
``goal`` (world), ``scenario``; and, privileged (the simulator's routes, the ablation's oracle
only), ``privileged_route_paths(times)``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from holo_env.bev import BirdsEyeView
from holo_env.config import EnvConfig
from holo_env.geometry import point_segment_distance_scalar
from holo_env.lane_graph import LaneGraph
from holo_env.meta_actions import meta_action_control
from holo_env.planning_state import PlanningState, kinematic_states, road_users, vehicle_state
from holo_env.prediction import predict_paths
from holo_env.observation import observation_space, observe
from holo_env.reward import REWARD_TERMS, reward_terms
from holo_env.scenarios import BUILDERS, Scenario



class HoloDrivingEnv(gym.Env):
    """Multi-scenario driving; each ``reset`` draws one of ``config.scenarios``.

    :param render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
    :param config: an ``EnvConfig``; keyword arguments override its fields and unknown keys
        raise ``ValueError``. ``scenarios`` may be a name, a list, or a mapping name -> weight.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 5}

    def __init__(self, render_mode: str | None = None, config: EnvConfig | None = None, **overrides: Any):
        self.config = EnvConfig.from_kwargs(config, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        self.render_mode = render_mode
        cfg = self.config
        self.observation_space = observation_space(cfg)
        self.action_space = spaces.Box(np.array([-cfg.max_accel, -cfg.max_steer], np.float32),
                                       np.array([cfg.max_accel, cfg.max_steer], np.float32))
        weights = np.asarray(cfg.scenario_weights or [1.0] * len(cfg.scenarios), dtype=float)
        self._scenario_probs = weights / weights.sum()
        self._scenario: Scenario | None = None
        self._bev: BirdsEyeView | None = None
        self._viewer = None
        self.steps = 0
        self.episode = 0  # counts resets: lets a planner see that a new episode began
        self.reset_seed: int | None = None  # the seed of the last reset(seed=...), None if unseeded

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Draw a scenario and an episode. ``options={"scenario": name}`` forces the scenario."""
        super().reset(seed=seed)
        name = (options or {}).get("scenario")
        if name is None:
            name = self.config.scenarios[self.np_random.choice(len(self.config.scenarios), p=self._scenario_probs)]
        elif name not in BUILDERS:
            raise ValueError(f"reset: unknown scenario {name!r}; valid names are {list(BUILDERS)}")
        elif name not in self.config.time_limit:  # a held-out type on a config that does not draw it
            raise ValueError(f"reset: this env's config has no time limit for {name!r} (it draws "
                             f"{list(self.config.scenarios)}); make one that draws it, e.g. "
                             f"EnvConfig(scenarios=({name!r},))")
        self._scenario = BUILDERS[name](self.np_random, self.config)
        self._bev = BirdsEyeView(self.lane_graph, self.config.image_size, self.config.image_scale)
        self._render_view = None
        self.steps = 0
        self.episode += 1
        self.reset_seed = seed
        self._last_action = np.zeros(2)
        return self._observation(), self._info(arrived=False, crashed=False, offroad=False, terms=None)

    def step(self, action):
        if self._scenario is None:
            raise RuntimeError("step: call reset() before step()")
        control = self._validate_action(action)
        ego, road, cfg = self.ego, self._scenario.road, self.config
        ego.act({"acceleration": float(control[0]), "steering": float(control[1])})  # held over the substeps
        for substep in range(cfg.substeps):
            start = ego.position.copy()
            ego.between_controls = substep + 1 < cfg.substeps
            road.act()  # the ego keeps its action; traffic recomputes IDM / MOBIL at every substep
            road.step(cfg.simulation_dt)
            # swept over the substep's segment, so that a fast pass cannot skip the goal
            arrived = point_segment_distance_scalar(self.goal, start, ego.position) <= cfg.arrival_radius
            crashed = bool(ego.crashed)
            offroad = not ego.is_on_road
            if arrived or crashed or offroad:
                break
        if ego.between_controls:  # ended early: refresh the lane projection the reward reads
            ego.between_controls = False
            ego.on_state_update()
        self.steps += 1
        self._last_action = control

        terms = reward_terms(ego.speed, ego.projection.d[0], control, arrived, crashed or offroad,
                             self.config)
        reward = sum(terms.values())
        terminated = arrived or crashed or offroad
        truncated = not terminated and self.steps >= self.max_steps
        obs = self._observation()
        info = self._info(arrived, crashed, offroad, terms)
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), terminated, truncated, info

    def _validate_action(self, action) -> np.ndarray:
        try:
            array = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"step: expected a numeric action of shape (2,) [a, delta], got {type(action).__name__} "
                             f"{action!r}") from None
        if array.shape != (2,):
            raise ValueError(f"step: expected an action of shape (2,) [a, delta], got shape {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"step: the action must be finite, got {array.tolist()}")
        return np.clip(array, self.action_space.low, self.action_space.high)

    # ------------------------------------------------------------------ planner access
    @property
    def scenario(self) -> str:
        """Name of the current scenario."""
        return self._require().name

    @property
    def manoeuvre(self) -> str:
        """What the goal asks of the ego (``Scenario.manoeuvre``)."""
        return self._require().manoeuvre

    @property
    def lane_graph(self) -> LaneGraph:
        """The local lane graph of the current episode (``holo_env.lane_graph.LaneGraph``)."""
        return self._require().lane_graph

    @property
    def goal(self) -> np.ndarray:
        """``(2,)`` goal position in the world frame [m]."""
        return self._require().goal

    @property
    def ego(self):
        return self._require().ego

    @property
    def road(self):
        """The highway-env ``Road`` (vehicles, network) of the current episode."""
        return self._require().road

    @property
    def max_steps(self) -> int:
        return int(round(self.config.time_limit[self.scenario] * self.config.policy_frequency))

    def meta_action_control(self, action: int) -> np.ndarray:
        """``g(x, o, h)``: the low-level ``[a, delta]`` that meta-action ``action`` (0..4) gives now."""
        if isinstance(action, np.ndarray) and action.size == 1:
            action = action.reshape(())
        if not isinstance(action, (int, np.integer)) or not 0 <= int(action) <= 4:
            raise ValueError(f"meta_action_control: expected a meta-action in 0..4 (LANE_LEFT, IDLE, "
                             f"LANE_RIGHT, FASTER, SLOWER), got {action!r}")
        control = meta_action_control(self.lane_graph, self.ego_state()[None], np.array([int(action)]),
                                      self.config.meta_action)
        return control[0].astype(np.float32)

    def ego_state(self) -> np.ndarray:
        """``(4,)`` ``[px, py, psi, v]`` in [m, m, rad, m/s]."""
        return vehicle_state(self.ego)

    def neighbour_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Every other vehicle and obstacle: states ``(M, 4)`` ``[px, py, psi, v]`` and sizes
        ``(M, 2)`` ``[length, width]`` [m]. Obstacles have speed 0."""
        return kinematic_states(self._others())

    def privileged_route_paths(self, times, braking: float = 0.0, reach: float | None = None) -> np.ndarray:
        """**Privileged**: reads every vehicle's planned route and target lane from the simulator
        (the ablation's oracle; no planner preset asks for it). ``(T, M, G, 3)`` ``[px, py, psi]`` of
        the vehicles and obstacles of ``neighbour_states()`` (same order) at ``times`` ``(T,)`` [s]
        from now, each vehicle along its route at constant speed and, with ``braking`` [m/s^2] > 0,
        braking to a stop (G = 2; ``holo_env.prediction.predict_paths``). With ``reach`` [m], the
        vehicles that cannot come within it of the ego at constant velocity (``predict_paths(near=)``)."""
        near = None if reach is None else (self.ego.position.copy(), float(reach))
        return predict_paths(self._others(), times, braking=braking, near=near)

    def planning_state(self) -> PlanningState:
        """What a planner needs now, in one value, observed only: ego, the other vehicles' poses,
        speeds and sizes, goal, lane graph."""
        neighbours, sizes = self.neighbour_states()
        return PlanningState(self.ego_state(), neighbours, sizes, self.goal.copy(), self.lane_graph,
                             self.config.meta_action, goal_lane=self._require().goal_region[0])

    def _require(self) -> Scenario:
        if self._scenario is None:
            raise RuntimeError("call reset() first: no episode is running")
        return self._scenario

    def _others(self):
        return road_users(self._scenario.road, self._scenario.ego)

    # ------------------------------------------------------------------ observation
    def _observation(self) -> dict[str, np.ndarray]:
        others, sizes = self.neighbour_states()
        return observe(self.ego_state(), (self.ego.LENGTH, self.ego.WIDTH), others, sizes, self.goal, self._bev,
                       self.config)

    def _info(self, arrived: bool, crashed: bool, offroad: bool, terms: dict | None) -> dict:
        sc = self._scenario
        return {
            "scenario": sc.name,
            "manoeuvre": sc.manoeuvre,
            "is_success": bool(arrived and not crashed and not offroad),
            "arrived": arrived,
            "crashed": crashed,
            "offroad": offroad,
            "reward_terms": terms if terms is not None else dict.fromkeys(REWARD_TERMS, 0.0),
            "action": self._last_action.copy(),
        }

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from holo_env.render import render_frame

        frame = render_frame(self)
        if self.render_mode == "rgb_array":
            return frame
        from holo_env.render import show_frame

        self._viewer = show_frame(frame, self._viewer)
        return None

    def close(self):
        if self._viewer is not None:
            import matplotlib.pyplot as plt

            plt.close(self._viewer[0])
            self._viewer = None
