"""The proposed method on the gate: sequential HAPPO + per-agent Lagrangian budgets + EI allocation.

Lei et al., "Dual-Quadruped Collaborative Transportation in Narrow Environments via
Safe Reinforcement Learning". Each iteration (see ``Trainer.iteration``):

1. collect ``--num-envs`` x ``--rollout-steps`` frames;
2. ``J_R``, ``J_C``: the team's mean episode reward and cost;
3. the EI allocator observes ``F = w1 J_R - w2 J_C`` for the previous split and
   proposes the next one; budgets ``c_i = share_i * (u - J_C)``;
4. agents in a random order, each with the factor of those before it, maximise
   ``(A_R - lambda_i A_C) / (1 + lambda_i)`` (clipped); then each multiplier moves with
   its agent's per-step cost surrogate ``L_C^i`` against the per-step budget ``c_i / H``:
   ``lambda_i <- clamp(lambda_i + clamp(alpha (L_C^i - c_i / H), -s, s), 0, lambda_max)``
   with ``alpha`` ``--lagrangian-lr``, the bounded step ``s`` ``--lagrangian-max-step``
   (0: unbounded, the paper's update) and the cap ``lambda_max`` ``--lagrangian-max``;
   ``H = (1 - gamma^L) / (1 - gamma)`` at the batch's mean episode length ``L``
   (``--budget-horizon discounted``, or no episode ended: ``H = 1 / (1 - gamma)``);
   then both critics.

    python recipes/gate_safe_happo.py                     # the gate: 2.4M frames, ~6 min on 2 cores
    python recipes/gate_safe_happo.py --scene corridor --total-frames 3000000
    python recipes/gate_safe_happo.py --resume runs/safe_happo_gate_s0
"""

from torchrl_collab.training import (
    TrainConfig,
    Trainer,
    build_allocator,
    build_env,
    build_policy_and_update,
    parse_config,
)


def main(argv=None):
    config = parse_config(argv, description=__doc__, defaults=TrainConfig(method="safe_happo"))
    env = build_env(config)  # TransportEnv + r_f, r_d, c_m, c_c + episode metrics
    policy, update = build_policy_and_update(config, env)  # SequentialHAPPOUpdate(lagrangian)
    # EIAllocator(window, min_share, acquisition, reward_weight, cost_weight, seed) from config
    allocator = build_allocator(config, env.base_env.n_agents)
    result = Trainer(config, env, policy, update, allocator=allocator).train()
    print(result.markdown("safe HAPPO + EI allocation (ours)"))


if __name__ == "__main__":
    main()
