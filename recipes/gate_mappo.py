"""Baseline MAPPO: TorchRL's MAPPOLoss, one actor shared by both robots, cost as a penalty.

python recipes/gate_mappo.py [--cost-penalty 0.2] ...
"""

from torchrl_collab.training import TrainConfig, parse_config, train_method


def main(argv=None):
    config = parse_config(argv, description=__doc__, defaults=TrainConfig(method="mappo"))
    print(train_method(config).markdown("MAPPO (cost penalty)"))


if __name__ == "__main__":
    main()
