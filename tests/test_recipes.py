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
TINY = [
    "--num-envs",
    "4",
    "--rollout-steps",
    "25",
    "--total-frames",
    "200",
    "--eval-trials",
    "2",
    "--no-progress",
    "--hidden",
    "16",
    "16",
    "--epochs",
    "2",
    "--minibatches",
    "1",
]
TABLE_KEYS = {"collision_rate", "arrival_rate", "straightness", "time_s", "trials", "scene"}


@pytest.mark.parametrize(
    "recipe, method",
    [
        ("gate_safe_happo", "safe_happo"),
        ("gate_uca", "uca"),
        ("gate_happo", "happo"),
        ("gate_mappo", "mappo"),
        ("gate_macpo", "macpo"),
    ],
)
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
    load_recipe("evaluate").main(
        [
            "--checkpoint",
            str(run / "checkpoint.pt"),
            "--trials",
            "3",
            "--seed",
            "5",
            "--json",
            str(out),
            "--scene",
            "gate_narrow",
        ]
    )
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
    rows = load_recipe("compare").main(
        ["--methods", "safe_happo", "happo", "--out-dir", str(tmp_path), "--bootstrap-reps", "50"]
        + TINY
    )
    assert set(rows) == {"safe_happo", "happo"}
    markdown = (tmp_path / "table2.md").read_text()
    assert markdown.count("| HAPPO | 1 x 2 |") == 1 and "| HAPPO | 0 |" in markdown  # + per seed
    table = json.loads((tmp_path / "table2.json").read_text())
    assert set(table["methods"]) == {"safe_happo", "happo"}
    assert set(table["methods"]["happo"]["arrival_rate"]) == {"estimate", "ci_low", "ci_high"}


def _iterations(run: Path):
    return [
        r["iteration"] for r in torch.load(run / "checkpoint.pt", weights_only=False)["history"]
    ]


@pytest.mark.slow
def test_kill_and_resume_loses_at_most_one_iteration(tmp_path):
    run = tmp_path / "run"
    args = [
        "--num-envs",
        "4",
        "--rollout-steps",
        "25",
        "--total-frames",
        "1000",
        "--eval-trials",
        "1",
        "--no-progress",
        "--hidden",
        "16",
        "--epochs",
        "1",
        "--checkpoint-every-s",
        "0",  # after every iteration: a kill loses at most the one in flight
        "--run-dir",
        str(run),
    ]
    cmd = [sys.executable, str(RECIPES / "gate_safe_happo.py")]
    proc = subprocess.Popen(
        cmd + args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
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
    subprocess.run(
        cmd + ["--resume", str(run), "--no-progress"],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=300,
    )
    after = _iterations(run)
    assert after == list(range(1, 11))  # 1000 frames / 100 per iteration, none repeated
    assert after[: len(done_before)] == done_before
    assert json.loads((run / "summary.json").read_text())["frames"] == 1000


def test_planar_checkpoint_transfers_to_the_legged_team(tmp_path, capsys, load_recipe):
    """Sim-to-sim: evaluate a planar-trained policy on the Go2 team, and start a legged
    run from it (the fine-tuning recipe, up to its first iteration)."""
    from torchrl_collab.training import TrainConfig, Trainer, build_env, build_policy_and_update

    planar = tmp_path / "planar"
    load_recipe("gate_safe_happo").main(TINY + ["--run-dir", str(planar), "--total-frames", "100"])
    capsys.readouterr()
    out = tmp_path / "on_go2.json"
    load_recipe("evaluate").main(
        [
            "--checkpoint",
            str(planar / "checkpoint.pt"),
            "--trials",
            "2",
            "--robot",
            "go2",
            "--json",
            str(out),
        ]
    )
    row = json.loads(out.read_text())
    assert row["robot"] == "go2" and row["trials"] == 2 and "fell_rate" in row
    assert "fell %" in capsys.readouterr().out

    config = TrainConfig(
        num_envs=2,
        hidden=(16, 16),
        robot="go2",
        logger="none",
        run_dir=str(tmp_path / "tuned"),
        progress=False,
        init_from=str(planar / "checkpoint.pt"),
    )
    env = build_env(config)
    assert env.base_env.robot == "go2"
    policy, update = build_policy_and_update(config, env)
    Trainer(config, env, policy, update)
    saved = torch.load(planar / "checkpoint.pt", weights_only=False)["state"]["update"]
    for key, value in update.state_dict().items():
        assert torch.equal(value, saved[key]), key


def test_init_from_rejects_a_missing_or_foreign_checkpoint(tmp_path, load_recipe):
    recipe = load_recipe("gate_safe_happo")
    with pytest.raises(FileNotFoundError, match="--init-from"):
        recipe.main(
            TINY + ["--run-dir", str(tmp_path / "a"), "--init-from", str(tmp_path / "none.pt")]
        )
    happo = tmp_path / "happo"
    load_recipe("gate_happo").main(TINY + ["--run-dir", str(happo), "--total-frames", "100"])
    with pytest.raises(ValueError, match="is a 'happo' run"):
        recipe.main(
            TINY + ["--run-dir", str(tmp_path / "b"), "--init-from", str(happo / "checkpoint.pt")]
        )


def test_sensing_policy_trained_on_a_family_is_evaluated_on_unseen_variants(
    tmp_path, capsys, load_recipe
):
    run = tmp_path / "run"
    flags = ["--run-dir", str(run), "--total-frames", "100", "--randomise-scene"]
    load_recipe("gate_happo").main(TINY + flags + ["--range-rays", "8"])
    config = json.loads((run / "config.json").read_text())
    assert config["randomise_scene"] and config["range_rays"] == 8
    assert config["gate_width_range"] == [1.2, 2.0] and config["scene_defaults"] == {}
    summary = json.loads((run / "summary.json").read_text())
    assert summary["scene"] == "gate"  # the final evaluation: the paper's fixed gate
    evaluate = load_recipe("evaluate")
    checkpoint = str(run / "checkpoint.pt")
    # a gate narrower and deeper than any in training, off the centre line
    outside = tmp_path / "outside.json"
    evaluate.main(
        [
            "--checkpoint",
            checkpoint,
            "--trials",
            "2",
            "--json",
            str(outside),
            "--scene-args",
            "width=1.0",
            "depth=1.6",
            "offset=0.5",
        ]
    )
    assert json.loads(outside.read_text())["scene"] == "gate"
    family = tmp_path / "family.json"
    result = evaluate.main(
        [
            "--checkpoint",
            checkpoint,
            "--trials",
            "3",
            "--json",
            str(family),
            "--family",
            "--scene-args",
            "width=2.1,2.4",
            "--contacts",
        ]
    )
    assert result.scene == "gate_family"
    widths = result.obstacles.half_size[:, -2:, 1]
    assert (tmp_path / "family_contacts.csv").is_file()
    assert (tmp_path / "family_contacts.png").is_file()
    gaps = 6.0 - 2 * widths.sum(-1)  # arena width minus the two halves
    assert ((gaps > 2.1 - 1e-4) & (gaps < 2.4 + 1e-4)).all()
    capsys.readouterr()
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", checkpoint, "--scene-args", "width=1,2"])
    assert "--scene-args: width: a range LOW,HIGH needs --family" in capsys.readouterr().err
