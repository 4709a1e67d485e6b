"""``Trainer``: the paper's training iteration, with the plumbing a real run needs.

One iteration (:meth:`Trainer.iteration`), as in the paper's Fig. 1:

1. collect ``num_envs x rollout_steps`` frames with the current policy;
2. estimate the team's ``J_R`` and ``J_C`` from the episodes that ended;
3. tell the allocator how the previous budget shares did,
   ``F = w1 J_R - w2 J_C``, and get new shares; budgets ``c_i = share_i * d``
   with ``d = u - J_C``;
4. run the update (sequential HAPPO with per-agent Lagrangian terms, MACPO,
   or a baseline), which also trains the critics.

Collection goes through TorchRL's ``Collector`` and its backends
(``--collector-backend``): ``direct`` steps the Trainer's own env in this process;
``process`` and ``ray`` step ``--num-collectors`` workers, each with its own
``mujoco.batch`` of ``num_envs / K`` envs and seed stream
(:class:`~torchrl_collab.training.builders.WorkerEnv`), in local processes or Ray
actors (``--ray-address``: a running cluster). The workers' batches are
concatenated along the env dimension, so every backend hands the update the same
``[num_envs, rollout_steps]`` batch with the same keys; the new weights reach the
workers through TorchRL's weight sync (``collector.update_policy_weights_``) after
each update.

Around it: the run directory with ``config.json``; TorchRL loggers (CSV by
default); a progress bar; an atomic checkpoint (networks, optimisers, multipliers,
value normalisers, allocator, RNG states, counters, history) every
``checkpoint_every_s`` seconds, after the last iteration and when the run fails, so
``--resume`` loses at most that long of a killed run (pickling the growing history
every iteration cost about 2 % of the gate recipe's wall-clock); a divergence guard that
rolls back to the last good state when an update leaves non-finite parameters
or diagnostics, and stops after repeated failures; and, at the end, the
evaluation (Table II row) and the figures.
"""

from __future__ import annotations

import copy
import json
import math
import os
import socket
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector

from torchrl_collab.allocation import BudgetAllocator
from torchrl_collab.threads import torch_threads
from torchrl_collab.training.adapters import (
    EPISODE_COST,
    EPISODE_REWARD,
    EnvAdapter,
    TransportEnvAdapter,
    default_adapter,
)
from torchrl_collab.training.config import TrainConfig
from torchrl_collab.training.diagnostics import flatten_diagnostics

#: The seed stream (a worker index no collector uses) of the env that imitation learns on.
IMITATION_STREAM = 1_000

CHECKPOINT = "checkpoint.pt"
#: The training history (one dict of scalars per logged iteration), written when a run ends.
HISTORY = "history.json"


class TrainingDiverged(RuntimeError):
    """Raised when updates keep producing non-finite values after rollbacks."""


class CollectorFailed(RuntimeError):
    """Raised when collection stops with an error (e.g. a worker died); names the worker(s) that
    died when the backend can tell, and the checkpoint that ``--resume`` continues from."""


#: Seconds to wait for a TCP answer from ``--ray-address`` before giving up.
RAY_CONNECT_TIMEOUT_S = 5.0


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
        worker_envs: for the ``process`` and ``ray`` backends, ``worker_envs(start_iteration)``
            returns one picklable env constructor per worker, each building ``num_envs /
            num_collectors`` envs. Defaults to
            :func:`~torchrl_collab.training.builders.build_worker_envs` (the config's
            transport env); required for any other env on those backends.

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
        worker_envs: Callable[[int], Sequence[Callable]] | None = None,
    ):
        self.config = config
        self.env, self.policy, self.update, self.allocator = env, policy, update, allocator
        self.max_rollbacks = max_rollbacks
        self.env_adapter = env_adapter if env_adapter is not None else default_adapter(env)
        if worker_envs is None and config.collector_backend != "direct":
            if not isinstance(self.env_adapter, TransportEnvAdapter):
                raise TypeError(
                    f"--collector-backend {config.collector_backend} builds one env per worker: "
                    "pass worker_envs=(start_iteration -> one env constructor per worker) for an "
                    "env other than the transport env."
                )
        self.worker_envs = worker_envs
        #: torch threads of the update: ``--num-threads``, or all torch has (0); collection
        #: runs torch on one (:mod:`torchrl_collab.threads`)
        self.update_threads = config.num_threads or torch.get_num_threads()
        self.collector = None  # the collector of the train() in progress
        self._collection_policy = None  # what the workers collect with (see _cpu_policy)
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
            if config.imitation_iterations:
                self.imitate()
        self._last_good = self._state()
        self._saved_at = time.perf_counter()
        self.logger = self._make_logger()

    # --------------------------------------------------------------- the loop
    def train(self):
        """Train until ``total_frames``, then evaluate and draw the figures."""
        cfg = self.config
        remaining = cfg.total_frames - self.frames
        if remaining > 0:
            self.collector = collector = self.make_collector(max(remaining, cfg.frames_per_batch))
            bar = _progress(cfg, self.frames, getattr(self.env_adapter, "label", None))
            failed = True
            try:
                batches = iter(collector)
                tick = time.perf_counter()
                while True:
                    sync_s = self.sync_weights()  # the workers collect with the current policy
                    # collecting, the cores are MuJoCo's; updating, torch's (threads.py)
                    with torch_threads(1):
                        batch = self.next_batch(batches)
                    if batch is None:
                        break
                    collected = time.perf_counter()
                    with torch_threads(self.update_threads):
                        row = self.iteration(batch)
                    now = time.perf_counter()
                    row.update(
                        time_collect_s=collected - tick - sync_s,
                        time_update_s=now - collected,
                        time_weight_sync_s=sync_s,
                    )
                    self.elapsed += now - tick
                    row["fps"] = batch.numel() / (now - tick)
                    tick = now
                    self._record(row)
                    if bar is not None:
                        bar.update(batch.numel())
                        bar.set_postfix_str(_postfix(row), refresh=False)
                    if self.frames >= cfg.total_frames:
                        break
                failed = False
            finally:
                if failed:  # the last good state, not what the failure left in the modules
                    self._checkpoint_quietly()
                self.collector = None
                try:
                    collector.shutdown()
                except Exception:
                    if not failed:
                        raise  # else the error that stopped the run is the one to see
                if bar is not None:
                    bar.close()
        return self.finish()

    # ------------------------------------------------------------ collection
    def make_collector(self, total_frames: int):
        """TorchRL's ``Collector`` on ``config.collector_backend``, ``total_frames`` in all.

        ``direct``: the Trainer's env and policy in this process (the policy on
        ``config.device``, the env on the CPU). ``process``: ``num_collectors``
        worker processes, synchronous, their batches concatenated along the env
        dimension. ``ray``: ``num_collectors`` Ray actors, each reserving
        ``max(1, num_threads)`` CPUs, synchronous; a local Ray instance, or the cluster at
        ``ray_address`` (checked to answer within :data:`RAY_CONNECT_TIMEOUT_S`).
        Workers collect with a CPU copy of the policy; their env constructors are
        ``worker_envs(start_iteration)`` with ``start_iteration`` the iteration the
        run is at (0, or the checkpoint's on ``--resume``).
        """
        cfg = self.config
        frames = dict(frames_per_batch=cfg.frames_per_batch, total_frames=total_frames)
        # the envs carry every transform they need (no recurrent policy to register)
        no_auto = dict(auto_register_policy_transforms=False)
        if cfg.collector_backend == "direct":
            device = torch.device(cfg.device)
            devices = {}
            if device.type != "cpu":
                devices = dict(policy_device=device, env_device="cpu", storing_device=device)
            return Collector(self.env, self.policy, **frames, **no_auto, **devices)
        make_envs = self.worker_envs
        if make_envs is None:
            from torchrl_collab.training.builders import build_worker_envs

            def make_envs(start_iteration):
                return build_worker_envs(cfg, start_iteration=start_iteration)

        env_fns = list(make_envs(self.iteration_count))
        if len(env_fns) != cfg.num_collectors:
            raise ValueError(
                f"worker_envs returned {len(env_fns)} env constructors for --num-collectors "
                f"{cfg.num_collectors}"
            )
        self._collection_policy = self._cpu_policy()
        if cfg.collector_backend == "process":
            from torchrl.weight_update import SharedMemWeightSyncScheme

            options = dict(
                # keep this process's torch threads (MultiCollector sets them to cores - K)
                num_threads=torch.get_num_threads(),
                # the workers' [m, T] batches concatenated along the envs: [num_envs, T]
                cat_results=0,
                use_buffers=True,
                # workers keep their own copy, refreshed by update_policy_weights_
                weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
                **no_auto,
            )
        else:
            from torchrl.weight_update import RayWeightSyncScheme

            init = dict(include_dashboard=False, log_to_driver=False)
            if cfg.ray_address:
                check_ray_address(cfg.ray_address)
                init["address"] = cfg.ray_address
            options = dict(
                ray_init_config=init,
                remote_configs=dict(num_cpus=max(1, cfg.num_threads), num_gpus=0),
                collector_kwargs=no_auto,  # the remote collectors' own arguments
                weight_sync_schemes={"policy": RayWeightSyncScheme()},
            )
        return Collector(
            env_fns,
            self._collection_policy,
            backend=cfg.collector_backend,
            num_collectors=cfg.num_collectors,
            sync=True,
            backend_options=options,
            policy_device="cpu",
            storing_device="cpu",
            **frames,
        )

    def _cpu_policy(self):
        """The policy the workers collect with: the policy itself on the CPU, else a CPU copy
        that :meth:`sync_weights` refreshes (only CPU tensors go through the weight sync)."""
        if torch.device(self.config.device).type == "cpu":
            return self.policy
        return copy.deepcopy(self.policy).to("cpu")

    def sync_weights(self) -> float:
        """Send the policy's weights to the workers through TorchRL's weight sync; seconds.

        With :meth:`make_collector` and :meth:`next_batch`, this is what :meth:`train`
        runs before each batch; public so that a loop of one's own (or
        ``benchmarks/collector_backends.py``) can drive collection a batch at a time.

        A worker process found dead first, or an error of the sync, is a :class:`CollectorFailed`
        (a dead process would otherwise leave the sync waiting for its acknowledgement)."""
        if self.config.collector_backend == "direct":
            return 0.0  # the collector steps the policy object itself
        start = time.perf_counter()
        if self.config.collector_backend == "process" and _dead_workers(self.collector, "process"):
            raise CollectorFailed(self._collector_failure(None))
        policy = self._collection_policy
        if policy is not self.policy:
            with torch.no_grad():
                TensorDict.from_module(self.policy).data.to("cpu").to_module(policy)
        try:
            self.collector.update_policy_weights_(policy)
        except Exception as err:
            raise CollectorFailed(self._collector_failure(err)) from err
        return time.perf_counter() - start

    def next_batch(self, batches) -> TensorDictBase | None:
        """The next batch in the direct backend's layout ``[num_envs, rollout_steps]`` on
        ``config.device``; ``None`` when the collector is done. A collection error becomes
        :class:`CollectorFailed`."""
        cfg = self.config
        try:
            batch = next(batches)
        except StopIteration:
            return None
        except Exception as err:
            raise CollectorFailed(self._collector_failure(err)) from err
        if batch.batch_dims == 3:  # ray: the workers' batches stacked, [K, m, T]
            batch = batch.reshape(cfg.num_envs, cfg.rollout_steps)
        if batch.names[-1] != "time":
            batch.refine_names(*[None] * (batch.batch_dims - 1), "time")
        if batch.device != torch.device(cfg.device):
            batch = batch.to(cfg.device)
        return batch

    def _collector_failure(self, err: Exception | None) -> str:
        cfg = self.config
        dead = _dead_workers(self.collector, cfg.collector_backend)
        if dead:
            who = "collector " + ", ".join(dead) + (" died" if len(dead) == 1 else " are down")
        else:
            who = "collection failed"
        cause = "" if err is None else f" ({type(err).__name__}: {err})"
        return (
            f"{who} (--collector-backend {cfg.collector_backend}, --num-collectors "
            f"{cfg.num_collectors}) before iteration {self.iteration_count + 1}{cause}. The last "
            f"checkpoint, {self.run_dir / CHECKPOINT}, holds iteration {self.iteration_count}; "
            f"continue with --resume {self.run_dir}"
        )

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
        return snapshot(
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
        self._saved_at = time.perf_counter()
        return path

    def imitate(self) -> list[dict]:
        """Distil the forest's scripted expert into the actors before reinforcement
        learning (:func:`~torchrl_collab.training.imitation.dagger`, ``imitation_iterations``
        rounds of one episode's steps limit, on an env of its own seed stream); its rounds go to
        ``imitation.json`` in the run directory and its wall-clock into the training time."""
        from torchrl_collab.experts import ForestPathExpert
        from torchrl_collab.training.builders import build_env, worker_seed
        from torchrl_collab.training.imitation import dagger

        cfg, start = self.config, time.perf_counter()
        env = build_env(cfg, seed=worker_seed(cfg.seed, IMITATION_STREAM))
        generator = torch.Generator().manual_seed(worker_seed(cfg.seed, IMITATION_STREAM))
        with torch_threads(self.update_threads):
            records = dagger(
                self.policy,
                env,
                ForestPathExpert(env),
                iterations=cfg.imitation_iterations,
                steps=env.base_env.max_steps,
                generator=generator,
            )
        env.close()
        self.elapsed += time.perf_counter() - start
        (self.run_dir / "imitation.json").write_text(json.dumps(records, indent=1))
        return records

    def initialise_from(self, path: str | Path) -> None:
        """Start from another run's networks and multipliers (fresh optimisers, counters
        and allocator), e.g. to fine-tune a planar-trained team on legs."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"--init-from: no such checkpoint {str(path)!r}")
        saved = torch.load(path, weights_only=False, map_location="cpu")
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
        # CPU tensors load into modules on any device (load_state_dict copies across devices)
        saved = torch.load(path, weights_only=False, map_location="cpu")
        state = saved["state"]
        self._restore(state)
        counters = state["counters"]
        self.iteration_count, self.frames = counters["iteration"], counters["frames"]
        self.elapsed, self.rollbacks = counters["elapsed"], counters["rollbacks"]
        self.history = list(saved["history"])
        self.env_adapter.set_rng_state(state["env_generator"])
        # every iteration steps each env rollout_steps times, on every backend
        self.env_adapter.resume_at(self.iteration_count * self.config.rollout_steps)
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
        due = time.perf_counter() - self._saved_at >= self.config.checkpoint_every_s
        if due or self.frames >= self.config.total_frames:
            self.save_checkpoint()

    def _checkpoint_quietly(self) -> None:
        """Checkpoint a failing run without hiding the error that stopped it."""
        try:
            self.save_checkpoint()
        except Exception as error:  # the run's own error is the one to raise
            warnings.warn(f"could not checkpoint the failed run: {error}", stacklevel=2)

    # ------------------------------------------------------------------- end
    def finish(self):
        """Evaluate the policy (the env adapter's evaluation: for a transport env the Table II
        row) and draw the run's figures; returns the evaluation result."""
        cfg = self.config
        # the evaluation steps CPU envs: the policy on the CPU (a copy if it trained elsewhere)
        policy = self.policy
        if torch.device(cfg.device).type != "cpu":
            policy = copy.deepcopy(self.policy).to("cpu")
        result = self.env_adapter.evaluate(policy, cfg)
        row = {}
        if result is not None:
            row = result.row() if hasattr(result, "row") else dict(result)
            if hasattr(result, "outcomes"):  # per trial, for intervals over seeds x trials
                row["outcomes"] = result.outcomes()
            (self.run_dir / "eval.json").write_text(json.dumps(row, indent=2) + "\n")
        summary = {
            **row,
            "method": cfg.method,
            "frames": self.frames,
            "train_time_s": round(self.elapsed, 1),
            "rollbacks": self.rollbacks,
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        # the curves without the checkpoint: a run's record (config, summary, history) is
        # JSON that can be kept and shared where checkpoints are not (comparison.export_record)
        (self.run_dir / HISTORY).write_text(json.dumps(self.history) + "\n")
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


def snapshot(tree):
    """A deep copy of nested dicts, lists and tuples of tensors: each tensor cloned, other
    leaves deep-copied. What ``copy.deepcopy`` returns (but for tensors shared between two
    entries, which come back as two copies), in about a quarter of its time on the Trainer's state
    (2.0 against 7.2 ms at the gate's defaults), which is taken after every iteration.

    >>> state = {"w": torch.zeros(2), "groups": [{"lr": 0.1}]}
    >>> copied = snapshot(state)
    >>> state["w"] += 1; state["groups"][0]["lr"] = 0.2
    >>> copied
    {'w': tensor([0., 0.]), 'groups': [{'lr': 0.1}]}
    """
    if isinstance(tree, torch.Tensor):
        return tree.detach().clone()
    if type(tree) in (dict, OrderedDict):  # state_dicts; subclasses fall to deepcopy
        copied = type(tree)((key, snapshot(value)) for key, value in tree.items())
        if hasattr(tree, "_metadata"):  # a module state_dict's versions, which loading reads
            copied._metadata = copy.deepcopy(tree._metadata)
        return copied
    if type(tree) in (list, tuple):
        return type(tree)(snapshot(value) for value in tree)
    return copy.deepcopy(tree)


def check_ray_address(address: str, *, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Raise ``ConnectionError`` unless something answers at ``address`` within ``timeout``.

    ``address`` is ``--ray-address``: ``host:port`` or ``ray://host:port``; ``'auto'`` (Ray
    finds a cluster started on this machine) is left to Ray, which fails at once when there
    is none. Without this check ``ray.init`` keeps retrying an unreachable address.

    Examples:
        >>> check_ray_address("127.0.0.1:1", timeout=1.0)
        Traceback (most recent call last):
        ...
        ConnectionError: --ray-address '127.0.0.1:1': nothing answers at 127.0.0.1:1 ...
    """
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(
            f"--ray-address must be host:port, ray://host:port or 'auto', got {address!r}"
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        raise ConnectionError(
            f"--ray-address {address!r}: nothing answers at {host}:{port} within {timeout:g} s "
            f"({err}). Start the cluster's head there (ray start --head --port {port}), or "
            "leave --ray-address empty to start a local Ray instance."
        ) from None


def _dead_workers(collector, backend: str) -> list[str]:
    """The collector's workers that are no longer alive, as ``"worker i (...)"``; empty if
    none, or if the backend cannot tell."""
    if collector is None:
        return []
    dead = []
    if backend == "process":
        for i, proc in enumerate(getattr(collector, "procs", ())):
            try:
                code = proc.exitcode
            except ValueError:  # closed: TorchRL stopped it after another worker failed
                dead.append(f"worker {i} (stopped)")
                continue
            if code is not None:
                how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                dead.append(f"worker {i} ({how})")
    elif backend == "ray":
        import ray

        for i, actor in enumerate(getattr(collector, "remote_collectors", ())):
            try:
                ray.get(actor.__ray_ready__.remote(), timeout=5.0)
            except Exception as err:
                dead.append(f"worker {i} ({type(err).__name__})")
    return dead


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


def _progress(config: TrainConfig, initial: int, env_label: str | None = None):
    if not config.progress:
        return None
    from tqdm import tqdm

    return tqdm(
        total=config.total_frames,
        initial=initial,
        unit="frames",
        dynamic_ncols=True,
        desc=f"{config.method} {env_label or config.scene}",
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
