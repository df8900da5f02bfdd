"""The synthetic benchmark on real generated scenes: geometry consistency, format, determinism, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from h3o.core.geometry import pixel_rays, project_points, voxel_centres
from h3o.data.classes import OCC3D_CLASSES
from h3o.data.dataset import PreparedDataset
from h3o.data.prepared import read_meta
from h3o.data.rig import nuscenes_rig
from h3o.data.synthetic import SyntheticConfig, ensure_dataset, generate, grid_preset
from h3o.data.synthetic.__main__ import main as cli_main
from h3o.data.synthetic.labels import point_voxels
from h3o.data.synthetic.sample import simulate

ROOT = Path(__file__).resolve().parents[1]
NOISY = SyntheticConfig(train=2, val=1, seed=3, label_noise=0.6)
CLEAN = SyntheticConfig(train=2, val=1, seed=3, label_noise=0.0)


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("synthetic")
    generate(NOISY, base / "noisy", progress=False)
    generate(NOISY, base / "noisy_again", progress=False, workers=2)
    generate(CLEAN, base / "clean", progress=False)
    return base


@pytest.fixture(scope="module", params=["cpu", "occ3d"])
def sim(request):
    cfg = SyntheticConfig(seed=3, grid=request.param)
    return cfg, grid_preset(request.param), simulate(cfg, "val", 0, grid_preset(request.param))


def _half_pixel_tolerance(depth: np.ndarray) -> np.ndarray:
    """Largest depth change to a 4-neighbour pixel: how much half a pixel of offset can change depth."""
    p = np.pad(depth, ((0, 0), (1, 1), (1, 1)), mode="edge")
    nb = np.stack([p[:, :-2, 1:-1], p[:, 2:, 1:-1], p[:, 1:-1, :-2], p[:, 1:-1, 2:]])
    with np.errstate(invalid="ignore"):
        g = np.abs(nb - depth[None])
    return np.where(np.isnan(g), np.inf, g).max(0)


def test_rig_matches_fixture():
    fixture = ROOT / "tests" / "fixtures" / "nuscenes_sample" / "sample.json"
    d = json.loads(fixture.read_text())
    rig = nuscenes_rig()
    for n, name in enumerate(rig.camera_names):
        np.testing.assert_allclose(rig.cam2img[n], d["cameras"][name]["cam2img"])
        np.testing.assert_allclose(rig.cam2ego[n], d["cameras"][name]["cam2ego"])
    np.testing.assert_allclose(rig.lidar2ego, d["lidar"]["lidar2ego"])
    small = nuscenes_rig((96, 176))
    # a point on the optical axis lands on the scaled principal point, x and y scaled separately
    assert small.cam2img[0, 0, 0] == pytest.approx(rig.cam2img[0, 0, 0] * 176 / 1600)
    assert small.cam2img[0, 1, 1] == pytest.approx(rig.cam2img[0, 1, 1] * 96 / 900)


def test_visible_voxels_match_rendered_depth_and_labels(sim):
    cfg, grid, s = sim
    rig, D = s["rig"], s["depth_img"]
    H, W = D.shape[1:]
    occ = (s["semantics3d"] != 17) & (s["mask_camera"] > 0)
    assert occ.sum() > 500
    centres = voxel_centres(grid.range_min, grid.voxel_size, grid.shape, dtype=torch.float64)[torch.from_numpy(occ)]
    uv, valid, z = project_points(centres, torch.from_numpy(rig.cam2ego), torch.from_numpy(rig.cam2img), (H, W),
                                  return_depth=True)
    uv, valid, z = uv.numpy(), valid.numpy(), z.numpy()
    px = np.clip(np.floor(uv + 0.5).astype(int), 0, [W - 1, H - 1])
    n = np.arange(len(D))[:, None]
    rendered = D[n, px[..., 1], px[..., 0]]
    tol = np.sqrt(3) * grid.voxel_size + 0.5 * _half_pixel_tolerance(D)[n, px[..., 1], px[..., 0]]
    depth_ok = valid & (np.abs(rendered - z) <= tol)
    label_ok = depth_ok & (s["sem_img"][n, px[..., 1], px[..., 0]] == s["semantics3d"][occ][None])
    seen = valid.any(0)
    assert seen.mean() > 0.95  # mask_camera only marks voxels inside some camera's view
    # voxels only touched by a sliver of a primitive have their centre in free space: "most", not all
    assert depth_ok.any(0)[seen].mean() > (0.65 if cfg.grid == "cpu" else 0.8)
    assert label_ok.any(0)[seen].mean() > (0.5 if cfg.grid == "cpu" else 0.7)


def test_lidar_depth_and_semantics_match_render(sim):
    _, _, s = sim
    d, m = s["depth"], s["depth"] > 0
    assert m.sum() > 3000
    err = np.abs(d[m] - s["depth_lab"][m])
    tol = 0.01 * d[m] + 0.5 * _half_pixel_tolerance(s["depth_lab"])[m]
    assert (err <= tol).mean() > 0.95
    assert (s["semantics"][m] == s["sem_lab"][m]).mean() > 0.9
    assert (s["semantics"][~m] == 255).all()
    sky = s["depth"] < 0  # marked sky: no LiDAR point there, and the pixel's centre ray meets no surface
    assert sky.sum() > 500 and (s["depth"][sky] == -1.0).all() and np.isinf(s["depth_lab"][sky]).all()
    assert ((s["depth"] == 0) & np.isinf(s["depth_lab"])).sum() == 0


def test_normals_unit_and_facing_camera(sim):
    _, _, s = sim
    nrm = s["normals_lab"]  # (N, 3, h, w)
    K = s["label_K"]
    h, w = nrm.shape[2:]
    _, dirs = pixel_rays(torch.eye(4, dtype=torch.float64).expand(len(K), 4, 4), torch.from_numpy(K), (h, w))
    dirs = dirs.numpy().reshape(len(K), h, w, 3).transpose(0, 3, 1, 2)  # camera-frame rays
    norm = np.linalg.norm(nrm, axis=1)
    has = norm > 0
    assert has.mean() > 0.5
    np.testing.assert_allclose(norm[has], 1.0, atol=1e-5)
    assert ((nrm * dirs).sum(1)[has] < 0).all()
    assert (has == np.isfinite(s["depth_lab"])).all()  # dense wherever something was hit


def test_mask_camera_holds_every_visible_lidar_point(sim):
    _, grid, s = sim
    vis = s["point_visible"].any(0)
    vox = point_voxels(s["points"][vis], grid)
    assert (vox >= 0).sum() > 1000
    assert s["mask_camera"].reshape(-1)[vox[vox >= 0]].all()
    assert s["mask_lidar"].reshape(-1)[point_voxels(s["points"], grid)[point_voxels(s["points"], grid) >= 0]].all()
    # the points the generator calls visible agree with the rendered image depth
    rig, D = s["rig"], s["depth_img"]
    H, W = D.shape[1:]
    uv, valid, z = project_points(torch.from_numpy(s["points"]), torch.from_numpy(rig.cam2ego),
                                  torch.from_numpy(rig.cam2img), (H, W), return_depth=True)
    c, p = np.nonzero(s["point_visible"] & valid.numpy())
    px = np.clip(np.floor(uv.numpy()[c, p] + 0.5).astype(int), 0, [W - 1, H - 1])
    tol = 0.02 * z.numpy()[c, p] + 0.5 * _half_pixel_tolerance(D)[c, px[:, 1], px[:, 0]]
    assert (np.abs(D[c, px[:, 1], px[:, 0]] - z.numpy()[c, p]) <= tol).mean() > 0.95


def test_scenes_vary_and_cover_classes(data):
    ds = PreparedDataset(data / "clean", "train")
    seen = set()
    for i in range(len(ds)):
        seen |= set(np.unique(ds.raw(i)["occ"]).tolist())
    assert {4, 11, 13, 15, 17} <= seen
    a, b = ds.raw(0)["occ"], ds.raw(1)["occ"]
    assert (a != b).mean() > 0.05


def test_prepared_dataset_contract(data):
    root = data / "noisy"
    meta = read_meta(root)
    assert meta.name == "synthetic" and meta.class_names == OCC3D_CLASSES and meta.free_id == 17
    assert meta.grid_shape == (64, 64, 8) and meta.voxel_size == 0.8
    assert meta.extra["label_noise"] == 0.6 and meta.extra["train"] == 2
    ds = PreparedDataset(root, "train")
    assert ds.tokens == ["syn_train_000000", "syn_train_000001"]
    s = ds[0]
    expect = {
        "images": ((6, 3, 96, 176), torch.float32), "intrinsics": ((6, 3, 3), torch.float32),
        "cam2ego": ((6, 4, 4), torch.float32), "occ": ((64, 64, 8), torch.int64),
        "mask_camera": ((64, 64, 8), torch.bool), "mask_lidar": ((64, 64, 8), torch.bool),
        "depth": ((6, 48, 88), torch.float32), "semantics": ((6, 48, 88), torch.int64),
        "normals": ((6, 3, 48, 88), torch.float32), "label_intrinsics": ((6, 3, 3), torch.float32),
    }
    for k, (shape, dtype) in expect.items():
        assert tuple(s[k].shape) == shape and s[k].dtype == dtype, k
    assert s["token"] == "syn_train_000000"
    assert s["occ"].max() <= 17 and ((s["semantics"] <= 16) | (s["semantics"] == 255)).all()
    assert ((s["depth"] >= 0) | (s["depth"] == -1.0)).all() and (s["depth"] > 0).any() and (s["depth"] < 0).any()


def test_sample_cache_reads_each_sample_once_unless_augmented(data, monkeypatch):
    """``cache_mib``: a sample read again comes from memory, equal to the disk read; a random augmentation
    or a budget below one sample caches nothing."""
    import h3o.data.dataset as dataset_mod
    from h3o.data.transforms import Transform, TransformConfig

    reads = []
    real = dataset_mod.load_raw_sample
    monkeypatch.setattr(dataset_mod, "load_raw_sample", lambda root, token, *a, **k: reads.append(token) or real(root, token, *a, **k))
    root = data / "clean"
    plain = PreparedDataset(root, "train")[1]
    cached = PreparedDataset(root, "train", Transform(TransformConfig(), train=True), cache_mib=64)
    first, again = cached[1], cached[1]
    assert reads == ["syn_train_000001"] * 2 and again is not first  # one read for the plain set, one for the cache
    for k, v in plain.items():
        assert (torch.equal(v, again[k]) if isinstance(v, torch.Tensor) else v == again[k]), k
    reads.clear()
    flipped = PreparedDataset(root, "train", Transform(TransformConfig(flip_prob=0.5), train=True), cache_mib=64)
    flipped[0], flipped[0]
    assert len(reads) == 2 and not flipped.cache
    reads.clear()
    tight = PreparedDataset(root, "train", cache_mib=1)  # a sample is ~2 MiB
    tight[0], tight[0]
    assert len(reads) == 2 and not tight.cache


def test_file_labels_are_the_simulated_ones(data):
    s = simulate(CLEAN, "val", 0, grid_preset("cpu"))
    raw = PreparedDataset(data / "clean", "val").raw(0)
    np.testing.assert_array_equal(raw["occ"], s["semantics3d"])
    np.testing.assert_array_equal(raw["mask_camera"], s["mask_camera"])
    np.testing.assert_array_equal(raw["depth"], s["depth"])
    np.testing.assert_array_equal(raw["images"], s["images"])


def test_deterministic_byte_identical(data):
    a, b = files(data / "noisy"), files(data / "noisy_again")
    assert a.keys() == b.keys() and len(a) > 20
    assert [k for k in a if a[k] != b[k]] == []


def test_label_noise_only_touches_training_3d_labels(data):
    a, b = files(data / "noisy"), files(data / "clean")
    changed = {k for k in a if k in b and a[k] != b[k]}
    assert "meta.json" in changed
    assert {k for k in changed if k.startswith("samples/syn_train")} == {
        "samples/syn_train_000000/labels.npz", "samples/syn_train_000001/labels.npz",
        "samples/syn_train_000000/sample.json", "samples/syn_train_000001/sample.json"}  # class counts in extra
    assert not any(k.startswith("samples/syn_val") for k in changed)
    noisy = PreparedDataset(data / "noisy", "train").raw(0)
    clean = PreparedDataset(data / "clean", "train").raw(0)
    np.testing.assert_array_equal(noisy["mask_camera"], clean["mask_camera"])
    assert 0.02 < ((noisy["occ"] != clean["occ"]) & (clean["mask_camera"] > 0)).mean() < 0.5


def test_resume_completes_only_the_missing_sample(data, tmp_path):
    root = tmp_path / "ds"
    generate(CLEAN, root, progress=False)
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    original = files(root)
    victim = root / "samples" / "syn_train_000001"
    (victim / "sample.json").unlink()
    (victim / "labels.npz").write_bytes(b"half-written")
    generate(CLEAN, root, progress=False)
    assert files(root) == original
    for p, t in before.items():
        if p.parent != victim:
            assert p.stat().st_mtime_ns == t, p
    assert ensure_dataset(CLEAN, root) == root
    with pytest.raises(ValueError, match="seed.*label_noise|label_noise"):
        ensure_dataset(SyntheticConfig(train=2, val=1, seed=4, label_noise=0.5), root)


def test_cli_errors_name_the_argument(tmp_path, capsys):
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("keep me")
    cases = [
        (["--out", str(junk)], "out"),
        (["--out", str(tmp_path / "a"), "--image-size", "0", "176"], "image_size"),
        (["--out", str(tmp_path / "a"), "--grid", "huge"], "grid"),
        (["--out", str(tmp_path / "a"), "--label-noise", "1.5"], "label_noise"),
        (["--out", str(tmp_path / "a"), "--label-size", "200", "300"], "label_size"),
        (["--out", str(tmp_path / "a"), "--workers", "0"], "workers"),
    ]
    for argv, name in cases:
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert name in err and err.count("\n") == 0, (argv, err)
    assert (junk / "notes.txt").read_text() == "keep me" and len(list(junk.iterdir())) == 1
    assert not (tmp_path / "a").exists()
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert cli_main(["--out", str(locked / "ds")]) == 2
        assert "not writable" in capsys.readouterr().err


def test_cli_exit_code_and_incompatible_dataset(data, tmp_path):
    root = tmp_path / "ds"
    generate(CLEAN, root, progress=False)
    before = files(root)
    r = subprocess.run([sys.executable, "-m", "h3o.data.synthetic", "--out", str(root), "--train", "2", "--val", "1",
                        "--seed", "9"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "seed" in r.stderr and "out" in r.stderr
    assert files(root) == before


# ------------------------------------------------------------------ road frame <-> ego frame


def _ground(yaw: float, ego_y: float):
    from h3o.data.synthetic.scene import OTHER_FLAT, TERRAIN, Ground

    return Ground(yaw=yaw, ego_y=ego_y, half_width=7.0, lane_width=3.5, sidewalk=3.0, median=0.0, cross_x=np.nan,
                  cross_half=5.0, zebra_x=[], beyond=(TERRAIN, OTHER_FLAT), tint=np.full(3, 0.33))


def test_to_ego_inverts_to_road_known_answer():
    """yaw = 0.08, ego_y = 1.7: road (30, 8.5) is (30, 6.8) from the ego across the road, turned by +0.08:
    x = 30 cos 0.08 - 6.8 sin 0.08 = 29.360631, y = 30 sin 0.08 + 6.8 cos 0.08 = 9.175692; the ego's
    own road point (0, 1.7) is the ego origin. A box with road heading 0.3 has ego yaw 0.38."""
    from h3o.data.synthetic.scene import BOX, CAR, _Builder

    g = _ground(0.08, 1.7)
    b = _Builder(np.random.default_rng(0), g, 50.0)
    np.testing.assert_allclose(b.to_ego(30.0, 8.5), (29.360631270, 9.175692422), atol=1e-8)
    np.testing.assert_allclose(b.to_ego(0.0, 1.7), (0.0, 0.0), atol=1e-12)
    for p in [(30.0, 8.5), (-12.0, -3.0), (5.0, 20.0), (0.0, 1.7)]:
        np.testing.assert_allclose(g.to_road(*b.to_ego(*p)), p, atol=1e-9)
    b.box(30.0, 8.5, 0.0, 4.0, 2.0, 1.5, 0.3, CAR, 1, 0, (0.5, 0.5, 0.5))
    prims = b.p.arrays()
    assert prims["kind"].tolist() == [BOX] and prims["yaw"][0] == pytest.approx(0.38)
    # the box's front centre, 2 m ahead along its road heading, is 2 m ahead along its ego yaw
    front = np.array(b.to_ego(30.0 + 2 * np.cos(0.3), 8.5 + 2 * np.sin(0.3)))
    np.testing.assert_allclose(front, prims["centre"][0, :2] + 2 * np.array([np.cos(0.38), np.sin(0.38)]), atol=1e-9)


def vehicle_footprint_centres(prims: dict) -> np.ndarray:
    """(V, 2) ego-frame centre of each vehicle's footprint: the middle of the extreme box corners along
    and across its heading (a truck's cab and cargo together span [-L/2, L/2] about its centre)."""
    from h3o.data.synthetic.scene import BICYCLE, BOX, BUS, CAR, CONSTRUCTION, MOTORCYCLE, TRAILER, TRUCK

    vehicle = np.isin(prims["cls"], [CAR, TRUCK, BUS, CONSTRUCTION, TRAILER, MOTORCYCLE, BICYCLE])
    out = []
    for obj in np.unique(prims["obj"][vehicle]):
        sel = (prims["obj"] == obj) & (prims["kind"] == BOX)
        yaw = prims["yaw"][sel][0]
        u = np.array([np.cos(yaw), np.sin(yaw)])
        v = np.array([-u[1], u[0]])
        c, h = prims["centre"][sel, :2], prims["half"][sel, :2]
        along, across = c @ u, c @ v
        mid_u = ((along - h[:, 0]).min() + (along + h[:, 0]).max()) / 2
        mid_v = ((across - h[:, 1]).min() + (across + h[:, 1]).max()) / 2
        out.append(mid_u * u + mid_v * v)
    return np.array(out).reshape(-1, 2)


def test_vehicles_stand_on_driveable_ground():
    """In 20 scenes every vehicle's footprint centre is driveable ground by ``Ground.regions`` (vehicles
    are placed in lanes, at the kerb or on the crossing road; rotating positions the wrong way put ~14%
    of them off the road)."""
    from h3o.data.synthetic.scene import DRIVEABLE, sample_scene

    grid = grid_preset("cpu")
    extent = float(max(abs(x) for x in grid.range_min[:2] + grid.range_max[:2]))  # as sample.simulate
    n = 0
    for seed in range(20):
        scene = sample_scene(np.random.default_rng(seed), extent)
        centres = vehicle_footprint_centres(scene.prims)
        cls, _ = scene.ground.regions(centres[:, 0], centres[:, 1])
        assert (cls == DRIVEABLE).all(), (seed, centres[cls != DRIVEABLE])
        n += len(centres)
    assert n > 200
