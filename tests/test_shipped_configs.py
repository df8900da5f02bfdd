"""Every command on every shipped dataset config: a tiny dataset in the real layout of Occ3D-nuScenes and of
SemanticKITTI, written by its own converter, trained through ``python -m h3o.fit`` with the shipped config
(its grid, cameras and classes) and a shrunk model, then evaluated (both modes), predicted, viewed,
exported, diagnosed and benched. Each check is a value a bug would change: two paths that must agree
(validation and the saved predictions it wrote, the page and the evaluation), or a count. And the 3D-label
budget under DDP: two CPU processes where one rank's batch has no 3D label."""

import json
import math
import re

import numpy as np
import pytest
import test_nuscenes_tables as nf
from test_fit import call, run, tiny
from test_semantickitti import write_sequence
from test_viewer import _Tags, decode

from h3o.data.prepared import read_meta, read_split


def shrunk(tmp, name: str) -> list[str]:
    """A model small enough for two CPU cores, on the shipped config's grid and classes."""
    return [
        "model.backbone.name=resnet18",
        "model.backbone.channels=8",
        "model.occ_head.channels=8",
        "model.occ_head.num_blocks=1",
        "model.renderer.rays_per_sample=256",
        "model.renderer.ray_chunk=4096",
        # one projection chunk: the 8-channel features fit, and the exported graph stays small (ONNX export
        # optimises a graph of 16 chunks on the SemanticKITTI grid for about a minute; test_export covers chunks)
        "model.lifter.chunk=0",
        "data.num_workers=0",
        "data.batch_size=1",
        "optim.warmup_steps=0",
        "trainer.max_epochs=1",
        "trainer.accelerator=cpu",
        "trainer.devices=1",
        "trainer.precision=32-true",
        "trainer.progress_bar=false",
        "trainer.log_every_n_steps=1",
        f"out_dir={tmp / 'runs'}",
        f"name={name}",
    ]


class Trained:
    """A shipped config trained on its tiny dataset: the command-line pieces every other command reuses."""

    def __init__(self, tmp, conf, name, prepared, extra, pred_split, gt_dirs):
        self.tmp, self.conf, self.name, self.prepared = tmp, conf, name, prepared
        self.args = ["--conf", conf, *shrunk(tmp, name), f"data.root={prepared}", *extra]
        self.run_dir = tmp / "runs" / name
        self.results = json.loads((self.run_dir / "results.json").read_text())
        best = sorted((self.run_dir / "checkpoints").glob("best-*.ckpt"))
        self.ckpt = str(best[0] if best else self.run_dir / "checkpoints" / "last.ckpt")
        self.pred_split = pred_split  # --split of the saved predictions (None: the default, val)
        self.gt_dirs = gt_dirs  # the ground truths the saved predictions are scored against
        self.meta = read_meta(prepared)
        from h3o.predict import main as predict

        self.pred = tmp / "pred"  # the checkpoint's saved predictions of the validation split
        assert call(predict, *self.args, "--ckpt", self.ckpt, "--out", str(self.pred)) == 0


@pytest.fixture(scope="module")
def occ3d(tmp_path_factory):
    """The real keyframe of tests/fixtures through nuScenes tables -> h3o.data.nuscenes -> fit with
    conf/occ3d_nuscenes.yaml (its 200x200x16 grid, 6 cameras, 18 classes), scored on that keyframe (a
    v1.0-mini training scene: data.val_split=train)."""
    tmp = tmp_path_factory.mktemp("occ3d")
    root, gts = nf.build(tmp)
    out = tmp / "prepared"
    from h3o.data.nuscenes.__main__ import main as convert_nuscenes

    assert call(convert_nuscenes, "--nusc-root", str(root), "--occ3d-gts", str(gts), "--version", nf.VERSION,
                "--out", str(out), "--label-size", "45", "80") == 0
    extra = ["data.val_split=train", "data.transform.image_size=[64,128]"]
    run("h3o.fit", "--conf", "conf/occ3d_nuscenes.yaml", *shrunk(tmp, "nusc"), f"data.root={out}", *extra)
    # the saved predictions against the prepared dataset and against the Occ3D gts/ folder its labels come from
    return Trained(tmp, "conf/occ3d_nuscenes.yaml", "nusc", out, extra, "train", [out, gts])


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    """Sequences 00 (train) and 08 (val) in the real SemanticKITTI layout -> h3o.data.semantickitti -> fit
    with conf/semantickitti.yaml (256x256x32 grid of 0.2 m, 20 classes, 1 camera, labels with 255)."""
    tmp = tmp_path_factory.mktemp("kitti")
    rng = np.random.default_rng(0)
    root = tmp / "dataset"
    write_sequence(root, "00", ["000000"], rng)
    write_sequence(root, "08", ["000000"], rng)
    out = tmp / "prepared"
    from h3o.data.semantickitti import main as convert_kitti

    assert call(convert_kitti, "--root", str(root), "--out", str(out), "--label-size", "24", "80") == 0
    extra = ["data.transform.image_size=[48,160]"]
    run("h3o.fit", "--conf", "conf/semantickitti.yaml", *shrunk(tmp, "kitti"), f"data.root={out}", *extra)
    return Trained(tmp, "conf/semantickitti.yaml", "kitti", out, extra, None, [out])


@pytest.fixture(params=["occ3d", "kitti"])
def trained(request) -> Trained:
    return request.getfixturevalue(request.param)


SCORES = ("miou", "per_class_iou", "precision", "recall", "fscore", "rayiou", "rayiou_at", "ssc")


def scores(res: dict) -> str:
    """The scores of a results dict as one comparable text (NaN, an absent class, equals NaN)."""
    return json.dumps({k: res.get(k) for k in SCORES}, sort_keys=True)


def test_fit_writes_finite_results_of_the_shipped_grid_and_classes(trained):
    res = trained.results
    for key in ("miou", "fscore", "rayiou"):
        assert math.isfinite(res[key]), (key, res[key])
    rec = res["reconstruction"]
    assert {"depth_abs_rel", "semantics_miou", "normals_mean_angle_deg"} <= set(rec), rec
    assert all(math.isfinite(v) for v in rec.values()), rec
    assert res["num_samples"] == 1 and res["train_steps"] == 1 and res["skipped_steps"] == 0
    assert len(res["per_class_iou"]) == trained.meta.num_classes - 1
    if trained.meta.free_id == 0:  # SemanticKITTI's labels: its SSC scores too
        assert set(res["ssc"]) == {"miou", "completion_iou", "completion_precision", "completion_recall"}


def test_evaluate_predict_and_saved_predictions_agree(trained, capsys):
    """The checkpoint scored by ``evaluate --conf --ckpt`` equals the run's own final evaluation, and the
    predictions ``predict`` saved, scored by ``evaluate --pred-dir`` against each ground truth the README
    names (the prepared dataset, the Occ3D gts/ folder), equal it: SSC included."""
    from h3o.evaluate import main as evaluate

    model_based = evaluate([*trained.args, "--ckpt", trained.ckpt, "--no-rayiou"])  # RayIoU: compared below
    assert scores(model_based) == scores({k: v for k, v in trained.results.items() if not k.startswith("rayiou")})
    assert [p.stem for p in trained.pred.glob("*.npz")] == read_split(trained.prepared, trained.pred_split or "val")
    split = ["--split", trained.pred_split] if trained.pred_split else []  # the README's command where the split is val
    for gt_dir in trained.gt_dirs:
        saved = evaluate(["--pred-dir", str(trained.pred), "--gt-dir", str(gt_dir), *split])
        assert saved["num_samples"] == model_based["num_samples"] == 1
        assert scores(saved) == scores(trained.results), gt_dir
    assert 0 < model_based["fscore"] < 100  # a real comparison: a partly right prediction
    capsys.readouterr()


def test_view_pages_score_what_the_evaluation_scores(trained, tmp_path):
    """The page of the one validation sample, from the checkpoint and from the saved predictions: the
    dataset's grid and cameras, no 255 drawn as a class, and the evaluation's mIoU."""
    from h3o.view import main as view

    pages = view([*trained.args, "--ckpt", trained.ckpt, "--out", str(tmp_path / "ckpt"), "--no-images"])
    pages += view(["--pred-dir", str(trained.pred), "--gt-dir", str(trained.prepared), "--out", str(tmp_path / "folder"), "--no-images"])
    scenes = []
    for page in pages:
        tags = _Tags()
        tags.feed(page.read_text())
        scenes.append(json.loads(tags.scripts["h3o-scene"]))
    res, names = trained.results, trained.meta.class_names
    per_class = [None if v is None or v != v else round(v, 2) for v in (res["per_class_iou"].get(n) for n in names)]
    per_class[trained.meta.free_id] = None  # the evaluation reports no IoU of free
    for scene in scenes:
        assert scene["grid"]["shape"] == list(trained.meta.grid_shape) and len(scene["cameras"]) == len(trained.meta.camera_names)
        assert scene["classes"]["free_id"] == trained.meta.free_id and 255 not in decode(scene, "gt").tolist()
        page = list(scene["per_class_iou"])
        page[trained.meta.free_id] = None
        assert page == per_class and scene["miou"] == pytest.approx(res["miou"], abs=0.01)  # the page rounds each class
    assert decode(scenes[0], "pred").tolist() == decode(scenes[1], "pred").tolist()


def test_export_of_the_shipped_config(trained, tmp_path):
    """The ONNX graph of each shipped config's checkpoint, checked against PyTorch by onnxruntime: the
    dataset's camera count (6 for Occ3D-nuScenes, 1 for SemanticKITTI), its grid and its classes."""
    from h3o.export import main as export

    res = export([*trained.args, "--ckpt", trained.ckpt, "--out", str(tmp_path / "m.onnx")])
    assert res["ok"] and res["cams"] == len(trained.meta.camera_names)
    assert res["logits_shape"] == [1, trained.meta.num_classes, *trained.meta.grid_shape]
    assert res["labels_equal_fraction"] > 0.999


def test_bench_and_diagnostics_run_on_the_shipped_config(trained, capsys):
    """The bench's counts on the dataset's rig (1 camera for SemanticKITTI), and the gradient shares of the
    terms the config trains, under its loss weights."""
    from h3o.bench.__main__ import main as bench
    from h3o.bench.counting import count_params, model_macs
    from h3o.diagnostics import main as diagnostics
    from h3o.eval.loading import load_module

    cams, (X, Y, Z) = len(trained.meta.camera_names), trained.meta.grid_shape
    net = load_module(trained.ckpt).net
    size = (64, 128) if cams == 6 else (48, 160)
    b = bench([*trained.args, "--ckpt", trained.ckpt, "--quick", "--no-isolate", "--no-train", "--no-scaling", "--no-onnx"])
    assert b["n_cams"] == cams and b["grid_shape"] == [X, Y, Z] and b["params"] == count_params(net)
    assert b["macs_conv"] == model_macs(net.cfg, cams, size)["macs_conv"]
    capsys.readouterr()
    assert call(diagnostics, *trained.args, "--ckpt", trained.ckpt, "--batches", "1") == 0
    out = capsys.readouterr().out
    rows = {m[0]: m[1:] for m in re.findall(r"^(\w+)\s+([\d.e-]+)\s+\S+\s+\S+\s+([\d.]+)%", out, re.MULTILINE)}
    assert set(rows) == {"occ", "depth", "semantics", "normals", "distortion"}, out
    assert [float(rows[k][0]) for k in ("depth", "semantics", "normals", "distortion")] == [0.05, 0.05, 0.05, 0.005]
    assert sum(float(r[1]) for r in rows.values()) == pytest.approx(100.0, abs=0.3)  # shares of the summed norms


def test_3d_label_budget_trains_under_ddp(tmp_path):
    """3D only, two training samples of which one keeps its 3D labels, batch 1 on each of two ranks:
    every step has one rank without a 3D label (the run used to stop at the first step)."""
    p = run("h3o.fit", "--conf", "conf/synthetic.yaml", "--conf", "conf/experiments/3d_only.yaml", *tiny(tmp_path, "ddp"),
            "data.synthetic.train=2", "data.synthetic.val=2", "data.batch_size=1", "data.occ_label_fraction=0.5", "trainer.devices=2", "trainer.strategy=ddp",
            "trainer.accelerator=cpu")
    run_dir = tmp_path / "runs" / "ddp"
    assert len((run_dir / "occ_label_tokens.txt").read_text().split()) == 1
    res = json.loads((run_dir / "results.json").read_text())
    assert res["train_steps"] == 1 and res["skipped_steps"] == 0 and math.isfinite(res["miou"]), p.stdout[-2000:]
