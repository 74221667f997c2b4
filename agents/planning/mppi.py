"""Model Predictive Path Integral control (the paper's Algorithm 1, phases 1.2-1.3), batched in torch.

Generic over the dynamics and the cost: ``dynamics(state (K, D), control (K, A)) -> (K, D)`` and
``cost(states (K, H + 1, D), controls (K, H, A)) -> (K,)`` (the whole trajectory at once, so a cost
can vectorise over the horizon too). A cost may integrate the dynamics itself, for speed:
``cost.rollout_cost(state (D,), controls (K, H, A)) -> (states (K, H + 1, D), costs (K,))`` is then
called instead of both (``agents.planning.compiled_cost``: it must integrate the solver's
dynamics). Names follow the paper: K samples, H horizon, ``Sigma`` the
per-step sampling covariance (diagonal), ``lambda`` the temperature, ``U_prior`` the nominal
sequence around which ``U^k ~ N(U_prior, I_H (x) Sigma)`` is sampled.

Each call:

1. ``U^k = clip(U_g + eps^k, u_min, u_max)``, ``eps^k ~ N(0, Sigma)`` per step, ``U_g`` the
   sample's nominal (``U_prior`` for all K in the paper; see the extension below);
2. roll out ``x_{t+1} = f(x_t, u^k_t)`` for all K at once (a loop over H only);
3. ``J^k = cost(x^k, U^k) + C(U^k)``, ``C`` the control term (``control_cost``); with one nominal
   it is the paper's ``C(V) = lambda * sum_t U_prior_t^T Sigma^-1 v_t``;
4. ``w_k = exp(-(J^k - min J) / lambda) / eta`` (infinite or NaN costs get weight 0; if every
   cost is infinite the weights are uniform), ``U* = sum_k w_k U^k``, which stays inside the box
   because it is a convex combination of samples inside it.

Departure from the paper: the first sample is the prior itself (``include_prior``), so the
update is never worse than the prior under the model's cost; with ``lambda = 0.01`` the
effective sample size is a handful and MPPI is close to "keep the best sample".

Extension, off by default (``brake_levels = ()``, the paper): noise-free samples that brake at
these fractions of the full deceleration ``u_min[0]`` over the whole horizon, with the prior's
steering (input 0 is the acceleration, as in the driving instantiation's ``[a, delta]``). They take
the places of samples 1, 2, ... (the solver's K stays) and are weighted like draws from q, as the
prior's own sample is. Why: the noise is N(0, 0.8^2) per step around a prior that says IDLE or
FASTER, so a sequence that brakes hard over the whole horizon is a 4-sigma draw, and when
the prior's own plan is predicted to collide the cheapest sample is a swerve (measured in the
Intersection and the Roundabout: ``docs/planning.md``, "The brake samples").

Extension, off by default (``meta_action_samples = ()``, the paper): the next samples after the
brake ones are given plans (``solve(..., fixed=)``), noise-free and weighted like draws from q; the
driving planner passes the plans of these meta-actions, each held over the horizon
(``agents.planning.mppi_policy.meta_action_plans``). Why: a prior that says IDLE at a fork where
the goal needs the turn keeps its samples near the wrong branch; LANE_LEFT / LANE_RIGHT is the
adjacent branch there, so the turn is one candidate away (``docs/planning.md``, "The meta-action
samples").

Extension, off by default (``rate_weight = 0``, the paper): ``J^k`` also charges
``rate_weight * sum_t ||u_t - u_{t-1}||^2``, the first step against the control executed before
(``control_rate_cost``). Why: the comfort metric is the mean of that squared change, and a prior
that alternates FASTER and SLOWER (a = +-a_max) has every sample around it jump with it; with the
previous plan's samples beside them the smooth continuation can win.

Extension, off by default (``effort_weight = 0``, the paper): ``J^k`` also charges
``effort_weight * sum_t ||u_t||^2``. Why: the effort metric is its per-step mean, and the samples
around a prior that says FASTER or SLOWER (a = +-a_max) spend it even where the task needs none;
MPPI's own control term (below) pulls towards zero too, but scaled by the temperature (0.01) it is
small beside the driving cost.

Extension, off by default (``brake_share = 0``, the paper): a share of the K samples, the last, is
drawn around a braking nominal, ``a = -brake_share_level * a_max`` over the horizon with the prior's
steering, with the same noise, and weighted by the mixture rule below. Why: the brake samples
above are a handful of sequences with one steering profile, the prior's, and in the Intersection
every one of them can be predicted to collide where a brake a few tenths of a metre to the side
is not (a replay: ``docs/planning.md``, "The braking group"); the draws around a prior that says
FASTER never brake enough, so nothing in between is sampled.

Extension, off by default (``previous_plan_share = 0``, the paper): a share of the K samples is
drawn around a second nominal, the previous plan shifted by one step (``solve(..., previous=)``),
its first one noise-free; all K are weighted together. A learned prior that changes its mind
between steps can then be overruled by the plan the controller is already executing when that
plan is cheaper (temporal consistency). Its control term follows from the importance weights:

Importance weights (Williams et al. 2017), λ = lambda, Σ = Sigma, ``U^T Σ^-1 V`` short for
``sum_t u_t^T Σ^-1 v_t``. With p = N(0, Σ) per step the base (passive) distribution and q the
proposal the samples V are drawn from, MPPI estimates the mean of the optimal distribution
q*(V) ∝ exp(-S(V)/λ) p(V), S the trajectory cost, by self-normalised importance sampling:

    w(V) ∝ exp(-S(V)/λ) p(V)/q(V) = exp(-(S(V) + C(V))/λ),   C(V) = λ log(q(V)/p(V)) + const.

One nominal, q = N(U, Σ):  λ log(q/p)(V) = λ U^T Σ^-1 V - ½ λ U^T Σ^-1 U; the second term is the
same for every sample and drops out, leaving the paper's C(V) = λ U^T Σ^-1 V.

G nominals, q = sum_g π_g N(U_g, Σ), π_g the share of the K samples drawn around U_g:

    λ log(q/p)(V) = λ logsumexp_g( log π_g + U_g^T Σ^-1 V - ½ U_g^T Σ^-1 U_g )
                  = λ U_1^T Σ^-1 V - λ log r_1(V) + const,
    r_1(V) = π_1 N(V; U_1, Σ) / q(V), the probability that V was drawn by group 1 (the prior's).

``control_cost`` returns the second form, so with one group (r_1 = 1) it is the paper's term
exactly. With several, ``½ λ U_g^T Σ^-1 U_g`` differs between groups and does not drop out:
charging each sample ``λ U_g^T Σ^-1 V`` against its own nominal (this module's first version)
over-charged group g by ``½ λ U_g^T Σ^-1 U_g``, 0.56 for a = 3 m/s^2 held over 8 steps at
λ = 0.01, i.e. a factor e^-56 on that group's weights.

Why the mixture density q (the "balance heuristic" of multiple importance sampling, Veach and
Guibas 1995) and not per-group weights p/q_g (each sample against its own component, ½ term
included)? Both are consistent, but the balance heuristic's variance is provably close to the
least of any way of combining the groups: p/q <= min_g p/(π_g q_g), so a sample in the tail of its
own group, where another group is dense, does not get the outsized weight p/q_g would give it;
and a sample's weight depends on the sequence alone, not on which group drew it.

Departures that remain: samples are clipped to the control box after sampling and weighted as
if they were not (as in the paper); the noise-free first sample of each group (``include_prior``)
is weighted like a draw from q; an input with zero variance is not sampled and is left out of p
and q (``inv_sigma`` 0), so it does not tell the groups apart.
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
META_ACTION_SITES = ("anywhere", "branches", "junctions")  # MPPIConfig.meta_action_sites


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
    previous_plan_share: float = 0.0  # samples around the shifted previous plan (extension; paper: 0)
    brake_levels: tuple[float, ...] = ()  # noise-free braking samples, shares of a_max (extension; paper: none)
    brake_share: float = 0.0  # samples drawn around a braking nominal (extension; paper: 0) ...
    brake_share_level: float = 0.5  # ... braking at this share of a_max, steering as the prior
    # meta-actions whose held plans are noise-free samples (extension; paper: none): the planner
    # builds the plans (MPPIRefiner, from its lane graph) and passes them to solve(fixed=...)
    meta_action_samples: tuple[int, ...] = ()
    # where they are used (MPPIRefiner.meta_action_samples): "anywhere"; "branches": LANE_LEFT /
    # LANE_RIGHT only where they choose a branch at a fork; "junctions": all only near a fork
    meta_action_sites: str = "anywhere"
    # the planner's g (the prior's roll-out, the held meta-action plans) on the surface of a fork's
    # branch that leads to the goal follows that branch, not the closest lane (LaneGraph.goal_branches;
    # extension, paper: the closest lane): at the start of a fork the closest may lead elsewhere
    goal_branch_at_forks: bool = False
    # cost per squared change of the controls between steps, the first step against the control
    # executed before (solve(last_control=)); physical units, summed over the inputs (extension; paper: 0)
    rate_weight: float = 0.0
    # cost per squared control, sum_t ||u_t||^2, physical units (extension; paper: 0)
    effort_weight: float = 0.0
    device: str = "cpu"  # "cuda" when asked for and available
    dtype: torch.dtype = torch.float32

    def __post_init__(self):
        if self.horizon < 1 or self.samples < 1:
            raise ValueError(f"MPPIConfig: horizon and samples must be >= 1, got {self.horizon}, {self.samples}")
        if not self.temperature > 0:
            raise ValueError(f"MPPIConfig.temperature must be > 0, got {self.temperature}")
        if not (len(self.noise_std) == len(self.control_low) == len(self.control_high)):
            raise ValueError("MPPIConfig: noise_std, control_low and control_high need one entry per "
                             f"control dimension, got {self.noise_std}, {self.control_low}, {self.control_high}")
        if any(s < 0 for s in self.noise_std) or any(lo > hi for lo, hi in zip(self.control_low, self.control_high)):
            raise ValueError("MPPIConfig: noise_std must be >= 0 and control_low <= control_high")
        if not 0.0 <= self.previous_plan_share < 1.0:
            raise ValueError(f"MPPIConfig.previous_plan_share must be in [0, 1), got {self.previous_plan_share}")
        if not (0.0 <= self.brake_share < 1.0 and self.previous_plan_share + self.brake_share < 1.0
                and 0.0 < self.brake_share_level <= 1.0):
            raise ValueError("MPPIConfig: brake_share must be in [0, 1), with previous_plan_share below 1, and "
                             f"brake_share_level in (0, 1], got {self.brake_share}, {self.previous_plan_share}, "
                             f"{self.brake_share_level}")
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
        check_real("MPPIConfig", "effort_weight", self.effort_weight, 0.0)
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


def control_cost(samples: torch.Tensor, nominals: torch.Tensor, shares: torch.Tensor, inv_sigma: torch.Tensor,
                 temperature: float) -> torch.Tensor:
    """The control term ``C(V) = λ U_1^T Σ^-1 V - λ log r_1(V)`` of the mixture proposal
    ``q = sum_g π_g N(U_g, Σ)``, ``λ log(q/p)`` up to a constant (see the module docstring).

    :param samples: ``(K, H, A)`` the sequences ``V``.
    :param nominals: ``(G, H, A)`` ``U_g``, the prior's first.
    :param shares: ``(G,)`` ``π_g``, positive, summing to 1.
    :param inv_sigma: ``(A,)`` ``diag(Σ^-1)``, 0 for an input with no noise.
    :param temperature: ``λ``.
    :return: ``(K,)``; with ``G = 1`` exactly the paper's ``λ U_1^T Σ^-1 V``.
    """
    weighted = nominals * inv_sigma  # Σ^-1 U_g
    # the paper's term in the form the solver always computed it, so one group stays bit-identical
    paper = torch.einsum("kha,kha->k", weighted[0].expand_as(samples), samples)
    if nominals.shape[0] == 1:
        return temperature * paper
    log_mixture = (torch.log(shares) + torch.einsum("gha,kha->kg", weighted, samples)
                   - 0.5 * torch.einsum("gha,gha->g", weighted, nominals))  # log π_g N(V; U_g, Σ)/p(V)
    return temperature * (paper - torch.log_softmax(log_mixture, -1)[:, 0])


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

    def nominals(self, prior: torch.Tensor, previous: torch.Tensor | None = None) -> tuple[torch.Tensor, list[int]]:
        """Each sample's nominal ``(K, H, A)``: ``prior`` ``(H, A)``; for the last ``brake_share``
        of the samples the braking nominal (``brake_share_level`` of the full deceleration, the
        prior's steering), and for the ``previous_plan_share`` before them ``previous`` ``(H, A)``
        when given; and the index of the first sample of each group, the prior's first (a group
        that rounds to no sample is dropped: it would have no first sample and a zero share)."""
        cfg = self.config
        nominal = prior[None].expand(cfg.samples, -1, -1).clone()
        braking = prior.clone()
        braking[:, 0] = cfg.brake_share_level * self.low[0]
        groups = [(previous, cfg.previous_plan_share if previous is not None else 0.0), (braking, cfg.brake_share)]
        sizes = [int(round(share * cfg.samples)) for _, share in groups]
        start, firsts = cfg.samples - sum(sizes), [0]
        for (plan, _), size in zip(groups, sizes):
            if size:
                nominal[start:start + size] = plan
                if start > 0:  # a group that takes every sample is the only one: its first is 0
                    firsts.append(start)
            start += size
        return nominal, firsts

    def sample(self, nominal: torch.Tensor, firsts: list[int] = (0,), fixed: torch.Tensor | None = None) -> torch.Tensor:
        """``(K, H, A)`` clipped samples around ``nominal`` (``(H, A)`` or per sample ``(K, H, A)``);
        with ``include_prior`` the samples ``firsts`` are their nominal itself; with ``brake_levels``
        samples 1, 2, ... brake at those levels over the horizon, steering as sample 0's nominal;
        ``fixed`` ``(M, H, A)`` (the plans of ``meta_action_samples``) take the next M places."""
        cfg = self.config
        nominal = nominal[None].expand(cfg.samples, -1, -1) if nominal.dim() == 2 else nominal
        noise = torch.randn((cfg.samples, cfg.horizon, cfg.control_dim), generator=self.generator,
                            device=nominal.device, dtype=nominal.dtype) * self.noise_std
        if cfg.include_prior:
            noise[list(firsts)] = 0.0
        samples = torch.clamp(nominal + noise, self.low, self.high)
        if cfg.brake_levels:
            rows = slice(1, 1 + len(cfg.brake_levels))
            levels = torch.tensor(cfg.brake_levels, device=nominal.device, dtype=nominal.dtype)
            samples[rows, :, 0] = levels[:, None] * self.low[0]
            samples[rows, :, 1:] = nominal[0, :, 1:]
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

    def solve(self, state, prior=None, cost: Cost | None = None, previous=None, fixed=None,
              last_control=None) -> MPPIResult:
        """One MPPI update around ``prior`` ``(H, A)`` (zeros if ``None``) from ``state`` ``(D,)``.

        ``cost`` replaces the solver's cost for this call (a planner builds one per time step).
        ``previous`` ``(H, A)``: the second nominal of ``previous_plan_share`` (ignored when it is 0).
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
        if previous is not None:
            previous = torch.clamp(torch.as_tensor(previous, **kw), self.low, self.high)
        if fixed is not None:
            fixed = torch.as_tensor(fixed, **kw)
            if fixed.dim() != 3 or tuple(fixed.shape[1:]) != (cfg.horizon, cfg.control_dim) or \
                    1 + len(cfg.brake_levels) + len(fixed) > cfg.samples:
                raise ValueError(f"MPPI.solve: fixed must have shape (M, {cfg.horizon}, {cfg.control_dim}) with "
                                 f"1 + {len(cfg.brake_levels)} brake samples + M <= {cfg.samples}, "
                                 f"got {tuple(fixed.shape)}")
        nominal, firsts = self.nominals(prior, previous)
        samples = self.sample(nominal, firsts, fixed)
        if hasattr(cost, "rollout_cost"):  # a cost that integrates the solver's dynamics itself
            states, costs = cost.rollout_cost(state, samples)
        else:
            states = self.rollout(state, samples)
            costs = cost(states, samples)
        if cfg.rate_weight > 0:
            costs = costs + cfg.rate_weight * control_rate_cost(samples, last_control)
        if cfg.effort_weight > 0:
            costs = costs + cfg.effort_weight * (samples**2).sum(dim=(1, 2))
        sizes = torch.diff(torch.tensor(firsts + [cfg.samples]))
        costs = costs + control_cost(samples, nominal[firsts], (sizes / cfg.samples).to(**kw),
                                                     self.inv_sigma, cfg.temperature)
        weights = importance_weights(costs, cfg.temperature)
        plan = torch.einsum("k,kha->ha", weights, samples)
        ess = float(1.0 / (weights**2).sum())
        return MPPIResult(plan[0], plan, samples, states, costs, weights, ess)


def shift_plan(plan: torch.Tensor) -> torch.Tensor:
    """Vanilla MPPI's next prior: the plan without its first step, zero-padded. ``(H, A) -> (H, A)``."""
    return torch.cat([plan[1:], torch.zeros_like(plan[:1])])
