"""HAPPOLoss: ClipPPOLoss equivalence, factor, Lagrangian term, multiplier, units, masks."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss

from torchrl_collab.modules import make_actor
from torchrl_collab.objectives import (
    HAPPOLoss,
    LagrangeMultiplier,
    cost_surrogate,
    episode_to_step_budget,
)


def agent_data(n=64, obs_dim=4, act_dim=2, seed=0):
    """An actor, and data it collected before its parameters moved (so ratios differ from 1)."""
    torch.manual_seed(seed)
    actor = make_actor(obs_dim, act_dim, num_cells=[16])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = actor(TensorDict({"observation": torch.randn(n, obs_dim)}, [n]))
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    td["advantage"] = torch.randn(n, 1) * 3 + 1
    td["cost_advantage"] = torch.rand(n, 1) * 2 - 0.5
    return actor, td


def grads(loss_module, out):
    total = out["loss_objective"] + out["loss_entropy"]
    return torch.autograd.grad(total, [p for p in loss_module.parameters() if p.requires_grad])


@pytest.mark.parametrize("normalize", [True, False])
def test_one_agent_no_lagrangian_equals_clip_ppo(normalize):
    actor, td = agent_data()
    ours = HAPPOLoss(actor, normalize_advantage=normalize)
    ref = ClipPPOLoss(actor, None, normalize_advantage=normalize, critic_coeff=None)
    out, out_ref = ours(td), ref(td)
    for key in ("loss_objective", "loss_entropy", "clip_fraction", "kl_approx", "entropy", "ESS"):
        torch.testing.assert_close(out[key], out_ref[key])
    assert 0.0 < out["clip_fraction"].item() < 1.0  # the data exercises the clip
    for g, g_ref in zip(grads(ours, out), grads(ref, out_ref), strict=True):
        torch.testing.assert_close(g, g_ref)
    # the ratio HAPPOLoss recomputes (for L_C) is the one ClipPPOLoss clips
    ratio = ours.ratio(td)
    assert ratio.shape == (64, 1) and not ratio.requires_grad
    torch.testing.assert_close(ratio.mean(), out_ref["mean_ratio"])
    torch.testing.assert_close(ratio.max(), out_ref["max_ratio"])
    # TorchRL's own standardisation stays off: HAPPOLoss standardises before the factor
    assert ours.normalize_advantage is False and ours.standardize_advantage is normalize
    # a unit factor changes nothing
    td["factor"] = torch.ones(64, 1)
    torch.testing.assert_close(ours(td)["loss_objective"], out_ref["loss_objective"])


def test_factor_weights_the_clipped_surrogate_and_carries_no_gradient():
    actor, td = agent_data()
    loss = HAPPOLoss(actor, normalize_advantage=True, entropy_coeff=0.0)
    factor = (torch.rand(64, 1) + 0.5).requires_grad_(True)
    td["factor"] = factor
    out = loss(td)
    with torch.no_grad():
        ratio = (
            (actor.get_dist(td).log_prob(td["action"]) - td["action_log_prob"]).exp().unsqueeze(-1)
        )
        adv = td["advantage"]
        adv = (adv - adv.mean()) / adv.std()
        expected = -(factor * torch.minimum(ratio * adv, ratio.clamp(0.8, 1.2) * adv)).mean()
    torch.testing.assert_close(out["loss_objective"], expected)
    (g,) = torch.autograd.grad(out["loss_objective"], [factor], allow_unused=True)
    assert g is None
    assert out["factor_min"].item() == pytest.approx(factor.min().item())
    assert out["factor_max"].item() == pytest.approx(factor.max().item())


@pytest.mark.parametrize("rescale", [True, False])
def test_lagrangian_hybrid_advantage(rescale):
    actor, td = agent_data()
    lam = 2.0
    ours = HAPPOLoss(actor, lagrangian=True, multiplier_init=lam, rescale_advantage=rescale)
    ours.set_budget(3.0)
    ref = ClipPPOLoss(actor, None, normalize_advantage=False, critic_coeff=None)

    def std(x):
        return (x - x.mean()) / x.std()

    hybrid = std(td["advantage"]) - lam * std(td["cost_advantage"])
    if rescale:
        hybrid = hybrid / (1 + lam)
    out = ours(td)
    torch.testing.assert_close(
        out["loss_objective"], ref(td.set("advantage", hybrid))["loss_objective"]
    )
    assert out["lagrange_multiplier"].item() == lam
    assert out["budget"].item() == 3.0
    assert out["budget_per_step"].item() == pytest.approx(0.03)
    assert not out["cost_surrogate"].requires_grad and math.isfinite(out["cost_surrogate"].item())
    # L_C = E[(r - 1) A_C] (marginal, no factor) with r from the actor's log-probabilities
    with torch.no_grad():
        log_ratio = actor.get_dist(td).log_prob(td["action"]) - td["action_log_prob"]
        expected = ((log_ratio.exp().unsqueeze(-1) - 1) * td["cost_advantage"]).mean()
    torch.testing.assert_close(out["cost_surrogate"], expected)
    for key, value in out.items():
        if not key.startswith("loss_"):
            assert not value.requires_grad, key
    # without the per-call L_C the rest is unchanged (SequentialHAPPOUpdate measures its own)
    quiet = HAPPOLoss(
        actor,
        lagrangian=True,
        multiplier_init=lam,
        rescale_advantage=rescale,
        report_cost_surrogate=False,
    )
    quiet.set_budget(3.0)
    out, out_quiet = ours(td), quiet(td)  # (td's advantage is the hybrid one by now)
    assert "cost_surrogate" not in out_quiet.keys() and "cost_surrogate" not in quiet.out_keys
    assert set(out.keys()) - set(out_quiet.keys()) == {"cost_surrogate"}
    for key in out_quiet.keys():
        torch.testing.assert_close(out_quiet[key], out[key])


def test_multiplier_rises_over_budget_falls_to_zero_not_below():
    actor, _ = agent_data()
    loss = HAPPOLoss(actor, lagrangian=True, gamma=0.9, multiplier_lr=0.5)
    loss.set_budget(1.0)  # (1 - 0.9) * 1.0 = 0.1 per step
    assert loss.update_multiplier(torch.tensor(0.3)).item() == pytest.approx(0.1)  # over: rises
    assert loss.update_multiplier(torch.tensor(0.5)).item() == pytest.approx(0.3)
    assert loss.update_multiplier(torch.tensor(0.0)).item() == pytest.approx(0.25)  # under: falls
    assert loss.update_multiplier(torch.tensor(-10.0)).item() == 0.0  # projected, not below 0
    assert loss.update_multiplier(torch.tensor(float("nan"))).item() == 0.0  # non-finite: unchanged
    capped = LagrangeMultiplier(init=0.0, lr=10.0, max_value=2.0)
    assert capped.update(torch.tensor(5.0)).item() == 2.0
    with pytest.raises(ValueError, match="multiplier_lr"):
        LagrangeMultiplier(lr=-1.0)
    with pytest.raises(ValueError, match="budget"):
        loss.set_budget(torch.tensor([1.0, 2.0]))


def test_budget_unit_conversion_follows_the_performance_difference_lemma():
    # One state that never changes, per-step cost c(a) = a^2, Gaussian policies.
    # Per-step expected cost m(pi) = mu^2 + sigma^2, J_C = m / (1 - gamma), and
    # A_C(a) = c(a) - m(pi) exactly. So E_pi[ratio * A_C] = (1 - gamma) (J_C(pi') - J_C(pi)).
    gamma = 0.95
    torch.manual_seed(0)
    old = torch.distributions.Normal(0.3, 1.0)
    new = torch.distributions.Normal(0.5, 0.8)
    a = old.sample((400_000,))
    ratio = (new.log_prob(a) - old.log_prob(a)).exp().unsqueeze(-1)
    m_old, m_new = 0.3**2 + 1.0, 0.5**2 + 0.8**2
    j_old, j_new = m_old / (1 - gamma), m_new / (1 - gamma)
    adv = (a**2 - m_old).unsqueeze(-1)
    l_c = cost_surrogate(ratio, None, adv, surrogate_type="weighted")
    assert (j_old + l_c.item() / (1 - gamma)) == pytest.approx(j_new, rel=0.01)
    # The marginal form (control variate E[A_C]) estimates the same quantity.
    l_marginal = cost_surrogate(ratio, None, adv, surrogate_type="marginal")
    assert l_marginal.item() == pytest.approx(m_new - m_old, abs=0.01)
    # With the limit u = J_C(pi'), the budget d = u - J_C(pi) is exactly met: zero residual.
    d = j_new - j_old
    assert l_c.item() - episode_to_step_budget(d, gamma) == pytest.approx(0.0, abs=0.01)
    # And the multiplier step equals SafePO's (J_C - u)(1 - gamma) + E[r A_C].
    actor, _ = agent_data()
    loss = HAPPOLoss(
        actor,
        lagrangian=True,
        gamma=gamma,
        multiplier_init=1.0,
        multiplier_lr=1.0,
        cost_surrogate_type="weighted",
    )
    u = 10.0
    loss.set_budget(u - j_old)
    lam = loss.update_multiplier(l_c)
    assert lam.item() == pytest.approx(1.0 + (j_old - u) * (1 - gamma) + l_c.item(), rel=1e-5)


def test_masked_and_empty_minibatches_give_no_nan():
    actor, td = agent_data()
    loss = HAPPOLoss(actor, lagrangian=True, multiplier_init=0.5)
    td["factor"] = torch.rand(64, 1) + 0.5
    mask = torch.rand(64) < 0.5
    td["collector", "mask"] = mask
    out = loss(td)
    sub = td[mask].exclude("collector")
    ref = loss(sub)
    torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])
    torch.testing.assert_close(out["loss_entropy"], ref["loss_entropy"])
    torch.testing.assert_close(out["cost_surrogate"], ref["cost_surrogate"])
    # an all-masked minibatch: finite zeros, zero gradients
    td["collector", "mask"] = torch.zeros(64, dtype=torch.bool)
    td["advantage"][:5] = float("nan")  # garbage at masked positions must not leak
    out = loss(td)
    for key, value in out.items():
        assert torch.isfinite(value).all(), key
    assert out["loss_objective"].item() == 0.0
    for g in grads(loss, out):
        assert torch.isfinite(g).all() and (g == 0).all()


def test_keys_and_bad_input():
    actor, td = agent_data()
    loss = HAPPOLoss(actor, lagrangian=True)
    loss.set_keys(advantage="adv_r", cost_advantage="adv_c", factor="m")
    td2 = td.clone()
    td2.rename_key_("advantage", "adv_r")
    td2.rename_key_("cost_advantage", "adv_c")
    td2["m"] = torch.ones(64, 1)
    assert torch.isfinite(loss(td2)["loss_objective"])
    assert {"adv_r", "adv_c", "m"} <= set(loss.in_keys)
    with pytest.raises(KeyError, match="adv_r"):
        loss(td)
    with pytest.raises(KeyError, match="cost advantage"):
        HAPPOLoss(actor, lagrangian=True)(td.exclude("cost_advantage"))
    with pytest.raises(ValueError, match="factor"):
        HAPPOLoss(actor)(td.set("factor", torch.ones(64)))
    with pytest.raises(ValueError, match="clip_epsilon"):
        HAPPOLoss(actor, clip_epsilon=-0.1)
    with pytest.raises(ValueError, match="cost_surrogate_type"):
        HAPPOLoss(actor, cost_surrogate_type="joint")


def test_multiplier_step_bound_limits_both_directions():
    from torchrl_collab.objectives import LagrangeMultiplier

    m = LagrangeMultiplier(init=1.0, lr=10.0, max_step=0.05, max_value=2.0)
    assert m.update(torch.tensor(4.0)).item() == pytest.approx(1.05)  # 40 -> 0.05
    assert m.update(torch.tensor(-4.0)).item() == pytest.approx(1.0)  # -40 -> -0.05
    assert m.update(torch.tensor(0.002)).item() == pytest.approx(1.02)  # small steps are exact
    for _ in range(100):
        m.update(torch.tensor(1.0))
    assert m.value.item() == pytest.approx(2.0)  # the cap still holds
    with pytest.raises(ValueError, match="multiplier_max_step"):
        LagrangeMultiplier(max_step=-1.0)


def test_no_private_torchrl_method_is_overridden():
    # HAPPOLoss builds on ClipPPOLoss's public surface only (forward, in_keys / out_keys,
    # set_keys, loss_mask_key, get_dist): a TorchRL upgrade that renames or changes a
    # private hook (_log_weight, _set_in_keys, _maybe_normalize_advantage...) cannot
    # silently change it. _AcceptedKeys is TorchRL's documented way to add keys.
    overridden = [
        name
        for name, value in vars(HAPPOLoss).items()
        if name.startswith("_")
        and not name.startswith("__")
        and hasattr(ClipPPOLoss, name)
        and (callable(value) or isinstance(value, property))
        and name != "_AcceptedKeys"
    ]
    assert overridden == []
