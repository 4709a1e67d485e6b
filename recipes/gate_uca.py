"""Baseline UCA: the proposed method with a uniform budget split (c_a = c_b = d / 2).

python recipes/gate_uca.py [--total-frames N] [--seed S] ...
"""

from torchrl_collab.training import TrainConfig, parse_config, train_method


def main(argv=None):
    config = parse_config(argv, description=__doc__, defaults=TrainConfig(method="uca"))
    print(train_method(config).markdown("UCA (uniform allocation)"))


if __name__ == "__main__":
    main()
