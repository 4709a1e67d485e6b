"""What the :class:`~torchrl_collab.training.Trainer` needs from an env, behind one small class.

The Trainer collects from any TorchRL env with TorchRL's ``Collector``, and runs
any ``update(batch, budgets)``. Four questions depend on the env, and an
:class:`EnvAdapter` answers them:

- :meth:`EnvAdapter.episode_statistics`: the metrics of the episodes that ended
  in a batch, among them the team's mean episode reward and cost, which become
  the Trainer's ``J_R`` and ``J_C`` (so its budgets ``d = u - J_C``);
- :meth:`EnvAdapter.rng_state` / :meth:`EnvAdapter.set_rng_state`: the env's own
  random state, saved in every checkpoint so that ``--resume`` continues it;
- :meth:`EnvAdapter.evaluate`: the final evaluation of the trained policy;
- :meth:`EnvAdapter.plot_evaluation`: a figure of that evaluation.

:class:`TransportEnvAdapter` is the one for this library's transport envs (the
default of the Trainer); :class:`EpisodeSumsAdapter` fits an env that writes
running episode sums of the reward and the cost, e.g. a VMAS env with TorchRL's
``RewardSum`` (see ``examples/other_env.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase, unravel_key

__all__ = ["EnvAdapter", "EpisodeSumsAdapter", "TransportEnvAdapter", "default_adapter"]

#: The keys of :meth:`EnvAdapter.episode_statistics` that become ``J_R`` and ``J_C``.
EPISODE_REWARD, EPISODE_COST = "episode/reward", "episode/cost"


class EnvAdapter:
    """The env-specific part of a training run; subclass it for a new kind of env.

    Only :meth:`episode_statistics` must be written; the other methods default
    to "nothing to do" (no RNG of the env's own beyond torch's global one, which
    the Trainer checkpoints anyway; no evaluation; no figure). ``label`` names the
    env in the progress bar (``None``: the config's scene).
    """

    label: str | None = None

    def episode_statistics(self, batch: TensorDictBase) -> dict[str, float]:
        """Scalars for the log of a collected ``[*B, T]`` batch.

        Must hold ``"episode/reward"`` and ``"episode/cost"`` (the team's mean
        undiscounted reward and cost over the episodes that ended in ``batch``)
        whenever at least one episode ended, and neither when none did: the
        Trainer then keeps its previous ``J_R`` and ``J_C``.
        """
        raise NotImplementedError

    def rng_state(self) -> Any:
        """The env's own random state (``None``: it has none), saved with each checkpoint."""
        return None

    def set_rng_state(self, state: Any) -> None:
        """Restore what :meth:`rng_state` returned (on ``--resume``)."""
        if state is not None:
            raise ValueError(f"{type(self).__name__} has no RNG state to restore, got one.")

    def resume_at(self, steps_taken: int) -> None:
        """On ``--resume``: each env has run ``steps_taken`` control steps before (for the
        env's own schedules, such as a layout ramp). Default: nothing to do."""

    def evaluate(self, policy, config) -> Any:
        """The final evaluation of ``policy`` under the run's ``config``, or ``None``.

        The result is an object with a ``row()`` method returning a JSON-able dict
        (as :class:`~torchrl_collab.evaluation.EvaluationResult`) or such a dict;
        the Trainer saves it as ``eval.json`` and in ``summary.json``, with the result's
        per-trial ``outcomes()`` under ``"outcomes"`` when it has that method.
        """
        return None

    def plot_evaluation(self, result: Any, path: Path) -> None:
        """Draw ``result`` (from :meth:`evaluate`) into ``path``; by default, nothing."""


class TransportEnvAdapter(EnvAdapter):
    """The adapter of a :func:`~torchrl_collab.envs.make_env` env (a ``TransportEnv``).

    Episode metrics are read from ``("next", "episode")`` (the ``EpisodeMetrics``
    transform) at the steps where ``("next", "done")``; the per-step means of the
    reward and cost terms from ``("next", "reward_terms" | "cost_terms")``; and
    the contacts per team part, ``contacts/robot<i>`` and ``contacts/rod``: the
    mean number of that part's collision points in contact per env step (the
    counts of the contact atlas; with the paper's weight they add up to
    ``cost_terms/collision / 5``). The
    env's reset sampler is its RNG state; the evaluation is
    :func:`~torchrl_collab.evaluation.evaluate` on ``config.scene`` with the
    training team, ``config.eval_trials`` trials from ``config.evaluation_seed``,
    drawn as the payload paths.

    Example:
        >>> from torchrl_collab.envs import make_env
        >>> env = make_env("gate", num_envs=2, seed=0, max_steps=3, num_threads=1)
        >>> adapter = TransportEnvAdapter(env)
        >>> stats = adapter.episode_statistics(env.rollout(3, break_when_any_done=False))
        >>> stats["episodes"], sorted(k for k in stats if k.startswith("episode/"))[:3]
        (2.0, ['episode/arrived', 'episode/collided', 'episode/cost'])
    """

    def __init__(self, env):
        self.base_env = env.base_env if hasattr(env, "base_env") else env

    def episode_statistics(self, batch: TensorDictBase) -> dict[str, float]:
        done = batch.get(("next", "done")).squeeze(-1)
        count = int(done.sum())
        out = {"episodes": float(count)}
        for group in ("reward_terms", "cost_terms"):  # per-step means of each term
            terms = batch.get(("next", group), None)
            if terms is not None:
                out.update({f"{group}/{k}": v.float().mean().item() for k, v in terms.items()})
        out.update(contacts_per_part(batch))
        if count == 0:
            return out
        episode = batch.get(("next", "episode"))[done]
        for key in ("reward", "cost", "duration_s", "straightness"):
            out[f"episode/{key}"] = episode.get(key).float().mean().item()
        for key in ("arrived", "collided", "fell", "physics_failure"):
            out[f"episode/{key}"] = episode.get(key).float().mean().item()
        return out

    # TransportEnv keeps its reset sampler in _generator (this library's own env).
    def rng_state(self) -> torch.Tensor:
        return self.base_env._generator.get_state()

    def set_rng_state(self, state: torch.Tensor) -> None:
        self.base_env._generator.set_state(state)

    def resume_at(self, steps_taken: int) -> None:
        self.base_env.steps_taken = steps_taken  # the layout ramp's clock (LayoutRamp)

    def evaluate(self, policy, config):
        from torchrl_collab.evaluation import evaluate

        # the team the policy was trained with (e.g. three robots) and what it senses, on
        # the paper's fixed scene (also after training on its family), on unseen seeds
        return evaluate(
            policy,
            scene=config.scene,
            trials=config.eval_trials,
            seed=config.evaluation_seed,
            robot=config.robot,
            env_kwargs={
                "team": self.base_env.team,
                "range_rays": self.base_env.range_rays,
                "range_frame": self.base_env.range_frame,
                "waypoints": self.base_env.waypoints,
            },
        )

    def plot_evaluation(self, result, path: Path) -> None:
        from torchrl_collab import plotting

        plotting.plot_trajectories(result, path)


def contacts_per_part(batch: TensorDictBase) -> dict[str, float]:
    """``contacts/<part>``: the mean number of each team part's collision points in contact
    per step of a ``[*B, T]`` batch (parts named as in the contact atlas), or ``{}``
    if the batch has no ``("next", "agents", "collision")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> hit = torch.zeros(2, 3, 2, 4)
        >>> hit[0, 0, 1, :2] = 1  # robot 1: two points in one of the 6 steps
        >>> batch = TensorDict({("next", "agents", "collision"): hit,
        ...                     ("next", "payload", "collision"): torch.ones(2, 3, 1)}, [2, 3])
        >>> contacts_per_part(batch)
        {'contacts/robot0': 0.0, 'contacts/robot1': 0.3333333432674408, 'contacts/rod': 1.0}
    """
    from torchrl_collab.contact_atlas import part_names

    robots = batch.get(("next", "agents", "collision"), None)
    if robots is None:
        return {}
    dims = batch.batch_dims
    per_robot = (robots > 0).flatten(0, dims - 1).float().sum(-1).mean(0)  # [n]
    rods = batch.get(("next", "payload", "collision"), None)
    per_rod = torch.zeros(0) if rods is None else (rods > 0).flatten(0, dims - 1).float().mean(0)
    names = part_names(len(per_robot), len(per_rod))
    values = torch.cat([per_robot, per_rod]).tolist()
    return {f"contacts/{name}": value for name, value in zip(names, values, strict=True)}


class EpisodeSumsAdapter(EnvAdapter):
    """The adapter of an env that writes running episode sums of the reward and the cost.

    At the steps where ``("next", done_key)``, ``("next", reward_key)`` and
    ``("next", cost_key)`` must hold the sums over the episode that just ended,
    as TorchRL's ``RewardSum`` writes them. Per-agent entries
    (``[*B, T, n_agents, 1]``) must hold the team's value for every agent (a sum
    of a team reward broadcast to the agents); the first agent's is read.

    Args:
        reward_key, cost_key (NestedKey): the episode sums, under ``"next"``.

    Keyword Args:
        done_key (NestedKey): under ``"next"``. Defaults to ``"done"``.
        evaluate (callable, optional): ``evaluate(policy, config) -> dict``, the
            final evaluation; ``None``: none.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True], [False, False]]).unsqueeze(-1)
        >>> sums = torch.tensor([[1.0, 3.0], [0.5, 0.5]]).reshape(2, 2, 1, 1).expand(2, 2, 2, 1)
        >>> batch = TensorDict({("next", "done"): done, ("next", "agents", "R"): sums,
        ...                     ("next", "agents", "C"): 2 * sums}, [2, 2])
        >>> EpisodeSumsAdapter(("agents", "R"), ("agents", "C")).episode_statistics(batch)
        {'episodes': 1.0, 'episode/reward': 3.0, 'episode/cost': 6.0}
    """

    def __init__(
        self,
        reward_key: NestedKey,
        cost_key: NestedKey,
        *,
        done_key: NestedKey = "done",
        evaluate: Callable[[Any, Any], dict] | None = None,
    ):
        self.reward_key, self.cost_key = unravel_key(reward_key), unravel_key(cost_key)
        self.done_key = unravel_key(done_key)
        self._evaluate = evaluate

    def _next(self, key: NestedKey) -> NestedKey:
        return unravel_key(("next", key))

    def episode_statistics(self, batch: TensorDictBase) -> dict[str, float]:
        done = batch.get(self._next(self.done_key)).reshape(*batch.batch_size, -1).any(-1)
        count = int(done.sum())
        out = {"episodes": float(count)}
        if count == 0:
            return out
        for name, key in ((EPISODE_REWARD, self.reward_key), (EPISODE_COST, self.cost_key)):
            sums = batch.get(self._next(key))[done]  # [episodes, ...]: one team value each
            out[name] = sums.reshape(count, -1)[:, 0].float().mean().item()
        return out

    def evaluate(self, policy, config):
        return None if self._evaluate is None else self._evaluate(policy, config)


def default_adapter(env) -> EnvAdapter:
    """:class:`TransportEnvAdapter` for a transport env; a ``TypeError`` for any other."""
    from torchrl_collab.envs import TransportEnv

    base = env.base_env if hasattr(env, "base_env") else env
    if isinstance(base, TransportEnv):
        return TransportEnvAdapter(env)
    raise TypeError(
        f"the Trainer reads episode metrics through an EnvAdapter; {type(base).__name__} is not "
        "a TransportEnv, so pass env_adapter=EpisodeSumsAdapter(reward_key, cost_key) (an env "
        "with running episode sums, e.g. RewardSum) or a subclass of EnvAdapter."
    )
