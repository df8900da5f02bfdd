"""SemanticKITTI SSC reader/converter on files written in the real layout (np.packbits, MSB first)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from h3o.data.classes import IGNORE_INDEX, SEMANTICKITTI_CLASSES
from h3o.data.convert import ConversionError
from h3o.data.dataset import PreparedDataset
from h3o.data.prepared import sample_dir
from h3o.data.semantickitti import (
    GRID_SHAPE,
    LEARNING_MAP,
    camera_from_calib,
    convert,
    read_calib,
    read_packed,
    read_point_labels,
    read_voxel_label,
)

# sequence 00's calibration as published with KITTI odometry (P2 and Tr rounded)
P2 = [718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761]
TR = [4.276802e-04, -9.999672e-01, -8.084492e-03, -1.198460e-02, -7.210627e-03, 8.081198e-03,
      -9.999413e-01, -5.403985e-02, 9.999739e-01, 4.859486e-04, -7.206934e-03, -2.921969e-01]
H, W = 370, 1226
LABEL = (96, 320)


def official_target(raw):
    """evaluate_completion.py's GT remap, written from semantic-kitti-api: learning_map, then every id sent
    to 0 becomes 255 except raw 0 (empty)."""
    remap = np.zeros(max(LEARNING_MAP) + 100, np.int32)
    remap[list(LEARNING_MAP.keys())] = list(LEARNING_MAP.values())
    remap[remap == 0] = 255
    remap[0] = 0
    return remap[raw]


def write_frame(seq_dir, frame, rng):
    """Write one frame in the real layout; return what was written."""
    for sub in ("voxels", "velodyne", "labels", "image_2"):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    occ_bits = (rng.random(GRID_SHAPE) < 0.1).astype(np.uint8)
    invalid = (rng.random(GRID_SHAPE) < 0.05).astype(np.uint8)
    ids = np.array(sorted(LEARNING_MAP), np.uint16)
    raw_labels = np.where(occ_bits == 1, rng.choice(ids, GRID_SHAPE), 0).astype(np.uint16)
    np.packbits(occ_bits.ravel()).tofile(seq_dir / "voxels" / f"{frame}.bin")
    np.packbits(invalid.ravel()).tofile(seq_dir / "voxels" / f"{frame}.invalid")
    raw_labels.tofile(seq_dir / "voxels" / f"{frame}.label")
    n = 4000
    pts = np.stack([rng.uniform(4, 40, n), rng.uniform(-12, 12, n), rng.uniform(-1.6, 1.5, n),
                    rng.uniform(0, 1, n)], 1).astype(np.float32)
    pts.tofile(seq_dir / "velodyne" / f"{frame}.bin")
    sem = rng.choice(ids, n).astype(np.uint32)
    (sem | (rng.integers(0, 50, n).astype(np.uint32) << 16)).tofile(seq_dir / "labels" / f"{frame}.label")
    Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(seq_dir / "image_2" / f"{frame}.png")
    return {"bits": occ_bits, "invalid": invalid, "labels": raw_labels, "points": pts, "point_sem": sem}


def write_sequence(root, seq, frames, rng):
    sd = root / "sequences" / seq
    sd.mkdir(parents=True)
    zero = " ".join(["0"] * 12)
    (sd / "calib.txt").write_text(
        f"P0: {zero}\nP1: {zero}\nP2: {' '.join(map(str, P2))}\nP3: {zero}\nTr: {' '.join(map(str, TR))}\n")
    (sd / "poses.txt").write_text("\n".join("1 0 0 0 0 1 0 0 0 0 1 %f" % (0.5 * i) for i in range(10)) + "\n")
    return {f: write_frame(sd, f, rng) for f in frames}


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kitti")
    rng = np.random.default_rng(0)
    root = tmp / "dataset"
    data = {"00": write_sequence(root, "00", ["000000", "000005"], rng),
            "08": write_sequence(root, "08", ["000000"], rng)}
    summary = convert(root, tmp / "out", label_size=LABEL)
    return tmp, root, data, summary


def test_readers_roundtrip_exactly(kitti):
    _, root, data, _ = kitti
    d = data["00"]["000005"]
    vdir = root / "sequences" / "00" / "voxels"
    assert np.array_equal(read_packed(vdir / "000005.bin"), d["bits"])
    assert np.array_equal(read_packed(vdir / "000005.invalid"), d["invalid"])
    assert np.array_equal(read_voxel_label(vdir / "000005.label"), official_target(d["labels"]))
    # MSB first: voxel [0, 0, 0] is the top bit of the first byte
    assert (np.fromfile(vdir / "000005.bin", np.uint8)[0] >> 7) == d["bits"][0, 0, 0]
    pl = read_point_labels(root / "sequences/00/labels/000005.label", len(d["points"]))
    ref = np.vectorize(LEARNING_MAP.get)(d["point_sem"]).astype(np.uint8)
    ref[ref == 0] = IGNORE_INDEX
    assert np.array_equal(pl, ref)


def test_prepared_labels_and_splits(kitti):
    tmp, root, data, summary = kitti
    out = tmp / "out"
    assert sorted(summary.written) == ["00_000000", "00_000005", "08_000000"]
    assert (out / "splits/train.txt").read_text().split() == ["00_000000", "00_000005"]
    assert (out / "splits/val.txt").read_text().split() == ["08_000000"]
    ds = PreparedDataset(out, "val")
    assert ds.meta.class_names == SEMANTICKITTI_CLASSES and ds.meta.free_id == 0
    assert ds.meta.grid_shape == (256, 256, 32)
    s = ds[0]
    d = data["08"]["000000"]
    want = official_target(d["labels"]).astype(np.int64)
    want[d["invalid"] == 1] = IGNORE_INDEX
    assert torch.equal(s["occ"], torch.as_tensor(want))
    assert torch.equal(s["mask_camera"], torch.as_tensor(d["invalid"] == 0))
    assert torch.equal(s["mask_lidar"], s["mask_camera"])
    assert s["images"].shape == (1, 3, H, W) and s["depth"].shape == (1, *LABEL)


def test_camera_matches_kitti_projection(kitti):
    """Depth labels agree with the standard KITTI projection P2 @ Tr @ p."""
    tmp, root, data, _ = kitti
    d = data["00"]["000000"]
    z = np.load(sample_dir(tmp / "out", "00_000000") / "labels2d.npz")
    calib = read_calib(root / "sequences/00/calib.txt")
    K, cam2ego = camera_from_calib(calib)
    assert np.allclose(K, np.array(P2).reshape(3, 4)[:, :3])
    p = np.c_[d["points"][:, :3], np.ones(len(d["points"]))]
    uvw = (np.array(P2).reshape(3, 4) @ calib["Tr"] @ p.T).T
    front = uvw[:, 2] > 1e-3
    u, v, w = uvw[front, 0] / uvw[front, 2], uvw[front, 1] / uvw[front, 2], uvw[front, 2]
    sx, sy = LABEL[1] / W, LABEL[0] / H
    col, row = np.floor((u + 0.5) * sx - 0.5 + 0.5).astype(int), np.floor((v + 0.5) * sy - 0.5 + 0.5).astype(int)
    inside = (col >= 0) & (col < LABEL[1]) & (row >= 0) & (row < LABEL[0])
    ref = np.full(LABEL[0] * LABEL[1], np.inf)
    np.minimum.at(ref, row[inside] * LABEL[1] + col[inside], w[inside])
    ref[np.isinf(ref)] = 0
    ref = ref.reshape(LABEL)
    got = z["depth"][0]
    assert (ref > 0).sum() > 500
    both = (ref > 0) & (got > 0)
    assert both.sum() >= 0.99 * (ref > 0).sum()
    assert np.abs(got[both] - ref[both]).max() < 1e-3
    sj = json.loads((sample_dir(tmp / "out", "00_000000") / "sample.json").read_text())
    assert np.allclose(sj["cameras"][0]["cam2ego"], cam2ego)
    # the camera looks along +x of the velodyne (the grid's forward axis)
    assert np.asarray(cam2ego)[:3, 2] @ [1, 0, 0] > 0.99


def test_resume_skips(kitti):
    tmp, root, _, _ = kitti
    s = convert(root, tmp / "out", label_size=LABEL)
    assert len(s.skipped) == 3 and not s.written


def test_parallel_workers_write_the_same(kitti):
    tmp, root, _, _ = kitti
    s = convert(root, tmp / "out_par", label_size=LABEL, workers=2)
    assert sorted(s.written) == ["00_000000", "00_000005", "08_000000"]
    for tok in s.written:
        for f in ("labels.npz", "labels2d.npz"):
            a = (sample_dir(tmp / "out", tok) / f).read_bytes()
            assert a == (sample_dir(tmp / "out_par", tok) / f).read_bytes()


def test_bad_voxel_file_names_file_and_token(tmp_path):
    rng = np.random.default_rng(1)
    root = tmp_path / "dataset"
    write_sequence(root, "08", ["000000", "000005"], rng)
    bad = root / "sequences/08/voxels/000005.invalid"
    bad.write_bytes(bad.read_bytes()[:-3])
    with pytest.raises(ConversionError, match="08_000005") as e:
        convert(root, tmp_path / "out", label_size=LABEL)
    assert "000005.invalid" in str(e.value)
    assert (sample_dir(tmp_path / "out", "08_000000") / "sample.json").is_file()  # kept
    s = convert(root, tmp_path / "out", label_size=LABEL, skip_bad=True)
    assert list(s.failed) == ["08_000005"] and s.skipped == ["08_000000"]
    assert (tmp_path / "out/splits/val.txt").read_text().split() == ["08_000000"]


def test_voxel_targets_equal_evaluate_completion(tmp_path):
    """Raw ids 0 (empty), 1 (outlier), 52 (other-structure), 99 (other-object) and real classes, some
    voxels invalid: the prepared target and the SSC metric score exactly the voxels and classes of
    evaluate_completion.py (target = remap, eval mask = target != 255 and not invalid)."""
    from h3o.data.semantickitti import _LUT
    from h3o.metrics.ssc import SSCMetric

    assert _LUT[[0, 1, 52, 99]].tolist() == [0, 255, 255, 255]
    rng = np.random.default_rng(5)
    root = tmp_path / "dataset"
    write_sequence(root, "08", ["000000"], rng)
    vdir = root / "sequences" / "08" / "voxels"
    raw = np.zeros(GRID_SHAPE, np.uint16)
    ids = np.array([0, 1, 52, 99, 10, 40, 50, 70], np.uint16)
    raw[:, :, :8] = rng.choice(ids, (256, 256, 8))
    invalid = np.zeros(GRID_SHAPE, np.uint8)
    invalid[100:140] = 1
    raw.tofile(vdir / "000000.label")
    np.packbits(invalid.ravel()).tofile(vdir / "000000.invalid")
    convert(root, tmp_path / "out", label_size=LABEL)
    s = PreparedDataset(tmp_path / "out", "val")[0]
    target = official_target(raw)
    want = target.copy()
    want[invalid == 1] = IGNORE_INDEX
    occ = s["occ"].numpy()
    assert np.array_equal(occ, want)
    for rid in (1, 52, 99):
        assert (occ[(raw == rid) & (invalid == 0)] == IGNORE_INDEX).all()
    assert (occ[(raw == 0) & (invalid == 0)] == 0).all()
    # the SSC metric on the prepared target = the official confusion over the official eval mask
    pred = rng.integers(0, 20, GRID_SHAPE)
    m = SSCMetric()
    m.update(torch.as_tensor(pred)[None], s["occ"][None], ~s["mask_camera"][None])
    keep = (target != 255) & (invalid != 1)
    conf = np.zeros((20, 20), np.int64)
    np.add.at(conf, (target[keep], pred[keep]), 1)
    assert np.array_equal(m.compute()["confusion"].numpy(), conf)
    assert keep.sum() < (invalid == 0).sum()  # the 255 voxels really are left out
