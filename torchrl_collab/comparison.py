"""Comparisons over training seeds: run directories, per-trial outcomes, interval estimates.

A comparison (``recipes/compare.py``, ``benchmarks/split_sweep.py``) trains *arms* (the
methods, or one method under different allocators) on several training seeds, one run
directory per arm and seed, and aggregates what the runs' evaluations saved:

.. code-block:: text

    OUT/<arm>_s<seed>/config.json     the run's TrainConfig, written when it starts
                     /checkpoint.pt   every 30 s and at the end: a killed run resumes from it
                     /summary.json    when it is done: the Table II row, its per-trial
                                      "outcomes", "eval_seed", frames, train_time_s
                     /eval.json, logs/, training_curves.png, ...

A run with a ``summary.json`` is done and is never trained again; one with only a
checkpoint is resumed (:func:`run_one`). Tables are built from the directories that
exist (:func:`find_runs`), so the runs of one comparison can be trained by several
invocations, on several machines, and copied into one ``OUT``. Runs are only mixed when
their configs agree (:func:`config_differences`), except in the fields that say how a
run was executed (:data:`EXECUTION_FIELDS`) and those that define the arm.

**Estimates.** The outcomes of one arm form a matrix ``X[t, k]``: trial ``t`` of the
evaluation of training seed ``k`` (``T`` trials, ``K`` seeds; :func:`outcome_matrix`).
The point estimate of a metric pools all ``K T`` trials: ``collision % = 100
mean(collided)``, ``arrival % = 100 mean(arrived)``, ``time s = mean(time_s)``, and
``straightness = mean(straightness[arrived])``. Its 95 % interval is the stratified
bootstrap of Agarwal et al. (*Deep RL at the Edge of the Statistical Precipice*, NeurIPS
2021) as the ``rliable`` package implements it (``library.get_interval_estimates`` with
``task_bootstrap=True``, runs = trials, tasks = seeds): each resample draws ``K`` training
seeds with replacement and, within each, ``T`` trials with replacement, so the interval
holds both the seed-to-seed and the trial-to-trial variation; the interval is the
percentile interval of the metric over the resamples (:func:`interval_estimates`).

**Ours against a baseline.** :func:`probability_of_improvement` is rliable's
``P(X > Y)``: for each training seed ``k`` the Mann-Whitney probability that a trial of
``X`` scores higher than one of ``Y`` (ties counting one half), averaged over the seeds,
with rliable's interval over the trials. :func:`paired_difference` uses that trial ``t``
of seed ``k`` starts from the same initial state for both arms (the same evaluation
seed): TorchRL's ``paired_comparison`` of the ``K T`` pairs, the mean difference with a
bootstrap interval.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from torchrl_collab.training import CHECKPOINT, HISTORY, TrainConfig, train_method

__all__ = [
    "EXECUTION_FIELDS",
    "parse_script_args",
    "check_run_config",
    "check_same_experiment",
    "collect_runs",
    "export_record",
    "export_runs",
    "load_history",
    "load_run_config",
    "select_runs",
    "METRICS",
    "RunMismatch",
    "RunNotReady",
    "config_differences",
    "curve_band",
    "find_runs",
    "interval_estimates",
    "outcome_matrix",
    "paired_difference",
    "probability_of_improvement",
    "run_dir_name",
    "run_one",
]

SUMMARY = "summary.json"
#: The Table II metrics, as keys of a summary and of :func:`interval_estimates`.
METRICS = ("collision_rate", "arrival_rate", "straightness", "time_s")
#: Config fields that say how a run was executed, not what it trained: runs that differ
#: only in these are mixed into one table (two seeds trained on different machines).
EXECUTION_FIELDS = (
    "run_dir",
    "resume",
    "progress",
    "logger",
    "num_threads",
    "device",
    "collector_backend",
    "num_collectors",
    "ray_address",
    "checkpoint_every_s",
    "scene_defaults",
)
_RUN_DIR = re.compile(r"^(?P<arm>.+)_s(?P<seed>\d+)$")


class RunMismatch(ValueError):
    """A run directory whose config disagrees with the requested one (or with the other
    runs of the table); the message names the run and every field that differs."""


class RunNotReady(RuntimeError):
    """A run that has no evaluation yet and may not be trained (``--table-only``)."""


def run_dir_name(arm: str, seed: int) -> str:
    """The directory of ``arm`` on training seed ``seed``: ``<arm>_s<seed>``.

    Examples:
        >>> run_dir_name("safe_happo", 3)
        'safe_happo_s3'
    """
    return f"{arm}_s{seed}"


def config_differences(
    run: TrainConfig, requested: TrainConfig, *, ignore: Sequence[str] = EXECUTION_FIELDS
) -> dict[str, tuple]:
    """``{field: (run's value, requested value)}`` for every field that differs, leaving out
    ``ignore``.

    Examples:
        >>> config_differences(TrainConfig(total_frames=10), TrainConfig(total_frames=20))
        {'total_frames': (10, 20)}
        >>> config_differences(TrainConfig(num_threads=1), TrainConfig(num_threads=2))
        {}
    """
    a, b = run.to_dict(), requested.to_dict()
    return {k: (a[k], b.get(k)) for k in a if k not in ignore and a[k] != b.get(k)}


def _mismatch_message(where: str, diff: dict[str, tuple], *, against: str) -> str:
    fields = ", ".join(f"{k} (run: {a!r}, {against}: {b!r})" for k, (a, b) in diff.items())
    return f"{where}: its config.json differs from the {against} config in {fields}"


def check_run_config(run_dir: Path, requested: TrainConfig) -> None:
    """Raise :class:`RunMismatch` if ``run_dir/config.json`` exists and disagrees with
    ``requested`` outside :data:`EXECUTION_FIELDS`."""
    saved = Path(run_dir) / "config.json"
    if not saved.is_file():
        return
    diff = config_differences(TrainConfig.load(saved), requested)
    if diff:
        raise RunMismatch(
            _mismatch_message(str(run_dir), diff, against="requested")
            + ". Refusing to mix them into one table: give the run's flags, or another --out-dir."
        )


def run_one(config: TrainConfig, *, train: bool = True) -> dict:
    """The summary of the run in ``config.run_dir``: trained, resumed or reused.

    - ``summary.json`` exists: the run is done; reused as it is (evaluated again from its
      checkpoint first if it predates per-trial outcomes, see :func:`evaluate_run`);
    - only ``checkpoint.pt``: resumed (``--resume``) up to ``config.total_frames``, then
      evaluated;
    - nothing: trained from scratch.

    With ``train=False`` nothing is trained: a run whose checkpoint already holds all its
    frames is evaluated (the evaluation after training is what was missing), any other
    unfinished run raises :class:`RunNotReady`. A run whose ``config.json`` disagrees with
    ``config`` raises :class:`RunMismatch`.
    """
    run_dir = Path(config.run_dir)
    check_run_config(run_dir, config)
    summary = run_dir / SUMMARY
    if summary.is_file():
        data = json.loads(summary.read_text())
        if "outcomes" not in data:  # trained before the per-trial outcomes were saved
            data = evaluate_run(run_dir)
        return data
    checkpoint = run_dir / CHECKPOINT
    if checkpoint.is_file():
        if not train:
            frames = _checkpoint_frames(checkpoint)
            if frames < config.total_frames:
                raise RunNotReady(
                    f"{run_dir} has no evaluation yet: its checkpoint holds {frames} of "
                    f"{config.total_frames} frames. Train it (run without --table-only) "
                    "before building the table."
                )
        config = dataclasses.replace(config, resume=str(run_dir))
    elif not train:
        raise RunNotReady(
            f"{run_dir} has no evaluation yet and no checkpoint (it never finished an "
            "iteration). Train it (run without --table-only) before building the table."
        )
    train_method(config)
    return json.loads(summary.read_text())


def _checkpoint_frames(path: Path) -> int:
    saved = torch.load(path, weights_only=False, map_location="cpu")
    return int(saved["state"]["counters"]["frames"])


def evaluate_run(run_dir: str | Path) -> dict:
    """Evaluate the checkpoint of a finished run again (its config's trials and seed) and
    add the per-trial outcomes to its ``eval.json`` and ``summary.json``; returns the
    summary. For runs trained before the outcomes were saved: the evaluation is
    deterministic, so the aggregates it writes are the ones the run had."""
    from torchrl_collab.training import build_env, load_checkpoint_policy
    from torchrl_collab.training.adapters import TransportEnvAdapter

    run_dir = Path(run_dir)
    policy, config = load_checkpoint_policy(run_dir / CHECKPOINT)
    result = TransportEnvAdapter(build_env(config, num_envs=1)).evaluate(policy, config)
    row = {**result.row(), "outcomes": result.outcomes()}
    (run_dir / "eval.json").write_text(json.dumps(row, indent=2) + "\n")
    path = run_dir / SUMMARY
    summary = {**(json.loads(path.read_text()) if path.is_file() else {}), **row}
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def load_history(run_dir: str | Path) -> list[dict]:
    """A run's training history: its ``history.json`` (written when the run ends), else the
    one in its checkpoint; rows either way (a record's columns, :func:`compact_history`, are
    turned back into rows). The JSON is what lets a run's record (``config.json``,
    ``summary.json``, ``history.json``) stand in for the run in a table and its curves once
    the checkpoint is gone, e.g. kept under version control."""
    run_dir = Path(run_dir)
    if (run_dir / HISTORY).is_file():
        history = json.loads((run_dir / HISTORY).read_text())
        return _rows(history) if isinstance(history, dict) else history  # an exported record
    if not (run_dir / CHECKPOINT).is_file():
        raise RunNotReady(f"{run_dir} has neither {HISTORY} nor {CHECKPOINT}: no training curve")
    saved = torch.load(run_dir / CHECKPOINT, weights_only=False, map_location="cpu")
    return list(saved["history"])


#: What :func:`export_record` keeps of a run: enough for ``--table-only`` and the curves.
RECORD_FILES = ("config.json", SUMMARY, HISTORY, "eval.json")
#: The history a record keeps: these keys, and those that start with the ones ending in
#: ``/``: the curves, the multiplier, the allocation, the contacts, the timings (about 40
#: of the ~100 keys a safe-HAPPO iteration logs: the rest are per-update diagnostics).
RECORD_HISTORY_KEYS = (
    "iteration",
    "frames",
    "episodes",
    "episode/",
    "J_R",
    "J_C",
    "d",
    "share/",
    "budget/",
    "allocator/objective",
    "agents/lagrange_multiplier/",
    "agents/entropy/",
    "critic/explained_variance_reward",
    "critic/explained_variance_cost",
    "contacts/",
    "time_collect_s",
    "time_update_s",
    "rollbacks",
)


def _kept(key: str) -> bool:
    return any(key == k or (k.endswith("/") and key.startswith(k)) for k in RECORD_HISTORY_KEYS)


def compact_history(history: Sequence[Mapping]) -> dict[str, list]:
    """The kept keys of a history (:data:`RECORD_HISTORY_KEYS`) as columns, one value per
    row (``None`` where a row did not log the key or logged a non-finite value), floats to
    6 significant digits: about a twentieth of the rows' JSON, and strict JSON.
    :func:`load_history` reads it back as rows, without the ``None`` entries.

    Example:
        >>> compact_history([{"frames": 10, "J_C": 0.1234567, "agents/kl/0": 1.0},
        ...                  {"frames": 20, "J_C": float("nan")}])
        {'frames': [10, 20], 'J_C': [0.123457, None]}
    """
    keys = list(dict.fromkeys(k for row in history for k in row if _kept(k)))

    def value(row, key):
        v = row.get(key)
        if isinstance(v, float):
            return float(f"{v:.6g}") if math.isfinite(v) else None
        return v

    return {key: [value(row, key) for row in history] for key in keys}


def _rows(columns: Mapping[str, list]) -> list[dict]:
    length = max(map(len, columns.values()), default=0)
    return [
        {k: v[i] for k, v in columns.items() if i < len(v) and v[i] is not None}
        for i in range(length)
    ]


def export_record(run_dir: str | Path, dest: str | Path) -> Path:
    """Copy a done run's record to ``dest/<run name>``: its config, summary and evaluation
    as they are and its history compacted (:func:`compact_history`); no checkpoint.
    Returns that directory.

    Raises:
        RunNotReady: the run has no ``summary.json`` (it is not done), naming it.
    """
    run_dir = Path(run_dir)
    if not (run_dir / SUMMARY).is_file():
        raise RunNotReady(f"{run_dir} is not done (no {SUMMARY}): nothing to export")
    history = compact_history(load_history(run_dir))
    out = Path(dest) / run_dir.name
    out.mkdir(parents=True, exist_ok=True)
    for name in RECORD_FILES:
        if name != HISTORY and (run_dir / name).is_file():
            (out / name).write_bytes((run_dir / name).read_bytes())
    (out / HISTORY).write_text(json.dumps(history, separators=(",", ":")) + "\n")
    return out


def export_runs(
    results: Mapping[str, Mapping[int, Mapping]],
    dest: str | Path,
    *,
    table_dir: str | Path | None = None,
    table_files: Sequence[str] = (),
) -> int:
    """Export every run of ``results`` (``{arm: {seed: summary}}``, each summary naming its
    ``run_dir``) with :func:`export_record`, and copy the ``table_files`` found in
    ``table_dir`` beside them, so that the table can be rebuilt from ``dest`` alone.
    Returns the number of runs exported.
    """
    dest = Path(dest)
    count = 0
    for runs in results.values():
        for summary in runs.values():
            export_record(summary["run_dir"], dest)
            count += 1
    if table_dir is not None and Path(table_dir).resolve() != dest.resolve():
        for name in table_files:
            if (Path(table_dir) / name).is_file():
                (dest / name).write_bytes((Path(table_dir) / name).read_bytes())
    return count


def find_runs(out_dir: str | Path) -> dict[tuple[str, int], Path]:
    """The run directories under ``out_dir``: ``{(arm, seed): path}`` for every
    ``<arm>_s<seed>`` directory that holds a ``config.json``, sorted.

    Raises:
        FileNotFoundError: ``out_dir`` does not exist or holds no run, naming it.
    """
    out_dir = Path(out_dir)
    layout = "<arm>_s<seed>/config.json"
    if not out_dir.is_dir():
        raise FileNotFoundError(f"no runs found: {str(out_dir)!r} is not a directory")
    runs = {}
    for path in out_dir.iterdir():
        match = _RUN_DIR.match(path.name)
        if match and (path / "config.json").is_file():
            runs[(match["arm"], int(match["seed"]))] = path
    if not runs:
        raise FileNotFoundError(f"no runs found in {str(out_dir)!r} (expected {layout})")
    return dict(sorted(runs.items()))


def check_same_experiment(
    configs: Mapping[str, TrainConfig], *, arm_fields: Sequence[str] = ("method",)
) -> None:
    """Raise :class:`RunMismatch` unless every config agrees with the first outside
    :data:`EXECUTION_FIELDS`, ``seed`` and ``arm_fields`` (what differs between arms).

    ``configs`` maps a run's name (its directory) to its config."""
    items = list(configs.items())
    if not items:
        return
    first_name, first = items[0]
    ignore = (*EXECUTION_FIELDS, "seed", *arm_fields)
    for name, config in items[1:]:
        diff = config_differences(config, first, ignore=ignore)
        if diff:
            raise RunMismatch(
                _mismatch_message(name, diff, against=first_name)
                + ". Refusing to mix them into one table."
            )


def select_runs(
    found: Mapping[tuple[str, int], Path],
    arms: Sequence[str] | None,
    seeds: Sequence[int] | None,
) -> dict[tuple[str, int], Path]:
    """The runs of :func:`find_runs` for ``arms`` x ``seeds`` (``None``: every one found, in
    the order found). A requested run that is not there raises :class:`RunNotReady` naming
    it: a table never leaves a requested run out."""
    requested = arms is not None or seeds is not None
    arms = list(arms) if arms is not None else list(dict.fromkeys(a for a, _ in found))
    seeds = list(seeds) if seeds is not None else sorted({s for _, s in found})
    missing = [run_dir_name(a, s) for a in arms for s in seeds if (a, s) not in found]
    if requested and missing:
        raise RunNotReady(f"requested runs not found: {missing}")
    return {(a, s): found[(a, s)] for a in arms for s in seeds if (a, s) in found}


def collect_runs(
    configs: Mapping[tuple[str, int], TrainConfig],
    *,
    train: bool = True,
    arm_fields: Sequence[str] = ("method",),
    verbose: bool = True,
) -> dict[str, dict[int, dict]]:
    """``{arm: {seed: summary}}`` of the runs ``{(arm, seed): config}`` (``config.run_dir``
    each): all checked first (one experiment, :func:`check_same_experiment`; each run's
    saved config, :func:`check_run_config`), so a mismatch stops the comparison before
    anything trains; then :func:`run_one` each in turn. ``summary["run_dir"]`` is set."""
    check_same_experiment({c.run_dir: c for c in configs.values()}, arm_fields=arm_fields)
    for config in configs.values():
        check_run_config(Path(config.run_dir), config)
    results: dict[str, dict[int, dict]] = {}
    for (arm, seed), config in configs.items():
        summary = run_one(config, train=train)
        summary["run_dir"] = config.run_dir
        results.setdefault(arm, {})[seed] = summary
        if verbose:
            row = {k: summary.get(k) for k in (*METRICS, "trials", "frames", "train_time_s")}
            print(f"{arm} seed {seed}: {json.dumps(row)}", flush=True)
    return results


def load_run_config(run_dir: Path) -> TrainConfig:
    """The config a run was trained with, pointed at where the run is now (it may have been
    trained elsewhere and copied here)."""
    config = TrainConfig.load(Path(run_dir) / "config.json")
    return dataclasses.replace(config, run_dir=str(run_dir), resume="")


# ------------------------------------------------------------------- the estimates
def outcome_matrix(summaries: Sequence[Mapping], metric: str) -> np.ndarray:
    """``X[t, k]``: the per-trial score of ``metric`` in trial ``t`` of run ``k``.

    Scores: ``collision_rate`` 100 where the trial collided, else 0; ``arrival_rate`` 100
    where it arrived; ``time_s`` the trial's time; ``straightness`` the trial's where it
    arrived, ``nan`` elsewhere. So the mean (the nan-mean for straightness) over all
    entries is the metric pooled over the runs' trials.

    Examples:
        >>> runs = [{"outcomes": {"collided": [True, False], "arrived": [False, True],
        ...                       "straightness": [0.5, 0.9], "time_s": [35.0, 5.0]}}] * 2
        >>> outcome_matrix(runs, "arrival_rate").tolist()
        [[0.0, 0.0], [100.0, 100.0]]
        >>> outcome_matrix(runs, "straightness")[:, 0].tolist()
        [nan, 0.9]
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {list(METRICS)}, got {metric!r}")
    columns = []
    for k, summary in enumerate(summaries):
        outcomes = summary.get("outcomes")
        if outcomes is None:
            raise ValueError(f"run {k} has no per-trial 'outcomes' in its summary")
        arrived = np.asarray(outcomes["arrived"], dtype=bool)
        if metric == "collision_rate":
            column = 100.0 * np.asarray(outcomes["collided"], dtype=float)
        elif metric == "arrival_rate":
            column = 100.0 * arrived
        elif metric == "time_s":
            column = np.asarray(outcomes["time_s"], dtype=float)
        else:
            column = np.where(arrived, np.asarray(outcomes["straightness"], dtype=float), np.nan)
        columns.append(column)
    lengths = {len(c) for c in columns}
    if len(lengths) > 1:
        raise ValueError(f"the runs have different numbers of trials: {sorted(lengths)}")
    return np.stack(columns, axis=1)


def _aggregate(metric: str):
    """The aggregate of ``metric`` over an outcome matrix (a 1-element array, as rliable
    wants it)."""
    if metric == "straightness":

        def nan_mean(x):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # a resample with no arrival
                return np.array([np.nanmean(x)])

        return nan_mean
    return lambda x: np.array([np.mean(x)])


@contextlib.contextmanager
def _numpy_seed(seed: int):
    """rliable's ``StratifiedBootstrap.update_indices`` draws from NumPy's global RNG: seed it
    for a reproducible interval, and put the caller's state back afterwards."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError(
            'interval estimates need rliable: pip install -e ".[stats]" (or pip install rliable)'
        ) from err
    return library, metrics


def _finite(value) -> float | None:
    value = float(np.asarray(value).reshape(-1)[0])
    return value if math.isfinite(value) else None


def interval_estimates(
    matrices: Mapping[str, np.ndarray],
    metric: str,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, float | None]]:
    """Point estimate and stratified-bootstrap interval of ``metric`` for each arm.

    Args:
        matrices: ``{arm: X}``, ``X[t, k]`` from :func:`outcome_matrix` (trials x seeds),
            or any matrix of samples x seeds (e.g. the last training iterations' ``F``).
        metric: the name of what ``X`` holds; it picks the aggregate: the nan-mean for
            ``"straightness"``, the mean for anything else.

    Keyword Args:
        reps: bootstrap resamples.
        confidence: the interval's coverage.
        seed: seed of the resampling.

    Returns:
        ``{arm: {"estimate", "ci_low", "ci_high"}}`` (``None`` where undefined: no trial
        arrived, for straightness; a bound is ``None`` when some resample had no arrival).

    Examples:
        >>> import numpy as np
        >>> X = np.array([[0.0, 100.0], [100.0, 100.0]])  # seed 0: 1 of 2, seed 1: 2 of 2
        >>> out = interval_estimates({"ours": X}, "arrival_rate", reps=200)["ours"]
        >>> out["estimate"], 0.0 <= out["ci_low"] <= 75.0 <= out["ci_high"] <= 100.0
        (75.0, True)
    """
    library, _ = _rliable()
    func = _aggregate(metric)
    out = {}
    for arm, matrix in matrices.items():
        matrix = np.asarray(matrix, dtype=float)
        estimate = _finite(func(matrix))
        if estimate is None:
            out[arm] = {"estimate": None, "ci_low": None, "ci_high": None}
            continue
        with _numpy_seed(seed), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            _, intervals = library.get_interval_estimates(
                {arm: matrix},
                func,
                task_bootstrap=True,
                reps=reps,
                confidence_interval_size=confidence,
            )
        low, high = np.asarray(intervals[arm], dtype=float).reshape(2, -1)[:, 0]
        out[arm] = {"estimate": estimate, "ci_low": _finite(low), "ci_high": _finite(high)}
    return out


def probability_of_improvement(
    first: np.ndarray,
    second: np.ndarray,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, float | None]:
    """rliable's probability of improvement of ``first`` over ``second`` and its interval.

    ``first[t, k]`` and ``second[t, k]`` are the scores of the two arms (higher is better)
    in trial ``t`` of training seed ``k``, the same seeds in the same columns.
    ``P(first > second) = mean_k P(first_k > second_k)``, ``P(first_k > second_k)`` the
    Mann-Whitney probability that a trial of ``first`` on seed ``k`` scores higher than one
    of ``second`` on seed ``k``, ties counting one half; the interval resamples the trials
    of each seed and arm (rliable's ``StratifiedIndependentBootstrap``).

    Examples:
        >>> import numpy as np
        >>> always, never = np.ones((4, 2)), np.zeros((4, 2))
        >>> probability_of_improvement(always, never, reps=50)["estimate"]
        1.0
        >>> probability_of_improvement(always, always, reps=50)["estimate"]
        0.5
    """
    library, metrics = _rliable()
    first, second = np.asarray(first, dtype=float), np.asarray(second, dtype=float)
    if first.shape[1] != second.shape[1]:
        raise ValueError(
            f"first and second must hold the same seeds (columns), got {first.shape[1]} "
            f"and {second.shape[1]}"
        )
    with _numpy_seed(seed):
        estimates, intervals = library.get_interval_estimates(
            {"pair": [first, second]},
            metrics.probability_of_improvement,
            reps=reps,
            confidence_interval_size=confidence,
        )
    low, high = np.asarray(intervals["pair"], dtype=float).reshape(2, -1)[:, 0]
    return {
        "estimate": _finite(estimates["pair"]),
        "ci_low": _finite(low),
        "ci_high": _finite(high),
    }


def paired_difference(
    first: np.ndarray,
    second: np.ndarray,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, float]:
    """The mean of ``first - second`` over paired trials, with TorchRL's bootstrap interval.

    ``first[t, k]`` and ``second[t, k]`` must come from the same initial state (trial ``t``
    of evaluations with the same seed, as the two arms' runs of training seed ``k`` are
    evaluated). TorchRL's ``paired_comparison`` resamples the ``T K`` pairs; its
    ``probability_of_improvement`` is the fraction of pairs where ``first`` is higher,
    ties counting one half.

    Examples:
        >>> import numpy as np
        >>> out = paired_difference(np.array([[100.0], [100.0]]), np.array([[100.0], [0.0]]))
        >>> out["estimate"], out["probability_of_improvement"]
        (50.0, 0.75)
    """
    from torchrl.collectors import paired_comparison

    result = paired_comparison(
        torch.as_tensor(np.asarray(first, dtype=float)).flatten(),
        torch.as_tensor(np.asarray(second, dtype=float)).flatten(),
        statistic="mean",
        confidence=confidence,
        num_resamples=reps,
        generator=torch.Generator().manual_seed(seed),
    )
    return {k: float(v) for k, v in result.items()}


def curve_band(
    histories: Sequence[Sequence[Mapping]],
    key: str,
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, list[float]]:
    """The mean over seeds of a logged quantity at each iteration, with a bootstrap band.

    ``histories`` holds one training history per seed (the checkpoint's rows). The runs
    are aligned by frames (the same config gives every seed the same schedule): the
    curve has a point at every frame count at which *every* seed logged ``key`` (an
    iteration in which no episode ended logs no episode reward). There, the band is
    TorchRL's ``bootstrap_estimate`` of the mean of the ``K`` seeds' values (percentile
    interval; with one seed it is the curve itself).

    Returns:
        ``{"frames", "mean", "low", "high"}`` (lists; empty if no frame count is common).

    Examples:
        >>> rows = lambda values: [{"frames": 10 * (i + 1), "r": v} for i, v in enumerate(values)]
        >>> band = curve_band([rows([1.0, 2.0]), rows([3.0, 4.0, 5.0])], "r", reps=100)
        >>> band["frames"], band["mean"]
        ([10, 20], [2.0, 3.0])
        >>> late = [{"frames": 10}, {"frames": 20, "r": 6.0}]  # no episode ended at first
        >>> curve_band([rows([1.0, 2.0]), late], "r", reps=100)["mean"]
        [4.0]
    """
    from torchrl.collectors import bootstrap_estimate

    logged = [{row["frames"]: row[key] for row in history if key in row} for history in histories]
    common = sorted(set.intersection(*(set(v) for v in logged))) if logged else []
    if not common:
        return {"frames": [], "mean": [], "low": [], "high": []}
    values = torch.tensor(
        [[run[f] for run in logged] for f in common], dtype=torch.float64
    )  # [iterations, seeds]
    band = bootstrap_estimate(
        values,
        dim=-1,
        statistic="mean",
        confidence=confidence,
        num_resamples=reps,
        generator=torch.Generator().manual_seed(seed),
    )
    return {
        "frames": common,
        "mean": band["estimate"].tolist(),
        "low": band["ci_low"].tolist(),
        "high": band["ci_high"].tolist(),
    }


def format_interval(value: Mapping | None, digits: int = 1) -> str:
    """``"estimate [low, high]"``, ``"-"`` for an undefined estimate, ``?`` for an
    undefined bound.

    Examples:
        >>> format_interval({"estimate": 97.5, "ci_low": 95.0, "ci_high": 99.25})
        '97.5 [95.0, 99.2]'
        >>> format_interval({"estimate": None, "ci_low": None, "ci_high": None}, 2)
        '-'
    """
    if value is None or value.get("estimate") is None:
        return "-"

    def number(v):
        return "?" if v is None else f"{v:.{digits}f}"

    return f"{number(value['estimate'])} [{number(value['ci_low'])}, {number(value['ci_high'])}]"


def parse_script_args(parser, argv, *, description: str, check_args):
    """Split ``argv`` into the script's own flags and the training flags every run shares.

    ``--help`` prints both sets (the second through :func:`parse_config`, which exits);
    ``check_args(parser, ours, rest)`` then validates them. Returns ``(ours, rest,
    out_dir)``; ``out_dir`` is created unless ``--table-only`` (which trains nothing).
    """
    from torchrl_collab.training import TrainConfig, parse_config

    ours, rest = parser.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        parser.print_help()
        print("\nTraining flags shared by every run:")
        parse_config(rest, description=description, defaults=TrainConfig())
    check_args(parser, ours, rest)
    out_dir = Path(ours.out_dir)
    if not ours.table_only:
        out_dir.mkdir(parents=True, exist_ok=True)
    return ours, rest, out_dir
