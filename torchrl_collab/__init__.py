"""torchrl_collab: TorchRL components for safe cooperative multi-agent RL.

Sub-packages:

- :mod:`torchrl_collab.envs`: batched MuJoCo transport scenes, ``TransportEnv``
  and the paper's reward / cost / metric transforms.
- :mod:`torchrl_collab.objectives`: reward/cost value estimation, sequential
  HAPPO with a per-agent Lagrangian term, MACPO, MAPPO glue.
- :mod:`torchrl_collab.allocation`: per-agent cost-budget allocators (BoTorch
  Expected Improvement, uniform, fixed).
"""

__version__ = "0.1.0"
