"""Latency, stage shares, peak memory, training steps and the machine's matmul rate.

Peak memory. On CUDA: ``max_memory_allocated`` after ``reset_peak_memory_stats``, minus what was
allocated before the run (model and inputs). On CPU torch's allocator is malloc, so the measure is the
process's resident set: Linux's peak-RSS counter (VmHWM) is reset to the current RSS by writing 5 to
``/proc/self/clear_refs``, the run executes, and the peak increase is VmHWM - VmRSS(before). Each
measured job runs in a fresh subprocess (``isolate=True``), after one warm-up run, so memory freed by
other configurations cannot be reused and hide the peak (tracemalloc does not see torch's buffers).
Where clear_refs is not writable the fallback is the ru_maxrss increase of the first run in that fresh
process (the CPU counter: ``h3o.bench.peak_rss``). ONNX Runtime runs in a process of its own
(``h3o.bench.ort_session``), its peak counted from before its session is created.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from h3o.bench.inputs import dataset_train_batch, label_stats, synthetic_inputs, synthetic_train_batch
from h3o.bench.peak_rss import PeakRSS, release_cpu_heap, trim_cpu_heap
from h3o.core.hardware import AMP_DTYPES, autocast_ctx, cpu_model_name, describe_cpu
from h3o.core.structured import dataclass_from_dict
from h3o.eval.onnx import export_onnx
from h3o.lit.optim import OptimConfig
from h3o.model.fold import fold_batchnorm
from h3o.model.net import H3ONet, ModelConfig
from h3o.model.stages import STAGES, check_stages


# ---------------------------------------------------------------- the machine
def device_info(device: str) -> str:
    """The device in words: GPU name, or CPU model with core and torch thread counts."""
    if device.startswith("cuda"):
        return f"{torch.cuda.get_device_name(torch.device(device))} (CUDA {torch.version.cuda}, torch {torch.__version__})"
    return (f"CPU {cpu_model_name()} ({describe_cpu().bf16_note}), {os.cpu_count()} cores, {torch.get_num_threads()} torch threads "
            f"(torch {torch.__version__})")


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def matmul_rate(device: str = "cpu", n: int = 2048, repeats: int = 5, dtype=torch.float32) -> float:
    """Dense (n x n) @ (n x n) throughput in MACs/s in ``dtype``: the best of ``repeats`` timed products."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    a @ b  # warm-up
    sync(device)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        sync(device)
        best = min(best, time.perf_counter() - t)
    return n**3 / best


# ---------------------------------------------------------------- memory
class PeakMemory:
    """``with PeakMemory(device) as pm: run()`` -> ``pm.peak_bytes`` (peak increase) and ``pm.method``."""

    def __init__(self, device: str):
        self.device = device
        self.peak_bytes = 0
        self.method = ""

    def __enter__(self):
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self._base = torch.cuda.memory_allocated()
            self.method = "cuda max_memory_allocated increase"
            return self
        self._rss = PeakRSS().__enter__()
        self.method = self._rss.method
        return self

    def __exit__(self, *exc):
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
            self.peak_bytes = int(torch.cuda.max_memory_allocated() - self._base)
        else:
            self._rss.__exit__(*exc)
            self.peak_bytes = self._rss.peak_bytes
        return False


# ---------------------------------------------------------------- building
def model_config_from(d: dict):
    return dataclass_from_dict(ModelConfig, d, "bench spec: model")


def amp_dtype(amp: str) -> torch.dtype:
    """The dtype a run's matrix products use: the autocast dtype, else fp32."""
    return AMP_DTYPES[amp] or torch.float32


def agreement(logits: Tensor, ref: Tensor) -> dict:
    """``agreement_vs_fp32`` (fraction of voxels whose argmax equals ``ref``'s) and
    ``max_abs_logit_diff_vs_fp32`` of (B, K, X, Y, Z) logits against fp32 logits of the same input."""
    logits, ref = logits.float(), ref.float()
    return {"agreement_vs_fp32": float((logits.argmax(1) == ref.argmax(1)).double().mean()),
            "max_abs_logit_diff_vs_fp32": float((logits - ref).abs().max())}


def build_net(model_cfg, device: str = "cpu", compile: bool | list[str] = False, compile_backend: str = "inductor",
              ckpt: str | None = None, fold_bn: bool = False):
    """An eval-mode H3ONet: the seeded random init, or the weights of the ``h3o.fit`` checkpoint
    ``ckpt`` (whose model must be ``model_cfg``); ``fold_bn`` folds its batch norms into the
    convolutions (``h3o.model.fold``, inference only); ``compile`` (True = every stage, or a list of
    stage names) compiles each stage separately, so the stage timers (hooks on the stage modules)
    still see stage boundaries."""
    torch.manual_seed(0)
    net = H3ONet(model_cfg)
    if ckpt:
        # deferred: Lightning (seconds to import) only in a job that reads a checkpoint
        from h3o.eval.loading import load_module

        net.load_state_dict(load_module(ckpt).net.state_dict())
    net = net.to(device).eval()
    if fold_bn:
        fold_batchnorm(net)
    if compile:
        if not isinstance(compile, bool):
            check_stages(compile, "compile")
        for name in STAGES if compile is True else [s for s in STAGES if s in compile]:
            setattr(net, name, torch.compile(getattr(net, name), backend=compile_backend))
    return net


@contextmanager
def stage_timers(net, device: str, totals: dict):
    """Accumulate wall time per stage (backbone, lifter, occ_head) into ``totals`` via forward hooks."""
    handles, starts = [], {}
    for name in STAGES:
        mod = getattr(net, name)

        def pre(m, args, name=name):
            sync(device)
            starts[name] = time.perf_counter()

        def post(m, args, out, name=name):
            sync(device)
            totals[name] = totals.get(name, 0.0) + time.perf_counter() - starts[name]

        handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    try:
        yield totals
    finally:
        for h in handles:
            h.remove()


# ---------------------------------------------------------------- jobs
def inference_job(spec: dict) -> dict:
    """Latency (median), stage shares and peak memory of batch-1 inference for one configuration.

    spec: model (ModelConfig as dict), n_cams, image_size, device, amp, compile, repeats, warmup,
    ckpt (optional weights). Under autocast the logits are also compared with the same model's fp32
    logits on the same input (``agreement``).
    """
    device, amp = spec["device"], spec.get("amp", "none")
    cfg = model_config_from(spec["model"])
    net = build_net(cfg, device, spec.get("compile", False), spec.get("compile_backend", "inductor"), spec.get("ckpt"),
                    spec.get("fold_bn", False))
    inputs = synthetic_inputs(spec["n_cams"], tuple(spec["image_size"]), 1, device)

    def run():
        with torch.no_grad(), autocast_ctx(device, amp):
            out = net(*inputs)
        sync(device)
        return out

    for _ in range(max(1, spec.get("warmup", 1))):
        run()
    times, totals = [], {}
    with stage_timers(net, device, totals):
        for _ in range(max(1, spec["repeats"])):
            t = time.perf_counter()
            run()
            times.append(time.perf_counter() - t)
    if not device.startswith("cuda"):
        release_cpu_heap()  # after timing: the fixed threshold would slow the timed runs down
    with PeakMemory(device) as pm:
        low = run()
    if AMP_DTYPES[amp] is None:
        agree = {"agreement_vs_fp32": 1.0, "max_abs_logit_diff_vs_fp32": 0.0}  # the fp32 model itself
    else:
        with torch.no_grad():
            agree = agreement(low, net(*inputs))
    total = sum(times)
    return {
        **agree,
        "latency_s": statistics.median(times),
        "latency_runs_s": times,
        "peak_mem_bytes": pm.peak_bytes,
        "peak_mem_method": pm.method,
        "stage_s": {k: totals.get(k, 0.0) / len(times) for k in STAGES},
        "stage_share": {k: totals.get(k, 0.0) / total for k in STAGES},
    }


def _training_setup(spec: dict):
    """The seeded training module of ``spec["model"]`` with ``spec["rays_per_sample"]`` rays per sample (0, the
    default: every labelled pixel, as the paper) and one batch, on ``spec["device"]``: what both training jobs
    measure. The batch is ``spec["data"]``'s (``h3o.bench.inputs.dataset_train_batch``: real samples at their
    label density) when given, else the synthetic batch of 1 (``synthetic_train_batch``)."""
    # deferred: Lightning (seconds to import) only in the training jobs' workers
    from h3o.lit.module import H3OModule

    device = spec["device"]
    cfg = model_config_from(spec["model"])
    cfg.renderer.rays_per_sample = int(spec.get("rays_per_sample", 0))
    torch.manual_seed(0)
    module = H3OModule(cfg, OptimConfig(), free_id=cfg.num_classes - 1,
                       class_names=[str(i) for i in range(cfg.num_classes)]).to(device).train()
    if spec.get("data"):
        batch = dataset_train_batch(spec["data"], module.data_label_specs(), device)
    else:
        batch = synthetic_train_batch(cfg, spec["n_cams"], tuple(spec["image_size"]), tuple(spec["label_size"]),
                                      spec.get("lidar_fraction", 0.07), device, labels=module.label_specs())
    return module, batch


def batch_source(spec: dict) -> str:
    """Where ``_training_setup``'s batch comes from, in words."""
    d = spec.get("data")
    if d:
        return f"the first {d['batch_size']} sample(s) of {d['root']} split {d['split']}"
    return f"a synthetic batch of 1 ({100 * spec.get('lidar_fraction', 0.07):.0f}% LiDAR pixels)"


def _step_timer(module, batch, device: str, amp: str):
    """The bench's training step of ``module`` on ``batch``: ``step(render, counts=None)`` runs compute_losses
    (the 3D loss only, or with the rendered heads) and the backward pass."""

    def step(render: bool, counts: dict | None = None):
        module.zero_grad(set_to_none=True)
        with autocast_ctx(device, amp):
            terms = module.compute_losses(batch, render=render, counts=counts)
        terms["total"].backward()
        sync(device)

    return step


def _train_summary(module, batch, spec: dict, counts: dict) -> dict:
    """What a timed training step was given: rays, batch, heads and their labels."""
    has_aux = module.renderer is not None
    out = {"num_rays": int(counts.get("num_rays", 0)), "neighbour_rays": int(counts.get("rays/neighbour", 0)),
           "rays_per_sample": module.model_cfg.renderer.rays_per_sample,
           "batch_size": int(batch["images"].shape[0]), "batch_from": batch_source(spec),
           "heads": list(module.renderer.heads) if has_aux else [],
           "labels": label_stats(batch, module.label_specs()), "label_size": list(spec["label_size"])}
    if has_aux:  # the batch's own label maps (a dataset's, or the synthetic ones at spec["label_size"])
        first = next(iter(module.renderer.heads.values())).label_key
        out["label_size"] = [int(v) for v in batch[first].shape[-2:]]
    return out


def train_job(spec: dict) -> dict:
    """One training step (losses + backward) with the auxiliary heads at ``spec["rays_per_sample"]`` rays per
    sample (0: every labelled pixel), against one with the 3D loss only, same module and batch; medians over
    ``repeats`` after one warm-up each (which also fills the renderer's per-sample label-geometry cache, as an
    epoch of training does).

    With ``spec["baseline_model"]`` (a second model config) the same steps of that model, on its own module
    and the same batch, are timed in the same process, interleaved with the configured model's (in the order
    configured, baseline, then baseline, configured, and so on), so that a drift of the machine's speed during
    the run reaches both alike; returned under ``"baseline"``.

    spec: model (dict), n_cams, image_size, label_size, lidar_fraction, data (or None), rays_per_sample,
    device, amp, repeats, baseline_model (dict, optional).
    """
    device, amp = spec["device"], spec.get("amp", "none")
    models = {"configured": spec} | ({"baseline": spec | {"model": spec["baseline_model"]}} if spec.get("baseline_model") else {})
    setups = {name: _training_setup(sp) for name, sp in models.items()}
    steps = {name: _step_timer(module, batch, device, amp) for name, (module, batch) in setups.items()}
    outs, modes = {}, {}
    for name, (module, batch) in setups.items():
        modes[name] = {"3d": False} | ({"aux": True} if module.renderer is not None else {})
        counts: dict = {}
        for render in modes[name].values():
            steps[name](render, counts)  # warm-up; counts: what reached each loss
        outs[name] = _train_summary(module, batch, models[name], counts)
    times = {name: {m: [] for m in modes[name]} for name in setups}
    order = list(setups)
    for r in range(max(1, spec["repeats"])):
        for name in (order if r % 2 == 0 else order[::-1]):
            for m, render in modes[name].items():
                t = time.perf_counter()
                steps[name](render)
                times[name][m].append(time.perf_counter() - t)
    if not device.startswith("cuda"):
        release_cpu_heap()
    for name, (module, _) in setups.items():
        for m, render in modes[name].items():
            module.zero_grad(set_to_none=True)
            if not device.startswith("cuda"):
                # what the previous step freed goes back to the system first; else the second step's
                # increase starts from a resident heap and reads low (at the paper setting the all-heads
                # step read 5.4 GB against 6.8 GB for the 3D-only step it contains)
                trim_cpu_heap()
            with PeakMemory(device) as pm:
                steps[name](render)
            outs[name][f"train_peak_mem_bytes_{m}"] = pm.peak_bytes
        for m in modes[name]:
            outs[name][f"train_step_s_{m}"] = statistics.median(times[name][m])
            outs[name][f"train_step_runs_s_{m}"] = times[name][m]
        o = outs[name]
        o["train_step_ratio_aux_vs_3d"] = o["train_step_s_aux"] / o["train_step_s_3d"] if "aux" in modes[name] else None
    out = outs["configured"]
    if "baseline" in outs:
        out["baseline"] = outs["baseline"]
    return out


def train_steps_job(spec: dict) -> dict:
    """``steps`` optimiser steps (AdamW) with all auxiliary heads on every labelled pixel of one batch:
    median time per step after the first (warm-up) step, and the peak memory increase over all of them
    (optimiser state included). spec: as ``train_job`` plus steps."""
    module, batch = _training_setup(spec)
    device, amp = spec["device"], spec.get("amp", "none")
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    if not device.startswith("cuda"):
        release_cpu_heap()
    times, losses = [], []
    with PeakMemory(device) as pm:
        for _ in range(max(2, spec["steps"])):
            t = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            with autocast_ctx(device, amp):
                terms = module.compute_losses(batch, render=True)
            terms["total"].backward()
            opt.step()
            sync(device)
            times.append(time.perf_counter() - t)
            losses.append(float(terms["total"].detach()))
    return {"train_steps": len(times), "train_step_s": statistics.median(times[1:]), "train_step_runs_s": times,
            "train_peak_mem_bytes": pm.peak_bytes, "train_peak_mem_method": pm.method,
            "train_loss_first": losses[0], "train_loss_last": losses[-1],
            "has_aux": module.renderer is not None}


def onnxruntime_job(spec: dict) -> dict:
    """The model exported by ``h3o.eval.onnx.export_onnx`` (dense lifter, fp32) run by ONNX Runtime on the
    CPU on the same input as ``inference_job``: latency (median after warm-up), peak memory, and
    agreement with PyTorch's fp32 logits. spec: as ``inference_job`` (device must be cpu).

    The session runs in a process of its own (``python -m h3o.bench.ort_session``, which loads no
    torch): its peak memory is that process's peak RSS increase from before the session is created
    (the weights read, the graph optimised, the arena grown) through every run, so it includes the
    session's weights, unlike PyTorch's ``peak_mem_bytes`` (one run, model loaded before)."""
    cfg = model_config_from(spec["model"])
    cfg.lifter.sparse = False  # the exported graph's shapes must not depend on the data
    net = build_net(cfg, "cpu", ckpt=spec.get("ckpt"))
    inputs = synthetic_inputs(spec["n_cams"], tuple(spec["image_size"]), 1, "cpu")
    with torch.no_grad():
        ref = net(*inputs)
    with tempfile.TemporaryDirectory(prefix="h3o_bench_onnx_") as tmp:
        path = Path(tmp) / "h3o.onnx"
        with contextlib.redirect_stdout(sys.stderr):  # the exporter's progress lines; stdout is the report
            exporter = export_onnx(net, inputs, path, exporter=spec.get("exporter", "auto"))
        del net
        np.savez(Path(tmp) / "inputs.npz", *[t.numpy() for t in inputs])
        session = {"onnx": str(path), "inputs": str(Path(tmp) / "inputs.npz"), "threads": torch.get_num_threads(),
                   "warmup": spec.get("warmup", 1), "repeats": spec["repeats"], "logits": str(Path(tmp) / "logits.npy")}
        r = run_worker("h3o.bench.ort_session", session, tmp)
        logits = torch.from_numpy(np.load(session["logits"]))
    agree = agreement(logits, ref)
    return {
        "onnxruntime_latency_s": statistics.median(r["latency_runs_s"]),
        "onnxruntime_latency_runs_s": r["latency_runs_s"],
        "onnxruntime_peak_mem_bytes": r["peak_mem_bytes"],
        "onnxruntime_peak_mem_method": r["peak_mem_method"] + ", from before the session is created",
        "onnx_file_bytes": r["onnx_file_bytes"],
        "onnxruntime_agreement_vs_fp32": agree["agreement_vs_fp32"],
        "onnxruntime_max_abs_logit_diff_vs_fp32": agree["max_abs_logit_diff_vs_fp32"],
        "onnxruntime_version": r["version"],
        "onnx_exporter": exporter,
    }


JOBS = {"inference": inference_job, "train": train_job, "train_steps": train_steps_job, "onnxruntime": onnxruntime_job}


def run_job(kind: str, spec: dict, isolate: bool = True, timeout: float | None = None) -> dict:
    """Run a job here, or in a fresh ``python -m h3o.bench.worker`` process (``isolate``) so that its
    peak memory is its own."""
    if not isolate:
        return JOBS[kind](spec)
    with tempfile.TemporaryDirectory(prefix="h3o_bench_") as tmp:
        return run_worker("h3o.bench.worker", {"kind": kind, "spec": spec}, tmp, timeout, kind)


def run_worker(module: str, spec: dict, tmp: str | Path, timeout: float | None = None, what: str = "") -> dict:
    """``python -m <module> SPEC.json RESULT.json`` in a fresh process (files under ``tmp``), with as
    many OpenMP threads as torch here; its result. RuntimeError with its stderr's tail if it fails."""
    src, dst = Path(tmp) / "spec.json", Path(tmp) / "result.json"
    src.write_text(json.dumps(spec))
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))
    proc = subprocess.run([sys.executable, "-m", module, str(src), str(dst)], env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{module} ({what or 'job'}) failed with code {proc.returncode}:\n{proc.stderr[-4000:]}")
    return json.loads(dst.read_text())


def spec_for(model_cfg, **kw) -> dict:
    return {"model": asdict(model_cfg), **kw}
