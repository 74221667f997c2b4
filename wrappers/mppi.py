"""The MPPI-refined action interface: the agent's action becomes MPPI's prior.

``gym.make(id, action_type="mppi")`` is vanilla MPPI (``Discrete(1)``: there is nothing to
choose, the planner drives); ``"mppi-high"`` takes meta-actions (``Discrete(5)``) and
``"mppi-low"`` normalised low-level actions (``Box(-1, 1, (2,))``) as priors. Each step plans
with the planner it was given (``agents.planning.mppi_policy.MPPIRefiner``; the wrappers import nothing of
``agents``, ``wrappers.registration`` composes them) and executes the first refined control;
``info["mppi"]`` carries the effective sample size.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wrappers.actions import META_ACTIONS, discrete_action, normalised_control


class MPPIAction(gym.Wrapper):
    """MPPI around the agent's action (see the module docstring).

    :param env: an ``HoloDrivingEnv`` with its physical ``[a, delta]`` action.
    :param refiner: the planner of that env, e.g. ``agents.planning.mppi_policy.MPPIRefiner(env, prior_type)``
        (what ``gym.make(id, action_type="mppi...")`` builds): its ``prior_type`` (``"none"``,
        ``"high"`` or ``"low"``) sets the action space, ``refiner(agent_action)`` gives the control.
    """

    def __init__(self, env: gym.Env, refiner: Any):
        super().__init__(env)
        prior_type = getattr(refiner, "prior_type", None)
        if prior_type not in ("none", "high", "low"):
            raise TypeError(f"MPPIAction: refiner must be a planner with prior_type 'none', 'high' or 'low' "
                            f"(e.g. agents.planning.mppi_policy.MPPIRefiner(env, 'high')), got {refiner!r}")
        self.refiner, self.prior_type = refiner, prior_type
        self._scale = np.asarray(env.action_space.high, dtype=np.float32)
        self.action_space = {"none": spaces.Discrete(1), "high": spaces.Discrete(5),
                             "low": spaces.Box(-1.0, 1.0, (2,), np.float32)}[prior_type]

    def reset(self, **kwargs):
        self.refiner.reset()
        return self.env.reset(**kwargs)

    def step(self, action):
        # Checked, not coerced (wrappers.actions): what the action space holds, nothing else.
        if self.prior_type == "none":
            # The planner drives; the only action is 0 (what env.action_space.sample() gives).
            discrete_action(action, 1, "MPPIAction", "0, the only action of vanilla MPPI's Discrete(1),",
                            "the planner drives: call env.step(0) or env.step(env.action_space.sample())")
            agent_action = None
        elif self.prior_type == "high":
            agent_action = discrete_action(action, 5, "MPPIAction", "a meta-action in 0..4", META_ACTIONS)
        else:  # finite values outside [-1, 1] are clipped, as the planner clips its prior to the box
            agent_action = normalised_control(action, "MPPIAction", self._scale)
        control = self.refiner(agent_action)
        obs, reward, terminated, truncated, info = self.env.step(control)
        info["mppi"] = {"effective_sample_size": self.refiner.last_result.effective_sample_size}
        return obs, reward, terminated, truncated, info


class HoloMPPIControl(gym.Wrapper):
    """The env driven by an ``agents.holo_mppi.HoloMPPI`` planner (Algorithm 1) around its prior.

    ``HoloMPPIControl(env, HoloMPPI(prior_model, env, world_model=net))``: the action space is
    ``Discrete(1)``, as for vanilla MPPI (the planner drives; ``step(0)`` is the only action), so
    any evaluation loop, recorder or vec env runs HOLO-MPPI, SAC + MPPI (a low-level prior) or
    vanilla MPPI (``policy=None``). ``info["mppi"]`` carries the prior plan and the effective
    sample size.

    :param env: the ``HoloDrivingEnv`` (physical ``[a, delta]`` action) the planner was built on.
    :param planner: a ``HoloMPPI`` (anything with SB3's ``predict`` and a ``refiner``).
    """

    def __init__(self, env: gym.Env, planner: Any):
        super().__init__(env)
        if not (hasattr(planner, "predict") and hasattr(planner, "refiner")):
            raise TypeError(f"HoloMPPIControl: planner must be an agents.holo_mppi.HoloMPPI, got {planner!r}")
        self.planner = planner
        self.action_space = spaces.Discrete(1)
        self._obs = None

    def reset(self, **kwargs):
        self.planner.refiner.reset()
        self._obs, info = self.env.reset(**kwargs)
        return self._obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("HoloMPPIControl: call reset() before step()")
        discrete_action(action, 1, "HoloMPPIControl", "0, the only action of its Discrete(1),",
                        "the planner drives: call env.step(0) or env.step(env.action_space.sample())")
        control, _ = self.planner.predict(self._obs)
        self._obs, reward, terminated, truncated, info = self.env.step(control)
        refiner = self.planner.refiner
        info["mppi"] = {"effective_sample_size": refiner.last_result.effective_sample_size,
                        "prior": refiner.last_prior}
        return self._obs, reward, terminated, truncated, info
