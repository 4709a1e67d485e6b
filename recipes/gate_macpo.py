"""Baseline MACPO with constraint allocation: a CPO trust-region step per agent, EI budgets.

As the paper's baseline: MACPO (Gu et al. 2023) inside the same sequential loop,
each agent's cost constraint set by the EI allocator's share of d = u - J_C.

    python recipes/gate_macpo.py [--target-kl 0.01] ...
"""

from torchrl_collab.training import TrainConfig, parse_config, train_method


def main(argv=None):
    config = parse_config(argv, description=__doc__, defaults=TrainConfig(method="macpo"))
    print(train_method(config).markdown("MACPO (EI allocation)"))


if __name__ == "__main__":
    main()
