"""Samples/s of one sequential HAPPO-Lagrangian iteration vs TorchRL's MAPPOLoss, side by side.

Both run on the same synthetic collector batch ([num_envs, T], env-like sizes:
observation 30, state 35, action 3), with the same network sizes ([128, 128]),
epochs (5) and minibatches (1). Repeats are interleaved so that both see the
same machine load, in alternating order (HAPPO first, then MAPPO first: whichever runs
second inherits the allocator state the first left); the medians and their ratio are
printed, and the *paired* ratio, the median over repeats of ``happo_i / mappo_i`` for the
two runs of one repeat, which cancels the host's drift between repeats.

    python benchmarks/update_throughput.py               # 300 envs x 200 steps
    python benchmarks/update_throughput.py --envs 64 --steps 50 --repeats 2

The MAPPO side is the plain TorchRL loop (MultiAgentGAE + epochs x minibatches
of MAPPOLoss, one Adam, grad-norm clip), the way TorchRL's multi-agent PPO
tutorial writes it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import PopArtValueNorm
from torchrl.objectives import ValueEstimators
from torchrl.objectives.multiagent import MAPPOLoss

from torchrl_collab.modules import AgentView, MultiAgentPolicy, make_actor, make_critic
from torchrl_collab.objectives import SequentialHAPPOUpdate
from torchrl_collab.objectives.synthetic import synthetic_team_batch


def build_happo(args):
    actors = [make_actor(args.obs, args.act) for _ in range(args.agents)]
    policy = MultiAgentPolicy(actors, [AgentView("agents", i) for i in range(args.agents)])
    update = SequentialHAPPOUpdate(
        policy,
        make_critic(state_dim=args.state),
        make_critic(state_dim=args.state, value_key="cost_value"),
        lagrangian=True,
        seed=0,
    )
    return policy, update


def build_mappo(args):
    actor = make_actor(
        args.obs,
        args.act,
        observation_key=("agents", "observation"),
        action_key=("agents", "action"),
    )
    critic = make_critic(
        state_dim=args.state, value_key=("agents", "state_value"), n_agents=args.agents
    )
    loss = MAPPOLoss(
        actor, critic, value_norm=PopArtValueNorm(shape=1), clip_epsilon=0.2, entropy_coeff=0.01
    )
    loss.set_keys(
        action=("agents", "action"),
        sample_log_prob=("agents", "action_log_prob"),
        value=("agents", "state_value"),
        reward=("agents", "reward"),
        advantage=("agents", "advantage"),
        value_target=("agents", "value_target"),
    )
    loss.make_value_estimator(ValueEstimators.MAGAE, gamma=0.99, lmbda=0.95)
    optimizer = torch.optim.Adam(loss.parameters(), lr=5e-4, eps=1e-5)

    def iteration(batch, epochs=5):
        with torch.no_grad():
            loss.value_estimator(
                batch,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        data = batch.reshape(-1)
        for _ in range(epochs):  # one minibatch, as the HAPPO side
            out = loss(data)
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), 10.0)
            optimizer.step()

    return actor, iteration


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=300)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--obs", type=int, default=30)
    parser.add_argument("--state", type=int, default=35)
    parser.add_argument("--act", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None, help="also write the rates to this file")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    base = synthetic_team_batch(
        args.envs,
        args.steps,
        n_agents=args.agents,
        observation_dim=args.obs,
        state_dim=args.state,
        termination_prob=0.002,
    )
    n_samples = base.batch_size.numel()
    policy, happo = build_happo(args)
    mappo_actor, mappo = build_mappo(args)
    with (
        torch.no_grad(),
        set_exploration_type(ExplorationType.RANDOM),
    ):  # sampled, as a collector does
        happo_batch = policy(base.clone())
        mappo_batch = mappo_actor(base.clone())
    budgets = torch.full((args.agents,), 5.0 / args.agents)

    def time_happo():
        t0 = time.perf_counter()
        happo(happo_batch, budgets=budgets)
        return n_samples / (time.perf_counter() - t0)

    def time_mappo():
        t0 = time.perf_counter()
        mappo(mappo_batch)
        return n_samples / (time.perf_counter() - t0)

    time_happo(), time_mappo()  # warm-up
    happo_rates, mappo_rates = [], []
    for i in range(args.repeats):
        if i % 2 == 0:
            happo_rates.append(time_happo())
            mappo_rates.append(time_mappo())
        else:
            mappo_rates.append(time_mappo())
            happo_rates.append(time_happo())
    h, m = statistics.median(happo_rates), statistics.median(mappo_rates)
    paired = statistics.median(a / b for a, b in zip(happo_rates, mappo_rates, strict=True))

    def runs(rates):
        return ", ".join(f"{r:.0f}" for r in rates)

    print(
        f"batch {args.envs} envs x {args.steps} steps = {n_samples} samples, {args.agents} agents, "
        f"obs {args.obs}, state {args.state}, action {args.act}, MLP [128, 128], "
        "5 epochs x 1 minibatch, "
        f"{args.threads} thread(s), {args.repeats} interleaved repeats"
    )
    print(f"sequential HAPPO-Lagrangian : {h:10.0f} samples/s  (runs: {runs(happo_rates)})")
    print(f"TorchRL MAPPOLoss           : {m:10.0f} samples/s  (runs: {runs(mappo_rates)})")
    print(f"ratio HAPPO-L / MAPPO       : {h / m:10.2f}  (goal >= 0.90, issue 11)")
    print(f"paired ratio (median)       : {paired:10.2f}")
    if args.json:
        row = {
            "samples": n_samples,
            "threads": args.threads,
            "happo_rates": happo_rates,
            "mappo_rates": mappo_rates,
            "ratio": h / m,
            "paired_ratio": paired,
        }
        with open(args.json, "w") as f:
            json.dump(row, f, indent=1)


if __name__ == "__main__":
    main()
