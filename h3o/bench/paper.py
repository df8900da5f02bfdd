"""The paper setting, measured (``python -m h3o.bench --paper``): one training step at the paper's shapes, its
peak memory per stage, and what the data loader costs per sample on files of the prepared format.

The step. The configured model (``conf/occ3d_nuscenes.yaml``: ResNet101, 6 x 352x704, 200x200x16) on a
batch of 1 whose 2D labels are 6 x 900x1600 per pose, for the sample's own pose and ``PAPER_NEIGHBOURS``
neighbouring poses (7 x 6 x 900 x 1600 = 60.5 M label pixels). The labels come from the bench's synthetic
scene (``h3o.bench.inputs.scene_view``: ground and a 30 m wall seen by the nuScenes rig) at these densities:

- depth and semantics, LiDAR-projected: as many pixels as one nuScenes keyframe's sweep fills in its six
  images, 22,152 a pose, 0.26 % of the pixels at 900x1600 (``h3o.bench.paper_setting.LIDAR_PIXELS``);
- normals dense, as the paper's foundation-model maps (every pixel that meets the scene), or at the LiDAR
  density with ``normals="lidar"``.

Every labelled pixel the renderer's rules keep (``model.renderer.beyond_grid``) casts one ray
(``rays_per_sample=0``); ``rays`` > 0 renders a random subset and extrapolates the renderer's cost per ray
to the full count (``extrapolate``). The renderer checkpoints its ray chunks here whatever the config
says: without it every sample of every ray would be kept for the backward pass.

The loader. ``write_loader_dataset`` writes samples of the prepared format (docs/FORMAT.md) at those
shapes: six 900x1600 JPEGs (the nuScenes keyframe's own where ``images`` names a folder holding them),
``labels2d.npz`` and ``neighbours.npz`` at those densities, and ``labels.npz``; ``loader_job`` reads them
as one DataLoader worker does (one torch thread): ``load_raw_sample``, the training ``Transform`` and
``to_contract``, each timed. ``workers_needed`` is then how many such workers keep one device fed.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from h3o.bench.inputs import label_stats, rig_tensors, scene_view, synthetic_train_batch
from h3o.bench.markdown import PAPER_RECORDS, paper_block
from h3o.bench.measure import PeakMemory, device_info, model_config_from, run_worker, spec_for, stage_timers, sync
from h3o.bench.paper_setting import CPU_GEOMETRY_CAMERAS, CPU_PAPER_RAYS, FIXTURE_IMAGES, NEIGHBOUR_SPACING_M, PAPER_LABEL_SIZE, PAPER_NEIGHBOURS
from h3o.bench.paper_setting import lidar_fraction as lidar_fraction_at
from h3o.bench.peak_rss import PeakRSS, proc_status_kib, release_cpu_heap, trim_cpu_heap
from h3o.bench.run import bench_amp, camera_count, input_size
from h3o.core.doc_blocks import markers, rewrite_blocks
from h3o.core.hardware import autocast_ctx, describe_machine
from h3o.core.io import atomic_write_json
from h3o.core.structured import dataclass_from_dict
from h3o.data.aux_labels import DEFAULT_LABELS
from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE
from h3o.data.contract import to_contract
from h3o.data.dataset import PreparedDataset
from h3o.data.prepared import (
    DatasetMeta,
    load_image,
    load_raw_sample,
    read_meta,
    read_split,
    sample_dir,
    save_labels2d,
    save_neighbours,
    write_meta,
    write_occ_labels,
    write_sample_json,
    write_split,
)
from h3o.data.rig import nuscenes_rig
from h3o.data.transforms import Transform, TransformConfig
from h3o.lit.module import H3OModule
from h3o.lit.optim import OptimConfig
from h3o.model.rays import kept_pixel_mask, label_geometry_key, lidar_surface


def neighbour_offsets(k: int) -> list[int]:
    """Frame offsets of the ``k`` nearest keyframes: -1, +1, -2, +2, ..."""
    return [(i // 2 + 1) * (-1 if i % 2 == 0 else 1) for i in range(k)]


def workers_needed(loader_s_per_sample: float, batch_size: int, step_s: float) -> int:
    """Data-loader workers that keep one device fed: each prepares a batch of ``batch_size`` samples in
    ``loader_s_per_sample`` x ``batch_size`` seconds while the device takes ``step_s`` per batch, so
    ceil(loader time per batch / step time) of them, at least 1."""
    if step_s <= 0:
        raise ValueError(f"step time must be > 0, got {step_s}")
    return max(1, math.ceil(loader_s_per_sample * batch_size / step_s))


def extrapolate(step_s: float, rays: int, step_small_s: float, rays_small: int, full_rays: int) -> dict:
    """The step at ``full_rays`` rays from the steps at ``rays`` and at ``rays_small`` < ``rays``: a step costs a
    fixed part (the network, the renderer's label geometry over every pixel, the ray draw) plus a cost per ray
    rendered, which the two steps give (their difference over their rays' difference; clipped at 0, a
    difference within the noise); ``full_rays`` rays then cost ``step_s`` plus that for each ray more.
    Returns ``renderer_s_per_ray`` and ``step_s_extrapolated``."""
    if not 0 < rays_small < rays:
        raise ValueError(f"need 0 < rays_small < rays, got {rays_small}, {rays}")
    per_ray = max(0.0, step_s - step_small_s) / (rays - rays_small)
    return {"renderer_s_per_ray": per_ray, "step_s_extrapolated": step_s + per_ray * (full_rays - rays)}


# ---------------------------------------------------------------- the batch
def neighbour_poses(cam2ego: torch.Tensor, offsets: list[int], spacing: float = NEIGHBOUR_SPACING_M) -> torch.Tensor:
    """(K, N, 4, 4): the rig ``cam2ego`` (N, 4, 4) moved ``offset x spacing`` metres along ego x, in the sample's
    ego frame (the car driving straight)."""
    out = cam2ego[None].repeat(len(offsets), 1, 1, 1)
    out[..., 0, 3] += torch.tensor([o * spacing for o in offsets], dtype=cam2ego.dtype)[:, None]
    return out


def pose_labels(cam2ego: torch.Tensor, label_K: torch.Tensor, label_size, labels, lidar_fraction: float, normals: str,
                generator: torch.Generator) -> dict:
    """{key: (N, [C,] h, w)} of each spec of ``labels`` for one pose: LiDAR-like maps on a random ``lidar_fraction``
    of the pixels (drawn among those meeting the scene), normals dense or (``normals="lidar"``) on the same pixels."""
    view = scene_view(cam2ego, label_K, tuple(label_size))
    hit = view.depth > 0
    p_hit = min(1.0, lidar_fraction * hit.numel() / max(1, int(hit.sum())))
    view.lidar = (torch.rand(hit.shape, generator=generator) < p_hit) & hit
    out = {s.key: s.synthetic_label(view) for s in labels}
    if normals == "lidar" and "normals" in out:
        out["normals"] = out["normals"] * view.lidar[:, None]
    return out


def paper_batch(model_cfg, labels, n_cams: int, image_size, label_size=PAPER_LABEL_SIZE, neighbours: int = PAPER_NEIGHBOURS,
                lidar_fraction: float | None = None, normals: str = "dense", device="cpu", seed: int = 0) -> dict:
    """A batch of 1 of the sample contract at the paper's shapes: ``synthetic_train_batch``'s, its 2D labels
    re-drawn at ``lidar_fraction`` (``pose_labels``; default the keyframe's ``lidar_fraction``) and ``neighbours``
    neighbouring poses' labels (``nb_*``)."""
    lidar_fraction = lidar_fraction_at(label_size) if lidar_fraction is None else lidar_fraction
    if normals not in ("dense", "lidar"):
        raise ValueError(f"normals must be 'dense' or 'lidar', got {normals!r}")
    batch = synthetic_train_batch(model_cfg, n_cams, image_size, (8, 8), lidar_fraction, "cpu", seed, labels=())
    label_K, T = rig_tensors(n_cams, label_size)
    g = torch.Generator().manual_seed(seed + 2)
    batch["label_intrinsics"] = label_K[None]
    batch |= {k: v[None] for k, v in pose_labels(T, label_K, label_size, labels, lidar_fraction, normals, g).items()}
    if neighbours:
        offsets = neighbour_offsets(neighbours)
        poses = neighbour_poses(T, offsets)
        views = [pose_labels(p, label_K, label_size, labels, lidar_fraction, normals, g) for p in poses]
        batch["nb_cam2ego"] = poses[None]
        batch["nb_label_intrinsics"] = label_K.expand(neighbours, -1, -1, -1)[None].clone()
        batch["nb_offsets"] = torch.tensor(offsets)[None]
        batch |= {f"nb_{s.key}": torch.stack([v[s.key] for v in views])[None] for s in labels}
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def seed_label_geometry(renderer, batch: dict, cameras: int) -> bool:
    """Compute the label geometry of ``batch`` (its neighbour views merged, ``with_neighbours``) ``cameras`` cameras
    at a time and store it in ``renderer``'s cache under the key its forward looks it up by: the LiDAR surface
    of all the sample's points (``lidar_surface``), then the beyond-grid mask (``kept_pixel_mask``), whose voxel
    walk is one per pixel, so that walking the cameras in turn gives the values of the walk of all of them at
    once at a fraction of its memory (at 60 M label pixels that walk holds about 0.6 KB a pixel). False, with
    nothing stored, where the renderer walks no mask (``beyond_grid`` other than 'ignore', no depth map) or
    keeps no cache."""
    cfg = renderer.cfg
    if cfg.beyond_grid != "ignore" or "depth" not in batch or cfg.geometry_cache <= 0:
        return False
    merged, _ = renderer.with_neighbours(batch)
    for b in range(merged["depth"].shape[0]):
        one = {k: merged[k][b:b + 1] for k in ("depth", "cam2ego", "label_intrinsics")}
        surface = lidar_surface(one, renderer.range_min, renderer.range_max, renderer.voxel_size, cfg.surface_closing)
        n = one["depth"].shape[1]
        kept = torch.cat([kept_pixel_mask({k: v[:, c:c + cameras] for k, v in one.items()}, renderer.range_min, renderer.range_max,
                                          cfg.near, surface)[0] for c in range(0, n, cameras)])
        renderer.geometry.get(label_geometry_key(merged, b), lambda surface=surface, kept=kept: (surface[0], kept))
    return True


def supervised_pixels(renderer, batch: dict) -> int:
    """The label pixels of ``batch`` (its neighbour views included) that some head of ``renderer`` supervises:
    the rays ``rays_per_sample=0`` renders (the first lines of ``VolumeRenderer.forward``)."""
    merged, _ = renderer.with_neighbours(batch)
    _, kept, _ = renderer.label_geometry(merged, with_classes=False)
    usable = torch.stack([head.supervised(merged[head.label_key], kept) for head in renderer.heads.values()])
    return int(usable.any(0).sum())


# ---------------------------------------------------------------- memory per stage
class MemoryWindows:
    """Peak memory of consecutive stretches of one step: ``mark(name)`` ends the stretch running and starts
    ``name``'s; ``done()`` ends the last. ``peaks[name]``: the highest memory during the stretch over the
    memory at the step's start (``start()``); ``total``: the highest of them. On CUDA ``max_memory_allocated``,
    reset at each mark; on CPU the resident set's high-water mark (VmHWM), reset through ``/proc/self/clear_refs``.
    Where that file is not writable the stretches are not measured (``method`` says so)."""

    def __init__(self, device: str):
        self.cuda = device.startswith("cuda")
        self.peaks: dict[str, int] = {}
        self.name: str | None = None
        self.method = "cuda max_memory_allocated, reset at each stage" if self.cuda else \
            "peak RSS (VmHWM, reset at each stage through /proc/self/clear_refs)"
        self.ok = True

    def _reset(self) -> int:
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            return torch.cuda.memory_allocated()
        try:
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            self.ok = False
            self.method = "not measured: /proc/self/clear_refs is not writable"
        return proc_status_kib("VmRSS") * 1024

    def _high(self) -> int:
        if self.cuda:
            torch.cuda.synchronize()
            return torch.cuda.max_memory_allocated()
        return proc_status_kib("VmHWM") * 1024

    def start(self, name: str = "other") -> None:
        self.base = self._reset()
        self.name = name

    def mark(self, name: str) -> None:
        high = self._high() - self.base
        self.peaks[self.name] = max(self.peaks.get(self.name, 0), high)
        self._reset()
        self.name = name

    def done(self) -> None:
        self.mark("other")

    @property
    def total(self) -> int:
        return max(self.peaks.values(), default=0)


STEP_STAGES = ("backbone", "lifter", "occ_head", "renderer", "backward")
"""The stages of a training step timed and measured: the network's three, the renderer with its heads'
losses, and the backward pass."""


def _stage_hooks(module, on_pre, on_post) -> list:
    handles = []
    for name in STEP_STAGES[:-1]:
        mod = getattr(module.net, name) if name != "renderer" else module.renderer
        if mod is None:
            continue
        handles += [mod.register_forward_pre_hook(lambda m, a, name=name: on_pre(name)),
                    mod.register_forward_hook(lambda m, a, o, name=name: on_post(name))]
    return handles


# ---------------------------------------------------------------- the step job
def _renderer_timer(module, device: str, totals: dict):
    """Hooks adding the renderer's forward time to ``totals["renderer"]``; returns their handles."""
    if module.renderer is None:
        return []
    start = {}

    def pre(m, a):
        sync(device)
        start["t"] = time.perf_counter()

    def post(m, a, o):
        sync(device)
        totals["renderer"] = totals.get("renderer", 0.0) + time.perf_counter() - start["t"]

    return [module.renderer.register_forward_pre_hook(pre), module.renderer.register_forward_hook(post)]


def paper_step_job(spec: dict) -> dict:
    """The paper-setting training step (see the module docstring). spec: model (dict), n_cams, image_size,
    label_size, neighbours, lidar_fraction, normals, rays (0 = every supervised pixel), device, amp, repeats.

    Returns the supervised pixels (``full_rays``) and the rays rendered, the label geometry's time
    (``geometry_s``, once; ``geometry_s_per_step`` what a step of the config pays for it), the median step times
    with and without the rendered heads, the label geometry cached, and per stage (``stage_s``, the backward pass
    included), the peak memory per stage of one step with the heads (``stage_peak_mem_bytes``, each over the
    memory at the step's start) and of the whole step, for a subset of the rays the cost per ray and the step
    extrapolated to all of them, and ``step_s_full``: the step at every supervised pixel with its label geometry.
    """
    device, amp = spec["device"], spec.get("amp", "none")
    cfg = model_config_from(spec["model"])
    cfg.renderer.checkpoint = True
    cfg.renderer.rays_per_sample = int(spec["rays"])
    # the label geometry (a voxel walk of every label pixel, minutes at these shapes on a CPU) depends on the batch
    # only: computed and timed once (``supervised_pixels``), cached for the timed steps, and added back to each step
    # where the config recomputes it every step (geometry_cache 0, as the paper setting's 28k samples need)
    geometry_cache = cfg.renderer.geometry_cache
    cfg.renderer.geometry_cache = max(1, geometry_cache)
    torch.manual_seed(0)
    module = H3OModule(cfg, OptimConfig(), free_id=cfg.num_classes - 1,
                       class_names=[str(i) for i in range(cfg.num_classes)]).to(device).train()
    if module.renderer is None:
        raise ValueError("the paper setting renders 2D heads: the config enables none (model.aux)")
    t = time.perf_counter()
    batch = paper_batch(cfg, module.data_label_specs(), spec["n_cams"], tuple(spec["image_size"]), tuple(spec["label_size"]),
                        int(spec["neighbours"]), float(spec["lidar_fraction"]), spec.get("normals", "dense"), device)
    batch_s = time.perf_counter() - t
    if not device.startswith("cuda"):
        release_cpu_heap()
    cameras = int(spec.get("geometry_cameras", 0))
    with PeakMemory(device) as geometry_mem:
        t = time.perf_counter()
        seeded = cameras > 0 and seed_label_geometry(module.renderer, batch, cameras)
        full = supervised_pixels(module.renderer, batch)  # the renderer's own label geometry where not seeded
        sync(device)
        geometry_s = time.perf_counter() - t
    label_pixels = int(batch["depth"][0].numel() + (batch["nb_depth"][0].numel() if "nb_depth" in batch else 0))

    def step(render: bool, counts=None, on_backward=None):
        module.zero_grad(set_to_none=True)
        with autocast_ctx(device, amp):
            terms = module.compute_losses(batch, render=render, counts=counts)
        if on_backward:
            on_backward()
        terms["total"].backward()
        sync(device)

    counts: dict = {}
    rays = int(spec["rays"])
    # with a subset of the rays, steps at a quarter of them too: the cost per ray is their difference
    modes = {"3d": None, "aux": rays} | ({"aux_small": max(1, rays // 4)} if 0 < rays // 4 and rays < full else {})
    for mode, k in modes.items():  # warm-up; counts: the rays the configured step renders
        if k is not None:
            module.renderer.cfg.rays_per_sample = k
        step(k is not None, counts if mode == "aux" else None)
    runs = {m: [] for m in modes}
    totals: dict = {}
    backward = []
    handles = _renderer_timer(module, device, totals)
    try:
        with stage_timers(module.net, device, totals):
            for _ in range(max(1, int(spec["repeats"]))):
                for mode, k in modes.items():
                    if k is not None:
                        module.renderer.cfg.rays_per_sample = k
                    before = dict(totals)
                    mark = {}
                    t0 = time.perf_counter()
                    step(k is not None, on_backward=lambda mark=mark: (sync(device), mark.setdefault("t", time.perf_counter())))
                    t1 = time.perf_counter()
                    runs[mode].append(t1 - t0)
                    if mode != "aux":
                        for key in set(totals):  # the stage times of the configured step with the heads only
                            totals[key] = before.get(key, 0.0)
                    else:
                        backward.append(t1 - mark["t"])
    finally:
        for h in handles:
            h.remove()
    module.renderer.cfg.rays_per_sample = rays
    n = len(runs["aux"])
    stage_s = {k: totals.get(k, 0.0) / n for k in STEP_STAGES[:-1]} | {"backward": statistics.median(backward)}
    if not device.startswith("cuda"):
        release_cpu_heap()
    memory = {}
    for mode, render in (("3d", False), ("aux", True)):
        module.zero_grad(set_to_none=True)
        if not device.startswith("cuda"):
            trim_cpu_heap()
        win = MemoryWindows(device)
        handles = _stage_hooks(module, lambda name: win.mark(name), lambda name: win.mark("other"))
        try:
            win.start()
            step(render, on_backward=lambda: win.mark("backward"))
            win.done()
        finally:
            for h in handles:
                h.remove()
        memory[mode] = win
    aux, d3 = statistics.median(runs["aux"]), statistics.median(runs["3d"])
    rendered = int(counts.get("num_rays", 0))
    out = {
        "label_size": list(spec["label_size"]), "neighbours": int(spec["neighbours"]), "label_pixels": label_pixels,
        "lidar_fraction": float(spec["lidar_fraction"]), "normals": spec.get("normals", "dense"),
        "labels": {k.removesuffix("_fraction"): v for k, v in label_stats(batch, module.data_label_specs()).items()},
        "full_rays": full, "num_rays": rendered, "neighbour_rays": int(counts.get("rays/neighbour", 0)),
        "rays_per_sample": int(spec["rays"]), "heads": list(module.renderer.heads), "ray_chunk": cfg.renderer.ray_chunk,
        "batch_build_s": batch_s, "geometry_s": geometry_s, "geometry_cache": geometry_cache,
        "geometry_peak_mem_bytes": geometry_mem.peak_bytes, "geometry_cameras": cameras if seeded else 0,
        "geometry_s_per_step": geometry_s if geometry_cache == 0 else 0.0,
        "step_s": aux, "step_s_3d": d3, "step_runs_s": runs["aux"], "step_runs_s_3d": runs["3d"], "stage_s": stage_s,
        "peak_mem_bytes": memory["aux"].total if memory["aux"].ok else None,
        "peak_mem_bytes_3d": memory["3d"].total if memory["3d"].ok else None,
        "stage_peak_mem_bytes": {k: memory["aux"].peaks.get(k) for k in (*STEP_STAGES, "other")} if memory["aux"].ok else None,
        "peak_mem_method": memory["aux"].method,
        "extrapolated": "aux_small" in modes,
    }
    if "aux_small" in modes:
        small = statistics.median(runs["aux_small"])
        out |= {"num_rays_small": modes["aux_small"], "step_s_small": small, "step_runs_s_small": runs["aux_small"]}
        out |= extrapolate(aux, rendered, small, modes["aux_small"], full)
    out["step_s_full"] = out.get("step_s_extrapolated", aux) + out["geometry_s_per_step"]
    return out


# ---------------------------------------------------------------- the loader
def _camera_images(folder: Path | None, names: list[str]) -> list[Path] | None:
    """The JPEG of each camera ``names`` in ``folder`` (nuScenes names: ``..__CAM_FRONT__...jpg``), or None."""
    if folder is None or not Path(folder).is_dir():
        return None
    found = []
    for n in names:
        hits = sorted(Path(folder).glob(f"*__{n}__*.jpg"))
        if not hits:
            return None
        found.append(hits[0])
    return found


def synthetic_jpeg(path: Path, size, seed: int) -> None:
    """A 900x1600-like JPEG at nuScenes' quality: smooth gradients with a mild texture, so that it compresses
    about as a street photo does (the result records every file's size)."""
    h, w = size
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([120 + 60 * np.sin(x / 97 + c) * np.cos(y / 61 - c) for c in range(3)], -1)
    img = base + rng.normal(0, 6, (h, w, 3)) + 40 * (y[..., None] > h * 0.55)
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(path, quality=85)


def predicted_normals(maps: dict, generator: torch.Generator, noise: float = 0.02) -> dict:
    """``maps`` with its normals perturbed per pixel by ``noise`` (then unit again): a network's normal maps vary
    from pixel to pixel, so that their float16 files compress as such maps do, not as the scene's few exact
    normals would (a hundred times smaller). Pixels without a normal stay without."""
    n = maps.get("normals")
    if n is None:
        return maps
    has = n.abs().sum(-3, keepdim=True) > 0
    noisy = F.normalize(n + noise * torch.randn(n.shape, generator=generator), dim=-3) * has
    return maps | {"normals": noisy}


def write_loader_dataset(root, samples: int = 2, label_size=PAPER_LABEL_SIZE, neighbours: int = PAPER_NEIGHBOURS,
                         lidar_fraction: float | None = None, normals: str = "dense", grid=None,
                         images: Path | None = FIXTURE_IMAGES, log=print) -> dict:
    """Write ``samples`` samples of the prepared format under ``root`` (split ``train``): six 1600x900 JPEGs
    (``images``' nuScenes keyframe where it holds them, else ``synthetic_jpeg``), ``labels2d.npz`` and
    ``neighbours.npz`` of the paper's three label maps at ``label_size`` (``pose_labels``) and a 3D
    ``labels.npz`` of ``grid`` (a ``ModelConfig.grid``; default the Occ3D one). Returns where the images came from
    and the bytes of each kind of file."""

    root = Path(root)
    lidar_fraction = lidar_fraction_at(label_size) if lidar_fraction is None else lidar_fraction
    rig = nuscenes_rig()
    names = list(rig.camera_names)
    H, W = rig.image_size
    rmin, rmax, vs = ([-40.0, -40.0, -1.0], [40.0, 40.0, 5.4], 0.4) if grid is None else \
        (list(grid.range_min), list(grid.range_max), float(grid.voxel_size))
    meta = DatasetMeta("paper_bench", list(OCC3D_CLASSES), OCC3D_FREE, rmin, rmax, vs, names)
    write_meta(root, meta)
    jpgs = _camera_images(images, names)
    label_K, T = rig_tensors(len(names), label_size)
    g = torch.Generator().manual_seed(0)
    sizes = {"jpeg": 0, "labels2d": 0, "neighbours": 0, "occ": 0}
    tokens = []
    for i in range(samples):
        token = f"paper_{i:03d}"
        tokens.append(token)
        sdir = sample_dir(root, token)
        sdir.mkdir(parents=True, exist_ok=True)
        cams = []
        for c, name in enumerate(names):
            dst = sdir / f"{name}.jpg"
            if jpgs:
                shutil.copyfile(jpgs[c], dst)
            else:
                synthetic_jpeg(dst, (H, W), 10 * i + c)
            sizes["jpeg"] += dst.stat().st_size
            cams.append({"name": name, "image": dst.name, "image_size": [H, W], "cam2img": rig.cam2img[c].tolist(),
                         "cam2ego": rig.cam2ego[c].tolist()})
        maps = predicted_normals(pose_labels(T, label_K, label_size, DEFAULT_LABELS, lidar_fraction, normals, g), g)
        save_labels2d(sdir / "labels2d.npz", {k: v.numpy() for k, v in maps.items()}, label_K.numpy())
        sizes["labels2d"] += (sdir / "labels2d.npz").stat().st_size
        nb_path = None
        if neighbours:
            offsets = neighbour_offsets(neighbours)
            poses = neighbour_poses(T, offsets)
            views = [predicted_normals(pose_labels(p, label_K, label_size, DEFAULT_LABELS, lidar_fraction, normals, g), g)
                     for p in poses]
            save_neighbours(sdir / "neighbours.npz", {"offsets": offsets, "cam2ego": poses.numpy(),
                                                      "label_intrinsics": label_K.expand(neighbours, -1, -1, -1).numpy(),
                                                      **{s.key: np.stack([v[s.key].numpy() for v in views]) for s in DEFAULT_LABELS}})
            sizes["neighbours"] += (sdir / "neighbours.npz").stat().st_size
            nb_path = "neighbours.npz"
        shape = meta.grid_shape
        sem = np.full(shape, OCC3D_FREE, np.uint8)
        ground = int(round(-rmin[2] / vs)) - 1  # the layer just under ego z = 0
        sem[:, :, max(0, ground)] = 11  # driveable_surface
        write_occ_labels(sdir / "labels.npz", sem, np.ones(shape, np.uint8), np.ones(shape, np.uint8))
        sizes["occ"] += (sdir / "labels.npz").stat().st_size
        write_sample_json(root, token, cams, neighbours_path=nb_path)
        log(f"[bench] loader dataset: wrote {token}")
    write_split(root, "train", tokens)
    return {"images_from": str(images) if jpgs else "synthetic JPEGs (no nuScenes keyframe found)",
            "bytes_per_sample": {k: v // max(1, samples) for k, v in sizes.items()}, "samples": samples,
            "image_size": [H, W]}


def loader_job(spec: dict) -> dict:
    """What one DataLoader worker spends per sample (one torch thread, as PyTorch gives its workers), on the
    dataset at ``spec["root"]``: ``decode_s`` (the six JPEGs, ``load_image``), ``labels_s`` (the rest of
    ``load_raw_sample``: the .npz label files), ``transform_s`` (``Transform`` in training mode: the resize to
    the input size, its augmentations), ``contract_s`` (``to_contract``: tensors, normalisation),
    ``total_s`` (``PreparedDataset[i]``, all of them) and ``other_s`` (the rest of it: the neighbour views'
    movable-class pixels dropped), medians over ``repeats`` reads of each sample. The files are
    in the page cache (just written): a cold disk adds its read time. ``peak_mem_bytes``: the worker's peak RSS
    increase over one more read. spec: root, transform (a
    ``TransformConfig`` dict), neighbours, repeats."""
    torch.set_num_threads(1)
    root, K = spec["root"], int(spec["neighbours"])
    tcfg = dataclass_from_dict(TransformConfig, spec["transform"], "data.transform")
    tf = Transform(tcfg, train=True, labels=DEFAULT_LABELS)
    ds = PreparedDataset(root, "train", tf, labels=DEFAULT_LABELS, neighbours=K)
    meta = read_meta(root)
    parts = {k: [] for k in ("decode_s", "raw_s", "transform_s", "contract_s", "total_s")}
    for r in range(max(1, int(spec["repeats"])) + 1):
        for i, token in enumerate(read_split(root, "train")):
            times = {}
            t = time.perf_counter()
            sdir = sample_dir(root, token)
            for c in json.loads((sdir / "sample.json").read_text())["cameras"]:
                load_image(sdir / c["image"], token)
            times["decode_s"] = time.perf_counter() - t
            t = time.perf_counter()
            raw = load_raw_sample(root, token, meta, labels=DEFAULT_LABELS, neighbours=K)
            times["raw_s"] = time.perf_counter() - t
            t = time.perf_counter()
            raw = tf(raw, i)
            times["transform_s"] = time.perf_counter() - t
            t = time.perf_counter()
            to_contract(raw, DEFAULT_LABELS)
            times["contract_s"] = time.perf_counter() - t
            t = time.perf_counter()
            ds[i]
            times["total_s"] = time.perf_counter() - t
            if r:  # the first pass warms the page cache and the imports
                for k, v in times.items():
                    parts[k].append(v)
    med = {k: statistics.median(v) for k, v in parts.items()}
    med["labels_s"] = max(0.0, med.pop("raw_s") - med["decode_s"])
    # what PreparedDataset does beyond the parts: the neighbour views' movable-class pixels dropped
    med["other_s"] = max(0.0, med["total_s"] - med["decode_s"] - med["labels_s"] - med["transform_s"] - med["contract_s"])
    release_cpu_heap()
    with PeakRSS() as pm:
        ds[0]
    return med | {"reads": len(parts["total_s"]), "transform": asdict(tcfg), "torch_threads": 1,
                  "peak_mem_bytes": pm.peak_bytes, "peak_mem_method": pm.method}


def loader_transform(cfg, neighbours: int) -> dict:
    """The training transform of ``cfg`` as the loader runs it: with neighbour views, without the flip the
    transform refuses for them (``flip_sample``)."""
    t = asdict(cfg.data.transform)
    if neighbours and t.get("flip_prob", 0) > 0:
        t["flip_prob"] = 0.0
    return t


def run_paper_job(kind: str, spec: dict, isolate: bool = True) -> dict:
    """``paper_step_job`` (kind 'paper_step') or ``loader_job`` ('loader'), here or in a fresh worker process."""
    if not isolate:
        return PAPER_JOBS[kind](spec)
    with tempfile.TemporaryDirectory(prefix="h3o_bench_paper_") as tmp:
        return run_worker("h3o.bench.worker", {"kind": kind, "spec": spec}, tmp, None, kind)


PAPER_JOBS = {"paper_step": paper_step_job, "loader": loader_job}


# ---------------------------------------------------------------- the measurement
def paper_rays(device: str, given: int | None) -> tuple[int, str]:
    """(rays a step renders, 0 = every supervised pixel; the words for where the number comes from)."""
    if given is not None:
        if given < 0:
            raise ValueError(f"--paper-rays must be >= 0, got {given}")
        return int(given), f"a random {given} of them (--paper-rays)" if given else "every supervised pixel (--paper-rays 0)"
    if device.startswith("cuda"):
        return 0, "every supervised pixel (the default on CUDA)"
    return CPU_PAPER_RAYS, f"a random {CPU_PAPER_RAYS} of them (the default on a CPU; --paper-rays 0 renders all)"


def geometry_cameras_for(device: str, given: int | None) -> int:
    """Cameras whose label geometry is walked at once (0: all, as the renderer's own call does): ``given``, else all
    on CUDA (the peak training pays where nothing is cached) and ``CPU_GEOMETRY_CAMERAS`` on a CPU, whose memory
    the walk of all 42 cameras at 900x1600 exceeds."""
    if given is not None:
        return int(given)
    return 0 if device.startswith("cuda") else CPU_GEOMETRY_CAMERAS


def run_paper(cfg, device: str = "cpu", rays: int | None = None, repeats: int = 3, quick: bool = False, isolate: bool = True,
              label_size=PAPER_LABEL_SIZE, neighbours: int = PAPER_NEIGHBOURS, normals: str = "dense", loader_samples: int = 2,
              images: Path | None = FIXTURE_IMAGES, amp: str = "auto", n_cams: int | None = None, loader_root=None,
              geometry_cameras: int | None = None, log=print) -> dict:
    """The paper-setting measurement of ``cfg`` (see the module docstring): the training step
    (``paper_step_job``), the loader's cost per sample (``loader_job`` on ``write_loader_dataset``'s files,
    written under ``loader_root`` or a temporary folder) and the loader workers one device needs."""
    machine = describe_machine("cuda" if device.startswith("cuda") else "cpu")
    amp, _, bf16_note = bench_amp(amp, machine, False, log)
    image_size = input_size(cfg)
    n_cams, cams_from = camera_count(cfg, n_cams)
    rays, rays_from = paper_rays(device, rays)
    if quick:
        repeats = 1
    label_size = tuple(label_size)
    log(f"[bench] paper setting: {cfg.model.backbone.name}, {n_cams} x {image_size[0]}x{image_size[1]} input ({cams_from}), "
        f"grid {cfg.model.grid.shape}, labels {label_size[0]}x{label_size[1]} x {1 + neighbours} poses; rays: {rays_from}")
    step = run_paper_job("paper_step", spec_for(cfg.model, n_cams=n_cams, image_size=list(image_size), label_size=list(label_size),
                                                neighbours=neighbours, lidar_fraction=lidar_fraction_at(label_size), normals=normals,
                                                rays=rays, device=device, amp=amp, repeats=repeats,
                                                geometry_cameras=geometry_cameras_for(device, geometry_cameras)), isolate)
    log(f"[bench] step: {step['num_rays']} of {step['full_rays']} rays, {step['step_s']:.2f} s")
    with tempfile.TemporaryDirectory(prefix="h3o_bench_loader_") as tmp:
        root = Path(loader_root or tmp)
        info = write_loader_dataset(root, loader_samples, label_size, neighbours, None, normals, cfg.model.grid,
                                    images, log)
        loader = run_paper_job("loader", {"root": str(root), "transform": loader_transform(cfg, neighbours), "neighbours": neighbours,
                                          "repeats": repeats}, isolate)
    batch = int(cfg.data.batch_size)
    step_s = step["step_s_full"]
    return {
        "mode": "paper", "name": cfg.name, "backbone": cfg.model.backbone.name, "n_cams": n_cams,
        "image_size": list(image_size), "grid_shape": list(cfg.model.grid.shape), "device": device_info(device),
        "device_kind": device, "machine": machine.as_dict(), "threads": torch.get_num_threads(), "amp": amp,
        "bf16": bf16_note, "repeats": repeats, "quick": quick, "rays_from": rays_from, "train": step,
        "loader": loader | info, "batch_size": batch, "workers_step_s": step_s,
        "workers_needed": workers_needed(loader["total_s"], batch, step_s),
    }


# ---------------------------------------------------------------- the docs
RECORDS = Path(PAPER_RECORDS)
BLOCK, KIND = "paper", "bench"
"""The docs' block: between ``<!-- bench:paper begin -->`` and ``<!-- bench:paper end -->``."""


def record_stem(res: dict) -> str:
    return "cuda" if str(res["device_kind"]).startswith("cuda") else "cpu"


def read_records(folder: Path) -> list[tuple[str, dict]]:
    return [(p.stem, json.loads(p.read_text())) for p in sorted(Path(folder).glob("*.json"))]


def publish_paper(repo: Path, res: dict, targets=("docs/EFFICIENCY.md",)) -> list[Path]:
    """Keep ``res`` as ``RECORDS/<cpu|cuda>.json`` under ``repo`` and rewrite the paper block of ``targets``
    from every record there; returns the files written."""
    path = Path(repo) / RECORDS / f"{record_stem(res)}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, res)
    records = read_records(Path(repo) / RECORDS)
    written, holding = rewrite_blocks(repo, targets, BLOCK, KIND, RECORDS, lambda link: paper_block(records, link))
    if not holding:
        raise ValueError(f"none of {', '.join(str(Path(repo) / t) for t in targets)} holds the {markers(BLOCK, KIND)[0]} marker block")
    return [path, *written]
