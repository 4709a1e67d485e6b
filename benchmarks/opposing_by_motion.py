"""What the paper's opposing-command cost ``c_m`` charges a team for moving one way or another.

``c_m = w_m I(a_l^a a_l^b < 0)`` prices the robots' commands along their link having
opposite signs (:class:`~torchrl_collab.envs.transforms.OpposingCommandCost`). Under a
stochastic policy the commands' components along the link are a mean plus noise: a team
that drives along its link keeps both means away from zero and the indicator quiet, but
a team that moves *across* its link has means near zero there, and the noise's signs
then disagree about half the time, whatever the policy does. This script rolls a trained
policy out as training does (sampled actions, auto-reset) and bins every control step by
``|cos|`` of the angle between the team's motion over the step ``v`` (the robots' mean
displacement) and the link ``l = p_1 - p_0`` at its start,
``|cos| = |v . l| / (|v| |l|)``: 1 driving along the link (in line, as through a gap),
0 moving across it (as when an in-line team sidesteps). Steps with ``|v|`` under
``--min-step`` metres are binned apart as ``still``. It prints the rate of ``c_m`` and the
share of steps in each bin, and with ``--deterministic`` does the same for the policy's
mean action (the evaluation's).

Usage::

    python benchmarks/opposing_by_motion.py --checkpoint runs/forest_s0/checkpoint.pt
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_collab.envs import make_env, make_team
from torchrl_collab.envs.transforms import OpposingCommandCost
from torchrl_collab.training import load_checkpoint_policy, sensing_kwargs

#: Edges of the ``|cos(motion, link)|`` bins.
EDGES = (0.0, 0.25, 0.5, 0.75, 0.9, 1.0)


def opposing_by_motion(
    rollout: TensorDictBase, *, edges: tuple[float, ...] = EDGES, min_step: float = 0.01
) -> dict:
    """``c_m``'s indicator rate per bin of ``|cos(motion, link)|``, over a rollout's steps.

    ``rollout`` is a two-robot rollout ``[*B, T]`` with ``("agents", "position")`` at each
    step's start and end and ``("next", "agents", "linear_command")``. A bin ``[lo, hi)``
    (the last one closed) holds the moving steps (``|v| >= min_step``) with ``|cos|`` in it;
    ``still`` the rest. Each bin gives ``steps``, ``share`` (of all steps) and ``rate``
    (the fraction with opposite commands along the link; ``None`` for an empty bin).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> p0 = torch.tensor([[[0.0, 0.0], [1.2, 0.0]]] * 2)  # in line along x, 2 steps
        >>> move = torch.tensor([[0.1, 0.0], [0.0, 0.1]])  # along the link, then across it
        >>> command = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[0.1, 1.0], [-0.1, 1.0]]])
        >>> rollout = TensorDict({("agents", "position"): p0,
        ...     ("next", "agents", "position"): p0 + move[:, None],
        ...     ("next", "agents", "linear_command"): command}, [2])
        >>> bins = opposing_by_motion(rollout, edges=(0.0, 0.5, 1.0))
        >>> [(b["range"], b["steps"], b["rate"]) for b in bins["bins"]]
        [([0.0, 0.5], 1, 1.0), ([0.5, 1.0], 1, 0.0)]
    """
    if rollout["agents", "position"].shape[-2] != 2:
        raise ValueError("opposing_by_motion: the link is defined for a team of two robots")
    if len(edges) < 2 or any(b <= a for a, b in itertools.pairwise(edges)):
        raise ValueError(f"opposing_by_motion: edges must increase, got {edges}")
    start = rollout["agents", "position"]
    motion = (rollout["next", "agents", "position"] - start).mean(-2)  # [*B, T, 2]
    link = start[..., 1, :] - start[..., 0, :]
    speed = motion.norm(dim=-1)
    cos = ((motion * link).sum(-1) / (speed * link.norm(dim=-1)).clamp_min(1e-9)).abs()
    opposing = OpposingCommandCost(1.0).term(rollout, rollout["next"]).squeeze(-1) > 0
    moving = speed >= min_step
    total = opposing.numel()

    def summary(mask: torch.Tensor) -> dict:
        steps = int(mask.sum())
        rate = opposing[mask].float().mean().item() if steps else None
        return {"steps": steps, "share": steps / total, "rate": rate}

    bins = []
    for k, (lo, hi) in enumerate(itertools.pairwise(edges)):
        upper = cos <= hi if k == len(edges) - 2 else cos < hi
        bins.append({"range": [lo, hi], **summary(moving & (cos >= lo) & upper)})
    return {"bins": bins, "still": summary(~moving), "rate": opposing.float().mean().item()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--envs", type=int, default=200, help="envs rolled out at once")
    parser.add_argument("--steps", type=int, default=350, help="control steps per env")
    parser.add_argument("--seed", type=int, default=12345, help="the env's seed")
    parser.add_argument("--min-step", type=float, default=0.01, help="m per step: still below")
    parser.add_argument("--deterministic", action="store_true", help="the mean action")
    parser.add_argument("--num-threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    for name in ("envs", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    policy, config = load_checkpoint_policy(args.checkpoint)
    torch.manual_seed(args.seed)
    env = make_env(
        config.scene,
        num_envs=args.envs,
        seed=args.seed,
        num_threads=args.num_threads,
        team=make_team(config.team),
        **sensing_kwargs(config),
    )
    mode = ExplorationType.DETERMINISTIC if args.deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        rollout = env.rollout(args.steps, policy, break_when_any_done=False)
    result = opposing_by_motion(rollout, min_step=args.min_step)
    result.update(
        checkpoint=str(args.checkpoint),
        scene=config.scene,
        mode="deterministic" if args.deterministic else "stochastic",
        envs=args.envs,
        steps=args.steps,
        seed=args.seed,
        opposing_weight=config.opposing_weight,
    )
    print(f"c_m rate over all steps: {result['rate']:.3f} ({result['mode']} actions)")
    print("| |cos(motion, link)| | share of steps | c_m rate |")
    print("|---|---|---|")
    for b in [*result["bins"], {"range": "still", **result["still"]}]:
        rate = "-" if b["rate"] is None else f"{b['rate']:.3f}"
        print(f"| {b['range']} | {b['share']:.3f} | {rate} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
