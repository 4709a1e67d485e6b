"""Bayesian-optimisation budget allocation (the paper's "constraint allocation")."""

from __future__ import annotations

import math
import warnings
from collections import deque
from typing import Any

import torch
from botorch.acquisition.fixed_feature import FixedFeatureAcquisitionFunction
from botorch.exceptions.warnings import BotorchWarning
from botorch.optim import optimize_acqf
from gpytorch.utils.warnings import GPInputWarning
from linear_operator.utils.warnings import NumericalWarning

from torchrl_collab.allocation.acquisition import build_acquisition, check_acquisition
from torchrl_collab.allocation.base import BudgetAllocator
from torchrl_collab.allocation.gp import (
    distinct_rows,
    fit_window_gp,
    gp_hyperparameters,
    share_plus_time_kernel,
    tunable_state,
)
from torchrl_collab.allocation.simplex import project_to_shares, sample_shares, share_bounds

__all__ = ["EIAllocator"]

# Numerical chatter of gpytorch / botorch on tiny, noisy windows (jitter added, data not
# standardised, L-BFGS stopped early, ...): counted in diagnostics instead of printed.
# Anything else is re-emitted, so unexpected warnings still surface.
_EXPECTED_WARNINGS = (BotorchWarning, NumericalWarning, GPInputWarning)

_NAN = float("nan")


def _check_int(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return value


def _check_nonneg(value: Any, name: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not value >= 0
        or math.isinf(value)
    ):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


class EIAllocator(BudgetAllocator):
    r"""Splits the team budget by Bayesian optimisation of the team objective.

    Each round a ``SingleTaskGP`` is fitted to the last ``window`` observations
    ``(shares, F)`` (the paper's sliding window, which tracks the drift of ``F`` as the
    policies learn), and the next shares maximise the acquisition function
    (``c_a* = argmax EI``, ``c_b* = d - c_a*`` for two agents).

    The search space is the *shares* of the budget, not the budgets themselves: the
    budget ``d = u - J_C`` changes every iteration (and may be negative), so only shares
    keep the observations of different iterations comparable. :meth:`budgets` scales
    the last shares by the current ``d``.

    * ``n_agents == 2``: the GP input is the share of agent 0 (1-D) and the acquisition
      is maximised on a dense grid over ``[min_share, 1 - min_share]`` (exact to the grid
      step, deterministic, warning-free).
    * ``n_agents > 2``: the GP input is the full share vector (every agent gets its own
      lengthscale, no agent is the implicit remainder) and the acquisition is maximised
      on the truncated simplex: ``raw_samples`` uniform points pick ``num_restarts``
      starts for ``optimize_acqf`` (SLSQP) with the equality constraint ``sum = 1`` and
      bounds ``[min_share, 1 - (n - 1) min_share]``.
    * ``n_agents == 1`` (or ``min_share == 1 / n_agents``): the only feasible split,
      no GP.

    Rounds that cannot use the GP still return a valid proposal and increment a
    counter of :meth:`diagnostics`: ``"too_few_observations"`` (first ``n_initial``
    rounds) and ``"constant_objective"`` draw uniform shares on the simplex;
    ``"gp_fit_failed"``, ``"acquisition_failed"`` and ``"flat_acquisition"`` (no
    maximiser, e.g. EI underflowed to 0 everywhere) jitter the best shares of the
    window; ``"duplicate_points"`` counts rounds whose window held near-duplicate shares
    (they are kept: repeats shrink the posterior variance where they were taken; with
    fewer than two distinct shares the round explores uniformly);
    ``"non_finite_objective_dropped"`` counts NaN / inf objectives that ``observe``
    dropped; ``"warnings_suppressed"`` counts numerical warnings of gpytorch / botorch
    caught during ``propose`` (other warnings pass through).

    All randomness (exploration, raw samples, BoTorch's samplers and fit restarts) comes
    from a private generator seeded by ``seed``; the global torch RNG is left untouched.

    Args:
        n_agents: number of agents sharing the budget.

    Keyword Args:
        window: number of most recent observations the GP is fitted to (``>= 1``).
        min_share: lower bound of every share, in ``[0, 1 / n_agents]``.
        acquisition: ``"ei"`` (the paper's closed form), ``"log_ei"`` (BoTorch
            ``LogExpectedImprovement``: same maximiser, stable numerics, recommended)
            or ``"log_nei"`` (``qLogNoisyExpectedImprovement`` with the window as
            baseline, for very noisy objectives).
        reward_weight: ``w1 >= 0`` of ``F = w1 J_R - w2 J_C``.
        cost_weight: ``w2 >= 0`` of ``F``.
        seed: seed of the private generator; ``None`` seeds it from the OS.
        n_initial: observations needed before the GP is used (``>= 2``); until then the
            shares are explored uniformly at random.
        grid_size: grid points of the 1-D (two-agent) argmax.
        num_restarts: SLSQP starts on the simplex (``n_agents > 2``); the starts are
            the best raw samples, so two suffice (four found the same optima, slower).
        raw_samples: random simplex points scored to choose the starts.
        mc_samples: quasi-MC samples of ``"log_nei"``.
        fit_maxiter: L-BFGS-B iteration cap of the GP fit.
        warm_start: start each fit from the previous round's hyperparameters.
        jitter: standard deviation of the perturbation of fallback proposals, as a
            fraction of the free share ``1 - n_agents * min_share``.
        duplicate_tol: shares closer than this (max-norm) count as the same point.
        detrend: model the objective net of its drift over training: with ``t_j`` the
            index of observation ``j`` (1, 2, ...), fit ``F_j ~ a + b t_j`` by least
            squares over the window and give the GP the residuals ``F_j - (a + b t_j)``
            (EI's incumbent is the best residual). As the policies learn, ``F`` rises or
            falls whatever the shares; without it the GP credits that drift to the shares
            tried while it happened. Needs ``window >= 3``.
        time_aware: model the objective as a function of the shares *and* of time: the
            GP's inputs are the shares and the observation's index ``t``, its kernel
            :func:`~torchrl_collab.allocation.gp.share_plus_time_kernel` (``F(s, t) = g(s)
            + h(t)``: the drift is ``h``, what the shares do is ``g``, learnt from every
            observation in the window whatever its time), and the acquisition is taken at
            the next observation's ``t`` (BoTorch's ``FixedFeatureAcquisitionFunction``)
            with the incumbent the best posterior mean there over the window's shares. Where
            ``detrend`` takes out a line, this lets the GP fit the drift's shape and its
            size against the noise. Excludes ``detrend``. The window matters: on the cart
            team's surrogate (``benchmarks/allocation_surrogate.py``) 20 observations
            found the split more often than 10 or 40.

    Examples:
        >>> alloc = EIAllocator(2, window=10, min_share=0.1, seed=0)
        >>> for _ in range(5):
        ...     shares = alloc.propose()
        ...     J_R = 1.0 - (float(shares[0]) - 0.7) ** 2  # synthetic team reward
        ...     alloc.observe(shares, alloc.objective(J_R=J_R, J_C=0.2))
        >>> shares = alloc.propose()
        >>> bool(0.1 <= shares[0] <= 0.9), round(float(shares.sum()), 6)
        (True, 1.0)
        >>> round(float(alloc.budgets(-3.0).sum()), 5)  # d = u - J_C may be negative
        -3.0
        >>> alloc.diagnostics()["too_few_observations"], alloc.last_reason
        (3.0, 'gp')
    """

    counter_names = (
        "too_few_observations",
        "constant_objective",
        "duplicate_points",
        "gp_fit_failed",
        "acquisition_failed",
        "flat_acquisition",
        "non_finite_objective_dropped",
        "warnings_suppressed",
    )
    config_names = BudgetAllocator.config_names + ("window", "acquisition")

    def __init__(
        self,
        n_agents: int = 2,
        *,
        window: int = 10,
        min_share: float = 0.0,
        acquisition: str = "log_ei",
        reward_weight: float = 1.0,
        cost_weight: float = 1.0,
        seed: int | None = None,
        n_initial: int = 3,
        grid_size: int = 1001,
        num_restarts: int = 2,
        raw_samples: int = 256,
        mc_samples: int = 128,
        fit_maxiter: int = 100,
        warm_start: bool = True,
        jitter: float = 0.05,
        duplicate_tol: float = 1e-4,
        detrend: bool = False,
        time_aware: bool = False,
    ) -> None:
        super().__init__(
            n_agents, min_share=min_share, reward_weight=reward_weight, cost_weight=cost_weight
        )
        self.window = _check_int(window, "window", 1)
        self.acquisition = check_acquisition(acquisition)
        self.n_initial = _check_int(n_initial, "n_initial", 2)
        self.grid_size = _check_int(grid_size, "grid_size", 2)
        self.num_restarts = _check_int(num_restarts, "num_restarts", 1)
        self.raw_samples = _check_int(raw_samples, "raw_samples", 1)
        self.mc_samples = _check_int(mc_samples, "mc_samples", 1)
        self.fit_maxiter = _check_int(fit_maxiter, "fit_maxiter", 1)
        self.warm_start = bool(warm_start)
        self.jitter = _check_nonneg(jitter, "jitter")
        self.duplicate_tol = _check_nonneg(duplicate_tol, "duplicate_tol")
        if not isinstance(detrend, bool):
            raise ValueError(f"detrend must be True or False, got {detrend!r}")
        if detrend and self.window < 3:
            raise ValueError(f"detrend needs window >= 3 (a line through 2 points), got {window}")
        self.detrend = detrend
        if not isinstance(time_aware, bool):
            raise ValueError(f"time_aware must be True or False, got {time_aware!r}")
        if time_aware and detrend:
            raise ValueError("detrend and time_aware are two models of the drift: choose one")
        self.time_aware = time_aware
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        self._generator = torch.Generator()
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(seed)

        low, high = share_bounds(n_agents, self.min_share)
        # one agent, or min_share == 1 / n_agents: the feasible set is a single point
        self._trivial = n_agents == 1 or 1.0 - n_agents * self.min_share <= 1e-12
        self._input_dim = 1 if n_agents == 2 else n_agents
        self._bounds = torch.tensor(
            [[low] * self._input_dim, [high] * self._input_dim], dtype=torch.float64
        )
        # (shares, F, t): t the observation's index, for detrend
        self._window: deque[tuple[torch.Tensor, float, int]] = deque(maxlen=self.window)
        self._warm_state: dict[str, torch.Tensor] | None = None
        # last successful fit (kept through fallback rounds) / last round (reset each round)
        self._gp_info = {name: _NAN for name in self._lengthscale_names()} | {"gp_noise": _NAN}
        self._round_info = self._empty_round_info()
        #: Why the last proposal was made: "gp", "trivial" or a fallback reason.
        self.last_reason = ""
        #: Message of the last exception caught in a fallback (for logs).
        self.last_error = ""
        #: GP and acquisition function of the last round that used them (for plots and
        #: inspection; refitted every round, hence not part of the state_dict).
        self.model = None
        self.acquisition_function = None

    # ------------------------------------------------------------------ hooks
    def _record(self, shares: torch.Tensor, objective: float) -> None:
        self._window.append((shares, objective, self._observations))

    def _propose(self) -> torch.Tensor:
        self._round_info = self._empty_round_info()
        if self._trivial:
            self.last_reason = "trivial"
            return torch.full((self.n_agents,), 1.0 / self.n_agents, dtype=torch.float64)
        round_seed = int(torch.randint(0, 2**31 - 1, (1,), generator=self._generator))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(round_seed)  # BoTorch's fit restarts and pruning sample globally
                shares = self._propose_from_window(round_seed)
        for w in caught:
            if issubclass(w.category, _EXPECTED_WARNINGS):
                self._counters["warnings_suppressed"] += 1
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
        return shares

    # --------------------------------------------------------------- proposal
    def _propose_from_window(self, round_seed: int) -> torch.Tensor:
        if self._window:
            self._round_info["best_objective"] = max(f for _, f, _ in self._window)
        if len(self._window) < self.n_initial:
            return self._fallback("too_few_observations", explore=True)
        x = torch.stack([s for s, _, _ in self._window])
        y = torch.tensor([f for _, f, _ in self._window], dtype=torch.float64)
        if self.detrend:
            t = torch.tensor([t for _, _, t in self._window], dtype=torch.float64)
            y = detrended(y, t)
        distinct_x = distinct_rows(x, tol=self.duplicate_tol)
        if distinct_x.shape[0] < x.shape[0]:
            self._counters["duplicate_points"] += 1
            if distinct_x.shape[0] < 2:
                return self._fallback("duplicate_points", explore=True, count=False)
        if float(y.max() - y.min()) <= 1e-10 * max(1.0, float(y.abs().max())):
            return self._fallback("constant_objective", explore=True)
        best_shares = x[y.argmax()]
        train_x, bounds, covar = self._gp_input(x), self._bounds, None
        if self.time_aware:
            t = torch.tensor([t for _, _, t in self._window], dtype=torch.float64)
            t_next = float(self._observations + 1)  # the index the proposal's F will get
            train_x = torch.cat([train_x, t.unsqueeze(-1)], -1)
            span = torch.tensor([[float(t.min())], [t_next]], dtype=torch.float64)
            bounds = torch.cat([bounds, span], -1)
            covar = share_plus_time_kernel(self._input_dim)

        try:
            model = fit_window_gp(
                train_x,
                y.unsqueeze(-1),
                bounds=bounds,
                warm_start=self._warm_state if self.warm_start else None,
                maxiter=self.fit_maxiter,
                covar_module=covar,
            )
            hyper = gp_hyperparameters(model)
            if not all(torch.isfinite(v).all() for v in hyper.values()):
                raise RuntimeError("non-finite GP hyperparameters")
        except Exception as err:  # any numerical failure must not stop training
            self.last_error = f"{type(err).__name__}: {err}"
            self._warm_state = None  # do not start the next fit from a broken state
            return self._fallback("gp_fit_failed", around=best_shares)
        self._warm_state = tunable_state(model)
        self.model = model
        self._gp_info = {
            name: float(v)
            for name, v in zip(self._lengthscale_names(), hyper["lengthscale"], strict=True)
        }
        self._gp_info["gp_noise"] = float(hyper["noise"][0])

        try:
            baseline, best_f = train_x, y.max()
            if self.time_aware:
                # compare the shares where the proposal will be used: at t_next
                baseline = self._model_input(x, t_next)
                with torch.no_grad():
                    best_f = model.posterior(baseline).mean.max()
            acq = build_acquisition(
                self.acquisition,
                model,
                train_x=baseline,
                best_f=best_f,
                mc_samples=self.mc_samples,
                seed=round_seed,
            )
            if self.time_aware:
                acq = FixedFeatureAcquisitionFunction(
                    acq, d=self._input_dim + 1, columns=[self._input_dim], values=[t_next]
                )
            self.acquisition_function = acq
            if self.n_agents == 2:
                found = self._argmax_on_grid(acq)
            else:
                found = self._argmax_on_simplex(acq, x)
            if found is None:
                return self._fallback("flat_acquisition", around=best_shares)
            shares, value = found
            with torch.no_grad():
                at = t_next if self.time_aware else None
                posterior = model.posterior(self._model_input(shares.unsqueeze(0), at))
                mean, std = float(posterior.mean), float(posterior.variance.sqrt())
        except Exception as err:  # any numerical failure must not stop training
            self.last_error = f"{type(err).__name__}: {err}"
            return self._fallback("acquisition_failed", around=best_shares)

        self.last_reason = "gp"
        self._round_info.update(
            {
                "used_gp": 1.0,
                "acquisition_value": value,
                "expected_improvement": value if self.acquisition == "ei" else math.exp(value),
                "posterior_mean": mean,
                "posterior_std": std,
            }
        )
        return shares

    def _argmax_on_grid(self, acq) -> tuple[torch.Tensor, float] | None:
        low, high = self._bounds[:, 0].tolist()
        grid = torch.linspace(low, high, self.grid_size, dtype=torch.float64)
        with torch.no_grad():
            values = acq(grid.view(-1, 1, 1))
        best = self._best_index(values)
        if best is None:
            return None
        share = float(grid[best])
        return torch.tensor([share, 1.0 - share], dtype=torch.float64), float(values[best])

    def _argmax_on_simplex(self, acq, observed: torch.Tensor) -> tuple[torch.Tensor, float] | None:
        n = self.n_agents
        raw = torch.cat(
            [
                sample_shares(
                    self.raw_samples,
                    n_agents=n,
                    min_share=self.min_share,
                    generator=self._generator,
                ),
                observed,  # the incumbent region is always a candidate start
            ]
        )
        with torch.no_grad():
            raw_values = acq(raw.unsqueeze(1))
        best = self._best_index(raw_values)
        if best is None:
            return None
        best_raw, best_raw_value = raw[best], float(raw_values[best])
        finite_values = torch.where(torch.isfinite(raw_values), raw_values, -math.inf)
        starts = raw[finite_values.topk(min(self.num_restarts, raw.shape[0])).indices]
        try:
            candidate, _ = optimize_acqf(
                acq,
                bounds=self._bounds,
                q=1,
                num_restarts=starts.shape[0],
                batch_initial_conditions=starts.unsqueeze(1),
                equality_constraints=[(torch.arange(n), torch.ones(n, dtype=torch.float64), 1.0)],
                options={"maxiter": 50},
            )
        except Exception as err:  # keep the best raw point: still a good proposal
            self.last_error = f"{type(err).__name__}: {err}"
            self._counters["acquisition_failed"] += 1
            return best_raw, best_raw_value
        candidate = project_to_shares(candidate.detach().reshape(n), min_share=self.min_share)
        with torch.no_grad():
            value = float(acq(candidate.view(1, 1, n)))
        if not math.isfinite(value) or value < best_raw_value:  # SLSQP went astray
            return best_raw, best_raw_value
        return candidate, value

    @staticmethod
    def _empty_round_info() -> dict[str, float]:
        keys = (
            "acquisition_value",
            "expected_improvement",
            "posterior_mean",
            "posterior_std",
            "best_objective",
        )
        return {"used_gp": 0.0} | dict.fromkeys(keys, _NAN)

    @staticmethod
    def _best_index(values: torch.Tensor) -> int | None:
        """Argmax of the finite values; ``None`` if there is none or all are equal."""
        finite = torch.isfinite(values)
        if not finite.any():
            return None
        masked = torch.where(finite, values, -math.inf)
        if float(masked.max()) <= float(values[finite].min()):  # flat: argmax meaningless
            return None
        return int(masked.argmax())

    def _gp_input(self, shares: torch.Tensor) -> torch.Tensor:
        """GP inputs of ``(k, n)`` shares: agent 0's share for 2 agents, all shares else."""
        return shares[:, :1] if self.n_agents == 2 else shares

    def _model_input(self, shares: torch.Tensor, t: float | None) -> torch.Tensor:
        """The model's inputs for ``(k, n)`` shares, at time ``t`` if the model has time."""
        x = self._gp_input(shares)
        return x if t is None else torch.cat([x, x.new_full((x.shape[0], 1), t)], -1)

    def _lengthscale_names(self) -> list[str]:
        names = [f"gp_lengthscale_{i}" for i in range(self._input_dim)]
        return names + (["gp_lengthscale_time"] if self.time_aware else [])

    def _fallback(
        self,
        reason: str,
        *,
        explore: bool = False,
        around: torch.Tensor | None = None,
        count: bool = True,
    ) -> torch.Tensor:
        """Uniform exploration (``explore``) or ``around`` plus zero-sum Gaussian jitter."""
        if count:
            self._counters[reason] += 1
        self.last_reason = reason
        n, m = self.n_agents, self.min_share
        if explore or around is None:
            return sample_shares(1, n_agents=n, min_share=m, generator=self._generator)[0]
        noise = torch.randn(n, generator=self._generator, dtype=torch.float64)
        noise = (noise - noise.mean()) * self.jitter * (1.0 - n * m)
        return project_to_shares(around + noise, min_share=m)

    # ---------------------------------------------------------------- public
    def diagnostics(self) -> dict[str, float]:
        """Counters, last shares and the last round's GP / acquisition values (floats).

        ``gp_lengthscale_<i>`` (normalised input units) and ``gp_noise`` (standardised
        units) are those of the last successful fit; ``acquisition_value`` (log-EI for
        the ``log_*`` acquisitions), ``expected_improvement``, ``posterior_mean`` and
        ``posterior_std`` (at the proposal) are NaN when the last round did not use the
        GP; ``last_was_fallback`` is 1 for such rounds.
        """
        out = super().diagnostics()
        out["window_size"] = float(len(self._window))
        out["last_was_fallback"] = float(self.last_reason not in ("gp", "trivial", ""))
        out.update(self._gp_info)
        out.update(self._round_info)
        return out

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        if self._window:
            shares = torch.stack([s for s, _, _ in self._window])
        else:
            shares = torch.empty(0, self.n_agents, dtype=torch.float64)
        warm = self._warm_state
        state.update(
            {
                "window_shares": shares,
                "window_objectives": torch.tensor(
                    [f for _, f, _ in self._window], dtype=torch.float64
                ),
                "window_times": torch.tensor([t for _, _, t in self._window], dtype=torch.long),
                "generator_state": self._generator.get_state(),
                "warm_state": None if warm is None else {k: v.clone() for k, v in warm.items()},
                "gp_info": dict(self._gp_info),
                "round_info": dict(self._round_info),
                "last_reason": self.last_reason,
                "detrend": self.detrend,
                "time_aware": self.time_aware,
            }
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("detrend", False) != self.detrend:  # absent before detrend: False
            raise ValueError(
                f"state_dict was saved with detrend={state.get('detrend', False)!r}, "
                f"this allocator has detrend={self.detrend!r}"
            )
        if state.get("time_aware", False) != self.time_aware:  # absent before: False
            raise ValueError(
                f"state_dict was saved with time_aware={state.get('time_aware', False)!r}, "
                f"this allocator has time_aware={self.time_aware!r}"
            )
        super().load_state_dict(state)
        shares = state["window_shares"].to(torch.float64).unbind(0)
        objectives = state["window_objectives"].tolist()
        times = state.get("window_times")  # absent from checkpoints before detrend
        if times is None:  # the window held the last observations, in order
            times = range(self._observations - len(objectives) + 1, self._observations + 1)
        else:
            times = [int(t) for t in times]
        self._window = deque(zip(shares, objectives, times, strict=True), maxlen=self.window)
        self._generator.set_state(state["generator_state"])
        warm = state["warm_state"]
        self._warm_state = None if warm is None else {k: v.clone() for k, v in warm.items()}
        self._gp_info = dict(state["gp_info"])
        self._round_info = dict(state["round_info"])
        self.last_reason = state["last_reason"]

    def __repr__(self) -> str:
        drift = ", detrend=True" if self.detrend else ""
        drift += ", time_aware=True" if self.time_aware else ""
        return (
            f"EIAllocator(n_agents={self.n_agents}, window={self.window}, "
            f"min_share={self.min_share}, acquisition={self.acquisition!r}{drift})"
        )


def detrended(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``y - (a + b t)`` with ``(a, b)`` the least-squares line of ``y`` on ``t`` (1-D, same
    length, at least two distinct ``t``): what is left of each objective once the drift
    over the window is taken out. The residuals sum to zero.

    Examples:
        >>> t = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
        >>> detrended(10 * t + torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=torch.float64), t)
        tensor([ 0.4000, -1.2000,  1.2000, -0.4000], dtype=torch.float64)
    """
    design = torch.stack([torch.ones_like(t), t], -1)
    coefficients = torch.linalg.lstsq(design, y.unsqueeze(-1)).solution
    return y - (design @ coefficients).squeeze(-1)
