"""The efficiency benchmark as a function: ``run_bench`` measures a configured model (the numbers of
``python -m h3o.bench``); ``input_size`` is the model's input size of a config (also used by
``h3o.bench.gpu_check`` and ``h3o.export``).
"""

from __future__ import annotations

import copy
import statistics
from dataclasses import asdict

import torch

from h3o.bench.counting import count_params, model_macs, train_step_macs
from h3o.bench.markdown import bf16_summary
from h3o.bench.measure import amp_dtype, device_info, matmul_rate, run_job, spec_for
from h3o.core.hardware import Machine, amp_of_precision, choose_precision, describe_machine, emulated_bf16_warning
from h3o.data.prepared import read_meta
from h3o.data.rig import nuscenes_rig
from h3o.eval.loading import load_module
from h3o.model.net import H3ONet


def scaled_model(model_cfg, grid_factor: float):
    """The model on the same range with ``grid_factor`` x the voxels per axis."""
    m = copy.deepcopy(model_cfg)
    m.grid.voxel_size = model_cfg.grid.voxel_size / grid_factor
    m.grid.shape  # raises naming the axis if the range is not a whole number of voxels
    return m


def scaled_size(size, factor: float) -> tuple[int, int]:
    return tuple(max(32, int(round(s * factor / 16)) * 16) for s in size)


def input_size(cfg) -> tuple[int, int]:
    """The model's input (H, W): the transform's resize target, else the synthetic dataset's image size."""
    size = tuple(cfg.data.transform.image_size)
    if size[0] <= 0:
        syn = getattr(cfg.data, "synthetic", None)
        size = tuple(getattr(syn, "image_size", (0, 0)) or (0, 0))
    if len(size) != 2 or size[0] <= 0:
        raise ValueError("the config sets no input size: set data.transform.image_size=[H,W]")
    return size


def training_data(cfg, model) -> dict | None:
    """The training-step batch's source for ``h3o.bench.inputs.dataset_train_batch``: the prepared dataset at
    ``cfg.data.root`` (its training split, evaluation transform, ``data.batch_size``, ``data.neighbour_views``) when it exists and holds
    ``model``'s grid; else None (the synthetic batch)."""
    try:
        meta = read_meta(cfg.data.root)
    except (FileNotFoundError, ValueError):
        return None
    if tuple(meta.grid_shape) != tuple(model.grid.shape):
        return None
    return {"root": str(cfg.data.root), "split": cfg.data.train_split, "transform": asdict(cfg.data.transform),
            "batch_size": int(cfg.data.batch_size), "neighbours": int(cfg.data.neighbour_views),
            "drop_dynamic": bool(cfg.data.neighbour_drop_dynamic)}


def camera_count(cfg, given: int | None = None) -> tuple[int, str]:
    """(cameras of the measured or exported graph, where the number comes from): ``given``, else the camera
    rig of the prepared dataset at ``cfg.data.root`` (SemanticKITTI: 1), else the nuScenes rig's 6. The
    inputs are the first cameras of the nuScenes rig either way (``h3o.bench.inputs``)."""
    rig = len(nuscenes_rig().camera_names)
    if given is not None:
        n, source = int(given), "--cams"
    else:
        try:
            n, source = len(read_meta(cfg.data.root).camera_names), f"the cameras of {cfg.data.root}"
        except (FileNotFoundError, ValueError):
            n, source = rig, "the nuScenes rig (no prepared dataset at data.root)"
    if not 1 <= n <= rig:
        raise ValueError(f"{source}: {n} cameras, the synthetic inputs have 1 to {rig}")
    return n, source


RUNTIMES = {"none": "PyTorch fp32", "bf16": "PyTorch bf16 autocast", "fp16": "PyTorch fp16 autocast"}


def side_table(rows: dict, res: dict) -> list[dict]:
    """One row per runtime measured on the same input: PyTorch in fp32 / bf16 (``rows``: amp ->
    inference result) and ONNX Runtime (from ``res``), in that order."""
    out = [{"runtime": RUNTIMES[a], "latency_s": r["latency_s"], "peak_mem_bytes": r["peak_mem_bytes"],
            "agreement_vs_fp32": r["agreement_vs_fp32"], "max_abs_logit_diff_vs_fp32": r["max_abs_logit_diff_vs_fp32"]}
           for a, r in sorted(rows.items(), key=lambda kv: list(RUNTIMES).index(kv[0]))]
    if res.get("onnxruntime_latency_s") is not None:
        out.append({"runtime": f"ONNX Runtime {res['onnxruntime_version']} fp32 (CPU, dense lifter)",
                    "latency_s": res["onnxruntime_latency_s"], "peak_mem_bytes": res["onnxruntime_peak_mem_bytes"],
                    "agreement_vs_fp32": res["onnxruntime_agreement_vs_fp32"],
                    "max_abs_logit_diff_vs_fp32": res["onnxruntime_max_abs_logit_diff_vs_fp32"]})
    return out


BF16_NOT_NATIVE = "not native on this CPU"
"""What the bench reports for bf16 on a CPU that emulates it (it measures none there)."""


def bench_amp(amp: str, machine: Machine, side_by_side: bool, log=print) -> tuple[str, bool, str | None]:
    """(autocast the bench runs, whether it adds the other of fp32 / bf16, why bf16 is left out or None).

    ``amp='auto'``: the precision ``trainer.precision=auto`` picks on ``machine`` (``h3o.core.hardware``).
    On a CPU without native bf16 no bf16 is measured, it would take hours: an explicit
    ``--amp bf16`` warns and runs fp32, and the side-by-side bf16 row is left out.
    """
    if amp == "auto":
        amp = amp_of_precision(choose_precision(machine))
    if machine.accelerator != "cpu" or machine.native_bf16 or (amp != "bf16" and not side_by_side):
        return amp, side_by_side, None
    if amp == "bf16":
        log(f"[bench] {emulated_bf16_warning('--amp bf16', machine)}; the bench measures fp32 instead and reports bf16 as {BF16_NOT_NATIVE!r}")
        amp = "none"
    if side_by_side and amp == "none":
        log(f"[bench] side by side: bf16 {BF16_NOT_NATIVE} ({machine.words()}), left out")
        side_by_side = False
    return amp, side_by_side, BF16_NOT_NATIVE


def run_bench(cfg, device: str = "cpu", repeats: int = 3, quick: bool = False, amp: str = "auto",
              compile: bool = False, isolate: bool = True, label_size=None, train: bool = True,
              scaling: bool = True, log=print, ckpt: str | None = None, onnx: bool = True,
              side_by_side: bool = False, fold_bn: bool = True, n_cams: int | None = None,
              train_rays: int | None = None, train_data: bool = True, train_baseline=None) -> dict:
    """Measure everything for ``cfg`` (a full ``h3o.config.schema.Config``); returns the result dict.

    ckpt: weights of an ``h3o.fit`` checkpoint (its own model config replaces ``cfg.model``).
    onnx: also time the exported model under ONNX Runtime (CPU only). side_by_side: also measure
    inference in the other of fp32 / bf16 (``side_by_side`` rows: fp32, bf16, ONNX Runtime).
    fold_bn: PyTorch inference with the batch norms folded into the convolutions (``h3o.model.fold``;
    ONNX Runtime folds them itself). amp: 'auto' (the device's precision), 'none', 'bf16', 'fp16'; on
    a CPU without native bf16 no bf16 is measured (``bench_amp``; ``res["bf16"]`` says so).
    n_cams: cameras per sample (default ``camera_count``: the dataset's, else 6).
    train_rays: rays per sample of the training step (default ``cfg.model.renderer.rays_per_sample``, what
    training renders; 0 = every labelled pixel). train_data: time the training step on the first batch
    of the prepared dataset at ``cfg.data.root`` (its real label density) where it holds ``model``'s
    grid (``training_data``), else on the synthetic batch. train_baseline: (overrides, model config) of
    a second training step timed on the same batch in the same worker, its steps interleaved with the
    configured model's (``res["train_baseline"]``, and ``res["train_speedup"]``: its step times over the
    configured model's, 3D-only and with the heads).
    """
    machine = describe_machine("cuda" if device.startswith("cuda") else "cpu")
    amp, side_by_side, bf16_note = bench_amp(amp, machine, side_by_side, log)
    model = cfg.model
    if ckpt:
        model = load_module(ckpt).net.cfg
    image_size = input_size(cfg)
    n_cams, cams_from = camera_count(cfg, n_cams)
    log(f"[bench] {n_cams} camera(s), from {cams_from}")
    label_size = tuple(label_size) if label_size else (image_size[0] // 4, image_size[1] // 4)
    if quick:
        repeats = 1
    common = {"n_cams": n_cams, "device": device, "amp": amp, "compile": compile, "repeats": repeats, "warmup": 1,
              "ckpt": ckpt, "fold_bn": fold_bn}

    log(f"[bench] {cfg.name}: counting MACs on the meta device")
    macs = model_macs(model, n_cams, image_size)
    with torch.device("meta"):
        params = count_params(H3ONet(model))
    mm_dtype = amp_dtype(amp)
    log(f"[bench] machine matmul rate on {device} in {mm_dtype}")
    mm_n = 1024 if quick else 2048
    peak_mm = matmul_rate(device, n=mm_n, repeats=3 if quick else 5, dtype=mm_dtype)
    log("[bench] inference latency / memory")
    inf = run_job("inference", spec_for(model, image_size=list(image_size), **common), isolate)
    res = {
        "name": cfg.name,
        "backbone": model.backbone.name,
        "n_cams": n_cams,
        "image_size": list(image_size),
        "grid_shape": list(model.grid.shape),
        "channels": model.backbone.channels,
        **macs,
        "params": params,
        **inf,
        "lifter_share": inf["stage_share"]["lifter"],
        "peak_matmul_macs_per_s": peak_mm,
        "matmul_size": mm_n,
        "matmul_dtype": str(mm_dtype).removeprefix("torch."),
        "weights": ckpt or "seeded random init (torch.manual_seed(0))",
        "achieved_macs_per_s": macs["macs_conv"] / inf["latency_s"],
        "device": device_info(device),
        "device_kind": device,
        "threads": torch.get_num_threads(),
        "amp": amp,
        "bf16": bf16_note or ("measured" if amp == "bf16" or (side_by_side and amp == "none") else "not requested"),
        "machine": machine.as_dict(),
        "compile": compile,
        "fold_bn": fold_bn,
        "repeats": repeats,
        "quick": quick,
    }
    res["achieved_fraction_of_matmul"] = res["achieved_macs_per_s"] / peak_mm
    rows = {amp: inf}
    if side_by_side and amp in ("none", "bf16"):
        other = "bf16" if amp == "none" else "none"
        log(f"[bench] inference latency / memory, amp={other} (side by side)")
        rows[other] = run_job("inference", spec_for(model, image_size=list(image_size), **(common | {"amp": other})), isolate)
    res["onnxruntime_latency_s"] = None
    if onnx and device == "cpu":
        log("[bench] ONNX export and ONNX Runtime latency (CPU, dense lifter)")
        ort_res = run_job("onnxruntime", spec_for(model, image_size=list(image_size), **common), isolate)
        res.update(ort_res)
    res["side_by_side"] = side_table(rows, res)
    res.update(bf16_summary(rows))
    res["train"], res["train_step_ratio_aux_vs_3d"] = None, None
    if train:
        rays = model.renderer.rays_per_sample if train_rays is None else int(train_rays)
        data = training_data(cfg, model) if train_data else None
        log(f"[bench] training steps (aux at {rays or 'every labelled pixel'} rays per sample vs 3D only), "
            + (f"batch from {data['root']}" if data else f"synthetic labels {label_size}"))
        extra = {}
        if train_baseline is not None:
            overrides, base_model = train_baseline
            log(f"[bench] the baseline's training steps interleaved with them: {' '.join(overrides)}")
            extra["baseline_model"] = asdict(base_model)
        tr = run_job("train", spec_for(model, image_size=list(image_size), label_size=list(label_size),
                                        lidar_fraction=0.07, data=data, rays_per_sample=rays, **common, **extra), isolate)
        bt = tr.pop("baseline", None)
        res["train"] = tr
        res["train_step_ratio_aux_vs_3d"] = tr["train_step_ratio_aux_vs_3d"]
        # the network's convolution arithmetic at the step's batch, and the time it needs at the matmul rate
        tr["train_macs_conv"] = train_step_macs(model, tr["batch_size"], n_cams, image_size)
        tr["train_step_floor_s"] = tr["train_macs_conv"] / peak_mm
        tr["train_3d_fraction_of_matmul"] = tr["train_step_floor_s"] / tr["train_step_s_3d"]
        res["train_peak_mem_bytes_aux"] = tr.get("train_peak_mem_bytes_aux")
        if bt is not None:
            res["train_baseline"] = bt | {"overrides": list(train_baseline[0])}
            # per repeat, the two models' steps ran next to each other: the median of those ratios, so that a
            # slow spell of the machine (a shared VM) in part of the run reaches the two sides of each ratio alike
            res["train_speedup"] = {m: statistics.median(b / c for b, c in zip(bt[f"train_step_runs_s_{m}"], tr[f"train_step_runs_s_{m}"]))
                                    for m in ("3d", "aux") if f"train_step_s_{m}" in tr and f"train_step_s_{m}" in bt}
    res["scaling"] = scaling_rows(model, image_size, n_cams, inf, common, isolate, quick, log) if scaling else []
    return res


def scaling_rows(model, image_size, n_cams: int, inf: dict, common: dict, isolate: bool, quick: bool, log=print) -> list[dict]:
    """How cost scales with the grid and the input: MACs, latency and peak memory at grid / input
    fractions (1, 1) (the measured ``inf``), (0.5, 1), (1, 0.5) and, unless ``quick``, (0.75, 1), (1, 0.75)."""
    points = [(1.0, 1.0)] + ([(0.5, 1.0), (1.0, 0.5)] if quick else [(0.5, 1.0), (0.75, 1.0), (1.0, 0.5), (1.0, 0.75)])
    rows = []
    for gf, imf in points:
        m = scaled_model(model, gf)
        img = scaled_size(image_size, imf) if imf != 1.0 else image_size
        log(f"[bench] scaling: grid {m.grid.shape}, input {img}")
        if (gf, imf) == (1.0, 1.0):
            r = inf
        else:
            r = run_job("inference", spec_for(m, image_size=list(img), **(common | {"repeats": 1})), isolate)
        rows.append({"grid_shape": list(m.grid.shape), "image_size": list(img), "n_cams": n_cams,
                     "macs_conv": model_macs(m, n_cams, img)["macs_conv"],
                     "latency_s": r["latency_s"], "peak_mem_bytes": r["peak_mem_bytes"]})
    return rows
