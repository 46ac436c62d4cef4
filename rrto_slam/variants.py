"""The variants of docs/design.md section 2 as data: one preset each, ``configs/variants/NAME.yaml``.

A variant preset sets the ``stages`` section (which of the paper's steps run, and with which weights) and
``bundle.enabled``; nothing else differs between variants, and no code branches on a variant's name, so a comparison
of two variants on the same input and settings isolates exactly what their presets say. ``--variant NAME`` picks a
preset (or a YAML file of the same shape), and ``--config`` and ``--set`` lay over it (:func:`rrto_slam.config.
load_config`); ``compare --variants A,B`` takes preset names, so any row, such as a setting switched off, can be a
preset of its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

VARIANT_DIR = Path(__file__).resolve().parent.parent / "configs" / "variants"
DEFAULT_VARIANT = "rrto-graph"
CONSISTENCY = ("none", "uniform", "confidence")


@dataclass
class StagesConfig:
    """Which steps run (a variant preset sets these; the defaults are ``rrto-graph``'s).

    Attributes:
        motion_prior: warm-start tracking with the previous transition (else identity).
        gate: use the prior only when the previous transition's confidence c >= tau_c.
        window: retrospective window refinement of the poses with the Gaussians frozen.
        consistency: weight of each transition in the window's consistency loss: "none" (photometric only),
            "uniform" (c = 1) or "confidence" (c_k).
        graph: alternate the window refinement with the GTSAM fixed-lag smoother.
        features: also start the forward solve from a sparse-feature PnP estimate where it fits better (RGB-D:
            :mod:`rrto_slam.tracking.features`), a basin for turns the photometric start search does not reach.
    """

    motion_prior: bool = True
    gate: bool = True
    window: bool = True
    consistency: str = "confidence"
    graph: bool = True
    features: bool = True

    @property
    def needs_confidence(self) -> bool:
        """Whether c_k (and so backward tracking) is used."""
        return self.gate or self.consistency == "confidence" or self.graph


def variant_names() -> list[str]:
    """The project's variant presets, in the order of docs/design.md's table (``configs/variants/index.yaml``)."""
    return list(yaml.safe_load((VARIANT_DIR / "index.yaml").read_text()))


def variant_path(name: str) -> Path | None:
    """The preset of variant ``name`` (a name in ``configs/variants`` or a YAML file), None where there is none."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p
    cand = VARIANT_DIR / f"{name}.yaml"
    return cand if name and "/" not in name and cand.is_file() and cand.name != "index.yaml" else None


def _stages(name: str) -> StagesConfig:
    return StagesConfig(**yaml.safe_load(variant_path(name).read_text())["stages"])


VARIANTS: dict[str, StagesConfig] = {name: _stages(name) for name in variant_names()}
"""Each project variant's stages, by name, in the table's order."""
