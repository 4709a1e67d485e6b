"""A new constraint with its own budget and multiplier: do not stretch the payload's links.

The robots carry the payload on rotating platforms tied to it by soft ``connect``
constraints: when the robots pull apart or push together, the links stretch, and the
stretch is the load on the platforms. The paper's cost ``c_m`` (opposing commands) is
a proxy for that load; here it is measured and constrained directly, as a second
constraint beside the paper's cost:

    c_spacing = w * #{robot pairs whose distance is off its nominal by > tolerance}

Three pieces, each a small extension of a library object:

1. ``SpacingCost``, a TorchRL transform: writes the per-step cost at
   ``("agents", "cost_spacing")`` (team value broadcast per agent), the term at
   ``("cost_terms", "spacing")`` and its episode sum at ``("episode", "cost_spacing")``.
2. ``SequentialHAPPOUpdate(..., extra_cost_critics={"spacing": V_spacing})``: a second
   cost critic, advantage, multiplier per agent (``lambda_{i,spacing}``) and budget per
   agent; agent i maximises ``(A_R - lambda_i A_C - lambda_{i,spacing} A_spacing) /
   (1 + lambda_i + lambda_{i,spacing})``. The naming rule (``"cost"`` + ``"_spacing"``)
   is in ``torchrl_collab.objectives.constraints``.
3. Budgets per constraint, ``{"cost": [n_agents], "spacing": [n_agents]}`` (or a
   ``[n_agents, 2]`` table): the paper's ``d = u - J_C`` split by the EI allocator, the
   spacing ``d_spacing = u_spacing - J_spacing`` split evenly. Each sums to its own ``d``.

    python examples/extend_loss.py                       # 2M frames, 300 envs: ~7 min*
    python examples/extend_loss.py --spacing-limit 5 --tolerance 0.004
    python examples/extend_loss.py --smoke

Outputs in ``--run-dir``: ``history.json`` (one row per iteration), ``eval.json``.
(*) wall-clock times measured on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_collab.allocation import EIAllocator, UniformAllocator
from torchrl_collab.envs import make_env
from torchrl_collab.evaluation import evaluate
from torchrl_collab.modules import make_agent_actors, make_critic
from torchrl_collab.objectives import SequentialHAPPOUpdate
from torchrl_collab.training import flatten_diagnostics

# The update reads constraint "spacing" at the paper's ("agents", "cost") + "_spacing".
COST_KEY = ("agents", "cost_spacing")
TERM_KEY = ("cost_terms", "spacing")  # logged beside the paper's terms
EPISODE_KEY = ("episode", "cost_spacing")  # its episode sum, for J_spacing


class SpacingCost(Transform):
    """``weight * #{pairs i < j : | |p_i - p_j| - nominal_ij | > tolerance}``, per step.

    Args:
        nominal: the robots' nominal pairwise distances, ``[n, n]`` (from the team's
            anchors: ``torch.cdist(anchors, anchors)``).

    Keyword Args:
        tolerance: the allowed stretch, in m.
        weight: the cost of one stretched pair.
        position_key: the robots' centres, ``[*B, n, 2]``.

    Append it after ``EpisodeMetrics`` (the last transform of ``make_env``): it adds
    its episode sum to the ``"episode"`` entries that one writes.
    """

    def __init__(
        self,
        nominal: torch.Tensor,
        *,
        tolerance: float = 0.005,
        weight: float = 1.0,
        position_key=("agents", "position"),
    ):
        if not tolerance > 0 or not weight >= 0:
            raise ValueError(
                f"SpacingCost: tolerance must be > 0 and weight >= 0, got {tolerance} and {weight}"
            )
        super().__init__(in_keys=[position_key], out_keys=[COST_KEY, TERM_KEY, EPISODE_KEY])
        first, second = torch.triu_indices(len(nominal), len(nominal), 1)  # the pairs i < j
        self.register_buffer("first", first)
        self.register_buffer("second", second)
        self.register_buffer("nominal", nominal[first, second].float())
        self.tolerance, self.weight, self.position_key = tolerance, weight, position_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        position = next_tensordict.get(self.position_key)  # [*B, n, 2]
        distance = (position[..., self.first, :] - position[..., self.second, :]).norm(dim=-1)
        stretched = ((distance - self.nominal).abs() > self.tolerance).sum(-1, keepdim=True)
        term = self.weight * stretched.float()  # [*B, 1]
        n_agents = position.shape[-2]
        next_tensordict.set(TERM_KEY, term)
        next_tensordict.set(COST_KEY, term.unsqueeze(-2).expand(*term.shape[:-1], n_agents, 1))
        so_far = tensordict.get(EPISODE_KEY, None)  # None: a step not preceded by reset()
        next_tensordict.set(EPISODE_KEY, term if so_far is None else so_far + term)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        batch = tensordict_reset.get("agents").batch_size[:-1]  # [*B]
        tensordict_reset.set(EPISODE_KEY, torch.zeros(*batch, 1))
        return tensordict_reset

    def transform_reward_spec(self, spec: Composite) -> Composite:
        # signals of the step, in the reward spec as ("agents", "cost") is in TransportEnv
        spec["agents"]["cost_spacing"] = Unbounded((*spec["agents"].shape, 1))
        if "cost_terms" not in spec.keys():
            spec["cost_terms"] = Composite(shape=spec.shape)
        spec["cost_terms"]["spacing"] = Unbounded((*spec.shape, 1))
        return spec

    def transform_observation_spec(self, spec: Composite) -> Composite:
        # the running episode sum is carried from step to step: an observation entry
        spec["episode"]["cost_spacing"] = Unbounded((*spec.shape, 1))
        return spec


SMOKE = dict(
    total_frames=256,
    num_envs=8,
    rollout_steps=16,
    max_steps=12,
    eval_trials=2,
    epochs=1,
    hidden=[32, 32],
)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--total-frames", type=int, default=2_000_000)
    parser.add_argument("--num-envs", type=int, default=300)
    parser.add_argument("--rollout-steps", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=200, help="episode length")
    parser.add_argument("--eval-trials", type=int, default=30)
    parser.add_argument("--cost-limit", type=float, default=5.0, help="u of the paper's cost")
    parser.add_argument(
        "--spacing-limit",
        type=float,
        default=10.0,
        help="u of the spacing cost: stretched steps allowed per episode",
    )
    parser.add_argument("--tolerance", type=float, default=0.005, help="allowed stretch, m")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default="runs/extend_loss")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets, one thread")
    args = parser.parse_args(argv)
    if args.smoke:
        vars(args).update(SMOKE)
    return args


def main(argv=None):
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    if args.smoke:
        torch.set_num_threads(1)
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)

    # The paper's gate env, plus the new cost (after EpisodeMetrics: it adds to "episode").
    env = make_env(
        "gate",
        num_envs=args.num_envs,
        seed=args.seed,
        max_steps=args.max_steps,
        num_threads=1 if args.smoke else None,
    )
    anchors = torch.as_tensor(env.base_env.team.anchors())
    env.append_transform(SpacingCost(torch.cdist(anchors, anchors), tolerance=args.tolerance))
    n_agents = env.base_env.n_agents

    policy = make_agent_actors(env, num_cells=args.hidden)
    update = SequentialHAPPOUpdate(
        policy,
        make_critic(env, num_cells=args.hidden),
        make_critic(env, value_key="cost_value", num_cells=args.hidden),
        # the extension: one more constraint, with its own critic (its own value key)
        extra_cost_critics={
            "spacing": make_critic(env, value_key="cost_value_spacing", num_cells=args.hidden)
        },
        lagrangian=True,
        num_epochs=args.epochs,
        num_minibatches=2,
        multiplier_lr=0.05,
        multiplier_max=100.0,
        seed=args.seed,
    )
    print("constraints:", update.cost_names)  # ('cost', 'spacing')
    allocators = {
        "cost": EIAllocator(n_agents, min_share=0.1, seed=args.seed),
        "spacing": UniformAllocator(n_agents),
    }
    limits = {"cost": args.cost_limit, "spacing": args.spacing_limit}
    episode_keys = {"cost": "cost", "spacing": "cost_spacing"}

    collector = Collector(
        env,
        policy,
        frames_per_batch=args.num_envs * args.rollout_steps,
        total_frames=args.total_frames,
        auto_register_policy_transforms=False,
    )
    J = {"reward": None, "cost": None, "spacing": None}
    shares, history, frames = {}, [], 0
    for batch in collector:
        frames += batch.numel()
        done = batch["next", "done"].squeeze(-1)
        if done.any():
            episodes = batch["next", "episode"][done]
            J = {
                "reward": episodes["reward"].mean().item(),
                **{k: episodes[key].mean().item() for k, key in episode_keys.items()},
            }
        # One budget column per constraint, each split by its own allocator.
        columns, row = {}, {"frames": frames}
        for name, allocator in allocators.items():
            if name in shares and J[name] is not None:  # F = J_R - J_k for that split
                allocator.observe(shares[name], allocator.objective(J["reward"], J[name]))
            shares[name] = allocator.propose()
            row[f"d/{name}"] = d = limits[name] - (J[name] or 0.0)
            columns[name] = allocator.budgets(d)
        diagnostics = update(batch, budgets=columns)  # a dict, or a [n_agents, 2] table
        row.update({f"J/{k}": v for k, v in J.items() if v is not None})
        row.update(flatten_diagnostics(diagnostics))
        history.append(row)
        lambdas = {
            name: diagnostics["agents", key].tolist()
            for name, key in (
                ("cost", "lagrange_multiplier"),
                ("spacing", "lagrange_multiplier_spacing"),
            )
        }
        print(
            f"frames {frames:>9}",
            {k: None if v is None else round(v, 2) for k, v in J.items()},
            "lambda",
            {k: [round(x, 3) for x in v] for k, v in lambdas.items()},
        )
    collector.shutdown()
    (run_dir / "history.json").write_text(json.dumps(history, indent=1) + "\n")

    result = evaluate(policy, scene="gate", trials=args.eval_trials, seed=10_000 + args.seed)
    result.save(run_dir / "eval.json")
    print(result.markdown("HAPPO-L + spacing constraint"))
    return result, history


if __name__ == "__main__":
    main()
