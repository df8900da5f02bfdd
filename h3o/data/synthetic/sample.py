"""One synthetic sample: scene -> camera images, LiDAR, 2D and 3D labels -> files."""

from __future__ import annotations

import io
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from h3o.core.geometry import GridConfig, pixel_rays, project_points, scale_intrinsics, voxel_centres
from h3o.core.io import atomic_write_bytes
from h3o.data.aux_labels import DEFAULT_LABELS, DENSE_SEMANTIC_LABELS
from h3o.data.prepared import sample_dir, save_labels2d, save_neighbours, write_occ_labels, write_sample_json
from h3o.data.rig import Rig, nuscenes_rig
from h3o.data.synthetic.labels import point_voxels, visibility_mask, voxelise
from h3o.data.synthetic.neighbours import ego_shift, moved_rig, neighbour_offsets, render_neighbour
from h3o.data.synthetic.noise import corrupt
from h3o.data.synthetic.raycast import camera_rects, candidate_pairs, cast, lidar_rects, prim_corners
from h3o.data.synthetic.scene import sample_scene
from h3o.data.synthetic.segmenter import segmenter_labels
from h3o.data.synthetic.shading import shade

SPLIT_IDS = {"train": 0, "val": 1}
LIDAR_BEAMS = np.deg2rad(np.linspace(10.0, -30.0, 32))
"""Elevations of the 32 beams, +10 to -30 degrees (a Velodyne HDL-32E)."""
LIDAR_AZIMUTHS = 1024
"""Firings per revolution (0.35 degrees)."""
LIDAR_RANGE = 70.0
"""Maximum range of a return (m)."""


SKY_DEPTH = -1.0
"""The depth label of a pixel whose ray meets no surface (sky; docs/FORMAT.md): every such pixel of the
label map, as a segmenter's sky class marks them (the LiDAR gives no return there)."""


def sky_marked(depth: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """(N, h, w) float32 LiDAR depth with ``SKY_DEPTH`` where the pixel's centre ray meets no surface and
    no LiDAR point landed (a point near a silhouette may land in a pixel whose centre sees the sky)."""
    return np.where(sky & (depth <= 0), SKY_DEPTH, depth).astype(np.float32)


def token_of(split: str, index: int) -> str:
    return f"syn_{split}_{index:06d}"


def sample_rng(seed: int, split: str, index: int, stream: int = 0) -> np.random.Generator:
    """Independent generator per (seed, split, index, stream): samples do not depend on each other."""
    return np.random.default_rng([seed, SPLIT_IDS[split], index, stream])


def jitter(rig: Rig, rng: np.random.Generator) -> Rig:
    """Per-sample calibration noise: <= 1 deg rotation, <= 3 cm translation, <= 2 % focal length."""
    cam2ego = rig.cam2ego.copy()
    K = rig.cam2img.copy()
    for n in range(len(cam2ego)):
        w = rng.uniform(-1, 1, 3) * np.deg2rad(1.0)
        theta = np.linalg.norm(w)
        k = w / max(theta, 1e-12)
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        Rj = np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx
        cam2ego[n, :3, :3] = Rj @ cam2ego[n, :3, :3]
        cam2ego[n, :3, 3] += rng.uniform(-0.03, 0.03, 3)
        f = 1 + rng.uniform(-0.02, 0.02)
        K[n, 0, 0] *= f
        K[n, 1, 1] *= f
    return Rig(rig.camera_names, rig.image_size, K, cam2ego, rig.lidar2ego)


def _camera_cells(K_from: np.ndarray, K_to: np.ndarray, size_from, size_to) -> np.ndarray:
    """Cell (pixel of a ``size_to`` image) of each pixel centre of a ``size_from`` image, all cameras."""
    h, w = size_from
    H, W = size_to
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], 0)
    cells = []
    for n in range(len(K_from)):
        q = K_to[n] @ np.linalg.inv(K_from[n]) @ pix
        uu = np.clip(np.floor(q[0] / q[2] + 0.5), 0, W - 1).astype(np.int64)
        vv = np.clip(np.floor(q[1] / q[2] + 0.5), 0, H - 1).astype(np.int64)
        cells.append((n * H + vv) * W + uu)
    return np.concatenate(cells)


def _rays(cam2ego, K, size):
    o, d = pixel_rays(torch.from_numpy(cam2ego), torch.from_numpy(K), size)
    return o.reshape(-1, 3).numpy(), d.reshape(-1, 3).numpy()


def _lidar_scan(scene, rig, corners):
    """A spinning 32-beam scanner at the LIDAR_TOP pose: origins and directions (R, 3) of every beam,
    the ray cast's hits, and which beams returned within range (R,) bool."""
    el, az = np.meshgrid(LIDAR_BEAMS, 2 * np.pi * np.arange(LIDAR_AZIMUTHS) / LIDAR_AZIMUTHS, indexing="ij")
    dl = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    d_lid = dl @ rig.lidar2ego[:3, :3].T
    o_lid = np.broadcast_to(rig.lidar2ego[:3, 3], d_lid.shape).copy()
    lrects = lidar_rects(corners, rig.lidar2ego, LIDAR_BEAMS, LIDAR_AZIMUTHS)
    hit_lid = cast(scene, o_lid, d_lid, candidate_pairs(np.arange(len(d_lid)), (1, len(LIDAR_BEAMS), LIDAR_AZIMUTHS),
                                                         lrects, wrap=True))
    ret = hit_lid["t"] <= LIDAR_RANGE
    return o_lid, d_lid, hit_lid, ret


def _lidar_in_cameras(scene, rig, K_lab, rects, points, point_cls, image_size, label_size):
    """The LiDAR returns (P, 3) projected into every camera, kept where the camera itself sees them (an
    exact occlusion test): ``point_visible`` (N, P), the sparse depth and class maps (N*h*w) of the
    nearest visible point per label pixel, and the camera-to-point rays (origins, directions, seen)."""
    (H, W), (h, w) = image_size, label_size
    N = len(rig.camera_names)
    pts_t = torch.from_numpy(points)
    uv_l, valid_l, z_l = project_points(pts_t, torch.from_numpy(rig.cam2ego), torch.from_numpy(K_lab), (h, w),
                                        return_depth=True)
    cam_i, pt_i = np.nonzero(valid_l.numpy())
    o_vis = rig.cam2ego[cam_i, :3, 3]
    d_vis = points[pt_i] - o_vis
    # image pixel of each point: the label intrinsics are the image intrinsics scaled by (w/W, h/H)
    uv_img = (uv_l.numpy()[cam_i, pt_i] + 0.5) * [W / w, H / h] - 0.5
    ui = np.clip(np.floor(uv_img + 0.5), 0, [W - 1, H - 1]).astype(np.int64)
    hit_vis = cast(scene, o_vis, d_vis, candidate_pairs((cam_i * H + ui[:, 1]) * W + ui[:, 0], (N, H, W), rects))
    seen = hit_vis["t"] >= 1.0 - 1e-6
    point_visible = np.zeros((N, len(points)), bool)
    point_visible[cam_i[seen], pt_i[seen]] = True

    depth = np.zeros(N * h * w, np.float32)
    sem2d = np.full(N * h * w, 255, np.uint8)
    c, p = cam_i[seen], pt_i[seen]
    uvl = uv_l.numpy()[c, p]
    pix = (c * h + np.floor(uvl[:, 1] + 0.5).astype(np.int64)) * w + np.floor(uvl[:, 0] + 0.5).astype(np.int64)
    zs = z_l.numpy()[c, p]
    order = np.lexsort((p, zs, pix))  # nearest point per pixel
    pix, zs, p = pix[order], zs[order], p[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    depth[pix[first]] = zs[first]
    sem2d[pix[first]] = point_cls[p[first]]
    return point_visible, depth, sem2d, o_vis, d_vis, seen


def _camera_mask(grid, K_lab, label_rays, image_rays, point_rays, visible_points, image_size, label_size):
    """Occ3D's camera visibility mask (X, Y, Z) uint8: per camera one ray per label pixel if a label
    pixel at the far corner of the grid is smaller than a voxel, else one per image pixel (each ray
    given as origins, directions, hit distances), plus a ray to every LiDAR return a camera sees and
    the voxels of those returns."""
    (H, W), (h, w) = image_size, label_size
    (o_lab, d_lab, t_lab), (o_img, d_img, t_img), (o_vis, d_vis) = label_rays, image_rays, point_rays
    reach = float(np.hypot(*np.abs(np.asarray([grid.range_min, grid.range_max])).max(0)[:2]))
    fine = reach / np.minimum(K_lab[:, 0, 0], K_lab[:, 1, 1]) < grid.voxel_size
    use_lab = np.repeat(fine, h * w)
    use_img = np.repeat(~fine, H * W)
    cam_rays = (np.concatenate([o_lab[use_lab], o_img[use_img]]), np.concatenate([d_lab[use_lab], d_img[use_img]]),
                np.concatenate([t_lab[use_lab], t_img[use_img]]))
    mask_camera = visibility_mask(grid, cam_rays, (o_vis, d_vis, np.ones(len(o_vis))))
    vox = point_voxels(visible_points, grid)
    mask_camera.reshape(-1)[vox[vox >= 0]] = 1
    return mask_camera


def simulate(cfg, split: str, index: int, grid: GridConfig) -> dict:
    """Everything about one sample, in memory (numpy, float64 geometry).

    Returns a dict with ``rig`` (scaled, possibly jittered), ``label_K`` (N, 3, 3), ``scene``, ``images``
    uint8 (N, H, W, 3), dense renders at the image and the label resolution (``depth_img``, ``sem_img``,
    ``depth_lab``, ``sem_lab``, ``normals_lab`` (N, 3, h, w) camera frame), the LiDAR ``points`` (P, 3)
    ego frame with ``point_cls``, their per-camera visibility ``point_visible`` (N, P) bool, the sparse
    2D labels ``depth``, ``semantics``, the 3D labels ``semantics3d`` (clean), ``semantics3d_noisy``,
    ``mask_lidar``, ``mask_camera``, the object ids ``objects3d`` and ``neighbours`` (None, or with
    ``cfg.neighbours``: the label maps of the neighbouring poses, ``h3o.data.prepared.save_neighbours``' arrays).
    """
    rng = sample_rng(cfg.seed, split, index)
    H, W = cfg.image_size
    h, w = cfg.label_size
    rig = nuscenes_rig((H, W))
    if cfg.jitter_rig:
        rig = jitter(rig, sample_rng(cfg.seed, split, index, 1))
    K_lab = scale_intrinsics(torch.from_numpy(rig.cam2img), w / W, h / H).numpy()
    N = len(rig.camera_names)
    extent = float(max(abs(x) for x in grid.range_min[:2] + grid.range_max[:2]))
    scene = sample_scene(rng, extent)
    corners = prim_corners(scene.prims)
    rects = camera_rects(corners, rig.cam2ego, rig.cam2img, (H, W))

    # camera images at the image resolution
    o_img, d_img = _rays(rig.cam2ego, rig.cam2img, (H, W))
    cells = np.arange(N * H * W)
    hit_img = cast(scene, o_img, d_img, candidate_pairs(cells, (N, H, W), rects))
    rgb = shade(scene, hit_img, d_img, sample_rng(cfg.seed, split, index, 2))
    images = np.round(rgb * 255).astype(np.uint8).reshape(N, H, W, 3)

    # dense depth / semantics / normals at the label resolution
    o_lab, d_lab = _rays(rig.cam2ego, K_lab, (h, w))
    cells_lab = _camera_cells(K_lab, rig.cam2img, (h, w), (H, W))
    hit_lab = cast(scene, o_lab, d_lab, candidate_pairs(cells_lab, (N, H, W), rects))
    R = rig.cam2ego[:, :3, :3]
    n_cam = np.einsum("nji,npj->npi", R, hit_lab["normal"].reshape(N, h * w, 3))  # R^T n
    sky = ~np.isfinite(hit_lab["t"]).reshape(N, h * w)
    n_cam[sky] = 0
    normals = n_cam.reshape(N, h, w, 3).transpose(0, 3, 1, 2)

    o_lid, d_lid, hit_lid, ret = _lidar_scan(scene, rig, corners)
    points, point_cls = hit_lid["point"][ret], hit_lid["cls"][ret]
    point_visible, depth, sem2d, o_vis, d_vis, seen = _lidar_in_cameras(scene, rig, K_lab, rects, points, point_cls, (H, W), (h, w))

    # 3D labels
    sem3d, obj3d = voxelise(scene, grid)
    mask_lidar = visibility_mask(grid, (o_lid, d_lid, np.where(ret, hit_lid["t"], np.inf)))
    mask_camera = _camera_mask(grid, K_lab, (o_lab, d_lab, hit_lab["t"]), (o_img, d_img, hit_img["t"]), (o_vis[seen], d_vis[seen]),
                               points[np.nonzero(point_visible.any(0))[0]], (H, W), (h, w))
    # dense 2D semantics as a segmenter would give them: every pixel that sees a surface
    prim = hit_lab["prim"].reshape(N, h, w)
    objects = np.where(prim >= 0, scene.prims["obj"][np.maximum(prim, 0)], 0)
    sem_dense = segmenter_labels(hit_lab["cls"].reshape(N, h, w), objects, sample_rng(cfg.seed, split, index, 4),
                                 cfg.seg_boundary_px, cfg.seg_confusion)
    noisy = sem3d
    if split == "train" and cfg.label_noise > 0:
        centres = voxel_centres(grid.range_min, grid.voxel_size, grid.shape, dtype=torch.float64).numpy()
        noisy = corrupt(sem3d, obj3d, mask_lidar, centres, cfg.label_noise, sample_rng(cfg.seed, split, index, 3))

    neighbours = None
    if cfg.neighbours:
        offsets = neighbour_offsets(cfg.neighbours)
        views = []
        for j, off in enumerate(offsets):
            moved = moved_rig(rig, ego_shift(scene.ground.yaw, off * float(cfg.neighbour_step_m)))
            maps = render_neighbour(scene, moved, K_lab, (H, W), (h, w), (_lidar_scan, _lidar_in_cameras, _rays, _camera_cells, sky_marked),
                                    sample_rng(cfg.seed, split, index, 10 + j), cfg.seg_boundary_px, cfg.seg_confusion)
            views.append((moved.cam2ego, maps))
        neighbours = {"offsets": np.asarray(offsets, np.int64), "cam2ego": np.stack([c for c, _ in views]),
                      "label_intrinsics": np.repeat(K_lab[None], len(offsets), 0),
                      **{k: np.stack([m[k] for _, m in views]) for k in views[0][1]}}

    return {
        "neighbours": neighbours,
        "rig": rig, "label_K": K_lab, "scene": scene, "images": images,
        "depth_img": hit_img["t"].reshape(N, H, W), "sem_img": hit_img["cls"].reshape(N, H, W),
        "depth_lab": hit_lab["t"].reshape(N, h, w), "sem_lab": hit_lab["cls"].reshape(N, h, w),
        "normals_lab": normals.astype(np.float32),
        "points": points, "point_cls": point_cls, "point_visible": point_visible,
        "depth": sky_marked(depth.reshape(N, h, w), sky.reshape(N, h, w)), "semantics": sem2d.reshape(N, h, w), "semantics_dense": sem_dense,
        "semantics3d": sem3d, "semantics3d_noisy": noisy, "objects3d": obj3d,
        "mask_lidar": mask_lidar, "mask_camera": mask_camera,
    }


def exact_depth(cfg, split: str, index: int, grid: GridConfig) -> np.ndarray:
    """(N, h, w) the exact camera-z depth of every label pixel's surface (inf = sky) of a generated sample."""
    return simulate(replace(cfg, neighbours=0), split, index, grid)["depth_lab"]  # the current pose's, alike with or without neighbours


def png_bytes(image: np.ndarray) -> bytes:
    """PNG without timestamps or other varying chunks."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", optimize=False, compress_level=6)
    return buf.getvalue()


def write_sample(root: Path, token: str, s: dict) -> None:
    """Write one sample; ``sample.json`` goes last so an interrupted write is redone on the next run."""
    sdir = sample_dir(root, token)
    rig = s["rig"]
    cams = []
    for n, name in enumerate(rig.camera_names):
        atomic_write_bytes(sdir / f"{name}.png", png_bytes(s["images"][n]))
        cams.append({
            "name": name, "image": f"{name}.png", "image_size": list(s["images"].shape[1:3]),
            "cam2img": np.round(rig.cam2img[n], 10).tolist(), "cam2ego": np.round(rig.cam2ego[n], 10).tolist(),
        })
    write_occ_labels(sdir / "labels.npz", s["semantics3d_noisy"], s["mask_lidar"], s["mask_camera"])
    maps = {"depth": s["depth"], "semantics": s["semantics"], "normals": s["normals_lab"], "semantics_dense": s["semantics_dense"]}
    save_labels2d(sdir / "labels2d.npz", maps, s["label_K"], (*DEFAULT_LABELS, DENSE_SEMANTIC_LABELS))
    nb = s.get("neighbours")
    if nb is not None:
        save_neighbours(sdir / "neighbours.npz", nb, (*DEFAULT_LABELS, DENSE_SEMANTIC_LABELS))
    counts = np.bincount(s["semantics3d_noisy"].ravel(), minlength=18)
    write_sample_json(root, token, cams, extra={
        "lidar2ego": np.round(rig.lidar2ego, 10).tolist(),
        "lidar_points": int(len(s["points"])),
        "voxels_per_class": counts[:17].astype(int).tolist(),
    }, neighbours_path="neighbours.npz" if nb is not None else None)
