"""Read HARL's MaMuJoCo on-policy learning curves off its published figure, by pixel.

HARL (Zhong et al., *Heterogeneous-Agent Reinforcement Learning*, JMLR 25, 2024)
publishes its MaMuJoCo results as one figure only: the README's
``assets/mamujoco_on_policy_learning_curve.jpg`` (five panels of 10M steps each; the
mean curve of each method over seeds as a line, its spread as a shaded band). This
script reads, at given step counts, each method's line and the extent of its band
from the image's pixels, so that the HARL column of ``benchmarks/mamujoco_harl.py``
rests on a measurement rather than on a reading by eye. The image is not shipped
here: download it from HARL's repository and pass its path::

    python benchmarks/harl_figure.py --image mamujoco_on_policy_learning_curve.jpg \
        --steps 200000 500000 --out docs/results/mamujoco/harl_figure.json

How it reads a panel:

- the panel's frame is found from its dark border, the axes from its dashed grey
  grid lines: vertical ones at 0, 0.2, ..., 1.0 x 1e7 steps, horizontal ones at the
  labelled returns of :data:`PANELS` (lowest and highest label; the count of grid lines
  found must match, else the panel is refused);
- at the pixel column of ``steps`` (``x = x_0 + steps / 1e7 * (x_1 - x_0)``, between
  two columns: both read and interpolated), the **line** is the middle row of the
  longest run of pixels within :data:`LINE_TOLERANCE` of the method's legend colour
  (absent where another curve is drawn over it);
- the **band** runs from the line outwards while pixels carry the method's tint
  (:data:`TINTS`: blue for HAPPO, ``b - r >= 20``; green for MAPPO, ``g - r >= 20``),
  bridging gaps of up to :data:`MAX_GAP` pixels (grid lines, other curves; a step
  count that falls on a vertical grid line reads through the line's dashes). Where two
  bands overlap the tint of one can run into the other's, so the band is an
  approximate extent, the line a close one;
- values map linearly between grid lines: ``v = v_lo + (y_lo - y) / (y_lo - y_hi)
  (v_hi - v_lo)``. One pixel is 33k steps across and, for Hopper, 18 of return.

Example (Hopper's axis: grid rows 220 and 50 are returns 500 and 3500):
    >>> round(row_value(50.0, y_lo=220, y_hi=50, v_lo=500.0, v_hi=3500.0), 1)
    3500.0
    >>> round(row_value(195.0, y_lo=220, y_hi=50, v_lo=500.0, v_hi=3500.0), 1)
    941.2
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: The figure's panels: (panel row, column, lowest and highest labelled return, the
#: labels' spacing), as printed on its axes.
PANELS = {
    "Ant:4x2": (0, 0, 1000.0, 6000.0, 1000.0),
    "HalfCheetah:2x3": (0, 1, 0.0, 7000.0, 1000.0),
    "Hopper:3x1": (0, 2, 500.0, 3500.0, 500.0),
    "Walker2d:2x3": (1, 0, 0.0, 6000.0, 1000.0),
    "Walker2d:6x1": (1, 1, 0.0, 5000.0, 1000.0),
}
#: Legend colours of the lines (RGB, read off the figure's legend).
LINE_COLOURS = {"happo": (19, 11, 132), "mappo": (95, 180, 90)}
#: A pixel belongs to a method's band when this holds of its (r, g, b).
TINTS = {
    "happo": lambda r, g, b: b - r >= 20,
    "mappo": lambda r, g, b: g - r >= 20,
}
LINE_TOLERANCE = 80.0
#: The HARL commit whose figure the committed readings come from (the asset's last change).
HARL_COMMIT = "28fa39c9a2167477a9a5217acf5c9293ecad8dd0"
MAX_GAP = 6
FULL_STEPS = 1e7


def row_value(y: float, *, y_lo: float, y_hi: float, v_lo: float, v_hi: float) -> float:
    """The return at pixel row ``y``, linear between the grid rows ``y_lo`` (``v_lo``) and
    ``y_hi`` (``v_hi``)."""
    return v_lo + (y_lo - y) / (y_lo - y_hi) * (v_hi - v_lo)


def _runs(mask: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """Start and end (exclusive) of the runs of True at least ``min_len`` long."""
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return [(int(s), int(e)) for s, e in zip(starts, ends, strict=True) if e - s >= min_len]


def find_frames(image: np.ndarray, panel_rows: int = 2) -> dict[tuple[int, int], tuple]:
    """``{(row, col): (x0, x1, y0, y1)}``: the panels' frames, from their dark borders
    (``panel_rows`` rows of panels, each in its own horizontal strip of the image)."""
    dark = image.sum(-1) < 350
    height = image.shape[0]
    frames = {}
    cuts = [round(k * height / panel_rows) for k in range(panel_rows + 1)]
    for row, (top, bottom) in enumerate(zip(cuts, cuts[1:], strict=False)):
        band = dark[top:bottom]
        cols = np.nonzero(band.sum(0) > 0.35 * (bottom - top))[0]
        cols = [c for i, c in enumerate(cols) if i == 0 or c - cols[i - 1] > 2]
        for col, (x0, x1) in enumerate(zip(cols[::2], cols[1::2], strict=False)):
            rows = np.nonzero(dark[top:bottom, x0:x1].sum(1) > 0.8 * (x1 - x0))[0] + top
            rows = [r for i, r in enumerate(rows) if i == 0 or r - rows[i - 1] > 2]
            if len(rows) >= 2:
                frames[(row, col)] = (int(x0), int(x1), int(rows[0]), int(rows[-1]))
    return frames


def grid_lines(image: np.ndarray, frame) -> tuple[list[int], list[int]]:
    """Columns and rows of the dashed grey grid lines inside ``frame``."""
    x0, x1, y0, y1 = frame
    inside = image[y0 + 2 : y1 - 1, x0 + 3 : x1 - 2]
    r, g, b = inside[..., 0], inside[..., 1], inside[..., 2]
    total = inside.sum(-1)
    grey = (abs(r - g) < 20) & (abs(g - b) < 20) & (total > 150) & (total < 600)
    cols = [x0 + 3 + s for s, e in _runs(grey.sum(0) > 0.15 * grey.shape[0], 1)]
    rows = [y0 + 2 + s for s, e in _runs(grey.sum(1) > 0.15 * grey.shape[1], 1)]
    return cols, rows


def read_column(image: np.ndarray, x: int, method: str, y_range: tuple[int, int]) -> dict:
    """The line's row and the band's rows at column ``x`` (None where the line is absent)."""
    y0, y1 = y_range
    column = image[y0:y1, x].astype(int)
    distance = np.linalg.norm(column - np.array(LINE_COLOURS[method]), axis=-1)
    near = distance < LINE_TOLERANCE
    runs = _runs(near, 2)
    if not runs:
        return {"line": None, "band": None}
    s, e = max(runs, key=lambda run: run[1] - run[0])
    line = y0 + (s + e - 1) / 2
    tinted = np.array([TINTS[method](*px) for px in column]) | near
    lo = hi = int(round(line)) - y0

    def extend(start: int, step: int) -> int:
        edge, gap, i = start, 0, start + step
        while 0 <= i < len(tinted) and gap <= MAX_GAP:
            if tinted[i]:
                edge, gap = i, 0
            else:
                gap += 1
            i += step
        return edge

    hi, lo = extend(hi, -1), extend(lo, +1)
    return {"line": line, "band": (y0 + hi, y0 + lo)}


def _interpolated(image, x: float, method: str, y_range) -> dict:
    """:func:`read_column` at the two columns around ``x``, linearly between them."""
    left, right = int(np.floor(x)), int(np.floor(x)) + 1
    a, b = read_column(image, left, method, y_range), read_column(image, right, method, y_range)
    if a["line"] is None or b["line"] is None:
        return a if x - left < 0.5 else b
    w = x - left
    return {
        "line": (1 - w) * a["line"] + w * b["line"],
        "band": tuple((1 - w) * p + w * q for p, q in zip(a["band"], b["band"], strict=True)),
    }


def read_figure(
    image: np.ndarray,
    steps: list[int],
    methods=("happo", "mappo"),
    *,
    panels: dict = PANELS,
    panel_rows: int = 2,
) -> list[dict]:
    """Rows ``{task, method, steps, line, band_low, band_high}`` for every panel of
    ``panels`` (returns, rounded to 10)."""
    frames = find_frames(image, panel_rows)
    rows = []
    for task, (row, col, v_lo, v_hi, spacing) in panels.items():
        if (row, col) not in frames:
            raise ValueError(f"{task}: no panel frame found at row {row}, column {col}")
        frame = frames[(row, col)]
        cols, grid_rows = grid_lines(image, frame)
        labels = round((v_hi - v_lo) / spacing) + 1
        if len(cols) != 6 or len(grid_rows) != labels:
            raise ValueError(
                f"{task}: expected 6 vertical and {labels} horizontal grid lines, found "
                f"{len(cols)} and {len(grid_rows)}"
            )
        axis = dict(y_lo=grid_rows[-1], y_hi=grid_rows[0], v_lo=v_lo, v_hi=v_hi)
        for method in methods:
            for n in steps:
                x = cols[0] + n / FULL_STEPS * (cols[-1] - cols[0])
                got = _interpolated(image, x, method, (frame[2] + 2, frame[3] - 1))
                line, band = got["line"], got["band"] or (None, None)
                rows.append(
                    {
                        "task": task,
                        "method": method,
                        "steps": n,
                        "line": _value(line, axis),
                        "band_low": _value(band[1], axis),
                        "band_high": _value(band[0], axis),
                    }
                )
    return rows


def _value(y: float | None, axis: dict) -> float | None:
    return None if y is None else round(row_value(y, **axis), -1)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", required=True, help="HARL's mamujoco_on_policy_learning_curve")
    parser.add_argument("--steps", type=int, nargs="+", default=[100_000, 200_000, 500_000])
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    bad = [n for n in args.steps if not 0 <= n <= FULL_STEPS]
    if bad:
        parser.error(f"--steps must lie in [0, {int(FULL_STEPS)}], got {bad}")
    from PIL import Image

    image = np.asarray(Image.open(args.image).convert("RGB")).astype(int)
    rows = read_figure(image, args.steps)
    print("| task | method | steps | line | band |")
    print("|---|---|---|---|---|")
    for r in rows:
        band = "-" if r["band_low"] is None else f"{r['band_low']:.0f} to {r['band_high']:.0f}"
        line = "-" if r["line"] is None else f"{r['line']:.0f}"
        print(f"| {r['task']} | {r['method']} | {r['steps']} | {line} | {band} |")
    if args.out:
        record = {
            "command": f"python benchmarks/harl_figure.py --image {Path(args.image).name} "
            f"--steps {' '.join(map(str, args.steps))}",
            "image": f"PKU-MARL/HARL assets/{Path(args.image).name} (commit {HARL_COMMIT})",
            "rows": rows,
        }
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
