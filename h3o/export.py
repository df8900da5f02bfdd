"""``python -m h3o.export --conf FILE --ckpt CKPT --out model.onnx``: the inference graph to ONNX.

The exported graph maps images (1, N, 3, H, W), intrinsics (1, N, 3, 3) and cam2ego (1, N, 4, 4) to
occupancy logits (1, K, X, Y, Z) and labels (1, X, Y, Z) (int64 class ids decided by ``model.decision``, as
``h3o.predict`` decides them). Shapes are static (the
voxel grid and the camera rig's size are fixed by the config). The lifter's grid sampling needs
ONNX GridSample, whose 5D form needs opset 20; the default opset is 20. The dynamo exporter
(``torch.onnx.export(..., dynamo=True)``, needs onnxscript) is tried first; if it fails the legacy
TorchScript exporter is used, and the result says which. The file is then run with onnxruntime on
the same input and compared with PyTorch (max abs difference of the logits, equality of the labels).
This file parses the arguments; the graph, the export and the check are ``h3o.eval.onnx``.
"""

from __future__ import annotations

import argparse
import sys

from h3o.config.cli import add_config_args, parse_config_args, user_errors


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m h3o.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--ckpt", help="h3o.fit checkpoint (its own model config is used); random weights if absent")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--opset", type=int, default=20, help="ONNX opset (>= 20)")
    p.add_argument("--exporter", choices=["auto", "dynamo", "legacy"], default="auto")
    p.add_argument("--cams", type=int, help="cameras of the exported graph (default: those of the prepared dataset at data.root, else 6)")
    p.add_argument("--tol", type=float, default=1e-4, help="max abs logit difference accepted")
    return p


def main(argv=None) -> dict:
    p = build_parser()
    args, dcfg = parse_config_args(p, argv)
    if not args.conf and not args.ckpt:
        p.error("give --conf FILE (and --ckpt CKPT for trained weights)")
    # deferred: torch, Lightning and the exporter, once the arguments are read
    import torch

    from h3o.bench.inputs import synthetic_inputs
    from h3o.bench.run import camera_count, input_size
    from h3o.config.schema import to_object
    from h3o.data.prepared import read_meta
    from h3o.eval.loading import load_module
    from h3o.eval.onnx import OccupancyGraph, check_onnx, export_onnx
    from h3o.model.net import H3ONet

    cfg = to_object(dcfg)
    decision = cfg.model.decision  # the command's rule, as h3o.predict applies it
    if args.ckpt:
        with user_errors(p):  # an unsafe, non-finite or unreadable checkpoint: one line, exit 1
            module = load_module(args.ckpt)
        net, free_id, class_weights = module.net.eval(), module.free_id, module.class_weights
        net.lifter.cfg.sparse = False  # the graph must not depend on which pairs are visible
    else:
        print("[h3o.export] warning: no --ckpt given, exporting RANDOM weights (a graph check only)", file=sys.stderr)
        torch.manual_seed(0)
        cfg.model.lifter.sparse = False  # the graph must not depend on which pairs are visible
        net, class_weights = H3ONet(cfg.model).eval(), None
        free_id = None
        if decision.rule != "argmax":
            with user_errors(p):
                free_id = read_meta(cfg.data.root).free_id  # the rule's free class is the dataset's
    with user_errors(p):
        graph = OccupancyGraph(net, decision, free_id, class_weights)
    with user_errors(p):
        cams, cams_from = camera_count(cfg, args.cams)
    print(f"[h3o.export] {cams} camera(s), from {cams_from}")
    inputs = synthetic_inputs(cams, input_size(cfg))
    used = export_onnx(net, inputs, args.out, args.opset, args.exporter, graph=graph)
    res = {"out": str(args.out), "exporter": used, "opset": args.opset, "decision": decision.rule, "cams": cams,
           **check_onnx(args.out, net, inputs, graph=graph)}
    ok = res["max_abs_diff_logits"] <= args.tol and res["confident_label_mismatches"] == 0
    res["ok"] = ok
    print(f"[h3o.export] wrote {args.out} with the {used} exporter (opset {args.opset}), labels by model.decision.rule={decision.rule}; "
          "onnxruntime vs torch: "
          f"max |logits diff| = {res['max_abs_diff_logits']:.3g} (tol {args.tol:g}), labels equal on "
          f"{100 * res['labels_equal_fraction']:.3f}% of voxels -> {'OK' if ok else 'FAILED'}")
    if not ok:
        raise SystemExit(1)
    return res


if __name__ == "__main__":
    main()
