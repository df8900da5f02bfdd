"""The deployable inference graph and its ONNX file: ``export_onnx`` writes it, ``check_onnx`` runs it with
onnxruntime beside PyTorch. Used by the ``h3o.export`` command and the bench's ONNX Runtime job.

The exported graph maps images (1, N, 3, H, W), intrinsics (1, N, 3, 3) and cam2ego (1, N, 4, 4) to
occupancy logits (1, K, X, Y, Z) and labels (1, X, Y, Z) (int64 class ids under ``model.decision``, as
``h3o.predict`` decides them: the argmax, or the 'occupancy' rule with the model's class weights). Shapes are static (the
voxel grid and the camera rig's size are fixed by the config). The lifter's grid sampling needs
ONNX GridSample, whose 5D form needs opset 20. The dynamo exporter (needs onnxscript) is tried
first; if it fails the legacy TorchScript exporter is used, and the result says which.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from h3o.core.io import make_dir
from h3o.model.decision import DecisionConfig, decide


class OccupancyGraph(nn.Module):
    """The deployable graph: H3ONet plus its decision rule, as one module with two outputs.

    ``decision``: the rule of ``h3o.model.decision.decide`` (None: the argmax); ``free_id`` and
    ``class_weights`` (K,) are the model's, which the 'occupancy' rule needs."""

    def __init__(self, net: nn.Module, decision: DecisionConfig | None = None, free_id: int | None = None,
                 class_weights: Tensor | None = None):
        super().__init__()
        self.net = net
        self.decision = decision or DecisionConfig()
        if self.decision.rule != "argmax" and free_id is None:
            raise ValueError(f"model.decision.rule={self.decision.rule!r} needs the dataset's free id")
        self.free_id = free_id
        self.register_buffer("class_weights", None if class_weights is None else class_weights.detach().float().clone(), persistent=False)

    def forward(self, images: Tensor, intrinsics: Tensor, cam2ego: Tensor):
        logits = self.net(images, intrinsics, cam2ego)
        if self.decision.rule == "argmax":
            return logits, logits.argmax(dim=1)
        return logits, decide(logits, self.free_id, self.decision, self.class_weights)


INPUT_NAMES = ["images", "intrinsics", "cam2ego"]
OUTPUT_NAMES = ["logits", "labels"]


def export_onnx(net: nn.Module, inputs: tuple, out: str | Path, opset: int = 20, exporter: str = "auto",
                graph: OccupancyGraph | None = None) -> str:
    """Write ``net`` (an eval-mode H3ONet) to ``out``; returns the exporter used ('dynamo' or 'legacy').

    exporter: 'dynamo', 'legacy' or 'auto' (dynamo, falling back to legacy on failure).
    graph: the ``OccupancyGraph`` of ``net`` to write (its decision rule); default the argmax.
    """
    if opset < 20:
        raise ValueError(f"opset {opset} < 20: ONNX 5D GridSample (and so the lifter) needs opset 20 or newer")
    graph = (graph if graph is not None else OccupancyGraph(net)).eval()
    out = Path(out)
    make_dir(out.parent)
    tmp = out.with_name(f".{out.name}.tmp")
    errors = []
    for kind in (["dynamo", "legacy"] if exporter == "auto" else [exporter]):
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if kind == "dynamo":
                    prog = torch.onnx.export(graph, inputs, dynamo=True, opset_version=opset,
                                             input_names=INPUT_NAMES, output_names=OUTPUT_NAMES)
                    prog.save(str(tmp))  # one self-contained file (weights inline below 2 GB)
                else:
                    torch.onnx.export(graph, inputs, str(tmp), dynamo=False, opset_version=opset,
                                      input_names=INPUT_NAMES, output_names=OUTPUT_NAMES)
            tmp.replace(out)
            return kind
        except Exception as e:  # the fallback's reason is reported
            errors.append(f"{kind}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
            if tmp.exists():
                tmp.unlink()
    raise RuntimeError("ONNX export failed: " + "; ".join(errors))


def check_onnx(path: str | Path, net: nn.Module, inputs: tuple, graph: OccupancyGraph | None = None) -> dict:
    """Run the ONNX file with onnxruntime (CPU) and compare with PyTorch (``graph``, default the argmax
    ``OccupancyGraph`` of ``net``) on the same inputs."""
    # deferred: optional and heavy, needed only to check an exported file
    import onnxruntime as ort

    with torch.no_grad():
        ref_logits, ref_labels = (graph if graph is not None else OccupancyGraph(net)).eval()(*inputs)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {i.name: t.detach().cpu().numpy() for i, t in zip(sess.get_inputs(), inputs)}
    logits, labels = sess.run(None, feed)
    ref_l, ref_y = ref_logits.cpu().numpy(), ref_labels.cpu().numpy()
    diff = float(np.abs(logits - ref_l).max())
    # a near-tie of two logits may flip within the float tolerance; count only confident mismatches
    mismatch = labels != ref_y
    top2 = np.sort(ref_l, axis=1)[:, -2:]
    confident = (top2[:, 1] - top2[:, 0]) > 2 * max(diff, 1e-6)
    return {
        "max_abs_diff_logits": diff,
        "labels_equal_fraction": float(1.0 - mismatch.mean()),
        "confident_label_mismatches": int((mismatch & confident).sum()),
        "logits_shape": list(logits.shape),
        "labels_dtype": str(labels.dtype),
    }
