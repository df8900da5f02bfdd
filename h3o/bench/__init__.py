"""The efficiency benchmark (``python -m h3o.bench``): the paper's efficiency table for a configured model.

Folders of the package follow what is measured: ``counting`` (MACs and parameters on the meta device),
``inputs`` (synthetic camera inputs and 2D labels on the packaged nuScenes rig), ``measure`` (latency,
stage shares, peak memory, training steps, the machine's matmul rate, ONNX Runtime), ``report`` (markdown
and plot), ``gpu_check`` (``make gpu-check``: the paper setting on one GPU, one table).
"""

from h3o.bench.counting import count_macs, count_params, sampling_macs_formula
from h3o.bench.inputs import synthetic_inputs, synthetic_train_batch

__all__ = ["count_macs", "count_params", "sampling_macs_formula", "synthetic_inputs", "synthetic_train_batch"]
