"""The interface every auxiliary renderer implements."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from h3o.data.aux_labels import LabelSpec
from h3o.model.raymarch import RaySamples
from h3o.model.sampling import stencil_gather


class RayFields:
    """What a head may read while rendering one chunk of rays of one batch element.

    Attributes:
        samples: the rays' ``RaySamples``.
        cam_rot: (R, 3, 3) camera-to-ego rotation of each ray's camera.
        min_weight: samples whose rendering weight is below it may be skipped by ``composite``.
        stencil: optional ``trilinear_stencil`` (index, weight) of every sample of ``samples.points``
            for volumes of spatial size ``stencil_size``: ``sample_at`` and ``composite`` then read
            such volumes through it (the stencil sampler) instead of locating the points again.
        window: (R, 4) or None: each ray's label surface spans ``[t_in, t_out)`` in units of t, of its entry voxel
            and of its point's voxel (``h3o.model.raymarch.label_windows``: inf for a free-space ray, NaN for a ray
            without one), given where a head reads it (``wants_label_window``; ``pick_window`` picks one kind).
        on_surface: (R, M) bool or None: the samples lying in a voxel that holds a LiDAR point of the sample
            (its LiDAR surface), given with ``window``.
    """

    def __init__(self, samples: RaySamples, cam_rot: Tensor, sampler, min_weight: float = 0.0,
                 stencil: tuple[Tensor, Tensor] | None = None, stencil_size: tuple[int, ...] | None = None,
                 window: Tensor | None = None, on_surface: Tensor | None = None):
        self.samples = samples
        self.window = window
        self.on_surface = on_surface
        self.cam_rot = cam_rot
        self._sampler = sampler
        self.min_weight = min_weight
        self.stencil = stencil
        self.stencil_size = tuple(stencil_size) if stencil_size is not None else None

    def sample_at(self, volume: Tensor, r: Tensor, i: Tensor) -> Tensor:
        """Trilinear reads at the samples ``(r, i)`` (ray, sample index tensors of one shape S):
        (*S, C); the trilinear values of ``volume`` at ``samples.points[r, i]``."""
        if self.stencil is not None and tuple(volume.shape[2:]) == self.stencil_size:
            flat = (r * self.samples.t.shape[1] + i).reshape(-1)
            index, weight = self.stencil
            values = stencil_gather(volume, index[:, flat], weight[:, flat])
        else:
            values = self._sampler(volume, self.samples.points[r, i].reshape(1, -1, 3))[0]
        return values.view(*r.shape, values.shape[-1])  # (not -1: no sample kept is (0, C))

    def composite(self, volume: Tensor, within: Tensor | None = None, detach_weights: bool = False) -> Tensor:
        """``sum_i w_i V(p_i)`` over the valid samples of every ray, or only those of the (R, M) bool
        mask ``within`` (e.g. each ray's leading samples): (R, C). ``detach_weights``: the weights are
        constants of the gradient, which then reaches ``volume`` at the samples only, not the density.

        Only samples with weight >= ``min_weight`` are read from ``volume`` (the weights are
        detached for this choice only): most samples of a ray lie in empty space before the surface
        or behind it, and reading (and back-propagating into) a many-channel volume at all of them
        dominates the cost of rendering. ``min_weight = 0`` reads every valid sample (exact).
        """
        s = self.samples
        w = s.weights
        keep = s.valid if within is None else s.valid & within
        if self.min_weight > 0:
            keep = keep & (w.detach() >= self.min_weight)
        r, i = keep.nonzero(as_tuple=True)
        values = self.sample_at(volume, r, i)  # (Q, C)
        out = values.new_zeros(w.shape[0], values.shape[1])
        wi = w[r, i].detach() if detach_weights else w[r, i]
        return out.index_add(0, r, wi.unsqueeze(1) * values)


@dataclass
class LossContext:
    """What a head's loss may use besides its rendered values and labels, for the R rays of a batch.

    Attributes:
        keep: (R,) bool or None: the rays this head supervises (its ``supervised`` pixels: labelled, and
            kept by ``RendererConfig.beyond_grid``); the renderer draws rays for every head together, so
            a ray may carry another head's label only. None = every ray.
        class_weights: (K,) or None: the 3D loss's per-class weights (``model.class_weights``).
        entry_depth: (R,) or None: for rays with a LiDAR depth label, the depth at which the ray first
            enters a voxel holding a LiDAR point of the sample (``h3o.model.raymarch.first_occupied_depth``),
            else 0; computed only for a head with ``wants_entry_depth`` (the walk to the sample's LiDAR
            surface, ``h3o.model.rays.lidar_surface``).
        weight: (R,) or None: each ray's weight in the loss's mean (a neighbouring pose's rays count
            ``model.renderer.neighbour_weight``, the current cameras' 1); None = all 1.
        window: (R, 4) or None: each ray's label surface spans (``RayFields.window``), for a head with
            ``wants_label_window``.
        free_id: the free class of the occupancy logits (None where the renderer was not given it).
    """

    keep: Tensor | None = None
    class_weights: Tensor | None = None
    entry_depth: Tensor | None = None
    weight: Tensor | None = None
    window: Tensor | None = None
    free_id: int | None = None

    def mask(self, valid: Tensor) -> Tensor:
        """``valid`` (R,) bool restricted to the kept rays."""
        return valid if self.keep is None else valid & self.keep


class AuxHead(nn.Module):
    """An auxiliary renderer: renders one value per ray and scores it against a 2D label map.

    Subclasses set ``labels`` (the ``LabelSpec`` of their label map: key, dtypes, "no label", flip,
    drawing, synthetic label; see ``h3o.data.aux_labels``) and implement ``render`` and ``loss``;
    ``prepare`` may build a per-voxel volume once per forward pass. ``score_metric``,
    ``update_score`` and ``score_results`` give the head a reconstruction score at validation (none
    by default).
    """

    labels: LabelSpec = LabelSpec()
    input: str = "features"
    """What ``prepare`` receives: 'features' (the occupancy features (B, C, X, Y, Z)) or
    'occupancy_logits' (the occupancy head's logits (B, K, X, Y, Z))."""

    def __init__(self, weight: float):
        super().__init__()
        self.weight = weight

    @property
    def label_key(self) -> str:
        """The batch key of this head's (B, N, [D,] h, w) label map."""
        return self.labels.key

    def prepare(self, feats: Tensor) -> Tensor | None:
        """Per-voxel volume (B, C, X, Y, Z) computed once per forward pass from the occupancy
        features (or from the occupancy logits, when ``input`` says so), or None."""
        return None

    def labelled(self, labels: Tensor) -> Tensor:
        """(B, N, h, w) bool: pixels with a label (whose rays this head needs)."""
        return self.labels.labelled(labels)

    def supervised(self, labels: Tensor, kept: Tensor | None) -> Tensor:
        """(B, N, h, w) bool: the pixels this head's loss uses, given its labels and the beyond-grid
        rule's ``kept`` (B, N, h, w) bool (None = every pixel): its labelled pixels that are kept."""
        has = self.labelled(labels)
        return has if kept is None else has & kept

    def ray_stats(self, name: str, rendered: Tensor, target: Tensor, ctx: LossContext) -> dict[str, float]:
        """What the head reports of the rays it supervised in one batch, beyond their count (logged
        beside the losses as ``train/<key>``), e.g. the depth head's free-space rays; none by default."""
        return {}

    def render(self, fields: RayFields, volume: Tensor | None) -> Tensor:
        """(R, D) rendered values for the chunk's rays; ``volume`` is this head's prepared
        (1, C, X, Y, Z) volume of the current batch element (or None)."""
        raise NotImplementedError

    def loss(self, rendered: Tensor, target: Tensor, ctx: LossContext | None = None) -> Tensor:
        """Scalar loss of (R, D) rendered values against (R, ...) labels gathered at the rays;
        ``ctx`` says which rays count and carries the class weights."""
        raise NotImplementedError

    # ------------------------------------------------------------------ validation scores
    def score_metric(self, num_classes: int, free_id: int):
        """A fresh torchmetrics Metric that scores this head's full rendered maps, or None (no score)."""
        return None

    def update_score(self, metric, rendered: Tensor, labels: Tensor) -> None:
        """Update ``metric`` with rendered maps (B, N, h, w, D) and the batch's labels (B, N, [D,] h, w)."""
        raise NotImplementedError

    def score_results(self, metric) -> dict[str, float]:
        """``metric``'s scores as the flat {key: float} of ``results.json["reconstruction"]``."""
        raise NotImplementedError


def pick_window(window: Tensor, kind: str) -> Tensor:
    """The (R, 2) spans of one kind ('entry' or 'point', ``h3o.model.raymarch.WINDOWS``) of ``label_windows``' (R, 4)."""
    return window[:, :2] if kind == "entry" else window[:, 2:]


def pixels_last(labels: Tensor) -> Tensor:
    """(B, N, D, h, w) -> (B, N, h, w, D); (B, N, h, w) unchanged."""
    return labels.permute(0, 1, 3, 4, 2) if labels.dim() == 5 else labels

