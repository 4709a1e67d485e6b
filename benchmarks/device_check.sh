#!/usr/bin/env bash
# The checks a GPU machine can make and this project's CPU machines cannot, in one short run
# (a few minutes): the tests that skip without CUDA, the device tests, and a short gate recipe
# on --device cuda. Run it from the repository root, in the project's environment:
#   bash benchmarks/device_check.sh [RUN_DIR]
set -euo pipefail
run_dir="${1:-runs/device_check}"
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))"
pytest -q -rs tests/test_transforms.py tests/test_collectors.py -k "cuda or gpu or device"
python recipes/gate_safe_happo.py --device cuda --total-frames 24000 --num-envs 60 \
  --eval-trials 10 --run-dir "$run_dir" --no-progress
