"""LIBERO-PLUS-style perturbations of any environment (paper Sec. 4.2, robustness table).

Seven categories, each with levels 1-3 (mild, moderate, strong), seeded and deterministic: the
same perturbation and the same episode start give the same perturbed scene, so a Stage 2 and a
Stage 3 evaluation under one perturbation stay paired start by start.

========== ========== =============================================================
category   kind       what changes
========== ========== =============================================================
camera     visual     position and orientation offsets of the views, field of view
robot      physical   the robot's initial state (joint-position noise at reset)
language   language   the instruction: a held-out phrasing, never trained on
light      visual     light direction, intensity, colour, headlight
background visual     table, floor and wall colours or textures from a palette
noise      visual     sensor noise on the rendered images: Gaussian noise, blur, JPEG
layout     physical   object start ranges widened beyond training, a distractor object
========== ========== =============================================================

A visual perturbation changes pixels only (the simulator state and the success check are
untouched); a physical one changes the start only.
"""

from __future__ import annotations

from dataclasses import dataclass

from eva_lab.validate import choice, int_at_least, non_negative_int

CATEGORIES: tuple[str, ...] = ("camera", "robot", "language", "light", "background", "noise", "layout")
VISUAL: tuple[str, ...] = ("camera", "light", "background", "noise")
PHYSICAL: tuple[str, ...] = ("robot", "layout")
LEVELS: tuple[int, ...] = (1, 2, 3)


@dataclass(frozen=True)
class Perturbation:
    """One category at one level; ``seed`` picks another draw of the same category and level.

    The per-episode parameters are drawn from (category, level, seed, the episode's start seed).
    """

    category: str
    level: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        choice("perturbation category", self.category, CATEGORIES)
        int_at_least("perturbation level", self.level, 1, "1, 2 or 3")
        choice("perturbation level", self.level, LEVELS)
        non_negative_int("perturbation seed", self.seed)

    @classmethod
    def parse(cls, text: str) -> Perturbation:
        """``"camera"`` (level 1) or ``"camera:2"``."""
        category, _, level = str(text).partition(":")
        if level and not level.isdigit():
            raise ValueError(f"perturbation must look like CATEGORY[:LEVEL], e.g. 'camera:2', got {text!r}")
        return cls(category, int(level) if level else 1)

    @property
    def kind(self) -> str:
        """``visual``, ``physical`` or ``language``."""
        return "visual" if self.category in VISUAL else "physical" if self.category in PHYSICAL else "language"

    def __str__(self) -> str:
        return f"{self.category}:{self.level}" + (f"@{self.seed}" if self.seed else "")
