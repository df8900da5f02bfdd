"""python -m h3o.evaluate --pred-dir P --gt-dir G: scoring, report, JSON and bad input."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from h3o.data.classes import OCC3D_CLASSES
from h3o.evaluate import main, score_samples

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
    assert res["miou"] == 100.0 and res["fscore"] == 100.0 and res["rayiou"] == 100.0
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
    assert js["fscore"] == 100.0  # occupancy is unchanged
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
