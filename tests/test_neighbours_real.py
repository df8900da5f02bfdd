"""Neighbouring-pose 2D labels written by the real-dataset converters (nuScenes, SemanticKITTI), on the real
fixture data: a neighbouring keyframe / scan is the fixture's own sensor data taken from an ego pose moved
by a known rigid motion, so its labels, placed with the stored ``cam2ego``, must land where the current
frame's labels land moved by exactly that motion."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import test_nuscenes_tables as nf
import test_semantickitti as sk
from test_nuscenes import independent_depth

from h3o.data.classes import IGNORE_INDEX
from h3o.data.convert import ConversionError
from h3o.data.nuscenes.__main__ import main as nusc_main
from h3o.data.nuscenes.converter import CAMERAS, convert
from h3o.data.nuscenes.tables import LIDARSEG_INDEX_ORDER, LIDARSEG_TO_OCC3D, inv_rigid, pose_matrix
from h3o.data.prepared import load_neighbours, sample_dir
from h3o.data.semantickitti import LEARNING_MAP, camera_from_calib, read_calib
from h3o.data.semantickitti import convert as kitti_convert
from h3o.data.semantickitti import main as kitti_main

LABEL = (90, 160)
PREV, NEXT = "a" * 32, "b" * 32


def rigid(yaw_deg: float, pitch_deg: float, t) -> np.ndarray:
    """(4, 4) rotation about z by ``yaw_deg``, then about y by ``pitch_deg``, and translation ``t``."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rz @ Ry, t
    return T


D_PREV = rigid(6.0, 0.5, [-4.3, 0.7, 0.05])
"""The previous keyframe's ego pose in the current keyframe's ego frame (LiDAR timestamps)."""
D_NEXT = rigid(-4.0, -0.3, [4.8, -0.4, -0.02])


def backproject(depth: np.ndarray, K: np.ndarray, cam2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixel centres of the labelled pixels of ``depth`` (h, w) at their depth, through ``K`` (3, 3) and
    ``cam2ego`` (4, 4): (M, 3) ego-frame points and the (h, w) bool mask of the pixels."""
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    has = depth > 0
    pix = np.stack([u[has], v[has], np.ones(has.sum())]).astype(np.float64)
    cam = (np.linalg.inv(K.astype(np.float64)) @ pix) * depth[has].astype(np.float64)
    return (cam2ego[:3, :3] @ cam + cam2ego[:3, 3:4]).T, has


def moved(p: np.ndarray, T: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


# ---- nuScenes ----------------------------------------------------------------------------------

def add_moved_keyframe(root, token: str, motion: np.ndarray, lidarseg_class: str, gts) -> None:
    """Copy the fixture keyframe as keyframe ``token``: the same sensor files and calibration, every ego pose
    moved by the global motion that puts its LiDAR ego pose at ``motion`` (4, 4) in the fixture keyframe's
    ego frame, every point labelled ``lidarseg_class``, and Occ3D labels so that it is converted too."""
    tdir = root / nf.VERSION
    t = {n: json.loads((tdir / f"{n}.json").read_text()) for n in ("sample", "sample_data", "ego_pose", "lidarseg")}
    poses = {p["token"]: p for p in t["ego_pose"]}
    key = next(s for s in t["sample"] if s["token"] == nf.TOKEN)
    e_lidar = pose_matrix(poses["ego_LIDAR_TOP"])
    G = e_lidar @ motion @ inv_rigid(e_lidar)
    for sd in [s for s in t["sample_data"] if s["sample_token"] == nf.TOKEN]:
        ego = nf._pose(f"{sd['ego_pose_token']}_{token}", G @ pose_matrix(poses[sd["ego_pose_token"]]))
        t["ego_pose"].append(ego | {"timestamp": poses[sd["ego_pose_token"]]["timestamp"]})
        t["sample_data"].append(dict(sd, token=f"{sd['token']}_{token}", sample_token=token, ego_pose_token=ego["token"]))
    rel = f"lidarseg/{nf.VERSION}/{token}_lidarseg.bin"
    np.full(len(nf.lidar_points()), LIDARSEG_INDEX_ORDER.index(lidarseg_class), np.uint8).tofile(root / rel)
    t["lidarseg"].append({"token": f"seg_{token}", "sample_data_token": f"sd_LIDAR_TOP_{token}", "filename": rel})
    t["sample"].append(dict(key, token=token, prev="", next=""))
    for n, recs in t.items():
        (tdir / f"{n}.json").write_text(json.dumps(recs))
    (gts / "scene-0061" / token).mkdir()
    shutil.copy(nf.OCC3D, gts / "scene-0061" / token / "labels.npz")


def link_scene(root, order: list[str]) -> None:
    """Make ``order`` the keyframes of scene-0061, in time order, through sample.prev / next."""
    tdir = root / nf.VERSION
    samples = {s["token"]: s for s in json.loads((tdir / "sample.json").read_text())}
    for i, tok in enumerate(order):
        samples[tok].update(prev=order[i - 1] if i else "", next=order[i + 1] if i + 1 < len(order) else "",
                            timestamp=samples[nf.TOKEN]["timestamp"] + 500000 * (i - order.index(nf.TOKEN)))
    scene = json.loads((tdir / "scene.json").read_text())
    scene[0].update(first_sample_token=order[0], last_sample_token=order[-1], nbr_samples=len(order))
    (tdir / "sample.json").write_text(json.dumps(list(samples.values())))
    (tdir / "scene.json").write_text(json.dumps(scene))


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    """A scene of three keyframes (previous, the fixture's, next), converted with --neighbours 2 (the command
    line) and with the default 0."""
    tmp = tmp_path_factory.mktemp("nusc_nb")
    root, gts = nf.build(tmp)
    add_moved_keyframe(root, PREV, D_PREV, "static.vegetation", gts)
    add_moved_keyframe(root, NEXT, D_NEXT, "flat.sidewalk", gts)
    link_scene(root, [PREV, nf.TOKEN, NEXT])
    common = ["--nusc-root", str(root), "--occ3d-gts", str(gts), "--version", nf.VERSION,
              "--label-size", *map(str, LABEL)]
    assert nusc_main([*common, "--out", str(tmp / "out2"), "--neighbours", "2"]) == 0
    summary0 = convert(root, gts, nf.VERSION, tmp / "out0", label_size=LABEL)
    return tmp, root, gts, summary0


def test_nuscenes_neighbour_cameras_are_the_known_composition(nusc):
    """cam2ego of the neighbour at -1 (+1) = the known ego motion @ the fixture camera's cam2keyego, in the
    current keyframe's ego frame; the intrinsics are the current keyframe's."""
    tmp, *_ = nusc
    fx = nf.fixture_json()
    nb = np.load(sample_dir(tmp / "out2", nf.TOKEN) / "neighbours.npz")
    own = np.load(sample_dir(tmp / "out2", nf.TOKEN) / "labels2d.npz")
    assert nb["offsets"].tolist() == [-1, 1] and nb["cam2ego"].shape == (2, 6, 4, 4)
    for k, D in enumerate([D_PREV, D_NEXT]):
        for i, ch in enumerate(CAMERAS):
            want = D @ np.asarray(fx["cameras"][ch]["cam2keyego"])
            assert np.abs(nb["cam2ego"][k, i] - want).max() < 1e-5, (k, ch)
        assert np.allclose(nb["label_intrinsics"][k], own["label_intrinsics"], atol=1e-5)
    sj = json.loads((sample_dir(tmp / "out2", nf.TOKEN) / "sample.json").read_text())
    assert sj["neighbours"] == "neighbours.npz" and sj["extra"]["neighbour_offsets"] == [-1, 1]


def test_nuscenes_neighbour_depth_lands_on_the_moved_points(nusc):
    """The previous keyframe's depth pixels, back-projected with the stored cam2ego, are the current keyframe's
    own back-projected depth pixels moved by D_PREV (to 1e-4 m); and its depth is the independent numpy
    projection of the fixture scan moved by D_PREV into those stored cameras."""
    tmp, *_ = nusc
    fx = nf.fixture_json()
    nb = np.load(sample_dir(tmp / "out2", nf.TOKEN) / "neighbours.npz")
    own = np.load(sample_dir(tmp / "out2", nf.TOKEN) / "labels2d.npz")
    sj = json.loads((sample_dir(tmp / "out2", nf.TOKEN) / "sample.json").read_text())
    for k, D in enumerate([D_PREV, D_NEXT]):
        for i, ch in enumerate(CAMERAS):
            p_nb, has_nb = backproject(nb["depth"][k, i], nb["label_intrinsics"][k, i], nb["cam2ego"][k, i])
            p_own, has_own = backproject(own["depth"][i], own["label_intrinsics"][i], np.asarray(sj["cameras"][i]["cam2ego"]))
            assert has_nb.sum() > 100 and np.array_equal(has_nb, has_own), ch
            assert np.abs(p_nb - moved(p_own, D)).max() < 1e-4, ch
            lidar2cam = inv_rigid(nb["cam2ego"][k, i].astype(np.float64)) @ D @ np.asarray(fx["lidar"]["lidar2ego"])
            ref, _ = independent_depth(nf.lidar_points()[:, :3].astype(np.float64), lidar2cam,
                                       fx["cameras"][ch]["cam2img"], LABEL)
            got = nb["depth"][k, i]
            both = (ref > 0) & (got > 0)
            assert both.sum() >= 0.99 * max((ref > 0).sum(), (got > 0).sum()), ch
            assert np.median(np.abs(got[both] - ref[both])) < 1e-3, ch
            # the neighbour's cameras stand metres away from the current ones
            assert np.linalg.norm(nb["cam2ego"][k, i, :3, 3] - np.asarray(sj["cameras"][i]["cam2ego"])[:3, 3]) > 3.0


def test_nuscenes_neighbour_labels_are_the_neighbours_own(nusc):
    """Each neighbour view holds its keyframe's own lidarseg (every point one class) and equals, map for map,
    the labels2d.npz that keyframe gets as a sample of its own."""
    tmp, *_ = nusc
    nb = np.load(sample_dir(tmp / "out2", nf.TOKEN) / "neighbours.npz")
    for k, (tok, cls) in enumerate([(PREV, "static.vegetation"), (NEXT, "flat.sidewalk")]):
        sem = nb["semantics"][k]
        assert set(np.unique(sem[sem != IGNORE_INDEX]).tolist()) == {LIDARSEG_TO_OCC3D[cls]}
        assert ((sem != IGNORE_INDEX) == (nb["depth"][k] > 0)).all()
        theirs = np.load(sample_dir(tmp / "out2", tok) / "labels2d.npz")
        for key in ("depth", "semantics", "normals", "label_intrinsics"):
            assert np.array_equal(nb[key][k], theirs[key]), (tok, key)
    own = np.load(sample_dir(tmp / "out2", nf.TOKEN) / "labels2d.npz")["semantics"]
    assert len(np.unique(own[own != IGNORE_INDEX])) == 3


def test_nuscenes_scene_edges_take_the_other_side(nusc):
    """The scene's first keyframe gets +1, +2, its last -2, -1 (with a note); load_neighbours reads them."""
    tmp, *_ = nusc
    out = tmp / "out2"
    assert np.load(sample_dir(out, PREV) / "neighbours.npz")["offsets"].tolist() == [1, 2]
    assert np.load(sample_dir(out, NEXT) / "neighbours.npz")["offsets"].tolist() == [-2, -1]
    nb = load_neighbours(out, PREV, 2)
    assert nb["offsets"].tolist() == [1, 2] and nb["depth"].shape == (2, 6, *LABEL)
    summary = json.loads((out / "conversion_summary.json").read_text())
    assert summary["notes"].get("keyframe near a scene's start or end: the other side makes up its neighbours") == 2
    with pytest.raises(ValueError, match=f"sample {PREV}.*holds 2 neighbour views"):
        load_neighbours(out, PREV, 3)


def test_nuscenes_no_neighbours_by_default(nusc):
    """--neighbours 0 (the default) writes no neighbours.npz and the same labels2d.npz as --neighbours 2."""
    tmp, _, _, summary0 = nusc
    for tok in (PREV, nf.TOKEN, NEXT):
        assert not (sample_dir(tmp / "out0", tok) / "neighbours.npz").exists()
        sj0 = json.loads((sample_dir(tmp / "out0", tok) / "sample.json").read_text())
        sj2 = json.loads((sample_dir(tmp / "out2", tok) / "sample.json").read_text())
        assert "neighbours" not in sj0 and "neighbour_offsets" not in sj0["extra"]
        assert sj0["cameras"] == sj2["cameras"]
        a, b = (np.load(sample_dir(tmp / d, tok) / "labels2d.npz") for d in ("out0", "out2"))
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    assert not any("neighbour" in n for n in summary0.notes)
    with pytest.raises(FileNotFoundError, match=nf.TOKEN):
        load_neighbours(tmp / "out0", nf.TOKEN, 1)


def test_nuscenes_short_scene_gives_fewer_views(nusc, tmp_path):
    """--neighbours 4 on a scene of three keyframes: its first gets the two others, noted; a one-keyframe scene
    gets no file."""
    _, root, gts, _ = nusc
    s = convert(root, gts, nf.VERSION, tmp_path / "out4", label_size=LABEL, neighbours=4, limit=1)
    assert s.written == [PREV]
    assert np.load(sample_dir(tmp_path / "out4", PREV) / "neighbours.npz")["offsets"].tolist() == [1, 2]
    assert s.notes["scene with fewer than --neighbours 4 other keyframes: fewer neighbour views"] == 1
    root1, gts1 = nf.build(tmp_path / "single")
    s1 = convert(root1, gts1, nf.VERSION, tmp_path / "out1", label_size=LABEL, neighbours=2)
    assert s1.written == [nf.TOKEN] and not (sample_dir(tmp_path / "out1", nf.TOKEN) / "neighbours.npz").exists()
    assert s1.notes["scene with fewer than --neighbours 2 other keyframes: fewer neighbour views"] == 1
    with pytest.raises(ValueError, match="--neighbours -1"):
        convert(root1, gts1, nf.VERSION, tmp_path / "bad", neighbours=-1)


# ---- SemanticKITTI -----------------------------------------------------------------------------

M_PREV = rigid(3.0, 0.4, [-1.1, 0.15, 0.02])
"""Frame 4's velodyne pose in frame 5's velodyne frame."""
M_NEXT = rigid(-2.0, -0.2, [1.2, -0.05, 0.01])
M_OTHER = {0: rigid(-1.0, 0.0, [-5.0, 0.3, 0.0]), 1: rigid(-4.0, 0.1, [-4.1, 0.2, 0.0]),
           2: rigid(8.0, 0.0, [-3.2, -0.4, 0.1]), 3: rigid(1.5, 0.3, [-2.1, 0.1, 0.0]), 4: M_PREV, 5: np.eye(4), 6: M_NEXT}
"""Every frame's velodyne pose in frame 5's velodyne frame."""
P5 = rigid(25.0, 0.0, [3.0, -1.0, 40.0])
"""Frame 5's camera-0 pose in the sequence's first camera-0 frame (any rigid pose)."""
SCAN_CLASS = {4: 40, 6: 50}
"""The raw semantic id of every point of frames 4 and 6."""


def write_kitti(root, with_poses: bool = True):
    """Sequence 08 in the real layout with the sequence-00 calibration: voxelised frames 000000 and 000005,
    scans (with point labels) of frames 0..6 and their poses (``M_OTHER`` through ``P5``). Frames 4 and 6
    hold frame 5's scan, every point labelled ``SCAN_CLASS``; frames 1..3 random scans of cars (raw 10), not
    voxelised (no samples of their own)."""
    rng = np.random.default_rng(3)
    data = sk.write_sequence(root, "08", ["000000", "000005"], rng)
    sd = root / "sequences" / "08"
    Tr = read_calib(sd / "calib.txt")["Tr"]
    poses = [P5 @ Tr @ M_OTHER[j] @ np.linalg.inv(Tr) for j in range(7)]
    if with_poses:
        (sd / "poses.txt").write_text("".join(" ".join(repr(float(x)) for x in P[:3].ravel()) + "\n" for P in poses))
    else:
        (sd / "poses.txt").unlink()
    scans = {0: data["000000"]["points"], 5: data["000005"]["points"]}
    for j in (1, 2, 3, 4, 6):
        n = 3000
        scans[j] = scans[5] if j in SCAN_CLASS else np.stack(
            [rng.uniform(4, 40, n), rng.uniform(-12, 12, n), rng.uniform(-1.6, 1.5, n), rng.uniform(0, 1, n)], 1).astype(np.float32)
        scans[j].tofile(sd / "velodyne" / f"{j:06d}.bin")
        raw = np.full(len(scans[j]), SCAN_CLASS.get(j, 10), np.uint32)
        raw.tofile(sd / "labels" / f"{j:06d}.label")
    return scans


def kitti_depth(points: np.ndarray, P: np.ndarray, size) -> np.ndarray:
    """(h, w) nearest camera z per label pixel of velodyne ``points`` (P, 3) through ``P`` (3, 4) @ [p; 1] at
    the image size of the fixture (the standard KITTI projection, numpy only)."""
    uvw = np.c_[points, np.ones(len(points))] @ P.T
    front = uvw[:, 2] > 1e-3
    u, v, z = uvw[front, 0] / uvw[front, 2], uvw[front, 1] / uvw[front, 2], uvw[front, 2]
    h, w = size
    col = np.floor((u + 0.5) * w / sk.W - 0.5 + 0.5).astype(int)
    row = np.floor((v + 0.5) * h / sk.H - 0.5 + 0.5).astype(int)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    d = np.full(h * w, np.inf)
    np.minimum.at(d, row[inside] * w + col[inside], z[inside])
    d[np.isinf(d)] = 0
    return d.reshape(h, w)


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kitti_nb")
    scans = write_kitti(tmp / "dataset")
    assert kitti_main(["--root", str(tmp / "dataset"), "--out", str(tmp / "out2"), "--label-size", *map(str, sk.LABEL),
                       "--neighbours", "2"]) == 0
    summary0 = kitti_convert(tmp / "dataset", tmp / "out0", label_size=sk.LABEL)
    return tmp, scans, summary0


def test_kitti_neighbour_camera_and_depth_move_by_the_known_motion(kitti):
    """Frame 5's neighbours -1 and +1: cam2ego = the known velodyne motion @ the calibration's cam2ego, and
    their depth pixels back-projected with it are frame 5's own moved by that motion (to 1e-4 m)."""
    tmp, scans, _ = kitti
    calib = read_calib(tmp / "dataset/sequences/08/calib.txt")
    _, cam2ego = camera_from_calib(calib)
    nb = np.load(sample_dir(tmp / "out2", "08_000005") / "neighbours.npz")
    own = np.load(sample_dir(tmp / "out2", "08_000005") / "labels2d.npz")
    assert nb["offsets"].tolist() == [-1, 1] and nb["cam2ego"].shape == (2, 1, 4, 4)
    p_own, has_own = backproject(own["depth"][0], own["label_intrinsics"][0], cam2ego)
    for k, (M, frame) in enumerate([(M_PREV, 4), (M_NEXT, 6)]):
        assert np.abs(nb["cam2ego"][k, 0] - M @ cam2ego).max() < 1e-5
        assert np.allclose(nb["label_intrinsics"][k], own["label_intrinsics"], atol=1e-6)
        p_nb, has_nb = backproject(nb["depth"][k, 0], nb["label_intrinsics"][k, 0], nb["cam2ego"][k, 0])
        assert has_nb.sum() > 500 and np.array_equal(has_nb, has_own)
        assert np.abs(p_nb - moved(p_own, M)).max() < 1e-4
        sem = nb["semantics"][k, 0]
        assert set(np.unique(sem[sem != IGNORE_INDEX]).tolist()) == {LEARNING_MAP[SCAN_CLASS[frame]]}
        assert ((sem != IGNORE_INDEX) == (nb["depth"][k, 0] > 0)).all()
    sj = json.loads((sample_dir(tmp / "out2", "08_000005") / "sample.json").read_text())
    assert sj["neighbours"] == "neighbours.npz" and sj["extra"]["neighbour_offsets"] == [-1, 1]


def test_kitti_neighbour_step_and_sequence_edges(kitti, tmp_path):
    """--neighbour-step 2: frame 5 of a 7-pose sequence gets frames 1 and 3 (offsets -4, -2; no frame 7), each its
    own scan projected with the KITTI P2 @ Tr and placed by poses.txt; frame 0 gets +1, +2 with --neighbours 2."""
    tmp, scans, _ = kitti
    s = kitti_convert(tmp / "dataset", tmp_path / "step2", label_size=sk.LABEL, neighbours=2, neighbour_step=2)
    calib = read_calib(tmp / "dataset/sequences/08/calib.txt")
    _, cam2ego = camera_from_calib(calib)
    P2 = np.array(sk.P2).reshape(3, 4)
    nb = np.load(sample_dir(tmp_path / "step2", "08_000005") / "neighbours.npz")
    assert nb["offsets"].tolist() == [-4, -2]
    for k, frame in enumerate([1, 3]):
        assert np.abs(nb["cam2ego"][k, 0] - M_OTHER[frame] @ cam2ego).max() < 1e-5
        ref, got = kitti_depth(scans[frame][:, :3].astype(np.float64), P2 @ calib["Tr"], sk.LABEL), nb["depth"][k, 0]
        both = (ref > 0) & (got > 0)
        assert (ref > 0).sum() > 300 and both.sum() >= 0.99 * (ref > 0).sum()
        assert np.abs(got[both] - ref[both]).max() < 1e-3
    assert s.notes["frame near a sequence's start or end: the other side makes up its neighbours"] == 2
    nb0 = load_neighbours(tmp / "out2", "08_000000", 2)
    assert nb0["offsets"].tolist() == [1, 2]
    assert np.abs(nb0["cam2ego"][1, 0] - np.linalg.inv(M_OTHER[0]) @ M_OTHER[2] @ cam2ego).max() < 1e-5


def test_kitti_no_neighbours_by_default_and_poses_required(kitti, tmp_path):
    tmp, _, summary0 = kitti
    for tok in ("08_000000", "08_000005"):
        assert not (sample_dir(tmp / "out0", tok) / "neighbours.npz").exists()
        assert "neighbours" not in json.loads((sample_dir(tmp / "out0", tok) / "sample.json").read_text())
        a, b = (np.load(sample_dir(tmp / d, tok) / "labels2d.npz") for d in ("out0", "out2"))
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    assert not any("neighbour" in n for n in summary0.notes)
    write_kitti(tmp_path / "dataset", with_poses=False)
    with pytest.raises(ConversionError, match="08_000000.*--neighbours needs the poses.*poses.txt"):
        kitti_convert(tmp_path / "dataset", tmp_path / "out", label_size=sk.LABEL, neighbours=2)


def test_kitti_missing_neighbour_scan_names_the_sample_and_file(tmp_path):
    write_kitti(tmp_path / "dataset")
    (tmp_path / "dataset/sequences/08/velodyne/000004.bin").unlink()
    with pytest.raises(ConversionError, match="08_000005: neighbour scan -1: .*000004.bin"):
        kitti_convert(tmp_path / "dataset", tmp_path / "out", label_size=sk.LABEL, neighbours=2)
