"""Held-out scene variants: does a policy trained on a scene family handle the narrow
place in front of it, or only the ones it was trained on?

A :class:`SceneVariant` is one evaluation scene: a scene with fixed dimensions (the
paper's, or sizes outside the training ranges) or a family drawn per trial within
held-out ranges. :data:`HELD_OUT` lists, per family, the variants of the README's
generalisation table; :func:`training_coverage` says, for a training config, whether
each variant lies inside the ranges it was trained on. ``benchmarks/generalisation.py``
evaluates a checkpoint on them and writes the table.

Examples:
    >>> from torchrl_collab.training import TrainConfig
    >>> variant = HELD_OUT["gate"][1]
    >>> variant.name, variant.build().name
    ('gate_narrow 1.2 x 1.2 (paper, real world)', 'gate')
    >>> training_coverage(variant, TrainConfig(scene="gate", randomise_scene=True))
    'inside'
    >>> training_coverage(HELD_OUT["gate"][3], TrainConfig(scene="gate", randomise_scene=True))
    'outside: width 1.1 not in [1.2, 2]'
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torchrl_collab.envs.scenes import SCENE_FAMILIES, SCENES, TransportScene


@dataclass(frozen=True)
class SceneVariant:
    """One evaluation scene: ``SCENES[scene](**dims)``, or with ``family``
    ``SCENE_FAMILIES[scene](**dims)`` with ``dims`` as ``(low, high)`` ranges.

    ``dims`` names every dimension the family draws (so that
    :func:`training_coverage` can check each one), in the scene function's units (m,
    degrees).
    """

    name: str
    scene: str
    dims: dict = field(default_factory=dict)
    family: bool = False

    def __post_init__(self):
        table = SCENE_FAMILIES if self.family else SCENES
        if self.scene not in table:
            kind = "SCENE_FAMILIES" if self.family else "SCENES"
            raise ValueError(f"scene must be one of {sorted(table)} ({kind}), got {self.scene!r}")

    def build(self) -> TransportScene:
        """The scene (its dimensions are checked by the scene function)."""
        table = SCENE_FAMILIES if self.family else SCENES
        return table[self.scene](**self.dims)

    def ranges(self) -> dict[str, tuple[float, float]]:
        """Each dimension as a ``(low, high)`` range (a fixed value ``v`` is ``(v, v)``)."""
        return {
            key: tuple(float(v) for v in value) if self.family else (float(value),) * 2
            for key, value in self.dims.items()
        }


#: The variants of the generalisation table, per family (by its scene's name). The gate's
#: held-out family is the one of issue 10's figure (widths 1.2 to 1.6 m, depths 0.6 to 1.4
#: m, lateral offsets up to 0.5 m, each trial its own unseen draw); then the paper's two
#: gates, and gates one step outside the default training ranges in each dimension.
HELD_OUT: dict[str, tuple[SceneVariant, ...]] = {
    "gate": (
        SceneVariant(
            "held-out gates 1.2-1.6 x 0.6-1.4, offset +-0.5",
            "gate",
            {"width": (1.2, 1.6), "depth": (0.6, 1.4), "offset": (-0.5, 0.5)},
            family=True,
        ),
        SceneVariant(
            "gate_narrow 1.2 x 1.2 (paper, real world)",
            "gate",
            {"width": 1.2, "depth": 1.2, "offset": 0.0},
        ),
        SceneVariant("gate 1.5 x 0.8 (paper)", "gate", {"width": 1.5, "depth": 0.8, "offset": 0.0}),
        SceneVariant("narrower: 1.1 x 0.8", "gate", {"width": 1.1, "depth": 0.8, "offset": 0.0}),
        SceneVariant("deeper: 1.5 x 1.7", "gate", {"width": 1.5, "depth": 1.7, "offset": 0.0}),
        SceneVariant(
            "farther off centre: 1.5 x 0.8 at y = 1.3",
            "gate",
            {"width": 1.5, "depth": 0.8, "offset": 1.3},
        ),
        SceneVariant(
            "narrow, deep and off centre: 1.2 x 1.4 at y = -0.5",
            "gate",
            {"width": 1.2, "depth": 1.4, "offset": -0.5},
        ),
    ),
    "corridor": (
        SceneVariant(
            "held-out corridors 1.2-1.5 wide, corner 100-140",
            "corridor",
            {"width": (1.2, 1.5), "corner_deg": (100.0, 140.0)},
            family=True,
        ),
        SceneVariant("corridor 1.3, 117 (paper)", "corridor", {"width": 1.3, "corner_deg": 117.0}),
        SceneVariant("narrower: 1.0, 117", "corridor", {"width": 1.0, "corner_deg": 117.0}),
        SceneVariant("sharper: 1.3, 80", "corridor", {"width": 1.3, "corner_deg": 80.0}),
        SceneVariant("straighter: 1.3, 165", "corridor", {"width": 1.3, "corner_deg": 165.0}),
    ),
}


def training_coverage(variant: SceneVariant, config) -> str:
    """``"inside"`` if every dimension of ``variant`` lies within the ranges ``config``
    trained on, else ``"outside: ..."`` naming the first one that does not, or
    ``"not trained on the family"`` for a config without ``randomise_scene``.

    Examples:
        >>> from torchrl_collab.training import TrainConfig
        >>> family = TrainConfig(scene="gate", randomise_scene=True)
        >>> training_coverage(HELD_OUT["gate"][0], family)
        'inside'
        >>> training_coverage(HELD_OUT["gate"][0], TrainConfig(scene="gate"))
        'not trained on the family'
    """
    if not config.randomise_scene:
        return "not trained on the family"
    trained = config.scene_family_kwargs(variant.scene)
    for key, (low, high) in variant.ranges().items():
        if key not in trained:
            return f"outside: {key} is not drawn in training"
        t_low, t_high = trained[key]
        if low < t_low or high > t_high:
            shown = f"{low:g}" if low == high else f"[{low:g}, {high:g}]"
            return f"outside: {key} {shown} not in [{t_low:g}, {t_high:g}]"
    return "inside"
