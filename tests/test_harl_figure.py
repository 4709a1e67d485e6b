"""benchmarks/harl_figure.py reads a curve and its band off a figure drawn as HARL's is."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


@pytest.fixture(scope="module")
def harl_figure():
    path = Path(__file__).parents[1] / "benchmarks" / "harl_figure.py"
    spec = importlib.util.spec_from_file_location("harl_figure", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _panel_image(tmp_path, line, half_width):
    """One panel as HARL draws them: dark frame, dashed grey grid at 0, 0.2, ..., 1 x 1e7
    steps and at returns 500 to 3500, a blue line with a light blue band."""
    steps = np.linspace(0, 1e7, 400)
    fig, ax = plt.subplots(figsize=(4, 3), dpi=100)
    ax.fill_between(steps, line(steps) - half_width, line(steps) + half_width, color="#c8c8ff")
    ax.plot(steps, line(steps), color=(19 / 255, 11 / 255, 132 / 255), lw=1.5)
    ax.set_xlim(-0.04e7, 1.04e7)
    ax.set_ylim(300, 3700)
    ax.set_xticks(np.linspace(0, 1e7, 6))
    ax.set_yticks(np.arange(500, 3501, 500))
    ax.grid(True, color="#999999", linestyle="-.", lw=0.8)
    for side in ax.spines.values():
        side.set_color("black")
        side.set_linewidth(1.5)
    fig.savefig(tmp_path / "panel.png")
    plt.close(fig)
    from PIL import Image

    return np.asarray(Image.open(tmp_path / "panel.png").convert("RGB")).astype(int)


def test_reads_the_line_and_the_band_at_a_step_count(harl_figure, tmp_path):
    def line(steps):
        return 500 + 2500 * steps / 1e7

    image = _panel_image(tmp_path, line, half_width=300)
    panels = {"Hopper:3x1": (0, 0, 500.0, 3500.0, 500.0)}
    rows = harl_figure.read_figure(
        image, [3_000_000, 5_000_000], ("happo",), panels=panels, panel_rows=1
    )
    for row in rows:
        expected = line(row["steps"])
        assert row["line"] == pytest.approx(expected, abs=40)
        assert row["band_low"] == pytest.approx(expected - 300, abs=60)
        assert row["band_high"] == pytest.approx(expected + 300, abs=60)
    # a method whose line is not drawn is absent, not read from another curve
    missing = harl_figure.read_figure(image, [5_000_000], ("mappo",), panels=panels, panel_rows=1)
    assert missing[0]["line"] is None and missing[0]["band_low"] is None


def test_a_panel_whose_grid_does_not_match_its_labels_is_refused(harl_figure, tmp_path):
    image = _panel_image(tmp_path, lambda s: 2000 + 0 * s, half_width=100)
    wrong = {"Hopper:3x1": (0, 0, 0.0, 3500.0, 500.0)}  # 8 labels, the panel has 7 lines
    with pytest.raises(ValueError, match="expected 6 vertical and 8 horizontal"):
        harl_figure.read_figure(image, [1_000_000], ("happo",), panels=wrong, panel_rows=1)


def test_docstring_examples(harl_figure):
    import doctest

    result = doctest.testmod(harl_figure)
    assert result.attempted >= 2 and result.failed == 0
