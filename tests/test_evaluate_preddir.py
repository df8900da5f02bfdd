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
    """GT for two tokens of validation scenes (the real fixture twice), perfect predictions."""
    gt_dir, pred_dir = tmp_path / "gts", tmp_path / "pred"
    pred_dir.mkdir()
    z = np.load(FIXTURE)
    for scene, tok in (("scene-0003", "tokA"), ("scene-0012", "tokB")):  # nuScenes val scenes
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


def test_limit_and_baseline(dirs, tmp_path, capsys):
    pred_dir, gt_dir, _ = dirs
    (pred_dir / "tokB.npz").unlink()
    # without --limit a GT token with no prediction is an error; with it only the first N are scored
    err, msg = run_main(["--pred-dir", pred_dir, "--gt-dir", gt_dir], capsys)
    assert "tokB" in msg and "no prediction" in msg
    train = tmp_path / "train_gts" / "scene-0001" / "tokT"  # the baseline is fitted on a training scene
    train.mkdir(parents=True)
    shutil.copy(FIXTURE, train / "labels.npz")
    res = main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--limit", "1", "--no-rayiou",
                "--baseline-gt-dir", str(tmp_path / "train_gts")])
    assert res["num_samples"] == 1 and 0 < res["baseline"]["miou"] < 100
    assert "baseline" in capsys.readouterr().out
    # a folder of validation scenes has no training sample to fit it on
    err, msg = run_main(["--pred-dir", pred_dir, "--gt-dir", gt_dir, "--limit", "1", "--baseline-gt-dir", gt_dir], capsys)
    assert err.code == 2 and "holds no training sample" in msg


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


def test_conf_ckpt_mode_refuses_the_saved_predictions_ray_origins(capsys):
    """--nusc-root gives saved predictions' RayIoU origins; the checkpoint mode would ignore it silently."""
    with pytest.raises(SystemExit) as e:
        main(["--conf", "conf/synthetic.yaml", "--ckpt", "x.ckpt", "--nusc-root", "/nowhere"])
    assert e.value.code == 2 and "--nusc-root" in capsys.readouterr().err


def test_one_origin_rayiou_of_an_occ3d_folder_names_the_option_for_published_origins(dirs, capsys):
    pred_dir, gt_dir, _ = dirs
    main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir)])
    assert "RayIoU from one origin per sample; --nusc-root R" in capsys.readouterr().err
    main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--no-rayiou"])
    assert "--nusc-root" not in capsys.readouterr().err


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
        d = gt_dir / "scene-0003" / f"tok{n}"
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


@pytest.mark.parametrize("kitti", [False, True], ids=["occ3d", "semantickitti"])
def test_saved_predictions_are_scored_by_validations_suite(kitti):
    """score_samples builds the suite that validation builds: RayIoU cast from the benchmark's LiDAR
    (SemanticKITTI's velodyne at the grid origin, nuScenes' LIDAR_TOP otherwise) and, for SemanticKITTI-style
    labels, the SSC scores."""
    from test_model import tiny_model_cfg

    from h3o.data.classes import SEMANTICKITTI_CLASSES
    from h3o.lit.module import H3OModule, OptimConfig
    from h3o.metrics.rayiou import DEFAULT_LIDAR_ORIGIN, SEMANTICKITTI_LIDAR_ORIGIN
    from h3o.metrics.suite import evaluation_suite

    names, free_id, origin = (SEMANTICKITTI_CLASSES, 0, SEMANTICKITTI_LIDAR_ORIGIN) if kitti else (OCC3D_CLASSES, 17, DEFAULT_LIDAR_ORIGIN)
    cfg = tiny_model_cfg([])
    cfg.num_classes = len(names)
    module = H3OModule(cfg, OptimConfig(), free_id=free_id, class_names=names)
    module.enable_full_eval()
    ours = evaluation_suite(names, free_id, cfg.grid.voxel_size, cfg.grid.range_min)
    theirs = module.val_scores
    assert ours.rayiou.default_origins.tolist() == theirs.rayiou.default_origins.tolist() == [list(map(float, origin))]
    assert (ours.ssc is None) == (theirs.ssc is None) == (not kitti)
    g = np.full((16, 16, 4), free_id, np.int64)
    g[2:6, 2:6, 0] = 1
    res = score_samples([{"pred": g, "gt": g, "mask_camera": None, "token": "t"}], class_names=names, free_id=free_id,
                        voxel_size=cfg.grid.voxel_size, range_min=cfg.grid.range_min)
    assert res["miou"] == 100.0 and ("ssc" in res) == kitti


# ------------------------------------------------------------------ which samples, which grid, which scores


def test_an_occ3d_folder_scores_its_validation_scenes(dirs, tmp_path, capsys):
    """Occ3D-nuScenes' gts/ holds training and validation scenes: the val split (nuScenes' scene lists) is
    scored by default, another with --split, any samples with --tokens; a prediction outside them is left out."""
    pred_dir, gt_dir, z = dirs
    d = gt_dir / "scene-0001" / "tokT"  # a training scene, not predicted
    d.mkdir(parents=True)
    shutil.copy(FIXTURE, d / "labels.npz")
    args = ["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--no-rayiou"]
    res = main(args)
    assert res["num_samples"] == 2 and res["miou"] == 100.0 and "split 'val'" in res["scored"]
    err, msg = run_main([*args, "--split", "train"], capsys)
    assert err.code == 2 and "tokT" in msg and "no prediction" in msg
    np.savez_compressed(pred_dir / "tokT.npz", semantics=np.full_like(z["semantics"], 17))  # all free
    capsys.readouterr()
    assert main(args)["miou"] == 100.0 and "1 prediction(s) of samples outside split 'val'" in capsys.readouterr().err
    train = main([*args, "--split", "train"])
    assert train["num_samples"] == 1 and train["miou"] == 0.0
    listed = tmp_path / "tokens.txt"
    listed.write_text("tokT\ntokA\n")
    both = main([*args, "--tokens", str(listed)])
    # every class: all its voxels found in tokA, all missed in tokT -> IoU n / (n + n)
    assert both["num_samples"] == 2 and both["miou"] == pytest.approx(50.0)


CAMERA = {"name": "front", "image": "front.png", "image_size": [8, 8], "cam2img": [[8, 0, 4], [0, 8, 4], [0, 0, 1]],
          "cam2ego": [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1], [0, 0, 0, 1]]}


def write_prepared(root, classes, free_id, samples, splits, elsewhere=None, images=False):
    """A prepared dataset on an 8 x 8 x 2 grid of 1 m voxels; ``samples``: token -> (semantics, mask_camera).
    With ``elsewhere`` the labels live in that folder, named by an absolute path in sample.json (as the
    nuScenes converter points at the Occ3D gts/ files)."""
    from PIL import Image

    from h3o.data.prepared import DatasetMeta, write_meta, write_occ_labels, write_sample_json, write_split

    write_meta(root, DatasetMeta("t", list(classes), free_id, [-4.0, -4.0, 0.0], [4.0, 4.0, 2.0], 1.0, ["front"]))
    for tok, (sem, mask) in samples.items():
        d = root / "samples" / tok
        d.mkdir(parents=True)
        path = (elsewhere / tok / "labels.npz") if elsewhere else d / "labels.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_occ_labels(path, sem, mask, mask)
        if images:
            Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(d / "front.png")
        write_sample_json(root, tok, [CAMERA], occ_path=str(path) if elsewhere else "labels.npz", labels2d_path=None)
    for split, toks in splits.items():
        write_split(root, split, toks)


def test_a_prepared_dataset_gives_its_grid_classes_and_splits(tmp_path):
    """The demo's case: predictions of the val split scored against the whole prepared dataset, whose
    meta.json holds the grid (not Occ3D's) and whose labels may live outside it."""
    sem = np.full((8, 8, 2), 17, np.uint8)
    sem[:4, :, 0], sem[4:, :, 0] = 11, 15  # driveable surface, manmade
    mask = np.ones_like(sem)
    root = tmp_path / "prepared"
    write_prepared(root, OCC3D_CLASSES, 17, {"v0": (sem, mask), "t0": (sem, mask), "t1": (sem, mask)},
                   {"train": ["t0", "t1"], "val": ["v0"]}, elsewhere=tmp_path / "gts")
    pred = np.full_like(sem, 17)
    pred[:, :, 0] = 11  # the whole ground driveable
    (tmp_path / "pred").mkdir()
    np.savez_compressed(tmp_path / "pred" / "v0.npz", semantics=pred)
    res = main(["--pred-dir", str(tmp_path / "pred"), "--gt-dir", str(root), "--no-rayiou"])
    assert res["num_samples"] == 1 and "split 'val'" in res["scored"]
    assert res["per_class_iou"]["driveable_surface"] == pytest.approx(50.0)  # 32 right of 64 predicted
    assert res["per_class_iou"]["manmade"] == 0.0 and res["miou"] == pytest.approx(25.0)
    assert res["fscore"] == pytest.approx(100.0, abs=1e-5)  # occupancy itself is right


def test_semantickitti_style_labels_get_the_ssc_scores_and_255_is_ignored(tmp_path, capsys):
    """Free id 0 (SemanticKITTI's "empty") and GT 255 inside the mask: the saved predictions get the SSC
    scores validation reports, counted by hand here; the 255 voxels count nowhere."""
    from h3o.data.classes import SEMANTICKITTI_CLASSES

    gt = np.zeros((8, 8, 2), np.uint8)
    gt[:4, :4, 0] = 1  # 16 car voxels
    gt[4:, :, 0] = 9  # 32 road voxels
    gt[:4, 4:, 0] = 255  # 16 unknown voxels, inside the mask
    mask = np.ones_like(gt)
    mask[:, :, 1] = 0  # the upper layer is not observed
    pred = np.zeros_like(gt)
    pred[:2, :4, 0] = 1  # 8 of the cars
    pred[4:, :, 0] = 9  # every road voxel
    pred[:4, 4:, 0] = 1  # cars on the unknown voxels: not scored
    pred[:, :, 1] = 1  # cars in the unobserved layer: not scored
    root = tmp_path / "kitti"
    write_prepared(root, SEMANTICKITTI_CLASSES, 0, {"08_000000": (gt, mask)}, {"val": ["08_000000"]})
    (tmp_path / "pred").mkdir()
    np.savez_compressed(tmp_path / "pred" / "08_000000.npz", semantics=pred)
    res = main(["--pred-dir", str(tmp_path / "pred"), "--gt-dir", str(root), "--no-rayiou"])
    # valid voxels: 128 - 64 (upper layer) - 16 (unknown) = 48; occupied GT 48 (16 car + 32 road), predicted 40
    ssc = res["ssc"]
    assert ssc["completion_iou"] == pytest.approx(100 * 40 / 48) and ssc["completion_precision"] == pytest.approx(100.0)
    assert ssc["completion_recall"] == pytest.approx(100 * 40 / 48)
    # SSC mIoU over classes 1..19, absent classes as 0 (the semantic-kitti-api's mean): car 8/16, road 1
    assert ssc["miou"] == pytest.approx(100 * (0.5 + 1.0) / 19)
    assert res["per_class_iou"]["car"] == pytest.approx(50.0) and res["miou"] == pytest.approx(75.0)  # present classes only
    assert "SSC (SemanticKITTI" in capsys.readouterr().out


@pytest.mark.parametrize("case, expect", [
    ("split_of_a_plain_folder", "names no splits"),
    ("grid_flag_on_a_prepared_dataset", "--voxel-size 0.4 differs from the grid of"),
    ("unknown_listed_token", "tokQ"),
    ("split_and_tokens", "not both"),
    ("no_such_split", "has no split 'test'"),
])
def test_choosing_samples_and_grid_errors_name_the_option(tmp_path, capsys, case, expect):
    sem = np.full((8, 8, 2), 17, np.uint8)
    root = tmp_path / "prepared"
    write_prepared(root, OCC3D_CLASSES, 17, {"v0": (sem, np.ones_like(sem))}, {"val": ["v0"]})
    (tmp_path / "pred").mkdir()
    np.savez_compressed(tmp_path / "pred" / "v0.npz", semantics=sem)
    listed = tmp_path / "t.txt"
    listed.write_text("v0 tokQ\n")
    args = ["--pred-dir", tmp_path / "pred", "--gt-dir", root, "--no-rayiou"]
    if case == "split_of_a_plain_folder":
        args = ["--pred-dir", tmp_path / "pred", "--gt-dir", root / "samples", "--range-min", -4, -4, 0, "--range-max", 4, 4, 2,
                "--voxel-size", 1, "--split", "val"]
        assert main([str(a) for a in args[:-2]])["num_samples"] == 1  # every sample of a plain folder
    extra = {"grid_flag_on_a_prepared_dataset": ["--voxel-size", "0.4"], "unknown_listed_token": ["--tokens", listed],
             "split_and_tokens": ["--split", "val", "--tokens", listed], "no_such_split": ["--split", "test"]}.get(case, [])
    err, msg = run_main([*args, *extra], capsys)
    assert err.code == 2 and expect in msg, msg
