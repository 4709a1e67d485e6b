"""``Trainer``: the paper's training iteration, with the plumbing a real run needs.

One iteration (:meth:`Trainer.iteration`), as in the paper's Fig. 1:

1. collect ``num_envs x rollout_steps`` frames with the current policy;
2. estimate the team's ``J_R`` and ``J_C`` from the episodes that ended;
3. tell the allocator how the previous budget shares did,
   ``F = w1 J_R - w2 J_C``, and get new shares; budgets ``c_i = share_i * d``
   with ``d = u - J_C``;
4. run the update (sequential HAPPO with per-agent Lagrangian terms, MACPO,
   or a baseline), which also trains the critics.

Around it: the run directory with ``config.json``; TorchRL loggers (CSV by
default); a progress bar; an atomic checkpoint after every iteration (networks,
optimisers, multipliers, value normalisers, allocator, RNG states, counters,
history) so ``--resume`` loses at most one iteration; a divergence guard that
rolls back to the last good state when an update leaves non-finite parameters
or diagnostics, and stops after repeated failures; and, at the end, the
evaluation (Table II row) and the figures.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
import warnings
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector

from torchrl_collab.allocation import BudgetAllocator
from torchrl_collab.training.adapters import (
    EPISODE_COST,
    EPISODE_REWARD,
    EnvAdapter,
    default_adapter,
)
from torchrl_collab.training.config import TrainConfig
from torchrl_collab.training.diagnostics import flatten_diagnostics

CHECKPOINT = "checkpoint.pt"


class TrainingDiverged(RuntimeError):
    """Raised when updates keep producing non-finite values after rollbacks."""


class Trainer:
    """Runs a recipe: collect, allocate budgets, update; log, checkpoint, evaluate, plot.

    Args:
        config: the run's :class:`TrainConfig`.
        env: the training env: a :func:`~torchrl_collab.envs.make_env` env, or any
            TorchRL env with an ``env_adapter``.
        policy: the module that acts (reads the env's tensordict, writes the
            actions and their log-probability).
        update: called as ``update(batch, budgets)``; returns diagnostics.

    Keyword Args:
        allocator: the budget allocator, or ``None`` for methods without budgets.
        max_rollbacks: consecutive divergent iterations tolerated before stopping.
        env_adapter: what the Trainer reads from the env (episode metrics, RNG state,
            evaluation, its figure), see :mod:`torchrl_collab.training.adapters`.
            Defaults to :class:`~torchrl_collab.training.TransportEnvAdapter` for a
            transport env; required for any other env.

    Examples:
        >>> import tempfile
        >>> from torchrl_collab.training import (TrainConfig, Trainer, build_allocator,
        ...                                      build_env, build_policy_and_update)
        >>> config = TrainConfig(num_envs=4, rollout_steps=10, total_frames=80, eval_trials=1,
        ...                      hidden=(16,), epochs=1, logger="none", progress=False,
        ...                      run_dir=tempfile.mkdtemp())
        >>> env = build_env(config)
        >>> policy, update = build_policy_and_update(config, env)
        >>> trainer = Trainer(config, env, policy, update,
        ...                   allocator=build_allocator(config, n_agents=2))
        >>> result = trainer.train()  # 2 iterations, then a 1-trial evaluation
        >>> [row["iteration"] for row in trainer.history], result.trials
        ([1, 2], 1)
    """

    def __init__(
        self,
        config: TrainConfig,
        env,
        policy,
        update,
        *,
        allocator: BudgetAllocator | None = None,
        max_rollbacks: int = 3,
        env_adapter: EnvAdapter | None = None,
    ):
        self.config = config
        self.env, self.policy, self.update, self.allocator = env, policy, update, allocator
        self.max_rollbacks = max_rollbacks
        self.env_adapter = env_adapter if env_adapter is not None else default_adapter(env)
        self.run_dir = Path(config.run_dir or f"runs/{config.method}_{config.scene}_s{config.seed}")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.iteration_count = 0
        self.frames = 0
        self.elapsed = 0.0
        self.history: list[dict] = []
        self.estimates = {"J_R": None, "J_C": None}
        self.last_shares: torch.Tensor | None = None
        self.rollbacks = 0
        self._consecutive_rollbacks = 0
        self._warned_cap = False
        if config.resume:
            self._load(self.run_dir / CHECKPOINT)
        else:
            if config.init_from:
                self.initialise_from(config.init_from)
            config.save(self.run_dir / "config.json")
        self._last_good = self._state()
        self.logger = self._make_logger()

    # --------------------------------------------------------------- the loop
    def train(self):
        """Train until ``total_frames``, then evaluate and draw the figures."""
        cfg = self.config
        remaining = cfg.total_frames - self.frames
        if remaining > 0:
            collector = Collector(
                self.env,
                self.policy,
                frames_per_batch=cfg.frames_per_batch,
                total_frames=max(remaining, cfg.frames_per_batch),
                auto_register_policy_transforms=False,
            )
            bar = _progress(cfg, self.frames)
            tick = time.perf_counter()
            try:
                for batch in collector:
                    collected = time.perf_counter()
                    row = self.iteration(batch)
                    now = time.perf_counter()
                    row.update(time_collect_s=collected - tick, time_update_s=now - collected)
                    self.elapsed += now - tick
                    row["fps"] = batch.numel() / (now - tick)
                    tick = now
                    self._record(row)
                    if bar is not None:
                        bar.update(batch.numel())
                        bar.set_postfix_str(_postfix(row), refresh=False)
                    if self.frames >= cfg.total_frames:
                        break
            finally:
                collector.shutdown()
                if bar is not None:
                    bar.close()
        return self.finish()

    def iteration(self, batch: TensorDictBase) -> dict:
        """One iteration of the paper's training strategy on a collected batch."""
        cfg = self.config
        episodes = self.episode_statistics(batch)
        J_R, J_C = self.estimates["J_R"], self.estimates["J_C"]
        budgets = None
        row = {}
        if self.allocator is not None:
            if self.last_shares is not None and J_R is not None:
                objective = float(self.allocator.objective(J_R, J_C))
                self.allocator.observe(self.last_shares, objective)
                row["allocator/objective"] = objective
            shares = self.allocator.propose()
            d = cfg.cost_limit - (J_C if J_C is not None else 0.0)
            budgets = self.allocator.budgets(d)
            self.last_shares = shares
            row["d"] = d
            row.update({f"share/{i}": float(s) for i, s in enumerate(shares)})
            row.update({f"budget/{i}": float(c) for i, c in enumerate(budgets)})
            row.update(
                {
                    f"allocator/{k}": v
                    for k, v in self.allocator.diagnostics().items()
                    if isinstance(v, (int, float))
                }
            )
        diagnostics = self.update(batch, budgets)
        flat = flatten_diagnostics(diagnostics)
        self._watch_multipliers(flat, row)
        self.frames += batch.numel()
        self.iteration_count += 1
        if self._healthy(flat):
            self._consecutive_rollbacks = 0
            self._last_good = self._state()
        else:
            self._rollback()
            row["rolled_back"] = 1.0
        row.update(flat)
        row.update(episodes)
        row.update(
            J_R=J_R if J_R is not None else math.nan,
            J_C=J_C if J_C is not None else math.nan,
            iteration=self.iteration_count,
            frames=self.frames,
            rollbacks=self.rollbacks,
        )
        return row

    def episode_statistics(self, batch: TensorDictBase) -> dict:
        """Means over the episodes that ended in ``batch``; updates the ``J_R``/``J_C`` estimates.

        The metrics are the env adapter's
        (:meth:`~torchrl_collab.training.EnvAdapter.episode_statistics`); ``J_R``
        and ``J_C`` are its ``"episode/reward"`` and ``"episode/cost"``, the mean
        undiscounted episode reward and cost (the estimate SafePO uses). When no
        episode ended in the batch the previous estimates are kept.
        """
        out = self.env_adapter.episode_statistics(batch)
        if EPISODE_REWARD in out:
            self.estimates = {"J_R": out[EPISODE_REWARD], "J_C": out[EPISODE_COST]}
        return out

    # ----------------------------------------------------------- reliability
    def _healthy(self, flat: dict) -> bool:
        for p in self._parameters():
            if not bool(torch.isfinite(p).all()):
                return False
        for name, value in flat.items():
            watched = "lagrange_multiplier" in name or "loss" in name
            if watched and not math.isfinite(value):
                return False
        return True

    def _watch_multipliers(self, flat: dict, row: dict) -> None:
        """Flag multipliers pinned at their cap: the constraint cannot be met at this budget."""
        cap = self.config.lagrangian_max
        pinned = [
            k
            for k, v in flat.items()
            if "lagrange_multiplier" in k and math.isfinite(v) and v >= cap * (1 - 1e-6)
        ]
        row["lambda_at_cap"] = float(len(pinned))
        if pinned and not self._warned_cap:
            self._warned_cap = True
            warnings.warn(
                f"Lagrange multipliers reached --lagrangian-max={cap} ({pinned}); the "
                "cost limit may be unreachable, or the multiplier step too large.",
                stacklevel=2,
            )

    def _parameters(self):
        yield from self.update.parameters()
        yield from self.update.buffers()

    def _rollback(self) -> None:
        self.rollbacks += 1
        self._consecutive_rollbacks += 1
        self._restore(self._last_good)
        if self._consecutive_rollbacks > self.max_rollbacks:
            self._write_log({"diverged": 1.0, "iteration": self.iteration_count})
            raise TrainingDiverged(
                f"{self._consecutive_rollbacks} consecutive updates left non-finite parameters, "
                f"losses or multipliers; rolled back to the last good state each time and stopped. "
                f"Last good checkpoint: {self.run_dir / CHECKPOINT}"
            )

    # ------------------------------------------------------------ checkpoints
    def _optimizers(self) -> dict[str, list]:
        found = {}
        for name in ("actor_optimizers", "critic_optimizers", "optimizer"):
            value = getattr(self.update, name, None)
            if value is not None:
                found[name] = value if isinstance(value, (list, tuple)) else [value]
        return found

    def _state(self) -> dict:
        """Everything needed to continue the run exactly (deep copies)."""
        gen = getattr(self.update, "generator", None)
        return copy.deepcopy(
            {
                "update": self.update.state_dict(),
                "optimizers": {
                    k: [o.state_dict() for o in v] for k, v in self._optimizers().items()
                },
                "update_generator": None if gen is None else gen.get_state(),
                "allocator": None if self.allocator is None else self.allocator.state_dict(),
                "last_shares": self.last_shares,
                "estimates": dict(self.estimates),
                "env_generator": self.env_adapter.rng_state(),
                "torch_rng": torch.get_rng_state(),
                "counters": {
                    "iteration": self.iteration_count,
                    "frames": self.frames,
                    "elapsed": self.elapsed,
                    "rollbacks": self.rollbacks,
                },
            }
        )

    def _restore(self, state: dict) -> None:
        self.update.load_state_dict(state["update"])
        for name, states in state["optimizers"].items():
            for optimizer, s in zip(self._optimizers()[name], states, strict=True):
                optimizer.load_state_dict(s)
        gen = getattr(self.update, "generator", None)
        if gen is not None and state["update_generator"] is not None:
            gen.set_state(state["update_generator"])
        if self.allocator is not None and state["allocator"] is not None:
            self.allocator.load_state_dict(state["allocator"])
        self.last_shares = state["last_shares"]
        self.estimates = dict(state["estimates"])

    def save_checkpoint(self) -> Path:
        """Write the checkpoint atomically (a crash mid-write leaves the previous one intact)."""
        path = self.run_dir / CHECKPOINT
        tmp = path.with_suffix(".tmp")
        torch.save(
            {"state": self._last_good, "history": self.history, "config": self.config.to_dict()},
            tmp,
        )
        os.replace(tmp, path)
        return path

    def initialise_from(self, path: str | Path) -> None:
        """Start from another run's networks and multipliers (fresh optimisers, counters
        and allocator), e.g. to fine-tune a planar-trained team on legs."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"--init-from: no such checkpoint {str(path)!r}")
        saved = torch.load(path, weights_only=False)
        method = saved.get("config", {}).get("method")
        if method is not None and method != self.config.method:
            raise ValueError(
                f"--init-from: {str(path)!r} is a {method!r} run; this recipe "
                f"trains {self.config.method!r}"
            )
        self.update.load_state_dict(saved["state"]["update"])

    def _load(self, path: Path) -> None:
        if not path.is_file():
            raise FileNotFoundError(f"--resume: no {CHECKPOINT} in {path.parent}")
        saved = torch.load(path, weights_only=False)
        state = saved["state"]
        self._restore(state)
        counters = state["counters"]
        self.iteration_count, self.frames = counters["iteration"], counters["frames"]
        self.elapsed, self.rollbacks = counters["elapsed"], counters["rollbacks"]
        self.history = list(saved["history"])
        self.env_adapter.set_rng_state(state["env_generator"])
        torch.set_rng_state(state["torch_rng"])

    # ---------------------------------------------------------------- logging
    def _make_logger(self):
        kind = self.config.logger
        if kind == "none":
            return None
        from torchrl.record.loggers import CSVLogger, TensorboardLogger, WandbLogger

        name = self.run_dir.name
        if kind == "csv":
            return CSVLogger(exp_name=name, log_dir=str(self.run_dir / "logs"))
        if kind == "tensorboard":
            return TensorboardLogger(exp_name=name, log_dir=str(self.run_dir / "logs"))
        return WandbLogger(exp_name=name, save_dir=str(self.run_dir / "logs"))

    def _write_log(self, row: dict) -> None:
        if self.logger is None:
            return
        step = int(row.get("frames", self.frames))
        for key, value in row.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.logger.log_scalar(key, float(value), step=step)

    def _record(self, row: dict) -> None:
        self.history.append({k: v for k, v in row.items() if isinstance(v, (int, float))})
        self._write_log(row)
        self.save_checkpoint()

    # ------------------------------------------------------------------- end
    def finish(self):
        """Evaluate the policy (the env adapter's evaluation: for a transport env the Table II
        row) and draw the run's figures; returns the evaluation result."""
        cfg = self.config
        result = self.env_adapter.evaluate(self.policy, cfg)
        row = {}
        if result is not None:
            row = result.row() if hasattr(result, "row") else dict(result)
            (self.run_dir / "eval.json").write_text(json.dumps(row, indent=2) + "\n")
        summary = {
            **row,
            "method": cfg.method,
            "frames": self.frames,
            "train_time_s": round(self.elapsed, 1),
            "rollbacks": self.rollbacks,
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        self.plot(result)
        return result

    def plot(self, result=None) -> None:
        try:
            from torchrl_collab import plotting
        except ImportError:  # pragma: no cover - matplotlib missing
            return
        try:
            import matplotlib  # noqa: F401
        except ImportError:  # pragma: no cover
            return
        rows = [r for r in self.history if "episode/reward" in r]
        if rows:
            curve = {
                "frames": [r["frames"] for r in rows],
                "reward": [r["episode/reward"] for r in rows],
                "cost": [r["episode/cost"] for r in rows],
            }
            plotting.plot_training_curves(
                {self.config.method: curve}, self.run_dir / "training_curves.png"
            )
        alloc = [r for r in self.history if "share/0" in r]
        if alloc:
            n = len([k for k in alloc[0] if k.startswith("share/")])
            history = {
                "frames": [r["frames"] for r in alloc],
                "shares": [[r[f"share/{i}"] for i in range(n)] for r in alloc],
            }
            if f"agents/lagrange_multiplier/{n - 1}" in alloc[0]:
                history["lambdas"] = [
                    [r[f"agents/lagrange_multiplier/{i}"] for i in range(n)] for r in alloc
                ]
            plotting.plot_allocation(history, self.run_dir / "allocation.png")
        if result is not None:
            self.env_adapter.plot_evaluation(result, self.run_dir / "trajectories.png")


def train_method(config: TrainConfig):
    """Build the env, policy, update and allocator of ``config.method`` and train them."""
    from torchrl_collab.training.builders import (
        build_allocator,
        build_env,
        build_policy_and_update,
    )

    env = build_env(config)
    policy, update = build_policy_and_update(config, env)
    allocator = build_allocator(config, env.base_env.n_agents)
    return Trainer(config, env, policy, update, allocator=allocator).train()


def _progress(config: TrainConfig, initial: int):
    if not config.progress:
        return None
    from tqdm import tqdm

    return tqdm(
        total=config.total_frames,
        initial=initial,
        unit="frames",
        dynamic_ncols=True,
        desc=f"{config.method} {config.scene}",
    )


def _postfix(row: dict) -> str:
    parts = [f"fps {row.get('fps', 0):.0f}"]
    if "episode/reward" in row:
        parts += [f"R {row['episode/reward']:.1f}", f"C {row['episode/cost']:.2f}"]
    if "episode/arrived" in row:
        parts.append(f"arrive {row['episode/arrived']:.2f}")
    lambdas = sorted(k for k in row if k.startswith("agents/lagrange_multiplier/"))
    if lambdas:
        parts.append("lambda " + "/".join(f"{row[k]:.2f}" for k in lambdas))
    budgets = sorted(k for k in row if k.startswith("budget/"))
    if budgets:
        parts.append("c " + "/".join(f"{row[k]:.2f}" for k in budgets))
    return " ".join(parts)
