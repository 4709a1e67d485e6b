"""Evaluation in the paper's terms (Table II): collision %, arrival %, straightness, time.

Every trial is one episode of its own env, all ``trials`` run side by side in one
batched env from random initial positions, with the policy's deterministic
action (its mean). Definitions, following Section V-C of the paper:

- ``collision_rate``: % of trials in which any collision point (robot or
  payload) touched an obstacle.
- ``arrival_rate``: % of trials that reached the destination within the
  horizon *without* colliding (the paper's success rate: its collision and
  arrival columns add up to at most 100).
- ``straightness``: payload displacement along the start-to-destination
  direction / payload path length, averaged over the successful trials
  (``nan`` when none succeeded, printed as ``-`` as in the paper).
- ``time_s``: seconds to reach the destination, the full horizon (35 s) for a
  trial that does not reach it, averaged over all trials.
- ``fell_rate`` (legged teams): % of trials that ended because a robot fell; such
  a trial does not arrive.
- ``opposing_rate``: % of the trials' control steps (each up to its episode's end) in
  which the robots' commands along the link had opposite signs, the paper's ``c_m``
  indicator (:class:`~torchrl_collab.envs.transforms.OpposingCommandCost`, counted
  whatever weight training gave it), so a policy trained without ``c_m`` shows whether
  its robots fight along the payload.

Per trial (:meth:`EvaluationResult.outcomes`, saved in the JSON row under
``"outcomes"`` by :meth:`EvaluationResult.save` and by the recipes' ``summary.json``):
``collided``, ``arrived`` (the success above), ``straightness`` (of every trial, arrived
or not: the aggregate above averages it over the arrived ones) and ``time_s``, one
entry per trial in trial order. Trial ``i`` of two evaluations with the same ``seed``
starts from the same initial state, so two policies can be compared pair by pair.

With ``contacts=True`` the result also holds the contact atlas
(:class:`~torchrl_collab.contact_atlas.ContactAtlas`): every collision of every
trial, by team part, obstacle, place and step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.contact_atlas import ContactAtlas
from torchrl_collab.envs import make_env
from torchrl_collab.envs.scenes import ObstacleGeometry, TransportScene
from torchrl_collab.envs.transforms import OpposingCommandCost


@dataclass
class EvaluationResult:
    """Table II figures of one evaluation, plus what each trial did.

    ``payload_paths`` is ``[trials, steps + 1, 2]`` (positions after the end of a
    trial repeat its last one), ``robot_paths`` ``[trials, steps + 1, n, 2]``,
    ``obstacle_layout`` the movable obstacles of each trial (``None`` if the
    scene has none), ``obstacles`` every obstacle as each trial simulated it,
    ``contacts`` the contact atlas (``None`` unless ``evaluate(..., contacts=True)``),
    ``scene_spec`` the scene itself (a variant or a family, not only a name),
    ``seed`` the seed of the initial positions, ``closest_approach`` ``[trials]`` each
    trial's smallest clearance of the team (robots' footprints and the payload) to an
    obstacle over its episode, start included, in m (negative: overlapping; ``None``
    unless ``evaluate(..., clearance=True)``).
    """

    scene: str
    trials: int
    collision_rate: float
    arrival_rate: float
    straightness: float
    time_s: float
    reached_rate: float
    collided: torch.Tensor = field(repr=False)
    arrived: torch.Tensor = field(repr=False)
    trial_straightness: torch.Tensor = field(repr=False)
    trial_time_s: torch.Tensor = field(repr=False)
    payload_paths: torch.Tensor = field(repr=False)
    robot_paths: torch.Tensor = field(repr=False)
    obstacle_layout: torch.Tensor | None = field(default=None, repr=False)
    fell_rate: float = 0.0
    robot: str = "planar"
    obstacles: ObstacleGeometry | None = field(default=None, repr=False)
    contacts: ContactAtlas | None = field(default=None, repr=False)
    scene_spec: TransportScene | None = field(default=None, repr=False)
    seed: int | None = None
    closest_approach: torch.Tensor | None = field(default=None, repr=False)
    opposing_rate: float = float("nan")
    trial_opposing: torch.Tensor | None = field(default=None, repr=False)

    def row(self) -> dict:
        """The JSON row: ``collision_rate``, ``arrival_rate``, ``straightness``, ``time_s``,
        ``trials``, ``scene``, ``robot``, ``fell_rate``, ``opposing_rate`` (and
        ``reached_rate``: arrivals, collided or not), and ``eval_seed``, the seed of the
        initial positions; with the closest approaches measured, also their
        :meth:`approach_summary` under ``closest_approach``."""
        keys = (
            "collision_rate",
            "arrival_rate",
            "straightness",
            "time_s",
            "reached_rate",
            "fell_rate",
            "opposing_rate",
            "trials",
            "scene",
            "robot",
        )
        row = {
            k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in asdict(self).items()
            if k in keys
        }
        row["eval_seed"] = self.seed
        if self.closest_approach is not None:
            row["closest_approach"] = self.approach_summary()
        return row

    def approach_summary(self) -> dict[str, float | int]:
        """Quantiles of :attr:`closest_approach` (m, 4 decimals: ``min_m``, ``q01_m``,
        ``q05_m``, ``median_m``, by ``torch.quantile``'s linear interpolation) and the trials
        that came closer than 5 and 10 cm (``trials_under_5cm``, ``trials_under_10cm``).

        Examples:
            >>> import torch
            >>> result = EvaluationResult(
            ...     "gate", 4, 0.0, 100.0, 0.9, 5.0, 100.0,
            ...     collided=torch.zeros(4, dtype=torch.bool), arrived=torch.ones(4, dtype=torch.bool),
            ...     trial_straightness=torch.ones(4), trial_time_s=torch.ones(4),
            ...     payload_paths=torch.zeros(4, 1, 2), robot_paths=torch.zeros(4, 1, 2, 2),
            ...     closest_approach=torch.tensor([0.04, 0.3, 0.2, 0.08]))
            >>> summary = result.approach_summary()
            >>> summary["min_m"], summary["median_m"], summary["trials_under_10cm"]
            (0.04, 0.14, 2)
        """
        if self.closest_approach is None:
            raise ValueError("no closest approaches: evaluate(..., clearance=True) measures them")
        closest = self.closest_approach.double()
        q = torch.quantile(closest, torch.tensor([0.0, 0.01, 0.05, 0.5], dtype=torch.float64))
        names = ("min_m", "q01_m", "q05_m", "median_m")
        summary: dict[str, float | int] = {
            k: round(v, 4) for k, v in zip(names, q.tolist(), strict=True)
        }
        summary["trials_under_5cm"] = int((closest < 0.05).sum())
        summary["trials_under_10cm"] = int((closest < 0.1).sum())
        return summary

    def outcomes(self) -> dict[str, list]:
        """What each trial did, as JSON lists in trial order: ``collided`` and ``arrived``
        (bools; ``arrived`` is the success of :attr:`arrival_rate`), ``straightness`` and
        ``time_s`` (floats, 4 decimals; ``straightness`` of every trial, arrived or not), and
        where measured ``opposing_share`` (the share of the trial's steps with ``c_m``'s
        indicator up, as :attr:`opposing_rate` counts them) and ``closest_approach_m``.

        The aggregates follow from them: ``collision_rate = 100 mean(collided)``,
        ``arrival_rate = 100 mean(arrived)``, ``time_s = mean(time_s)`` and
        ``straightness = mean(straightness[arrived])``.

        Examples:
            >>> import torch
            >>> result = EvaluationResult(
            ...     "gate", 2, 50.0, 50.0, 0.9, 20.0, 50.0,
            ...     collided=torch.tensor([True, False]), arrived=torch.tensor([False, True]),
            ...     trial_straightness=torch.tensor([0.5, 0.9]),
            ...     trial_time_s=torch.tensor([35.0, 5.0]),
            ...     payload_paths=torch.zeros(2, 1, 2), robot_paths=torch.zeros(2, 1, 2, 2))
            >>> out = result.outcomes()
            >>> out["collided"], out["arrived"]
            ([True, False], [False, True])
            >>> out["straightness"], out["time_s"]
            ([0.5, 0.9], [35.0, 5.0])
        """

        def rounded(values: torch.Tensor) -> list[float]:
            return values.double().round(decimals=4).tolist()  # one batched conversion

        out = {
            "collided": self.collided.bool().tolist(),
            "arrived": self.arrived.bool().tolist(),
            "straightness": rounded(self.trial_straightness),
            "time_s": rounded(self.trial_time_s),
        }
        if self.trial_opposing is not None:
            out["opposing_share"] = rounded(self.trial_opposing)
        if self.closest_approach is not None:
            out["closest_approach_m"] = rounded(self.closest_approach)
        return out

    def markdown(self, method: str = "") -> str:
        """One Table II row: ``| method | collision % | arrival % | straightness | time s |``,
        with a ``fell %`` column before the time on a legged team."""
        straight = "-" if math.isnan(self.straightness) else f"{self.straightness:.2f}"
        fell = "" if self.robot == "planar" else f" {self.fell_rate:.1f} |"
        return (
            f"| {method} | {self.collision_rate:.1f} | {self.arrival_rate:.1f} | "
            f"{straight} |{fell} {self.time_s:.1f} |"
        )

    def header(self) -> str:
        """The markdown header and rule that :meth:`markdown` rows go under."""
        fell = "" if self.robot == "planar" else " fell % |"
        columns = f"| method | collision % | arrival % | straightness |{fell} time s |"
        return columns + "\n" + "|---" * (columns.count("|") - 1) + "|"

    def save(self, path: str | Path) -> None:
        """Write :meth:`row` with the per-trial :meth:`outcomes` under ``"outcomes"``."""
        row = {**self.row(), "outcomes": self.outcomes()}
        Path(path).write_text(json.dumps(row, indent=2) + "\n")


def evaluate(
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    *,
    scene: str = "gate",
    trials: int = 30,
    seed: int = 0,
    robot: str = "planar",
    env_kwargs: dict | None = None,
    contacts: bool = False,
    clearance: bool = False,
    make_policy: Callable | None = None,
) -> EvaluationResult:
    """Run ``trials`` episodes of ``policy`` (deterministic) and compute the Table II row.

    Args:
        policy: reads an env tensordict and writes ``("agents", "action")``
            (a TorchRL actor: exploration is set to deterministic).

    Keyword Args:
        scene: scene name (or a ``TransportScene``).
        trials: number of trials (>= 1).
        seed: seed of the initial positions (and layouts); use seeds that
            training never used.
        robot: the team to evaluate on (``"planar"`` or ``"go2"``); a policy
            trained on one can be evaluated on the other (sim-to-sim).
        env_kwargs: extra arguments of :func:`~torchrl_collab.envs.make_env`
            (for instance ``team``), which must match what the policy was
            trained on.
        contacts: also record the contact atlas (``result.contacts``).
        make_policy: instead of ``policy`` (then ``None``), a function of the evaluation's
            env that returns the policy: for a scripted one that reads the env itself, e.g.
            :class:`~torchrl_collab.experts.ForestPathExpert`.
        clearance: also measure each trial's closest approach to an obstacle
            (``result.closest_approach``; clearances above the env's ``clearance_cutoff``,
            1 m by default, read as the cutoff).

    Examples:
        >>> import torch
        >>> from torchrl_collab.evaluation import evaluate
        >>> def still(td):  # a policy that never moves
        ...     return td.set(("agents", "action"), torch.zeros(*td.batch_size, 2, 3))
        >>> result = evaluate(still, trials=4, seed=0)
        >>> result.arrival_rate, result.collision_rate, result.time_s
        (0.0, 0.0, 35.0)
    """
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ValueError(f"trials must be an integer >= 1, got {trials!r}")
    env_kwargs = dict(env_kwargs or {})
    if contacts:
        env_kwargs["contact_positions"] = True
    if clearance:
        env_kwargs["clearance"] = True
    if (policy is None) == (make_policy is None):
        raise ValueError("evaluate: give a policy or make_policy, not both or neither")
    env = make_env(scene, num_envs=trials, seed=seed, robot=robot, **env_kwargs)
    if make_policy is not None:
        policy = make_policy(env)
    base = env.base_env
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        start_payload = td["payload", "position"].clone()
        start_robots = td["agents", "position"].clone()
        layout = base.obstacle_layout
        obstacles = base.obstacle_geometry
        rollout = env.rollout(
            base.max_steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False
        )
    nxt = rollout["next"]
    done = nxt["done"].squeeze(-1)  # [trials, steps]
    # the first episode of each trial ends at its first done (every trial ends by truncation)
    first = done.float().argmax(-1)
    ids = torch.arange(trials)
    episode = nxt["episode"][ids, first]
    collided = episode["collided"].squeeze(-1)
    reached = episode["arrived"].squeeze(-1)
    fell = episode["fell"].squeeze(-1)
    success = reached & ~collided
    straightness = episode["straightness"].squeeze(-1)
    time_s = episode["duration_s"].squeeze(-1)
    steps = torch.arange(done.shape[1])
    after_end = steps[None, :] > first[:, None]
    # c_m's indicator (weight 1, whatever the env's) at every step of each trial's first episode
    opposing = OpposingCommandCost(1.0).term(rollout, nxt).squeeze(-1) > 0
    opposing = opposing.masked_fill(after_end, False).sum(-1)  # [trials]: steps with c_m

    closest = None
    if clearance:  # the start's clearance, then each step's up to the episode's end

        def team_clearance(t):
            return torch.minimum(
                t["agents", "clearance"].squeeze(-1).amin(-1), t["payload", "clearance"][..., 0]
            )

        during = team_clearance(nxt).masked_fill(steps[None, :] > first[:, None], math.inf)
        closest = torch.minimum(team_clearance(td), during.amin(-1))

    def paths(start, moved):
        moved = moved.clone()
        last = moved[ids, first]
        moved[after_end] = last.repeat_interleave((after_end).sum(-1), dim=0)
        return torch.cat([start[:, None], moved], 1)

    return EvaluationResult(
        scene=base.scene.name,
        trials=trials,
        collision_rate=100.0 * collided.float().mean().item(),
        arrival_rate=100.0 * success.float().mean().item(),
        straightness=straightness[success].mean().item() if success.any() else float("nan"),
        time_s=time_s.mean().item(),
        reached_rate=100.0 * reached.float().mean().item(),
        fell_rate=100.0 * fell.float().mean().item(),
        opposing_rate=100.0 * (opposing.sum() / (first + 1).sum()).item(),
        trial_opposing=opposing / (first + 1),
        robot=robot,
        collided=collided,
        arrived=success,
        trial_straightness=straightness,
        trial_time_s=time_s,
        payload_paths=paths(start_payload, nxt["payload", "position"]),
        robot_paths=paths(start_robots, nxt["agents", "position"]),
        obstacle_layout=layout,
        obstacles=obstacles,
        scene_spec=base.scene,
        seed=seed,
        closest_approach=closest,
        contacts=ContactAtlas.from_rollout(
            nxt, last_step=first, geometry=obstacles, control_dt=base.control_dt
        )
        if contacts
        else None,
    )
