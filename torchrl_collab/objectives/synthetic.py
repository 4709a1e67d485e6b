"""A synthetic collector batch in the team layout, for tests and benchmarks (no env needed)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

__all__ = ["synthetic_team_batch"]


def synthetic_team_batch(
    num_envs: int,
    steps: int,
    *,
    n_agents: int = 2,
    observation_dim: int = 5,
    state_dim: int = 6,
    termination_prob: float = 0.0,
    cost_prob: float = 0.1,
    seed: int = 0,
) -> TensorDict:
    """A ``[num_envs, steps]`` batch shaped like a TorchRL collector's on a team env.

    ``("agents", "observation")`` ``[B, T, n, obs]``, ``"state"`` and
    ``("next", "state")`` ``[B, T, state]`` (``("next", x)[t]`` is ``x[t + 1]``
    within an episode, as in a rollout), the team reward and cost
    broadcast per agent at ``("next", "agents", "reward" | "cost")``
    ``[B, T, n, 1]``, and ``("next", "done" | "terminated" | "truncated")``
    ``[B, T, 1]``: the last step is a time-limit truncation, other steps
    terminate with probability ``termination_prob``. Actions are left to the
    policy under test.

    Example:
        >>> synthetic_team_batch(3, 4, n_agents=3)["next", "agents", "cost"].shape
        torch.Size([3, 4, 3, 1])
    """
    g = torch.Generator().manual_seed(seed)
    B, T, n = num_envs, steps, n_agents
    terminated = torch.rand(B, T, 1, generator=g) < termination_prob
    done = terminated.clone()
    done[:, -1] = True
    # As a collector writes them: ("next", x)[t] is x[t + 1], except after an
    # episode end, where x[t + 1] is the first observation of the next episode.
    state = torch.randn(B, T + 1, state_dim, generator=g)
    obs = torch.randn(B, T + 1, n, observation_dim, generator=g)
    next_state, next_obs = state[:, 1:].clone(), obs[:, 1:].clone()
    ended = done[..., 0]
    next_state[ended] = torch.randn(int(ended.sum()), state_dim, generator=g)
    next_obs[ended] = torch.randn(int(ended.sum()), n, observation_dim, generator=g)
    return TensorDict(
        {
            ("agents", "observation"): obs[:, :T],
            "state": state[:, :T],
            ("next", "agents", "observation"): next_obs,
            ("next", "state"): next_state,
            ("next", "agents", "reward"): torch.randn(B, T, 1, 1, generator=g).expand(B, T, n, 1),
            ("next", "agents", "cost"): (torch.rand(B, T, 1, 1, generator=g) < cost_prob)
            .float()
            .expand(B, T, n, 1),
            ("next", "done"): done,
            ("next", "terminated"): terminated,
            ("next", "truncated"): done & ~terminated,
        },
        [B, T],
    )
