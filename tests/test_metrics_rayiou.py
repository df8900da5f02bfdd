"""RayIoU: the voxel traversal and the metric against independent numpy references."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from h3o.metrics import RayIoU, cast_rays, lidar_ray_directions
from h3o.metrics.rayiou import lidar_pitch_angles, rays_in_voxel_units

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "occ3d_sample" / "labels.npz"


def ref_first_hit(occ, o, d):
    """First occupied voxel along a ray from its sorted boundary crossings (not a DDA walk).

    All parameters t > 0 where the ray crosses a voxel plane are collected and sorted; the voxel of each
    interval is the one holding the interval's midpoint. Returns (exit depth, voxel, hit).
    """
    ts = [0.0]
    for a in range(3):
        if d[a] != 0:
            planes = np.arange(0, occ.shape[a] + 1)
            t = (planes - o[a]) / d[a]
            ts.extend(t[t > 0].tolist())
    ts = np.unique(ts)
    last = None
    for t0, t1 in zip(ts[:-1], ts[1:]):
        v = np.floor(o + d * (t0 + t1) / 2).astype(int)
        if np.any(v < 0) or np.any(v >= occ.shape):
            break
        last = (t1, tuple(v))
        if occ[tuple(v)]:
            return t1, tuple(v), True
    return last[0], last[1], False


def test_cast_rays_against_crossing_reference():
    rng = np.random.default_rng(0)
    occ = rng.random((12, 10, 6)) < 0.04
    n = 300
    o = rng.random((n, 3)) * np.array([12, 10, 6])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    depth, index, hit = cast_rays(torch.from_numpy(occ), torch.from_numpy(o), torch.from_numpy(d))
    assert 50 < int(hit.sum()) < n - 50
    for i in range(n):
        t, v, h = ref_first_hit(occ, o[i], d[i])
        assert bool(hit[i]) == h and tuple(index[i].tolist()) == v, i
        assert depth[i].item() == pytest.approx(t, abs=1e-9)


def test_cast_rays_known_answers():
    occ = torch.zeros(10, 3, 3, dtype=torch.bool)
    occ[5] = True
    o = torch.tensor([[0.5, 1.5, 1.5], [0.5, 1.5, 1.5], [5.5, 1.5, 1.5]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]], dtype=torch.float64)
    depth, index, hit = cast_rays(occ, o, d)
    assert depth.tolist() == [5.5, 0.5, 0.5]  # leaves the wall voxel at x = 6; -x leaves the grid at 0
    assert hit.tolist() == [True, False, True] and index.tolist() == [[5, 1, 1], [0, 1, 1], [5, 1, 1]]
    with pytest.raises(ValueError, match="inside the grid"):
        cast_rays(occ, torch.tensor([[10.5, 1.0, 1.0]], dtype=torch.float64), d[:1])


def test_ray_pattern():
    pitches = lidar_pitch_angles()
    assert len(pitches) == 39 and pitches[0] == pytest.approx(-math.pi / 4)
    assert pitches[-2] < 0.21 <= pitches[-1]
    dirs = lidar_ray_directions()
    assert dirs.shape == (39 * 360, 3)
    torch.testing.assert_close(dirs.norm(dim=1), torch.ones(len(dirs)))
    assert lidar_ray_directions(36).shape == (39 * 36, 3)


def test_rayiou_hand_computed():
    # grid of 1 m voxels, classes 0, 1 and free = 2; rays along +x and -x from (2.5, 1.5, 1.5)
    gt = torch.full((10, 3, 3), 2)
    gt[5] = 1
    pred = torch.full((10, 3, 3), 2)
    pred[7] = 1
    pred[0, 1, 1] = 0  # hit by the -x ray, whose GT is free: that ray is not evaluated
    dirs = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]])
    m = RayIoU(num_classes=3, free_id=2, voxel_size=1.0, range_min=(0, 0, 0), origin=(2.5, 1.5, 1.5), ray_directions=dirs)
    m.update(pred[None], gt[None])
    out = m.compute()
    # depth 3.5 vs 5.5: error 2 m is a TP only below 4 m (strict); class 0 has no evaluated ray -> NaN
    assert out["rayiou_at"].tolist() == [0.0, 0.0, 1.0]
    assert out["rayiou"].item() == pytest.approx(1 / 3)
    assert np.isnan(out["per_class"][:, 0]).all()
    assert out["gt_count"].tolist() == [0, 1, 0] and out["pred_count"].tolist() == [0, 1, 0]


def ref_rayiou(preds, gts, origins, dirs, rmin, vs, C, free, thresholds=(1, 2, 4)):
    """SparseOcc's calc_rayiou with per-ray loops over the crossing-reference traversal."""
    gt_cnt, pr_cnt, tp = np.zeros(C), np.zeros(C), np.zeros((len(thresholds), C))
    for p, g, org in zip(preds, gts, origins):
        o, d = rays_in_voxel_units(torch.as_tensor(org, dtype=torch.float64), dirs, rmin, vs)
        for oi, di in zip(o.numpy(), d.numpy()):
            tg, vg, hg = ref_first_hit(g != free, oi, di)
            tp_, vp, hp = ref_first_hit(p != free, oi, di)
            cg = g[vg] if hg else free
            cp = p[vp] if hp else free
            if cg == free:
                continue
            gt_cnt[cg] += 1
            pr_cnt[cp] += 1
            for k, thr in enumerate(thresholds):
                if cg == cp and abs(tg - tp_) * vs < thr:
                    tp[k, cg] += 1
    iou = tp / (gt_cnt + pr_cnt - tp)
    iou = np.delete(iou, free, axis=1)
    return np.nanmean(iou), gt_cnt, pr_cnt, tp


def test_rayiou_random_against_reference():
    rng = np.random.default_rng(1)
    shape, C, free, vs, rmin = (14, 12, 5), 4, 3, 0.5, (-3.5, -3.0, -1.0)
    preds, gts, origins = [], [], []
    for _ in range(2):
        g = np.where(rng.random(shape) < 0.08, rng.integers(0, 3, shape), free)
        g[:, :, 0] = 2  # a ground layer
        p = g.copy()
        flip = rng.random(shape) < 0.3
        p[flip] = np.where(rng.random(shape) < 0.1, rng.integers(0, 3, shape), free)[flip]
        p = np.roll(p, 1, axis=0) if rng.random() < 0.5 else p
        preds.append(p)
        gts.append(g)
        origins.append(rng.uniform([-1, -1, 0.5], [1, 1, 1.0], size=(2, 3)))
    dirs = lidar_ray_directions(24)
    m = RayIoU(num_classes=C, free_id=free, voxel_size=vs, range_min=rmin, ray_directions=dirs)
    for p, g, org in zip(preds, gts, origins):
        m.update(torch.from_numpy(p)[None], torch.from_numpy(g)[None], [torch.from_numpy(org)])
    out = m.compute()
    ref, gt_cnt, pr_cnt, tp = ref_rayiou(preds, gts, origins, dirs, rmin, vs, C, free)
    assert out["gt_count"].tolist() == gt_cnt.tolist()
    assert out["pred_count"].tolist() == pr_cnt.tolist()
    assert out["tp_count"].tolist() == tp.tolist()
    assert 0.05 < ref < 0.95
    assert out["rayiou"].item() == pytest.approx(ref, abs=1e-12)


def test_rayiou_real_fixture():
    g = torch.from_numpy(np.load(FIXTURE)["semantics"]).long()
    m = RayIoU()
    m.update(g[None], g[None])
    out = m.compute()
    assert out["rayiou"].item() == 1.0 and out["gt_count"].sum() > 10000
    m.reset()
    m.update(torch.full_like(g, 17)[None], g[None])  # empty prediction
    assert m.compute()["rayiou"].item() == 0.0
    with pytest.raises(ValueError, match="labels must be in"):
        m.update(torch.full_like(g, 18)[None], g[None])


# ------------------------------------------------------------------ origins from nuScenes ego poses

YAW90 = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]  # [w, x, y, z]


def write_tables(root, scenes, version="v1.0-test"):
    """Minimal nuScenes tables: ``scenes`` = {name: [(sample_token, ego_translation, ego_rotation), ...]}
    in time order; one LIDAR_TOP at (1, 0, 2) in the ego frame (identity rotation), one keyframe
    sample_data per sample. Returns the table folder."""
    import json

    tdir = root / version
    tdir.mkdir(parents=True)
    tab = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")}
    tab["sensor"].append({"token": "sen_lidar", "channel": "LIDAR_TOP", "modality": "lidar"})
    tab["calibrated_sensor"].append(
        {"token": "cal_lidar", "sensor_token": "sen_lidar", "translation": [1.0, 0.0, 2.0], "rotation": [1.0, 0, 0, 0]}
    )
    for name, frames in scenes.items():
        toks = [f[0] for f in frames]
        tab["scene"].append({"token": f"sc_{name}", "name": name, "first_sample_token": toks[0], "nbr_samples": len(toks)})
        for i, (tok, t, q) in enumerate(frames):
            tab["sample"].append({"token": tok, "scene_token": f"sc_{name}", "timestamp": i,
                                  "prev": toks[i - 1] if i else "", "next": toks[i + 1] if i + 1 < len(toks) else ""})
            tab["ego_pose"].append({"token": f"ep_{tok}", "translation": list(t), "rotation": list(q), "timestamp": i})
            tab["sample_data"].append({"token": f"sd_{tok}", "sample_token": tok, "ego_pose_token": f"ep_{tok}",
                                       "calibrated_sensor_token": "cal_lidar", "is_key_frame": True,
                                       "filename": f"samples/LIDAR_TOP/{tok}.pcd.bin"})
    for k, v in tab.items():
        (tdir / f"{k}.json").write_text(json.dumps(v))
    return tdir


def hand_scene(tmp_path):
    """Three keyframes: s0 at (100, 200, 0), s1 at (110, 200, 0) turned 90 degrees left, s2 at (150, 200, 0).
    In s1's ego frame the LiDARs are at s0: R^T (101 - 110, 0, 2) = (0, 9, 2); s1: (1, 0, 2);
    s2: R^T (41, 0, 2) = (0, -41, 2), outside |y| < 39, dropped."""
    I = [1.0, 0.0, 0.0, 0.0]
    write_tables(tmp_path / "nusc", {"scene-1": [("s0", (100, 200, 0), I), ("s1", (110, 200, 0), YAW90),
                                                 ("s2", (150, 200, 0), I)]})
    return tmp_path / "nusc"


def test_keyframe_origins_hand_scene(tmp_path):
    from h3o.data.nuscenes.poses import KeyframeOrigins

    origins = KeyframeOrigins.from_root(hand_scene(tmp_path))
    np.testing.assert_allclose(origins("s1"), [[0, 9, 2], [1, 0, 2]], atol=1e-5)
    # from s0 (identity rotation): s1's LiDAR is at (110, 200, 0) + R (1, 0, 2) = (110, 201, 2) in the
    # world, so (10, 1, 2); s2's at (151, 200, 2), so (51, 0, 2), dropped
    np.testing.assert_allclose(origins("s0"), [[1, 0, 2], [10, 1, 2]], atol=1e-5)
    with pytest.raises(ValueError, match="nope"):
        origins("nope")


def test_keyframe_origins_keep_eight_of_twelve(tmp_path):
    from h3o.data.nuscenes.poses import KeyframeOrigins

    I = [1.0, 0.0, 0.0, 0.0]
    write_tables(tmp_path / "n", {"long": [(f"k{i}", (float(i), 0.0, 0.0), I) for i in range(12)]})
    got = KeyframeOrigins.from_root(tmp_path / "n")("k0")
    # round(linspace(0, 11, 8)) = 0, 2, 3, 5, 6, 8, 9, 11; frame i's LiDAR is at (i + 1, 0, 2)
    np.testing.assert_allclose(got[:, 0], [1, 3, 4, 6, 7, 9, 10, 12], atol=1e-5)


def wall_grids():
    """GT: a wall at x in [10, 10.4) m for y in [8, 10) m and a wall at x in [20, 20.4) m everywhere (class
    15); prediction: only the far wall."""
    gt = np.full((200, 200, 16), 17, np.uint8)
    gt[150] = 15
    gt[125, 120:125] = 15
    pred = gt.copy()
    pred[125] = 17
    return gt, pred


def test_rayiou_from_keyframe_origins_known_depths(tmp_path):
    """One ray along +x from each origin of s1: from (0, 9, 2) the GT ray leaves the near wall at 10.4 m and
    the predicted one the far wall at 20.4 m (error 10 m, no TP); from (1, 0, 2) both leave the far wall at
    19.4 m (TP). So gt = pred = 2 rays, tp = 1, IoU = 1/3 at every threshold; one origin would give 1."""
    from h3o.data.nuscenes.poses import KeyframeOrigins
    from h3o.metrics.rayiou import ray_classes_and_depths

    origins = torch.from_numpy(KeyframeOrigins.from_root(hand_scene(tmp_path))("s1"))
    gt, pred = wall_grids()
    x = torch.tensor([[1.0, 0.0, 0.0]])
    o, d = rays_in_voxel_units(origins, x, (-40.0, -40.0, -1.0), 0.4)
    cls, depth = ray_classes_and_depths(torch.from_numpy(gt).long(), o, d, 17, 0.4)
    assert cls.tolist() == [15, 15] and depth.numpy() == pytest.approx([10.4, 19.4], abs=1e-4)
    _, depth = ray_classes_and_depths(torch.from_numpy(pred).long(), o, d, 17, 0.4)
    assert depth.numpy() == pytest.approx([20.4, 19.4], abs=1e-4)
    m = RayIoU(ray_directions=x)
    m.update(torch.from_numpy(pred)[None].long(), torch.from_numpy(gt)[None].long(), [origins])
    out = m.compute()
    assert out["gt_count"][15] == 2 and out["pred_count"][15] == 2 and out["tp_count"][:, 15].tolist() == [1, 1, 1]
    assert out["rayiou"].item() == pytest.approx(1 / 3) and m.origins_used() == "given"
    one = RayIoU(ray_directions=x)
    one.update(torch.from_numpy(pred)[None].long(), torch.from_numpy(gt)[None].long())
    assert one.compute()["rayiou"].item() == 1.0 and one.origins_used() == "one_origin"


def test_evaluate_cli_nusc_root_origins(tmp_path, capsys):
    """--nusc-root: the CLI casts from the keyframe origins (same numbers as the metric given them) and says
    so in the report and the JSON; without it the one-origin variant is named."""
    import json

    from h3o.data.nuscenes.poses import KeyframeOrigins
    from h3o.evaluate import main

    nusc = hand_scene(tmp_path)
    gt, pred = wall_grids()
    d = tmp_path / "gts" / "scene-1" / "s1"
    d.mkdir(parents=True)
    np.savez_compressed(d / "labels.npz", semantics=gt, mask_lidar=np.ones_like(gt), mask_camera=np.ones_like(gt))
    (tmp_path / "pred").mkdir()
    np.savez_compressed(tmp_path / "pred" / "s1.npz", semantics=pred)
    base = ["--pred-dir", str(tmp_path / "pred"), "--gt-dir", str(tmp_path / "gts")]
    res = main(base + ["--nusc-root", str(nusc), "--json", str(tmp_path / "a.json")])
    text = capsys.readouterr().out
    m = RayIoU()
    m.update(torch.from_numpy(pred)[None].long(), torch.from_numpy(gt)[None].long(),
             [torch.from_numpy(KeyframeOrigins.from_root(nusc)("s1"))])
    assert res["rayiou"] == pytest.approx(100 * m.compute()["rayiou"].item(), abs=1e-9)
    assert json.loads((tmp_path / "a.json").read_text())["rayiou_origins"] == "sparseocc_keyframes"
    assert "SparseOcc's origins" in text
    res1 = main(base + ["--json", str(tmp_path / "b.json")])
    text = capsys.readouterr().out
    assert json.loads((tmp_path / "b.json").read_text())["rayiou_origins"] == "one_origin"
    assert "one-origin variant" in text and res1["rayiou"] != res["rayiou"]
    # a token missing from the tables is named
    (tmp_path / "pred" / "s1.npz").rename(tmp_path / "pred" / "zz.npz")
    (tmp_path / "gts" / "scene-1" / "s1").rename(tmp_path / "gts" / "scene-1" / "zz")
    with pytest.raises(SystemExit):
        main(base + ["--nusc-root", str(nusc)])
    assert "zz" in capsys.readouterr().err


# ------------------------------------------------------------------ 255 = unknown GT voxels


def test_rayiou_unknown_gt_voxels_hand_computed():
    """1 m voxels, classes 0, 1 and free = 2, rays +x, -x, +y, -y from (4.5, 1.5, 1.5).

    +x: GT unknown (255) at x = 6 before a class-1 voxel at x = 8: the ray stops at the unknown voxel and is
    not evaluated (if 255 were free, GT would be class 1 and the prediction's class 0 at x = 6 a miss).
    +y: GT unknown at (4, 2, 1): not evaluated. -x: GT and prediction class 0 at x = 1, depth 3.5 (TP).
    -y: GT and prediction class 1 at (4, 0, 1), depth 1.5 (TP). So gt = pred = tp = [1, 1, 0]."""
    gt = torch.full((10, 3, 3), 2)
    gt[6, 1, 1], gt[8, 1, 1], gt[1, 1, 1], gt[4, 2, 1], gt[4, 0, 1] = 255, 1, 0, 255, 1
    pred = torch.full((10, 3, 3), 2)
    pred[6, 1, 1], pred[8, 1, 1], pred[1, 1, 1], pred[4, 2, 1], pred[4, 0, 1] = 0, 1, 0, 0, 1
    dirs = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    m = RayIoU(num_classes=3, free_id=2, voxel_size=1.0, range_min=(0, 0, 0), origin=(4.5, 1.5, 1.5), ray_directions=dirs)
    m.update(pred[None], gt[None])
    out = m.compute()
    assert out["gt_count"].tolist() == [1, 1, 0] and out["pred_count"].tolist() == [1, 1, 0]
    assert out["tp_count"].tolist() == [[1, 1, 0]] * 3 and out["rayiou"].item() == 1.0
    with pytest.raises(ValueError, match="pred labels must be in"):
        m.update(gt[None], gt[None])  # 255 is unknown only in the GT
    bad = gt.clone()
    bad[0, 0, 0] = 7
    with pytest.raises(ValueError, match="target labels must be in"):
        m.update(pred[None], bad[None])


def test_rayiou_unknown_gt_random_against_reference():
    """Random grids with 3% unknown GT voxels against the per-ray reference, which skips a ray whose first
    non-free GT voxel is 255."""
    rng = np.random.default_rng(2)
    shape, C, free, vs, rmin = (14, 12, 5), 4, 3, 0.5, (-3.5, -3.0, -1.0)
    g = np.where(rng.random(shape) < 0.08, rng.integers(0, 3, shape), free)
    g[:, :, 0] = 2
    g[rng.random(shape) < 0.03] = 255
    p = np.where(g == 255, rng.integers(0, C, shape), g)
    p[rng.random(shape) < 0.2] = free
    org = rng.uniform([-1, -1, 0.5], [1, 1, 1.0], size=(2, 3))
    assert not (g[tuple(np.floor((org - rmin) / vs).astype(int).T)] == 255).any()  # origins in known voxels
    dirs = lidar_ray_directions(24)
    m = RayIoU(num_classes=C, free_id=free, voxel_size=vs, range_min=rmin, ray_directions=dirs)
    m.update(torch.from_numpy(p)[None], torch.from_numpy(g)[None], [torch.from_numpy(org)])
    out = m.compute()
    gt_cnt, pr_cnt, tp = np.zeros(C), np.zeros(C), np.zeros((3, C))
    skipped = 0
    o, d = rays_in_voxel_units(torch.from_numpy(org), dirs, rmin, vs)
    for oi, di in zip(o.numpy(), d.numpy()):
        tg, vg, hg = ref_first_hit(g != free, oi, di)
        tp_, vp, hp = ref_first_hit(p != free, oi, di)
        cg = g[vg] if hg else free
        cp = p[vp] if hp else free
        skipped += cg == 255
        if cg in (free, 255):
            continue
        gt_cnt[cg] += 1
        pr_cnt[cp] += 1
        for k, thr in enumerate((1, 2, 4)):
            tp[k, cg] += cg == cp and abs(tg - tp_) * vs < thr
    assert skipped > 20
    assert out["gt_count"].tolist() == gt_cnt.tolist() and out["pred_count"].tolist() == pr_cnt.tolist()
    assert out["tp_count"].tolist() == tp.tolist()


def test_semantickitti_origin_is_the_velodyne():
    """SemanticKITTI's grid is in the velodyne frame: its RayIoU origin is (0, 0, 0) m, voxel (0, 128, 10.0)
    of the 0.2 m grid from (0, -25.6, -2); a +x ray to a wall at voxel x = 50 leaves it at 10.2 m."""
    from h3o.data.classes import OCC3D_CLASSES, SEMANTICKITTI_CLASSES
    from h3o.data.semantickitti import GRID_SHAPE, RANGE_MIN, VOXEL
    from h3o.metrics.rayiou import DEFAULT_LIDAR_ORIGIN, lidar_origin, ray_classes_and_depths

    assert lidar_origin(SEMANTICKITTI_CLASSES) == (0.0, 0.0, 0.0)
    assert lidar_origin(OCC3D_CLASSES) == DEFAULT_LIDAR_ORIGIN
    o, d = rays_in_voxel_units(torch.tensor([lidar_origin(SEMANTICKITTI_CLASSES)]), torch.tensor([[1.0, 0, 0]]), RANGE_MIN, VOXEL)
    assert o.tolist() == [[0.0, 128.0, 10.0]]
    gt = torch.zeros(GRID_SHAPE, dtype=torch.long)
    gt[50] = 13
    cls, depth = ray_classes_and_depths(gt, o, d, 0, VOXEL)
    assert cls.tolist() == [13] and depth.item() == pytest.approx(10.2, abs=1e-5)
