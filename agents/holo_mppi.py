"""The HOLO-MPPI policy (the paper's Algorithm 1): a learned prior rolled out through the world model, refined by MPPI.

Phase 1.1: from the current observation, for t = 0..H-1: ``h_t = pi(o_t)``, ``u_t = g(x_t, h_t)``
(a low-level policy gives ``u_t`` directly), ``o_{t+1} = F_phi(x_t, o_t, u_t)``; this gives
``U_prior``. Phases 1.2-1.3: MPPI around ``U_prior`` with the analytic roll-outs of
``agents.planning.driving_cost`` (the image is not predicted for the samples, as in the paper). The first
refined control is executed.

One class serves every prior: a high-level SB3 model (``Discrete(5)``) is HOLO-MPPI, a
low-level one (``Box``) is SAC + MPPI, ``None`` is vanilla MPPI. Without a trained world model
(``world_model=None``) the image is predicted by the shift map ``T`` alone.

SB3 priors and the residual net run compiled in the roll-out (``agents.networks.inference``: ONNX
Runtime by default), which takes the same greedy actions as ``model.predict(obs,
deterministic=True)`` at a fraction of its overhead.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.model_files import check_finite_weights
from agents.networks.inference import compiled_policy
from agents.planning.compiled_meta_action import meta_action_control_one
from agents.planning.mppi_policy import MPPIPolicy
from agents.networks.world_model import HybridWorldModel, ImageResidualNet
from holo_env.history import MotionTracker, history_frames, stacked_kinematics
from holo_env.meta_actions import meta_action_control
from holo_env.observation import KINEMATICS_FEATURES, kinematics_observation
from holo_env.planning_state import PlanningState


class HoloMPPI(MPPIPolicy):
    """SB3-style ``predict(obs, state, episode_start, deterministic)`` for one env.

    :param policy: the prior (SB3 model or callable ``obs -> action``; see ``MPPIPolicy``), or ``None``.
    :param env: the env (any wrapper of an ``HoloDrivingEnv`` with the physical action).
    :param world_model: the learned image residual ``F_img``; ``None`` uses ``T`` alone.
    :param inference_backend: how the prior and ``F_img`` run at batch 1
        (``agents.networks.inference.BACKENDS``: ``"onnx"``, ``"torchscript"``).
    :param refiner_kwargs: ``prior_type`` (``MPPIPolicy``'s) and ``MPPIRefiner``'s ``setup`` (``"ours"``,
        the default, or ``"paper"``: ``agents.planning.setup``), ``mppi_config``, ``cost_config``, ``seed``,
        ``num_threads``, ``compiled``.
    """

    def __init__(self, policy: Any, env: gym.Env, world_model: ImageResidualNet | None = None,
                 inference_backend: str = "onnx", **refiner_kwargs: Any):
        if world_model is not None and not isinstance(world_model, torch.nn.Module):
            raise TypeError(f"HoloMPPI: world_model takes the residual network, got {type(world_model).__name__} "
                            f"{world_model!r}: load a file with agents.model_files.load_world_model(path)")
        check_finite_weights("world_model", world_model)
        super().__init__(policy, env, **refiner_kwargs)
        self.world = HybridWorldModel(world_model, env.unwrapped.config, backend=inference_backend,
                                      compiled=self.refiner.compiled)
        self._traced = compiled_policy(policy, inference_backend) if policy is not None else None
        # a prior that reads a motion history (holo_env.history) gets the real past, then the world's predictions
        frames = history_frames(policy)
        self.tracker = MotionTracker(frames) if frames > 1 else None
        self._window = None  # (ego (B + 1, 4), others (B + 1, M, 4)): b steps back at index b, from the query's step
        self._bound = None  # (call, output, the world's buffers it reads): the prior on them, without conversions

    def _prior_action(self, deterministic: bool):
        """The prior's action on the world model's current prediction."""
        if self.tracker is not None:
            return self._history_prior_action(deterministic)
        if self._traced is not None and deterministic:
            if self.world.compiled and hasattr(self._traced, "bind"):
                if self._bound is None or self._bound[2] is not self.world.buffers:
                    self._bound = (*self._traced.bind(list(self.world.buffers[:3])), self.world.buffers)
                call, output, _ = self._bound
                call()
                return self._prior_units(output[0].copy())
            with torch.no_grad():
                action = self._traced(self.world.kinematics, self.world.image, self.world.goal_observation)[0]
            return self._prior_units(action.numpy())
        return self._agent_action(self.world.obs, deterministic)

    def _history_prior_action(self, deterministic: bool):
        """The history prior on the world's prediction: its kinematics beside the rows' states back
        in the window (predicted, then the real past)."""
        ego_past, others_past = self._window
        cfg = self.world.config
        # block 0 from the same states as the past blocks' rows (nearest_others), not the world's own
        # buffer: the compiled world step sorts the rows itself and a tie could order them otherwise
        current = kinematics_observation(ego_past[0], others_past[0], cfg)
        kinematics = stacked_kinematics(current, ego_past, others_past, self.tracker.frames, self.tracker.stride, cfg)
        if self._traced is not None and deterministic:
            with torch.no_grad():
                action = self._traced(torch.from_numpy(kinematics)[None], self.world.image,
                                      self.world.goal_observation)[0]
            return self._prior_units(action.numpy())
        return self._agent_action({**self.world.obs, "kinematics": kinematics}, deterministic)

    def rollout_prior(self, obs: dict, deterministic: bool = True, state: PlanningState | None = None) -> np.ndarray:
        """Phase 1.1: ``U_prior`` ``(H, 2)`` from the policy rolled out through the world model,
        starting from ``obs`` and ``state`` (default: the env's now)."""
        state = state or self.refiner.observe()
        width = len(KINEMATICS_FEATURES)  # (a MotionHistory env's observation: the world model reads the first block)
        self.world.reset({**obs, "kinematics": np.asarray(obs["kinematics"])[..., :width]}, state.ego,
                         state.neighbours, state.goal)
        if self.tracker is not None:
            self._window = self.tracker.record(self.refiner.env)
        controls = []
        horizon = self.refiner.mppi_config.horizon
        goal_branch, meta_action = self.refiner.goal_branch(state), self.refiner.meta_action(state)
        low, high = self.refiner.solver.low.cpu().numpy(), self.refiner.solver.high.cpu().numpy()
        for t in range(horizon):
            action = self._prior_action(deterministic)
            if self.refiner.prior_type == "high":
                h = int(np.asarray(action).reshape(()))
                if self.refiner.compiled:
                    control = meta_action_control_one(state.lane_graph, self.world.ego, h, meta_action, goal_branch)
                else:
                    control = meta_action_control(state.lane_graph, self.world.ego[None], np.array([h]),
                                                  meta_action, goal_branch)[0]
            else:
                control = np.clip(np.asarray(action, dtype=float).reshape(2), low, high)
            controls.append(control)
            if t + 1 < horizon:  # the last prediction would feed no further query
                self.world.advance(control)
                if self.tracker is not None:
                    ego_past, others_past = self._window
                    self._window = (np.concatenate([self.world.ego[None], ego_past]),
                                    np.concatenate([self.world.neighbours[None], others_past]))
        return np.stack(controls)

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """SB3's signature; ``state`` is SB3's recurrent state (unused, returned as given)."""
        if self.policy is None:
            return super().predict(obs, state, episode_start, deterministic)
        self.refiner.start_step(episode_start)
        moment = self.refiner.observe()
        return self.refiner.plan(self.rollout_prior(obs, deterministic, moment), moment), state
