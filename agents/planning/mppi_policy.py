"""MPPI on the driving env: priors from any policy, vanilla MPPI, and an SB3-style ``MPPIPolicy``.

The prior ``U_prior`` (H x 2) comes from the agent's action:

- a meta-action ``h``: ``g`` rolled forward along the analytic model for H steps
  (``u_t = g(x_t, h)``, ``x_{t+1} = f(x_t, u_t)``, traffic ignored), ``meta_action_prior``. The
  meta-action is held over the horizon: Algorithm 1 re-queries the policy at every predicted
  step through the world model, which is the HOLO-MPPI policy's job (it needs the world model);
- a low-level action: held over the horizon, ``held_prior``;
- none (vanilla MPPI): the previous plan shifted by one step and zero-padded, zeros at the start.

MPPI (``agents.planning.mppi``) refines it under ``agents.planning.driving_cost`` and the first refined control is
executed. ``MPPIRefiner`` does that for one env; ``MPPIPolicy`` wraps a policy with it and the
env wrapper ``wrappers.MPPIAction`` exposes it as an action interface.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.model_files import check_finite_weights
from agents.planning.compiled_cost import CompiledDrivingCost
from agents.planning.compiled_meta_action import meta_action_plans_compiled
from agents.planning.driving_cost import DrivingCost, DrivingCostConfig, ego_reach, touchable_neighbours
from agents.planning.mppi import MPPI, MPPIConfig, MPPIResult, shift_plan
from agents.planning.setup import DEFAULT_SETUP, PlannerSetup, resolve_setup
from holo_env.geometry import VEHICLE_LENGTH, VEHICLE_WIDTH, bicycle_step, constant_velocity
from holo_env.limits import LIMITS
from holo_env.lane_graph import LaneGraph
from holo_env.meta_actions import DEFAULT_CONFIG as DEFAULT_META, MetaActionConfig, meta_action_control
from holo_env.planning_state import PlanningState
from holo_env.prediction import lane_paths

PRIOR_TYPES = ("none", "high", "low")


def meta_action_prior(graph: LaneGraph, state: np.ndarray, action: int, horizon: int, dt: float = LIMITS.control_period,
                      config: MetaActionConfig = DEFAULT_META, goal_branch=None, compiled: bool = False) -> np.ndarray:
    """``(H, 2)`` controls of meta-action ``action`` held for H steps from ``state`` ``(4,)``
    (``compiled``: as ``meta_action_plans``)."""
    return meta_action_plans(graph, state, [action], horizon, dt, config, compiled=compiled, goal_branch=goal_branch)[0]


def meta_action_plans(graph: LaneGraph, state: np.ndarray, actions, horizon: int, dt: float = LIMITS.control_period,
                      config: MetaActionConfig = DEFAULT_META, compiled: bool = False, goal_branch=None) -> np.ndarray:
    """``(M, H, 2)``: for each of the M meta-actions ``actions``, its controls held for H steps
    from ``state`` ``(4,)`` along the analytic model (traffic ignored). ``compiled``: ``g`` and the bicycle model
    in one compiled call (``compiled_meta_action.meta_action_plans_compiled``);
    ``goal_branch``: ``g``'s lane at forks (``meta_action_control``)."""
    if compiled:
        return meta_action_plans_compiled(graph, state, actions, horizon, dt, config, goal_branch)
    h = np.asarray(actions, dtype=int).reshape(-1)
    x = np.repeat(np.asarray(state, dtype=float).reshape(1, 4), len(h), axis=0)
    controls = []
    for _ in range(horizon):
        u = meta_action_control(graph, x, h, config, goal_branch)
        controls.append(u)
        x = bicycle_step(x, u, dt)
    return np.stack(controls, axis=1)


def planning_reach(speed: float, config: MPPIConfig, dt: float, margin: float = 10.0) -> float:
    """[m] radius of the local lane graph a plan needs: as far as full throttle gets in H steps,
    plus a margin for the lane width and the heading term of the lane search."""
    horizon_time = config.horizon * dt
    return abs(speed) * horizon_time + 0.5 * max(abs(np.asarray(config.control_low[0])),
                                                 config.control_high[0]) * horizon_time**2 + margin


def held_prior(control, horizon: int) -> np.ndarray:
    """``(H, 2)``: one low-level control held over the horizon."""
    return np.repeat(np.asarray(control, dtype=float).reshape(1, 2), horizon, axis=0)


class MPPIRefiner:
    """Plans one control per step for ``env`` (any wrapper of an ``HoloDrivingEnv``).

    :param env: the env planned for: its control bounds, step and arrival radius set the model,
        its episodes reset the planner, and ``observe()`` reads its ``planning_state()`` when a
        call is given no state (pass a ``holo_env.PlanningState`` to plan on logged data).
    :param prior_type: ``"none"`` (vanilla MPPI), ``"high"`` (meta-action priors) or ``"low"``
        (low-level priors in physical units).
    :param seed: seed of the MPPI sampler; an episode started by ``env.reset(seed=s)`` reseeds it
        with ``s + seed`` (Gymnasium's reproducibility contract: same seed, same episode; another
        ``seed`` drives the same episodes with other sampling noise, ``None`` counts as 0 there).
    :param num_threads: torch threads for planning (process-wide; one is fastest on a busy
        2-core machine); ``None`` leaves torch's setting alone.
    :param setup: what it plans with (``agents.planning.setup``): a preset name, ``"ours"`` (our
        measured best, the default) or ``"paper"`` (the paper's algorithm and cost), or a ``PlannerSetup``.
    :param mppi_config, cost_config: replace the setup's solver or cost settings when given.
    :param compiled: roll out and cost the samples with ``agents.planning.compiled_cost`` (numba,
        CPU, ~5-10x faster than torch at K = 1000); ``False`` uses the torch reference
        ``DrivingCost``, which is also what a CUDA device gets.
    """

    def __init__(self, env: gym.Env, prior_type: str = "none", setup: str | PlannerSetup = DEFAULT_SETUP,
                 mppi_config: MPPIConfig | None = None, cost_config: DrivingCostConfig | None = None,
                 seed: int | None = 0, num_threads: int | None = 1, compiled: bool = True):
        if prior_type not in PRIOR_TYPES:
            raise ValueError(f"prior_type must be one of {PRIOR_TYPES}, got {prior_type!r}")
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        setup = resolve_setup(setup)
        if mppi_config is not None or cost_config is not None:  # a section replaced whole: no preset any more
            given = [name for name, c in (("mppi_config", mppi_config), ("cost_config", cost_config)) if c is not None]
            setup = replace(setup, mppi=mppi_config or setup.mppi, cost=cost_config or setup.cost,
                            name=f"{setup.name} with {' and '.join(given)}")
        self.env, self.prior_type, self.setup = env, prior_type, setup
        mppi_config, cost_config = setup.mppi, setup.cost
        # The defaults agree with the env's (holo_env.limits); an env configured otherwise is followed.
        u = env.unwrapped
        cost_config = replace(cost_config, dt=u.config.dt, arrival_radius=u.config.arrival_radius)
        mppi_config = replace(mppi_config, control_low=tuple(float(x) for x in u.action_space.low),
                              control_high=tuple(float(x) for x in u.action_space.high))
        self.mppi_config, self.cost_config = mppi_config, cost_config
        self.compiled = compiled and mppi_config.device == "cpu"
        self._max_accel = max(abs(mppi_config.control_low[0]), abs(mppi_config.control_high[0]))
        dt = cost_config.dt
        self.solver = MPPI(lambda x, u: bicycle_step(x, u, dt), None, mppi_config, seed=seed)
        self.seed = seed or 0
        self.last_result: MPPIResult | None = None
        self.last_prior: np.ndarray | None = None
        self._plan: torch.Tensor | None = None
        self._episode: int | None = None  # the env episode the previous plan belongs to

    def reset(self) -> None:
        """Forget the previous plan (vanilla MPPI starts each episode from zeros)."""
        self._plan = None

    def start_step(self, episode_start=None) -> None:
        """Call before planning a step: forget the previous plan when a new episode began, told by
        ``episode_start`` (SB3's convention) or seen on the env (it was reset since the last plan),
        so that a reused planner never seeds an episode with the last plan of the one before."""
        u = self.env.unwrapped
        if episode_start is not None and bool(np.any(episode_start)):
            self.reset()
        if u.episode != self._episode:
            self.reset()
            if u.reset_seed is not None:
                # same seed, same episode: the sampler follows the env's reset(seed=...), so an
                # MPPI-driven episode does not depend on the episodes planned before it
                self.solver.generator.manual_seed(int(u.reset_seed) + self.seed)
        self._episode = u.episode

    def observe(self) -> PlanningState:
        """The env's current ``PlanningState`` (one call per control step), with the neighbours'
        paths over the horizon when the cost predicts them (``neighbour_paths``)."""
        state = self.env.unwrapped.planning_state()
        if self.cost_config.neighbour_prediction == "constant_velocity":
            return state
        return replace(state, neighbour_paths=self.neighbour_paths(state))

    def neighbour_paths(self, state: PlanningState) -> np.ndarray:
        """``(H, M, G, 3)`` the paths the cost checks ``state``'s neighbours against: along the lane
        graph from their observed poses (``"lanes"``, ``holo_env.prediction.lane_paths``), or along
        the routes the simulator holds (``"privileged_route"``, the ablation's oracle: read from the
        env, whose episode must be at ``state``). The vehicles no plan can reach are predicted at
        constant velocity (cheaper, the same costs: ``touchable_neighbours`` leaves them out either way)."""
        horizon, dt = self.mppi_config.horizon, self.cost_config.dt
        times, braking = dt * np.arange(1, horizon + 1), self.cost_config.neighbour_braking
        reach = ego_reach(state.ego[3], horizon, dt, self._max_accel)[-1] + 0.5 * math.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH)
        if self.cost_config.neighbour_prediction == "privileged_route":
            return self.env.unwrapped.privileged_route_paths(times, braking, reach)
        return lane_paths(state.lane_graph, state.neighbours, times, braking, near=(state.ego[:2], reach))

    def prior(self, agent_action=None, state: PlanningState | None = None) -> np.ndarray:
        """``(H, 2)`` prior for the agent's action (ignored for vanilla MPPI) from ``state``
        (default: the env's now)."""
        horizon = self.mppi_config.horizon
        if self.prior_type == "high":
            state = state or self.observe()
            return meta_action_prior(state.lane_graph, state.ego, int(np.asarray(agent_action).reshape(())),
                                     horizon, self.cost_config.dt, self.meta_action(state), self.goal_branch(state),
                                     compiled=self.compiled)
        if self.prior_type == "low":
            return held_prior(agent_action, horizon)
        if self._plan is None:
            return np.zeros((horizon, 2))
        return shift_plan(self._plan).cpu().numpy()

    def cost(self, state: PlanningState | None = None) -> DrivingCost | CompiledDrivingCost:
        """The driving cost of one planning state (neighbours, goal, lane graph around the ego)."""
        state = state or self.observe()
        graph = state.lane_graph.local(state.ego[:2], planning_reach(state.ego[3], self.mppi_config,
                                                                     self.cost_config.dt))
        neighbours, sizes, paths = self.touchable(state)
        if self.compiled:
            return CompiledDrivingCost(graph, state.goal, neighbours, sizes, self.cost_config,
                                       neighbour_paths=paths, goal_lane=state.goal_lane)
        return DrivingCost(graph, state.goal, neighbours, sizes, self.cost_config,
                           device=self.mppi_config.device, dtype=self.mppi_config.dtype,
                           neighbour_paths=paths, goal_lane=state.goal_lane)

    def touchable(self, state: PlanningState) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``state``'s neighbours, sizes and paths without those no plan can reach over the horizon
        (``driving_cost.touchable_neighbours``): fewer to check, the same costs."""
        horizon, dt = self.mppi_config.horizon, self.cost_config.dt
        paths = None
        if self.cost_config.neighbour_prediction != "constant_velocity":
            paths = state.neighbour_paths if state.neighbour_paths is not None else self.neighbour_paths(state)
        if paths is not None:
            poses = np.asarray(paths)[:horizon]
        else:
            times = dt * np.arange(1, horizon + 1)[:, None, None]
            poses = constant_velocity(np.asarray(state.neighbours, dtype=float), times)[..., None, :3]
        keep = touchable_neighbours(state.ego, poses, np.asarray(state.sizes, dtype=float),
                                    ego_reach(state.ego[3], horizon, dt, self._max_accel))
        return state.neighbours[keep], state.sizes[keep], None if paths is None else paths[:, keep]

    def __call__(self, agent_action=None, state: PlanningState | None = None) -> np.ndarray:
        """The physical ``[a, delta]`` to execute now."""
        self.start_step()
        state = state or self.observe()
        return self.plan(self.prior(agent_action, state), state)

    def meta_action_samples(self, state: PlanningState) -> list[int]:
        """The meta-actions whose held plans are this step's fixed samples: ``meta_action_samples``
        where ``meta_action_sites`` allows them: with ``"junctions"`` all, only where the ego's lane
        or one of its successors starts at a fork (``LaneGraph.after_fork``: the Roundabout's ring
        and the Intersection's arms, no lane of Straight or Merge)."""
        config = self.mppi_config
        if config.meta_action_sites == "anywhere" or not config.meta_action_samples:
            return list(config.meta_action_samples)
        graph = state.lane_graph
        lane = int(graph.project(state.ego[None, :2], state.ego[None, 2]).lane[0])
        near = [lane, *graph.successors[lane]]
        return list(config.meta_action_samples) if graph.after_fork[near].any() else []  # "junctions"

    def meta_action(self, state: PlanningState) -> MetaActionConfig:
        """The planner's ``g``: the env's (``state.meta_action``) with the setup's planner-side settings."""
        return self.setup.meta_action(state.meta_action)

    def goal_branch(self, state: PlanningState):
        """The ``goal_branch`` argument of the planner's ``g`` (``MPPIConfig.goal_branch_at_forks``):
        ``LaneGraph.goal_branches`` of the goal's lane, or ``None`` (the paper's closest lane)."""
        if not self.mppi_config.goal_branch_at_forks:
            return None
        return state.lane_graph.goal_branches(state.goal_lane)

    def plan(self, prior: np.ndarray, state: PlanningState | None = None) -> np.ndarray:
        """MPPI around ``prior`` ``(H, 2)`` from ``state`` (default: the env's now); the first
        refined control. The previous plan (kept between calls) is vanilla MPPI's next prior and its
        first control the reference of the rate weight. With ``meta_action_samples`` the
        held plans of those meta-actions (``meta_action_plans``; which ones: the method
        ``meta_action_samples``) are noise-free samples, for any prior type (vanilla MPPI too:
        they need only the lane graph)."""
        state = state or self.observe()
        fixed = None
        actions = self.meta_action_samples(state)
        if actions:
            fixed = meta_action_plans(state.lane_graph, state.ego, actions, self.mppi_config.horizon,
                                      self.cost_config.dt, self.meta_action(state), compiled=self.compiled,
                                      goal_branch=self.goal_branch(state))
        last_control = self._plan[0] if self._plan is not None else None  # executed at the step before
        result = self.solver.solve(state.ego, prior, self.cost(state), fixed=fixed, last_control=last_control)
        self.last_prior, self.last_result, self._plan = prior, result, result.plan
        return result.action.cpu().numpy().astype(np.float32)


class MPPIPolicy:
    """``MPPIPolicy(policy, env)``: any SB3 model or callable becomes the prior of MPPI.

    ``predict(obs, state, episode_start, deterministic)`` follows SB3 and returns the physical
    ``[a, delta]`` for an env with the default ``action_type="physical"``. The prior type is
    read from the policy's action space (``Discrete(5)``: meta-actions; ``Box``: low-level,
    rescaled to physical units if the box is ``[-1, 1]``); ``policy=None`` is vanilla MPPI. A
    plain callable ``obs -> action`` needs ``prior_type``. ``refiner_kwargs`` go to ``MPPIRefiner``:
    ``setup="ours"`` (the default) or ``"paper"``, ``seed``...
    """

    def __init__(self, policy: Any, env: gym.Env, prior_type: str | None = None, **refiner_kwargs: Any):
        check_finite_weights("policy", getattr(policy, "policy", policy))
        self.policy = policy
        if prior_type is None:
            prior_type = "none" if policy is None else _prior_type_of(policy)
        self.refiner = MPPIRefiner(env, prior_type, **refiner_kwargs)
        self._scale = None
        space = getattr(policy, "action_space", None)
        if prior_type == "low" and isinstance(space, gym.spaces.Box) and np.allclose(space.high, 1.0):
            self._scale = np.asarray(env.unwrapped.action_space.high, dtype=np.float32)

    def _agent_action(self, obs, deterministic: bool):
        if self.policy is None:
            return None
        if hasattr(self.policy, "predict"):
            action = self.policy.predict(obs, deterministic=deterministic)[0]
        else:
            action = self.policy(obs)
        return self._prior_units(action)

    def _prior_units(self, action) -> np.ndarray:
        """The agent's action as the refiner takes it: a normalised low-level action in physical units."""
        action = np.asarray(action)
        return action * self._scale if self._scale is not None else action

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        self.refiner.start_step(episode_start)
        return self.refiner(self._agent_action(obs, deterministic)), state


def _prior_type_of(policy: Any) -> str:
    space = getattr(policy, "action_space", None)
    if isinstance(space, gym.spaces.Discrete):
        return "high"
    if isinstance(space, gym.spaces.Box):
        return "low"
    raise ValueError("MPPIPolicy: cannot tell the prior type of this policy (no Discrete / Box "
                     "action_space); pass prior_type='high' or 'low'")

