"""benchmarks/split_sweep.py: fixed splits, UCA and EI over seeds, resumable, with a figure."""

import json

import pytest

from torchrl_collab import comparison
from torchrl_collab.training import TrainConfig

# 2 envs x 100 steps x 2 iterations: the episodes end at the 200-step limit in the second
# iteration, so F (the allocator's objective) is logged once
TINY = [
    "--num-envs",
    "2",
    "--rollout-steps",
    "100",
    "--total-frames",
    "400",
    "--eval-trials",
    "2",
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
    "--bootstrap-reps",
    "50",
]


@pytest.fixture(scope="module")
def sweep(load_benchmark):
    return load_benchmark("split_sweep")


def test_arms_and_their_configs(sweep):
    base = TrainConfig()
    fixed = sweep.arm_config(base, "fixed0.30", 0.3)
    assert fixed.method == "safe_happo" and fixed.fixed_shares == (0.3, 0.7)
    assert sweep.arm_of(fixed) == "fixed0.30"
    assert sweep.arm_of(sweep.arm_config(base, "uca", 0.5)) == "uca"
    assert sweep.arm_of(sweep.arm_config(base, "ei", None)) == "ei"
    assert sweep.arm_name(0.5) == "uca"  # the uniform split is trained once
    variant = sweep.arm_config(base, "ei_w10_k5", None)
    assert (variant.method, variant.cost_weight, variant.allocation_period) == ("safe_happo", 10, 5)
    assert sweep.arm_of(variant) == "ei_w10_k5" and sweep.is_ei_arm("ei_k5")
    assert not sweep.is_ei_arm("eik5")
    assert sweep.parse_ei_arm("ei_w1e-05") == (1e-05, 1, False, False, 1.0)
    detrended = sweep.arm_config(base, "ei_w10_k10_dt", None)
    assert detrended.allocator_detrend and detrended.allocation_period == 10
    assert sweep.arm_of(detrended) == "ei_w10_k10_dt" and not sweep.is_ei_arm("ei_dt_k10")
    timed = sweep.arm_config(base, "ei_w100_k10_ta", None)
    assert timed.allocator_time_aware and not timed.allocator_detrend
    assert sweep.arm_of(timed) == "ei_w100_k10_ta" and not sweep.is_ei_arm("ei_dt_ta")
    lagged = sweep.arm_config(base, "ei_w100_k10_lag45_ta", None)
    assert lagged.allocator_lag == 45.0 and lagged.allocator_time_aware
    assert lagged.allocation_period == 10 and sweep.arm_of(lagged) == "ei_w100_k10_lag45_ta"
    assert sweep.arm_of(sweep.arm_config(base, "ei_lag2.5", None)) == "ei_lag2.5"
    assert not sweep.is_ei_arm("ei_ta_lag45") and not sweep.is_ei_arm("ei_lag")


@pytest.mark.parametrize(
    "args, message",
    [
        (["--shares", "0.3", "1.2"], "--shares must lie in (0, 1), got [1.2]"),
        (["--shares", "0.3", "0.3"], "--shares has duplicates"),
        (["--seeds", "0", "0"], "--seeds has duplicates"),
        (["--fixed-shares", "0.3", "0.7"], "--fixed-shares is set per run"),
        (["--f-last", "0"], "--f-last must be >= 1"),
        (["--ei-cost-weights", "-1"], "--ei-cost-weights must be distinct finite numbers >= 0"),
        (["--ei-cost-weights", "5", "5"], "--ei-cost-weights must be distinct"),
        (["--ei-variants", "x3"], "--ei-variants: 'x3' is not w<W2>, k<K>, w<W2>_k<K>"),
        (["--ei-variants", "k0"], "--ei-variants: 'k0' is not"),
    ],
)
def test_bad_input(sweep, args, message, capsys, tmp_path):
    with pytest.raises(SystemExit):
        sweep.main(args + ["--out-dir", str(tmp_path)])
    assert message in capsys.readouterr().err


def test_table_only_without_runs_names_the_directory(sweep, capsys, tmp_path):
    with pytest.raises(SystemExit):
        sweep.main(["--table-only", "--out-dir", str(tmp_path / "nothing")])
    err = capsys.readouterr().err
    assert "no runs found" in err and "nothing" in err


@pytest.mark.slow
def test_a_tiny_sweep_trains_resumably_and_writes_its_table_and_figure(
    sweep, tmp_path, monkeypatch, read_json
):
    out = tmp_path / "sweep"
    args = ["--shares", "0.3", "0.5", "--seeds", "0", "--ei-cost-weights", "10"]
    data = sweep.main(args + ["--out-dir", str(out)] + TINY)
    assert list(data["arms"]) == ["fixed0.30", "uca", "ei", "ei_w10"]
    assert read_json(out / "ei_w10_s0" / "config.json")["cost_weight"] == 10.0
    # F is recomputed from J_R and J_C: at the sweep's weights it is the logged objective
    logged = comparison.load_history(out / "uca_s0")
    objective = [r["allocator/objective"] for r in logged if "allocator/objective" in r]
    assert data["arms"]["uca"]["F"]["estimate"] == pytest.approx(sum(objective) / len(objective))
    f_uca = data["arms"]["uca"]["F_by_cost_weight"]
    assert set(f_uca) == {"1", "10"} and f_uca["10"]["estimate"] < f_uca["1"]["estimate"]
    assert set(data["ei_arms"]) == {"ei", "ei_w10"} and data["ei"] == data["ei_arms"]["ei"]
    assert "ei_w10_minus_oracle" in data["oracle"] or data["oracle"]["arm"] == "ei_w10"
    assert data["arms"]["fixed0.30"]["share"] == 0.3 and data["arms"]["ei"]["share"] is None
    assert data["arms"]["uca"]["F"]["estimate"] is not None  # logged in the second iteration
    history = data["ei"]["share_history"][0]
    assert history["seed"] == 0 and len(history["frames"]) == 2
    assert 0.0 < data["ei"]["final_share"]["estimate"] < 1.0
    assert data["oracle"]["arm"] in ("fixed0.30", "uca")
    saved = read_json(out / "split_sweep.json")
    assert set(saved["arms"]) == {"fixed0.30", "uca", "ei", "ei_w10"}
    assert (out / "split_sweep.png").stat().st_size > 2000 and (out / "split_sweep.md").is_file()
    assert read_json(out / "fixed0.30_s0" / "config.json")["fixed_shares"] == [0.3, 0.7]
    # again, and from the directories alone: nothing is trained
    calls = []
    monkeypatch.setattr(comparison, "train_method", calls.append)
    again = sweep.main(args + ["--out-dir", str(out)] + TINY)
    table = sweep.main(["--table-only", "--out-dir", str(out), "--bootstrap-reps", "50"])
    assert calls == [] and json.dumps(again["arms"]) == json.dumps(saved["arms"])
    assert table["arms"]["fixed0.30"]["arrival_rate"] == saved["arms"]["fixed0.30"]["arrival_rate"]
    # the records alone (JSON, no checkpoints) rebuild the same table
    records = tmp_path / "records"
    sweep.main(
        ["--table-only", "--out-dir", str(out), "--bootstrap-reps", "50", "--export", str(records)]
    )
    assert {p.name for p in records.iterdir()} == {
        "fixed0.30_s0",
        "uca_s0",
        "ei_s0",
        "ei_w10_s0",
        "split_sweep.md",
        "split_sweep.json",
        "split_sweep.png",
    }
    assert not list(records.glob("*/checkpoint.pt"))
    rebuilt = sweep.main(["--table-only", "--out-dir", str(records), "--bootstrap-reps", "50"])
    for arm, entry in table["arms"].items():
        assert rebuilt["arms"][arm]["arrival_rate"] == entry["arrival_rate"]
        assert rebuilt["arms"][arm]["F"]["estimate"] == pytest.approx(entry["F"]["estimate"])
    (kept,), (full,) = rebuilt["ei"]["share_history"], table["ei"]["share_history"]
    assert kept["frames"] == full["frames"] and kept["share"] == pytest.approx(full["share"])


def test_docstring_examples(sweep):
    import doctest

    result = doctest.testmod(sweep)
    assert result.attempted >= 6 and result.failed == 0
