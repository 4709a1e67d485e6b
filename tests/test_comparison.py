"""Multi-seed comparison: the aggregation on synthetic results with a known answer, the run
directories (resume, --table-only, config checks, old summaries) and bad input."""

import json
import shutil

import pytest

from torchrl_collab import comparison
from torchrl_collab.comparison import (
    interval_estimates,
    outcome_matrix,
    probability_of_improvement,
)

TINY = [
    "--num-envs",
    "4",
    "--rollout-steps",
    "25",
    "--total-frames",
    "100",
    "--eval-trials",
    "3",
    "--no-progress",
    "--hidden",
    "8",
    "--epochs",
    "1",
    "--minibatches",
    "1",
    "--num-threads",
    "1",
    "--logger",
    "none",
]
FAST = ["--bootstrap-reps", "50"]


def summary(arrived, collided=None, straightness=0.9, time_s=5.0, eval_seed=0):
    """A run's summary with these per-trial outcomes (and the aggregates they imply)."""
    arrived = list(arrived)
    collided = [False] * len(arrived) if collided is None else list(collided)
    straight = [straightness] * len(arrived)
    times = [time_s if a else 35.0 for a in arrived]
    hits = [s for s, a in zip(straight, arrived, strict=True) if a]
    return {
        "trials": len(arrived),
        "collision_rate": 100.0 * sum(collided) / len(arrived),
        "arrival_rate": 100.0 * sum(arrived) / len(arrived),
        "straightness": sum(hits) / len(hits) if hits else None,
        "time_s": sum(times) / len(times),
        "eval_seed": eval_seed,
        "frames": 100,
        "train_time_s": 10.0,
        "outcomes": {
            "collided": collided,
            "arrived": arrived,
            "straightness": straight,
            "time_s": times,
        },
    }


# ------------------------------------------------------------------ the aggregation
def test_pooled_estimates_and_intervals_have_the_known_answer():
    # seed 0 arrives in all 10 trials, seed 1 in 8: 18 of 20 pooled
    runs = [summary([True] * 10), summary([True] * 8 + [False] * 2)]
    matrices = {"ours": outcome_matrix(runs, "arrival_rate")}
    assert matrices["ours"].shape == (10, 2)
    out = interval_estimates(matrices, "arrival_rate", reps=500)["ours"]
    assert out["estimate"] == pytest.approx(90.0)
    # a quarter of the resamples draw seed 0 twice (100 %): the upper bound is 100; the
    # lower one comes from resamples of seed 1 alone (8 of 10, its trials resampled)
    assert out["ci_high"] == 100.0 and 50.0 < out["ci_low"] < 90.0
    # identical seeds, no spread: the interval is the point
    flat = interval_estimates({"x": outcome_matrix(runs[:1] * 3, "time_s")}, "time_s", reps=100)
    assert flat["x"] == {"estimate": 5.0, "ci_low": 5.0, "ci_high": 5.0}
    # straightness is over the arrived trials only; undefined when none arrived
    straight = interval_estimates(
        {
            "some": outcome_matrix(runs, "straightness"),
            "none": outcome_matrix([summary([False] * 10)], "straightness"),
        },
        "straightness",
        reps=100,
    )
    assert straight["some"]["estimate"] == pytest.approx(0.9)
    assert straight["none"] == {"estimate": None, "ci_low": None, "ci_high": None}
    # reproducible for a seed
    again = interval_estimates(matrices, "arrival_rate", reps=500)["ours"]
    assert again == out


def test_probability_of_improvement_and_paired_difference():
    ours = outcome_matrix([summary([True] * 6)] * 2, "arrival_rate")
    uca = outcome_matrix([summary([True] * 3 + [False] * 3)] * 2, "arrival_rate")
    poi = probability_of_improvement(ours, uca, reps=100)
    # P(ours > uca) per seed: 3/6 strictly better, 3/6 ties -> 0.5 + 0.5 * 0.5
    assert poi["estimate"] == pytest.approx(0.75)
    assert poi["ci_low"] <= 0.75 <= poi["ci_high"]
    paired = comparison.paired_difference(ours, uca, reps=100)
    assert paired["estimate"] == pytest.approx(50.0)


def test_fig2_mean_curve_with_a_band(tmp_path):
    from torchrl_collab.plotting import plot_training_curves

    def history(offset):
        return [{"frames": 100 * i, "episode/reward": i + offset} for i in range(1, 4)]

    band = comparison.curve_band([history(0.0), history(2.0)], "episode/reward", reps=100)
    assert band["mean"] == [2.0, 3.0, 4.0]
    bounds = zip(band["low"], band["mean"], band["high"], strict=True)
    assert all(lo <= m <= hi for lo, m, hi in bounds)
    curve = {"frames": band["frames"], "reward": band["mean"], "cost": band["mean"]}
    curve.update(reward_low=band["low"], reward_high=band["high"])
    assert plot_training_curves({"ours": curve}, tmp_path / "fig2.png").is_file()


def test_compare_table_from_synthetic_runs(load_recipe):
    compare = load_recipe("compare")
    results = {
        "safe_happo": {0: summary([True] * 10), 1: summary([True] * 9 + [False])},
        "uca": {
            0: summary([True] * 8 + [False] * 2, collided=[False] * 8 + [True] * 2),
            1: summary([True] * 10),
        },
    }
    markdown, data = compare.table(results, reps=200, confidence=0.95, seed=0)
    ours, uca = data["methods"]["safe_happo"], data["methods"]["uca"]
    assert ours["arrival_rate"]["estimate"] == pytest.approx(95.0)
    assert ours["collision_rate"] == {"estimate": 0.0, "ci_low": 0.0, "ci_high": 0.0}
    assert uca["collision_rate"]["estimate"] == pytest.approx(10.0)
    assert ours["seeds"] == [0, 1] and ours["trials"] == 10
    assert [r["arrival_rate"] for r in data["per_seed"]["safe_happo"]] == [100.0, 90.0]
    versus = data["ours_vs_uca"]
    assert versus["seeds"] == [0, 1] and versus["paired"]
    # no collision: seed 0 ours 10/10 vs uca 8/10 -> 0.6 (0.2 better + 0.8 ties / 2); seed 1: 0.5
    assert versus["no_collision"]["probability_of_improvement"]["estimate"] == pytest.approx(0.55)
    # 2 collisions of UCA in the 20 paired trials: 10 % points
    assert versus["no_collision"]["paired_difference"]["estimate"] == pytest.approx(10.0)
    assert "| Ours (safe HAPPO + EI allocation) | 2 x 10 | 0.0 [0.0, 0.0] | 95.0 [" in markdown
    assert "| UCA | 1 | 0.0 | 100.0 |" in markdown  # a per-seed row
    assert "P(ours > UCA)" in markdown and "Training time of these runs in all: 40 s." in markdown
    # evaluation seeds that differ: no paired difference, the probability still
    results["uca"][1]["eval_seed"] = 7
    _, data = compare.table(results, reps=50, confidence=0.95, seed=0)
    assert not data["ours_vs_uca"]["paired"]
    assert data["ours_vs_uca"]["arrival"]["paired_difference"] is None


# ---------------------------------------------------------------- the run directories
@pytest.fixture(scope="module")
def trained(tmp_path_factory, load_recipe):
    """Two finished tiny runs (safe_happo and uca, seed 0) of compare.py."""
    out = tmp_path_factory.mktemp("compare")
    load_recipe("compare").main(
        ["--methods", "safe_happo", "uca", "--out-dir", str(out)] + TINY + FAST
    )
    return out


@pytest.fixture
def out_dir(trained, tmp_path):
    copy = tmp_path / "compare"
    shutil.copytree(trained, copy)
    return copy


@pytest.fixture
def spy(monkeypatch):
    """The configs train_method is called with (it still trains)."""
    calls = []
    real = comparison.train_method

    def train(config):
        calls.append(config)
        return real(config)

    monkeypatch.setattr(comparison, "train_method", train)
    return calls


@pytest.mark.slow
def test_a_comparison_killed_between_runs_trains_only_what_is_missing(
    trained, out_dir, spy, load_recipe, read_json
):
    compare = load_recipe("compare")
    assert (trained / "table2.md").is_file()  # (no figure: no episode ends in 100 frames)
    rows = read_json(trained / "table2.json")["methods"]
    assert set(rows) == {"safe_happo", "uca"} and rows["uca"]["trials"] == 3
    assert len(read_json(trained / "uca_s0" / "summary.json")["outcomes"]["arrived"]) == 3
    # killed between runs: uca_s0 never started; safe_happo_s0 was killed after its checkpoint
    shutil.rmtree(out_dir / "uca_s0")
    (out_dir / "safe_happo_s0" / "summary.json").unlink()
    before = (out_dir / "safe_happo_s0" / "checkpoint.pt").stat().st_mtime_ns
    compare.main(["--methods", "safe_happo", "uca", "--out-dir", str(out_dir)] + TINY + FAST)
    trained_now = {(c.method, bool(c.resume)) for c in spy}
    assert trained_now == {("uca", False), ("safe_happo", True)}
    # the resumed run had all its frames: evaluated, not trained again
    assert (out_dir / "safe_happo_s0" / "checkpoint.pt").stat().st_mtime_ns == before
    spy.clear()
    compare.main(["--methods", "safe_happo", "uca", "--out-dir", str(out_dir)] + TINY + FAST)
    assert spy == []  # everything done: nothing trained


def test_a_run_record_without_its_checkpoint_builds_the_same_table(
    out_dir, load_recipe, read_json, tmp_path
):
    """config.json + summary.json + history.json stand in for a run whose checkpoint is gone
    (records kept under docs/results/, say)."""
    import torch

    saved = torch.load(out_dir / "uca_s0" / "checkpoint.pt", weights_only=False)
    history = comparison.load_history(out_dir / "uca_s0")
    assert history and json.dumps(history) == json.dumps(saved["history"])  # NaN == NaN
    saved_rows = comparison.load_history(out_dir / "safe_happo_s0")
    (out_dir / "safe_happo_s0" / "history.json").unlink()  # a run from before history.json
    records = tmp_path / "records"
    compare = load_recipe("compare")
    compare.main(["--table-only", "--out-dir", str(out_dir), "--export", str(records)] + FAST)
    assert sorted(p.name for p in (records / "safe_happo_s0").iterdir()) == sorted(
        comparison.RECORD_FILES
    )
    assert (records / "table2.md").read_text() == (out_dir / "table2.md").read_text()
    compare.main(["--table-only", "--out-dir", str(records)] + FAST)
    full, from_records = (read_json(d / "table2.json")["methods"] for d in (out_dir, records))
    assert from_records == full
    kept = comparison.load_history(records / "safe_happo_s0")
    assert [r["frames"] for r in kept] == [r["frames"] for r in saved_rows] != []
    assert set().union(*kept) < set().union(*saved_rows)  # the per-update diagnostics dropped
    assert {"d", "share/0", "agents/lagrange_multiplier/0"} <= set().union(*kept)
    with pytest.raises(comparison.RunNotReady, match="is not done"):
        comparison.export_record(tmp_path, records)
    # no history and no checkpoint: named, never an empty curve
    (records / "uca_s0" / "history.json").unlink()
    with pytest.raises(comparison.RunNotReady, match="neither history.json nor checkpoint.pt"):
        comparison.load_history(records / "uca_s0")


@pytest.mark.slow
def test_table_only_builds_from_the_directories_and_refuses_bad_ones(
    out_dir, spy, load_recipe, capsys, read_json
):
    compare = load_recipe("compare")
    rows = compare.main(["--table-only", "--out-dir", str(out_dir)] + FAST)
    assert set(rows) == {"safe_happo", "uca"} and spy == []
    # a summary from before per-trial outcomes: evaluated again, same figures
    path = out_dir / "uca_s0" / "summary.json"
    old = read_json(path)
    path.write_text(json.dumps({k: v for k, v in old.items() if k != "outcomes"}))
    compare.main(["--table-only", "--out-dir", str(out_dir)] + FAST)
    new = read_json(path)
    assert new["outcomes"] == old["outcomes"] and new["arrival_rate"] == old["arrival_rate"]

    def refused(args):
        with pytest.raises(SystemExit):
            compare.main(args + FAST)
        return capsys.readouterr().err

    # a requested run that is not there is named, never left out
    err = refused(["--table-only", "--out-dir", str(out_dir), "--seeds", "0", "1"])
    assert "requested runs not found" in err and "safe_happo_s1" in err
    # flags that disagree with the runs: the field is named
    err = refused(["--table-only", "--out-dir", str(out_dir), "--total-frames", "200"] + TINY[:4])
    assert "total_frames (run: 100, requested: 200)" in err
    # a run that is not done (no checkpoint yet)
    (out_dir / "uca_s1").mkdir()
    shutil.copy(out_dir / "uca_s0" / "config.json", out_dir / "uca_s1" / "config.json")
    err = refused(["--table-only", "--out-dir", str(out_dir)])
    assert "uca_s1 has no evaluation yet" in err
    shutil.rmtree(out_dir / "uca_s1")
    # one run trained with another config
    config = read_json(out_dir / "uca_s0" / "config.json")
    (out_dir / "uca_s0" / "config.json").write_text(json.dumps({**config, "gamma": 0.9}))
    err = refused(["--table-only", "--out-dir", str(out_dir)])
    assert "gamma" in err and "0.9" in err and "Refusing to mix" in err
    # ... and the same run when training: refused before anything trains
    err = refused(["--methods", "safe_happo", "uca", "--out-dir", str(out_dir)] + TINY)
    assert "uca_s0" in err and "gamma" in err and spy == []
    # no runs at all
    err = refused(["--table-only", "--out-dir", str(out_dir / "empty")])
    assert "no runs found" in err and "empty" in err


def test_bad_input_exits_with_a_clear_message(load_recipe, capsys, tmp_path):
    compare = load_recipe("compare")
    cases = [
        (["--seeds", "0", "1", "0"], "--seeds has duplicates: [0]"),
        (["--seeds", "-1"], "--seeds must be >= 0, got [-1]"),
        (["--methods", "ours"], "invalid choice: 'ours'"),
        (["--seed", "3"], "--seed is set per run by compare.py: use --seeds instead"),
        (["--bootstrap-reps", "0"], "--bootstrap-reps must be >= 1"),
    ]
    for args, message in cases:
        with pytest.raises(SystemExit):
            compare.main(args + ["--out-dir", str(tmp_path)])
        err = capsys.readouterr().err
        assert message in err, err
        if "--methods" in args:  # the valid ones are listed
            assert all(m in err for m in ("safe_happo", "uca", "happo", "mappo", "macpo"))
