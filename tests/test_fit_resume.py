"""Stopped runs continue: after a kill, a divergence and a scheduler's SIGTERM (python -m h3o.fit on a tiny
synthetic dataset)."""

import csv
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from test_fit import ROOT, run, tiny

from h3o.data.synthetic import ensure_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The tiny synthetic dataset of ``tiny()``, generated once in this process for the runs below."""
    from h3o.config.load import load_config
    from h3o.config.schema import to_object

    tmp = tmp_path_factory.mktemp("resume")
    cfg = to_object(load_config(["conf/synthetic.yaml"], tiny(tmp)))
    ensure_dataset(cfg.data.synthetic, cfg.data.root)
    return tmp


def test_killed_run_resumes_from_last_checkpoint(data):
    tmp = data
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


def test_diverged_run_resumes_from_its_last_good_state(data):
    """optim.lr=1e6 stops the run naming the cause; last.ckpt is then finite and resumable with a sane lr."""
    tmp = data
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


def test_sigterm_saves_a_resumable_checkpoint_and_exits_143(data, tmp_path):
    """A scheduler's SIGTERM once 3 steps are logged: the step that was running is finished and saved
    to last.ckpt (with ckpt_every_n_steps=0 and no validation before the end, the only other
    checkpoint is the step-0 one), one line names it and --resume, no evaluation runs, status 143;
    --resume then continues from that step, logging every step once, and writes results.json."""
    args = ["--conf", "conf/synthetic.yaml", *tiny(data, "preempted"), "trainer.max_epochs=50",
            "trainer.check_val_every_n_epoch=50", "trainer.ckpt_every_n_steps=0", "data.batch_size=1"]
    run_dir = data / "runs" / "preempted"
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


LATE_SIGTERM = """
import os, signal, sys
import lightning as L
import h3o.train.run as run_mod

class LateSigterm(L.Callback):  # after LastCheckpoint's hook, before Lightning's check at the batch's end
    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == int(sys.argv[1]):
            os.kill(os.getpid(), signal.SIGTERM)

build = run_mod.build_trainer
run_mod.build_trainer = lambda cfg, run_dir, extra_callbacks=(), resume_step=None: build(
    cfg, run_dir, extra_callbacks=(*extra_callbacks, LateSigterm()), resume_step=resume_step)
if __name__ == "__main__":
    from h3o.fit import main
    sys.exit(main(sys.argv[2:]))
"""


def test_sigterm_after_the_step_hook_still_saves_that_step(data, tmp_path):
    """SIGTERM in the window after LastCheckpoint's on_train_batch_end and before Lightning's own check
    (made certain by a callback that signals there at step 3): last.ckpt holds step 3, not the step-0
    state, and --resume logs every step once."""
    script = tmp_path / "late_sigterm.py"
    script.write_text(LATE_SIGTERM)
    args = ["--conf", "conf/synthetic.yaml", *tiny(data, "late_sigterm"), "trainer.max_epochs=50",
            "trainer.check_val_every_n_epoch=50", "trainer.ckpt_every_n_steps=0", "data.batch_size=1"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.run([sys.executable, str(script), "3", *args], cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    run_dir = data / "runs" / "late_sigterm"
    last = run_dir / "checkpoints" / "last.ckpt"
    assert p.returncode == 143, p.stderr[-3000:]
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 3
    assert f"[h3o] stopped by SIGTERM: {last} holds step 3 " in p.stderr
    run("h3o.fit", *args, "--resume", "trainer.max_steps=5", "--no-eval")
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 5
    with open(run_dir / "csv" / "metrics.csv", newline="") as f:
        assert sorted(int(r["step"]) for r in csv.DictReader(f) if r.get("train/total")) == [0, 1, 2, 3, 4]


def test_last_checkpoint_on_sigterm(tmp_path):
    """LastCheckpoint with a stand-in trainer (ckpt_every_n_steps=0): normally step 5's end writes nothing
    new; with SIGTERM received it writes step 5 at once; a state refused as non-finite keeps the last
    one; a SIGTERM outside a step's end (in a validation) writes the pending state."""
    from types import SimpleNamespace

    from h3o.train.trainer import LastCheckpoint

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
