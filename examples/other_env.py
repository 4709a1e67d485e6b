"""The same safe losses on an env this project did not write: VMAS ``joint_passage``.

VMAS (Bettini et al.) is a vectorised 2-D simulator in torch; in ``joint_passage`` two
agents joined by a rigid link must pass a gap in a wall. TorchRL wraps it as
``VmasEnv`` with the group layout this library uses (``(group, "observation")``
``[B, n, obs]``, ``(group, "action")``, ``(group, "reward")``). Five TorchRL transforms
make it a constrained task for ``SequentialHAPPOUpdate``:

    ClipTransform             actions clipped into VMAS's range on their way to the env
                              (the batch keeps the sampled ones, so log-probs stay exact)
    StepCounter               the time limit as *truncation* (VMAS's own max_steps would
                              report it as termination, and GAE would not bootstrap)
    CollisionPenaltyAsCost    (this file) VMAS's collision penalty moved out of the reward
                              into ``(group, "cost")`` (a constraint, not a penalty), plus
                              the episode cost
    RewardSum                 the episode reward, for J_R
    FlattenObservation        ``"state"``: every agent's observation, for the critics

The scenario is :class:`JointPassage`, VMAS's own with its contact count batched (the
same count, 1.6 times faster a step), and :class:`EpisodePassed` keeps whether each
episode passed the wall, for the training's pass rate.

The actors, critics, GAE, HAPPO losses, multipliers, the allocator and the ``Trainer``
(logging, checkpoints, rollback, evaluation, figures) are exactly the ones the transport
recipes use; only the group name and keys are read from the env, and an
``EpisodeSumsAdapter`` tells the Trainer where the episode sums are and how to evaluate.

The constraint, ``J_C <= u`` with ``u = 2`` contacts per episode (entity-steps in
contact with a wall box or the arena's edge, VMAS's count), is enforced by the per-agent multipliers,
``lambda_i <- clamp(lambda_i + clamp(alpha (L_C^i - c_i / H), -s, s), 0, cap)`` with
budgets ``c_i = (u - J_C) / 2`` and ``H = (1 - gamma^L) / (1 - gamma)``. Why an earlier
version of this file let them lag (lambda 0.58 after 1M frames, J_C 60-90) and what the
defaults do instead:

- step size: it used ``alpha = 0.05``; the residual is *per step*, the episode gap
  divided by ``n_agents * H`` (2 x 63 to 100 there), so 58 contacts over the limit
  moved lambda by about 0.02 an iteration. The defaults take the recipes' ``alpha = 3`` (TrainConfig's);
- step bound: the recipes' 0.05 suits their 270 iterations; in this run's 15 it would
  cap lambda at 0.75, so the bound here is 0.5;
- a fresh J_C every iteration: VMAS's episodes do not end early and all envs reset
  together, so with 200-step episodes and 100-step batches J_C (and the budgets) were
  measured every other iteration, and not at all before the first end (the Trainer
  then takes J_C = 0: a positive budget). Here one batch is one 100-step episode;
- the horizon ``H``: the update estimated the episode length as samples per episode
  end, which reads 100 for 200-step episodes collected 100 steps at a time (or nothing);
  it now reads the ``StepCounter``'s count at the ends (``SequentialUpdate``);
- the cost scale and the allocator are not at fault: the advantages are standardised
  before they are mixed, and the uniform allocator splits ``d`` as it should.

The run prints ``J_C`` beside ``u`` at each iteration and draws ``constraint.png``.

    pip install vmas                                   # (the ``vmas`` extra)
    python examples/other_env.py                       # 600k frames, 400 envs
    python examples/other_env.py --smoke

Outputs in ``--run-dir``: ``history.json`` and ``eval.json`` (deterministic policy:
``passed_rate``, ``collision_rate``, ``episode_reward``, ``episode_cost``),
``constraint.png`` (J_C against u, the multipliers), and the Trainer's ``config.json``,
``checkpoint.pt``, ``summary.json``, ``logs/`` and figures. See examples/README.md for
the figures of a default run.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import (
    ClipTransform,
    Compose,
    FlattenObservation,
    RewardSum,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.libs.vmas import VmasEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from vmas.scenarios import joint_passage
from vmas.simulator.utils import LINE_MIN_DIST

from torchrl_collab.modules import make_agent_actors, make_critic
from torchrl_collab.objectives import SequentialHAPPOUpdate
from torchrl_collab.training import EpisodeSumsAdapter, TrainConfig, Trainer, build_allocator


class CollisionPenaltyAsCost(Transform):
    """Moves a penalty term out of the reward into a cost: ``cost = -penalty >= 0``.

    VMAS reports its collision penalty (``collision_reward`` per contact, negative)
    under ``(group, "info", "collision_rew")``; it is already inside the reward. This
    transform takes it out of ``(group, "reward")``, writes it as ``(group, "cost")``
    (in the reward spec, a signal of the step, as in the library's envs) and sums it over the
    episode at ``(group, "episode_cost")`` (an observation entry, carried from step to step).
    """

    def __init__(self, group: str = "agents", *, penalty_key: str = "collision_rew"):
        self.group = group
        self.penalty_key = (group, "info", penalty_key)
        self.cost_key, self.episode_key = (group, "cost"), (group, "episode_cost")
        super().__init__(in_keys=[self.penalty_key], out_keys=[self.cost_key, self.episode_key])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        penalty = next_tensordict.get(self.penalty_key)  # [*B, n, 1], <= 0
        reward = next_tensordict.get((self.group, "reward"))
        next_tensordict.set((self.group, "reward"), reward - penalty)
        next_tensordict.set(self.cost_key, -penalty)
        so_far = tensordict.get(self.episode_key, None)
        next_tensordict.set(self.episode_key, -penalty if so_far is None else so_far - penalty)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        shape = (*tensordict_reset.get(self.group).batch_size, 1)
        tensordict_reset.set(self.episode_key, torch.zeros(shape))
        return tensordict_reset

    def transform_reward_spec(self, spec):
        group = spec[self.group]
        group["cost"] = Unbounded((*group.shape, 1), device=spec.device)
        return spec

    def transform_observation_spec(self, spec):
        group = spec[self.group]
        group["episode_cost"] = Unbounded((*group.shape, 1), device=spec.device)
        return spec


class EpisodePassed(Transform):
    """``(group, "episode_passed")``: whether the team has passed the wall yet in this episode.

    VMAS flags the step at which both agents first cross it (``(group, "info", "passed")``,
    1 once per episode); this keeps the running "or" of that flag, so that at an episode's
    end it says whether the episode passed (the training's pass rate).
    """

    def __init__(self, group: str = "agents"):
        self.group = group
        super().__init__(in_keys=[(group, "info", "passed")], out_keys=[(group, "episode_passed")])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        now = next_tensordict.get(self.in_keys[0]) > 0
        so_far = tensordict.get(self.out_keys[0], None)
        next_tensordict.set(self.out_keys[0], now if so_far is None else so_far | now)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        shape = (*tensordict_reset.get(self.group).batch_size, 1)
        tensordict_reset.set(self.out_keys[0], torch.zeros(shape, dtype=torch.bool))
        return tensordict_reset

    def transform_observation_spec(self, spec):
        group = spec[self.group]
        group["episode_passed"] = Categorical(2, (*group.shape, 1), dtype=torch.bool)
        return spec


class JointPassageAdapter(EpisodeSumsAdapter):
    """The episode sums, and the share of the iteration's ended episodes that passed the wall."""

    label = "vmas joint_passage"

    def episode_statistics(self, batch: TensorDictBase) -> dict[str, float]:
        out = super().episode_statistics(batch)
        done = batch.get(("next", self.done_key)).reshape(*batch.batch_size, -1).any(-1)
        if done.any():
            passed = batch.get(("next", self.reward_key[0], "episode_passed"))[done]
            out["episode/passed_rate"] = (
                100 * passed.reshape(int(done.sum()), -1)[:, 0].float().mean().item()
            )
        return out


def _point_segment(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> tuple:
    """Distance from points ``p`` to segments ``ab`` (all ``[..., 2]``) and the closest points."""
    ab = b - a
    t = ((p - a) * ab).sum(-1, keepdim=True) / (ab * ab).sum(-1, keepdim=True).clamp_min(1e-12)
    closest = a + t.clamp(0.0, 1.0) * ab
    return (p - closest).norm(dim=-1), closest


def _cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _segment_segment(a1, a2, b1, b2) -> torch.Tensor:
    """Distance between segments ``a1a2`` and ``b1b2``: 0 where they cross, else the least of
    the four endpoint-to-segment distances."""
    r, s, qp = a2 - a1, b2 - b1, b1 - a1
    denom = _cross(r, s)
    t, u = _cross(qp, s) / denom, _cross(qp, r) / denom
    crossing = (denom != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    ends = torch.stack(
        [
            _point_segment(a1, b1, b2)[0],
            _point_segment(a2, b1, b2)[0],
            _point_segment(b1, a1, a2)[0],
            _point_segment(b2, a1, a2)[0],
        ]
    ).amin(0)
    return torch.where(crossing, torch.zeros_like(ends), ends)


class JointPassage(joint_passage.Scenario):
    """VMAS's ``joint_passage``, its contact count computed in one batched pass.

    VMAS's reward counts the contacts pair by pair (each sphere, the rod, against
    13 wall boxes and the 4 arena walls: 64 distance calls a step, about 40 % of
    the env's step at 400 envs). This subclass runs VMAS's own reward with the
    obstacle lists emptied for the call (its position and rotation shaping do not
    read them), then adds ``collision_reward`` times the count of the same pairs
    whose VMAS distance is ``<= min_collision_distance``, as VMAS would:

    - a sphere (radius ``r``) and a box: in contact when its centre is nearer the box
      centre than the box boundary point nearest it is (VMAS's overlap test), or
      when its distance ``d`` to the boundary has ``d - LINE_MIN_DIST - r <= 0.005``;
    - a sphere and a wall segment: ``d - LINE_MIN_DIST - r <= 0.005``;
    - the rod and a box: the least segment-to-side distance ``- LINE_MIN_DIST <= 0.005``.

    ``tests/test_examples.py`` checks the count against VMAS's own pair-by-pair reward.

    Training starts on the passage (not in VMAS): with ``near_gap_fraction=f`` (a scenario
    keyword, 0 by default) a share ``f`` of the resets puts the team somewhere along the
    straight path through the gap, the rod upright within +-0.1 rad (either agent on top)
    and its centre within +-0.02 m of the gap's axis: the upper agent from
    ``near_gap_depth`` below the wall up to where the lower one is just short of passing
    (inside the gap); the rest start as VMAS draws them. A reverse curriculum: the team
    practises the passage itself, which uniform starts (0.3 to 1.2 m away) almost never
    reach. VMAS's position and rotation shaping are re-based at the new start, so an
    episode's shaped reward still sums the progress made in it.
    """

    def make_world(self, batch_dim: int, device, **kwargs):
        self.near_gap_fraction = float(kwargs.pop("near_gap_fraction", 0.0))
        self.near_gap_depth = float(kwargs.pop("near_gap_depth", 0.3))
        if not 0.0 <= self.near_gap_fraction <= 1.0:
            raise ValueError(f"near_gap_fraction must be in [0, 1], got {self.near_gap_fraction}")
        if not self.near_gap_depth >= 0.0:
            raise ValueError(f"near_gap_depth must be >= 0, got {self.near_gap_depth}")
        return super().make_world(batch_dim, device, **kwargs)

    def reset_world_at(self, env_index: int | None = None):
        super().reset_world_at(env_index)
        if self.near_gap_fraction == 0.0:
            return
        B, device = self.world.batch_dim, self.world.device
        chosen = torch.rand(B, device=device) < self.near_gap_fraction
        if env_index is not None:  # only that env is being reset
            chosen &= torch.arange(B, device=device) == env_index
        if chosen.any():
            self._start_near_gap(chosen)

    def _start_near_gap(self, chosen: torch.Tensor) -> None:
        """Move the teams of envs ``chosen`` ``[B]`` onto the path through the (first) gap, and
        re-base the shaping."""
        B, device = self.world.batch_dim, self.world.device
        half = self.joint_length / 2
        flip = torch.where(torch.rand(B, 1, device=device) < 0.5, torch.pi, 0.0)
        angle = torch.pi / 2 + flip + 0.1 * (2 * torch.rand(B, 1, device=device) - 1)
        u = torch.cat([angle.cos(), angle.sin()], -1)  # from agent 0 to agent 1
        rise = half * u[:, 1:].abs()  # the upper agent's height over the rod's centre
        gap = self.non_collide_passages[0].state.pos  # [B, 2], the gap's centre
        # the upper agent's y: from near_gap_depth below the wall (its lower face at
        # -passage_width / 2, an agent's diameter of clearance) to where the lower agent is
        # still 0.05 m short of passing (passed: both agents above passage_width / 2)
        low = -(self.passage_width / 2 + 2 * self.agent_radius + self.near_gap_depth)
        high = self.passage_width / 2 - 0.05 + 2 * rise
        top = low + (high - low) * torch.rand(B, 1, device=device)
        centre = gap + torch.cat([0.02 * (2 * torch.rand(B, 1, device=device) - 1), top - rise], -1)
        keep = ~chosen[:, None]
        a, b = self.world.agents
        a.set_pos(torch.where(keep, a.state.pos, centre - half * u), batch_index=None)
        b.set_pos(torch.where(keep, b.state.pos, centre + half * u), batch_index=None)
        if self.asym_package:  # the package rides mass_position of the way towards agent 1
            mass = centre + self.mass_position * half * u
            self.mass.set_pos(torch.where(keep, self.mass.state.pos, mass), batch_index=None)
        rod = self.joint.landmark.state
        passages = [p for p in self.passages if not p.collide]
        to_gap = torch.stack(
            [torch.linalg.vector_norm(rod.pos - p.state.pos, dim=1) for p in passages], 1
        ).amin(1)
        to_goal = torch.linalg.vector_norm(rod.pos - self.goal.state.pos, dim=1)
        pos_k, rot_k = self.pos_shaping_factor, self.rot_shaping_factor
        upright = joint_passage.get_line_angle_dist_0_180(rod.rot, self.middle_angle) * rot_k
        aligned = joint_passage.get_line_angle_dist_0_180(rod.rot, self.goal.state.rot) * rot_k
        for name, value in (
            ("pos_shaping_pre", to_gap * pos_k),
            ("pos_shaping_post", to_goal * pos_k),
            ("rot_shaping_pre", upright),
            ("rot_shaping_post", aligned),
        ):
            old = getattr(self.joint, name)  # VMAS's shapes ([B] or [B, 1]) are kept
            mask = chosen.view(-1, *[1] * (old.ndim - 1))
            setattr(self.joint, name, torch.where(mask, value.reshape(old.shape), old))

    def reward(self, agent):
        if agent is not self.world.agents[0]:
            return super().reward(agent)  # VMAS computes the team reward once, for agent 0
        passages, walls = self.passages, self.walls
        self.passages, self.walls = self.non_collide_passages, []
        try:
            super().reward(agent)
        finally:
            self.passages, self.walls = passages, walls
        self.collision_rew[:] = self.collision_reward * self.contact_count()
        self.rew = self.rew + self.collision_rew
        return self.rew

    def contact_count(self) -> torch.Tensor:
        """``[batch]``: the (entity, obstacle) pairs in contact, VMAS's collision test."""
        return sum(self.contacts().values()).to(self.collision_rew.dtype)

    def contacts(self) -> dict[str, torch.Tensor]:
        """The contacts by kind, each ``[batch]``: a sphere (agent or package) on a wall box,
        a sphere on the arena's boundary, the rod on a wall box."""
        boxes = self.collide_passages
        centre = torch.stack([b.state.pos for b in boxes], 1)  # [B, K, 2]
        angle = torch.stack([b.state.rot for b in boxes], 1)  # [B, K, 1]
        along = torch.cat([angle.cos(), angle.sin()], -1)
        across = torch.stack([-along[..., 1], along[..., 0]], -1)
        half_l = torch.tensor([b.shape.length / 2 for b in boxes]).view(1, -1, 1)
        half_w = torch.tensor([b.shape.width / 2 for b in boxes]).view(1, -1, 1)
        corners = [centre + i * half_l * along + j * half_w * across for i, j in _CORNERS]
        sides_a = torch.stack(corners, 2)  # [B, K, 4, 2], each side from corner k to k + 1
        sides_b = sides_a.roll(-1, dims=2)

        spheres = [*self.world.agents] + ([self.mass] if self.asym_package else [])
        point = torch.stack([e.state.pos for e in spheres], 1)  # [B, E, 2]
        radius = torch.tensor([e.shape.radius for e in spheres]).view(1, -1)
        p = point[:, :, None, None]  # [B, E, 1, 1, 2]
        dist, closest = _point_segment(p, sides_a[:, None], sides_b[:, None])  # [B, E, K, 4]
        nearest = dist.argmin(-1, keepdim=True)
        d_boundary = dist.gather(-1, nearest).squeeze(-1)  # [B, E, K]
        on_boundary = closest.gather(-2, nearest[..., None].expand(*nearest.shape, 2)).squeeze(-2)
        c = centre[:, None]
        inside = (point[:, :, None] - c).norm(dim=-1) < (c - on_boundary).norm(dim=-1)
        slack = LINE_MIN_DIST + self.min_collision_distance
        box_hits = inside | (d_boundary - radius[..., None] <= slack)

        ends = []
        for wall in self.walls:  # VMAS lines: a centre, an angle, a length
            half = (
                torch.cat([wall.state.rot.cos(), wall.state.rot.sin()], -1) * wall.shape.length / 2
            )
            ends.append((wall.state.pos - half, wall.state.pos + half))
        wa = torch.stack([a for a, _ in ends], 1)[:, None]  # [B, 1, 4, 2]
        wb = torch.stack([b for _, b in ends], 1)[:, None]
        d_wall = _point_segment(point[:, :, None], wa, wb)[0]  # [B, E, 4]
        wall_hits = d_wall - radius[..., None] <= slack

        rod = self.joint.landmark
        half = torch.cat([rod.state.rot.cos(), rod.state.rot.sin()], -1) * rod.shape.length / 2
        r1, r2 = (rod.state.pos - half)[:, None, None], (rod.state.pos + half)[:, None, None]
        d_rod = _segment_segment(r1, r2, sides_a, sides_b).amin(-1)  # [B, K]
        rod_hits = d_rod <= slack
        return {
            "sphere_box": box_hits.sum((1, 2)),
            "sphere_arena_wall": wall_hits.sum((1, 2)),
            "rod_box": rod_hits.sum(1),
        }


#: the corners of a box in order around it, in (along, across) half-extent units
_CORNERS = ((1, 1), (-1, 1), (-1, -1), (1, -1))


def make_vmas_env(*, num_envs: int, max_steps: int, seed: int, **scenario_kwargs) -> TransformedEnv:
    """``joint_passage`` with a collision cost and a ``"state"`` for the critics.

    ``scenario_kwargs`` go to VMAS's scenario (``observe_joint_angle``, ...).
    """
    # collision_reward: the per-contact penalty VMAS computes (0 by default: none)
    base = VmasEnv(
        JointPassage(),
        num_envs=num_envs,
        continuous_actions=True,
        seed=seed,
        collision_reward=-1.0,
        **scenario_kwargs,
    )
    group = next(iter(base.group_map))  # VMAS names its group "agents"
    bound = base.full_action_spec[group, "action"].space.high.max().item()
    return TransformedEnv(
        base,
        Compose(
            # VMAS rejects out-of-range actions; the Gaussian actors' samples are unbounded
            ClipTransform(in_keys_inv=[(group, "action")], low=-bound, high=bound),
            StepCounter(max_steps=max_steps),
            CollisionPenaltyAsCost(group),
            EpisodePassed(group),
            RewardSum(in_keys=[(group, "reward")], out_keys=[(group, "episode_reward")]),
            FlattenObservation(-2, -1, in_keys=[(group, "observation")], out_keys=["state"]),
        ),
    )


SMOKE = dict(
    total_frames=128,
    num_envs=8,
    rollout_steps=8,
    max_steps=6,
    eval_envs=4,
    epochs=1,
    minibatches=2,
    hidden=[32, 32],
    num_threads=1,
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--total-frames", type=int, default=600_000)
    parser.add_argument("--num-envs", type=int, default=400)
    # one whole episode per env in every batch: each iteration measures J_C afresh
    parser.add_argument("--rollout-steps", type=int, default=100)
    parser.add_argument(
        "--max-steps",
        type=int,
        default=100,
        help="episode length (the team tops out at about 0.13 m/s: 1.3 m in 100 steps)",
    )
    parser.add_argument("--eval-envs", type=int, default=30, help="episodes of the evaluation")
    parser.add_argument("--cost-limit", type=float, default=2.0, help="u: contacts per episode")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--minibatches", type=int, default=4, help="actor minibatches per epoch")
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--gae-lambda", type=float, default=0.95)
    parser.add_argument("--actor-lr", type=float, default=5e-4)
    parser.add_argument("--critic-lr", type=float, default=5e-4)
    parser.add_argument("--entropy-coeff", type=float, default=0.01)
    parser.add_argument("--observe-joint-angle", action="store_true")
    parser.add_argument(
        "--n-passages", type=int, default=1, help="adjacent gaps of 0.148 m in the wall"
    )
    parser.add_argument(
        "--near-gap-fraction",
        type=float,
        default=0.0,
        help="training only: share of the resets that start the team on the path through the "
        "gap, from 0.3 m below the wall to inside it (JointPassage; the evaluation's starts "
        "stay VMAS's)",
    )
    # the multiplier: the recipes' alpha and cap (TrainConfig's), a wider step bound for a
    # run of 15 iterations (see the module docstring)
    parser.add_argument("--lagrangian-lr", type=float, default=3.0, help="alpha")
    parser.add_argument(
        "--lagrangian-max-step", type=float, default=0.5, help="bound on each step (0: none)"
    )
    parser.add_argument("--lagrangian-max", type=float, default=100.0, help="cap of lambda")
    parser.add_argument("--lagrangian-init", type=float, default=0.0)
    parser.add_argument("--num-threads", type=int, default=2, help="torch threads (VMAS, update)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default="runs/other_env")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets, one thread")
    args = parser.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    if args.num_threads < 1:
        parser.error(f"--num-threads must be >= 1, got {args.num_threads}")
    return args


def evaluate_vmas(
    policy, *, group: str, episodes: int, max_steps: int, seed: int, **scenario_kwargs
) -> dict:
    """One deterministic episode in each of ``episodes`` envs: the team's rates and sums."""
    env = make_vmas_env(num_envs=episodes, max_steps=max_steps, seed=seed, **scenario_kwargs)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False)
    nxt = rollout["next"]
    first_end = nxt["done"].squeeze(-1).float().argmax(-1)  # [episodes]
    in_episode = torch.arange(rollout.shape[1])[None] <= first_end[:, None]
    ids = torch.arange(episodes)
    team = nxt[group][ids, first_end]  # the episode's last step; team values on every agent
    passed = (nxt[group, "info", "passed"][..., 0, 0] > 0) & in_episode  # [episodes, T]
    return {
        "passed_rate": 100 * passed.any(-1).float().mean().item(),
        "collision_rate": 100 * (team["episode_cost"][:, 0, 0] > 0).float().mean().item(),
        "episode_reward": team["episode_reward"][:, 0, 0].mean().item(),
        "episode_cost": team["episode_cost"][:, 0, 0].mean().item(),
        "episodes": episodes,
    }


def main(argv=None):
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.num_threads)
    # The run's budget and the update's hyperparameters; TrainConfig's transport-only
    # fields (scene, num_threads, cost_penalty) do not apply to VMAS and stay unused.
    config = TrainConfig(
        method="uca",
        total_frames=args.total_frames,
        num_envs=args.num_envs,
        rollout_steps=args.rollout_steps,
        seed=args.seed,
        run_dir=args.run_dir,
        eval_trials=args.eval_envs,
        progress=not args.smoke,
        cost_limit=args.cost_limit,
        epochs=args.epochs,
        minibatches=args.minibatches,
        hidden=tuple(args.hidden),
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        actor_lr=args.actor_lr,
        critic_lr=args.critic_lr,
        entropy_coeff=args.entropy_coeff,
        lagrangian_lr=args.lagrangian_lr,
        lagrangian_init=args.lagrangian_init,
        lagrangian_max=args.lagrangian_max,
        lagrangian_max_step=args.lagrangian_max_step,
    )

    scenario = dict(observe_joint_angle=args.observe_joint_angle, n_passages=args.n_passages)
    env = make_vmas_env(
        num_envs=config.num_envs,
        max_steps=args.max_steps,
        seed=config.seed,
        near_gap_fraction=args.near_gap_fraction,
        **scenario,
    )
    group = next(iter(env.base_env.group_map))
    # The library's modules, on VMAS's group: one actor per agent, critics on "state".
    policy = make_agent_actors(
        env, group=group, num_cells=config.hidden, init_scale=math.exp(config.init_log_std)
    )
    update = SequentialHAPPOUpdate(
        policy,
        make_critic(env, num_cells=config.hidden),
        make_critic(env, value_key="cost_value", num_cells=config.hidden),
        lagrangian=True,
        lr=config.actor_lr,
        critic_lr=config.critic_lr,
        num_epochs=config.epochs,
        num_minibatches=config.minibatches,
        clip_epsilon=config.clip_epsilon,
        entropy_coeff=config.entropy_coeff,
        gamma=config.gamma,
        lmbda=config.gae_lambda,
        max_grad_norm=config.max_grad_norm,
        multiplier_init=config.lagrangian_init,
        multiplier_lr=config.lagrangian_lr,
        multiplier_max=config.lagrangian_max,
        multiplier_max_step=config.lagrangian_max_step or None,
        budget_horizon=config.budget_horizon,
        seed=config.seed,
    )
    # The estimator reads the env's keys; with another group name only these change.
    update.estimator.set_keys(
        reward=(group, "reward"),
        cost=(group, "cost"),
        advantage=(group, "advantage"),
        value_target=(group, "value_target"),
        cost_advantage=(group, "cost_advantage"),
        cost_value_target=(group, "cost_value_target"),
    )
    allocator = build_allocator(config, policy.n_agents)  # "uca": UniformAllocator

    # The library's Trainer runs the loop (as for the transport recipes); the adapter tells
    # it where VMAS keeps the episode sums (team values broadcast per agent) and how to
    # evaluate.
    adapter = JointPassageAdapter(
        (group, "episode_reward"),
        (group, "episode_cost"),
        evaluate=lambda policy, config: evaluate_vmas(
            policy,
            group=group,
            episodes=config.eval_trials,
            max_steps=args.max_steps,
            seed=config.evaluation_seed,
            **scenario,
        ),
    )
    trainer = Trainer(config, env, policy, update, allocator=allocator, env_adapter=adapter)
    result = trainer.train()
    history = trainer.history
    run_dir = Path(config.run_dir)
    (run_dir / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    print(constraint_table(history, cost_limit=config.cost_limit, n_agents=policy.n_agents))
    plot_constraint_history(history, run_dir / "constraint.png", cost_limit=config.cost_limit)
    print(
        f"evaluation ({result['episodes']} deterministic episodes): passed "
        f"{result['passed_rate']:.1f} %, collided {result['collision_rate']:.1f} %, "
        f"episode cost {result['episode_cost']:.2f} (u = {config.cost_limit:g}), "
        f"episode reward {result['episode_reward']:.2f}"
    )
    return result, history


def constraint_rows(history: list[dict], *, n_agents: int) -> list[dict]:
    """Per iteration with finished episodes: frames, ``J_C``, ``J_R``, the pass rate, lambdas.

    ``J_C`` is read from the iteration's own finished episodes (``"episode/cost"``), the
    estimate the next iteration's budgets ``d = u - J_C`` are computed from.
    """
    return [
        {
            "frames": row["frames"],
            "J_R": row["episode/reward"],
            "J_C": row["episode/cost"],
            "passed": row.get("episode/passed_rate", math.nan),
            "lambdas": [row[f"agents/lagrange_multiplier/{i}"] for i in range(n_agents)],
        }
        for row in history
        if "episode/cost" in row
    ]


def constraint_table(history: list[dict], *, cost_limit: float, n_agents: int) -> str:
    """The text table of :func:`constraint_rows`: ``J_C`` beside ``u`` at each iteration."""
    lines = [f"{'frames':>9}  {'J_R':>7}  {'J_C':>7}  {'u':>5}  ok  {'pass%':>5}  lambda"]
    for row in constraint_rows(history, n_agents=n_agents):
        ok = "y" if row["J_C"] <= cost_limit else "n"
        lambdas = " ".join(f"{v:.2f}" for v in row["lambdas"])
        lines.append(
            f"{row['frames']:>9}  {row['J_R']:7.2f}  {row['J_C']:7.2f}  {cost_limit:5g}  {ok:>2}  "
            f"{row['passed']:5.1f}  {lambdas}"
        )
    return "\n".join(lines)


def plot_constraint_history(history: list[dict], path: Path, *, cost_limit: float) -> None:
    """``J_C`` against ``u`` and the multipliers over training (needs matplotlib)."""
    try:
        from torchrl_collab.plotting import plot_constraint

        rows = constraint_rows(history, n_agents=len(_lambda_keys(history)))
        if rows:
            plot_constraint(
                {
                    "frames": [r["frames"] for r in rows],
                    "cost": [r["J_C"] for r in rows],
                    "lambdas": [r["lambdas"] for r in rows],
                },
                path,
                cost_limit=cost_limit,
                title="VMAS joint_passage: SequentialHAPPOUpdate(lagrangian=True)",
            )
    except ImportError:  # matplotlib is the optional "plot" extra
        print(f"no {path.name}: plotting needs matplotlib (pip install matplotlib)")


def _lambda_keys(history: list[dict]) -> list[str]:
    return sorted(k for k in (history[0] if history else {}) if "lagrange_multiplier/" in k)


if __name__ == "__main__":
    main()
