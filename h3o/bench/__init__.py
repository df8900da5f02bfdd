"""The efficiency benchmark (``python -m h3o.bench``): the paper's efficiency table for a configured model.

Folders of the package follow what is measured: ``counting`` (MACs and parameters on the meta device),
``inputs`` (synthetic camera inputs and 2D labels on the packaged nuScenes rig), ``measure`` (latency,
stage shares, peak memory, training steps, the machine's matmul rate, ONNX Runtime), ``peak_rss`` (the
CPU peak-memory counter, torch-free), ``ort_session`` (ONNX Runtime in a process of its own), ``report``
(markdown and plot), ``gpu_check`` (``make gpu-check``: the paper setting on one GPU, one table).

This file imports nothing, so that ``python -m h3o.bench.ort_session`` runs without torch.
"""
