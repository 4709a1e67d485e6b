"""Baseline HAPPO: sequential HAPPO on a reward with the cost folded in as a penalty.

The paper's HAPPO baseline encodes the constraint as a negative reward
(``CostPenalty(--cost-penalty)``); no cost critic, no budgets, no multipliers.

    python recipes/gate_happo.py [--cost-penalty 0.2] ...
"""

from torchrl_collab.training import TrainConfig, parse_config, train_method


def main(argv=None):
    config = parse_config(argv, description=__doc__, defaults=TrainConfig(method="happo"))
    print(train_method(config).markdown("HAPPO (cost penalty)"))


if __name__ == "__main__":
    main()
