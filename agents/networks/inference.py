"""Batch-1 inference in the planner's inner loop: traced SB3 policies and world-model residual.

HOLO-MPPI queries the prior and the image residual H times per control step, one observation at
a time. At batch 1 these small networks cost PyTorch's per-module Python dispatch, not
arithmetic: ``torch.jit.trace`` followed by ``torch.jit.freeze`` removes it, about halving the
time of each call on this machine (``benchmarks/plan_time.py`` times the whole step). The traced
functions take tensors and equal the eager modules (``tests/test_inference.py``).

Each model is traced once per process (about 0.1 s) and the trace is reused for every planner
built on it. Freezing may fold weights into the graph, so after training a model that was
already traced, call ``clear_cache()``.

Tensors: kinematics ``(1, 10, 7)``, image ``(1, 1, 80, 80)`` in [0, 1], goal ``(1, 2)``,
low-level action ``(1, 2)`` (physical units).
"""

from __future__ import annotations

import warnings
import weakref
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

PolicyFunction = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def _example(kinematics_shape=(10, 7), image_shape=(1, 80, 80)) -> tuple[torch.Tensor, ...]:
    kinematics = torch.zeros(1, *kinematics_shape)
    kinematics[:, :3, 0] = 1.0  # the ego and two others present: the traced graph must not depend on it
    return kinematics, torch.zeros(1, *image_shape), torch.zeros(1, 2)


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> its traced function


def clear_cache() -> None:
    """Forget every trace (after changing the weights of a model already traced)."""
    _CACHE.clear()


def _trace(module: nn.Module, example: tuple[torch.Tensor, ...]) -> Callable[..., torch.Tensor]:
    # TorchScript is deprecated in favour of torch.compile, but here (torch 2.13, CPU) compiling the
    # world model took 43 s per process and left a batch-1 call as slow as eager (1.21 vs 1.28 ms);
    # tracing halves it. The tracer's warnings are about branches
    # in nn.MultiheadAttention's argument checks; the traced graph is checked against the eager
    # modules on varied inputs in tests/test_inference.py.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        return torch.jit.freeze(torch.jit.trace(module.eval(), example, check_trace=False))


class _SB3Head(nn.Module):
    """An SB3 network on the Dict observation, called with tensors; SB3 scales uint8 images by 1/255
    inside, so the [0, 1] image is passed as 0-255."""

    def __init__(self, network: nn.Module, kind: str):
        super().__init__()
        self.network, self.kind = network, kind

    def forward(self, kinematics, image, goal):
        obs = {"kinematics": kinematics, "image": image * 255.0, "goal": goal}
        if self.kind == "dqn":
            return self.network(obs).argmax(dim=1)  # (1,) the greedy meta-action
        mean, _, _ = self.network.get_action_dist_params(obs)
        return torch.tanh(mean)  # (1, 2) SAC's deterministic action, normalised to [-1, 1]


def traced_policy(policy: Any) -> PolicyFunction | None:
    """``(kinematics, image, goal) -> action`` of a deterministic SB3 DQN or SAC model, traced.

    DQN gives the greedy meta-action ``(1,)``, SAC its normalised mean action ``(1, 2)``.
    ``None`` for anything else (plain callables keep their numpy path).
    """
    try:
        if policy in _CACHE:
            return _CACHE[policy]
    except TypeError:  # not weak-referenceable: no caching
        pass
    q_net, actor = getattr(policy, "q_net", None), getattr(policy, "actor", None)
    if isinstance(q_net, nn.Module) and hasattr(policy, "exploration_rate"):
        head = _SB3Head(q_net, "dqn")
    elif isinstance(actor, nn.Module) and hasattr(policy, "ent_coef"):
        head = _SB3Head(actor, "sac")
    else:
        return None
    kinematics_shape = policy.observation_space["kinematics"].shape
    image_shape = policy.observation_space["image"].shape
    traced = _trace(head, _example(kinematics_shape, image_shape))
    _CACHE[policy] = traced
    return traced


def traced_residual(net: nn.Module) -> Callable[..., torch.Tensor]:
    """``(kinematics, image, goal, action) -> residual (1, 1, 80, 80)`` of an ``ImageResidualNet``, traced."""
    if net not in _CACHE:
        _CACHE[net] = _trace(net, (*_example(), torch.zeros(1, 2)))
    return _CACHE[net]
