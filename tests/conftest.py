"""Shared test setup: one torch thread, loaders of the recipes and examples, the slow marker.

``slow`` (registered in ``pyproject.toml``) marks the tests that run a recipe in
subprocesses; ``pytest -m "not slow"`` leaves them out.
"""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

# The suite's networks and batches are tiny: one intra-op thread is faster than several, and
# MuJoCo's own threads are set per env (num_threads=1 in the tests).
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


def _load_script(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_recipe():
    """``load_recipe("gate_happo")``: the module of ``recipes/gate_happo.py``."""
    return lambda name: _load_script(ROOT / "recipes" / f"{name}.py", f"recipe_{name}")


@pytest.fixture(scope="session")
def load_example():
    """``load_example("other_env")``: the module of ``examples/other_env.py``."""
    return lambda name: _load_script(ROOT / "examples" / f"{name}.py", f"example_{name}")


@pytest.fixture(scope="session")
def load_benchmark():
    """``load_benchmark("split_sweep")``: the module of ``benchmarks/split_sweep.py``."""
    return lambda name: _load_script(ROOT / "benchmarks" / f"{name}.py", f"benchmark_{name}")


@pytest.fixture(scope="session")
def read_json():
    """``read_json(path)``: the JSON content of a file that must exist."""

    def read(path: Path):
        assert path.is_file(), path
        return json.loads(path.read_text())

    return read
