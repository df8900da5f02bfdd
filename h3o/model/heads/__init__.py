"""Pluggable auxiliary renderers.

``AuxConfig`` below is the explicit table of heads: one Optional field per head, whose config class
builds the head. Adding a head = one new file with its config + module, one field here. The model
and the training loop iterate over whatever heads are enabled and never name them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Optional

from torch import nn

from h3o.model.heads.base import AuxHead
from h3o.model.heads.depth import DepthHead, DepthHeadConfig
from h3o.model.heads.normals import NormalHead, NormalHeadConfig
from h3o.model.heads.semantics import SemanticHead, SemanticHeadConfig


@dataclass
class AuxConfig:
    """Auxiliary rendered-2D heads; ``null`` or ``enabled: false`` turns one off."""

    depth: Optional[DepthHeadConfig] = field(default_factory=DepthHeadConfig)
    """Rendered depth, L1 against LiDAR-projected depth."""
    semantics: Optional[SemanticHeadConfig] = field(default_factory=SemanticHeadConfig)
    """Rendered 2D semantics, cross-entropy against LiDAR-projected labels."""
    normals: Optional[NormalHeadConfig] = field(default_factory=NormalHeadConfig)
    """Rendered surface normals, angular + L1 against 2D normal maps."""


def build_heads(aux, feat_channels: int, num_classes: int) -> nn.ModuleDict:
    """The enabled heads, in table order, as a ModuleDict {name: AuxHead}."""
    heads = nn.ModuleDict()
    for f in fields(AuxConfig):
        cfg = getattr(aux, f.name, None)
        if cfg is not None and cfg.enabled:
            heads[f.name] = cfg.build(feat_channels=feat_channels, num_classes=num_classes)
    return heads


__all__ = ["AuxConfig", "AuxHead", "build_heads", "DepthHead", "SemanticHead", "NormalHead"]
