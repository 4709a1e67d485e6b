"""Acquisition functions of the allocator: the paper's EI, BoTorch's LogEI and qLogNEI."""

from __future__ import annotations

import math

import torch
from botorch.acquisition import (
    AcquisitionFunction,
    LogExpectedImprovement,
    qLogNoisyExpectedImprovement,
)
from botorch.acquisition.analytic import AnalyticAcquisitionFunction
from botorch.models.model import Model
from botorch.sampling import SobolQMCNormalSampler
from botorch.utils.transforms import t_batch_mode_transform

__all__ = [
    "ACQUISITIONS",
    "ClosedFormExpectedImprovement",
    "build_acquisition",
    "check_acquisition",
    "expected_improvement",
]

#: Allowed values of ``EIAllocator(acquisition=...)``.
ACQUISITIONS = ("ei", "log_ei", "log_nei")

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def check_acquisition(name: str) -> str:
    """Return ``name`` if it is one of :data:`ACQUISITIONS`, else raise ``ValueError``.

    Examples:
        >>> check_acquisition("log_ei")
        'log_ei'
        >>> check_acquisition("ucb")
        Traceback (most recent call last):
        ...
        ValueError: acquisition must be one of ('ei', 'log_ei', 'log_nei'), got 'ucb'
    """
    if name not in ACQUISITIONS:
        raise ValueError(f"acquisition must be one of {ACQUISITIONS}, got {name!r}")
    return name


def expected_improvement(
    mean: torch.Tensor, sigma: torch.Tensor, best_f: float | torch.Tensor
) -> torch.Tensor:
    r"""The paper's closed-form Expected Improvement (maximisation).

    ``EI = (mu - y_best) Phi(z) + sigma phi(z)`` with ``z = (mu - y_best) / sigma``, and
    ``EI = 0`` where ``sigma = 0`` (the paper's convention: a point without posterior
    uncertainty is not worth sampling).

    Examples:
        >>> mean = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
        >>> sigma = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
        >>> expected_improvement(mean, sigma, best_f=1.0)
        tensor([0.0833, 0.3989, 0.0000], dtype=torch.float64)
    """
    improvement = mean - best_f
    has_sigma = sigma > 0
    safe_sigma = torch.where(has_sigma, sigma, torch.ones_like(sigma))  # no 0/0 in values or grads
    z = improvement / safe_sigma
    ei = improvement * torch.special.ndtr(z) + safe_sigma * _INV_SQRT_2PI * torch.exp(-0.5 * z * z)
    # clamp: the two terms cancel for z << 0 and can round to a tiny negative number
    return torch.where(has_sigma, ei.clamp_min(0.0), torch.zeros_like(ei))


class ClosedFormExpectedImprovement(AnalyticAcquisitionFunction):
    """Analytic EI of :func:`expected_improvement` on a single-output model posterior.

    BoTorch's own ``ExpectedImprovement`` warns on every construction (it recommends
    LogEI) and floors the variance at 1e-12, so where ``sigma = 0`` it returns
    ``max(mu - y_best, 0)`` instead of the paper's 0; this class keeps the paper's form.

    Args:
        model: fitted single-output model.
        best_f: best objective value observed so far (``y_best``).
    """

    def __init__(self, model: Model, best_f: float | torch.Tensor) -> None:
        super().__init__(model=model)
        self.register_buffer("best_f", torch.as_tensor(best_f, dtype=torch.float64))

    @t_batch_mode_transform(expected_q=1)
    def forward(self, X: torch.Tensor) -> torch.Tensor:
        """EI at each ``(b, 1, d)`` point; returns shape ``(b,)``."""
        mean, sigma = self._mean_and_sigma(X, min_var=0.0)
        return expected_improvement(mean, sigma, self.best_f).squeeze(-1)


def build_acquisition(
    name: str,
    model: Model,
    *,
    train_x: torch.Tensor,
    best_f: float | torch.Tensor,
    mc_samples: int = 128,
    seed: int | None = None,
) -> AcquisitionFunction:
    """The acquisition function ``name`` (one of :data:`ACQUISITIONS`) on ``model``.

    Args:
        name: ``"ei"`` (paper, closed form), ``"log_ei"`` (BoTorch
            ``LogExpectedImprovement``: same maximiser, no underflow to exactly 0 far
            from the incumbent) or ``"log_nei"`` (``qLogNoisyExpectedImprovement`` with
            ``X_baseline = train_x``: integrates over the noise of the incumbent
            instead of trusting the noisy ``y_best``).
        model: fitted GP.
        train_x: observed GP inputs, the baseline of ``"log_nei"``.
        best_f: ``y_best`` for ``"ei"`` / ``"log_ei"``.
        mc_samples: quasi-MC samples of ``"log_nei"``.
        seed: seed of the ``"log_nei"`` Sobol sampler (fixed base samples make it a
            deterministic, smooth function of the candidate).
    """
    check_acquisition(name)
    # a python float would become a float32 buffer (torch.as_tensor): keep y_best exact
    best_f = torch.as_tensor(best_f, dtype=torch.float64)
    if name == "ei":
        return ClosedFormExpectedImprovement(model, best_f=best_f)
    if name == "log_ei":
        return LogExpectedImprovement(model, best_f=best_f)
    sampler = SobolQMCNormalSampler(sample_shape=torch.Size([mc_samples]), seed=seed)
    return qLogNoisyExpectedImprovement(model, X_baseline=train_x, sampler=sampler)
