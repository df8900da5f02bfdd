"""H3ONet: images + calibration -> occupancy logits (the inference graph; no rendering)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from torch import Tensor, nn

from h3o.core.geometry import GridConfig, scale_intrinsics
from h3o.model.backbone import Backbone, BackboneConfig
from h3o.model.decision import DecisionConfig
from h3o.model.heads import AuxConfig, build_heads
from h3o.model.lifter import Lifter, LifterConfig
from h3o.model.occ_head import OccHead, OccHeadConfig
from h3o.model.renderer import RendererConfig, VolumeRenderer


@dataclass
class ModelConfig:
    """The whole H3O model."""

    num_classes: int = 18
    """Classes of the occupancy output, free included (Occ3D: 18, SemanticKITTI: 20)."""
    grid: GridConfig = field(default_factory=GridConfig)
    """The voxel grid the model predicts; must equal the dataset's."""
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    lifter: LifterConfig = field(default_factory=LifterConfig)
    occ_head: OccHeadConfig = field(default_factory=OccHeadConfig)
    renderer: RendererConfig = field(default_factory=RendererConfig)
    aux: AuxConfig = field(default_factory=AuxConfig)
    occ_mask: str = "camera"
    """Voxels the 3D loss counts: 'camera' (mask_camera, as Occ3D evaluates), 'lidar' or 'none'."""
    class_weights: Optional[list[float]] = None
    """Optional per-class weights of the occupancy cross-entropy (set explicitly, or filled in by
    ``class_weighting`` at the start of training and then stored with the checkpoint)."""
    class_weighting: str = "none"
    """'none', or 'log_inverse': w_c = 1 / ln(1.02 + f_c) from the class frequencies f_c inside
    mask_camera of (up to 200) training samples, as ENet; counters the dominance of free space."""
    class_weight_power: float = 1.0
    """Tempering of ``class_weighting``'s weights: each becomes w_c ** power (1 = ENet's weights, 0 = no
    weighting; between, the occupied classes' lead over free shrinks geometrically)."""
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    """How a voxel's class is chosen from its logits in every score, prediction and picture."""
    lovasz_weight: float = 0.0
    """Weight of a Lovasz-softmax term added to the occupancy cross-entropy (0 = off, the paper's
    loss). It is a surrogate of 1 - mIoU that weights every present class equally, so it lifts the
    small object classes (SurroundOcc, FB-Occ and others add it); logged as ``train/lovasz``."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.occ_mask not in ("camera", "lidar", "none"):
            raise ValueError(f"occ_mask must be 'camera', 'lidar' or 'none', got {self.occ_mask!r}")
        if self.class_weighting not in ("none", "log_inverse"):
            raise ValueError(f"class_weighting must be 'none' or 'log_inverse', got {self.class_weighting!r}")
        if not self.class_weight_power >= 0:  # NaN fails too
            raise ValueError(f"class_weight_power must be >= 0, got {self.class_weight_power}")
        if self.lovasz_weight < 0:
            raise ValueError(f"lovasz_weight must be >= 0, got {self.lovasz_weight}")
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")
        if self.class_weights is not None and len(self.class_weights) != self.num_classes:
            raise ValueError(f"class_weights has {len(self.class_weights)} values, num_classes is {self.num_classes}")


def check_inputs(images: Tensor, intrinsics: Tensor, cam2ego: Tensor) -> None:
    """Shape guard for the model's inputs."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images: expected (B, N, 3, H, W), got {tuple(images.shape)}")
    B, N = images.shape[:2]
    if intrinsics.shape != (B, N, 3, 3):
        raise ValueError(f"intrinsics: expected {(B, N, 3, 3)} for images {tuple(images.shape)}, got {tuple(intrinsics.shape)}")
    if cam2ego.shape != (B, N, 4, 4):
        raise ValueError(f"cam2ego: expected {(B, N, 4, 4)} for images {tuple(images.shape)}, got {tuple(cam2ego.shape)}")


class H3ONet(nn.Module):
    """Backbone + FPN -> lifter (projection + view average) -> 3D conv occupancy head."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        g = cfg.grid
        self.grid_shape = g.shape
        self.backbone = Backbone(cfg.backbone)
        self.lifter = Lifter(cfg.lifter, g.range_min, g.voxel_size, self.grid_shape)
        self.occ_head = OccHead(cfg.occ_head, cfg.backbone.channels + self.lifter.extra_channels, cfg.num_classes)

    def features(self, images: Tensor, intrinsics: Tensor, cam2ego: Tensor):
        """images (B, N, 3, H, W), intrinsics (B, N, 3, 3) at image scale, cam2ego (B, N, 4, 4)
        -> (features (B, C, X, Y, Z), logits (B, K, X, Y, Z))."""
        check_inputs(images, intrinsics, cam2ego)
        B, N, _, H, W = images.shape
        fmap = self.backbone(images.flatten(0, 1))
        h, w = fmap.shape[-2:]
        fmap = fmap.view(B, N, *fmap.shape[1:])
        k_feat = scale_intrinsics(intrinsics, w / W, h / H)
        volume = self.lifter(fmap, cam2ego, k_feat)
        return self.occ_head(volume)

    def forward(self, images: Tensor, intrinsics: Tensor, cam2ego: Tensor) -> Tensor:
        """Inference: occupancy logits (B, K, X, Y, Z)."""
        return self.features(images, intrinsics, cam2ego)[1]


def build_renderer(cfg: ModelConfig, extra_heads: dict | None = None, free_id: int | None = None) -> VolumeRenderer | None:
    """The training-only renderer with the enabled heads of ``cfg.aux`` and then ``extra_heads``
    ({name: AuxHead} composed in code, e.g. a head not in ``AuxConfig``), or None when there is no head."""
    heads = build_heads(cfg.aux, cfg.occ_head.channels, cfg.num_classes)
    for name, head in (extra_heads or {}).items():
        if name in heads:
            raise ValueError(f"extra head '{name}' clashes with the enabled model.aux.{name}")
        heads[name] = head
    if len(heads) == 0:
        return None
    g = cfg.grid
    return VolumeRenderer(cfg.renderer, heads, cfg.occ_head.channels, g.range_min, g.range_max, g.voxel_size, free_id)
