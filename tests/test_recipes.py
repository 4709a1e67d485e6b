"""A smoke of every recipe with a tiny budget, evaluate.py on its checkpoint, and kill-and-resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
TINY = ["--num-envs", "4", "--rollout-steps", "25", "--total-frames", "200", "--eval-trials",
        "2", "--no-progress", "--hidden", "16", "16", "--epochs", "2", "--minibatches", "1"]
TABLE_KEYS = {"collision_rate", "arrival_rate", "straightness", "time_s", "trials", "scene"}


@pytest.mark.parametrize("recipe, method", [
    ("gate_safe_happo", "safe_happo"), ("gate_uca", "uca"), ("gate_happo", "happo"),
    ("gate_mappo", "mappo"), ("gate_macpo", "macpo"),
])
def test_recipe_smoke(recipe, method, tmp_path, capsys, load_recipe):
    run = tmp_path / method
    load_recipe(recipe).main(TINY + ["--run-dir", str(run)])
    assert "|" in capsys.readouterr().out  # the Table II row
    config = json.loads((run / "config.json").read_text())
    assert config["method"] == method and config["num_envs"] == 4
    summary = json.loads((run / "summary.json").read_text())
    assert TABLE_KEYS <= set(summary) and summary["frames"] == 200
    saved = torch.load(run / "checkpoint.pt", weights_only=False)
    assert [r["iteration"] for r in saved["history"]] == [1, 2]
    assert (run / "trajectories.png").is_file()
    if method in ("safe_happo", "uca", "macpo"):
        row = saved["history"][-1]
        assert row["budget/0"] + row["budget/1"] == pytest.approx(row["d"], rel=1e-5)
    if method == "uca":
        assert saved["history"][-1]["share/0"] == pytest.approx(0.5)


def test_evaluate_reads_a_checkpoint(tmp_path, capsys, load_recipe):
    run = tmp_path / "run"
    load_recipe("gate_happo").main(TINY + ["--run-dir", str(run), "--total-frames", "100"])
    out = tmp_path / "eval.json"
    load_recipe("evaluate").main(["--checkpoint", str(run / "checkpoint.pt"), "--trials", "3",
                            "--seed", "5", "--json", str(out), "--scene", "gate_narrow"])
    row = json.loads(out.read_text())
    assert row["trials"] == 3 and row["scene"] == "gate_narrow" and TABLE_KEYS <= set(row)
    assert "| happo |" in capsys.readouterr().out


def test_bad_flags_exit_with_a_clear_message(capsys, load_recipe):
    recipe = load_recipe("gate_safe_happo")
    with pytest.raises(SystemExit):
        recipe.main(["--num-envs", "0"])
    assert "--num-envs must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        recipe.main(["--logger", "paper"])
    assert "--logger must be one of" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        recipe.main(["--resume", "/nonexistent/run"])
    assert "no config.json" in capsys.readouterr().err


def test_compare_writes_table_and_figure(tmp_path, load_recipe):
    rows = load_recipe("compare").main(["--methods", "safe_happo", "happo", "--out-dir",
                                  str(tmp_path)] + TINY)
    assert set(rows) == {"safe_happo", "happo"}
    assert (tmp_path / "table2.md").read_text().count("\n") == 4
    assert set(json.loads((tmp_path / "table2.json").read_text())) == {"safe_happo", "happo"}


def _iterations(run: Path):
    return [r["iteration"] for r in torch.load(run / "checkpoint.pt", weights_only=False)["history"]]


@pytest.mark.slow
def test_kill_and_resume_loses_at_most_one_iteration(tmp_path):
    run = tmp_path / "run"
    args = ["--num-envs", "4", "--rollout-steps", "25", "--total-frames", "1000",
            "--eval-trials", "1", "--no-progress", "--hidden", "16", "--epochs", "1",
            "--run-dir", str(run)]
    cmd = [sys.executable, str(RECIPES / "gate_safe_happo.py")]
    proc = subprocess.Popen(cmd + args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    try:
        while time.time() < deadline:
            if (run / "checkpoint.pt").is_file():
                try:
                    if len(_iterations(run)) >= 3:
                        break
                except Exception:  # the file is being replaced: try again
                    pass
            if proc.poll() is not None:
                pytest.fail("the run finished before it could be killed")
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    done_before = _iterations(run)
    assert 3 <= len(done_before) < 10
    subprocess.run(cmd + ["--resume", str(run), "--no-progress"], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    after = _iterations(run)
    assert after == list(range(1, 11))  # 1000 frames / 100 per iteration, none repeated
    assert after[:len(done_before)] == done_before
    assert json.loads((run / "summary.json").read_text())["frames"] == 1000
