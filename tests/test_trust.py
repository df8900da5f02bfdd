"""Trust: checkpoints that cannot run code or carry NaN, resumable CSV history, config and data errors
without tracebacks, per-epoch augmentation in workers. Everything here runs in-process on a
hand-written prepared dataset of 2 samples (no data generation, no training)."""

import csv
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from h3o.config.load import load_config
from h3o.config.schema import to_object
from h3o.core.structured import ConfigError
from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE
from h3o.data.prepared import (
    DatasetMeta,
    load_raw_sample,
    write_labels2d,
    write_meta,
    write_occ_labels,
    write_sample_json,
    write_split,
)

ROOT = Path(__file__).resolve().parents[1]
H, W, h, w = 48, 88, 24, 44


class Evil:
    """Unpickling this runs ``touch <path>``: the payload of a malicious checkpoint."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def overrides(tmp: Path) -> list[str]:
    return [
        f"data.root={tmp / 'data'}", "data.synthetic=null", "data.num_workers=0", "data.limit_val=2",
        "model.backbone.channels=8", "model.occ_head.channels=8", "model.occ_head.num_blocks=1",
        "model.class_weighting=none", "trainer.progress_bar=false", f"out_dir={tmp / 'runs'}", "name=t",
    ]


def make_dataset(root: Path, tokens=("s0", "s1")) -> None:
    """A prepared dataset on conf/synthetic.yaml's grid (64 x 64 x 8), one camera per sample."""
    meta = DatasetMeta("trust", list(OCC3D_CLASSES), OCC3D_FREE, [-25.6, -25.6, -1.0], [25.6, 25.6, 5.4], 0.8, ["front"])
    write_meta(root, meta)
    rng = np.random.default_rng(0)
    K = [[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]]
    cam2ego = [[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]  # looks along ego x
    for t in tokens:
        d = root / "samples" / t
        d.mkdir(parents=True)
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(d / "front.png")
        sem = np.full(meta.grid_shape, OCC3D_FREE, np.uint8)
        sem[:, :, 0] = 11
        write_occ_labels(d / "labels.npz", sem, np.ones_like(sem), np.ones_like(sem))
        Kl = np.array(K, np.float32) * [[0.5], [0.5], [1]]
        write_labels2d(d / "labels2d.npz", np.full((1, h, w), 5.0), np.full((1, h, w), 11), np.zeros((1, 3, h, w)), Kl[None])
        write_sample_json(root, t, [{"name": "front", "image": "front.png", "image_size": [H, W], "cam2img": K, "cam2ego": cam2ego}])
    for split in ("train", "val"):
        write_split(root, split, list(tokens))


@pytest.fixture()
def setup(tmp_path, monkeypatch):
    """(tmp, cfg, path of a valid checkpoint of the config's network)."""
    monkeypatch.chdir(ROOT)
    make_dataset(tmp_path / "data")
    cfg = to_object(load_config(["conf/synthetic.yaml"], overrides(tmp_path)))
    from h3o.train.run import build_module

    module = build_module(cfg)
    ckpt = tmp_path / "good.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "global_step": 0}, ckpt)
    return tmp_path, cfg, ckpt


def evil_copy(ckpt: Path, out: Path, marker: Path) -> Path:
    ck = torch.load(ckpt, weights_only=True)
    ck["hyper_parameters"]["note"] = Evil(marker)
    torch.save(ck, out)
    return out


def run_main(main, argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    return e.value.code, capsys.readouterr().err


# --------------------------------------------------------------------------------- unsafe checkpoints


def test_malicious_checkpoint_payload_is_live(setup, tmp_path):
    """The test payload really runs under weights_only=False (so the refusals below mean something)."""
    _, _, good = setup
    marker = tmp_path / "pwned"
    bad = evil_copy(good, tmp_path / "evil.ckpt", marker)
    torch.load(bad, weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("command", ["evaluate", "predict", "export", "fit --resume"])  # viz: evaluate --viz
def test_malicious_checkpoint_runs_nothing(setup, tmp_path, capsys, command):
    tmp, _, good = setup
    marker = tmp_path / "pwned"
    conf = ["--conf", "conf/synthetic.yaml", *overrides(tmp)]
    if command == "fit --resume":
        last = tmp / "runs" / "t" / "checkpoints" / "last.ckpt"
        last.parent.mkdir(parents=True)
        evil_copy(good, last, marker)
        from h3o.fit import main

        code, err = run_main(main, [*conf, "--resume"], capsys)
    else:
        bad = str(evil_copy(good, tmp_path / "evil.ckpt", marker))
        if command == "evaluate":
            from h3o.evaluate import main

            code, err = run_main(main, [*conf, "--ckpt", bad, "--viz", "1"], capsys)  # viz reads the same module
        elif command == "predict":
            from h3o.predict import main

            code, err = run_main(main, [*conf, "--ckpt", bad, "--out", str(tmp_path / "pred")], capsys)
        else:
            from h3o.export import main

            code, err = run_main(main, [*conf, "--ckpt", bad, "--out", str(tmp_path / "m.onnx")], capsys)
    assert not marker.exists()
    assert code == 1 and "refusing checkpoint" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_lightning_own_resume_load_is_weights_only(setup, tmp_path, monkeypatch):
    """Even past h3o's own check, Lightning's torch.load of the resumed file unpickles no objects."""
    import pickle

    from h3o import fit
    from h3o.train import run as training

    tmp, _, good = setup
    marker = tmp_path / "pwned"
    last = tmp / "runs" / "t" / "checkpoints" / "last.ckpt"
    last.parent.mkdir(parents=True)
    evil_copy(good, last, marker)
    monkeypatch.setattr(training, "read_compatible", lambda path, model_cfg: {"global_step": 1})
    with pytest.raises(pickle.UnpicklingError):
        fit.main(["--conf", "conf/synthetic.yaml", *overrides(tmp), "--resume", "--debug", "trainer.accelerator=cpu", "trainer.devices=1"])
    assert not marker.exists()


# ------------------------------------------------------------------------------ non-finite checkpoints


@pytest.mark.parametrize("command", ["evaluate", "predict", "export"])
def test_nonfinite_checkpoint_is_refused_naming_the_tensor(setup, tmp_path, capsys, command):
    tmp, _, good = setup
    ck = torch.load(good, weights_only=True)
    name = next(k for k in ck["state_dict"] if k.endswith("running_var"))
    ck["state_dict"][name][0] = float("inf")
    bad = tmp_path / "inf.ckpt"
    torch.save(ck, bad)
    conf = ["--conf", "conf/synthetic.yaml", *overrides(tmp), "--ckpt", str(bad)]
    from h3o import evaluate, export, predict

    main = {"evaluate": evaluate.main, "predict": predict.main, "export": export.main}[command]
    extra = {"evaluate": [], "predict": ["--out", str(tmp_path / "p")], "export": ["--out", str(tmp_path / "m.onnx")]}[command]
    code, err = run_main(main, [*conf, *extra], capsys)
    assert code == 1 and name in err and "non-finite" in err


def test_all_finite_answers_as_the_elementwise_check():
    """The sum's shortcut: NaN, +Inf, -Inf and both infinities are caught; finite values whose sum overflows
    (3e38 + 3e38 in float32, 6e4 + 6e4 in float16) are finite; a NaN among the overflowing ones is not."""
    from h3o.lit.checkpoints import all_finite, nonfinite_tensors

    for bad in (float("nan"), float("inf"), -float("inf")):
        assert not all_finite(torch.tensor([1.0, bad, 2.0]))
    assert not all_finite(torch.tensor([float("inf"), -float("inf")]))
    assert all_finite(torch.tensor([3e38, 3e38], dtype=torch.float32))
    assert all_finite(torch.tensor([6e4, 6e4], dtype=torch.float16))
    assert not all_finite(torch.tensor([3e38, 3e38, float("nan")]))
    assert all_finite(torch.zeros(0)) and all_finite(torch.randn(7, 5).double())
    assert nonfinite_tensors({"a": torch.ones(3), "b": [torch.tensor([3e38, 3e38]), torch.tensor([float("nan")])]}) == ["b.1"]


def _bn_module(cfg):
    from h3o.train.run import build_module

    module = build_module(cfg)
    module.train()
    bn = next(m for m in module.modules() if isinstance(m, torch.nn.BatchNorm2d))
    return module, bn


@pytest.mark.parametrize("loss", [float("nan"), 1.0])
def test_rejected_step_leaves_batchnorm_statistics(setup, monkeypatch, loss):
    """A NaN loss, or a finite loss with overflowing BatchNorm statistics: the step is skipped and the
    statistics are as before the forward pass."""
    _, cfg, _ = setup
    cfg.optim.on_nonfinite = "skip"
    module, bn = _bn_module(cfg)
    before = {k: v.clone() for k, v in module.named_buffers() if v is not None}

    def fake_losses(batch, render=True, counts=None):  # a forward pass that overflows the BatchNorm statistics
        bn(torch.full((2, bn.num_features, 2, 2), 1e30) * torch.tensor([1.0, -1.0]).view(2, 1, 1, 1))
        return {"occ": torch.tensor(loss), "total": torch.tensor(loss)}

    monkeypatch.setattr(module, "compute_losses", fake_losses)
    with pytest.warns(UserWarning, match="step skipped"):
        assert module.training_step({"token": ["a"]}, 0) is None
    for k, v in module.named_buffers():
        if v is not None:
            assert torch.equal(v, before[k]), k
    cfg.optim.on_nonfinite = "raise"
    with pytest.raises(FloatingPointError, match="last checkpoint"):
        module.training_step({"token": ["a"]}, 0)
    assert torch.equal(bn.running_var, before[next(k for k in before if k.endswith("running_var"))])


def test_checkpoint_with_nonfinite_buffer_is_not_written(setup):
    _, cfg, _ = setup
    module, bn = _bn_module(cfg)
    bn.running_var[0] = float("inf")
    with pytest.raises(FloatingPointError, match="running_var"):
        module.on_save_checkpoint({"state_dict": module.state_dict(), "optimizer_states": []})


# --------------------------------------------------------------------------------------- CSV history


def _write_rows(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = ["epoch", "step", "train/total", "val/miou"]
    with open(path, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys)
        wr.writeheader()
        wr.writerows(rows)


def test_resumed_csv_keeps_history_up_to_the_checkpoint(tmp_path):
    from h3o.train.trainer import ResumableCSVLogger

    rows = [{"epoch": s // 4, "step": s, "train/total": 1.0 + s} for s in range(7)]
    rows.insert(4, {"epoch": 0, "step": 3, "val/miou": 10.0})  # epoch 0's validation, logged at step 3
    path = tmp_path / "csv" / "metrics.csv"
    _write_rows(path, rows)
    logger = ResumableCSVLogger(tmp_path, resume_step=4)  # killed after step 6, last.ckpt at step 4
    logger.log_metrics({"val/miou": 10.0, "epoch": 0}, step=3)  # Lightning re-runs that validation: not twice
    logger.log_metrics({"train/total": 9.0, "epoch": 1}, step=4)
    got = list(csv.DictReader(open(path)))
    assert [(r["step"], bool(r["train/total"])) for r in got] == [
        ("0", True), ("1", True), ("2", True), ("3", True), ("3", False), ("4", True),
    ]
    assert got[-1]["train/total"] == "9.0"  # the resumed run's value for step 4, not the dropped one


def test_fresh_csv_logger_starts_a_new_file(tmp_path):
    from h3o.train.trainer import ResumableCSVLogger

    path = tmp_path / "csv" / "metrics.csv"
    _write_rows(path, [{"epoch": 0, "step": 0, "train/total": 1.0}])
    logger = ResumableCSVLogger(tmp_path, resume_step=None)
    logger.log_metrics({"train/total": 2.0}, step=0)
    assert [r["train/total"] for r in csv.DictReader(open(path))] == ["2.0"]


# --------------------------------------------------------------------------------------- config values


@pytest.mark.parametrize(
    "override, needle",
    [
        ("model.renderer.step_ratio=-0.5", "model.renderer.step_ratio must be > 0"),
        ("optim.on_nonfinite=ignore", "optim.on_nonfinite must be"),
        ("model.occ_mask=everything", "model.occ_mask must be"),
        ("model.class_weighting=inverse", "model.class_weighting must be"),
        ("model.grid.voxel_size=0.7", "model.grid."),
        ("model.aux.semantics.alpha=0", "model.aux.semantics.alpha must be in (0, 1]"),
        ("model.aux.semantics_dense.alpha=0", "model.aux.semantics_dense.alpha must be in (0, 1]"),
        ("data.transform.flip_prob=2", "data.transform.flip_prob must be in [0, 1]"),
        ("data.synthetic.train=-1", "data.synthetic.train"),
        ("trainer.ckpt_every_n_steps=-1", "trainer.ckpt_every_n_steps"),
    ],
)
def test_config_values_checked_at_load(override, needle, monkeypatch):
    monkeypatch.chdir(ROOT)
    with pytest.raises(ConfigError, match=None) as e:
        load_config(["conf/synthetic.yaml"], [override])
    assert needle in str(e.value)


def test_bad_config_value_fails_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    from h3o.fit import main

    argv = ["--conf", "conf/synthetic.yaml", f"data.root={tmp_path / 'data'}", f"out_dir={tmp_path / 'runs'}", "model.renderer.step_ratio=-0.5"]
    code, err = run_main(main, argv, capsys)
    assert code == 2 and "model.renderer.step_ratio" in err and "Traceback" not in err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()


# ----------------------------------------------------------------------------------------- data errors


def _corrupt(kind: str, d: Path) -> str:
    """Damage sample folder ``d``; returns the file name the error must mention."""
    if kind == "truncated labels.npz":
        b = (d / "labels.npz").read_bytes()
        (d / "labels.npz").write_bytes(b[: len(b) // 2])
        return "labels.npz"
    if kind == "random labels2d.npz":
        (d / "labels2d.npz").write_bytes(np.random.default_rng(1).bytes(4000))
        return "labels2d.npz"
    if kind == "truncated png":
        b = (d / "front.png").read_bytes()
        (d / "front.png").write_bytes(b[: len(b) // 2])
        return "front.png"
    if kind == "wrong label shape":
        write_occ_labels(d / "labels.npz", *(np.zeros((64, 64, 4), np.uint8),) * 3)
        return "semantics"
    if kind == "wrong 2D label shape":
        write_labels2d(d / "labels2d.npz", np.ones((1, h, w)), np.ones((1, h, w + 1)), np.zeros((1, 3, h, w)), np.eye(3)[None])
        return "labels2d.npz"
    if kind == "bad calibration":
        import json

        sj = json.loads((d / "sample.json").read_text())
        sj["cameras"][0]["cam2ego"][0][0] = 3.0
        (d / "sample.json").write_text(json.dumps(sj))
        return "camera front"
    raise AssertionError(kind)


KINDS = ["truncated labels.npz", "random labels2d.npz", "truncated png", "wrong label shape", "wrong 2D label shape", "bad calibration"]


@pytest.mark.parametrize("kind", KINDS)
def test_reader_names_sample_and_file(tmp_path, kind):
    make_dataset(tmp_path)
    from h3o.data.prepared import read_meta

    needle = _corrupt(kind, tmp_path / "samples" / "s1")
    load_raw_sample(tmp_path, "s0", read_meta(tmp_path))  # the intact one still reads
    with pytest.raises(ValueError) as e:
        load_raw_sample(tmp_path, "s1", read_meta(tmp_path))
    msg = str(e.value)
    assert "sample s1" in msg and needle in msg and "pickled" not in msg


@pytest.mark.parametrize("kind", ["random labels2d.npz", "wrong label shape"])
def test_predict_reports_data_error_in_one_line(setup, tmp_path, capsys, kind):
    tmp, _, good = setup
    _corrupt(kind, tmp / "data" / "samples" / "s1")
    from h3o.predict import main

    code, err = run_main(main, ["--conf", "conf/synthetic.yaml", *overrides(tmp), "--ckpt", str(good), "--out", str(tmp_path / "p")], capsys)
    lines = [l for l in err.replace("\r", "\n").splitlines() if l.strip() and not l.startswith("predict:")]  # minus tqdm
    assert code == 1 and "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error: sample s1")
    with pytest.raises(ValueError):  # --debug shows the real exception
        main(["--conf", "conf/synthetic.yaml", *overrides(tmp), "--ckpt", str(good), "--out", str(tmp_path / "p2"), "--debug"])


def test_evaluate_does_not_need_an_intact_training_split(setup, tmp_path, capsys):
    tmp, _, good = setup
    from h3o.data.prepared import write_split

    make_dataset(tmp / "data2", tokens=("s0", "s1", "t0"))
    _corrupt("truncated labels.npz", tmp / "data2" / "samples" / "t0")
    write_split(tmp / "data2", "train", ["t0"])
    write_split(tmp / "data2", "val", ["s0", "s1"])
    from h3o.evaluate import main

    res = main(["--conf", "conf/synthetic.yaml", *overrides(tmp), f"data.root={tmp / 'data2'}", "--ckpt", str(good), "--no-rayiou"])
    err = capsys.readouterr().err
    assert res["num_samples"] == 2 and "baseline skipped" in err and "sample t0" in err
    assert res.get("baseline") is None


def test_evaluate_describes_the_training_split_the_checkpoint_saw(setup, capsys):
    """A checkpoint of a run trained on 2D labels only (its config.yaml: data.occ_label_fraction=0) scored
    under a config that keeps every 3D label: the training-split counts and the height baseline follow the
    checkpoint's run, not the command's data config."""
    import shutil

    from omegaconf import OmegaConf

    tmp, cfg, good = setup
    run = tmp / "runs" / "two_d"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(good, run / "checkpoints" / "last.ckpt")
    trained = OmegaConf.merge(OmegaConf.structured(cfg), {"data": {"occ_label_fraction": 0.0}})
    (run / "config.yaml").write_text(OmegaConf.to_yaml(trained))
    from h3o.evaluate import main

    args = ["--conf", "conf/synthetic.yaml", *overrides(tmp), "--no-rayiou"]
    res = main([*args, "--ckpt", str(run / "checkpoints" / "last.ckpt")])
    out = capsys.readouterr().out
    assert res["train_samples"] == {"samples": 2, "with_3d_labels": 0} and "baseline" not in res
    assert "data.occ_label_fraction=0.0" in out and "height baseline skipped" in out
    alone = main([*args, "--ckpt", str(good)])  # no run folder around it: the command's data config
    assert alone["train_samples"] == {"samples": 2, "with_3d_labels": 2} and "baseline" in alone
    assert alone["miou"] == res["miou"]  # the same weights, the same validation scores


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
@pytest.mark.parametrize("command, key", [("view", "--device"), ("predict", "--device"), ("evaluate", "trainer.accelerator")])
def test_a_cuda_device_without_a_gpu_is_refused_naming_its_key(setup, tmp_path, capsys, command, key):
    tmp, _, good = setup
    from h3o import evaluate, predict, view

    conf = ["--conf", "conf/synthetic.yaml", *overrides(tmp), "--ckpt", str(good)]
    argv = {"view": [*conf, "--out", str(tmp_path / "v"), "--device", "cuda"],
            "predict": [*conf, "--out", str(tmp_path / "p"), "--device", "cuda"],
            "evaluate": [*conf, "trainer.accelerator=gpu"]}[command]
    code, err = run_main({"view": view.main, "predict": predict.main, "evaluate": evaluate.main}[command], argv, capsys)
    assert code == 2 and err.startswith(f"error: {key}") and "no GPU" in err, err


# -------------------------------------------------------------------------------- epochs in workers


class _EpochProbe(torch.utils.data.Dataset):
    """Returns the epoch its transform was told, as seen by whichever process reads the item."""

    class _T:
        epoch = 0

        def set_epoch(self, e):
            self.epoch = e

    def __init__(self):
        self.transform = self._T()

    def __len__(self):
        return 3

    def __getitem__(self, i):
        return torch.tensor([self.transform.epoch, i])


@pytest.mark.parametrize("persistent", [False, True])
def test_workers_see_the_epoch(persistent):
    from h3o.data.datamodule import EpochDataset, EpochSampler

    sampler = EpochSampler(3, shuffle=True, seed=0)
    loader = torch.utils.data.DataLoader(EpochDataset(_EpochProbe()), sampler=sampler, num_workers=1, persistent_workers=persistent)
    orders = []
    for epoch in range(3):
        sampler.set_epoch(epoch)
        got = torch.cat(list(loader))
        assert got[:, 0].tolist() == [epoch] * 3
        assert sorted(got[:, 1].tolist()) == [0, 1, 2]
        orders.append(got[:, 1].tolist())
    assert len({tuple(o) for o in orders}) > 1  # the shuffle differs per epoch too


def test_seeded_augmentation_differs_per_epoch(tmp_path):
    from h3o.data.datamodule import EpochDataset
    from h3o.data.dataset import PreparedDataset
    from h3o.data.transforms import Transform, TransformConfig

    make_dataset(tmp_path)
    tc = TransformConfig(brightness=0.5, contrast=0.5, seed=3)
    ds = EpochDataset(PreparedDataset(tmp_path, "train", Transform(tc, train=True)))
    a0, a0b, a1 = ds[(0, 0)]["images"], ds[(0, 0)]["images"], ds[(1, 0)]["images"]
    assert torch.equal(a0, a0b) and not torch.equal(a0, a1)


def test_resume_drops_best_checkpoints_written_after_it(tmp_path):
    """A kill between a new best-*.ckpt and the next last.ckpt: the resume removes the untracked best
    (its validation runs again) instead of leaving best-...-v1.ckpt beside it."""
    from h3o.train.folder import drop_untracked_best

    for name in ("best-epoch=000-step=000004.ckpt", "best-epoch=001-step=000008.ckpt", "last.ckpt"):
        (tmp_path / name).write_bytes(b"x")
    known = str(tmp_path / "best-epoch=000-step=000004.ckpt")
    ck = {"callbacks": {"ModelCheckpoint{'monitor': 'val/miou', 'mode': 'max'}": {"best_k_models": {known: 1.0}, "best_model_path": known}}}
    drop_untracked_best(ck, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best-epoch=000-step=000004.ckpt", "last.ckpt"]


def test_folder_under_a_dangling_link_names_the_link(tmp_path):
    from h3o.core.io import atomic_write_text, make_dir
    from h3o.data.synthetic import SyntheticConfig, generate

    link = tmp_path / "data"
    link.symlink_to(tmp_path / "gone")
    with pytest.raises(FileNotFoundError, match=r"data is a link to .*gone, which does not exist"):
        make_dir(link / "synthetic_cpu")
    with pytest.raises(FileNotFoundError, match="gone"):
        atomic_write_text(link / "x" / "meta.json", "{}")
    with pytest.raises(FileNotFoundError, match="gone"):
        generate(SyntheticConfig(), link / "synthetic_cpu")
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="file is a file"):
        make_dir(tmp_path / "file" / "sub")
    (tmp_path / "gone").mkdir()
    assert make_dir(link / "synthetic_cpu").is_dir()
