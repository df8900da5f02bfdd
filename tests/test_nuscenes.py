"""Occ3D-nuScenes converter on the real fixture keyframe (tables built in tmp_path)."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import test_nuscenes_tables as nf
import torch

from h3o.data.classes import IGNORE_INDEX
from h3o.data.convert import ConversionError
from h3o.data.dataset import PreparedDataset
from h3o.data.lidar2d import label_intrinsics_for
from h3o.data.nuscenes.__main__ import main
from h3o.data.nuscenes.converter import CAMERAS, convert
from h3o.data.nuscenes.splits import SCENE_SPLITS
from h3o.data.nuscenes.tables import LIDARSEG_INDEX_ORDER, LIDARSEG_TO_OCC3D, quat_to_matrix
from h3o.data.prepared import sample_dir

LABEL = (225, 400)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("nusc")
    root, gts = nf.build(tmp)
    summary = convert(root, gts, nf.VERSION, tmp / "out", label_size=LABEL)
    return tmp, root, gts, summary


def independent_depth(lidar_xyz, lidar2cam, cam2img, size):
    """Nearest camera-z per pixel through the fixture's lidar2cam / cam2img (numpy only)."""
    h, w = size
    K = label_intrinsics_for(np.asarray(cam2img), (900, 1600), size)
    pc = lidar_xyz @ np.asarray(lidar2cam)[:3, :3].T + np.asarray(lidar2cam)[:3, 3]
    z = pc[:, 2]
    front = z > 1e-3
    pc, z = pc[front], z[front]
    uvw = pc @ K.T
    u, v = uvw[:, 0] / z, uvw[:, 1] / z
    inside = (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    col, row = np.floor(u[inside] + 0.5).astype(int), np.floor(v[inside] + 0.5).astype(int)
    d = np.full(h * w, np.inf)
    np.minimum.at(d, row * w + col, z[inside])
    d[np.isinf(d)] = 0
    return d.reshape(h, w), int(inside.sum())


def test_quaternion_roundtrip():
    fx = nf.fixture_json()
    for c in fx["cameras"].values():
        R = np.asarray(c["cam2ego"])[:3, :3]
        q = nf.matrix_to_quat(R)
        assert abs(np.linalg.norm(q) - 1) < 1e-9
        assert np.abs(quat_to_matrix(q) - R).max() < 1e-5
    # a known answer: 90 degrees about z
    assert np.allclose(quat_to_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]),
                       [[0, -1, 0], [1, 0, 0], [0, 0, 1]])


def test_splits_are_official():
    assert len(SCENE_SPLITS["train"]) == 700 and len(SCENE_SPLITS["val"]) == 150
    assert not set(SCENE_SPLITS["train"]) & set(SCENE_SPLITS["val"])
    assert "scene-0061" in SCENE_SPLITS["mini_train"] and "scene-0061" in SCENE_SPLITS["train"]


def test_mapping_covers_lidarseg():
    assert len(LIDARSEG_TO_OCC3D) == 32
    assert all(v == IGNORE_INDEX or 0 <= v <= 16 for v in LIDARSEG_TO_OCC3D.values())
    assert set(v for v in LIDARSEG_TO_OCC3D.values() if v != IGNORE_INDEX) == set(range(17))


def test_cameras_in_keyframe_ego(prepared):
    tmp, *_ = prepared
    fx = nf.fixture_json()
    sj = json.loads((sample_dir(tmp / "out", nf.TOKEN) / "sample.json").read_text())
    assert [c["name"] for c in sj["cameras"]] == CAMERAS
    for c in sj["cameras"]:
        ref = np.asarray(fx["cameras"][c["name"]]["cam2keyego"])
        assert np.abs(np.asarray(c["cam2ego"]) - ref).max() < 1e-5
        assert os.path.isabs(c["image"]) and os.path.isfile(c["image"])
    assert os.path.isabs(sj["occ"]) and sj["occ"].endswith(f"scene-0061/{nf.TOKEN}/labels.npz")


def test_depth_matches_independent_projection(prepared):
    tmp, *_ = prepared
    fx = nf.fixture_json()
    z = np.load(sample_dir(tmp / "out", nf.TOKEN) / "labels2d.npz")
    xyz = nf.lidar_points()[:, :3].astype(np.float64)
    for i, ch in enumerate(CAMERAS):
        c = fx["cameras"][ch]
        ref, n_in = independent_depth(xyz, c["lidar2cam"], c["cam2img"], LABEL)
        got = z["depth"][i]
        both = (ref > 0) & (got > 0)
        assert both.sum() >= 0.995 * max((ref > 0).sum(), (got > 0).sum()), ch
        assert np.abs(got[both] - ref[both]).max() < 0.05, ch
        assert np.median(np.abs(got[both] - ref[both])) < 1e-3, ch
        d = got[got > 0]
        assert d.min() > 0.5 and d.max() < 110.0, ch  # within the LiDAR's range
        if ch == "CAM_FRONT":
            assert (got > 0).sum() > 2000 and n_in > 2500
        assert np.allclose(z["label_intrinsics"][i], label_intrinsics_for(np.asarray(c["cam2img"]), (900, 1600), LABEL), atol=1e-3)


def test_ignoring_ego_motion_would_be_wrong(prepared):
    """The naive cam2ego (calibration only) moves projections by many pixels on this keyframe."""
    fx = nf.fixture_json()
    xyz = nf.lidar_points()[:, :3].astype(np.float64)
    lidar2ego = np.asarray(fx["lidar"]["lidar2ego"])
    c = fx["cameras"]["CAM_FRONT_LEFT"]
    naive = np.linalg.inv(np.asarray(c["cam2ego"])) @ lidar2ego
    ref, _ = independent_depth(xyz, c["lidar2cam"], c["cam2img"], (900, 1600))
    bad, _ = independent_depth(xyz, naive, c["cam2img"], (900, 1600))
    agree = ((ref > 0) & (bad > 0)).sum() / (ref > 0).sum()
    assert agree < 0.5


def test_semantics_from_lidarseg(prepared):
    tmp, *_ = prepared
    fx = nf.fixture_json()
    pts = nf.lidar_points()
    occ_lab = np.asarray([LIDARSEG_TO_OCC3D[n] for n in LIDARSEG_INDEX_ORDER], np.uint8)[nf.synthetic_lidarseg(pts)]
    z = np.load(sample_dir(tmp / "out", nf.TOKEN) / "labels2d.npz")
    # semantics exactly where depth is, and equal to the label of the nearest point
    i = CAMERAS.index("CAM_FRONT")
    c = fx["cameras"]["CAM_FRONT"]
    K = label_intrinsics_for(np.asarray(c["cam2img"]), (900, 1600), LABEL)
    T = np.asarray(c["lidar2cam"])
    pc = pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    ok = pc[:, 2] > 1e-3
    uvw = pc[ok] @ K.T
    u, v = np.floor(uvw[:, 0] / uvw[:, 2] + 0.5).astype(int), np.floor(uvw[:, 1] / uvw[:, 2] + 0.5).astype(int)
    inside = (u >= 0) & (u < LABEL[1]) & (v >= 0) & (v < LABEL[0])
    sem, dep = z["semantics"][i], z["depth"][i]
    match = [sem[vv, uu] == lab for uu, vv, lab, zz in zip(u[inside], v[inside], occ_lab[ok][inside], pc[ok][inside, 2])
             if abs(dep[vv, uu] - zz) < 1e-3]
    assert len(match) > 2000 and np.mean(match) > 0.99
    assert ((sem != IGNORE_INDEX) == (dep > 0)).mean() > 0.999
    n = z["normals"].astype(np.float32)
    norm = np.linalg.norm(n, axis=1)
    has = norm > 0
    assert has.any() and np.allclose(norm[has], 1, atol=1e-2)
    # camera-facing: the normal points against the viewing ray through its pixel
    h, w = LABEL
    vv, uu = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    facing = []
    for k in range(6):
        rays = np.linalg.inv(z["label_intrinsics"][k]) @ np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)])
        dots = (n[k].reshape(3, -1) * rays).sum(0)[has[k].ravel()]
        facing.append((dots < 0).mean())
    assert min(facing) > 0.9, facing


def test_reader_loads_contract(prepared):
    tmp, *_ = prepared
    ds = PreparedDataset(tmp / "out", "train")
    assert ds.tokens == [nf.TOKEN]
    s = ds[0]
    assert s["images"].shape == (6, 3, 900, 1600) and s["cam2ego"].shape == (6, 4, 4)
    assert s["occ"].shape == (200, 200, 16) and s["occ"].dtype == torch.int64
    assert s["depth"].shape == (6, *LABEL) and s["normals"].shape == (6, 3, *LABEL)
    ref = np.load(nf.OCC3D)
    assert np.array_equal(s["occ"].numpy(), ref["semantics"])
    assert ds.meta.free_id == 17 and ds.meta.grid_shape == (200, 200, 16)


def test_occ3d_grid_is_indexed_x_y_z(prepared):
    """The real Occ3D file, read through the prepared dataset, is indexed [x, y, z] in the ego frame
    (x forward): its driveable surface lies in layer 0 only (-1.0..-0.6 m, the road under the car)
    and runs along the driving direction over all 200 x rows, but over fewer than half the y columns;
    voxel [i, j, k] is centred at (-40, -40, -1) + 0.4 (i, j, k) + 0.2 m."""
    from h3o.core.geometry import voxel_centres

    tmp, *_ = prepared
    ds = PreparedDataset(tmp / "out", "train")
    occ = ds[0]["occ"]
    road = occ == 11
    assert road.sum() > 5000 and road[..., 1:].sum() == 0
    assert int(road.any(2).any(1).sum()) == 200 and int(road.any(2).any(0).sum()) < 100
    c = voxel_centres(ds.meta.range_min, ds.meta.voxel_size, ds.meta.grid_shape)
    assert torch.allclose(c[0, 0, 0], torch.tensor([-39.8, -39.8, -0.8])) and torch.allclose(c[199, 3, 15], torch.tensor([39.8, -38.6, 5.2]))


def test_resumable_and_summary(prepared):
    tmp, root, gts, summary = prepared
    assert summary.written == [nf.TOKEN]
    out = tmp / "out"
    mtime = (sample_dir(out, nf.TOKEN) / "labels2d.npz").stat().st_mtime_ns
    again = convert(root, gts, nf.VERSION, out, label_size=LABEL)
    assert again.skipped == [nf.TOKEN] and not again.written
    assert (sample_dir(out, nf.TOKEN) / "labels2d.npz").stat().st_mtime_ns == mtime
    assert json.loads((out / "conversion_summary.json").read_text())["skipped"] == 1


def test_no_lidarseg_gives_255_and_note(tmp_path):
    root, gts = nf.build(tmp_path, lidarseg=False)
    s = convert(root, gts, nf.VERSION, tmp_path / "out", label_size=(90, 160))
    assert any("no lidarseg" in n for n in s.notes)
    z = np.load(sample_dir(tmp_path / "out", nf.TOKEN) / "labels2d.npz")
    assert (z["semantics"] == IGNORE_INDEX).all() and (z["depth"] > 0).sum() > 1000


def test_precomputed_normals(tmp_path):
    root, gts = nf.build(tmp_path)
    nd = tmp_path / "normals"
    fx = nf.fixture_json()
    want = np.array([0.0, -0.6, -0.8], np.float32)  # a plane seen from above-front
    for ch in CAMERAS:
        p = nd / "samples" / ch / (fx["cameras"][ch]["path"][:-4] + ".npy")
        p.parent.mkdir(parents=True, exist_ok=True)
        np.save(p, np.broadcast_to(want[:, None, None], (3, 45, 80)).copy())
    convert(root, gts, nf.VERSION, tmp_path / "out", label_size=(90, 160), normals_dir=nd)
    z = np.load(sample_dir(tmp_path / "out", nf.TOKEN) / "labels2d.npz")
    assert np.allclose(z["normals"].astype(np.float32), want[None, :, None, None], atol=1e-3)


def test_sweeps_move_through_ego_poses(tmp_path):
    """A previous sweep = the same scan taken 1 m further back in global x: it must land shifted."""
    root, gts = nf.build(tmp_path)
    tdir = root / nf.VERSION
    sds = json.loads((tdir / "sample_data.json").read_text())
    poses = json.loads((tdir / "ego_pose.json").read_text())
    key = next(s for s in sds if s["token"] == "sd_LIDAR_TOP")
    kpose = next(p for p in poses if p["token"] == key["ego_pose_token"])
    sweep_pose = dict(kpose, token="ego_sweep", translation=[kpose["translation"][0] - 1.0, *kpose["translation"][1:]])
    sweep = dict(key, token="sd_sweep", is_key_frame=False, sample_token=nf.TOKEN, ego_pose_token="ego_sweep",
                 prev="", next=key["token"], timestamp=key["timestamp"] - 50000)
    key["prev"] = "sd_sweep"
    (tdir / "sample_data.json").write_text(json.dumps(sds + [sweep]))
    (tdir / "ego_pose.json").write_text(json.dumps(poses + [sweep_pose]))
    from h3o.data.nuscenes.converter import NuScenesConverter
    from h3o.data.nuscenes.tables import NuScenesTables, pose_matrix

    conv = NuScenesConverter(NuScenesTables(root, nf.VERSION), gts, tmp_path / "out",
                             {nf.TOKEN: "scene-0061"}, sweeps=1)
    xyz, lab = conv.points(nf.TOKEN, "sd_LIDAR_TOP", [])
    pts = nf.lidar_points()
    far = np.hypot(pts[:, 0], pts[:, 1]) > 1.0
    n0 = len(xyz) - far.sum()
    key_xyz, sweep_xyz = xyz[:n0], xyz[n0:]
    R = pose_matrix(kpose)[:3, :3]
    shift = R.T @ np.array([-1.0, 0, 0])  # the sweep's ego origin seen from the keyframe ego
    assert np.allclose(sweep_xyz, key_xyz[far] + shift, atol=1e-4)
    assert (lab[n0:] == IGNORE_INDEX).all()


# ---- bad input ---------------------------------------------------------------------------------

def test_missing_table_names_file(tmp_path):
    root, gts = nf.build(tmp_path)
    (root / nf.VERSION / "ego_pose.json").unlink()
    with pytest.raises(FileNotFoundError, match="ego_pose.json"):
        convert(root, gts, nf.VERSION, tmp_path / "out")
    assert main(["--nusc-root", str(root), "--occ3d-gts", str(gts), "--version", nf.VERSION,
                 "--out", str(tmp_path / "out")]) == 2


def _corrupt_image(root):
    fx = nf.fixture_json()
    p = root / "samples" / "CAM_BACK" / fx["cameras"]["CAM_BACK"]["path"]
    p.unlink()
    p.write_bytes((nf.NUSC / fx["cameras"]["CAM_BACK"]["path"]).read_bytes()[:5000])
    return p


def _wrong_shape(gts):
    p = gts / "scene-0061" / nf.TOKEN / "labels.npz"
    ref = np.load(p)
    np.savez(p, semantics=ref["semantics"][:, :, :8], mask_lidar=ref["mask_lidar"], mask_camera=ref["mask_camera"])
    return p


@pytest.mark.parametrize("case", ["occ3d_absent", "wrong_shape", "corrupt_image", "short_lidarseg"])
def test_bad_sample_errors_and_skip_bad(tmp_path, case):
    root, gts = nf.build(tmp_path, occ3d=case != "occ3d_absent")
    expect = {"occ3d_absent": "not in the Occ3D folder", "wrong_shape": "labels.npz array 'semantics'",
              "corrupt_image": "corrupt image", "short_lidarseg": "lidarseg"}[case]
    if case == "wrong_shape":
        _wrong_shape(gts)
    elif case == "corrupt_image":
        _corrupt_image(root)
    elif case == "short_lidarseg":
        p = root / "lidarseg" / nf.VERSION / "sd_LIDAR_TOP_lidarseg.bin"
        p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(ConversionError, match=nf.TOKEN) as e:
        convert(root, gts, nf.VERSION, tmp_path / "out", label_size=(90, 160))
    assert expect in str(e.value)
    assert not (sample_dir(tmp_path / "out", nf.TOKEN) / "sample.json").exists()
    s = convert(root, gts, nf.VERSION, tmp_path / "out", label_size=(90, 160), skip_bad=True)
    assert list(s.failed) == [nf.TOKEN] and expect in s.failed[nf.TOKEN]
    assert (tmp_path / "out" / "splits" / "train.txt").read_text() == ""
    summ = json.loads((tmp_path / "out" / "conversion_summary.json").read_text())
    assert nf.TOKEN in summ["failed"]


def test_stop_keeps_finished_samples(tmp_path):
    """Two samples, the second bad: the first stays complete and a rerun skips it."""
    root, gts = nf.build(tmp_path)
    tdir = root / nf.VERSION
    tok2 = "b" * 32
    tables = {n: json.loads((tdir / f"{n}.json").read_text()) for n in ["scene", "sample", "sample_data"]}
    s1 = tables["sample"][0]
    s1["next"] = tok2
    tables["sample"].append(dict(s1, token=tok2, prev=s1["token"], next="", timestamp=s1["timestamp"] + 500000))
    tables["sample_data"] += [dict(sd, token=sd["token"] + "_2", sample_token=tok2) for sd in tables["sample_data"]]
    for n, recs in tables.items():
        (tdir / f"{n}.json").write_text(json.dumps(recs))
    out = tmp_path / "out"
    with pytest.raises(ConversionError, match=tok2):
        convert(root, gts, nf.VERSION, out, label_size=(90, 160))  # tok2 has no Occ3D labels
    assert (sample_dir(out, nf.TOKEN) / "sample.json").is_file()
    (gts / "scene-0061" / tok2).mkdir()
    shutil.copy(nf.OCC3D, gts / "scene-0061" / tok2 / "labels.npz")
    s = convert(root, gts, nf.VERSION, out, label_size=(90, 160), workers=2)
    assert s.skipped == [nf.TOKEN] and s.written == [tok2]
    assert (out / "splits" / "train.txt").read_text().split() == [nf.TOKEN, tok2]
