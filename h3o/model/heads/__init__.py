"""Pluggable auxiliary renderers.

``AuxConfig`` below is the explicit table of heads: one Optional field per head, whose config class
builds the head (``build``) and names its labels' spec (``label_spec``). Adding a head = one new
file with its config, its ``LabelSpec`` and its module, one field here. The model, the training loop,
the data pipeline, the pictures and the benchmark iterate over whatever heads are enabled and never
name them (see docs/MODEL.md, "Adding an auxiliary head").
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Optional

from torch import nn

from h3o.data.aux_labels import DEPTH_LABELS, LabelSpec
from h3o.model.heads.base import AuxHead
from h3o.model.heads.depth import DepthHead, DepthHeadConfig
from h3o.model.heads.normals import NormalHead, NormalHeadConfig
from h3o.model.heads.points import RayPointHead, RayPointHeadConfig
from h3o.model.heads.semantics import DenseSemanticHeadConfig, SemanticHead, SemanticHeadConfig
from h3o.model.heads.termination import TerminationHead, TerminationHeadConfig


@dataclass
class AuxConfig:
    """Auxiliary rendered-2D heads; ``null`` or ``enabled: false`` turns one off."""

    depth: Optional[DepthHeadConfig] = field(default_factory=DepthHeadConfig)
    """Rendered depth, L1 against LiDAR-projected depth."""
    semantics: Optional[SemanticHeadConfig] = field(default_factory=SemanticHeadConfig)
    """Rendered 2D semantics, cross-entropy against LiDAR-projected labels."""
    normals: Optional[NormalHeadConfig] = field(default_factory=NormalHeadConfig)
    """Rendered surface normals, angular + L1 against 2D normal maps."""
    semantics_dense: Optional[DenseSemanticHeadConfig] = None
    """Rendered 2D semantics, cross-entropy against dense segmenter-like labels (``semantics_dense``
    in labels2d.npz: the synthetic benchmark writes them, the nuScenes converter with ``--seg-dir``).
    Off by default; ``{weight: 0.05}`` turns it on."""
    termination: Optional[TerminationHeadConfig] = None
    """Ray termination and line of sight on the LiDAR depth labels: ``-ln`` of each ray's weight in its label's
    surface voxel (the light reaching it, and stopped in it). Off by default; ``{weight: 0.05}`` turns it on."""
    ray_points: Optional[RayPointHeadConfig] = None
    """Cross-entropy on the occupancy logits at points along the LiDAR label rays: free before the return, the
    label's class in its surface voxel. Off by default; ``{weight: 0.05}`` turns it on."""


def enabled_heads(aux) -> dict:
    """{name: head config} of the enabled heads, in table order."""
    out = {}
    for f in fields(AuxConfig):
        cfg = getattr(aux, f.name, None)
        if cfg is not None and cfg.enabled:
            out[f.name] = cfg
    return out


def build_heads(aux, feat_channels: int, num_classes: int) -> nn.ModuleDict:
    """The enabled heads, in table order, as a ModuleDict {name: AuxHead}."""
    heads = nn.ModuleDict()
    for name, cfg in enabled_heads(aux).items():
        heads[name] = cfg.build(feat_channels=feat_channels, num_classes=num_classes)
    return heads


def label_specs(aux) -> list[LabelSpec]:
    """The ``LabelSpec`` of each label map the enabled heads read, in table order, once each (the termination and
    ray-point heads read the depth and semantic heads' maps), built without any module: what the datamodule gives
    the reader and the transforms."""
    return unique_specs(cfg.label_spec() for cfg in enabled_heads(aux).values())


def unique_specs(specs) -> list[LabelSpec]:
    """``specs`` with each label key once, the first of each kept."""
    out, seen = [], set()
    for spec in specs:
        if spec.key not in seen:
            seen.add(spec.key)
            out.append(spec)
    return out


def data_label_specs(specs: list[LabelSpec], renderer_cfg, entry_classes: bool = False) -> list[LabelSpec]:
    """The 2D label maps a dataset must give a renderer with heads of ``specs``: those, plus the LiDAR depth
    map when no head reads it but ``renderer.beyond_grid: ignore`` needs it to drop the labels of pixels
    whose surface lies beyond the grid, or a semantic head's ``target: voxel_entry`` (``entry_classes``) to
    find each ray's entry voxel. Every combination of heads then filters the same pixels (a
    semantics-only run would otherwise supervise the ones the all-heads run ignores). No head: none."""
    specs = list(specs)
    needs_depth = renderer_cfg.beyond_grid == "ignore" or entry_classes
    if specs and needs_depth and DEPTH_LABELS.key not in {s.key for s in specs}:
        specs.append(DEPTH_LABELS)
    return specs


def wants_entry_classes(aux) -> bool:
    """Whether an enabled head of ``aux`` needs the LiDAR depth map for its target whatever heads read it: a semantic
    head taught its rays' entry-voxel classes (``target: voxel_entry``), or a head that reads where each ray's label
    surface lies (``termination``, ``ray_points``)."""
    heads = enabled_heads(aux)
    return any(getattr(cfg, "target", "pixel") == "voxel_entry" for cfg in heads.values()) or any(
        isinstance(cfg, (TerminationHeadConfig, RayPointHeadConfig)) for cfg in heads.values())


__all__ = ["AuxConfig", "AuxHead", "LabelSpec", "build_heads", "enabled_heads", "label_specs", "data_label_specs", "wants_entry_classes", "DepthHead", "SemanticHead", "NormalHead",
           "TerminationHead", "RayPointHead"]
