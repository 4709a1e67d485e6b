"""benchmarks/allocation_surrogate.py: the cart team's split problem, calibrated on its sweep."""

import json

import numpy as np
import pytest

from torchrl_collab.allocation import EIAllocator, FixedAllocator, HeldAllocator

SWEEP = "docs/results/split_sweep/cart"


@pytest.fixture(scope="module")
def surrogate(load_benchmark):
    return load_benchmark("allocation_surrogate")


@pytest.fixture(scope="module")
def calib(surrogate):
    return surrogate.calibrate(SWEEP)


def test_calibration_reads_the_sweep_records(calib):
    # the uniform split's cost is the uca arm's last 50 iterations, over its seeds
    with open(f"{SWEEP}/uca_s0/history.json") as f:
        last = json.load(f)["J_C"][-50:]
    assert 0.5 in calib["shares"] and calib["shares"] == sorted(calib["shares"])
    uca = calib["cost"][calib["shares"].index(0.5)]
    assert abs(uca - np.mean(last)) < 1.0  # one seed of four: near, not equal
    # the split matters on the cart team: a small share for the leader costs most
    assert calib["cost"][0] > 2 * uca and min(calib["cost"]) < uca
    assert all(sd > 0 for sd in calib["cost_sd"])
    assert len(calib["drift_cost"]) == len(last) * 4 == 200  # 200 iterations a run
    # the EI runs' cost follows the filtered share, not the current one
    r2 = calib["lag_r2"]
    assert r2[1] < 0 < r2[calib["tau"]] and calib["tau"] >= 10


def test_curve_interpolates_and_extends_the_first_slope(surrogate, calib):
    s, c = calib["shares"], calib["cost"]
    assert surrogate._curve(calib, "cost", s[1]) == pytest.approx(c[1])
    middle = surrogate._curve(calib, "cost", (s[0] + s[1]) / 2)
    assert middle == pytest.approx((c[0] + c[1]) / 2)
    below = surrogate._curve(calib, "cost", s[0] - 0.1)
    assert below == pytest.approx(c[0] + (c[0] - c[1]) / (s[1] - s[0]) * 0.1)


def test_a_fixed_split_settles_at_its_cost_and_the_lag_delays_it(surrogate, calib):
    run = surrogate.simulate(
        FixedAllocator([0.8, 0.2]), calib, seed=0, cost_weight=100.0, tau=calib["tau"]
    )
    target = surrogate._curve(calib, "cost", 0.8)
    assert run["final_filtered_share"] == pytest.approx(0.8, abs=0.01)
    assert run["final_cost"] == pytest.approx(target, abs=0.05)
    slow = surrogate.simulate(
        FixedAllocator([0.8, 0.2]), calib, seed=0, cost_weight=100.0, tau=1000.0
    )
    assert slow["final_filtered_share"] < 0.6  # 200 iterations of a 1000-iteration lag


def test_an_allocator_runs_and_is_seeded(surrogate, calib):
    short = {
        **calib,
        "drift_cost": calib["drift_cost"][:30],
        "drift_reward": calib["drift_reward"][:30],
    }

    def ei(seed):
        alloc = EIAllocator(2, window=5, min_share=0.1, cost_weight=100, seed=seed, grid_size=51)
        return HeldAllocator(alloc, 5)

    runs = [surrogate.simulate(ei(0), short, seed=0, cost_weight=100.0, tau=10.0) for _ in range(2)]
    assert runs[0]["shares"] == runs[1]["shares"] and len(runs[0]["shares"]) == 30
    assert all(0.1 - 1e-9 <= s <= 0.9 + 1e-9 for s in runs[0]["shares"])
