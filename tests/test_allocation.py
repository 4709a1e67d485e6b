"""Tests of torchrl_collab.allocation: EI / LogEI / qLogNEI budget allocation and baselines."""

from __future__ import annotations

import copy
import io
import math
import warnings

import pytest
import torch
from botorch.acquisition import ExpectedImprovement, LogExpectedImprovement
from botorch.utils.testing import MockModel, MockPosterior
from linear_operator.utils.errors import NotPSDError

import torchrl_collab.allocation.ei as ei_module
from torchrl_collab.allocation import (
    ACQUISITIONS,
    EIAllocator,
    FixedAllocator,
    UniformAllocator,
    expected_improvement,
)
from torchrl_collab.allocation.acquisition import ClosedFormExpectedImprovement

OPT_1D = 0.3  # optimal share of agent 0 of the 2-agent objective
OPT_3 = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)


def bump_1d(share0: float, opt: float = OPT_1D) -> float:
    return math.exp(-(((share0 - opt) / 0.15) ** 2))


def bowl_3(shares: torch.Tensor) -> float:
    return 1.0 - 5.0 * float(((shares.double() - OPT_3) ** 2).sum())


def run_rounds(alloc, objective, rounds, *, noise=0.05, noise_seed=0):
    """Propose/observe ``rounds`` times; returns proposals (float64) and objectives."""
    g = torch.Generator().manual_seed(noise_seed)
    proposals, values = [], []
    for _ in range(rounds):
        shares = alloc.propose()
        value = objective(shares) + noise * float(torch.randn(1, generator=g))
        alloc.observe(shares, value)
        proposals.append(shares.double())
        values.append(value)
    return torch.stack(proposals), torch.tensor(values, dtype=torch.float64)


def paper_ei(mu: torch.Tensor, sigma: torch.Tensor, best: float) -> torch.Tensor:
    """The paper's formula, written independently of the library."""
    out = torch.zeros_like(mu)
    for i, (m, s) in enumerate(zip(mu.tolist(), sigma.tolist(), strict=True)):
        if s > 0:
            z = (m - best) / s
            cdf = 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))
            pdf = math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
            out[i] = (m - best) * cdf + s * pdf
    return out


@pytest.fixture
def no_warnings():
    """Fail the test if any warning is emitted inside it."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught
    assert [str(w.message) for w in caught] == []


def fitted_ei_allocator(acquisition="ei", rounds=7):
    alloc = EIAllocator(2, acquisition=acquisition, seed=3)
    run_rounds(alloc, lambda s: bump_1d(float(s[0])), rounds)
    alloc.propose()
    assert alloc.last_reason == "gp"
    return alloc


# ------------------------------------------------------------------ acquisition
def test_ei_matches_paper_closed_form_on_fitted_gp():
    alloc = fitted_ei_allocator("ei")
    model, acq = alloc.model, alloc.acquisition_function
    best = float(alloc.state_dict()["window_objectives"].max())
    x = torch.tensor([0.0, 0.13, 0.3, 0.47, 0.81, 1.0], dtype=torch.float64).view(-1, 1, 1)
    with torch.no_grad():
        post = model.posterior(x)
        mu, sigma = post.mean.view(-1), post.variance.sqrt().view(-1)
        values = acq(x)
    assert (sigma > 0).all()
    expected = paper_ei(mu, sigma, best)
    torch.testing.assert_close(values, expected, rtol=1e-9, atol=1e-12)
    assert expected.max() > 1e-4  # the comparison is not between zeros
    # and it is the same quantity as BoTorch's (legacy, warning) implementation
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        botorch_ei = ExpectedImprovement(model, best_f=torch.tensor(best, dtype=torch.float64))
    with torch.no_grad():
        torch.testing.assert_close(values, botorch_ei(x), rtol=1e-7, atol=1e-12)


def test_ei_is_zero_where_sigma_is_zero():
    mean = torch.tensor([2.0, 0.5, 2.0, 0.5], dtype=torch.float64)
    sigma = torch.tensor([0.0, 0.0, 0.5, 0.5], dtype=torch.float64)
    ei = expected_improvement(mean, sigma, best_f=1.0)
    assert ei[0] == 0.0 and ei[1] == 0.0  # even where mu > y_best (the paper's convention)
    torch.testing.assert_close(ei[2:], paper_ei(mean[2:], sigma[2:], 1.0))
    assert (ei[2:] > 0).all()
    # a model whose posterior has no variance at all gives EI exactly 0 through the
    # acquisition function too (BoTorch's EI floors the variance and gives mu - y_best)
    posterior = MockPosterior(
        mean=torch.tensor([[2.0]], dtype=torch.float64),
        variance=torch.zeros(1, 1, dtype=torch.float64),
    )
    acq = ClosedFormExpectedImprovement(MockModel(posterior), best_f=1.0)
    assert float(acq(torch.zeros(1, 1, 1, dtype=torch.float64))) == 0.0
    # gradients stay finite at sigma = 0 (no 0/0)
    m = mean.clone().requires_grad_(True)
    expected_improvement(m, sigma, best_f=1.0).sum().backward()
    assert torch.isfinite(m.grad).all()


def test_log_ei_has_the_same_maximiser_as_ei():
    alloc = fitted_ei_allocator("ei")
    best = float(alloc.state_dict()["window_objectives"].max())
    grid = torch.linspace(0, 1, 2001, dtype=torch.float64).view(-1, 1, 1)
    with torch.no_grad():
        ei = alloc.acquisition_function(grid)
        log_ei = LogExpectedImprovement(
            alloc.model, best_f=torch.tensor(best, dtype=torch.float64)
        )(grid)
    assert abs(int(ei.argmax()) - int(log_ei.argmax())) <= 1  # within one grid step
    big = ei > 1e-6
    torch.testing.assert_close(log_ei[big], ei[big].log(), rtol=1e-6, atol=1e-8)
    # and the allocators agree on their proposal
    alloc_log = fitted_ei_allocator("log_ei")
    assert abs(float(alloc_log.last_shares[0]) - float(alloc.last_shares[0])) <= 1e-3 + 1e-6


# ------------------------------------------------------------------ optimisation
@pytest.mark.parametrize("acquisition", ["log_ei", "ei"])
def test_finds_the_optimal_share_of_two_agents(acquisition):
    near, best_errors = 0, []
    for seed in range(3):
        alloc = EIAllocator(2, acquisition=acquisition, seed=seed)
        shares, values = run_rounds(alloc, lambda s: bump_1d(float(s[0])), 15, noise_seed=10 + seed)
        best_errors.append(abs(float(shares[values.argmax(), 0]) - OPT_1D))
        near += int(((shares[3:, 0] - OPT_1D).abs() < 0.1).sum())
    assert max(best_errors) < 0.05, best_errors
    # the GP rounds concentrate near the optimum: uniform search puts 20% of 36 there
    assert near >= 15, near


def test_finds_the_optimal_shares_of_three_agents():
    near, best_errors = 0, []
    for seed in range(3):
        alloc = EIAllocator(3, seed=seed)
        shares, values = run_rounds(alloc, bowl_3, 15, noise_seed=20 + seed)
        best_errors.append(float((shares[values.argmax()] - OPT_3).abs().max()))
        near += int(((shares[3:] - OPT_3).abs().max(-1).values < 0.15).sum())
    assert max(best_errors) < 0.1, best_errors
    # uniform search on the simplex lands within 0.15 of OPT_3 about 13% of the time
    assert near >= 12, near


def test_log_nei_three_agents_improves_on_exploration():
    alloc = EIAllocator(3, acquisition="log_nei", seed=1)
    shares, values = run_rounds(alloc, bowl_3, 12, noise_seed=5)
    assert float((shares[values.argmax()] - OPT_3).abs().max()) < 0.12
    assert alloc.diagnostics()["used_gp"] == 1.0


def test_sliding_window_follows_a_moving_optimum():
    near = 0
    for seed in range(3):
        alloc = EIAllocator(2, window=10, seed=seed)
        run_rounds(alloc, lambda s: bump_1d(float(s[0]), opt=0.2), 15, noise_seed=seed)
        shares, _ = run_rounds(
            alloc, lambda s: bump_1d(float(s[0]), opt=0.8), 20, noise_seed=50 + seed
        )
        state = alloc.state_dict()
        incumbent = float(state["window_shares"][state["window_objectives"].argmax(), 0])
        assert abs(incumbent - 0.8) < 0.05, (seed, incumbent)
        near += int(((shares[-12:, 0] - 0.8).abs() < 0.1).sum())
    assert near >= 14, near  # uniform search: 20% of 36


def drifting_window(alloc: EIAllocator) -> None:
    """Ten observations whose share of agent 0 falls from 0.9 to 0.1 while F rises by 10 a
    round (the policies learning), on top of a share effect that favours high shares."""
    for j, share in enumerate((0.9, 0.7, 0.8, 0.5, 0.6, 0.3, 0.4, 0.2, 0.3, 0.1)):
        alloc.observe(torch.tensor([share, 1 - share]), 10.0 * j + 5.0 * share)


def posterior_mean(alloc: EIAllocator, share: float) -> float:
    with torch.no_grad():
        return float(alloc.model.posterior(torch.tensor([[share]], dtype=torch.float64)).mean)


def test_detrend_keeps_the_drift_of_f_from_being_credited_to_the_shares():
    plain, detrended = (EIAllocator(2, window=10, seed=0, detrend=d) for d in (False, True))
    for alloc in (plain, detrended):
        drifting_window(alloc)
        alloc.propose()
        assert alloc.last_reason == "gp"
    # the plain GP sees F fall with the share (the drift); net of it, F rises with it
    assert posterior_mean(plain, 0.8) < posterior_mean(plain, 0.2)
    assert posterior_mean(detrended, 0.8) > posterior_mean(detrended, 0.2)
    assert float(detrended.propose()[0]) > 0.5
    # the observation times travel with the state; a state without them (older
    # checkpoints) reads the window as the last observations in order
    state = detrended.state_dict()
    assert state["window_times"].tolist() == list(range(1, 11)) and state["detrend"]
    resumed = EIAllocator(2, window=10, seed=0, detrend=True)
    resumed.load_state_dict({k: v for k, v in state.items() if k != "window_times"})
    assert resumed.state_dict()["window_times"].tolist() == list(range(1, 11))
    with pytest.raises(ValueError, match="detrend=True"):
        EIAllocator(2, window=10).load_state_dict(state)
    with pytest.raises(ValueError, match="detrend needs window >= 3"):
        EIAllocator(2, window=2, detrend=True)
    with pytest.raises(ValueError, match="detrend must be True or False"):
        EIAllocator(2, detrend=1)


# ------------------------------------------------------------- determinism / state
def test_seeded_runs_are_identical_and_seeds_differ():
    def trace(seed, n, acquisition):
        alloc = EIAllocator(n, seed=seed, acquisition=acquisition)
        objective = (lambda s: bump_1d(float(s[0]))) if n == 2 else bowl_3
        return run_rounds(alloc, objective, 6)[0]

    for n, acquisition in [(2, "log_nei"), (3, "log_ei")]:
        assert torch.equal(trace(7, n, acquisition), trace(7, n, acquisition))
        assert not torch.allclose(trace(7, n, acquisition)[:3], trace(8, n, acquisition)[:3])


def test_propose_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    alloc = EIAllocator(2, acquisition="log_nei", seed=0)
    run_rounds(alloc, lambda s: bump_1d(float(s[0])), 5)
    assert torch.equal(torch.get_rng_state(), before)


@pytest.mark.parametrize("n_agents,acquisition", [(2, "log_nei"), (3, "log_ei")])
def test_state_dict_resumes_the_same_search(n_agents, acquisition):
    objective = (lambda s: bump_1d(float(s[0]))) if n_agents == 2 else bowl_3
    alloc = EIAllocator(n_agents, acquisition=acquisition, window=5, seed=11)
    run_rounds(alloc, objective, 7, noise_seed=1)  # window full, warm start set
    buffer = io.BytesIO()
    torch.save(alloc.state_dict(), buffer)
    buffer.seek(0)
    resumed = EIAllocator(n_agents, acquisition=acquisition, window=5, seed=999)
    resumed.load_state_dict(torch.load(buffer, weights_only=True))
    assert resumed.diagnostics() == pytest.approx(alloc.diagnostics(), nan_ok=True)
    a, _ = run_rounds(alloc, objective, 3, noise_seed=2)
    b, _ = run_rounds(resumed, objective, 3, noise_seed=2)
    assert torch.equal(a, b)
    assert torch.equal(alloc.budgets(2.0), resumed.budgets(2.0))


def test_load_state_dict_rejects_another_configuration():
    state = EIAllocator(2, seed=0).state_dict()
    with pytest.raises(ValueError, match="n_agents"):
        EIAllocator(3, seed=0).load_state_dict(state)
    with pytest.raises(ValueError, match="acquisition"):
        EIAllocator(2, acquisition="ei", seed=0).load_state_dict(state)
    with pytest.raises(ValueError, match="allocator"):
        UniformAllocator(2).load_state_dict(state)


def test_static_allocators_round_trip_state():
    fixed = FixedAllocator([0.2, 0.8])
    fixed.observe([0.2, 0.8], float("nan"))
    other = FixedAllocator([0.2, 0.8])
    other.load_state_dict(copy.deepcopy(fixed.state_dict()))
    assert other.diagnostics() == fixed.diagnostics()
    assert other.diagnostics()["non_finite_objective_dropped"] == 1.0


# ------------------------------------------------------------------ budgets / shares
@pytest.mark.parametrize(
    "d", [2.5, 0.0, -1.7, torch.tensor(3.0), torch.tensor(-0.25, dtype=torch.float64)]
)
def test_budgets_sum_to_d(d):
    d_value = float(d)
    allocators = [
        UniformAllocator(3),
        FixedAllocator([0.1, 0.6, 0.3]),
        EIAllocator(3, min_share=0.1, seed=0),
    ]
    for alloc in allocators:
        shares = alloc.propose()
        budgets = alloc.budgets(d)
        assert budgets.shape == (3,) and budgets.dtype == torch.get_default_dtype()
        assert float(budgets.sum()) == pytest.approx(d_value, abs=1e-6)
        torch.testing.assert_close(budgets, shares * d_value)


def test_objective_is_the_weighted_difference():
    alloc = EIAllocator(2, reward_weight=2.0, cost_weight=0.5, seed=0)
    assert alloc.objective(3.0, 4.0) == pytest.approx(4.0)
    torch.testing.assert_close(
        alloc.objective(torch.tensor([1.0]), torch.tensor([2.0])), torch.tensor([1.0])
    )


@pytest.mark.parametrize("n_agents,min_share", [(2, 0.15), (3, 0.2), (4, 0.1)])
def test_proposals_respect_min_share_and_sum_to_one(n_agents, min_share):
    alloc = EIAllocator(n_agents, min_share=min_share, seed=0)

    def objective(s):  # best at the lower bound of agent 0
        return -float(s[0]) + 0.3 * float(s[-1])

    shares, _ = run_rounds(alloc, objective, 6)
    assert alloc.diagnostics()["used_gp"] == 1.0
    assert (shares >= min_share - 1e-7).all()
    assert (shares <= 1 - (n_agents - 1) * min_share + 1e-7).all()
    torch.testing.assert_close(
        shares.sum(-1), torch.ones(len(shares), dtype=torch.float64), atol=1e-6, rtol=0
    )


def test_trivial_allocations_need_no_gp(no_warnings):
    one = EIAllocator(1, seed=0)
    assert one.propose().tolist() == [1.0]
    one.observe([1.0], 3.0)
    assert one.budgets(-2.0).tolist() == [-2.0]
    pinned = EIAllocator(4, min_share=0.25, seed=0)
    assert torch.equal(pinned.propose(), torch.full((4,), 0.25))
    assert one.last_reason == pinned.last_reason == "trivial"


def test_budgets_before_propose_and_bad_d():
    with pytest.raises(RuntimeError, match="propose"):
        EIAllocator(2, seed=0).budgets(1.0)
    alloc = UniformAllocator(2)
    with pytest.raises(ValueError, match="d must be finite"):
        alloc.budgets(float("nan"))
    with pytest.raises(ValueError, match="d must be a number"):
        alloc.budgets(torch.ones(2))


# ------------------------------------------------------------------ robustness
def assert_valid(shares, n_agents, min_share=0.0):
    assert shares.shape == (n_agents,) and torch.isfinite(shares).all()
    assert (shares >= min_share - 1e-7).all()
    assert float(shares.sum()) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("n_agents", [2, 3])
def test_too_few_observations_explore(n_agents, no_warnings):
    alloc = EIAllocator(n_agents, min_share=0.1, seed=0)
    first = alloc.propose()
    alloc.observe(first, 1.0)
    second = alloc.propose()
    for shares in (first, second):
        assert_valid(shares, n_agents, 0.1)
    assert not torch.equal(first, second)
    assert alloc.diagnostics()["too_few_observations"] == 2.0
    assert alloc.last_reason == "too_few_observations"


def test_constant_objective_explores(no_warnings):
    alloc = EIAllocator(2, seed=0)
    run_rounds(alloc, lambda s: 4.2, 6, noise=0.0)
    diag = alloc.diagnostics()
    assert diag["constant_objective"] == 3.0  # rounds 4..6
    assert diag["gp_fit_failed"] == 0.0 and diag["used_gp"] == 0.0
    assert_valid(alloc.last_shares, 2)


def test_duplicate_points(no_warnings):
    alloc = EIAllocator(2, seed=0)
    for value in (1.0, 2.0, 1.5, 1.7):  # one point sampled four times
        alloc.observe([0.4, 0.6], value)
    assert_valid(alloc.propose(), 2)
    assert alloc.last_reason == "duplicate_points"
    assert alloc.diagnostics()["duplicate_points"] == 1.0
    # near-duplicates next to distinct points: kept, and the GP is used
    for share, value in ((0.4 + 1e-9, 1.6), (0.9, 0.1), (0.1, 0.3)):
        alloc.observe([share, 1 - share], value)
    assert_valid(alloc.propose(), 2)
    assert alloc.last_reason == "gp"
    assert alloc.diagnostics()["duplicate_points"] == 2.0


def test_non_finite_objectives_are_dropped(no_warnings):
    alloc = EIAllocator(3, seed=0)
    run_rounds(alloc, bowl_3, 4)
    for bad in (float("nan"), float("inf"), -float("inf"), torch.tensor(float("nan"))):
        alloc.observe(alloc.last_shares, bad)
    diag = alloc.diagnostics()
    assert diag["non_finite_objective_dropped"] == 4.0
    assert diag["window_size"] == 4.0 and diag["observations"] == 4.0
    assert_valid(alloc.propose(), 3)
    assert alloc.last_reason == "gp"


@pytest.mark.parametrize("error", [NotPSDError("not p.d."), RuntimeError("cholesky failed")])
def test_failed_gp_fit_jitters_the_incumbent(monkeypatch, error, no_warnings):
    alloc = EIAllocator(2, seed=0, jitter=0.05)
    run_rounds(alloc, lambda s: bump_1d(float(s[0])), 5)
    state = alloc.state_dict()
    incumbent = state["window_shares"][state["window_objectives"].argmax()]

    def broken_fit(*args, **kwargs):
        raise error

    monkeypatch.setattr(ei_module, "fit_window_gp", broken_fit)
    shares = alloc.propose()
    assert_valid(shares, 2)
    assert alloc.last_reason == "gp_fit_failed" and alloc.diagnostics()["gp_fit_failed"] == 1.0
    assert float((shares.double() - incumbent).abs().max()) < 0.25  # jitter, not a jump
    assert str(error) in alloc.last_error


def test_flat_or_failing_acquisition(monkeypatch, no_warnings):
    alloc = EIAllocator(3, seed=0)
    run_rounds(alloc, bowl_3, 5)

    def flat(X):  # e.g. EI underflowed to 0 everywhere
        return torch.zeros(X.shape[0], dtype=X.dtype)

    monkeypatch.setattr(ei_module, "build_acquisition", lambda *a, **k: flat)
    assert_valid(alloc.propose(), 3)
    assert alloc.diagnostics()["flat_acquisition"] == 1.0
    monkeypatch.undo()

    def broken_optimizer(*args, **kwargs):
        raise RuntimeError("SLSQP failed")

    monkeypatch.setattr(ei_module, "optimize_acqf", broken_optimizer)
    assert_valid(alloc.propose(), 3)
    assert alloc.diagnostics()["acquisition_failed"] == 1.0
    assert alloc.last_reason == "gp"  # the best raw candidate is still a GP proposal


def test_ill_conditioned_data_raises_and_prints_nothing(no_warnings):
    # huge offset, tiny spread, clustered shares: the classic jitter / std-warning case
    alloc = EIAllocator(2, seed=0, acquisition="ei")
    for i in range(10):
        share = 0.5 + 1e-3 * (i % 3)
        alloc.observe([share, 1 - share], 1e6 + 1e-3 * i)
        assert_valid(alloc.propose(), 2)


# ------------------------------------------------------------------ arguments
@pytest.mark.parametrize(
    "make,argument",
    [
        (lambda: EIAllocator(2, window=0), "window"),
        (lambda: EIAllocator(0), "n_agents"),
        (lambda: UniformAllocator(0), "n_agents"),
        (lambda: EIAllocator(2, min_share=-0.1), "min_share"),
        (lambda: EIAllocator(3, min_share=0.4), "min_share"),
        (lambda: EIAllocator(2, acquisition="ucb"), "acquisition"),
        (lambda: EIAllocator(2, reward_weight=-1.0), "reward_weight"),
        (lambda: FixedAllocator([0.5, 0.5], cost_weight=-0.1), "cost_weight"),
        (lambda: EIAllocator(2, n_initial=1), "n_initial"),
        (lambda: FixedAllocator([0.5, 0.6]), "shares"),
        (lambda: FixedAllocator([0.1, 0.9], min_share=0.2), "min_share"),
        (lambda: EIAllocator(2, seed=0).observe([0.2, 0.3, 0.5], 1.0), "shares"),
        (lambda: EIAllocator(2, seed=0).observe([0.2, 0.7], 1.0), "shares"),
        (lambda: EIAllocator(2, min_share=0.3, seed=0).observe([0.2, 0.8], 1.0), "shares"),
        (lambda: EIAllocator(2, seed=0).observe([0.2, 0.8], [1.0, 2.0]), "objective"),
    ],
)
def test_bad_arguments_name_the_argument(make, argument):
    with pytest.raises(ValueError, match=argument):
        make()


def test_unknown_acquisition_lists_the_allowed_ones():
    with pytest.raises(ValueError) as info:
        EIAllocator(2, acquisition="EI")
    assert all(name in str(info.value) for name in ACQUISITIONS)


# ---------------------------------------------------------------- HeldAllocator
def test_held_allocator_holds_each_proposal_and_forwards_the_mean():
    from torchrl_collab.allocation import HeldAllocator

    inner = EIAllocator(2, window=10, min_share=0.1, n_initial=2, seed=0)
    held = HeldAllocator(inner, period=3)
    seen, forwarded = [], []
    for it in range(9):
        shares = held.propose()
        seen.append(shares.clone())
        held.observe(shares, float(it))
    held.propose()
    for k in range(3):  # one proposal per block of three iterations
        block = seen[3 * k : 3 * k + 3]
        assert all(torch.equal(s, block[0]) for s in block)
        forwarded.append(float(sum(range(3 * k, 3 * k + 3))) / 3)
    assert not torch.equal(seen[0], seen[3]) or not torch.equal(seen[3], seen[6])
    assert held.inner_observations == pytest.approx(forwarded)  # 1, 4, 7
    assert inner.diagnostics()["observations"] == 3.0
    assert held.diagnostics()["period"] == 3.0


def test_held_allocator_skips_non_finite_objectives_and_checks_its_shares():
    from torchrl_collab.allocation import HeldAllocator

    held = HeldAllocator(FixedAllocator([0.3, 0.7]), period=2)
    shares = held.propose()
    held.observe(shares, float("nan"))  # dropped: does not count towards the period
    held.observe(shares, 4.0)
    held.propose()
    assert held.inner_observations == []
    held.observe(shares, 6.0)
    held.propose()
    assert held.inner_observations == [5.0]
    with pytest.raises(ValueError, match="observes the shares it holds"):
        held.observe([0.5, 0.5], 1.0)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="period must be an integer >= 1"):
            HeldAllocator(FixedAllocator([0.3, 0.7]), period=bad)


@pytest.mark.parametrize("lag", [1.0, 3.0])
def test_held_allocator_resumes_mid_period_from_its_state_dict(lag):
    from torchrl_collab.allocation import HeldAllocator

    def make(period=2, lag=lag):
        return HeldAllocator(EIAllocator(2, n_initial=2, seed=3), period=period, lag=lag)

    a, b = make(), make()
    for it in range(5):  # stops in the middle of a held period
        a.observe(a.propose(), float(it % 3))
    b.load_state_dict(a.state_dict())
    for it in range(5, 11):
        sa, sb = a.propose(), b.propose()
        assert torch.equal(sa, sb)
        a.observe(sa, float(it % 3))
        b.observe(sb, float(it % 3))
    assert a.inner_observations == b.inner_observations
    # with a lag, the filtered shares the inner allocator was told
    assert all(torch.equal(x, y) for x, y in zip(a.inner_shares, b.inner_shares, strict=True))
    with pytest.raises(ValueError, match="period"):
        make(period=3).load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="lag"):
        make(lag=lag + 1.0).load_state_dict(a.state_dict())
    # a state saved before the lag existed loads as the plain hold
    old = make(lag=1.0).state_dict()
    for key in ("lag", "level", "level_sum", "inner_shares"):
        old.pop(key)
    make(lag=1.0).load_state_dict(old)


def test_held_allocator_with_a_lag_reports_the_filtered_shares():
    from torchrl_collab.allocation import HeldAllocator

    class Recorder(FixedAllocator):  # proposes 0.9 then 0.1, and keeps what it is told
        def __init__(self):
            super().__init__([0.9, 0.1])
            self.told, self._next = [], [[0.9, 0.1], [0.1, 0.9], [0.1, 0.9]]

        def _propose(self):
            return torch.tensor(self._next.pop(0), dtype=torch.float64)

        def _record(self, shares, objective):
            self.told.append((shares.tolist(), objective))

    tau, inner = 4.0, Recorder()
    held = HeldAllocator(inner, period=2, lag=tau)
    for it in range(4):
        held.observe(held.propose(), float(it))
    held.propose()
    # s_bar by hand from the uniform split: 0.5 -> 0.6 -> 0.675 (0.9 held),
    # then -> 0.53125 -> 0.4234375 (0.1 held)
    levels = [0.5]
    for target in (0.9, 0.9, 0.1, 0.1):
        levels.append(levels[-1] + (target - levels[-1]) / tau)
    expected = [((levels[1] + levels[2]) / 2, 0.5), ((levels[3] + levels[4]) / 2, 2.5)]
    assert [s[0] for s, _ in inner.told] == pytest.approx([e[0] for e in expected])
    assert [f for _, f in inner.told] == pytest.approx([e[1] for e in expected])
    assert all(sum(s) == pytest.approx(1.0) for s, _ in inner.told)
    assert inner.told[0][0][0] < 0.9  # not the shares proposed: the team lags behind them
    # lag = 1 is the plain hold: the inner allocator is told the shares it proposed
    plain_inner = Recorder()
    plain = HeldAllocator(plain_inner, period=2, lag=1.0)
    for it in range(4):
        plain.observe(plain.propose(), float(it))
    plain.propose()
    assert [s[0] for s, _ in plain_inner.told] == pytest.approx([0.9, 0.1])
    assert "lag=4" in repr(held) and "lag" not in repr(plain)
    assert held.diagnostics()["filtered_share_0"] == pytest.approx(levels[-1])
    assert "filtered_share_0" not in plain.diagnostics()


@pytest.mark.parametrize("bad", [0.5, 0, -1.0, float("nan"), float("inf"), True, "2"])
def test_held_allocator_rejects_a_bad_lag(bad):
    from torchrl_collab.allocation import HeldAllocator

    with pytest.raises(ValueError, match=r"lag must be a finite number >= 1 \(iterations\)"):
        HeldAllocator(FixedAllocator([0.3, 0.7]), period=2, lag=bad)


def test_time_aware_gp_models_the_drift_over_time_not_the_shares():
    alloc = EIAllocator(2, window=10, seed=0, time_aware=True)
    drifting_window(alloc)
    shares = alloc.propose()
    assert alloc.last_reason == "gp"
    diagnostics = alloc.diagnostics()
    assert {"gp_lengthscale_0", "gp_lengthscale_time"} <= diagnostics.keys()

    def mean_at(share: float, t: float) -> float:
        with torch.no_grad():
            x = torch.tensor([[share, t]], dtype=torch.float64)
            return float(alloc.model.posterior(x).mean)

    # at the next observation's time (11) the shares' own effect (+5 per unit) shows
    assert mean_at(0.8, 11.0) > mean_at(0.2, 11.0)
    # and the drift (+10 a round) is the time part: later is better whatever the share
    assert mean_at(0.5, 10.0) > mean_at(0.5, 2.0) + 40
    assert float(shares[0]) > 0.5
    state = alloc.state_dict()
    assert state["time_aware"] and not state["detrend"]
    resumed = EIAllocator(2, window=10, seed=0, time_aware=True)
    resumed.load_state_dict(state)
    assert torch.equal(resumed.propose(), alloc.propose())
    with pytest.raises(ValueError, match="time_aware=True"):
        EIAllocator(2, window=10).load_state_dict(state)
    with pytest.raises(ValueError, match="choose one"):
        EIAllocator(2, window=10, detrend=True, time_aware=True)
    with pytest.raises(ValueError, match="time_aware must be True or False"):
        EIAllocator(2, time_aware="yes")
    assert "time_aware=True" in repr(alloc)


def test_time_aware_gp_on_three_agents_proposes_on_the_simplex():
    alloc = EIAllocator(3, window=8, seed=0, min_share=0.1, time_aware=True)
    g = torch.Generator().manual_seed(0)
    for j in range(8):
        shares = torch.distributions.Dirichlet(torch.ones(3)).sample() * 0.7 + 0.1
        alloc.observe(
            shares / shares.sum(),
            10.0 * j + 5.0 * float(shares[0]) + float(torch.randn(1, generator=g)),
        )
    shares = alloc.propose()
    assert alloc.last_reason == "gp"
    assert float(shares.sum()) == pytest.approx(1.0) and float(shares.min()) >= 0.1 - 1e-9
