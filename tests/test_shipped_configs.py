"""Every shipped config trains and evaluates end to end through ``python -m h3o.fit``, on a tiny dataset
in its own format written by its own converter, with a shrunk model (one or two steps). And the
3D-label budget under DDP: two CPU processes where one rank's batch has no 3D label."""

import json
import math

import numpy as np
import test_nuscenes_tables as nf
from test_fit import call, run, tiny
from test_semantickitti import write_sequence


def shrunk(tmp, name: str) -> list[str]:
    """A model small enough for two CPU cores, on the shipped config's grid and classes."""
    return [
        "model.backbone.name=resnet18",
        "model.backbone.channels=8",
        "model.occ_head.channels=8",
        "model.occ_head.num_blocks=1",
        "model.renderer.rays_per_sample=256",
        "model.renderer.ray_chunk=4096",
        "data.num_workers=0",
        "data.batch_size=1",
        "optim.warmup_steps=0",
        "trainer.max_epochs=1",
        "trainer.accelerator=cpu",
        "trainer.devices=1",
        "trainer.progress_bar=false",
        "trainer.log_every_n_steps=1",
        f"out_dir={tmp / 'runs'}",
        f"name={name}",
    ]


def finite_results(run_dir) -> dict:
    res = json.loads((run_dir / "results.json").read_text())
    for key in ("miou", "fscore", "rayiou"):
        assert math.isfinite(res[key]), (key, res[key])
    rec = res["reconstruction"]
    assert {"depth_abs_rel", "semantics_miou", "normals_mean_angle_deg"} <= set(rec), rec
    assert all(math.isfinite(v) for v in rec.values()), rec
    assert res["train_steps"] >= 1 and res["skipped_steps"] == 0
    return res


def test_occ3d_nuscenes_config_end_to_end(tmp_path):
    """The real keyframe of tests/fixtures through nuScenes tables -> h3o.data.nuscenes -> fit with
    conf/occ3d_nuscenes.yaml (its 200x200x16 grid, 6 cameras, 18 classes), scored on that keyframe."""
    root, gts = nf.build(tmp_path)
    out = tmp_path / "prepared"
    from h3o.data.nuscenes.__main__ import main as convert_nuscenes

    assert call(convert_nuscenes, "--nusc-root", str(root), "--occ3d-gts", str(gts), "--version", nf.VERSION,
                "--out", str(out), "--label-size", "45", "80") == 0
    run("h3o.fit", "--conf", "conf/occ3d_nuscenes.yaml", *shrunk(tmp_path, "nusc"), f"data.root={out}",
        "data.val_split=train", "data.transform.image_size=[64,128]")
    res = finite_results(tmp_path / "runs" / "nusc")
    assert res["num_samples"] == 1 and len(res["per_class_iou"]) == 17


def test_semantickitti_config_end_to_end(tmp_path):
    """Sequences 00 (train) and 08 (val) in the real SemanticKITTI layout -> h3o.data.semantickitti ->
    fit with conf/semantickitti.yaml (256x256x32 grid of 0.2 m, 20 classes, labels with 255), scored
    with its SSC metrics and a RayIoU from the velodyne."""
    rng = np.random.default_rng(0)
    root = tmp_path / "dataset"
    write_sequence(root, "00", ["000000"], rng)
    write_sequence(root, "08", ["000000"], rng)
    out = tmp_path / "prepared"
    from h3o.data.semantickitti import main as convert_kitti

    assert call(convert_kitti, "--root", str(root), "--out", str(out), "--label-size", "24", "80") == 0
    run("h3o.fit", "--conf", "conf/semantickitti.yaml", *shrunk(tmp_path, "kitti"), f"data.root={out}",
        "data.transform.image_size=[48,160]")
    res = finite_results(tmp_path / "runs" / "kitti")
    assert res["num_samples"] == 1 and len(res["per_class_iou"]) == 19
    assert math.isfinite(res["ssc"]["miou"]), res["ssc"]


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
