"""Neighbouring poses of a synthetic sample: the ego drives along its street, and the label maps the rig
would record at each of K other poses are rendered from the same scene.

Pose t+k (k = -K/2 .. K/2, k != 0) lies ``k x step_m`` metres along the street's axis (``Ground.yaw``)
from the current pose. The synthetic world is frozen between poses: every object, the traffic included,
stays where it is, so a static surface point is where every pose sees it and a neighbour's labels are
exact. (Real data moves; ``data.neighbour_drop_dynamic`` drops the movable classes' pixels of the
neighbour views, on the synthetic data too, so that the same recipe runs on both.) Only the 2D labels are
rendered, no images: the network sees the current images alone.
"""

from __future__ import annotations

import numpy as np

from h3o.data.rig import Rig
from h3o.data.synthetic.raycast import camera_rects, candidate_pairs, cast, prim_corners
from h3o.data.synthetic.segmenter import segmenter_labels


def neighbour_offsets(k: int) -> list[int]:
    """The frame offsets of ``k`` neighbours (``k`` even): [-k/2, ..., -1, 1, ..., k/2]."""
    if k < 0 or k % 2:
        raise ValueError(f"neighbours: an even number >= 0 (as many poses behind as ahead), got {k}")
    return [o for o in range(-k // 2, k // 2 + 1) if o != 0]


def ego_shift(yaw: float, metres: float) -> np.ndarray:
    """(4, 4) float64 pose of the ego moved ``metres`` along the street axis ``yaw``, in the current ego frame."""
    T = np.eye(4)
    T[:2, 3] = metres * np.cos(yaw), metres * np.sin(yaw)
    return T


def moved_rig(rig: Rig, pose: np.ndarray) -> Rig:
    """``rig`` carried by the ego pose ``pose`` (4, 4): its cameras and LiDAR in the current ego frame."""
    return Rig(rig.camera_names, rig.image_size, rig.cam2img, pose @ rig.cam2ego, pose @ rig.lidar2ego)


def render_neighbour(scene, rig: Rig, K_lab: np.ndarray, image_size, label_size, lidar_labels, seg_rng: np.random.Generator,
                     seg_boundary_px: float, seg_confusion: float) -> dict:
    """The 2D label maps of one pose: ``depth`` (N, h, w) float32 LiDAR camera-z depth (0 = no point, -1 = sky),
    ``semantics`` (N, h, w) uint8 LiDAR classes (255 = none), ``semantics_dense`` (N, h, w) uint8 segmenter-like
    classes of every surface pixel, ``normals`` (N, 3, h, w) float32 camera-frame unit normals (0 = sky), and
    ``exact_depth`` (N, h, w) float64, the camera-z depth of each pixel centre's surface (inf = sky; not written
    to the dataset, which holds LiDAR depth as the current pose does).

    ``lidar_labels``: ``h3o.data.synthetic.sample``'s functions ``(lidar_scan, lidar_in_cameras, rays,
    camera_cells, sky_marked)``, passed in to keep one implementation of each."""
    lidar_scan, lidar_in_cameras, rays, camera_cells, sky_marked = lidar_labels
    (H, W), (h, w) = image_size, label_size
    N = len(rig.camera_names)
    corners = prim_corners(scene.prims)
    rects = camera_rects(corners, rig.cam2ego, rig.cam2img, (H, W))
    o_lab, d_lab = rays(rig.cam2ego, K_lab, (h, w))
    hit = cast(scene, o_lab, d_lab, candidate_pairs(camera_cells(K_lab, rig.cam2img, (h, w), (H, W)), (N, H, W), rects))
    R = rig.cam2ego[:, :3, :3]
    n_cam = np.einsum("nji,npj->npi", R, hit["normal"].reshape(N, h * w, 3))
    sky = ~np.isfinite(hit["t"]).reshape(N, h * w)
    n_cam[sky] = 0
    _, _, hit_lid, ret = lidar_scan(scene, rig, corners)
    points, point_cls = hit_lid["point"][ret], hit_lid["cls"][ret]
    _, depth, sem2d, _, _, _ = lidar_in_cameras(scene, rig, K_lab, rects, points, point_cls, (H, W), (h, w))
    prim = hit["prim"].reshape(N, h, w)
    objects = np.where(prim >= 0, scene.prims["obj"][np.maximum(prim, 0)], 0)
    dense = segmenter_labels(hit["cls"].reshape(N, h, w), objects, seg_rng, seg_boundary_px, seg_confusion)
    return {
        "depth": sky_marked(depth.reshape(N, h, w), sky.reshape(N, h, w)),
        "semantics": sem2d.reshape(N, h, w),
        "semantics_dense": dense,
        "normals": n_cam.reshape(N, h, w, 3).transpose(0, 3, 1, 2).astype(np.float32),
        "exact_depth": hit["t"].reshape(N, h, w),
    }
