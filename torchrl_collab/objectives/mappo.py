"""MAPPO baseline glue: TorchRL's MAPPOLoss behind the sequential update's call signature."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, unravel_key
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from torch import nn
from torchrl.modules import PopArtValueNorm
from torchrl.objectives import ValueEstimators
from torchrl.objectives.multiagent import MAPPOLoss

from torchrl_collab.modules import _unbatched, make_critic, make_shared_actor
from torchrl_collab.objectives._optim import adam, guarded_step, mean_diagnostics
from torchrl_collab.objectives._utils import check_int, check_positive, check_unit_interval
from torchrl_collab.objectives.critic import minibatch_indices

__all__ = ["MAPPOUpdate", "make_mappo_modules"]


def make_mappo_modules(
    env=None,
    *,
    group: NestedKey = "agents",
    observation_spec=None,
    action_spec=None,
    state_dim: int | None = None,
    state_key: NestedKey = "state",
    num_cells: Sequence[int] = (128, 128),
    activation_class: type[nn.Module] = nn.ReLU,
    init_scale: float = 0.5,
    max_scale: float | None = None,
) -> tuple[ProbabilisticTensorDictSequential, TensorDictModule]:
    """A shared-parameter actor and a per-agent-broadcast centralised critic, for MAPPOUpdate.

    The actor is :func:`~torchrl_collab.modules.make_shared_actor` (same
    network as the HAPPO actors, one set of parameters for all agents); the
    critic is ``V(state)`` written at ``(group, "state_value")``
    ``[*B, n_agents, 1]``, the layout :class:`~torchrl.objectives.multiagent.MAPPOLoss`
    and :class:`~torchrl.objectives.value.MultiAgentGAE` expect. ``init_scale`` is the
    actor's initial standard deviation and ``max_scale`` its bound (None: unbounded), as in
    :func:`~torchrl_collab.modules.make_actor`.
    """
    if env is not None:
        observation_spec = _unbatched(env, "full_observation_spec")
        action_spec = _unbatched(env, "full_action_spec")
    if observation_spec is None or action_spec is None:
        raise ValueError("make_mappo_modules needs an env, or observation_spec and action_spec.")
    g = unravel_key(group)
    gk = g if isinstance(g, tuple) else (g,)
    n_agents = observation_spec[(*gk, "observation")].shape[0]
    if state_dim is None:
        state_dim = observation_spec[state_key].shape[-1]
    actor = make_shared_actor(
        observation_spec=observation_spec,
        action_spec=action_spec,
        group=g,
        num_cells=num_cells,
        activation_class=activation_class,
        init_scale=init_scale,
        max_scale=max_scale,
    )
    critic = make_critic(
        state_dim=state_dim,
        state_key=state_key,
        value_key=(*gk, "state_value"),
        num_cells=num_cells,
        activation_class=activation_class,
        n_agents=n_agents,
    )
    return actor, critic


class MAPPOUpdate(nn.Module):
    """One MAPPO iteration with TorchRL's :class:`~torchrl.objectives.multiagent.MAPPOLoss`.

    The paper's MAPPO baseline: shared actor parameters, reward only (the
    env's cost-penalty transform folds the cost into the reward), one
    centralised critic. Same call signature and diagnostics layout as
    :class:`~torchrl_collab.objectives.SequentialHAPPOUpdate`, so a recipe
    runs one code path: ``budgets`` are accepted and ignored, ``"order"`` is
    ``arange(n_agents)`` (all agents move together) and the ``"agents"``
    entries repeat the shared policy's values.

    Args:
        actor_network (ProbabilisticTensorDictSequential): the shared actor,
            reading ``(group, "observation")`` and writing ``(group, "action")``.
        critic_network (TensorDictModule): writing ``(group, "state_value")``
            ``[*B, n_agents, 1]``.

    Keyword Args:
        group (NestedKey): defaults to ``"agents"``.
        lr, num_epochs, num_minibatches, clip_epsilon, entropy_coeff, gamma,
        lmbda, max_grad_norm: HARL defaults (``5e-4``, 5, 1, 0.2, 0.01,
        0.99, 0.95, 10.0).
        value_norm (bool): a :class:`~torchrl.modules.PopArtValueNorm` in the
            loss (TorchRL's convention). Defaults to ``True``.
        clip_value (float, optional): the value-clip radius, ``v_old + clamp(v - v_old,
            -clip_value, clip_value)`` in the normaliser's units (TorchRL's ``clip_value``;
            HARL clips with the PPO ``clip_epsilon``). Defaults to ``None``: unclipped.
        seed (int, optional): minibatch-shuffle seed.

    Reads ``("next", group, "reward")``, ``("next", "done" | "terminated")``,
    the actor's and critic's inputs, ``(group, "action")`` and
    ``(group, "action_log_prob")``; writes ``(group, "advantage")`` and
    ``(group, "value_target")``.
    """

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        critic_network: TensorDictModule,
        *,
        group: NestedKey = "agents",
        lr: float = 5e-4,
        num_epochs: int = 5,
        num_minibatches: int = 1,
        clip_epsilon: float = 0.2,
        entropy_coeff: float = 0.01,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        max_grad_norm: float | None = 10.0,
        value_norm: bool = True,
        clip_value: float | None = None,
        seed: int | None = None,
    ):
        super().__init__()
        check_positive("lr", lr)
        check_int("num_epochs", num_epochs)
        check_int("num_minibatches", num_minibatches)
        check_positive("clip_epsilon", clip_epsilon)
        check_positive("entropy_coeff", entropy_coeff, allow_zero=True)
        check_unit_interval("gamma", gamma, closed_right=False)
        check_unit_interval("lmbda", lmbda, closed_right=True)
        check_positive("max_grad_norm", max_grad_norm, allow_none=True)
        check_positive("clip_value", clip_value, allow_none=True)
        g = unravel_key(group)
        gk = g if isinstance(g, tuple) else (g,)
        self.loss = MAPPOLoss(
            actor_network,
            critic_network,
            value_norm=PopArtValueNorm(shape=1) if value_norm else None,
            clip_epsilon=clip_epsilon,
            entropy_coeff=entropy_coeff,
            clip_value=clip_value,
        )
        self.loss.set_keys(
            action=(*gk, "action"),
            sample_log_prob=(*gk, "action_log_prob"),
            value=(*gk, "state_value"),
            reward=(*gk, "reward"),
            done="done",
            terminated="terminated",
            advantage=(*gk, "advantage"),
            value_target=(*gk, "value_target"),
        )
        self.loss.make_value_estimator(ValueEstimators.MAGAE, gamma=gamma, lmbda=lmbda)
        self.group = gk
        self.num_epochs = num_epochs
        self.num_minibatches = num_minibatches
        self.max_grad_norm = max_grad_norm
        self.optimizer = adam(self.loss.parameters(), lr=lr)
        self.generator = torch.Generator()
        self.generator.manual_seed(
            int(torch.randint(0, 2**62, ()).item()) if seed is None else int(seed)
        )

    def forward(self, batch: TensorDictBase, budgets=None) -> TensorDict:
        if batch.batch_dims < 1 or batch.batch_size.numel() == 0:
            raise ValueError(
                "batch must be a non-empty [*B, T] TensorDict, got batch_size "
                f"{list(batch.batch_size)}."
            )
        n_agents = batch.get((*self.group, "observation")).shape[batch.batch_dims]
        with torch.no_grad():
            self.loss.value_estimator(
                batch,
                params=self.loss.critic_network_params,
                target_params=self.loss.target_critic_network_params,
            )
        data = batch.reshape(-1)
        params = [p for p in self.loss.parameters() if p.requires_grad]
        stats, skipped = [], 0
        for _ in range(self.num_epochs):
            for idx in minibatch_indices(
                data.batch_size.numel(), self.num_minibatches, self.generator
            ):
                out = self.loss(data if idx is None else data[idx])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                grad_norm = guarded_step(self.optimizer, params, total, self.max_grad_norm)
                if grad_norm is None:
                    skipped += 1
                    continue
                out = out.detach()
                out.set("grad_norm", grad_norm)
                stats.append(out)
        mean = mean_diagnostics(stats) if stats else {}
        agent_keys = [
            "loss_objective",
            "loss_entropy",
            "entropy",
            "clip_fraction",
            "kl_approx",
            "ESS",
            "grad_norm",
        ]
        agents = {k: mean[k].expand(n_agents).clone() for k in agent_keys if k in mean}
        critic = {
            k: v
            for k, v in (
                ("loss_reward_critic", mean.get("loss_critic")),
                ("explained_variance_reward", mean.get("explained_variance")),
            )
            if v is not None
        }
        critic = {k: v.reshape(-1).mean() for k, v in critic.items()}
        return TensorDict(
            {
                "order": torch.arange(n_agents),
                "agents": TensorDict(agents, [n_agents]),
                "critic": TensorDict(critic, []),
                "skipped_steps": torch.tensor(skipped),
                "num_samples": torch.tensor(data.batch_size.numel()),
            },
            [],
        )
