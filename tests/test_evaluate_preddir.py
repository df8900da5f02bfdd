"""python -m h3o.evaluate --pred-dir P --gt-dir G: scoring, report, JSON and bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from h3o.data.classes import OCC3D_CLASSES
from h3o.evaluate import main
from h3o.metrics.saved import score_samples

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "occ3d_sample" / "labels.npz"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def dirs(tmp_path):
    """GT for two tokens (the real fixture and a copy with vegetation made manmade), perfect predictions."""
    gt_dir, pred_dir = tmp_path / "gts", tmp_path / "pred"
    pred_dir.mkdir()
    z = np.load(FIXTURE)
    for scene, tok in (("scene-0001", "tokA"), ("scene-0002", "tokB")):
        d = gt_dir / scene / tok
        d.mkdir(parents=True)
        shutil.copy(FIXTURE, d / "labels.npz")
    np.savez_compressed(pred_dir / "tokA.npz", semantics=z["semantics"])
    np.savez_compressed(pred_dir / "tokB.npz", arr_0=z["semantics"])
    return pred_dir, gt_dir, z


def run_main(args, capsys):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value, capsys.readouterr().err


def test_fixture_against_itself_report_and_json(dirs, tmp_path, capsys):
    pred_dir, gt_dir, z = dirs
    out = tmp_path / "res" / "metrics.json"
    res = main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--json", str(out)])
    text = capsys.readouterr().out
    assert res["miou"] == 100.0 and res["fscore"] == pytest.approx(100.0, abs=1e-5) and res["rayiou"] == 100.0
    assert "driveable_surface" in text and "100.00" in text and "RayIoU" in text and "free" not in text
    js = json.loads(out.read_text())
    assert {"miou", "per_class_iou", "precision", "recall", "fscore", "rayiou", "num_samples"} <= js.keys()
    assert js["num_samples"] == 2 and js["miou"] == 100.0 and js["recall"] == 100.0
    assert len(js["per_class_iou"]) == 17 and js["per_class_iou"]["pedestrian"] is None  # absent class
    assert js["per_class_iou"]["car"] == 100.0


def test_imperfect_prediction_matches_score_samples_and_percent(dirs, tmp_path, capsys):
    pred_dir, gt_dir, z = dirs
    sem = z["semantics"].copy()
    sem[sem == 16] = 15  # vegetation -> manmade
    np.savez_compressed(pred_dir / "tokB.npz", arr_0=sem)
    out = tmp_path / "m.json"
    main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--json", str(out), "--no-rayiou"])
    js = json.loads(out.read_text())
    assert "rayiou" not in js
    mask = z["mask_camera"].astype(bool)
    veg, man = np.sum((z["semantics"] == 16) & mask), np.sum((z["semantics"] == 15) & mask)
    # over both samples: vegetation TP veg, FN veg; manmade TP 2*man, FP veg
    assert js["per_class_iou"]["vegetation"] == pytest.approx(100 * veg / (2 * veg))
    assert js["per_class_iou"]["manmade"] == pytest.approx(100 * 2 * man / (2 * man + veg))
    assert js["fscore"] == pytest.approx(100.0, abs=1e-5)  # occupancy is unchanged
    samples = [
        {"token": "a", "pred": z["semantics"], "gt": z["semantics"], "mask_camera": mask},
        {"token": "b", "pred": sem, "gt": z["semantics"], "mask_camera": mask},
    ]
    direct = score_samples(
        samples, class_names=OCC3D_CLASSES, free_id=17, voxel_size=0.4, range_min=(-40, -40, -1), compute_rayiou=False
    )
    assert direct["miou"] == pytest.approx(js["miou"])


def test_limit_and_baseline(dirs, capsys):
    pred_dir, gt_dir, _ = dirs
    (pred_dir / "tokB.npz").unlink()
    # without --limit a GT token with no prediction is an error; with it only the first N are scored
    err, msg = run_main(["--pred-dir", pred_dir, "--gt-dir", gt_dir], capsys)
    assert "tokB" in msg and "no prediction" in msg
    res = main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--limit", "1", "--no-rayiou",
                "--baseline-gt-dir", str(gt_dir)])
    assert res["num_samples"] == 1 and 0 < res["baseline"]["miou"] < 100
    assert "baseline" in capsys.readouterr().out


@pytest.mark.parametrize(
    "case, expect",
    [
        ("wrong_shape", "tokA.npz"),
        ("float_dtype", "tokA.npz"),
        ("corrupt", "tokA.npz"),
        ("no_key", "tokA.npz"),
        ("unknown_token", "tokZ"),
        ("missing_folder", "nowhere"),
        ("bad_values", "tokA.npz"),
    ],
)
def test_bad_input_names_file_or_token(dirs, capsys, case, expect):
    pred_dir, gt_dir, z = dirs
    sem = z["semantics"]
    target = pred_dir / "tokA.npz"
    args = ["--pred-dir", pred_dir, "--gt-dir", gt_dir, "--no-rayiou"]
    if case == "wrong_shape":
        np.savez_compressed(target, semantics=sem[:, :, :8])
    elif case == "float_dtype":
        np.savez_compressed(target, semantics=sem.astype(np.float32))
    elif case == "corrupt":
        target.write_bytes(b"not a zip file")
    elif case == "no_key":
        np.savez_compressed(target, pred=sem)
    elif case == "unknown_token":
        np.savez_compressed(pred_dir / "tokZ.npz", semantics=sem)
    elif case == "missing_folder":
        args[1] = pred_dir / "nowhere"
    elif case == "bad_values":
        np.savez_compressed(target, semantics=np.full_like(sem, 40))
    err, msg = run_main(args, capsys)
    assert err.code == 2 and expect in msg, msg


def test_conf_ckpt_mode_names_a_missing_config(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--conf", "conf/x.yaml", "--ckpt", "x.ckpt"])
    assert e.value.code == 2 and "conf/x.yaml" in capsys.readouterr().err


def test_conf_ckpt_mode_needs_both(capsys):
    with pytest.raises(SystemExit):
        main(["--ckpt", "x.ckpt"])
    assert "--conf" in capsys.readouterr().err


def test_module_entry_point(dirs, tmp_path):
    pred_dir, gt_dir, _ = dirs
    out = tmp_path / "cli.json"
    r = subprocess.run(
        [sys.executable, "-m", "h3o.evaluate", "--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir),
         "--json", str(out), "--no-rayiou", "--limit", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "mIoU" in r.stdout and json.loads(out.read_text())["miou"] == 100.0


def official_fscore_reference(pred, gt, mask, vs=0.4, rmin=(-40.0, -40.0, -1.0), thr=0.4):
    """P, R, F of one sample from the official Occ3D definition, written without a k-d tree: outside
    mask_camera both grids become void (255); occupied = not free (17) and not void; centres in float64
    ``i * vs + vs / 2 + rmin``; a point matches when some point of the other set lies strictly closer than
    0.4 m. Only the 27 index neighbours can be that close, so each direction checks those."""

    def occ(lab):
        return (np.where(mask, lab, 255) != 17) & (np.where(mask, lab, 255) != 255)

    def matched(src, dst):
        hit = np.zeros(src.shape, bool)
        i = np.argwhere(src)
        c = [i[:, a] * vs + vs / 2 + rmin[a] for a in range(3)]
        for off in np.ndindex(3, 3, 3):
            j = i + np.array(off) - 1
            ok = ((j >= 0) & (j < np.array(src.shape))).all(1)
            ok[ok] = dst[tuple(j[ok].T)]
            cj = [j[:, a] * vs + vs / 2 + rmin[a] for a in range(3)]
            d = np.sqrt((c[0] - cj[0]) ** 2 + (c[1] - cj[1]) ** 2 + (c[2] - cj[2]) ** 2)
            hit[tuple(i[ok & (d < thr)].T)] = True
        return hit[src].mean()

    p_occ, g_occ = occ(pred), occ(gt)
    if not p_occ.any():
        return 0.0, 0.0, 0.0
    p, r = matched(p_occ, g_occ), matched(g_occ, p_occ)
    return p, r, 2.0 / (1.0 / (p + 1e-8) + 1.0 / (r + 1e-8))


def test_official_fscore_on_real_gt_with_perturbed_predictions(tmp_path, capsys):
    """The real Occ3D GT scored through the CLI against perturbed predictions: shifted by one voxel along
    x, y or z, with voxels dropped and added. Equal to the official definition to 0.01 points."""
    z = np.load(FIXTURE)
    gt, mask = z["semantics"], z["mask_camera"].astype(bool)
    rng = np.random.default_rng(3)
    preds = []
    for axis, shift in ((0, 1), (1, -1), (2, 1)):
        p = np.roll(gt, shift, axis=axis)
        p = np.where(rng.random(gt.shape) < 0.1, 17, p)  # drop 10 %
        p = np.where((p == 17) & (rng.random(gt.shape) < 0.01), 11, p)  # add 1 % of the free voxels
        preds.append(p.astype(np.uint8))
    preds.append(gt.copy())
    gt_dir, pred_dir = tmp_path / "gts", tmp_path / "pred"
    pred_dir.mkdir()
    for n, p in enumerate(preds):
        d = gt_dir / "scene-0001" / f"tok{n}"
        d.mkdir(parents=True)
        shutil.copy(FIXTURE, d / "labels.npz")
        np.savez_compressed(pred_dir / f"tok{n}.npz", semantics=p)
    res = main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--no-rayiou"])
    ref = np.array([official_fscore_reference(p, gt, mask) for p in preds]).mean(0) * 100
    assert abs(res["precision"] - ref[0]) < 0.01 and abs(res["recall"] - ref[1]) < 0.01
    assert abs(res["fscore"] - ref[2]) < 0.01
    assert 50 < ref[2] < 99  # a real test: neither trivial nor perfect
    # the float centres matter here: counting identical voxels only would score far lower
    exact = np.mean([2 * np.sum(occ_and(p, gt, mask)) / (np.sum(occ_and(p, p, mask)) + np.sum(occ_and(gt, gt, mask)))
                     for p in preds]) * 100
    assert ref[2] - exact > 5


def occ_and(a, b, mask):
    return (a != 17) & (b != 17) & mask


def test_saved_predictions_cast_rayiou_from_the_benchmarks_lidar(monkeypatch):
    """score_samples casts RayIoU from the LiDAR of the benchmark its classes name, as validation does:
    SemanticKITTI's velodyne at the grid origin, nuScenes' LIDAR_TOP otherwise."""
    from h3o.data.classes import OCC3D_CLASSES, SEMANTICKITTI_CLASSES
    from h3o.metrics import saved
    from h3o.metrics.rayiou import DEFAULT_LIDAR_ORIGIN, SEMANTICKITTI_LIDAR_ORIGIN

    built = []
    original = saved.OccupancySuite

    def spy(*a, **k):
        built.append(original(*a, **k))
        return built[-1]

    monkeypatch.setattr(saved, "OccupancySuite", spy)
    gt = np.zeros((16, 16, 8), np.int64)  # 0.4 m voxels from (-3.2, -3.2, -1.0): both origins inside
    gt[2:6, 2:6, 0] = 1
    for names, free_id, origin in [(SEMANTICKITTI_CLASSES, 0, SEMANTICKITTI_LIDAR_ORIGIN), (OCC3D_CLASSES, 17, DEFAULT_LIDAR_ORIGIN)]:
        g = np.where(gt == 1, 1, free_id)
        saved.score_samples([{"pred": g, "gt": g, "mask_camera": None, "token": "t"}], class_names=names, free_id=free_id,
                            voxel_size=0.4, range_min=(-3.2, -3.2, -1.0))
        assert built[-1].rayiou.default_origins.tolist() == [list(map(float, origin))]
