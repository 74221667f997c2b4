"""Model Predictive Path Integral control (the paper's Algorithm 1, phases 1.2-1.3), batched in torch.

Generic over the dynamics and the cost: ``dynamics(state (K, D), control (K, A)) -> (K, D)`` and
``cost(states (K, H + 1, D), controls (K, H, A)) -> (K,)`` (the whole trajectory at once, so a cost
can vectorise over the horizon too). A cost may integrate the dynamics itself, for speed:
``cost.rollout_cost(state (D,), controls (K, H, A)) -> (states (K, H + 1, D), costs (K,))`` is then
called instead of both (``agents.planning.compiled_cost``: it must integrate the solver's
dynamics). Names follow the paper: K samples, H horizon, ``Sigma`` the per-step sampling
covariance (diagonal), ``lambda`` the temperature, ``U_prior`` the nominal sequence around which
``U^k ~ N(U_prior, I_H (x) Sigma)`` is sampled.

Each call:

1. ``U^k = clip(U_prior + eps^k, u_min, u_max)``, ``eps^k ~ N(0, Sigma)`` per step;
2. roll out ``x_{t+1} = f(x_t, u^k_t)`` for all K at once (a loop over H only);
3. ``J^k = cost(x^k, U^k) + lambda * sum_t U_prior_t^T Sigma^-1 u^k_t`` (the paper's control term
   ``C``, the log-ratio of the proposal to the passive distribution up to a constant);
4. ``w_k = exp(-(J^k - min J) / lambda) / eta`` (infinite or NaN costs get weight 0; if every
   cost is infinite the weights are uniform), ``U* = sum_k w_k U^k``, which stays inside the box
   because it is a convex combination of samples inside it.

Departures from the paper: the first sample is the prior itself (``include_prior``), so the
update is never worse than the prior under the model's cost; samples are clipped to the box and
weighted as if they were not (as in the paper); an input with zero variance is not sampled and
is left out of the control term.

Extensions, each off by default (the paper) and on in the ``"ours"`` planner setup
(``agents.planning.setup``); ``docs/planning.md`` says why each exists and what it measured:

- ``brake_levels``: noise-free samples braking at these shares of ``u_min[0]`` over the whole
  horizon with the prior's steering (input 0 is the acceleration, as in ``[a, delta]``): around a
  prior that says IDLE or FASTER a sequence that brakes over the horizon is a 4-sigma draw.
- ``meta_action_samples``: the held plans of these meta-actions, given by the planner
  (``solve(fixed=)``), as noise-free samples: the turn a prior did not choose is one candidate away.
- ``rate_weight``: ``J^k`` also charges ``rate_weight * sum_t ||u_t - u_{t-1}||^2``, the first
  step against the control executed before (``control_rate_cost``): the comfort metric.

The noise-free samples take the places of samples 1, 2, ... (K stays) and are weighted like draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from holo_env.limits import LIMITS
from holo_env.meta_actions import MetaAction
from holo_env.validation import check_choice, check_real

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Cost = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
META_ACTION_SITES = ("anywhere", "junctions")  # MPPIConfig.meta_action_sites


@dataclass(frozen=True)
class MPPIConfig:
    """MPPI hyperparameters; defaults are the paper's."""

    horizon: int = 8  # H
    samples: int = 1000  # K
    noise_std: tuple[float, ...] = (0.8, 0.157)  # sqrt of diag(Sigma): [m/s^2], [rad]
    temperature: float = 0.01  # lambda
    control_low: tuple[float, ...] = LIMITS.control_low  # u_min = (-a_max, -delta_max)
    control_high: tuple[float, ...] = LIMITS.control_high  # u_max
    include_prior: bool = True  # sample 0 is U_prior itself (departure, see module docstring)
    brake_levels: tuple[float, ...] = ()  # noise-free braking samples, shares of a_max (extension; paper: none)
    # meta-actions whose held plans are noise-free samples (extension; paper: none): the planner
    # builds the plans (MPPIRefiner, from its lane graph) and passes them to solve(fixed=...)
    meta_action_samples: tuple[int, ...] = ()
    # where they are used (MPPIRefiner.meta_action_samples): "anywhere"; "junctions": all only near a fork
    meta_action_sites: str = "anywhere"
    # the planner's g (the prior's roll-out, the held meta-action plans) on the surface of a fork's
    # branch that leads to the goal follows that branch, not the closest lane (LaneGraph.goal_branches;
    # extension, paper: the closest lane): at the start of a fork the closest may lead elsewhere
    goal_branch_at_forks: bool = False
    # cost per squared change of the controls between steps, the first step against the control
    # executed before (solve(last_control=)); physical units, summed over the inputs (extension; paper: 0)
    rate_weight: float = 0.0
    device: str = "cpu"  # "cuda" when asked for and available
    dtype: torch.dtype = torch.float32

    def __post_init__(self):
        if self.horizon < 1 or self.samples < 1:
            raise ValueError(f"MPPIConfig: horizon and samples must be >= 1, got {self.horizon}, {self.samples}")
        check_real("MPPIConfig", "temperature", self.temperature, 0.0, low_open=True)
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError, ValueError) as error:
            raise ValueError(f"MPPIConfig.device: {self.device!r} is not a torch device ({error})") from None
        if not (len(self.noise_std) == len(self.control_low) == len(self.control_high)):
            raise ValueError("MPPIConfig: noise_std, control_low and control_high need one entry per "
                             f"control dimension, got {self.noise_std}, {self.control_low}, {self.control_high}")
        for i, (std, low, high) in enumerate(zip(self.noise_std, self.control_low, self.control_high)):
            check_real("MPPIConfig", f"noise_std[{i}]", std, 0.0)
            check_real("MPPIConfig", f"control_low[{i}]", low)
            check_real("MPPIConfig", f"control_high[{i}]", high, low, low_label=f"control_low[{i}]")
        if any(not 0.0 < level <= 1.0 for level in self.brake_levels) or len(self.brake_levels) >= self.samples:
            raise ValueError(f"MPPIConfig.brake_levels must be in (0, 1] and fewer than the samples, got "
                             f"{self.brake_levels}")
        if (any(int(h) != h or not 0 <= h < len(MetaAction) for h in self.meta_action_samples)
                or len(set(self.meta_action_samples)) < len(self.meta_action_samples)
                or 1 + len(self.brake_levels) + len(self.meta_action_samples) > self.samples):
            raise ValueError("MPPIConfig.meta_action_samples must be distinct meta-action indices in "
                             f"0..{len(MetaAction) - 1} ({', '.join(f'{a.value} {a.name}' for a in MetaAction)}), "
                             f"fewer than the samples with the brake levels, got {self.meta_action_samples}")
        check_choice("MPPIConfig", "meta_action_sites", self.meta_action_sites, META_ACTION_SITES)
        check_real("MPPIConfig", "rate_weight", self.rate_weight, 0.0)
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"MPPIConfig.device={self.device!r} but CUDA is not available; use 'cpu'")

    @property
    def control_dim(self) -> int:
        return len(self.noise_std)


@dataclass
class MPPIResult:
    """One planning call. Tensors on the solver's device.

    :param action: ``(A,)`` the first control of ``plan``, to execute.
    :param plan: ``(H, A)`` the updated sequence ``U*``.
    :param samples: ``(K, H, A)`` the sampled sequences ``U^k``; ``states``: ``(K, H + 1, D)`` their roll-outs.
    :param costs: ``(K,)`` ``J^k`` (control term included); ``weights``: ``(K,)``, summing to 1.
    :param effective_sample_size: ``1 / sum w_k^2``.
    """

    action: torch.Tensor
    plan: torch.Tensor
    samples: torch.Tensor
    states: torch.Tensor
    costs: torch.Tensor
    weights: torch.Tensor
    effective_sample_size: float


def control_cost(samples: torch.Tensor, prior: torch.Tensor, inv_sigma: torch.Tensor,
                 temperature: float) -> torch.Tensor:
    """``(K,)`` the paper's control term ``C(V) = λ sum_t U_prior_t^T Σ^-1 v_t`` of ``samples`` ``(K, H, A)``
    around ``prior`` ``(H, A)``; ``inv_sigma`` ``(A,)`` is ``diag(Σ^-1)``, 0 for an input with no noise."""
    weighted = prior * inv_sigma
    return temperature * torch.einsum("kha,kha->k", weighted.expand_as(samples), samples)


def control_rate_cost(samples: torch.Tensor, last_control=None) -> torch.Tensor:
    """``(K,)``: ``sum_t ||u_t - u_{t-1}||^2`` of ``samples`` ``(K, H, A)``, ``u_{-1}`` =
    ``last_control`` ``(A,)`` (``None``: zeros)."""
    before = torch.zeros_like(samples[0, :1]) if last_control is None else \
        torch.as_tensor(last_control, device=samples.device, dtype=samples.dtype).reshape(1, -1)
    changes = torch.diff(samples, dim=1, prepend=before[None].expand(samples.shape[0], -1, -1))
    return (changes**2).sum(dim=(1, 2))


def importance_weights(costs: torch.Tensor, temperature: float) -> torch.Tensor:
    """``exp(-(J - min J) / lambda)`` normalised; NaN/inf costs get weight 0 (uniform if all are).

    :param costs: ``(K,)``.
    :return: ``(K,)`` non-negative, summing to 1, never NaN.
    """
    finite = torch.isfinite(costs)
    if not bool(finite.any()):
        return torch.full_like(costs, 1.0 / costs.numel())
    shifted = torch.where(finite, costs - costs[finite].min(), torch.full_like(costs, math.inf))
    weights = torch.exp(-shifted / temperature)
    return weights / weights.sum()


class MPPI:
    """Batched MPPI over arbitrary dynamics and costs (see the module docstring).

    :param dynamics: ``f(x (K, D), u (K, A)) -> (K, D)``.
    :param cost: ``J(states (K, H + 1, D), controls (K, H, A)) -> (K,)`` without the control term.
    :param config: ``MPPIConfig``.
    :param seed: seed of the solver's own generator (reproducible sampling); ``None`` draws one.
    """

    def __init__(self, dynamics: Dynamics, cost: Cost | None = None, config: MPPIConfig = MPPIConfig(),
                 seed: int | None = None):
        self.dynamics, self.cost, self.config = dynamics, cost, config
        kw = dict(device=config.device, dtype=config.dtype)
        self.noise_std = torch.tensor(config.noise_std, **kw)
        self.low = torch.tensor(config.control_low, **kw)
        self.high = torch.tensor(config.control_high, **kw)
        # Sigma^-1 for the control term; a zero std (no noise on that input) contributes nothing.
        variance = self.noise_std**2
        self.inv_sigma = torch.where(variance > 0, 1.0 / torch.clamp(variance, min=1e-12), torch.zeros_like(variance))
        self.generator = torch.Generator(device=config.device)
        if seed is None:
            self.generator.seed()  # an unseeded Generator would start from torch's fixed default
        else:
            self.generator.manual_seed(seed)

    def sample(self, prior: torch.Tensor, fixed: torch.Tensor | None = None) -> torch.Tensor:
        """``(K, H, A)`` clipped samples around ``prior`` ``(H, A)``; with ``include_prior`` sample 0 is
        the prior itself; with ``brake_levels`` samples 1, 2, ... brake at those levels over the
        horizon, steering as the prior; ``fixed`` ``(M, H, A)`` (the plans of ``meta_action_samples``)
        take the next M places."""
        cfg = self.config
        noise = torch.randn((cfg.samples, cfg.horizon, cfg.control_dim), generator=self.generator,
                            device=prior.device, dtype=prior.dtype) * self.noise_std
        if cfg.include_prior:
            noise[0] = 0.0
        samples = torch.clamp(prior + noise, self.low, self.high)
        if cfg.brake_levels:
            rows = slice(1, 1 + len(cfg.brake_levels))
            levels = torch.tensor(cfg.brake_levels, device=prior.device, dtype=prior.dtype)
            samples[rows, :, 0] = levels[:, None] * self.low[0]
            samples[rows, :, 1:] = prior[:, 1:]
        if fixed is not None and len(fixed):
            start = 1 + len(cfg.brake_levels)
            samples[start:start + len(fixed)] = torch.clamp(fixed, self.low, self.high)
        return samples

    def rollout(self, state: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """``(K, H + 1, D)`` states from ``state`` ``(D,)`` under ``controls`` ``(K, H, A)``."""
        x = state.expand(controls.shape[0], -1)
        states = [x]
        for t in range(controls.shape[1]):
            x = self.dynamics(x, controls[:, t])
            states.append(x)
        return torch.stack(states, 1)

    def solve(self, state, prior=None, cost: Cost | None = None, fixed=None, last_control=None) -> MPPIResult:
        """One MPPI update around ``prior`` ``(H, A)`` (zeros if ``None``) from ``state`` ``(D,)``.

        ``cost`` replaces the solver's cost for this call (a planner builds one per time step).
        ``fixed`` ``(M, H, A)``: noise-free samples that replace M draws after the prior's and the
        brake samples (the planner's plans of ``meta_action_samples``), weighted like any draw.
        ``last_control`` ``(A,)``: the control executed before this one, the first step's reference
        of ``rate_weight`` (``None``: zeros, as the comfort metric's ``u_{-1}``).
        """
        cfg = self.config
        cost = cost or self.cost
        if cost is None:
            raise ValueError("MPPI.solve: no cost: pass cost= here or to MPPI(...)")
        kw = dict(device=cfg.device, dtype=cfg.dtype)
        state = torch.as_tensor(state, **kw)
        if not bool(torch.isfinite(state).all()):
            raise ValueError(f"MPPI.solve: the state must be finite, got {state.tolist()}")
        prior = torch.zeros((cfg.horizon, cfg.control_dim), **kw) if prior is None else torch.as_tensor(prior, **kw)
        if tuple(prior.shape) != (cfg.horizon, cfg.control_dim):
            raise ValueError(f"MPPI.solve: prior must have shape ({cfg.horizon}, {cfg.control_dim}), "
                             f"got {tuple(prior.shape)}")
        prior = torch.clamp(prior, self.low, self.high)
        if fixed is not None:
            fixed = torch.as_tensor(fixed, **kw)
            if fixed.dim() != 3 or tuple(fixed.shape[1:]) != (cfg.horizon, cfg.control_dim) or \
                    1 + len(cfg.brake_levels) + len(fixed) > cfg.samples:
                raise ValueError(f"MPPI.solve: fixed must have shape (M, {cfg.horizon}, {cfg.control_dim}) with "
                                 f"1 + {len(cfg.brake_levels)} brake samples + M <= {cfg.samples}, "
                                 f"got {tuple(fixed.shape)}")
        samples = self.sample(prior, fixed)
        if hasattr(cost, "rollout_cost"):  # a cost that integrates the solver's dynamics itself
            states, costs = cost.rollout_cost(state, samples)
        else:
            states = self.rollout(state, samples)
            costs = cost(states, samples)
        if cfg.rate_weight > 0:
            costs = costs + cfg.rate_weight * control_rate_cost(samples, last_control)
        costs = costs + control_cost(samples, prior, self.inv_sigma, cfg.temperature)
        weights = importance_weights(costs, cfg.temperature)
        plan = torch.einsum("k,kha->ha", weights, samples)
        ess = float(1.0 / (weights**2).sum())
        return MPPIResult(plan[0], plan, samples, states, costs, weights, ess)


def shift_plan(plan: torch.Tensor) -> torch.Tensor:
    """Vanilla MPPI's next prior: the plan without its first step, zero-padded. ``(H, A) -> (H, A)``."""
    return torch.cat([plan[1:], torch.zeros_like(plan[:1])])
