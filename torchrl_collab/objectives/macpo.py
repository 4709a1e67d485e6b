"""MACPO: a CPO trust-region step per agent inside the sequential (factor-weighted) loop."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch.distributions import kl_divergence
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from torchrl_collab.objectives._utils import (
    check_int,
    check_positive,
    masked_mean,
    masked_standardize,
)
from torchrl_collab.objectives.lagrangian import cost_surrogate, episode_to_step_budget
from torchrl_collab.objectives.sequential import ADVANTAGE, COST_ADVANTAGE, FACTOR, SequentialUpdate

__all__ = ["MACPOUpdate", "conjugate_gradient", "cpo_direction"]


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    *,
    iters: int = 10,
    tol: float = 1e-10,
) -> torch.Tensor:
    """Approximately solve ``A x = b`` for a symmetric positive-definite ``A`` given as ``matvec``.

    Example:
        >>> A = torch.tensor([[4.0, 1.0], [1.0, 3.0]])
        >>> x = conjugate_gradient(lambda v: A @ v, torch.tensor([1.0, 2.0]))
        >>> torch.allclose(A @ x, torch.tensor([1.0, 2.0]), atol=1e-5)
        True
    """
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr <= tol:
            break
        Ap = matvec(p)
        alpha = rr / (p @ Ap).clamp_min(1e-12)
        x = x + alpha * p
        r = r - alpha * Ap
        new_rr = r @ r
        p = r + (new_rr / rr) * p
        rr = new_rr
    return x


def cpo_direction(
    x: torch.Tensor,
    p: torch.Tensor,
    q: float,
    r: float,
    s: float,
    c: float,
    *,
    target_kl: float,
    cost_grad_sq: float,
) -> tuple[torch.Tensor, int]:
    """The CPO step (Achiam et al., 2017) from the solved ``x = H^-1 g`` and ``p = H^-1 b``.

    Solves ``max g.T d  s.t.  b.T d + c <= 0,  d.T H d / 2 <= target_kl`` with
    ``q = g.T H^-1 g``, ``r = g.T H^-1 b``, ``s = b.T H^-1 b`` and ``c`` the
    constraint value at the current policy (``> 0``: violated). Returns the
    step and its case: 4 (no cost gradient, constraint slack) or 3 (the whole
    trust region is feasible): the TRPO step; 2 / 1 (partly feasible): the
    dual solution; 0 (infeasible): the recovery step that only decreases the
    cost.
    """
    eps = 1e-8
    if cost_grad_sq <= eps and c < 0:
        case = 4
    else:
        A = q - r * r / (s + eps)
        B = 2 * target_kl - c * c / (s + eps)
        if c < 0 and B < 0:
            case = 3
        elif c < 0:
            case = 2
        elif B >= 0:
            case = 1
        else:
            case = 0
    if case >= 3:
        return math.sqrt(2 * target_kl / (q + eps)) * x, case
    if case == 0:
        return -math.sqrt(2 * target_kl / (s + eps)) * p, case
    # Dual of the partly feasible cases (derived for a *maximised* g, so the
    # signs of r differ from the CPO paper's, whose g is a loss gradient):
    #   min_{lam>0, nu>=0} (q - 2 nu r + nu^2 s) / (2 lam) - nu c + lam delta,
    #   nu*(lam) = max(0, (lam c + r) / s),  d* = (x - nu* p) / lam*.
    # Where lam c + r > 0 the constraint is active and the dual objective is
    # f_a; elsewhere nu* = 0 and it is f_b (the plain trust-region dual).
    A, B = max(A, 0.0), max(B, eps)
    c_safe = c if abs(c) > eps else eps
    bound = -r / c_safe

    def f_a(lam):
        return -0.5 * (A / lam + B * lam) + r * c / (s + eps)

    def f_b(lam):
        return -0.5 * (q / lam + 2 * target_kl * lam)

    if c_safe > 0:
        region_a, region_b = (max(bound, 0.0), math.inf), (0.0, bound)
    else:
        region_a, region_b = (0.0, bound), (max(bound, 0.0), math.inf)
    candidates = []
    for (lo, hi), lam0, f in (
        (region_a, math.sqrt(A / B), f_a),
        (region_b, math.sqrt(q / (2 * target_kl)), f_b),
    ):
        if hi <= 0 or hi < lo:
            continue
        lam = min(max(lam0, lo, eps), hi)
        candidates.append((f(lam), lam))
    lam = max(candidates)[1] if candidates else math.sqrt(q / (2 * target_kl))
    lam = max(lam, eps)
    nu = max(lam * c + r, 0.0) / (s + eps)
    return (x - nu * p) / lam, case


class MACPOUpdate(SequentialUpdate):
    """One MACPO iteration: per agent, in random order, a CPO step on its weighted surrogates.

    As in the reference MACPO code (Gu et al. 2023), each agent's step
    maximises ``E[M r A_R]`` (standardised ``A_R``) subject to its cost
    surrogate staying within its budget and ``KL(pi_old || pi) <= target_kl``:
    conjugate gradient (``cg_iters``, Fisher damping ``cg_damping``) for
    ``H^-1 g`` and ``H^-1 b``, the CPO case analysis
    (:func:`cpo_direction`), then a backtracking line search that accepts a
    step only if the KL is within ``target_kl``, the surrogate improves (in
    the feasible cases) and the cost surrogate rises by at most the slack
    ``max(-c, 0)``; otherwise the agent is left unchanged. The Fisher-vector
    products of the conjugate gradient use every ``1 / fisher_fraction``-th
    sample (as OpenAI Baselines' TRPO does): CG only needs the curvature
    approximately, and the twenty products on the full batch dominate the
    update's time. The line search still measures the KL on the whole batch,
    so the trust region holds exactly. The constraint
    value is ``c = L_C(pi_old) - c_i / H`` with ``c_i`` the agent's budget in
    episode-cost units and ``H`` the effective horizon (the per-step budget of
    :func:`~torchrl_collab.objectives.lagrangian.episode_to_step_budget`, as
    for HAPPO's multipliers), so the paper's baseline
    "MACPO with constraint allocation" takes its budgets from any
    allocator. The loop, estimator, factor and critics are
    :class:`SequentialUpdate`'s.

    Args:
        policy, reward_critic, cost_critic: see :class:`SequentialUpdate`
            (``cost_critic`` is required).

    Keyword Args:
        target_kl (float): trust-region radius. Defaults to ``0.01``.
        cg_iters (int): defaults to ``10``.
        cg_damping (float): defaults to ``0.1``.
        backtrack_coeff (float): step shrink factor. Defaults to ``0.8``.
        max_backtracks (int): defaults to ``10``.
        fisher_fraction (float): share of the batch, in ``(0, 1]``, that the
            Fisher-vector products use (a strided subsample). Defaults to
            ``0.2``; ``1.0`` uses the whole batch, as the reference code does.
        **kwargs: :class:`SequentialUpdate`'s options.

    Diagnostics per agent: ``accepted``, ``optim_case``, ``step_fraction``,
    ``kl_step`` (mean analytic KL of the taken step), ``surrogate_gain``,
    ``cost_surrogate_change``, ``constraint_value``, ``skipped_steps``, plus
    the loop's ``kl``, ``cost_surrogate``, ``budget``, ``budget_per_step``.
    """

    requires_budgets = True

    def __init__(
        self,
        policy,
        reward_critic,
        cost_critic,
        *,
        target_kl: float = 0.01,
        cg_iters: int = 10,
        cg_damping: float = 0.1,
        backtrack_coeff: float = 0.8,
        max_backtracks: int = 10,
        fisher_fraction: float = 0.2,
        **kwargs,
    ):
        if cost_critic is None:
            raise ValueError(
                "MACPOUpdate needs a cost_critic (V_C) to estimate the cost advantage."
            )
        if kwargs.get("extra_cost_critics"):
            raise ValueError(
                "MACPOUpdate has one constraint (the CPO step solves for a single cost); use "
                "SequentialHAPPOUpdate(extra_cost_critics=...) for several."
            )
        check_positive("target_kl", target_kl)
        check_int("cg_iters", cg_iters)
        check_positive("cg_damping", cg_damping, allow_zero=True)
        if not 0.0 < backtrack_coeff < 1.0:
            raise ValueError(f"backtrack_coeff must be in (0, 1), got {backtrack_coeff!r}.")
        check_int("max_backtracks", max_backtracks)
        if not 0.0 < fisher_fraction <= 1.0:
            raise ValueError(f"fisher_fraction must be in (0, 1], got {fisher_fraction!r}.")
        super().__init__(policy, reward_critic, cost_critic, **kwargs)
        self.target_kl = float(target_kl)
        self.cg_iters = cg_iters
        self.cg_damping = float(cg_damping)
        self.backtrack_coeff = float(backtrack_coeff)
        self.max_backtracks = max_backtracks
        self.fisher_stride = max(1, round(1.0 / fisher_fraction))

    def _surrogates(self, agent, data, old_dist, old_log_prob, advantage, mask):
        actor = self.policy.actors[agent]
        _, action_key, _ = self._actor_keys(agent)
        dist = actor.get_dist(data)
        ratio = (dist.log_prob(data.get(action_key)) - old_log_prob).exp().unsqueeze(-1)
        factor = data.get(FACTOR)
        reward_surrogate = masked_mean(factor * ratio * advantage, mask)
        cost = cost_surrogate(
            ratio,
            factor,
            data.get(COST_ADVANTAGE),
            mask=mask,
            surrogate_type=self.cost_surrogate_type,
        )
        kl = masked_mean(kl_divergence(old_dist, dist).unsqueeze(-1), mask)
        return reward_surrogate, cost, kl

    def _fisher_kl(self, actor, sample, mask):
        """KL(pi_old || pi) on a subsample, for the Fisher-vector products (zero at theta_old)."""
        sample_mask = None if mask is None else mask[:: self.fisher_stride]
        with torch.no_grad():
            old = actor.get_dist(sample)
        return masked_mean(kl_divergence(old, actor.get_dist(sample)).unsqueeze(-1), sample_mask)

    def _update_agent(self, agent, data, budget):
        actor = self.policy.actors[agent]
        params = [p for p in actor.parameters() if p.requires_grad]
        _, _, log_prob_key = self._actor_keys(agent)
        mask = data.get(self.mask_key, None) if self.mask_key is not None else None
        old_log_prob = data.get(log_prob_key)
        advantage = masked_standardize(data.get(ADVANTAGE), mask)
        with torch.no_grad():  # parameters of the old policy, constants below
            old_dist = actor.get_dist(data)
        row = {
            "accepted": torch.tensor(0.0),
            "optim_case": torch.tensor(-1.0),
            "step_fraction": torch.tensor(0.0),
            "kl_step": torch.tensor(0.0),
            "surrogate_gain": torch.tensor(0.0),
            "cost_surrogate_change": torch.tensor(0.0),
            "skipped_steps": torch.tensor(0.0),
        }
        if mask is not None and not bool(mask.any()):
            row["skipped_steps"] = torch.tensor(1.0)
            return row

        reward_s, cost_s, kl = self._surrogates(
            agent, data, old_dist, old_log_prob, advantage, mask
        )
        g = parameters_to_vector(torch.autograd.grad(reward_s, params, retain_graph=True))
        b = parameters_to_vector(torch.autograd.grad(cost_s, params, retain_graph=True))
        if self.fisher_stride > 1 and data.shape[0] >= 2 * self.fisher_stride:
            kl = self._fisher_kl(actor, data[:: self.fisher_stride], mask)
        kl_grad = parameters_to_vector(torch.autograd.grad(kl, params, create_graph=True))

        def fisher_vector(v):
            hv = torch.autograd.grad(kl_grad @ v, params, retain_graph=True)
            return parameters_to_vector(hv) + self.cg_damping * v

        c = float(cost_s.detach() - episode_to_step_budget(budget, self.gamma, self.episode_length))
        row["constraint_value"] = torch.tensor(c)
        if not (torch.isfinite(g).all() and torch.isfinite(b).all() and math.isfinite(c)):
            row["skipped_steps"] = torch.tensor(1.0)
            return row
        x = conjugate_gradient(fisher_vector, g, iters=self.cg_iters)
        p = conjugate_gradient(fisher_vector, b, iters=self.cg_iters)
        q, r, s = float(g @ x), float(g @ p), float(b @ p)
        direction, case = cpo_direction(
            x, p, q, r, s, c, target_kl=self.target_kl, cost_grad_sq=float(b @ b)
        )
        row["optim_case"] = torch.tensor(float(case))
        if not bool(torch.isfinite(direction).all()):
            row["skipped_steps"] = torch.tensor(1.0)
            return row

        theta = parameters_to_vector(params).detach()
        reward_old, cost_old = float(reward_s.detach()), float(cost_s.detach())
        slack = max(-c, 0.0)
        with torch.no_grad():
            for j in range(self.max_backtracks):
                fraction = self.backtrack_coeff**j
                vector_to_parameters(theta + fraction * direction, params)
                new_reward, new_cost, new_kl = (
                    float(v)
                    for v in self._surrogates(agent, data, old_dist, old_log_prob, advantage, mask)
                )
                improved = case <= 1 or new_reward > reward_old
                if (
                    math.isfinite(new_kl)
                    and new_kl <= self.target_kl
                    and improved
                    and new_cost - cost_old <= slack
                ):
                    row.update(
                        accepted=torch.tensor(1.0),
                        step_fraction=torch.tensor(fraction),
                        kl_step=torch.tensor(new_kl),
                        surrogate_gain=torch.tensor(new_reward - reward_old),
                        cost_surrogate_change=torch.tensor(new_cost - cost_old),
                    )
                    return row
            vector_to_parameters(theta, params)
        return row
