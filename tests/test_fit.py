"""The real entry points on a tiny synthetic dataset: fit, evaluate (1 vs 2 DDP processes), predict, errors."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def tiny(tmp: Path, name: str = "smoke") -> list[str]:
    return [
        f"data.root={tmp / 'data'}",
        "data.synthetic.train=4",
        "data.synthetic.val=3",
        "data.synthetic.image_size=[48,88]",
        "data.synthetic.label_size=[24,44]",
        "data.num_workers=0",
        "data.batch_size=2",
        "model.backbone.channels=8",
        "model.occ_head.channels=8",
        "model.occ_head.num_blocks=1",
        "model.renderer.rays_per_sample=256",
        "trainer.max_epochs=1",
        "trainer.check_val_every_n_epoch=1",
        "trainer.progress_bar=false",
        "trainer.log_every_n_steps=1",
        f"out_dir={tmp / 'runs'}",
        f"name={name}",
    ]


def run(module: str, *args, check=True, timeout=600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    if check and p.returncode != 0:
        raise AssertionError(f"{module} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}")
    return p


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One real `python -m h3o.fit` run (generating its synthetic data) shared by the tests below."""
    tmp = tmp_path_factory.mktemp("fit")
    p = run("h3o.fit", "--conf", "conf/synthetic.yaml", *tiny(tmp))
    return tmp, p


def test_fit_smoke_writes_run_folder(trained):
    tmp, p = trained
    run_dir = tmp / "runs" / "smoke"
    assert (tmp / "data" / "meta.json").is_file()  # the synthetic data was generated first
    assert "name: smoke" in p.stdout  # resolved config printed
    saved = (run_dir / "config.yaml").read_text()
    assert "rays_per_sample: 256" in saved
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    assert list((run_dir / "checkpoints").glob("best-*.ckpt"))
    metrics = (run_dir / "csv" / "metrics.csv").read_text()
    for key in ("train/occ", "train/depth", "train/semantics", "train/normals", "train/distortion", "val/miou", "val/depth_abs_rel", "val/semantics_miou", "val/normals_mean_angle_deg"):
        assert key in metrics
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    res = json.loads((run_dir / "results.json").read_text())
    assert res["num_samples"] == 3
    for key in ("miou", "per_class_iou", "precision", "recall", "fscore", "rayiou", "baseline"):
        assert key in res
    assert 0.0 <= res["miou"] <= 100.0 and len(res["per_class_iou"]) == 17
    scored = [v for v in res["per_class_iou"].values() if v == v]  # NaN: class in neither GT nor prediction
    assert scored and res["miou"] == pytest.approx(sum(scored) / len(scored), abs=1e-6)  # mean over the scored classes
    assert res["train_steps"] == 2 and res["skipped_steps"] == 0  # 4 samples in batches of 2, one epoch
    rec = res["reconstruction"]
    assert set(rec) == {"depth_abs_rel", "depth_rmse", "depth_delta1", "semantics_miou", "normals_mean_angle_deg", "normals_within_30deg"}
    assert rec["depth_abs_rel"] >= 0 and 0 <= rec["depth_delta1"] <= 100 and 0 <= rec["normals_mean_angle_deg"] <= 180
    assert "mIoU" in p.stdout and "baseline" in p.stdout
    # trainer.precision: auto, resolved once and recorded with the machine
    from h3o.core.hardware import choose_precision, describe_cpu

    machine = describe_cpu()
    assert p.stdout.count("[h3o] precision auto -> ") == 1
    assert res["device"] == {"precision": choose_precision(machine), **machine.as_dict()}
    assert f"computed in {choose_precision(machine)} on CPU" in p.stdout


def call(main, *args) -> int:
    """A command's ``main`` run in this process (no interpreter start-up): its exit status."""
    try:
        code = main(list(args))
    except SystemExit as e:
        code = e.code
    if isinstance(code, str):  # SystemExit("error: ..."): printed to stderr, status 1
        print(code, file=sys.stderr)
        return 1
    return code if isinstance(code, int) else 0  # None, or a main that returns its results


def test_rerun_without_resume_refuses(trained, capsys):
    from h3o.fit import main

    tmp, _ = trained
    assert call(main, "--conf", "conf/synthetic.yaml", *tiny(tmp)) != 0 and "--resume" in capsys.readouterr().err


def test_evaluate_two_processes_equals_one(trained):
    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    common = ["--conf", "conf/synthetic.yaml", "--ckpt", ckpt, *tiny(tmp)]
    from h3o.evaluate import main

    assert call(main, *common, "--json", str(tmp / "one.json")) == 0  # in this process: the same code, no start-up
    run("h3o.evaluate", *common, "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp", "--json", str(tmp / "two.json"))
    one = json.loads((tmp / "one.json").read_text())
    two = json.loads((tmp / "two.json").read_text())
    assert one["num_samples"] == two["num_samples"] == 3  # 3 samples over 2 processes: none repeated
    for key in ("miou", "precision", "recall", "fscore", "rayiou", "per_class_iou"):
        assert one[key] == two[key], key
    for key, v in one["reconstruction"].items():  # summed per-pixel states: equal up to float summation order
        assert two["reconstruction"][key] == pytest.approx(v, rel=1e-5, abs=1e-9), key
    # the run's own final evaluation scored the same weights the same way
    fit = json.loads((tmp / "runs" / "smoke" / "results.json").read_text())
    for key in ("miou", "fscore", "rayiou"):
        assert one[key] == pytest.approx(fit[key], abs=1e-6), key


def test_predict_writes_submission_files(trained):
    import numpy as np

    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    out = tmp / "pred"
    from h3o.predict import main

    assert call(main, "--conf", "conf/synthetic.yaml", "--ckpt", ckpt, "--out", str(out), *tiny(tmp)) == 0
    files = sorted(out.glob("*.npz"))
    assert [f.stem for f in files] == ["syn_val_000000", "syn_val_000001", "syn_val_000002"]
    with np.load(files[0]) as z:
        assert z["semantics"].dtype == np.uint8 and z["semantics"].shape == (64, 64, 8)


def test_checkpoint_from_another_config_is_refused(trained, capsys):
    from h3o.evaluate import main

    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    assert call(main, "--conf", "conf/synthetic.yaml", "--ckpt", ckpt, *tiny(tmp), "model.occ_head.channels=16") != 0
    assert "model.occ_head.channels" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--conf", "conf/synthetic.yaml", "model.aux.depht.weight=1"], "Did you mean: 'depth'"),
        (["--conf", "conf/synthetic.yaml", "trainer.max_epochs=many"], "max_epochs"),
        (["--conf", "conf/does_not_exist.yaml"], "does_not_exist.yaml"),
        (["--conf", "conf/synthetic.yaml", "model.occ_head"], "key=value"),
    ],
)
def test_fit_main_config_errors(args, needle, capsys):
    from h3o.fit import main

    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2 and needle in capsys.readouterr().err


def test_fit_main_missing_dataset_names_data_root(tmp_path, capsys):
    from h3o.fit import main

    with pytest.raises(SystemExit) as e:
        main(["--conf", "conf/synthetic.yaml", "data.synthetic=null", f"data.root={tmp_path / 'none'}", f"out_dir={tmp_path}"])
    assert e.value.code == 2 and "data.root" in capsys.readouterr().err




def test_saved_predictions_score_as_the_checkpoint_that_wrote_them(trained, capsys):
    """The README's commands as written: predict the validation split, score the folder against the
    prepared dataset (its val split and grid from its own files): every score equals the run's own."""
    from h3o.evaluate import main as evaluate
    from h3o.predict import main as predict

    tmp, _ = trained
    best = sorted((tmp / "runs" / "smoke" / "checkpoints").glob("best-*.ckpt"))[0]
    pred = tmp / "pred_of_best"
    assert call(predict, "--conf", "conf/synthetic.yaml", "--ckpt", str(best), "--out", str(pred), *tiny(tmp)) == 0
    saved = evaluate(["--pred-dir", str(pred), "--gt-dir", str(tmp / "data")])
    fit = json.loads((tmp / "runs" / "smoke" / "results.json").read_text())
    keys = ("miou", "per_class_iou", "precision", "recall", "fscore", "rayiou", "rayiou_at")
    assert json.dumps({k: saved[k] for k in keys}, sort_keys=True) == json.dumps({k: fit[k] for k in keys}, sort_keys=True)
    assert saved["num_samples"] == 3 and "split 'val'" in saved["scored"]
    capsys.readouterr()


def test_export_and_bench_on_the_demo_config(trained, tmp_path):
    """The demo's checkpoint exported (its 6 cameras, 64x64x8 grid, 18 classes) and benched on its rig."""
    from h3o.bench.__main__ import main as bench
    from h3o.bench.counting import count_params
    from h3o.eval.loading import load_module
    from h3o.export import main as export

    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    res = export(["--conf", "conf/synthetic.yaml", *tiny(tmp), "--ckpt", ckpt, "--out", str(tmp_path / "m.onnx")])
    assert res["ok"] and res["cams"] == 6 and res["logits_shape"] == [1, 18, 64, 64, 8] and res["labels_equal_fraction"] > 0.999
    b = bench(["--conf", "conf/synthetic.yaml", *tiny(tmp), "--ckpt", ckpt, "--quick", "--no-isolate", "--no-train", "--no-scaling", "--no-onnx"])
    assert b["n_cams"] == 6 and b["grid_shape"] == [64, 64, 8] and b["params"] == count_params(load_module(ckpt).net)
