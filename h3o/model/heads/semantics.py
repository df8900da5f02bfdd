"""Rendered 2D semantics from a per-voxel semantic head (or the occupancy logits), composited over the first
alpha*M samples of each ray (M: that ray's own number of samples inside the grid)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from h3o.core.structured import check_values
from h3o.data.aux_labels import DENSE_SEMANTIC_LABELS, SEMANTIC_LABELS, LabelSpec
from h3o.data.classes import IGNORE_INDEX
from h3o.metrics.reconstruction import SemanticScores2D, semantics_results
from h3o.model.heads.base import AuxHead, LossContext, RayFields
from h3o.model.losses import semantic_ce

SEMANTIC_TARGETS = ("pixel", "voxel_entry")


@dataclass
class SemanticHeadConfig:
    """2D semantic renderer."""

    enabled: bool = True
    """Render semantics and add its loss."""
    weight: float = 0.05
    """Loss weight lambda_s (paper: 0.05)."""
    alpha: float = 1.0
    """Fraction of each ray's M samples composited, the first ceil(alpha * M) (paper: M_s = alpha * M,
    alpha in (0, 1]); M is the ray's own sample count, not its chunk's padded one."""
    class_weighted: bool = True
    """Weight the 2D cross-entropy with the 3D loss's class weights (``model.class_weights``, e.g.
    ``class_weighting: log_inverse``, counted on the 3D labels that train), as the 3D cross-entropy
    is: objects are a few percent of the labels each. Without 3D labels in training there are no
    class weights (``h3o.eval.label_stats.log_inverse_class_weights``) and the 2D loss is unweighted
    either way. False: unweighted."""
    target: str = "pixel"
    """What class a ray is taught. 'pixel': its own pixel's label. 'voxel_entry': for a ray with a LiDAR
    depth label that enters a voxel holding the sample's LiDAR points before its own point (the voxel
    ``model.aux.depth.target: voxel_entry`` pulls the depth to), the most frequent class of this head's
    labels among that voxel's points (the majority vote by which Occ3D's voxels take their class), so
    every ray entering one voxel is taught one class; other rays (no LiDAR depth, or a voxel none of whose
    points carries a class of this head's labels, e.g. one the surface's closing added) keep their pixel's
    label. The renderer logs the rays that took their
    voxel's class (``rays/<head>_entry_class``) and those whose class that changed
    (``rays/<head>_relabelled``)."""
    geometry_grad: bool = True
    """Let the 2D semantic loss move the density: its gradient reaches the rendering weights (the paper's) as well
    as the class scores at the samples. False: the weights are constants of this loss (``RayFields.composite``'s
    ``detach_weights``), so it teaches what the matter the other terms put along the ray is, not where it is: a
    ray cannot lower its semantic loss by putting matter of the right class in front of the surface."""
    from_occupancy: bool = False
    """Render the occupancy head's own logits instead of a separate per-voxel semantic head's (the
    paper's): the 2D semantic labels then train the 3D classifier directly, also on samples without
    3D labels. Pairs with ``model.renderer.density_from: occupancy``."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.weight < 0:
            raise ValueError(f"weight must be >= 0, got {self.weight}")
        if self.target not in SEMANTIC_TARGETS:
            raise ValueError(f"target must be one of {SEMANTIC_TARGETS}, got {self.target!r}")

    def build(self, feat_channels: int, num_classes: int) -> "SemanticHead":
        return SemanticHead(self, feat_channels, num_classes)

    def label_spec(self) -> LabelSpec:
        """The spec of the head's labels, without building it (for the data side)."""
        return SemanticHead.labels


@dataclass
class DenseSemanticHeadConfig(SemanticHeadConfig):
    """2D semantic renderer supervised by dense, segmenter-like labels (``semantics_dense``: every
    pixel labelled, with a segmenter's errors) instead of the LiDAR-projected ones; the same renderer
    and loss as ``SemanticHeadConfig``, with its own weight. Enable it beside ``semantics`` to train
    from both label sources, or alone (``semantics: null``) for the dense ones only."""

    def build(self, feat_channels: int, num_classes: int) -> "SemanticHead":
        return SemanticHead(self, feat_channels, num_classes, labels=DENSE_SEMANTIC_LABELS)

    def label_spec(self) -> LabelSpec:
        return DENSE_SEMANTIC_LABELS


def leading_samples(valid: Tensor, alpha: float) -> Tensor:
    """(R, M) bool: the first ``max(1, ceil(alpha * n_r))`` samples of each ray, ``n_r`` its own
    number of valid samples (``valid`` (R, M) bool, a prefix of each row), not the chunk's padded M:
    a ray composites the same samples whatever rays share its chunk."""
    n = valid.sum(1, dtype=torch.float64)
    m = torch.ceil(alpha * n).clamp(min=1)
    return valid & (torch.arange(valid.shape[1], device=valid.device)[None] < m[:, None])


class SemanticHead(AuxHead):
    labels = SEMANTIC_LABELS

    def __init__(self, cfg: SemanticHeadConfig, feat_channels: int, num_classes: int, labels: LabelSpec = SEMANTIC_LABELS):
        super().__init__(cfg.weight)
        self.labels = labels
        key = "model.aux.semantics_dense" if isinstance(cfg, DenseSemanticHeadConfig) else "model.aux.semantics"
        check_values(cfg, key)  # the checks load_config runs, for direct use too
        self.cfg = cfg
        self.num_classes = num_classes
        self.wants_entry_class = cfg.target == "voxel_entry"  # the renderer puts each ray's entry-voxel class in its target
        self.head = None if cfg.from_occupancy else nn.Conv3d(feat_channels, num_classes, 1)
        self.input = "occupancy_logits" if cfg.from_occupancy else "features"

    def prepare(self, feats: Tensor) -> Tensor:
        """feats (B, C, X, Y, Z) -> (B, K, X, Y, Z) per-voxel logits; with ``from_occupancy`` the
        input is already the occupancy logits (B, K, X, Y, Z) and is returned as it is."""
        return feats if self.head is None else self.head(feats)

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        """(R, K) class scores composited over each ray's first alpha * (its samples)."""
        return fields.composite(volume, leading_samples(fields.samples.valid, self.cfg.alpha), detach_weights=not self.cfg.geometry_grad)

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        if ctx is None:
            return semantic_ce(rendered, target)
        if ctx.keep is not None:
            target = target.masked_fill(~ctx.keep, IGNORE_INDEX)
        return semantic_ce(rendered, target, ctx.class_weights if self.cfg.class_weighted else None, ctx.weight)

    def score_metric(self, num_classes: int, free_id: int) -> SemanticScores2D:
        return SemanticScores2D(num_classes, free_id)

    def update_score(self, metric: SemanticScores2D, rendered: Tensor, labels: Tensor) -> None:
        metric.update(rendered, labels)

    def score_results(self, metric: SemanticScores2D) -> dict[str, float]:
        return semantics_results(metric, self.labels.key)
