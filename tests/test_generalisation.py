"""Held-out scene variants (torchrl_collab.generalisation) and benchmarks/generalisation.py."""

import json

import pytest
import torch

from torchrl_collab.generalisation import HELD_OUT, SceneVariant, training_coverage
from torchrl_collab.training import TrainConfig


def test_every_variant_builds_with_the_dimensions_it_names():
    for variant in HELD_OUT["gate"]:
        scene = variant.build()
        if variant.family:
            layout = scene.sample_layout(500, torch.Generator().manual_seed(0))
            lower, upper = (
                layout.centre[:, 0, 1] + layout.half_size[:, 0, 1],
                (layout.centre[:, 1, 1] - layout.half_size[:, 1, 1]),
            )
            low, high = variant.dims["width"]
            assert low - 1e-9 <= float((upper - lower).min())
            assert float((upper - lower).max()) <= high + 1e-9
            offset = (upper + lower) / 2
            assert float(offset.abs().max()) <= variant.dims["offset"][1] + 1e-9
        else:
            assert scene.extras["gate_width"] == variant.dims["width"]
            assert scene.extras["gate_depth"] == variant.dims["depth"]
            assert scene.extras["gate_offset"] == variant.dims["offset"]
    for variant in HELD_OUT["corridor"]:
        assert variant.build().name.startswith("corridor")


def test_coverage_names_the_dimension_outside_the_training_ranges():
    family = TrainConfig(scene="gate", randomise_scene=True)
    cover = {v.name: training_coverage(v, family) for v in HELD_OUT["gate"]}
    assert cover["held-out gates 1.2-1.6 x 0.6-1.4, offset +-0.5"] == "inside"
    assert cover["gate 1.5 x 0.8 (paper)"] == "inside"
    assert cover["deeper: 1.5 x 1.7"] == "outside: depth 1.7 not in [0.4, 1.4]"
    assert cover["farther off centre: 1.5 x 0.8 at y = 1.3"].startswith("outside: offset 1.3")
    # a narrower training range leaves the held-out family partly outside
    narrow = TrainConfig(scene="gate", randomise_scene=True, gate_width_range=(1.3, 2.0))
    assert training_coverage(HELD_OUT["gate"][0], narrow) == (
        "outside: width [1.2, 1.6] not in [1.3, 2]"
    )
    corridor = TrainConfig(scene="corridor", randomise_scene=True)
    assert training_coverage(HELD_OUT["corridor"][3], corridor) == (
        "outside: corner_deg 80 not in [90, 150]"
    )
    assert training_coverage(HELD_OUT["gate"][0], TrainConfig()) == "not trained on the family"


def test_a_variant_of_an_unknown_scene_lists_the_valid_ones():
    with pytest.raises(ValueError, match=r"scene must be one of \['corridor', 'forest'"):
        SceneVariant("x", "maze", {})
    with pytest.raises(ValueError, match="width must lie in"):
        SceneVariant("x", "gate", {"width": 0.2}).build()


def test_benchmark_evaluates_a_family_checkpoint_on_every_variant(
    tmp_path, capsys, load_recipe, load_benchmark
):
    run = tmp_path / "run"
    tiny = "--num-envs 4 --rollout-steps 25 --total-frames 100 --eval-trials 1 --no-progress"
    tiny += " --hidden 16 16 --epochs 1 --minibatches 1 --randomise-scene --range-rays 8"
    load_recipe("gate_happo").main(tiny.split() + ["--run-dir", str(run)])
    out = tmp_path / "table.json"
    bench = load_benchmark("generalisation")
    rows = bench.main(
        ["--checkpoint", str(run / "checkpoint.pt"), "--trials", "2", "--json", str(out)]
    )
    assert [r["variant"] for r in rows] == [v.name for v in HELD_OUT["gate"]]
    assert all(r["trials"] == 2 and 0 <= r["collision_rate"] <= 100 for r in rows)
    assert rows[0]["scene"] == "gate_family" and rows[1]["scene"] == "gate"
    assert rows[3]["coverage"] == "outside: width 1.1 not in [1.2, 2]"
    assert json.loads(out.read_text())["rows"] == rows
    assert "| narrower: 1.1 x 0.8 | outside: width 1.1" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(["--checkpoint", str(tmp_path / "missing.pt")])
    assert "--checkpoint: no such file" in capsys.readouterr().err
