"""Figures of a run (matplotlib, PNG): training curves, trajectories, what the allocator did.

- :func:`plot_training_curves`: mean episode reward and cost during training,
  one curve per method (the paper's Fig. 2).
- :func:`plot_constraint`: the team's episode cost ``J_C`` against its limit
  ``u`` over training, beside the multipliers that enforce it.
- :func:`plot_trajectories`: top-down payload paths of evaluation trials over
  the scene's obstacles (the paper's Fig. 3(b)).
- :func:`plot_allocation`: budget shares and Lagrange multipliers per agent
  over training.
- :func:`plot_contact_atlas`: every contact of an evaluation, coloured by team
  part, over the scene and the payload paths.
- :func:`plot_split_sweep`: the objective ``F`` and the safety figures against a fixed
  budget split, with the EI allocator's shares over training on top.

matplotlib is an optional dependency (``pip install -e ".[plot]"``); it is
imported when a figure is drawn, with the non-interactive Agg backend.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from torchrl_collab.envs.scenes import Obstacle, ObstacleGeometry, TransportScene, make_scene

#: Colours of the team parts in the contact atlas (robots in order, then the rod(s)).
PART_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")
PART_MARKERS = ("o", "s", "^", "D", "v")
ROD_COLOUR = "magenta"


def _pyplot():
    try:
        import matplotlib
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError('plotting needs matplotlib: pip install -e ".[plot]"') from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_training_curves(
    curves: Mapping[str, Mapping[str, Sequence[float]]], path: str | Path, *, title: str = ""
) -> Path:
    """Mean episode reward (left) and cost (right) against frames, one line per method.

    Args:
        curves: ``{method: {"frames": [...], "reward": [...], "cost": [...]}}``; with
            ``"reward_low"`` / ``"reward_high"`` (and ``"cost_low"`` / ``"cost_high"``) the
            band between them is shaded (e.g. an interval over training seeds).
        path: the PNG to write.

    Examples:
        >>> import tempfile, os
        >>> out = os.path.join(tempfile.mkdtemp(), "curves.png")
        >>> plot_training_curves({"ours": {"frames": [0, 1], "reward": [0, 2], "cost": [3, 1]}},
        ...                      out).name
        'curves.png'
    """
    plt = _pyplot()
    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(10, 3.8))
    for method, curve in curves.items():
        frames = list(curve["frames"])
        for ax, key in ((ax_r, "reward"), (ax_c, "cost")):
            (line,) = ax.plot(frames, list(curve[key]), label=method)
            if f"{key}_low" in curve and f"{key}_high" in curve:
                ax.fill_between(
                    frames,
                    list(curve[f"{key}_low"]),
                    list(curve[f"{key}_high"]),
                    color=line.get_color(),
                    alpha=0.2,
                    linewidth=0,
                )
    ax_r.set(xlabel="frames", ylabel="mean episode reward", title="reward")
    ax_c.set(xlabel="frames", ylabel="mean episode cost", title="cost")
    for ax in (ax_r, ax_c):
        ax.grid(alpha=0.3)
    ax_c.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _draw_obstacle(ax, obstacle: Obstacle, centre=None, **style) -> None:
    from matplotlib import patches, transforms

    cx, cy = centre if centre is not None else obstacle.centre
    if obstacle.kind == "cylinder":
        ax.add_patch(patches.Circle((cx, cy), obstacle.size[0], **style))
        return
    hx, hy = obstacle.size
    rect = patches.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, **style)
    rect.set_transform(transforms.Affine2D().rotate_around(cx, cy, obstacle.yaw) + ax.transData)
    ax.add_patch(rect)


def _draw_geometry(ax, geometry: ObstacleGeometry, **style) -> None:
    """Each obstacle of ``geometry``: once where every env has it in the same place and size,
    else every env's, faint (a scene family's or the forest's per-trial obstacles)."""
    envs = geometry.centre.shape[0]
    for k in range(len(geometry.labels)):
        centre, half, yaw = geometry.centre[:, k], geometry.half_size[:, k], geometry.yaw[:, k]
        same = bool(
            torch.allclose(centre, centre[:1])
            and torch.allclose(half, half[:1])
            and torch.allclose(yaw, yaw[:1])
        )
        alpha = 1.0 if same else max(0.06, 1.5 / envs)
        for e in range(1 if same else envs):
            if bool(geometry.cylinder[k]):
                obstacle = Obstacle("cylinder", (0.0, 0.0), (float(half[e, 0]),))
            else:
                obstacle = Obstacle("box", (0.0, 0.0), tuple(half[e].tolist()), float(yaw[e]))
            _draw_obstacle(ax, obstacle, tuple(centre[e].tolist()), alpha=alpha, **style)


def draw_scene(
    ax,
    scene: str | TransportScene,
    *,
    layout: torch.Tensor | None = None,
    geometry: ObstacleGeometry | None = None,
    arrival_radius: float = 0.5,
) -> None:
    """Draw a scene's obstacles, start region and destination on ``ax`` (top-down, metres).

    ``layout`` (``[k, 2]``) places the movable obstacles (the forest's trees) of one env;
    ``geometry`` (an evaluation's ``obstacles``) draws the obstacles as the envs
    simulated them instead, those that differ between envs faint.
    """
    from matplotlib import patches

    scene = make_scene(scene)
    style = dict(facecolor="#8c6d4f", edgecolor="none")
    if geometry is not None:
        _draw_geometry(ax, geometry, **style)
    else:
        for obstacle in scene.obstacles:
            _draw_obstacle(ax, obstacle, **style)
        for k, obstacle in enumerate(scene.movable):
            centre = None if layout is None else tuple(layout[k].tolist())
            _draw_obstacle(ax, obstacle, centre, **style)
    (sx, sy), (hx, hy) = scene.start.centre, scene.start.half_extent
    ax.add_patch(
        patches.Rectangle(
            (sx - hx, sy - hy),
            2 * hx,
            2 * hy,
            fill=False,
            linestyle="--",
            edgecolor="tab:blue",
            label="start region",
        )
    )
    ax.add_patch(
        patches.Circle(
            scene.destination,
            arrival_radius,
            fill=False,
            edgecolor="tab:green",
            linewidth=1.5,
            label="destination",
        )
    )
    x0, x1, y0, y1 = scene.bounds
    ax.set_xlim(x0 - 0.3, x1 + 0.3)
    ax.set_ylim(y0 - 0.3, y1 + 0.3)
    ax.set_aspect("equal")


def plot_trajectories(
    result,
    path: str | Path,
    *,
    scene: str | TransportScene | None = None,
    max_trials: int = 6,
    arrival_radius: float = 0.5,
    title: str = "",
) -> Path:
    """Payload paths (red: success, black: collided or late) of the first ``max_trials``
    trials of an :class:`~torchrl_collab.evaluation.EvaluationResult`, and the robots'
    start and end positions, over the scene.

    Forest trials each have their own layout, so each trial gets its own panel there.
    """
    plt = _pyplot()
    scene = make_scene(scene if scene is not None else _scene_of(result))
    k = min(max_trials, result.trials)
    per_trial = result.obstacle_layout is not None
    panels = k if per_trial else 1
    cols = min(panels, 3)
    rows = math.ceil(panels / cols)
    x0, x1, y0, y1 = scene.bounds
    width = 4.5 * cols
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(width, width / cols * (y1 - y0) / (x1 - x0) * rows + 0.8),
        squeeze=False,
    )
    for p, ax in enumerate(axes.flat):
        if p >= panels:
            ax.axis("off")
            continue
        layout = result.obstacle_layout[p] if per_trial else None
        obstacles = getattr(result, "obstacles", None)
        geometry = obstacles.select(p) if per_trial and obstacles is not None else None
        draw_scene(ax, scene, layout=layout, geometry=geometry, arrival_radius=arrival_radius)
        for t in [p] if per_trial else range(k):
            ok = bool(result.arrived[t])
            payload = result.payload_paths[t]
            ax.plot(
                payload[:, 0],
                payload[:, 1],
                color="tab:red" if ok else "black",
                linewidth=1.5,
                alpha=0.9,
            )
            robots = result.robot_paths[t]
            for end, marker in ((0, "o"), (-1, "s")):
                ax.plot(
                    robots[end, :, 0],
                    robots[end, :, 1],
                    color="tab:blue",
                    linewidth=0.8,
                    marker=marker,
                    markersize=3,
                )
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        title or f"{scene.name}: payload paths (red: success, black: failure)", fontsize=10
    )
    fig.tight_layout()
    return _save(fig, path)


def plot_contact_atlas(
    result,
    path: str | Path,
    *,
    scene: str | TransportScene | None = None,
    arrival_radius: float = 0.5,
    title: str = "",
) -> Path:
    """The contact atlas of an evaluation in one picture.

    Every trial's payload path (thin: red success, grey failure) over the scene,
    the obstacles as the trials simulated them, and on top one dot per contact
    event (:class:`~torchrl_collab.contact_atlas.ContactAtlas`) coloured by team
    part, with the events per part in the legend.

    Args:
        result: an :class:`~torchrl_collab.evaluation.EvaluationResult` of
            ``evaluate(..., contacts=True)``.
        path: the PNG to write.

    Examples:
        >>> import os, tempfile, torch
        >>> from torchrl_collab.evaluation import evaluate
        >>> def still(td):
        ...     return td.set(("agents", "action"), torch.zeros(*td.batch_size, 2, 3))
        >>> result = evaluate(still, trials=2, seed=0, contacts=True)
        >>> plot_contact_atlas(result, os.path.join(tempfile.mkdtemp(), "atlas.png")).name
        'atlas.png'
    """
    atlas = result.contacts
    if atlas is None:
        raise ValueError(
            "plot_contact_atlas: result has no contacts; use evaluate(..., contacts=True)"
        )
    plt = _pyplot()
    scene = make_scene(scene if scene is not None else _scene_of(result))
    x0, x1, y0, y1 = scene.bounds
    fig, ax = plt.subplots(figsize=(9, 9 * (y1 - y0) / (x1 - x0) + 0.9))
    draw_scene(ax, scene, geometry=result.obstacles, arrival_radius=arrival_radius)
    for t in range(result.trials):
        ok = bool(result.arrived[t])
        payload = result.payload_paths[t]
        ax.plot(
            payload[:, 0],
            payload[:, 1],
            color="tab:red" if ok else "0.45",
            linewidth=0.6,
            alpha=0.5,
            zorder=2,
        )
    counts = atlas.counts()
    for p, name in enumerate(atlas.part_names):
        robot = p < atlas.n_robots
        colour = PART_COLOURS[p % len(PART_COLOURS)] if robot else ROD_COLOUR
        marker = PART_MARKERS[p % len(PART_MARKERS)] if robot else "x"
        where = atlas.position[atlas.part == p]
        paint = dict(facecolors="none", edgecolors=colour) if robot else dict(color=colour)
        ax.scatter(
            where[:, 0],
            where[:, 1],
            s=14,
            marker=marker,
            linewidths=0.9,
            alpha=0.8,
            **paint,
            label=f"{name}: {counts[name]} events",
            zorder=3,
        )
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=3, frameon=False)
    ax.set_xticks([])
    ax.set_yticks([])
    touched = 100.0 * result.collided.float().mean().item()
    ax.set_title(
        title
        or f"{scene.name}: {len(atlas)} contact events in {result.trials} trials "
        f"({touched:.0f} % collided)",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)


def plot_allocation(history: Mapping[str, Sequence], path: str | Path, *, title: str = "") -> Path:
    """Budget shares and Lagrange multipliers of each agent over training.

    Args:
        history: ``{"frames": [...], "shares": [[s_0, s_1, ...], ...],
            "lambdas": [[l_0, l_1, ...], ...]}`` (``lambdas`` optional).
        path: the PNG to write.
    """
    plt = _pyplot()
    frames = list(history["frames"])
    shares = torch.as_tensor(history["shares"], dtype=torch.float64)
    lambdas = history.get("lambdas")
    n_axes = 2 if lambdas is not None and len(lambdas) else 1
    fig, axes = plt.subplots(1, n_axes, figsize=(5 * n_axes, 3.6), squeeze=False)
    for i in range(shares.shape[-1]):
        axes[0, 0].plot(frames, shares[:, i], label=f"agent {i}")
    axes[0, 0].set(
        xlabel="frames", ylabel="share of the budget d", title="budget shares", ylim=(-0.02, 1.02)
    )
    if n_axes == 2:
        lam = torch.as_tensor(lambdas, dtype=torch.float64)
        for i in range(lam.shape[-1]):
            axes[0, 1].plot(frames, lam[:, i], label=f"agent {i}")
        axes[0, 1].set(xlabel="frames", ylabel="lambda", title="Lagrange multipliers")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


#: iterations the split sweep's top panel averages each seed's EI share over
SHARE_WINDOW = 10


def share_band(history: Sequence[Mapping], *, window: int):
    """Each seed's share smoothed by a trailing mean over ``window`` iterations, then the
    mean and range over seeds at each iteration: ``(frames, mean, low, high)`` (arrays over
    the iterations every seed has), or ``None`` without any.

    ``smoothed_t = mean(share_{t-w+1..t})`` (fewer at the start), ``w = window``.

    Examples:
        >>> runs = [{"seed": 0, "frames": [1, 2, 3], "share": [0.2, 0.4, 0.6]},
        ...         {"seed": 1, "frames": [1, 2, 3, 4], "share": [0.6, 0.6, 0.6, 0.6]}]
        >>> frames, mean, low, high = share_band(runs, window=2)
        >>> frames.tolist(), mean.round(2).tolist(), low.round(2).tolist(), high.round(2).tolist()
        ([1, 2, 3], [0.4, 0.45, 0.55], [0.2, 0.3, 0.5], [0.6, 0.6, 0.6])
    """
    runs = [r for r in history if len(r.get("share", ()))]
    if not runs:
        return None
    length = min(len(r["share"]) for r in runs)
    shares = np.array([np.asarray(r["share"][:length], dtype=float) for r in runs])
    cumulative = np.cumsum(np.pad(shares, ((0, 0), (1, 0))), axis=1)
    steps = np.arange(1, length + 1)
    start = np.maximum(steps - window, 0)
    smoothed = (cumulative[:, steps] - cumulative[:, start]) / (steps - start)
    frames = np.asarray(runs[0]["frames"][:length])
    return frames, smoothed.mean(0), smoothed.min(0), smoothed.max(0)


def plot_split_sweep(sweep: Mapping, path: str | Path, *, title: str = "") -> Path:
    """The split sweep (``benchmarks/split_sweep.py``): against the share of agent 0,
    the EI allocator's shares over training (top: per EI arm the mean over seeds of each
    seed's :data:`SHARE_WINDOW`-iteration running mean, with the seeds' range shaded; frames
    upwards), then ``F``, collision % and arrival % of each fixed split with its interval
    (UCA, the share 0.5, marked), and each EI arm at its final share (horizontal bar: that
    share's interval over seeds).

    Args:
        sweep: ``{"arms": {arm: {"share": s or None, "F" | "collision_rate" |
            "arrival_rate": {"estimate", "ci_low", "ci_high"}}}, "ei_arms": {arm:
            {"final_share": {...}, "share_history": [{"seed", "frames", "share"}]}}}``
            (or the one EI arm's entry as ``"ei"``).
        path: the PNG to write.

    Examples:
        >>> import tempfile, os
        >>> point = lambda v: {"estimate": v, "ci_low": v - 1, "ci_high": v + 1}
        >>> arms = {a: {"share": s, "F": point(s), "collision_rate": point(1.0),
        ...             "arrival_rate": point(90.0)} for a, s in (("fixed0.30", 0.3), ("uca", 0.5))}
        >>> arms["ei"] = {**arms["uca"], "share": None}
        >>> ei = {"final_share": point(0.4), "share_history": [
        ...     {"seed": 0, "frames": [1, 2], "share": [0.5, 0.4]}]}
        >>> out = os.path.join(tempfile.mkdtemp(), "sweep.png")
        >>> plot_split_sweep({"arms": arms, "ei": ei}, out).name
        'sweep.png'
    """
    plt = _pyplot()
    fig, axes = plt.subplots(
        4, 1, figsize=(6.5, 10), sharex=True, gridspec_kw={"height_ratios": [1.2, 1, 1, 1]}
    )
    arms = sweep["arms"]
    fixed = sorted(
        ((a, v) for a, v in arms.items() if v.get("share") is not None), key=lambda x: x[1]["share"]
    )
    ei_arms = sweep.get("ei_arms") or ({"ei": sweep["ei"]} if sweep.get("ei") else {})
    colours = ("tab:red", "tab:purple", "tab:brown", "tab:pink")
    top, drawn = axes[0], False
    for k, (arm, ei) in enumerate(ei_arms.items()):
        band = share_band(ei.get("share_history", []), window=SHARE_WINDOW)
        if band is None:
            continue
        drawn = True
        frames, mean, low, high = band
        colour = colours[k % len(colours)]
        top.fill_betweenx(frames, low, high, color=colour, alpha=0.15, lw=0)
        top.plot(
            mean, frames, color=colour, lw=1.2, label=f"{arm} ({len(ei['share_history'])} seeds)"
        )
    top.axvline(0.5, color="tab:green", lw=0.8, ls="--")
    top.set(
        ylabel="frames",
        title=f"EI's share of agent 0 ({SHARE_WINDOW}-iteration mean, range over seeds)",
    )
    if drawn:
        top.legend(fontsize=7)

    def interval(entry):
        e = entry.get("estimate")
        lo = e if entry.get("ci_low") is None else entry["ci_low"]
        hi = e if entry.get("ci_high") is None else entry["ci_high"]
        return e, lo, hi

    panels = (("F", "F = w1 J_R - w2 J_C (end of training)"), ("collision_rate", "collision %"))
    panels += (("arrival_rate", "arrival %"),)
    for ax, (key, label) in zip(axes[1:], panels, strict=True):
        xs, ys, lows, highs = [], [], [], []
        for _, entry in fixed:
            e, lo, hi = interval(entry.get(key) or {})
            if e is None:
                continue
            xs.append(entry["share"])
            ys.append(e)
            lows.append(e - lo)
            highs.append(hi - e)
        ax.errorbar(xs, ys, yerr=[lows, highs], fmt="o-", capsize=3, label="fixed split")
        if "uca" in arms and (arms["uca"].get(key) or {}).get("estimate") is not None:
            e, lo, hi = interval(arms["uca"][key])
            ax.errorbar(
                [0.5],
                [e],
                yerr=[[e - lo], [hi - e]],
                fmt="s",
                color="tab:green",
                capsize=3,
                label="UCA (0.5)",
            )
        for k, (arm, ei) in enumerate(ei_arms.items()):
            final = ei.get("final_share") or {}
            if arm not in arms or final.get("estimate") is None:
                continue
            e, lo, hi = interval(arms[arm].get(key) or {})
            s, s_lo, s_hi = interval(final)
            if e is not None:
                ax.errorbar(
                    [s],
                    [e],
                    xerr=[[s - s_lo], [s_hi - s]],
                    yerr=[[e - lo], [hi - e]],
                    fmt="D",
                    color=colours[k % len(colours)],
                    capsize=3,
                    label=f"{arm} (final share)",
                )
        ax.set(ylabel=label)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    axes[-1].set(xlabel="budget share of agent 0 (robot 0)", xlim=(0.0, 1.0))
    top.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _scene_of(result) -> TransportScene | str:
    """The scene an evaluation ran on (its variant or family where recorded), else its name."""
    spec = getattr(result, "scene_spec", None)
    return spec if spec is not None else result.scene


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def plot_constraint(
    history: Mapping[str, Sequence], path: str | Path, *, cost_limit: float, title: str = ""
) -> Path:
    """The episode cost ``J_C`` against the limit ``u`` (left), the multipliers (right).

    Args:
        history: ``{"frames": [...], "cost": [...], "lambdas": [[l_0, l_1, ...], ...]}``
            (``lambdas`` optional): ``cost`` is the mean episode cost of each
            iteration's finished episodes.
        path: the PNG to write.

    Keyword Args:
        cost_limit: ``u``, drawn as a horizontal line.

    Examples:
        >>> import tempfile, os
        >>> out = os.path.join(tempfile.mkdtemp(), "constraint.png")
        >>> plot_constraint({"frames": [1, 2], "cost": [9.0, 1.5], "lambdas": [[0, 0], [1, 2]]},
        ...                 out, cost_limit=2.0).name
        'constraint.png'
    """
    plt = _pyplot()
    frames = list(history["frames"])
    lambdas = history.get("lambdas")
    n_axes = 2 if lambdas is not None and len(lambdas) else 1
    fig, axes = plt.subplots(1, n_axes, figsize=(5 * n_axes, 3.6), squeeze=False)
    ax = axes[0, 0]
    ax.plot(frames, list(history["cost"]), label="J_C (episode cost)")
    ax.axhline(cost_limit, color="k", linestyle="--", label=f"u = {cost_limit:g}")
    ax.set(xlabel="frames", ylabel="mean episode cost", title="the constraint J_C <= u")
    if n_axes == 2:
        lam = torch.as_tensor(lambdas, dtype=torch.float64)
        for i in range(lam.shape[-1]):
            axes[0, 1].plot(frames, lam[:, i], label=f"agent {i}")
        axes[0, 1].set(xlabel="frames", ylabel="lambda", title="Lagrange multipliers")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
