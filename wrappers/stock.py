"""``MPPIWrapper``: our MPPI planner under any highway-env env and any agent trained on it.

``MPPIWrapper(gym.make("highway-fast-v0"), action="high")`` keeps the env's observation, reward,
termination and agent-side action (a DQN trained on the stock env plugs in unchanged), and hands the
ego's driving to MPPI: at 5 Hz, inside the env's own simulation loop, the planner refines the agent's
latest action into the continuous ``[a, delta]`` the ego executes (``holo_env.stock_view`` says what
the planner sees of the env: observations only, and the ego's own destination).

``action``:

- ``"high"``: the env's own discrete action is the prior: a ``DiscreteMetaAction`` index (highway-env's
  meta-actions, by name: ``intersection-v0``'s ``0 SLOWER, 1 IDLE, 2 FASTER`` too) through the
  planner's ``g`` with the env's target speeds, or a ``DiscreteAction`` index as the control it
  stands for, held over the horizon;
- ``"low"``: ``Box(-1, 1, (2,))``, a normalised ``[a, delta]`` held over the horizon;
- ``"none"``: vanilla MPPI, ``Discrete(1)``: the planner drives alone;
- ``"meta"``: a prior trained on our envs (``models/prior_dagger.zip``) drives the stock env zero-shot:
  the observation becomes ours (``StockEnvView.holo_observation``: kinematics, the bird's-eye view of
  the env's lanes, the ego's goal; the env's own in ``info["env_observation"]``) and the action our
  ``Discrete(5)`` meta-action, through ``g`` with the env's target speeds; the env is given its own
  action of the same name (``IDLE`` where it has none).

How it drives the stock env: at each reset the ego's class becomes ``planned_class`` of its own (a
(its highway-env class stays in the hierarchy, so every ``isinstance`` of the env holds). The action
the env forwards to the ego is not executed; on each simulation step's ``act()`` the ego takes the
planner's control, planned every ``frames_per_plan`` steps (the 15 Hz envs: every third, 5 Hz; the 1 Hz
agent step of ``highway-fast-v0`` or ``intersection-v0``: five plans). After each step its controller
targets (``target_lane_index``, ``speed_index``) follow what it does, because the stock rewards read
them (highway's right-lane term, the roundabout's speed term). Reward terms of the agent's action
(``merge-v0`` / ``roundabout-v0``'s lane-change cost, ``racetrack-v0``'s action norm) see the agent's
action: with ``"low"`` and ``"none"`` that is the env's idle action.
"""

from __future__ import annotations

import functools
import itertools
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import ContinuousAction

from holo_env.config import EnvConfig
from holo_env.limits import LIMITS
from holo_env.meta_actions import MetaAction
from holo_env.observation import observation_space
from holo_env.stock_view import StockEnvView
from wrappers.actions import discrete_action, normalised_control

ACTIONS = ("high", "low", "none", "meta")
PAPER_SPEED = 9.0  # [m/s] the paper's v* (DrivingCostConfig.target_speed), which its noise and speed weight suit
# What the stock envs' speeds (up to 30 m/s) and 1 Hz agents need of the setup beyond the speed
# scaling (speed_scaled): a 2.4 s horizon, as at 1.6 s a leader 12 m/s slower is seen too late to
# stop behind it; the planner's g unbounded in acceleration (g_max_speedup=none): a stock agent's
# FASTER means highway-env's MDPVehicle controller, which has no such bound (the roundabout's
# entry at 8 m/s to its 16 m/s takes 4 s at "ours"' 2 m/s^2 of an 11 s episode). Vanilla MPPI
# also plans at a temperature at which the weights average: at the paper's 0.01 the effective
# sample size is 1 and the best of 1000 noisy samples steers a zig-zag.
# Under an agent's prior the paper's 0.01 stays: the weights exp(-S / lambda - U_prior' Sigma^-1 eps)
# let a large lambda pull the plan away from the prior towards zero control, which overrules the
# agent (a DQN's FASTER became a full brake at lambda = 3); vanilla MPPI's prior is only its last plan,
# and at 3 it kept the roundabout's ring at 2 m/s (flat costs: zero control wins), at 1 not.
# Measured on episodes 1000-1019 (not the benchmark's): benchmarks/results/highway_env.md.
STOCK_PLANNER = ("mppi.horizon=12", "g_max_speedup=none")
HOLO_OBSERVATION = EnvConfig()  # action="meta": the observation our priors were trained on (the default env's)
VANILLA_PLANNER = ("mppi.temperature=1",)  # action="none" only, before planner_overrides (which may replace it)


@functools.cache
def planned_class(cls: type) -> type:
    """``cls`` (a stock vehicle class) driven by the wrapper's planner: ``act()`` executes
    ``self.planned_control()`` and ignores the action the env forwards; ``step`` keeps the
    controller's targets on what the vehicle does. A subclass, not a mixin: Python lets an object's
    ``__class__`` become only a class of its own layout."""

    def act(self, action=None) -> None:
        if action is None:  # the simulation step's call (highway-env's Road.act)
            self.action = self.planned_control()

    def step(self, dt: float) -> None:
        cls.step(self, dt)
        if hasattr(self, "target_lane_index"):  # highway-env's ControlledVehicle
            self.target_lane_index = self.lane_index
        if hasattr(self, "speed_index"):  # its MDPVehicle
            self.speed_index = self.speed_to_index(self.speed)
            self.target_speed = self.index_to_speed(self.speed_index)

    return type(f"Planned{cls.__name__}", (cls,), {"act": act, "step": step, "__doc__": planned_class.__doc__})


def discrete_controls(action_type) -> np.ndarray:
    """``(n, size)`` the normalised controls of a highway-env ``DiscreteAction``'s indices, in its
    order (``DiscreteAction.act``: the product grid of ``actions_per_axis`` values per axis)."""
    box = ContinuousAction.space(action_type)
    axes = np.linspace(box.low, box.high, action_type.actions_per_axis).T
    return np.array(list(itertools.product(*axes)), dtype=np.float32)


def speed_scaled(setup, target_speed: float):
    """``setup`` for a target speed ``v*`` above the paper's 9 m/s: the steering noise times
    ``9 / v*`` (the yaw rate a steering angle gives grows with the speed: the paper's 0.157 rad at
    30 m/s turns the car by 0.2 rad in a step) and the speed weight times ``(9 / v*)^2`` (the same
    cost for the same relative speed error, so that braking for a slower leader is not priced at
    11 times the paper's). Below 9 m/s, ``setup`` unchanged."""
    ratio = min(1.0, PAPER_SPEED / float(target_speed))
    if ratio == 1.0:
        return setup
    accel_noise, steer_noise = setup.mppi.noise_std
    return setup.with_overrides([f"mppi.noise_std={accel_noise},{steer_noise * ratio:.6g}",
                                 f"cost.w_speed={setup.cost.w_speed * ratio ** 2:.6g}"])


class MPPIWrapper(gym.Wrapper):
    """MPPI drives the ego of a highway-env env around the agent's action (the module docstring).

    :param env: a highway-env env (``gym.make("highway-fast-v0")``, any wrapper of one); anything else
        raises ``TypeError``.
    :param action: ``"high"``, ``"low"``, ``"none"`` or ``"meta"``: the agent-side action and how it becomes the prior.
    :param setup: the planner's setup (``agents.planning.setup``: ``"ours"``, ``"paper"`` or a
        ``PlannerSetup``), with ``planner_overrides``, the cost's target speed set to ``target_speed`` and, for an ego
        without a destination (highway, merge, racetrack), no goal-lane term (its "goal" only moves
        ahead along its lane: lane changes are the planner's choice).
    :param target_speed: [m/s] the cost's ``v*``; ``None``: the speed the env rewards
        (``StockEnvView.target_speed``). Above 9 m/s the setup is ``speed_scaled``.
    :param planner_overrides: setup overrides applied first (default ``STOCK_PLANNER``; ``()``: none),
        after ``VANILLA_PLANNER`` for ``action="none"``.
    :param refiner_kwargs: to ``agents.planning.mppi_policy.MPPIRefiner`` (``seed``, ``compiled``...).
    """

    def __init__(self, env: gym.Env, action: str = "high", setup: Any = "ours", target_speed: float | None = None,
                 planner_overrides=STOCK_PLANNER, **refiner_kwargs: Any):
        super().__init__(env)
        if action not in ACTIONS:
            raise ValueError(f"MPPIWrapper: action must be one of {list(ACTIONS)}, got {action!r}")
        self.view = StockEnvView(env)  # TypeError for an env that is not highway-env's
        inner = self.view.env
        self.mode, self.setup, self.refiner_kwargs = action, setup, refiner_kwargs
        self._target_speed = target_speed
        self.planner_overrides = tuple(planner_overrides)
        if action == "high" and not isinstance(env.action_space, spaces.Discrete):
            raise ValueError(f"MPPIWrapper(action='high') takes the env's own discrete action; "
                             f"{inner.spec.id if inner.spec else type(inner).__name__} has {env.action_space}: "
                             f"use action='low' or configure a DiscreteMetaAction")
        self.action_space = {"high": env.action_space, "low": spaces.Box(-1.0, 1.0, (2,), np.float32),
                             "none": spaces.Discrete(1), "meta": spaces.Discrete(len(MetaAction))}[action]
        if action == "meta":
            self.observation_space = observation_space(HOLO_OBSERVATION)
        self._scale = np.asarray(LIMITS.control_high, dtype=np.float32)
        self._idle = self._idle_action()
        self.refiner = None
        self._key = None
        self._prior = None
        self._frames = 0
        self._control = {"acceleration": 0.0, "steering": 0.0}
        self._plans, self._plan_time = 0, 0.0

    # ------------------------------------------------------------------ the agent's action
    def _prior_type(self) -> str:
        if self.mode == "meta":
            return "high"
        if self.mode != "high":
            return self.mode
        return "high" if isinstance(getattr(self.view.env.action_type, "actions", None), dict) else "low"

    def _agent_prior(self, action):
        """The agent's action as the refiner takes it (``MPPIRefiner.prior``), checked."""
        if self.mode == "none":
            discrete_action(action, 1, "MPPIWrapper", "0, the only action of vanilla MPPI's Discrete(1),",
                            "the planner drives: call env.step(0)")
            return None
        if self.mode == "low":  # finite values outside [-1, 1] are clipped, as the planner clips its prior
            return normalised_control(action, "MPPIWrapper", self._scale)
        if self.mode == "meta":
            return int(MetaAction(discrete_action(action, len(MetaAction), "MPPIWrapper", "a meta-action of "
                                                  f"{', '.join(f'{m.value} {m.name}' for m in MetaAction)}")))
        index = discrete_action(action, self.action_space.n, "MPPIWrapper", f"an action of {self.action_space}")
        action_type = self.view.env.action_type
        names = getattr(action_type, "actions", None)
        if isinstance(names, dict):  # DiscreteMetaAction: highway-env's meta-action names
            return int(MetaAction[names[index]])
        control = action_type.get_action(discrete_controls(action_type)[index])  # DiscreteAction: the control it means
        return np.array([control["acceleration"], control["steering"]], dtype=np.float32)

    def _env_action(self, action):
        """What the env's own action type is given (not executed: ``planned_class``)."""
        if self.mode == "meta":
            names = getattr(self.view.env.action_type, "actions_indexes", None)
            return names.get(MetaAction(int(action)).name, self._idle) if isinstance(names, dict) else self._idle
        return action if self.mode == "high" else self._idle

    def _idle_action(self):
        """The env's own action that means "no change": its IDLE meta-action, the control of its
        discrete grid nearest to none, or zeros (the env rebuilds its action type at each reset,
        from the same config)."""
        space, action_type = self.env.action_space, self.view.env.action_type
        if isinstance(getattr(action_type, "actions_indexes", None), dict) and "IDLE" in action_type.actions_indexes:
            return action_type.actions_indexes["IDLE"]
        if isinstance(space, spaces.Discrete):  # a DiscreteAction grid
            return int(np.argmin(np.abs(discrete_controls(action_type)).sum(-1)))
        return np.zeros(space.shape, dtype=space.dtype)

    # ------------------------------------------------------------------ planning
    def _refiner_for_episode(self):
        from agents.planning.mppi_policy import MPPIRefiner  # the planner (torch) only when a wrapper is made
        from agents.planning.setup import resolve_setup

        speed = self._target_speed if self._target_speed is not None else self.view.target_speed()
        key = (speed, self.view.has_destination, self._prior_type())
        if key != self._key:
            vanilla = VANILLA_PLANNER if key[2] == "none" else ()
            overrides = [*vanilla, *self.planner_overrides, f"cost.target_speed={speed}"] + ([] if key[1] else ["cost.w_goal_lane=0"])
            setup = speed_scaled(resolve_setup(self.setup).with_overrides(overrides), speed)
            self.refiner = MPPIRefiner(self.view, key[2], setup=setup, **self.refiner_kwargs)
            self._key = key
        return self.refiner

    def planned_control(self) -> dict:
        """The ego's control for this simulation step: re-planned every ``frames_per_plan`` steps."""
        if self._frames % self.view.frames_per_plan == 0:
            start = time.perf_counter()
            a, delta = self.refiner(self._prior)
            self._plan_time += time.perf_counter() - start
            self._plans += 1
            self._control = {"acceleration": float(a), "steering": float(delta)}
        self._frames += 1
        return self._control

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.view.new_episode(seed)
        ego = self.view.env.vehicle
        ego.__class__ = planned_class(type(ego))
        ego.planned_control = self.planned_control  # () -> {"acceleration": a, "steering": delta}
        self._refiner_for_episode().reset()
        self._frames, self._prior = 0, None
        return self._observation(obs, info), info

    def _observation(self, obs, info: dict):
        """The agent's observation: the env's own, or with ``"meta"`` ours (the env's kept in ``info``)."""
        if self.mode != "meta":
            return obs
        info["env_observation"] = obs
        return self.view.holo_observation(HOLO_OBSERVATION)

    def step(self, action):
        if self.refiner is None:
            raise RuntimeError("MPPIWrapper: call reset() before step()")
        self._prior = self._agent_prior(action)
        self._plans, self._plan_time = 0, 0.0
        obs, reward, terminated, truncated, info = self.env.step(self._env_action(action))
        result = self.refiner.last_result
        info["mppi"] = {"plans": self._plans, "plan_time_s": self._plan_time,
                        "effective_sample_size": None if result is None else result.effective_sample_size}
        return self._observation(obs, info), reward, terminated, truncated, info
