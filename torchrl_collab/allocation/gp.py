"""Fitting the allocation surrogate: a BoTorch ``SingleTaskGP`` on the observation window."""

from __future__ import annotations

import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms import Normalize, Standardize
from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior
from gpytorch.kernels import AdditiveKernel, Kernel, ScaleKernel
from gpytorch.mlls import ExactMarginalLogLikelihood

__all__ = [
    "distinct_rows",
    "fit_window_gp",
    "gp_hyperparameters",
    "share_plus_time_kernel",
    "tunable_state",
]


def share_plus_time_kernel(share_dims: int) -> Kernel:
    """``k((s, t), (s', t')) = a k_s(s, s') + b k_t(t, t')``: an objective that is a function
    of the shares plus a drift over time, ``F(s, t) = g(s) + h(t)``.

    Each part is BoTorch's default kernel (RBF with its dimension-scaled lengthscale prior)
    on its own inputs, the shares ``0 .. share_dims - 1`` and the time ``share_dims``, each
    with its own scale. The sum lets the GP pool what every observation says about ``g``
    whatever its time, where a product kernel would only compare observations close in
    time.

    Examples:
        >>> kernel = share_plus_time_kernel(1)
        >>> x = torch.tensor([[0.2, 0.0], [0.2, 1.0]], dtype=torch.float64)
        >>> k = kernel.to(torch.float64)(x).to_dense()
        >>> bool(k[0, 1] < k[0, 0])   # the same share at another time: less correlated
        True
    """
    shares = get_covar_module_with_dim_scaled_prior(
        ard_num_dims=share_dims, active_dims=list(range(share_dims))
    )
    time = get_covar_module_with_dim_scaled_prior(ard_num_dims=1, active_dims=[share_dims])
    return AdditiveKernel(ScaleKernel(shares), ScaleKernel(time))


def fit_window_gp(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    *,
    bounds: torch.Tensor,
    warm_start: dict[str, torch.Tensor] | None = None,
    maxiter: int = 100,
    covar_module: Kernel | None = None,
) -> SingleTaskGP:
    """Fit ``SingleTaskGP`` with Normalize(bounds) inputs and Standardize(1) outcomes.

    Args:
        train_x: ``(k, dim)`` float64 GP inputs (shares).
        train_y: ``(k, 1)`` float64 objectives.
        bounds: ``(2, dim)`` box of the inputs, given to ``Normalize`` so the kernel
            sees the same scaling every round (not the window's own min / max).
        warm_start: tunable parameters of the previous round's GP (see
            :func:`tunable_state`): the window changes by one point a round, so they
            are a good start and L-BFGS converges in a few iterations.
        maxiter: L-BFGS-B iteration cap. BoTorch treats hitting it as success (no
            retry); the cap keeps a round bounded in time.
        covar_module: the kernel (e.g. :func:`share_plus_time_kernel`); ``None``:
            ``SingleTaskGP``'s default.

    Raises:
        Exception: whatever the fit raises after BoTorch's own retries (e.g.
            ``ModelFittingError``, ``NotPSDError``); the caller decides the fallback.

    Examples:
        >>> x = torch.linspace(0, 1, 5, dtype=torch.float64).unsqueeze(-1)
        >>> bounds = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
        >>> model = fit_window_gp(x, (x - 0.3) ** 2, bounds=bounds)
        >>> sorted(gp_hyperparameters(model))
        ['lengthscale', 'noise']
    """
    model = SingleTaskGP(
        train_x,
        train_y,
        input_transform=Normalize(d=train_x.shape[-1], bounds=bounds),
        outcome_transform=Standardize(m=1),
        covar_module=covar_module,
    )
    if warm_start is not None:
        with torch.no_grad():
            for name, param in model.named_parameters():
                if name in warm_start and warm_start[name].shape == param.shape:
                    param.copy_(warm_start[name])
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    fit_gpytorch_mll(mll, optimizer_kwargs={"options": {"maxiter": maxiter}})
    return model


def tunable_state(model: SingleTaskGP) -> dict[str, torch.Tensor]:
    """Detached copies of the model's tunable (raw) hyperparameters, for warm starts."""
    return {name: p.detach().clone() for name, p in model.named_parameters()}


def gp_hyperparameters(model: SingleTaskGP) -> dict[str, torch.Tensor]:
    """Lengthscales (normalised input units, one per input dim, in the order of the inputs)
    and noise (standardised units)."""
    return {
        "lengthscale": _lengthscales(model.covar_module).clone(),
        "noise": model.likelihood.noise.detach().reshape(-1).clone(),
    }


def _lengthscales(kernel: Kernel) -> torch.Tensor:
    if isinstance(kernel, AdditiveKernel):  # its parts cover the inputs in order
        return torch.cat([_lengthscales(part) for part in kernel.kernels])
    if isinstance(kernel, ScaleKernel):
        return _lengthscales(kernel.base_kernel)
    return kernel.lengthscale.detach().reshape(-1)


def distinct_rows(x: torch.Tensor, *, tol: float) -> torch.Tensor:
    """The rows of ``x`` that differ from every earlier row by more than ``tol`` (max-norm).

    Repeats are *kept* in the GP data: in float64 with the likelihood's noise floor the
    kernel matrix stays positive definite, and repeated observations are what shrinks
    the posterior variance at a point sampled again (averaging them would keep EI
    proposing the same point). Too few distinct inputs, though, leave the lengthscale
    unidentifiable.

    Examples:
        >>> x = torch.tensor([[0.2], [0.5], [0.2 + 1e-9]], dtype=torch.float64)
        >>> distinct_rows(x, tol=1e-6)
        tensor([[0.2000],
                [0.5000]], dtype=torch.float64)
    """
    keep: list[int] = []
    for i in range(x.shape[0]):
        if all(float((x[i] - x[j]).abs().max()) > tol for j in keep):
            keep.append(i)
    return x[keep]
