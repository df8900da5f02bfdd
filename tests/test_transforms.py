"""Image pipeline: every augmentation keeps images, intrinsics, extrinsics, 2D labels and the 3D grid
consistent. Real fixture data: a LiDAR point is painted as a marker in the image, and after each
augmentation its re-projection must land on the marker, on its own depth label and in its voxel."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import test_nuscenes_tables as nf
import torch
from PIL import Image

from h3o.core.geometry import check_cam2ego, project_points
from h3o.data.contract import to_contract
from h3o.data.lidar2d import estimate_normals, label_intrinsics_for, project_lidar_labels
from h3o.data.transforms import FLIP_EGO, Transform, TransformConfig, colour_jitter

CAMS = ["CAM_FRONT", "CAM_BACK_LEFT"]
LABEL = (225, 400)
RMIN, VOX = np.array([-40.0, -40.0, -1.0]), 0.4
MARK = np.array([255, 0, 255], np.uint8)
HALF = 12  # marker half-size in pixels at 1600 x 900


def _project(P, cam2ego, K, size):
    uv, valid, z = project_points(torch.as_tensor(P, dtype=torch.float64)[None],
                                  torch.as_tensor(np.asarray(cam2ego, np.float64))[None],
                                  torch.as_tensor(np.asarray(K, np.float64))[None], size, return_depth=True)
    return uv[0, 0].numpy(), bool(valid[0, 0]), float(z[0, 0])


def _voxel(P):
    return tuple(np.floor((P - RMIN) / VOX).astype(int))


@pytest.fixture(scope="module")
def scene():
    """A raw sample of two real cameras with LiDAR 2D labels, a marker per camera, and its voxel."""
    fx = nf.fixture_json()
    pts = nf.lidar_points()[:, :3].astype(np.float64)
    l2e = np.asarray(fx["lidar"]["lidar2ego"])
    ego = pts @ l2e[:3, :3].T + l2e[:3, 3]
    cams = [fx["cameras"][c] for c in CAMS]
    cam2ego = np.stack([np.asarray(c["cam2keyego"]) for c in cams]).astype(np.float32)
    K = np.stack([np.asarray(c["cam2img"]) for c in cams]).astype(np.float32)
    LK = label_intrinsics_for(K, (900, 1600), LABEL).astype(np.float32)
    depth, sem, _ = project_lidar_labels(ego, np.full(len(ego), 7, np.uint8), cam2ego, LK, LABEL)
    images = np.stack([np.asarray(Image.open(nf.NUSC / c["path"]).convert("RGB")) for c in cams])
    occ = np.full((200, 200, 16), 17, np.uint8)
    markers = []
    for i in range(len(CAMS)):
        # a point 8-30 m away, well inside the image, that is the nearest point of its label pixel,
        # and whose voxel lies in the grid
        uv, valid, z = project_points(torch.as_tensor(ego), torch.as_tensor(cam2ego[i:i + 1], dtype=torch.float64),
                                      torch.as_tensor(K[i:i + 1], dtype=torch.float64), (900, 1600), return_depth=True)
        uv, valid, z = uv[0].numpy(), valid[0].numpy(), z[0].numpy()
        ok = valid & (z > 8) & (z < 30) & (uv[:, 0] > 200) & (uv[:, 0] < 1400) & (uv[:, 1] > 300) & (uv[:, 1] < 800)
        for j in np.flatnonzero(ok):
            luv, _, lz = _project(ego[j], cam2ego[i], LK[i], LABEL)
            c, r = np.floor(luv + 0.5).astype(int)
            v = _voxel(ego[j])
            if abs(depth[i, r, c] - lz) < 1e-4 and all(0 <= v[a] < (200, 200, 16)[a] for a in range(3)):
                break
        else:
            raise AssertionError("no usable marker point")
        u, vv = np.floor(uv[j] + 0.5).astype(int)
        images[i, vv - HALF:vv + HALF + 1, u - HALF:u + HALF + 1] = MARK
        occ[_voxel(ego[j])] = 4
        markers.append(ego[j])
    raw = {
        "token": nf.TOKEN, "images": images, "intrinsics": K, "cam2ego": cam2ego,
        "occ": occ, "mask_camera": np.ones_like(occ), "mask_lidar": (occ != 17).astype(np.uint8),
        "depth": depth, "semantics": sem, "normals": estimate_normals(depth, LK), "label_intrinsics": LK,
    }
    return raw, markers


BASE = TransformConfig(image_size=[352, 704], seed=0)
CASES = {
    "resize": BASE,
    "resize_crop": replace(BASE, keep_aspect=True),
    "random_resize_crop": replace(BASE, keep_aspect=True, resize_range=[0.8, 1.25], random_crop=True),
    "flip": replace(BASE, flip_prob=1.0),
    "colour_jitter": replace(BASE, brightness=0.3, contrast=0.3, saturation=0.3),
    "all": replace(BASE, keep_aspect=True, resize_range=[0.8, 1.25], random_crop=True, flip_prob=1.0,
                   brightness=0.2, contrast=0.2, saturation=0.2),
}


def _is_marker(px, jitter):
    r, g, b = (int(x) for x in px)
    if jitter:
        return r - g > 60 and b - g > 60
    return r > 200 and g < 70 and b > 200


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("index", [0, 3])
def test_augmentation_keeps_marker_labels_and_grid(scene, name, index):
    raw, markers = scene
    cfg = CASES[name]
    out = Transform(cfg, train=True, grid_range=([-40, -40, -1], [40, 40, 5.4]))(raw, index)
    flipped = cfg.flip_prob > 0
    assert out["images"].shape == (len(CAMS), 352, 704, 3)
    check_cam2ego(torch.as_tensor(out["cam2ego"]))
    jitter = cfg.brightness > 0
    for i, P in enumerate(markers):
        Pw = (FLIP_EGO[:3, :3] @ P) if flipped else P  # the same world point after the (mirrored) world
        # image content: the marker
        uv, valid, z = _project(Pw, out["cam2ego"][i], out["intrinsics"][i], (352, 704))
        assert valid, (name, i)
        c, r = np.floor(uv + 0.5).astype(int)
        assert _is_marker(out["images"][i, r, c], jitter), (name, i, out["images"][i, r, c])
        # 2D labels: the point's own depth at its label pixel, normals mirrored with the world
        luv, lvalid, lz = _project(Pw, out["cam2ego"][i], out["label_intrinsics"][i], LABEL)
        lc, lr = np.floor(luv + 0.5).astype(int)
        assert lvalid and abs(out["depth"][i, lr, lc] - lz) < 1e-3, name
        ouv, _, _ = _project(P, raw["cam2ego"][i], raw["label_intrinsics"][i], LABEL)
        oc, orow = np.floor(ouv + 0.5).astype(int)
        n0 = raw["normals"][i, :, orow, oc]
        n1 = out["normals"][i, :, lr, lc]
        assert np.allclose(n1, n0 * ([-1, 1, 1] if flipped else 1), atol=1e-6), name
        # 3D grid: the point's voxel carries its class
        assert out["occ"][_voxel(Pw)] == 4, name
    if flipped:
        assert (out["occ"] == 4).sum() == (raw["occ"] == 4).sum()
    else:
        assert np.array_equal(out["occ"], raw["occ"])
    s = to_contract(out)
    assert s["images"].shape == (len(CAMS), 3, 352, 704)


def test_no_augmentation_when_not_training(scene):
    raw, _ = scene
    cfg = CASES["all"]
    a = Transform(cfg, train=False)(raw, 0)
    b = Transform(replace(BASE, keep_aspect=True), train=True)(raw, 0)
    assert np.array_equal(a["images"], b["images"]) and np.allclose(a["intrinsics"], b["intrinsics"])
    assert a["cam2ego"] is raw["cam2ego"] and a["depth"] is raw["depth"]


def test_default_config_is_identity(scene):
    raw, _ = scene
    out = Transform(TransformConfig(), train=True)(raw, 0)
    for k in ("images", "intrinsics", "cam2ego", "occ", "depth", "normals"):
        assert np.array_equal(out[k], raw[k])


def test_resize_crop_known_answer():
    """900x1600 -> keep aspect 396x704 -> bottom crop 352x704: cy moves by -44, scale 0.44."""
    K = np.array([[1000.0, 0, 800], [0, 1000, 450], [0, 0, 1]], np.float32)
    raw = {"images": np.zeros((1, 900, 1600, 3), np.uint8), "intrinsics": K[None]}
    out = Transform(replace(BASE, keep_aspect=True), train=False)._geometry(raw, np.random.default_rng(0))
    s = 704 / 1600
    assert np.allclose(out["intrinsics"][0], [[1000 * s, 0, (800.5) * s - 0.5], [0, 1000 * s, 450.5 * s - 0.5 - 44], [0, 0, 1]], atol=1e-4)


def test_seeded_is_reproducible_and_varies_with_epoch(scene):
    raw, _ = scene
    t = Transform(CASES["random_resize_crop"], train=True)
    a, b = t(raw, 1), t(raw, 1)
    assert np.array_equal(a["intrinsics"], b["intrinsics"])
    t.set_epoch(1)
    c = t(raw, 1)
    assert not np.array_equal(a["intrinsics"], c["intrinsics"])


def test_flip_refuses_asymmetric_grid():
    with pytest.raises(ValueError, match="symmetric"):
        Transform(replace(BASE, flip_prob=0.5), train=True, grid_range=([0, -25.6, -2], [51.2, 25.0, 4.4]))
    Transform(replace(BASE, flip_prob=0.5), train=True, grid_range=([0, -25.6, -2], [51.2, 25.6, 4.4]))


def test_colour_jitter_identity_and_range():
    img = np.random.default_rng(0).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    assert np.array_equal(colour_jitter(img, 1.0, 1.0, 1.0), img)
    grey = colour_jitter(img, 1.0, 1.0, 0.0).astype(int)
    assert np.abs(grey[..., 0] - grey[..., 1]).max() <= 1
