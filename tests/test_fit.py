"""The real entry points on a tiny synthetic dataset: fit, resume after a kill, evaluate (1 vs 2 DDP processes), errors."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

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
    rec = res["reconstruction"]
    assert set(rec) == {"depth_abs_rel", "depth_rmse", "depth_delta1", "semantics_miou", "normals_mean_angle_deg", "normals_within_30deg"}
    assert rec["depth_abs_rel"] >= 0 and 0 <= rec["depth_delta1"] <= 100 and 0 <= rec["normals_mean_angle_deg"] <= 180
    assert "mIoU" in p.stdout and "baseline" in p.stdout
    # trainer.precision: auto, resolved once and recorded with the machine
    from h3o.hardware import choose_precision, describe_cpu

    machine = describe_cpu()
    assert p.stdout.count("[h3o] precision auto -> ") == 1
    assert res["device"] == {"precision": choose_precision(machine), **machine.as_dict()}
    assert f"computed in {choose_precision(machine)} on CPU" in p.stdout


def test_rerun_without_resume_refuses(trained):
    tmp, _ = trained
    p = run("h3o.fit", "--conf", "conf/synthetic.yaml", *tiny(tmp), check=False)
    assert p.returncode != 0 and "--resume" in p.stderr


def test_killed_run_resumes_from_last_checkpoint(trained):
    tmp, _ = trained
    args = ["--conf", "conf/synthetic.yaml", *tiny(tmp, "killed"), "trainer.max_epochs=50", "trainer.ckpt_every_n_steps=1", "data.batch_size=1"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "h3o.fit", *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    last = tmp / "runs" / "killed" / "checkpoints" / "last.ckpt"
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            if last.is_file():
                step = torch.load(last, map_location="cpu", weights_only=True)["global_step"]
                if step >= 3:
                    break
            time.sleep(0.5)
        else:
            pytest.fail("no checkpoint with 3 steps appeared")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    killed_at = torch.load(last, map_location="cpu", weights_only=True)["global_step"]
    target = killed_at + 2
    run("h3o.fit", *args, "--resume", f"trainer.max_steps={target}", "--no-eval")
    ck = torch.load(last, map_location="cpu", weights_only=True)
    assert ck["global_step"] == target  # continued from the killed run's step, not from 0
    # the CSV history survived the resume, every training step exactly once
    with open(tmp / "runs" / "killed" / "csv" / "metrics.csv", newline="") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f) if r.get("train/total")]
    assert sorted(steps) == list(range(target)), steps
    assert sorted(p.name for p in last.parent.glob("last*")) == ["last.ckpt"]  # no stale last-v1.ckpt
    assert ck["h3o_train_time_s"] > 0


def test_diverged_run_resumes_from_its_last_good_state(trained):
    """optim.lr=1e6 stops the run naming the cause; last.ckpt is then finite and resumable with a sane lr."""
    tmp, _ = trained
    args = ["--conf", "conf/synthetic.yaml", *tiny(tmp, "diverged"), "trainer.ckpt_every_n_steps=1", "trainer.max_epochs=2"]
    p = run("h3o.fit", *args, "optim.lr=1e6", "--no-eval", check=False)
    assert p.returncode == 1 and "non-finite" in p.stderr and "Traceback" not in p.stderr
    last = tmp / "runs" / "diverged" / "checkpoints" / "last.ckpt"
    ck = torch.load(last, map_location="cpu", weights_only=True)
    assert all(torch.isfinite(v).all() for v in ck["state_dict"].values() if v.is_floating_point())
    run("h3o.fit", *args, "--resume", "--no-eval")
    ck = torch.load(last, map_location="cpu", weights_only=True)
    assert ck["global_step"] == 4 and all(torch.isfinite(v).all() for v in ck["state_dict"].values() if v.is_floating_point())
    with open(tmp / "runs" / "diverged" / "csv" / "metrics.csv", newline="") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f) if r.get("train/total")]
    assert steps == [0, 1, 2, 3]  # the diverged attempt's rows were replaced, none twice


def test_evaluate_two_processes_equals_one(trained):
    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    common = ["--conf", "conf/synthetic.yaml", "--ckpt", ckpt, *tiny(tmp)]
    run("h3o.evaluate", *common, "--json", str(tmp / "one.json"))
    run("h3o.evaluate", *common, "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp", "--json", str(tmp / "two.json"))
    one = json.loads((tmp / "one.json").read_text())
    two = json.loads((tmp / "two.json").read_text())
    assert one["num_samples"] == two["num_samples"] == 3  # 3 samples over 2 processes: none repeated
    for key in ("miou", "precision", "recall", "fscore", "rayiou", "per_class_iou"):
        assert one[key] == two[key], key
    for key, v in one["reconstruction"].items():  # summed per-pixel states: equal up to float summation order
        assert two["reconstruction"][key] == pytest.approx(v, rel=1e-5, abs=1e-9), key


def test_predict_writes_submission_files(trained):
    import numpy as np

    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    out = tmp / "pred"
    run("h3o.predict", "--conf", "conf/synthetic.yaml", "--ckpt", ckpt, "--out", str(out), *tiny(tmp))
    files = sorted(out.glob("*.npz"))
    assert [f.stem for f in files] == ["syn_val_000000", "syn_val_000001", "syn_val_000002"]
    with np.load(files[0]) as z:
        assert z["semantics"].dtype == np.uint8 and z["semantics"].shape == (64, 64, 8)


def test_checkpoint_from_another_config_is_refused(trained):
    tmp, _ = trained
    ckpt = str(tmp / "runs" / "smoke" / "checkpoints" / "last.ckpt")
    p = run("h3o.evaluate", "--conf", "conf/synthetic.yaml", "--ckpt", ckpt, *tiny(tmp), "model.occ_head.channels=16", check=False)
    assert p.returncode != 0 and "model.occ_head.channels" in p.stderr


def test_cli_typo_fails_before_work_naming_the_key():
    p = run("h3o.fit", "--conf", "conf/synthetic.yaml", "model.aux.depht.weight=1", check=False)
    assert p.returncode == 2 and "depht" in p.stderr and "Did you mean" in p.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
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


def test_sigterm_saves_a_resumable_checkpoint_and_exits_143(tmp_path):
    """A scheduler's SIGTERM once 3 steps are logged: the step that was running is finished and saved
    to last.ckpt (with ckpt_every_n_steps=0 and no validation before the end, the only other
    checkpoint is the step-0 one), one line names it and --resume, no evaluation runs, status 143;
    --resume then continues from that step, logging every step once, and writes results.json."""
    args = ["--conf", "conf/synthetic.yaml", *tiny(tmp_path, "preempted"), "trainer.max_epochs=50",
            "trainer.check_val_every_n_epoch=50", "trainer.ckpt_every_n_steps=0", "data.batch_size=1"]
    run_dir = tmp_path / "runs" / "preempted"
    csv_path, last = run_dir / "csv" / "metrics.csv", run_dir / "checkpoints" / "last.ckpt"

    def train_steps() -> list[int]:
        with open(csv_path, newline="") as f:
            return [int(r["step"]) for r in csv.DictReader(f) if r.get("train/total")]

    def logged() -> int:  # while the run writes: a row may be cut
        with open(csv_path, newline="") as f:
            return sum(1 for r in csv.DictReader(f) if r.get("train/total"))

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(tmp_path / "out.txt", "w") as out, open(tmp_path / "err.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "h3o.fit", *args], cwd=ROOT, stdout=out, stderr=err, env=env)
        deadline = time.time() + 240
        try:
            while not (csv_path.is_file() and logged() >= 3):
                if time.time() > deadline or proc.poll() is not None:
                    pytest.fail("no 3 logged training steps")
                time.sleep(0.2)
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    stderr = (tmp_path / "err.txt").read_text()
    assert code == 143, stderr[-3000:]
    step = torch.load(last, map_location="cpu", weights_only=True)["global_step"]
    assert step >= 3 and step == len(train_steps())  # the state after the last logged step
    lines = [ln for ln in stderr.splitlines() if ln.startswith("[h3o]")]
    assert lines == [f"[h3o] stopped by SIGTERM: {last} holds step {step} (no final evaluation); "
                     "continue with the same command and --resume"], stderr[-3000:]
    assert "Traceback" not in stderr and not (run_dir / "results.json").exists()
    run("h3o.fit", *args, "--resume", f"trainer.max_steps={step + 2}", "--no-eval")  # evaluation: tested above
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == step + 2
    assert sorted(train_steps()) == list(range(step + 2))


def test_last_checkpoint_on_sigterm(tmp_path):
    """LastCheckpoint with a stand-in trainer (ckpt_every_n_steps=0): normally step 5's end writes nothing
    new; with SIGTERM received it writes step 5 at once; a state refused as non-finite keeps the last
    one; a SIGTERM outside a step's end (in a validation) writes the pending state."""
    from types import SimpleNamespace

    from h3o.runs import LastCheckpoint

    class Connector:
        def __init__(self, trainer):
            self.trainer, self.refuse = trainer, False

        def dump_checkpoint(self, weights_only=False):
            if self.refuse:
                raise FloatingPointError("refusing to write a checkpoint")
            return {"global_step": self.trainer.global_step}

    trainer = SimpleNamespace(is_global_zero=True, global_step=0, received_sigterm=False, sanity_checking=False,
                              state=SimpleNamespace(fn="fit"))
    trainer._checkpoint_connector = Connector(trainer)
    cb = LastCheckpoint(tmp_path, every_n_train_steps=0)

    def on_disk():
        return torch.load(cb.path, weights_only=True)["global_step"] if cb.path.is_file() else None

    cb.on_train_start(trainer, None)
    trainer.global_step = 1
    cb.on_train_batch_end(trainer, None, None, None, 0)
    assert on_disk() == 0 and cb.written_step == 0  # the initial state, proved by step 1
    trainer.global_step = 5
    cb.on_train_batch_end(trainer, None, None, None, 4)
    assert on_disk() == 0
    trainer.received_sigterm = True
    cb.on_train_batch_end(trainer, None, None, None, 4)
    assert on_disk() == 5 and cb.written_step == 5
    trainer.global_step, trainer._checkpoint_connector.refuse = 6, True
    cb.on_train_batch_end(trainer, None, None, None, 5)
    assert on_disk() == 5 and cb.written_step == 5
    trainer._checkpoint_connector.refuse, trainer.received_sigterm = False, False
    cb.on_validation_end(trainer, None)  # dumped, written only by the next step or a SIGTERM
    cb.on_exception(trainer, None, RuntimeError("not a SIGTERM"))
    assert on_disk() == 5
    trainer.received_sigterm = True
    cb.on_exception(trainer, None, SystemExit())
    assert on_disk() == 6 and cb.written_step == 6
