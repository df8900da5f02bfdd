"""``python -m h3o.bench.ort_session SPEC.json RESULT.json``: an exported model run by ONNX Runtime in a
process of its own, with its latency and its real peak memory.

Why a process of its own: ONNX Runtime's CPU arena keeps what the first run allocated and serves every
later run from it, so a peak measured around one run after the warm-up reads almost nothing
(about 2 MB for a model of hundreds of MB), and in the bench worker the PyTorch export's freed memory
would be reused by the session. Here only numpy and onnxruntime are loaded (``h3o.bench``'s package
imports nothing); the peak is the RSS increase from just before the session is created (weights read
from the file, the graph optimised, the arena grown) through the warm-up, the timed runs and a last
run, over the RSS of the process once the inputs are loaded.

SPEC.json: ``onnx`` (path), ``inputs`` (an .npz of the graph's inputs in order, ``arr_0``, ...),
``threads`` (intra-op threads), ``warmup``, ``repeats``, ``logits`` (where to save the last run's first
output, .npy). RESULT.json: ``latency_runs_s``, ``peak_mem_bytes``, ``peak_mem_method``,
``onnx_file_bytes``, ``version``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from h3o.bench.peak_rss import PeakRSS, trim_cpu_heap
from h3o.core.io import atomic_write_json


def run_session(onnx_path: str, inputs: list[np.ndarray], threads: int, warmup: int, repeats: int):
    """Create the session, run it ``warmup`` + ``repeats`` + 1 times; returns (result dict, last
    run's outputs). The peak covers all of it, from before the session exists.

    The heap is trimmed first but its mmap threshold left alone (``release_cpu_heap`` would fix it,
    which slows the timed runs): in this fresh process only the imports freed memory before the
    baseline, so little that the session could reuse unseen; later frees and reuses do not lower a
    high-water mark."""
    trim_cpu_heap()
    with PeakRSS() as pm:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        sess = ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])
        feed = {i.name: x for i, x in zip(sess.get_inputs(), inputs)}
        for _ in range(max(1, warmup)):
            sess.run(None, feed)
        times = []
        for _ in range(max(1, repeats)):
            t = time.perf_counter()
            sess.run(None, feed)
            times.append(time.perf_counter() - t)
        outputs = sess.run(None, feed)
    return {"latency_runs_s": times, "peak_mem_bytes": pm.peak_bytes, "peak_mem_method": pm.method,
            "onnx_file_bytes": Path(onnx_path).stat().st_size, "version": ort.__version__}, outputs


def main(argv=None) -> None:
    src, dst = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(src).read_text())
    with np.load(spec["inputs"]) as z:
        inputs = [z[f"arr_{i}"] for i in range(len(z.files))]
    result, outputs = run_session(spec["onnx"], inputs, spec["threads"], spec["warmup"], spec["repeats"])
    np.save(spec["logits"], outputs[0])
    atomic_write_json(dst, result)


if __name__ == "__main__":
    main()
