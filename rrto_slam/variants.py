"""The variants of DESIGN section 2: one config key (``variant``), one code path.

Each variant is a set of switches the pipeline reads; nothing else differs between them, so a comparison of two
variants on the same input and settings isolates exactly what the table below says.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    """Switches of one variant.

    Attributes:
        motion_prior: warm-start tracking with the previous transition (else identity).
        gate: use the prior only when the previous transition's confidence c >= tau_c.
        window: retrospective window refinement of the poses with the Gaussians frozen.
        consistency: weight of each transition in the window's consistency loss: "none" (photometric only),
            "uniform" (c = 1) or "confidence" (c_k).
        graph: alternate the window refinement with the GTSAM fixed-lag smoother.
        features: also start the forward solve from a sparse-feature PnP estimate where it fits better (RGB-D:
            :mod:`rrto_slam.tracking.features`), a basin for turns the photometric start search does not reach.
        bundle: on monocular input, a global bundle adjustment over SIFT feature tracks once every frame is
            tracked (:mod:`rrto_slam.backend.bundle`; ``bundle.enabled`` overrides it either way).
    """

    name: str
    motion_prior: bool = False
    gate: bool = False
    window: bool = False
    consistency: str = "none"
    graph: bool = False
    features: bool = False
    bundle: bool = False

    @property
    def needs_confidence(self) -> bool:
        """Whether c_k (and so backward tracking) is used by this variant."""
        return self.gate or self.consistency == "confidence" or self.graph


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("photometric"),
    Variant("mp-ungated", motion_prior=True),
    Variant("mp-gated", motion_prior=True, gate=True),
    Variant("wj-photo", window=True),
    Variant("wj-uniform", window=True, consistency="uniform"),
    Variant("wj-fb", window=True, consistency="confidence"),
    Variant("full-uniform", motion_prior=True, gate=True, window=True, consistency="uniform"),
    Variant("rrto", motion_prior=True, gate=True, window=True, consistency="confidence"),
    Variant("rrto-graph", motion_prior=True, gate=True, window=True, consistency="confidence", graph=True,
            features=True, bundle=True),
    Variant("rrto-graph-photometric-start", motion_prior=True, gate=True, window=True, consistency="confidence",
            graph=True, bundle=True),
)}

DEFAULT_VARIANT = "rrto-graph"


def get_variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}; choose one of {', '.join(VARIANTS)}") from None
