"""MPPI's importance weights when the samples come from two nominals (``previous_plan_share > 0``).

The reference throughout is information-theoretic MPPI's weight ``w(V) ∝ exp(-S(V)/λ) p(V)/q(V)``,
p = N(0, Σ) per step, q the mixture ``sum_g π_g N(U_g, Σ)`` the samples were drawn from.
"""

import math

import numpy as np
import pytest
import torch
from torch.distributions import Independent, Normal

from agents.planning.mppi import MPPI, MPPIConfig, control_cost, importance_weights

torch.set_num_threads(1)

WIDE = dict(control_low=(-1e3, -1e3), control_high=(1e3, 1e3))  # no clipping: q is the exact proposal
F64 = torch.float64


def _integrator(x, u):
    return x + u


def _zero_cost(states, controls):
    return torch.zeros(states.shape[0], dtype=states.dtype)


def _old_control_cost(solver, prior, previous, samples):
    """The rule agents.planning.mppi used before: each sample's ``λ U_g^T Σ^-1 V`` against its own nominal."""
    nominal, _ = solver.nominals(prior, previous)
    return solver.config.temperature * torch.einsum("kha,kha->k", nominal * solver.inv_sigma, samples)


@pytest.mark.parametrize("noise_std", [(0.8, 0.3), (0.8, 0.0)])
def test_weights_match_brute_force_mixture_densities(noise_std):
    """Linear dynamics, quadratic cost, H = 3, A = 2: the solver's normalised weights against
    ``softmax(-S/λ + log p - log q)`` from explicit Gaussian densities. An input with no noise is
    not part of p or q, so the brute force leaves it out."""
    goal = torch.tensor([1.0, -0.5], dtype=F64)

    def cost(states, controls):  # S(V), recomputed below from the samples alone
        return ((states[:, 1:] - goal) ** 2).sum((1, 2)) + 0.1 * (controls**2).sum((1, 2))

    config = MPPIConfig(horizon=3, samples=12, noise_std=noise_std, temperature=4.0, previous_plan_share=0.25,
                        dtype=F64, **WIDE)
    solver = MPPI(_integrator, cost, config, seed=0)
    prior = torch.tensor([[0.2, 0.1], [0.0, -0.1], [0.3, 0.0]], dtype=F64)
    previous = torch.tensor([[1.5, 0.4], [1.0, 0.3], [0.0, 0.2]], dtype=F64)  # the larger norm
    x0 = torch.tensor([0.0, 0.5], dtype=F64)
    result = solver.solve(x0, prior, previous=previous)

    V = result.samples
    S = ((x0 + V.cumsum(1) - goal) ** 2).sum((1, 2)) + 0.1 * (V**2).sum((1, 2))
    noisy = torch.tensor(noise_std) > 0
    std = torch.tensor(noise_std, dtype=F64)[noisy]
    density = lambda mean: Independent(Normal(mean[:, noisy], std), 2)  # noqa: E731  N(mean, I_H (x) Σ)
    log_p = density(torch.zeros_like(prior)).log_prob(V[..., noisy])
    shares = torch.tensor([9 / 12, 3 / 12], dtype=F64)  # 12 - round(0.25 * 12) = 9 around the prior
    log_q = torch.logsumexp(torch.stack([shares[0].log() + density(prior).log_prob(V[..., noisy]),
                                         shares[1].log() + density(previous).log_prob(V[..., noisy])]), 0)
    expected = torch.softmax(-S / config.temperature + log_p - log_q, 0)

    torch.testing.assert_close(result.weights, expected, rtol=1e-9, atol=1e-12)
    assert 1.5 < result.effective_sample_size < 11  # not one-hot: the comparison sees every weight
    # costs are S + λ log(q/p) up to one constant shared by all samples
    gap = result.costs - (S + config.temperature * (log_q - log_p))
    torch.testing.assert_close(gap, gap[:1].expand_as(gap), rtol=0, atol=1e-9)
    old = importance_weights(S + _old_control_cost(solver, prior, previous, V), config.temperature)
    assert not torch.allclose(old, expected, rtol=1e-2, atol=1e-3)  # the check tells the two rules apart


def test_one_group_keeps_the_papers_control_term_exactly():
    """Share 0 (the paper), or no previous plan: costs bit-identical to ``S + λ U_prior^T Σ^-1 V``."""
    speed = lambda states, controls: (states[:, -1, 1] - 2.0) ** 2  # noqa: E731
    prior, previous = torch.full((8, 2), 0.3), torch.tensor([[3.0, 0.1]] * 8)
    for config, prev in [(MPPIConfig(samples=64), previous), (MPPIConfig(samples=64, previous_plan_share=0.3), None),
                         (MPPIConfig(samples=64, noise_std=(0.8, 0.0)), previous)]:
        solver = MPPI(_integrator, speed, config, seed=1)
        result = solver.solve(torch.zeros(2), prior, previous=prev)
        old = speed(result.states, result.samples) + _old_control_cost(solver, prior, prev, result.samples)
        assert torch.equal(result.costs, old)
    # two identical nominals are one proposal: the same weights as one group, costs shifted by -λ log π_1
    V = torch.randn(50, 8, 2, generator=torch.Generator().manual_seed(2), dtype=F64)
    inv_sigma = 1.0 / torch.tensor([0.8, 0.157], dtype=F64) ** 2
    one = control_cost(V, prior[None].to(F64), torch.ones(1, dtype=F64), inv_sigma, 0.01)
    two = control_cost(V, prior[None].to(F64).expand(2, -1, -1), torch.tensor([0.7, 0.3], dtype=F64), inv_sigma, 0.01)
    torch.testing.assert_close(two, one - 0.01 * math.log(0.7), rtol=0, atol=1e-12)


def test_the_larger_nominal_is_no_longer_over_charged():
    """The reviewer's case: paper's Σ and λ, prior 0, previous plan a = 3 m/s^2 held over 8 steps,
    zero state cost, equal shares. Exact weights charge the noise-free previous plan, against the
    noise-free prior, ``λ log(q/p)(U_2) - λ log(q/p)(U_1) ≈ ½ λ U_2^T Σ^-1 U_2 = 0.5625`` (p's own
    charge for holding 3 m/s^2); the old rule charged twice that, ``λ U_2^T Σ^-1 U_2 = 1.125``."""
    config = MPPIConfig(samples=200, previous_plan_share=0.5, dtype=F64)
    solver = MPPI(_integrator, _zero_cost, config, seed=0)
    prior, previous = torch.zeros(8, 2, dtype=F64), torch.tensor([[3.0, 0.0]] * 8, dtype=F64)
    result = solver.solve(torch.zeros(2, dtype=F64), prior, previous=previous)
    assert torch.equal(result.samples[0], prior) and torch.equal(result.samples[100], previous)
    norm = 8 * 3.0**2 / 0.8**2  # U_2^T Σ^-1 U_2 = 112.5
    # log(q/p) at each nominal, with π_1 = π_2 = ½: ½ + ½ exp(U_g^T Σ^-1 V - ½ |U_g|^2) over both groups
    exact = 0.01 * (math.log(0.5 + 0.5 * math.exp(norm / 2)) - math.log(0.5 + 0.5 * math.exp(-norm / 2)))
    assert float(result.costs[100] - result.costs[0]) == pytest.approx(exact, abs=1e-9)
    assert exact == pytest.approx(0.5625, abs=1e-3)
    old = _old_control_cost(solver, prior, previous, result.samples)
    assert float(old[100] - old[0]) == pytest.approx(2 * exact, abs=1e-3)


@pytest.mark.parametrize("prior_norm", [1.0, 0.0])
def test_zero_cost_group_mass_follows_p_not_the_nominals_norms(prior_norm):
    """Zero state cost, equal shares: the exact weights p/q give group g the expected mass
    ``π_g E_{q_g}[p/q] = E_p[r_g]`` (r_g = π_g q_g/q, the chance a draw from p is attributed to g).
    With equal shares, ``log r_1/r_2 = (U_1 - U_2)^T Σ^-1 V - ½ (|U_1|^2 - |U_2|^2)`` is Gaussian
    under p with mean ``m = -½ (|U_1|^2 - |U_2|^2)`` and variance ``|U_1 - U_2|^2`` (Mahalanobis
    norms), so the prior's group gets ``E[sigmoid(N(m, |U_1 - U_2|^2))]``, ½ whenever the norms are
    equal. The old rule gave group g the mass ``π_g exp(-½ |U_g|^2)``, i.e. ``sigmoid(m)``: a
    group's share shrank with its nominal's norm alone, whatever the nominals' overlap."""
    std = (0.8, 0.3)
    # Σ-orthogonal nominals with Mahalanobis norms^2 prior_norm and 4 over H = 3
    prior = torch.tensor([[0.8 * math.sqrt(prior_norm / 3), 0.0]] * 3, dtype=F64)
    previous = torch.tensor([[0.0, 0.3 * 2 / math.sqrt(3)]] * 3, dtype=F64)
    m, var = -0.5 * (prior_norm - 4.0), prior_norm + 4.0
    z, gh = np.polynomial.hermite_e.hermegauss(80)  # E[f(Z)], Z ~ N(0, 1), by Gauss-Hermite quadrature
    expected = float((gh / math.sqrt(2 * math.pi) / (1 + np.exp(-(m + math.sqrt(var) * z)))).sum())
    config = MPPIConfig(horizon=3, samples=4000, noise_std=std, temperature=1.0, include_prior=False,
                        previous_plan_share=0.5, dtype=F64, **WIDE)
    masses, old_masses = [], []
    for seed in range(4):
        solver = MPPI(_integrator, _zero_cost, config, seed=seed)
        result = solver.solve(torch.zeros(2, dtype=F64), prior, previous=previous)
        masses.append(float(result.weights[:2000].sum()))
        old = importance_weights(_old_control_cost(solver, prior, previous, result.samples), config.temperature)
        old_masses.append(float(old[:2000].sum()))
    # 4 x 4000 samples: the mean mass is within about 0.005 (one standard error) of its expectation
    assert np.mean(masses) == pytest.approx(expected, abs=0.025)
    assert 1 / (1 + math.exp(-m)) - expected > 0.1  # the old rule's limit is far from the exact one ...
    assert abs(np.mean(old_masses) - expected) > 0.08  # ... and its weights show it


def test_a_group_that_rounds_to_no_sample_is_dropped():
    prior, previous = torch.zeros(8, 2), torch.ones(8, 2)
    few = MPPI(_integrator, _zero_cost, MPPIConfig(samples=10, previous_plan_share=0.04), seed=0)
    assert few.nominals(prior, previous)[1] == [0]  # round(0.4) = 0 samples around the previous plan
    assert torch.isfinite(few.solve(torch.zeros(2), prior, previous=previous).costs).all()
    single = MPPI(_integrator, _zero_cost, MPPIConfig(samples=1, previous_plan_share=0.6), seed=0)
    nominal, firsts = single.nominals(prior, previous)
    assert firsts == [0] and torch.equal(nominal[0], previous)  # the one sample goes to the previous plan
    result = single.solve(torch.zeros(2), prior, previous=previous)
    assert torch.equal(result.samples[0], previous) and torch.isfinite(result.costs).all()
