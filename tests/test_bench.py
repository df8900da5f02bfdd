"""The efficiency bench: MAC counts against hand counts, the report files, memory, fast paths vs fp32."""

import dataclasses
import json
import math

import pytest
import torch
from omegaconf import OmegaConf
from torch import nn

from h3o.bench.counting import count_macs, count_train_macs, model_macs, train_step_macs
from h3o.bench.inputs import label_stats, synthetic_inputs, synthetic_train_batch
from h3o.bench.measure import autocast_ctx, build_net, run_job, spec_for
from h3o.model.net import H3ONet, ModelConfig

TINY = {
    "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
    "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
    "occ_head": {"channels": 8, "num_blocks": 1},
    "renderer": {"ray_chunk": 512},
}


def tiny_cfg(**over) -> ModelConfig:
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), TINY, over))


def test_lone_conv3d_and_linear_macs_by_hand():
    conv = nn.Conv3d(4, 8, 3, padding=1, bias=False)
    x = torch.zeros(1, 4, 10, 10, 6, device="meta")
    conv = conv.to("meta")
    assert count_macs(lambda: conv(x))["macs_conv"] == 8 * 4 * 27 * 10 * 10 * 6
    lin = nn.Linear(16, 5).to("meta")
    assert count_macs(lambda: lin(torch.zeros(7, 16, device="meta")))["macs_conv"] == 7 * 16 * 5


def test_training_macs_by_hand():
    """A convolution's backward costs its forward once per gradient: the weight's, and the input's where
    the input needs one (not for the images). The step count is of the training-mode network, so it
    contains the forward count of the same batch."""
    conv = nn.Conv3d(4, 8, 3, padding=1, bias=False).to("meta")
    fwd = 8 * 4 * 27 * 10 * 10 * 6
    x = torch.zeros(1, 4, 10, 10, 6, device="meta")
    assert count_train_macs(lambda: conv(x)) == 2 * fwd
    assert count_train_macs(lambda: conv(x.requires_grad_())) == 3 * fwd
    cfg = tiny_cfg()
    step, fwd2 = train_step_macs(cfg, 2, 2, (32, 64)), model_macs(cfg, 2, (32, 64))["macs_conv"]
    assert 2 * 2 * fwd2 < step < 3 * 2 * fwd2


def test_model_macs_are_backbone_plus_hand_counted_3d_part():
    """Everything after the backbone by hand: projection and view-mean matmuls, 1x1 stem, 3x3x3 blocks, classifier."""
    cfg = tiny_cfg()
    N, H, W = 2, 32, 64
    total = model_macs(cfg, N, (H, W))
    with torch.device("meta"):
        net = H3ONet(cfg)
        bb = count_macs(lambda: net.backbone(torch.zeros(N, 3, H, W)))["macs_conv"]
    V = math.prod(cfg.grid.shape)  # 16 x 16 x 4
    C, K = 8, 18
    projection = N * 9 + 2 * N * V * 9  # ego2cam R^T t per camera; R p and K p per (camera, voxel)
    hand = projection + N * C * V + C * C * V + 2 * 27 * C * C * V + C * K * V
    assert total["macs_conv"] == bb + hand


def test_sampling_macs_match_hand_count():
    cfg = tiny_cfg()
    m = model_macs(cfg, 2, (32, 64))
    # lifter: 4 bilinear taps x 8 channels for each of 2 cameras x 16*16*4 voxels
    assert m["macs_sampling_by_op"]["aten.grid_sampler_2d.default"] == 4 * 8 * 2 * 16 * 16 * 4
    # FPN fusion: the stride-16 map (2 x 8 x 2 x 4) resized bilinearly to stride 8 (4 x 8): 4 taps each
    assert m["macs_sampling_by_op"]["aten.upsample_bilinear2d.default"] == 4 * 2 * 8 * 4 * 8
    assert m["macs_sampling"] == 65536 + 4 * 2 * 8 * 4 * 8


def test_synthetic_labels_are_lidar_sparse_and_normals_dense():
    cfg = tiny_cfg()
    b = synthetic_train_batch(cfg, 6, (32, 64), (24, 48), lidar_fraction=0.07)
    s = label_stats(b)
    assert 0.04 < s["depth_fraction"] < 0.10 and s["semantics_fraction"] == s["depth_fraction"]
    assert 0.4 < s["normals_fraction"] < 0.8  # everything but the sky
    n = b["normals"][0]  # (N, 3, h, w)
    hit = (n != 0).any(dim=1)
    assert torch.allclose(n.norm(dim=1)[hit], torch.ones(int(hit.sum())), atol=1e-5)
    # the ground below the front camera: normal points up = camera -y, towards the camera
    assert n[0, :, -1, 24].tolist() == pytest.approx([0.0, -1.0, 0.0], abs=0.05)
    # labelled depths are positive and within the wall radius range along camera z
    d = b["depth"][b["depth"] > 0]
    assert d.min() > 0 and d.max() < 31


def test_training_step_on_a_prepared_dataset_at_its_label_density(tmp_path):
    """Where data.root holds the model's grid the timed step trains on the dataset's first data.batch_size
    samples at the configured ray count: rays = batch x rays_per_sample, label shares those of the samples."""
    from h3o.bench.inputs import dataset_train_batch
    from h3o.bench.measure import train_job
    from h3o.bench.run import training_data
    from h3o.config.schema import Config
    from h3o.data.aux_labels import DEFAULT_LABELS
    from h3o.data.synthetic import SyntheticConfig, ensure_dataset

    root = tmp_path / "syn"
    ensure_dataset(SyntheticConfig(train=2, val=1, image_size=[48, 88], label_size=[24, 44]), root)
    model = tiny_cfg(grid={"range_min": [-25.6, -25.6, -1.0], "range_max": [25.6, 25.6, 5.4], "voxel_size": 0.8})
    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(Config), {"data": {"root": str(root), "batch_size": 2}}))
    data = training_data(cfg, model)
    assert data["root"] == str(root) and data["batch_size"] == 2 and training_data(cfg, tiny_cfg()) is None  # other grid
    batch = dataset_train_batch(data, DEFAULT_LABELS)
    assert batch["images"].shape[:2] == (2, 6) and batch["token"] == ["syn_train_000000", "syn_train_000001"]
    out = train_job(spec_for(model, image_size=[48, 88], label_size=[1, 1], n_cams=6, device="cpu", amp="none",
                             repeats=1, data=data, rays_per_sample=64))
    assert out["num_rays"] == 2 * 64 and out["batch_size"] == 2 and out["label_size"] == [24, 44]
    assert out["labels"] == pytest.approx(label_stats(batch)) and out["labels"]["depth_fraction"] > 0.2  # not the 7 % of the synthetic batch
    assert "the first 2 sample(s) of" in out["batch_from"] and out["train_step_s_aux"] > 0


def test_bench_quick_writes_json_markdown_and_plot(tmp_path):
    from h3o.bench.__main__ import main

    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": TINY}))
    out = tmp_path / "out"
    res = main(["--conf", str(conf), "--quick", "--no-isolate", "--no-onnx", "--json", str(out / "b.json"),
                "--md", str(out / "b.md"), "--plot", str(out / "b.png")])
    d = json.loads((out / "b.json").read_text())
    ints = ["macs_conv", "macs_sampling", "params", "peak_mem_bytes"]
    floats = ["latency_s", "train_step_ratio_aux_vs_3d", "peak_matmul_macs_per_s", "achieved_macs_per_s"]
    for k in ints:
        assert isinstance(d[k], int) and d[k] >= 0, k
    for k in floats:
        assert isinstance(d[k], float) and math.isfinite(d[k]) and d[k] > 0, k
    assert "CPU" in d["device"] and "threads" in d["device"]
    assert d["macs_conv"] == model_macs(tiny_cfg(), 6, (32, 64))["macs_conv"]
    assert d["achieved_macs_per_s"] == pytest.approx(d["macs_conv"] / d["latency_s"])
    assert set(d["stage_share"]) == {"backbone", "lifter", "occ_head"} and 0.5 < sum(d["stage_share"].values()) <= 1.0
    assert d["train"]["num_rays"] > 0 and d["train"]["train_step_s_aux"] > 0
    assert [s["grid_shape"] for s in d["scaling"]] == [[16, 16, 4], [8, 8, 2], [16, 16, 4]]
    assert [s["image_size"] for s in d["scaling"]] == [[32, 64], [32, 64], [32, 32]]
    assert "targets" not in d  # the result holds measurements only
    md = (out / "b.md").read_text()
    assert "| resnet18 |" in md and "Ratio aux / 3D-only" in md and "| 8x8x2 |" in md
    # the aux row and the label shares name the enabled heads, from what the training job reports
    assert d["train"]["heads"] == ["depth", "semantics", "normals"] and set(d["train"]["labels"]) == {"depth_fraction", "semantics_fraction", "normals_fraction"}
    assert "| + depth, semantics, normals, every labelled pixel (" in md and "a synthetic batch of 1" in md
    assert f"normals {100 * d['train']['labels']['normals_fraction']:.1f}%" in md
    assert (out / "b.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert res["macs_conv"] == d["macs_conv"]
    assert d["fold_bn"] is True and "batch norms folded into the convolutions" in md


def test_build_net_folds_the_norms_only_when_asked():
    from torch import nn

    def norms(net):
        return sum(isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)) for m in net.modules())

    assert norms(build_net(tiny_cfg())) > 0 and norms(build_net(tiny_cfg(), fold_bn=True)) == 0


def test_isolated_memory_covers_the_live_tensors():
    """In a fresh process the peak RSS increase of one inference is at least its output + lifted volume."""
    cfg = tiny_cfg(grid={"voxel_size": 0.4})  # 64 x 64 x 16
    r = run_job("inference", spec_for(cfg, n_cams=2, image_size=[32, 64], device="cpu", repeats=1, warmup=1), isolate=True)
    V = 64 * 64 * 16
    assert r["peak_mem_bytes"] >= (18 + 8) * V * 4
    assert r["peak_mem_bytes"] < 2e9
    assert "RSS" in r["peak_mem_method"] or "maxrss" in r["peak_mem_method"]


# ------------------------------------------------------------------ fast paths against the fp32 path
def test_channels_last_3d_equals_plain_layout():
    a = build_net(tiny_cfg(occ_head={"channels_last": True}))
    b = build_net(tiny_cfg(occ_head={"channels_last": False}))
    b.load_state_dict(a.state_dict())
    x = synthetic_inputs(2, (32, 64))
    with torch.no_grad():
        la, lb = a(*x), b(*x)
    assert torch.allclose(la, lb, atol=1e-5, rtol=1e-5)


def test_lifter_chunking_equals_one_chunk():
    a = build_net(tiny_cfg(lifter={"chunk": 0}))
    b = build_net(tiny_cfg(lifter={"chunk": 100}))
    b.load_state_dict(a.state_dict())
    x = synthetic_inputs(2, (32, 64))
    with torch.no_grad():
        assert torch.allclose(a(*x), b(*x), atol=1e-5, rtol=1e-5)


def test_bf16_autocast_close_to_fp32_and_projection_stays_fp32():
    net = build_net(tiny_cfg())
    x = synthetic_inputs(2, (32, 64))
    with torch.no_grad():
        ref = net(*x)
        with autocast_ctx("cpu", "bf16"):
            low = net(*x)
            vol_bf16 = net.lifter(torch.ones(1, 2, 8, 4, 8), x[2], x[1] / 8)
    assert low.dtype == torch.bfloat16
    err = (low.float() - ref).abs().max() / ref.abs().max()
    assert err < 0.1, err
    assert (low.float().argmax(1) == ref.argmax(1)).float().mean() > 0.9
    # constant features: the lifted value is exactly 1 wherever a camera sees the voxel; with a bf16
    # projection (0.25 m at 40 m) the visibility mask, not the value, would go wrong
    with torch.no_grad():
        vol_fp32 = net.lifter(torch.ones(1, 2, 8, 4, 8), x[2], x[1] / 8)
    assert torch.equal(vol_bf16.float() > 0, vol_fp32 > 0)


def test_compiled_stages_equal_eager():
    net = build_net(tiny_cfg())
    comp = build_net(tiny_cfg(), compile=True, compile_backend="eager")
    x = synthetic_inputs(1, (32, 64))
    with torch.no_grad():
        assert torch.allclose(comp(*x), net(*x), atol=1e-5)


def test_only_the_named_stages_are_compiled():
    from torch._dynamo.eval_frame import OptimizedModule

    net = build_net(tiny_cfg(), compile=["backbone"], compile_backend="eager")
    assert isinstance(net.backbone, OptimizedModule)
    assert not isinstance(net.lifter, OptimizedModule) and not isinstance(net.occ_head, OptimizedModule)
    x = synthetic_inputs(1, (32, 64))
    with torch.no_grad():
        assert torch.allclose(net(*x), build_net(tiny_cfg())(*x), atol=1e-5)
    with pytest.raises(ValueError, match="unknown stage"):
        build_net(tiny_cfg(), compile=["neck"])


# ------------------------------------------------------------------ dtype-matched peak, agreement, ONNX Runtime
def test_agreement_known_answer():
    from h3o.bench.measure import agreement

    ref = torch.zeros(1, 3, 2, 2, 1)
    ref[0, 0, 0, 0], ref[0, 1, 0, 1], ref[0, 2, 1, 0], ref[0, 2, 1, 1] = 1.0, 1.0, 1.0, 1.0
    low = ref.clone().bfloat16()
    low[0, 0, 1, 1] = 2.0  # voxel (1, 1): argmax 2 -> 0
    a = agreement(low, ref)
    assert a["agreement_vs_fp32"] == 0.75 and a["max_abs_logit_diff_vs_fp32"] == 2.0


def test_bf16_summary_comes_from_the_bf16_row_not_the_fp32_run():
    """An fp32 run's own agreement is 1 by construction: the bf16 summary reads the bf16 row (the
    run's own under --amp bf16, its side-by-side row otherwise) and is None without one."""
    from h3o.bench.markdown import bf16_summary

    fp = {"latency_s": 6.0, "peak_mem_bytes": 1.1e9, "agreement_vs_fp32": 1.0}
    bf = {"latency_s": 2.0, "peak_mem_bytes": 0.8e9, "agreement_vs_fp32": 0.98}
    both = bf16_summary({"none": fp, "bf16": bf})
    assert both == {"bf16_agreement_vs_fp32": 0.98, "bf16_peak_mem_bytes": 0.8e9, "bf16_speedup_vs_fp32": 3.0}
    alone = bf16_summary({"none": fp})
    assert alone == dict.fromkeys(both)
    assert bf16_summary({"bf16": bf})["bf16_speedup_vs_fp32"] is None


def test_build_net_loads_checkpoint_weights(tmp_path, bf16_as_native):
    """--ckpt: the bench's network carries the checkpoint's weights, not the seeded init."""
    from dataclasses import asdict

    from h3o.lit.module import H3OModule, OptimConfig

    cfg = tiny_cfg()
    torch.manual_seed(123)
    module = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    ck = tmp_path / "m.ckpt"
    torch.save({"hyper_parameters": {"model": asdict(cfg), "optim": asdict(OptimConfig()), "free_id": 17,
                                     "class_names": [str(i) for i in range(18)]},
                "state_dict": module.state_dict()}, ck)
    net = build_net(cfg, ckpt=str(ck))
    seeded = build_net(cfg)
    w = "occ_head.classifier.weight"
    assert torch.equal(net.state_dict()[w], module.net.state_dict()[w])
    assert not torch.equal(seeded.state_dict()[w], module.net.state_dict()[w])
    # the bench takes the checkpoint's model config over the conf's (here: 8 channels, not 16)
    from h3o.bench.__main__ import main

    conf = tmp_path / "tiny.yaml"
    model16 = {**TINY, "backbone": {**TINY["backbone"], "channels": 16}, "occ_head": {"channels": 16, "num_blocks": 1}}
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": model16}))
    res = main(["--conf", str(conf), "--ckpt", str(ck), "--quick", "--no-isolate", "--no-train", "--no-scaling",
                "--no-onnx", "--amp", "bf16"])
    assert res["channels"] == 8 and res["weights"] == str(ck)
    assert res["macs_conv"] == model_macs(cfg, 6, (32, 64))["macs_conv"]
    assert 0.9 < res["agreement_vs_fp32"] <= 1.0


@pytest.fixture
def bf16_as_native(monkeypatch):
    """The bench's bf16 path on any CPU: this machine described as having native bf16. On a CPU that
    emulates it the tiny model's bf16 costs seconds, so the path keeps its coverage everywhere."""
    from h3o.bench import run as bench_run
    from h3o.core.hardware import describe_cpu

    real = describe_cpu()
    fake = dataclasses.replace(real, native_bf16=True, bf16_note=real.bf16_note + " (test: treated as native)")
    monkeypatch.setattr(bench_run, "describe_machine", lambda accelerator: fake)


def test_bench_on_a_cpu_without_native_bf16_reports_and_skips_bf16(tmp_path, monkeypatch):
    """--amp bf16 --side-by-side on an AVX2-only CPU (mocked): fp32 measured, no bf16 row, the table
    and the JSON say 'bf16: not native on this CPU'."""
    from h3o.bench import run as bench_run
    from h3o.bench.__main__ import main
    from h3o.core.hardware import Machine

    avx2 = Machine("cpu", "AMD EPYC", "AVX2", 2, 2, False, "AVX2, no AMX or AVX512-BF16, no native bf16")
    monkeypatch.setattr(bench_run, "describe_machine", lambda accelerator: avx2)
    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": TINY}))
    res = main(["--conf", str(conf), "--quick", "--no-isolate", "--no-train", "--no-scaling", "--no-onnx", "--amp", "bf16",
                "--side-by-side", "--md", str(tmp_path / "b.md")])
    assert res["amp"] == "none" and res["matmul_dtype"] == "float32" and res["bf16"] == "not native on this CPU"
    assert [r["runtime"] for r in res["side_by_side"]] == ["PyTorch fp32"]
    assert res["bf16_speedup_vs_fp32"] is None and res["bf16_agreement_vs_fp32"] is None
    assert "bf16: not native on this CPU" in (tmp_path / "b.md").read_text()


def test_bench_bf16_side_by_side_with_onnxruntime(tmp_path, bf16_as_native):
    """--amp bf16 --side-by-side: the matmul peak is bf16's, fp32 / bf16 / ONNX Runtime rows on the
    same input, the bf16 logits compared with fp32's, ONNX Runtime equal to PyTorch fp32."""
    from h3o.bench.__main__ import main

    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": TINY}))
    res = main(["--conf", str(conf), "--quick", "--no-isolate", "--no-train", "--no-scaling", "--amp", "bf16",
                "--side-by-side", "--md", str(tmp_path / "b.md")])
    assert res["matmul_dtype"] == "bfloat16" and res["amp"] == "bf16" and res["bf16"] == "measured"
    assert res["achieved_fraction_of_matmul"] == pytest.approx(res["achieved_macs_per_s"] / res["peak_matmul_macs_per_s"])
    assert 0.9 < res["agreement_vs_fp32"] <= 1.0 and 0 < res["max_abs_logit_diff_vs_fp32"] < 1.0
    rows = res["side_by_side"]
    assert [r["runtime"].split(" (")[0] for r in rows] == ["PyTorch fp32", "PyTorch bf16 autocast",
                                                           f"ONNX Runtime {res['onnxruntime_version']} fp32"]
    assert rows[0]["agreement_vs_fp32"] == 1.0 and rows[1]["agreement_vs_fp32"] == res["agreement_vs_fp32"]
    assert res["bf16_agreement_vs_fp32"] == res["agreement_vs_fp32"]
    assert res["bf16_speedup_vs_fp32"] == pytest.approx(rows[0]["latency_s"] / rows[1]["latency_s"])
    assert res["onnxruntime_latency_s"] > 0 and res["onnxruntime_max_abs_logit_diff_vs_fp32"] < 1e-4
    assert res["onnxruntime_agreement_vs_fp32"] > 0.999
    md = (tmp_path / "b.md").read_text()
    assert "| ONNX Runtime" in md and "bfloat16, the run's dtype" in md


def test_gpu_check_runs_on_cpu_at_a_tiny_setting(tmp_path, capsys):
    """``make gpu-check``'s command on CPU at a tiny setting: one table, inference and training rows."""
    from h3o.bench.gpu_check import main

    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": TINY}))
    res = main(["--conf", str(conf), "--device", "cpu", "--steps", "2", "--quick", "--no-isolate",
                "--label-size", "4", "8", "--json", str(tmp_path / "g.json")])
    assert [r["amp"] for r in res["rows"]] == ["none", "bf16", "none", "bf16"]
    assert all(r["time_s"] > 0 and r["peak_mem_bytes"] >= 0 for r in res["rows"])
    assert res["rows"][0]["agreement_vs_fp32"] == 1.0 and res["rows"][1]["agreement_vs_fp32"] > 0.9
    assert all(r["steps"] == 2 and math.isfinite(r["loss_last"]) for r in res["rows"][2:])
    out = capsys.readouterr().out
    assert out.count("| inference, batch 1") == 2 and out.count("| training step") == 2 and "0.12 s, 4.9 GB" in out
    assert json.loads((tmp_path / "g.json").read_text())["rows"][3]["amp"] == "bf16"


@pytest.mark.parametrize("command", ["h3o.bench.__main__", "h3o.bench.gpu_check"])
@pytest.mark.parametrize("bad, message", [
    (["--repeats", "0"], "--repeats must be >= 1"),
    (["--label-size", "0", "8"], "--label-size must be two positive sizes"),
])
def test_bench_commands_share_their_argument_checks(command, bad, message, tmp_path, capsys):
    """Both measuring commands refuse the same bad options with the same one-line error, before any work."""
    import importlib

    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "model": TINY}))
    with pytest.raises(SystemExit) as e:
        importlib.import_module(command).main(["--conf", str(conf), "--device", "cpu", *bad])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_onnxruntime_peak_memory_is_the_sessions_real_peak(tmp_path):
    """ONNX Runtime's peak, read around one run after the warm-up, which its arena
    serves from what the first run kept (about 2 MB). Measured from before the session is created, in
    a process of its own, it holds at least the weights the session reads (the .onnx file)."""
    from h3o.bench.ort_session import run_session

    big = nn.Sequential(nn.Linear(2048, 4096), nn.ReLU(), nn.Linear(4096, 2048)).eval()  # 16.8 M weights, 67 MB
    x = torch.randn(4, 2048)
    path = tmp_path / "mlp.onnx"
    torch.onnx.export(big, (x,), str(path), input_names=["x"], output_names=["y"], dynamo=False)
    weights = sum(p.numel() * 4 for p in big.parameters())
    assert path.stat().st_size >= weights
    res, out = run_session(str(path), [x.numpy()], threads=1, warmup=1, repeats=2)
    assert torch.allclose(torch.from_numpy(out[0]), big(x).detach(), atol=1e-4)
    assert res["onnx_file_bytes"] == path.stat().st_size and len(res["latency_runs_s"]) == 2
    # every weight is resident in the session; ONNX Runtime may keep a second copy while it builds
    assert weights < res["peak_mem_bytes"] < 3 * weights + 300 * 2**20, res


def test_bench_onnxruntime_job_reports_the_sessions_peak():
    """The bench's ONNX Runtime job on the tiny model: the session in its own process, its peak above
    the exported weights' file size, the method named."""
    spec = spec_for(tiny_cfg(), n_cams=6, image_size=[32, 64], device="cpu", amp="none", repeats=1, warmup=1)
    r = run_job("onnxruntime", spec, isolate=False)
    assert r["onnx_file_bytes"] > 2**20  # the tiny model's weights: a few MB
    assert r["onnx_file_bytes"] < r["onnxruntime_peak_mem_bytes"] < 2 * 2**30, r
    assert "before the session is created" in r["onnxruntime_peak_mem_method"]
    # the session's process loads no torch (whose import would also sit in its memory)
    import subprocess
    import sys
    code = "import sys, h3o.bench.ort_session; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
    assert r["onnxruntime_max_abs_logit_diff_vs_fp32"] < 1e-4


def test_bench_times_a_baseline_step_in_the_same_run(tmp_path, capsys):
    """--train-baseline times a second training step on the same batch under the overrides given (here one
    that drops a head, visible in what that step reports) and divides: speed-up = the median over the repeats of baseline / configured, each pair timed side by side."""
    from h3o.bench.__main__ import main

    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "data": {"transform": {"image_size": [32, 64]}}, "model": TINY}))
    res = main(["--conf", str(conf), "--quick", "--no-isolate", "--no-onnx", "--no-scaling", "--json", str(tmp_path / "b.json"),
                "--train-baseline", "model.aux.normals=null", "model.aux.depth=null"])
    base, cur = res["train_baseline"], res["train"]
    assert base["overrides"] == ["model.aux.normals=null", "model.aux.depth=null"]  # both values after the one flag
    assert base["heads"] == ["semantics"] and cur["heads"] == ["depth", "semantics", "normals"]
    for m in ("3d", "aux"):
        pairs = [b / c for b, c in zip(base[f"train_step_runs_s_{m}"], cur[f"train_step_runs_s_{m}"])]
        assert len(pairs) == 1 and res["train_speedup"][m] == pytest.approx(pairs[0])
    assert json.loads((tmp_path / "b.json").read_text())["train_speedup"] == pytest.approx(res["train_speedup"])
    assert "Against the baseline `model.aux.normals=null model.aux.depth=null`" in capsys.readouterr().out


@pytest.mark.parametrize("bad, message", [
    (["--train-baseline", "data.batch_size=1"], "expected model.KEY=VALUE"),
    (["--train-baseline", "model.renderer.no_such_key=1"], "no_such_key"),
    (["--train-baseline", "model.renderer.rays_per_sample=64"], "--train-rays"),
    (["--train-baseline", "model.grid.voxel_size=0.4"], "cannot differ"),
    (["--no-train", "--train-baseline", "model.aux.depth=null"], "--no-train"),
])
def test_bench_baseline_refuses_keys_that_cannot_reach_the_step(bad, message, tmp_path, capsys):
    from h3o.bench.__main__ import main

    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml({"name": "tiny", "model": TINY}))
    with pytest.raises(SystemExit) as e:
        main(["--conf", str(conf), *bad])
    assert e.value.code == 2 and message in capsys.readouterr().err
