"""Training-only volume renderer: casts one ray per labelled pixel and runs the auxiliary heads."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from h3o.core.structured import check_values
from h3o.model.density import at_least_fp32, occupancy_density, softplus_density
from h3o.model.heads.base import LossContext, RayFields, pixels_last
from h3o.model.raymarch import (
    RaySamples,
    classes_at_entry,
    depth_at_entry,
    distortion_loss,
    first_entry,
    fixed_step_samples,
    label_windows,
    ray_box_intersect,
    ray_points,
    rays_to_grid_coords,
    render_weights,
)
from h3o.model.rays import (
    DRAW_MODES,
    GeometryCache,
    camera_rays,
    draw_rays,
    kept_pixel_mask,
    label_geometry_key,
    lidar_classes,
    lidar_surface,
)
from h3o.model.sampling import batch_entries, sample_grid, sample_stencil, snap_to_voxel_centres, stencil_gather, trilinear_stencil


@dataclass
class RendererConfig:
    """Ray casting and compositing shared by all auxiliary heads. Where each option acts:

    - ``rays_per_sample``, ``ray_draw``, ``beyond_grid``: which pixels cast rays and keep labels
      (``h3o.model.rays``: ``draw_rays``, ``inside_grid``, ``kept_pixel_mask``);
    - ``density_from``, ``density_shift``: the density integrated (``h3o.model.density``);
    - ``step_ratio``, ``near``, ``jitter``: the samples along a ray, ``distortion_weight``: its loss
      (``h3o.model.raymarch``: ``fixed_step_samples``, ``distortion_loss``);
    - ``interpolation``, ``sampler``: how the volumes are read at the samples (``h3o.model.sampling``);
    - ``min_weight``: the samples a per-voxel head composites (``h3o.model.heads.base.RayFields``);
    - ``ray_chunk``, ``checkpoint``: rays rendered together and recomputed in the backward pass
      (``VolumeRenderer._render_rays``).
    """

    step_ratio: float = 0.5
    """Sample step as a fraction of the voxel size (paper: 0.5; ablation 1.0, 2.0)."""
    distortion_weight: float = 0.005
    """Weight lambda_r of the distortion loss on the ray weights (paper: 0.005; 0 = off)."""
    rays_per_sample: int = 0
    """Random subset of labelled rays per sample and step (0 = every labelled pixel, as the paper)."""
    ray_chunk: int = 2048
    """Rays rendered together (sorted by length, so a chunk pads to a similar sample count); with
    ``checkpoint`` this bounds training memory."""
    checkpoint: bool = True
    """Recompute each chunk in the backward pass instead of storing its samples."""
    jitter: bool = True
    """Random offset of the samples along each ray while training (stratified sampling)."""
    near: float = 0.05
    """Rays start at least this far (camera-z metres) from the camera."""
    min_weight: float = 1e-4
    """Heads that composite a per-voxel volume (semantics) skip samples whose weight is below this;
    their contribution is below min_weight x value. 0 = composite every sample (exact)."""
    density_shift: float = 0.0
    """Density ``tau = softplus(conv1x1(feats) + density_shift)`` (per metre). 0 (the paper gives no
    activation; checkpoints written before this key rendered with 0) starts the volume as fog:
    softplus(0) = 0.69/m, a 0.4 m sample absorbs 24% of the light and an untrained demo model renders
    depth 1.4 m against labels of 10.8 m on average. A negative shift starts it nearly empty, as
    RenderOcc does (-5: 0.0067/m, a 25 m ray keeps 85% of its light) but also scales the density's
    gradient by sigmoid(shift) (0.0067 at -5). On the demo recipe, -5
    with the other fixes learned worse depth and normals by step 96 than 0, at equal mIoU. Refused
    together with a non-zero ``initial_density``, which sets the same start through the bias."""
    density_from: str = "features"
    """Where the density comes from: 'features' (its own 1x1x1 convolution of the occupancy
    features, as the paper: the rendered losses reach the 3D prediction only through the shared
    features) or 'occupancy' (the occupancy head's own logits, ``tau = -ln p_free / voxel_size``, so
    that a voxel the head calls occupied with probability p absorbs a fraction p of a ray crossing
    it: rendered depth then trains the 3D classifier's free-vs-occupied decision directly, also on
    samples without 3D labels). With class weights in the 3D loss the logits first lose ``ln w_c``
    (logit adjustment): a class-weighted cross-entropy tilts the softmax toward the rare, heavily
    weighted classes, and unadjusted free space would render as fog. ``density_shift`` applies to
    'features' only."""
    beyond_grid: str = "ignore"
    """Labels of pixels whose surface lies beyond where the ray leaves the grid: 'ignore' (semantics and
    normals do not supervise them: the volume cannot explain a surface outside it; the depth head
    turns a LiDAR point beyond the grid into a free-space ray, ``model.aux.depth.free_rays``) or
    'supervise'. A pixel with a LiDAR point is beyond when its point is; one without (dense labels)
    when its ray enters no voxel of the sample's LiDAR surface (``surface_closing``) inside the grid
    (``h3o.model.rays.kept_pixel_mask``). Needs the batch's ``depth`` map; without it every pixel is kept."""
    ray_draw: str = "per_head"
    """How ``rays_per_sample`` rays are drawn among the pixels some head supervises (labelled, and kept
    by ``beyond_grid``; drawn after that rule, so no drawn ray is masked out of every loss): 'per_head'
    (each head's pixels get an equal share of the rays: with LiDAR-projected and dense 2D semantics,
    the dense-only pixels are drawn too), 'most_labelled' (pixels labelled by the most heads first: on
    the synthetic data every ray then goes to LiDAR pixels, and a dense-only pixel is never drawn),
    'uniform' (at random among the supervised pixels) or 'balanced' (rare classes more often: without
    replacement, probability exp(0.005 (max_c N_c / N_c - 1)) of the pixel's class count N_c in the sample,
    RenderOcc's; the class from the dense 2D semantics where the batch has them, else the LiDAR ones)."""
    surface_closing: int = 2
    """The LiDAR surface that ``model.aux.depth.target: voxel_entry`` and the beyond-grid rule of dense
    labels walk to: the voxels holding a back-projected LiDAR label point, closed in each z layer by
    this many voxels (``h3o.model.rays.close_layers``; 0 = the point voxels only, whose far road is
    a sparse pattern that grazing rays pass through)."""
    initial_density: float = 0.0
    """Density (per metre) of the untrained volume where its features are zero, in either
    ``density_from``: 'features' through the density head's bias (softplus^-1 of it), 'occupancy'
    through the occupancy classifier's free-class bias, so that the (class-weight adjusted) free
    probability is exp(-initial_density x voxel_size) (applied with or without rendered heads, so every
    arm of an ablation starts alike). 0 = PyTorch's default initialisation: a 'features' volume starts
    at 0.69/m, an 'occupancy' one at p_free of about 1/K, i.e. fog (an untrained demo model renders
    depth ~1 m against ~10 m of LiDAR). The synthetic recipe (conf/synthetic.yaml, 'occupancy') starts
    at 0.3/m: in ``conf/sweeps/initial_density.yaml`` (4 epochs, 3 seeds) its runs without 3D labels
    rendered 5.0-8.6 m of depth at every logged step of every seed, where one seed of three at 0 rendered
    0.3-0.4 m for all 256 updates, and with 3D labels (fractions 1 and 0.05) it scored as 0 did. A nearly empty start (0.01/m: a ray
    keeps 78 % of its light over 25 m) made the 2D-only runs predict almost every voxel free: at p_free
    near 1 the density's gradient with respect to the logits vanishes (d tau / d logit ~ 1 - p_free).
    The 'features' mode's start is not measured. Refused together with a non-zero ``density_shift``."""
    neighbour_weight: float = 0.3
    """Loss weight of a ray from a neighbouring pose (``data.neighbour_views``: the batch's ``nb_*`` label
    maps and poses, cast through the current volume like the current cameras' rays and drawn from the
    same ``rays_per_sample`` budget) against 1 for the current cameras' rays (RenderOcc: 0.3). 0 = the
    neighbour views are not rendered."""
    geometry_cache: int = 1024
    """Samples whose label geometry (LiDAR surface, beyond-grid mask) is kept between steps
    (``h3o.model.rays.GeometryCache``; 0 = recompute every step). It depends on a sample's labels and
    cameras only, so a dataset that fits is walked once instead of every epoch. Memory per sample: one
    bool per label pixel and camera, plus one per voxel where a ``voxel_entry`` target walks to the LiDAR
    surface, plus an int16 per voxel (its class) for each semantic head with ``target: voxel_entry`` (each its
    own entry, counted against the size).
    A training split larger than the cache gains nothing (each epoch evicts a sample before it comes
    back): set 0 there, as the shipped nuScenes and SemanticKITTI configs do."""
    sampler: str = "auto"
    """How the volumes are read at the ray samples (the same trilinear values either way):
    'stencil' (``h3o.model.sampling.trilinear_stencil``: the 8 corner rows of each volume laid out
    channels-last in fp32 once per forward pass, one stencil per chunk for the density and every
    head; read by a gather / sparse product, scattered back by ``index_add_`` / scipy's transposed
    product: much cheaper on CPU than grid_sample, whose 3D backward pass is a single-threaded scalar
    loop), 'grid_sample' (``F.grid_sample``, the old path; fast on CUDA), or 'auto' (grid_sample on
    CUDA, stencil elsewhere)."""

    interpolation: str = "trilinear"
    """How the volumes are read between voxel centres: 'trilinear' (the density and every head's volume
    interpolated from the 8 nearest voxel centres) or 'nearest' (each sample reads the voxel it lies in,
    ``h3o.model.sampling.snap_to_voxel_centres``: the volume is piecewise constant, one value per voxel,
    as the voxel labels, the metrics and the ``voxel_entry`` depth target take it). Under 'trilinear' a
    voxel's density fades out over the half voxel beside it, so a ray that grazes a surface layer (the
    road, seen from a camera 1.5 m above it) is stopped inside the layer instead of where it enters
    it, and the 2D losses train the layer's voxels towards free; under 'nearest' a ray is stopped where
    it enters an occupied voxel. Both keep the gradient with respect to every voxel read; 'nearest'
    has none with respect to the sample positions."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if not self.step_ratio > 0:
            raise ValueError(f"step_ratio must be > 0, got {self.step_ratio}")
        if self.distortion_weight < 0 or self.min_weight < 0 or self.near < 0:
            raise ValueError(f"distortion_weight, min_weight and near must be >= 0, got {self.distortion_weight}, {self.min_weight}, {self.near}")
        if self.rays_per_sample < 0 or self.ray_chunk < 1:
            raise ValueError(f"rays_per_sample must be >= 0 and ray_chunk >= 1, got {self.rays_per_sample}, {self.ray_chunk}")
        if self.geometry_cache < 0 or self.neighbour_weight < 0:
            raise ValueError(f"geometry_cache and neighbour_weight must be >= 0, got {self.geometry_cache}, {self.neighbour_weight}")
        if self.surface_closing < 0 or self.initial_density < 0:
            raise ValueError(f"surface_closing and initial_density must be >= 0, got {self.surface_closing}, {self.initial_density}")
        if self.density_from == "occupancy" and self.density_shift != 0:
            raise ValueError("density_shift acts on density_from=features only; under density_from=occupancy use initial_density")
        if self.density_shift != 0 and self.initial_density != 0:
            raise ValueError(f"density_shift ({self.density_shift}) and initial_density ({self.initial_density}) both set the "
                             "untrained density of density_from=features and would stack; set one of them to 0")
        if self.beyond_grid not in ("ignore", "supervise"):
            raise ValueError(f"beyond_grid must be 'ignore' or 'supervise', got {self.beyond_grid!r}")
        if self.density_from not in ("features", "occupancy"):
            raise ValueError(f"density_from must be 'features' or 'occupancy', got {self.density_from!r}")
        if self.ray_draw not in DRAW_MODES:
            raise ValueError(f"ray_draw must be one of {DRAW_MODES}, got {self.ray_draw!r}")
        if self.sampler not in ("auto", "stencil", "grid_sample"):
            raise ValueError(f"sampler must be 'auto', 'stencil' or 'grid_sample', got {self.sampler!r}")
        if self.interpolation not in ("trilinear", "nearest"):
            raise ValueError(f"interpolation must be 'trilinear' or 'nearest', got {self.interpolation!r}")


def samples_on_surface(points: Tensor, surface: Tensor) -> Tensor:
    """(R, M) bool: whether each sample (``points`` (R, M, 3) in grid_sample coordinates, (z, y, x) order in [-1, 1])
    lies in a voxel of ``surface`` (X, Y, Z) bool."""
    size = points.new_tensor(surface.shape[::-1])  # (Z, Y, X), the coordinates' order
    idx = torch.floor((points.detach() + 1.0) * 0.5 * size).long()
    idx = torch.minimum(idx.clamp(min=0), (size - 1).long())
    X, Y, Z = surface.shape
    flat = (idx[..., 2] * Y + idx[..., 1]) * Z + idx[..., 0]
    return surface.reshape(-1)[flat]


def with_entry_classes(target: Tensor, entry_class: Tensor, keep: Tensor) -> tuple[Tensor, int, int]:
    """A semantic head's (R,) class targets with each ray's entry-voxel class (``entry_voxel_classes``: >= 0
    where the ray has one) in place of its pixel's class, and two counts over the supervised rays ``keep``
    (R,) bool: how many took their entry voxel's class, and how many of those differ from the pixel's."""
    took = entry_class >= 0
    out = torch.where(took, entry_class.to(target.dtype), target)
    took = took & keep
    return out, int(took.sum()), int((took & (out != target)).sum())


def append_neighbour_views(batch: dict, label_keys) -> dict:
    """The batch with its K neighbour views (``nb_cam2ego`` (B, K, N, 4, 4), ``nb_label_intrinsics``,
    ``nb_<key>`` (B, K, N, ..., h, w)) appended as K x N more cameras after the N current ones, for the
    camera keys and each of ``label_keys`` the batch holds; a label without its ``nb_`` twin is an error."""
    merged = dict(batch)
    for key in ["cam2ego", "label_intrinsics", *label_keys]:
        if key in batch and f"nb_{key}" in batch:
            merged[key] = torch.cat([batch[key], batch[f"nb_{key}"].flatten(1, 2)], dim=1)
        elif key in batch:
            raise ValueError(f"the batch has neighbour views but no 'nb_{key}' for its '{key}' labels")
    return merged


class VolumeRenderer(nn.Module):
    """Owns the density head and the enabled auxiliary heads; renders and scores them."""

    def __init__(self, cfg: RendererConfig, heads: nn.ModuleDict, feat_channels: int, range_min, range_max, voxel_size: float,
                 free_id: int | None = None):
        super().__init__()
        check_values(cfg, "model.renderer")  # the checks load_config runs, for direct use too
        self.cfg = cfg
        self.heads = heads
        self.range_min = [float(v) for v in range_min]
        self.range_max = [float(v) for v in range_max]
        self.step = cfg.step_ratio * voxel_size
        self.voxel_size = float(voxel_size)
        self.free_id = free_id
        if cfg.density_from == "occupancy" and free_id is None:
            raise ValueError("model.renderer.density_from=occupancy needs the dataset's free class id")
        self.density_head = nn.Conv3d(feat_channels, 1, 1) if cfg.density_from == "features" else None
        self.geometry = GeometryCache(cfg.geometry_cache)
        """Each sample's label geometry, computed once (``label_geometry``)."""

    def _uses_stencil(self, device: torch.device) -> bool:
        return self.cfg.sampler == "stencil" or (self.cfg.sampler == "auto" and device.type != "cuda")

    def _sampler(self, volume: Tensor, grid: Tensor) -> Tensor:
        return sample_stencil(volume, grid) if self._uses_stencil(volume.device) else sample_grid(volume, grid)

    def _render_chunk(self, origins, dirs, cam_rot, jitter, density, *volumes, window=None, surface=None):
        """Render one chunk of rays of one batch element.

        origins, dirs: (R, 3); cam_rot: (R, 3, 3); jitter: (R,); density: (1, 1, X, Y, Z);
        volumes: one (1, C, X, Y, Z) or empty tensor per head; window: (R, 4) each ray's label surface spans
        (``label_windows``) or None (no head reads one); surface: (X, Y, Z) bool, the sample's LiDAR surface
        (``lidar_surface``), or None: which samples lie in one of its voxels (``RayFields.on_surface``). Returns per-head (R, D) outputs and
        the per-ray distortion loss (R,).
        """
        dnorm = dirs.norm(dim=-1)
        step_t = self.step / dnorm
        t_near, t_far = ray_box_intersect(origins, dirs, self.range_min, self.range_max, self.cfg.near)
        span = ((t_far - t_near) / step_t).clamp(min=0)
        M = max(1, int(math.ceil(float(span.max()))))
        t, delta_t, valid = fixed_step_samples(t_near, t_far, step_t, M, jitter)
        points = ray_points(*rays_to_grid_coords(origins, dirs, self.range_min, self.range_max), t)
        if self.cfg.interpolation == "nearest":
            points = snap_to_voxel_centres(points, density.shape[2:])
        if self._uses_stencil(density.device):
            # one stencil of every sample: the density reads all of them, the heads' volumes (same
            # grid) read subsets of them through it (RayFields.sample_at)
            stencil = trilinear_stencil(points.reshape(-1, 3), density.shape[2:])
            tau = stencil_gather(density, *stencil)
        else:
            stencil = None
            tau = self._sampler(density, points.reshape(1, -1, 3))
        tau = tau.view(t.shape) * valid
        weights, t_end = render_weights(tau, delta_t * dnorm[:, None])
        optical = at_least_fp32(tau) * (delta_t * dnorm[:, None]).to(weights.dtype)
        rs = RaySamples(t=t, delta=delta_t, valid=valid, points=points, weights=weights, transmittance_end=t_end, t_far=t_far,
                        optical=optical)
        on_surface = None if surface is None else samples_on_surface(points, surface)
        fields = RayFields(rs, cam_rot, self._sampler, self.cfg.min_weight, stencil, density.shape[2:], window, on_surface)
        outs = [head.render(fields, vol if vol.numel() else None) for head, vol in zip(self.heads.values(), volumes)]
        return (*outs, distortion_loss(weights, t, delta_t))

    def _render_rays(self, origins, dirs, cam_rot, jitter, density, volumes, use_ckpt: bool, window=None, surface=None):
        """Yield ``_render_chunk``'s outputs for consecutive chunks of the rays of one batch element,
        whose (1, ...) density and volumes (or empty tensors) are given; ``window`` (R, 4) or None (none),
        ``surface`` (X, Y, Z) bool or None."""
        for s in range(0, origins.shape[0], self.cfg.ray_chunk):
            sl = slice(s, s + self.cfg.ray_chunk)
            args = (origins[sl], dirs[sl], cam_rot[sl], jitter[sl], density, *volumes)
            win = None if window is None else window[sl]
            yield (checkpoint(self._render_chunk, *args, window=win, surface=surface, use_reentrant=False) if use_ckpt
                   else self._render_chunk(*args, window=win, surface=surface))

    def _volumes(self, feats: Tensor, logits: Tensor | None = None, class_weights: Tensor | None = None):
        """Per-forward set-up: for each batch element, its density (1, 1, X, Y, Z) and each head's
        prepared volume (1, C, X, Y, Z) (an empty tensor for a head without one). The density comes
        from the features' density head or from the occupancy logits (``density_from``); a head whose
        ``input`` is 'occupancy_logits' prepares its volume from the logits.

        For the stencil sampler every volume is laid out once here as that sampler reads it:
        channels-last (a volume is then a table of rows, ``volume_table``) and in fp32, the
        precision grid_sample computes in under autocast, instead of at every chunk; the batch
        entries' gradients come back as one tensor in that layout (``batch_entries``).
        """
        if self.density_head is not None:
            density = softplus_density(self.density_head(feats), self.cfg.density_shift)
        elif logits is None:
            raise ValueError("renderer: model.renderer.density_from=occupancy needs the occupancy logits")
        else:
            density = occupancy_density(logits, self.free_id, self.voxel_size, class_weights)
        volumes = []
        for name, head in self.heads.items():
            if head.input == "occupancy_logits" and logits is None:
                raise ValueError(f"renderer: head '{name}' renders the occupancy logits, and none were given")
            volumes.append(head.prepare(logits if head.input == "occupancy_logits" else feats))
        B = feats.shape[0]
        if self._uses_stencil(feats.device):
            def entries(v):
                return batch_entries(at_least_fp32(v).contiguous(memory_format=torch.channels_last_3d))
        else:
            def entries(v):
                return [v[b : b + 1] for b in range(B)]
        per_volume = [entries(density)] + [entries(v) if v is not None else [density.new_empty(0)] * B for v in volumes]
        return [(d, list(vs)) for d, *vs in zip(*per_volume)]

    def _rays(self, cam2ego: Tensor, intrinsics: Tensor, size: tuple[int, int], idx: Tensor | None, jitter: bool):
        """``h3o.model.rays.camera_rays`` in this renderer's grid."""
        return camera_rays(cam2ego, intrinsics, size, idx, jitter, self.range_min, self.range_max, self.cfg.near)

    def forward(self, feats: Tensor, batch: dict, rays_per_sample: int | None = None, class_weights: Tensor | None = None,
                logits: Tensor | None = None):
        """Render the supervised pixels of a batch and return the unweighted losses.

        Each head supervises its labelled pixels that the beyond-grid rule keeps (``AuxHead.supervised``);
        ``rays_per_sample`` rays are drawn among those (``ray_draw``), so every drawn ray reaches at
        least one loss.

        Args:
            feats: (B, C, X, Y, Z) occupancy-head features.
            batch: the sample contract: ``cam2ego`` (B, N, 4, 4), ``label_intrinsics`` (B, N, 3, 3) and
                each head's label map (B, N, [D,] h, w); ``depth`` (B, N, h, w) also for
                ``beyond_grid: ignore``.
            rays_per_sample: overrides ``cfg.rays_per_sample``.
            class_weights: (K,) per-class weights of the 3D loss, for heads that weight their classes.
            logits: (B, K, X, Y, Z) occupancy logits (needed by ``density_from: occupancy``).
        Returns:
            {head name: loss, "distortion": loss (if its weight > 0)}, and the counts of what reached
            them: {"num_rays": rays rendered, "rays/<head>": rays each head's loss used, plus what a
            head reports of its rays (``AuxHead.ray_stats``)}.
        """
        volumes = self._volumes(feats, logits, class_weights)
        n_current = batch["cam2ego"].shape[1]
        batch, view_weight = self.with_neighbours(batch)
        neighbour_rays = 0
        labels = {name: batch[head.label_key] for name, head in self.heads.items()}
        B, N = batch["cam2ego"].shape[:2]
        h, w = next(iter(labels.values())).shape[-2:]
        for name, lab in labels.items():
            if lab.shape[:2] != (B, N) or lab.shape[-2:] != (h, w):
                raise ValueError(f"renderer: label '{self.heads[name].label_key}' has shape {tuple(lab.shape)}, expected (B={B}, N={N}, ..., {h}, {w})")
        surface, kept, voxel_classes = self.label_geometry(batch)
        if self.entry_class_heads() and batch.get("depth") is None:
            raise ValueError(f"renderer: model.aux.{self.entry_class_heads()[0]}.target=voxel_entry needs the LiDAR 'depth' labels "
                             "in the batch (H3OModule.data_label_specs() asks the dataset for them)")
        if self.window_heads() and batch.get("depth") is None:
            raise ValueError(f"renderer: model.aux.{self.window_heads()[0]} needs the LiDAR 'depth' labels in the batch "
                             "(H3OModule.data_label_specs() asks the dataset for them)")
        usable = torch.stack([head.supervised(labels[name], kept) for name, head in self.heads.items()])  # (H, B, N, h, w)
        k = self.cfg.rays_per_sample if rays_per_sample is None else rays_per_sample
        outs = {name: [] for name in self.heads}
        targets = {name: [] for name in self.heads}
        used = {name: [] for name in self.heads}
        entry, windows = [], []
        wants_entry = self._wants_entry_depth()
        wants_window = bool(self.window_heads())
        lidar_depth = batch.get("depth")  # (B, N, h, w) camera-z metres, 0 = no label
        entry_class = {name: [] for name in voxel_classes}
        dist = []
        ray_weight = []
        use_ckpt = self.cfg.checkpoint and torch.is_grad_enabled()
        for b in range(B):
            flat = usable[:, b].reshape(len(self.heads), -1)
            idx = draw_rays(flat, k, self.cfg.ray_draw, classes=self._pixel_classes(batch, b))
            if idx.numel() == 0:
                continue
            idx, origins, dirs, cam_rot, jitter = self._rays(batch["cam2ego"][b], batch["label_intrinsics"][b], (h, w), idx,
                                                        jitter=self.cfg.jitter and self.training)
            if wants_entry or voxel_classes or wants_window:  # one voxel walk to the LiDAR surface serves every target
                d = lidar_depth[b].reshape(-1)[idx].to(dirs.dtype)
                t_hit, hit, voxel = first_entry(origins, dirs, surface[b], self.range_min, self.range_max, self.voxel_size,
                                                with_voxel=True)
            if wants_entry:
                entry.append(depth_at_entry(t_hit, hit, d))
            window = None
            if wants_window:
                t_far = ray_box_intersect(origins, dirs, self.range_min, self.range_max, self.cfg.near)[1]
                window = label_windows(origins, dirs, t_hit, hit, voxel, d, t_far, self.range_min, self.voxel_size, surface[b].shape)
                windows.append(window)
            for name, classes in voxel_classes.items():
                entry_class[name].append(classes_at_entry(t_hit, hit, voxel, d, classes[b]))
            if view_weight is not None:
                view = idx // (h * w)  # the camera of each drawn pixel
                ray_weight.append(view_weight[b, view])
                neighbour_rays += int((view >= n_current).sum())
            for j, name in enumerate(self.heads):
                lab = pixels_last(labels[name])[b]
                targets[name].append(lab.reshape(N * h * w, *lab.shape[3:])[idx])
                used[name].append(flat[j, idx])
            for res in self._render_rays(origins, dirs, cam_rot, jitter, *volumes[b], use_ckpt, window,
                                         surface[b] if wants_window else None):
                for name, r in zip(self.heads, res[:-1]):
                    outs[name].append(r)
                dist.append(res[-1])
        losses = {}
        if not dist:
            zero = feats.sum() * 0.0
            info = {"num_rays": 0} | {f"rays/{name}": 0 for name in self.heads}
            return {name: zero for name in self.heads} | ({"distortion": zero} if self.cfg.distortion_weight > 0 else {}), info
        info = {"num_rays": int(sum(d.numel() for d in dist))}
        entry_depth = torch.cat(entry) if entry else None
        weight = torch.cat(ray_weight) if ray_weight else None
        if weight is not None:
            info["rays/neighbour"] = neighbour_rays
        window = torch.cat(windows) if windows else None
        for name, head in self.heads.items():
            ctx = LossContext(keep=torch.cat(used[name]), class_weights=class_weights, entry_depth=entry_depth, weight=weight,
                              window=window, free_id=self.free_id)
            rendered, target = at_least_fp32(torch.cat(outs[name])), torch.cat(targets[name])  # losses in fp32: under autocast a head's MLP output is bf16
            if name in entry_class:
                target, info[f"rays/{name}_entry_class"], info[f"rays/{name}_relabelled"] = with_entry_classes(
                    target, torch.cat(entry_class[name]), ctx.keep)
            losses[name] = head.loss(rendered, target, ctx)
            info[f"rays/{name}"] = int(ctx.keep.sum())
            info |= head.ray_stats(name, rendered.detach(), target, ctx)
        if self.cfg.distortion_weight > 0:
            d = at_least_fp32(torch.cat(dist))
            losses["distortion"] = d.mean() if weight is None else (weight.to(d.dtype) * d).sum() / weight.sum().clamp_min(1e-12)
        return losses, info

    def _wants_entry_depth(self) -> bool:
        """A head's loss needs the rays' voxel-entry depths (``LossContext.entry_depth``)."""
        return any(getattr(hd, "wants_entry_depth", False) for hd in self.heads.values())

    def window_heads(self) -> list[str]:
        """The heads whose loss reads where each ray's label surface lies (``LossContext.window``, ``label_windows``)."""
        return [name for name, hd in self.heads.items() if getattr(hd, "wants_label_window", False)]

    def needs_lidar_depth(self) -> bool:
        """A head's target needs the batch's LiDAR ``depth`` map whatever heads read it (voxel-entry classes, label windows)."""
        return bool(self.entry_class_heads() or self.window_heads())

    def entry_class_heads(self) -> list[str]:
        """The heads whose semantic target is their entry voxel's class (``target: voxel_entry``)."""
        return [name for name, hd in self.heads.items() if getattr(hd, "wants_entry_class", False)]

    def _needs_surface(self) -> bool:
        """The LiDAR surface is walked to by the voxel-entry depth and by the beyond-grid rule of dense labels."""
        return self._wants_entry_depth() or self.needs_lidar_depth() or self.cfg.beyond_grid == "ignore"

    def _pixel_classes(self, batch: dict, b: int) -> Tensor | None:
        """(N h w,) int64 class of each label pixel of sample ``b`` for the class-balanced draw: the dense 2D
        semantics where the batch has them (every surface pixel), else the LiDAR ones; None unless
        ``ray_draw: balanced``."""
        if self.cfg.ray_draw != "balanced":
            return None
        for key in ("semantics_dense", "semantics"):
            if key in batch:
                return batch[key][b].reshape(-1)
        return None

    def with_neighbours(self, batch: dict) -> tuple[dict, Tensor | None]:
        """The batch with its neighbour views (``nb_cam2ego`` (B, K, N, 4, 4), ``nb_label_intrinsics``, ``nb_<key>``
        (B, K, N, ..., h, w)) appended as K x N more cameras after the N current ones, and each camera's ray
        weight (B, N (1 + K)): 1 for a current camera, ``neighbour_weight`` for a neighbour's; (batch, None)
        without neighbour views or with ``neighbour_weight`` 0."""
        if "nb_cam2ego" not in batch or self.cfg.neighbour_weight <= 0:
            return batch, None
        B, N = batch["cam2ego"].shape[:2]
        K = batch["nb_cam2ego"].shape[1]
        merged = append_neighbour_views(batch, sorted({hd.label_key for hd in self.heads.values()} | {"depth"}))
        weight = torch.full((B, N * (1 + K)), float(self.cfg.neighbour_weight), device=batch["cam2ego"].device)
        weight[:, :N] = 1.0
        return merged, weight

    def label_geometry(self, batch: dict, with_classes: bool = True) -> tuple[Tensor | None, Tensor | None, dict[str, Tensor]]:
        """(surface, kept, voxel_classes) of a batch: the LiDAR surface (B, X, Y, Z) bool where a rule walks to
        it (``lidar_surface``; None otherwise), the kept label pixels (B, N, h, w) bool (``kept_pixels``; None =
        all) and, with ``with_classes``, for each head whose target is its entry voxel's class, {name: (B, X * Y * Z)
        int16} the majority class of that head's labels among the LiDAR points of each voxel (``lidar_classes``;
        -1: none); each sample's taken from ``self.geometry`` when seen before (the classes under a key of
        their own, so the validation's ``kept_pixels`` does not compute them)."""
        if batch.get("depth") is None or not self._needs_surface():  # every rule walks to the LiDAR surface
            return None, None, {}
        needs_kept = self.cfg.beyond_grid == "ignore"
        class_heads = self.entry_class_heads() if with_classes else []
        wants_surface = self._wants_entry_depth() or self.needs_lidar_depth()
        per_sample, classes = [], {name: [] for name in class_heads}
        for b in range(batch["depth"].shape[0]):
            one = {k: batch[k][b:b + 1] for k in ("depth", "cam2ego", "label_intrinsics")}
            key = label_geometry_key(batch, b)

            def compute(one=one):
                surface = lidar_surface(one, self.range_min, self.range_max, self.voxel_size, self.cfg.surface_closing)
                kept = kept_pixel_mask(one, self.range_min, self.range_max, self.cfg.near, surface)[0] if needs_kept else None
                return (surface[0] if wants_surface else None), kept

            per_sample.append(self.geometry.get(key, compute))
            for name in class_heads:
                lab = batch[self.heads[name].label_key][b:b + 1]

                def vote(one=one, lab=lab, name=name):
                    return lidar_classes(one, lab, self.heads[name].num_classes, self.free_id, self.range_min, self.range_max,
                                         self.voxel_size)[0].to(torch.int16)

                classes[name].append(self.geometry.get(None if key is None else (key, "classes", name), vote))
        surface = torch.stack([s for s, _ in per_sample]) if wants_surface else None
        kept = torch.stack([k for _, k in per_sample]) if needs_kept else None
        return surface, kept, {name: torch.stack(c) for name, c in classes.items()}

    def kept_pixels(self, batch: dict) -> Tensor | None:
        """(B, N, h, w) bool: the label pixels whose surface lies inside the grid, which the heads
        supervise and are scored on (``h3o.model.rays.kept_pixel_mask``), or None (all) without
        ``beyond_grid: ignore`` or a LiDAR ``depth`` map (B, N, h, w) in the batch. Training (``forward``)
        and the validation scores use this one rule."""
        return self.label_geometry(batch, with_classes=False)[1]

    def loss_weights(self) -> dict[str, float]:
        w = {name: float(head.weight) for name, head in self.heads.items()}
        if self.cfg.distortion_weight > 0:
            w["distortion"] = float(self.cfg.distortion_weight)
        return w

    @torch.no_grad()
    def render_maps(self, feats: Tensor, cam2ego: Tensor, label_intrinsics: Tensor, size: tuple[int, int],
                    logits: Tensor | None = None, class_weights: Tensor | None = None) -> dict:
        """Render full maps of every head (for visualisation): {name: (B, N, h, w, D)}; ``logits`` and
        ``class_weights`` as in ``forward``."""
        volumes = self._volumes(feats, logits, class_weights)
        B, N = cam2ego.shape[:2]
        h, w = size
        out = {name: [] for name in self.heads}
        for b in range(B):
            idx, origins, dirs, cam_rot, jitter = self._rays(cam2ego[b], label_intrinsics[b], (h, w), None, jitter=False)
            parts = {name: [] for name in self.heads}
            for res in self._render_rays(origins, dirs, cam_rot, jitter, *volumes[b], use_ckpt=False):
                for name, r in zip(self.heads, res[:-1]):
                    parts[name].append(r)
            for name in self.heads:
                rendered = torch.cat(parts[name])
                # back from the rays' (length-sorted) order to pixel order
                full = torch.empty_like(rendered).index_copy_(0, idx, rendered)
                out[name].append(full.view(N, h, w, -1))
        return {name: torch.stack(v) for name, v in out.items()}
