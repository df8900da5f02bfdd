"""ONNX export of the inference graph, checked against onnxruntime on the same input."""

import onnx
import pytest
import torch
from omegaconf import OmegaConf

from h3o.bench.inputs import synthetic_inputs
from h3o.eval.onnx import check_onnx, export_onnx
from h3o.export import main
from h3o.model.net import H3ONet, ModelConfig

TINY = {
    "name": "tiny",
    "data": {"transform": {"image_size": [32, 64]}},
    "model": {
        "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
        "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
        "occ_head": {"channels": 8, "num_blocks": 1},
        "lifter": {"chunk": 700},  # 1024 voxels in two projection chunks, the second one short: the chunked graph
    },
}


def test_export_cli_round_trip_with_onnxruntime(tmp_path, capsys):
    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml(TINY))
    out = tmp_path / "m.onnx"
    res = main(["--conf", str(conf), "--out", str(out), "--cams", "2"])
    assert res["ok"] and res["exporter"] in ("dynamo", "legacy")
    assert res["max_abs_diff_logits"] <= 1e-4
    assert res["labels_equal_fraction"] == 1.0
    assert res["logits_shape"] == [1, 18, 16, 16, 4]
    assert res["labels_dtype"] == "int64"
    model = onnx.load(str(out))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 20
    assert [i.name for i in model.graph.input] == ["images", "intrinsics", "cam2ego"]
    assert [o.name for o in model.graph.output] == ["logits", "labels"]
    captured = capsys.readouterr()
    assert "RANDOM weights" in captured.err and "OK" in captured.out


def test_check_detects_a_different_model(tmp_path):
    """The onnxruntime check can fail: a model with other weights differs by far more than 1e-4."""
    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), TINY["model"]))
    torch.manual_seed(0)
    net = H3ONet(cfg).eval()
    x = synthetic_inputs(1, (32, 64))
    path = tmp_path / "a.onnx"
    export_onnx(net, x, path, exporter="dynamo")
    assert check_onnx(path, net, x)["max_abs_diff_logits"] <= 1e-4
    with torch.no_grad():
        net.occ_head.classifier.bias.add_(1.0)
    assert check_onnx(path, net, x)["max_abs_diff_logits"] == pytest.approx(1.0, abs=1e-3)


def test_opset_below_20_is_refused(tmp_path):
    with pytest.raises(ValueError, match="opset 20"):
        export_onnx(torch.nn.Identity(), (), tmp_path / "x.onnx", opset=17)


def test_exported_labels_follow_the_decision_rule(tmp_path):
    """Under ``model.decision.rule: occupancy`` the graph's labels are what h3o.predict decides (the rule with
    the model's class weights), not the argmax; checked with onnxruntime against the module's own decision."""
    import onnxruntime as ort

    from h3o.data.classes import OCC3D_CLASSES
    from h3o.eval.loading import with_decision
    from h3o.lit.module import H3OModule, OptimConfig
    from h3o.model.decision import DecisionConfig

    model = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), TINY["model"]))
    model.class_weights = torch.linspace(0.5, 2.0, 18).tolist()
    torch.manual_seed(0)
    module = H3OModule(model, OptimConfig(), free_id=17, class_names=OCC3D_CLASSES).eval()
    with torch.no_grad():
        module.net.occ_head.classifier.bias[17] += 3.0  # free is the argmax almost everywhere
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "global_step": 0}, ckpt)
    conf = tmp_path / "tiny.yaml"
    conf.write_text(OmegaConf.to_yaml(TINY))
    out = tmp_path / "m.onnx"
    res = main(["--conf", str(conf), "--ckpt", str(ckpt), "--out", str(out), "--cams", "2",
                "model.decision.rule=occupancy", "model.decision.free_threshold=0.9"])
    assert res["ok"] and res["decision"] == "occupancy"
    inputs = synthetic_inputs(2, (32, 64))
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (labels,) = sess.run(["labels"], {i.name: t.numpy() for i, t in zip(sess.get_inputs(), inputs)})
    with_decision(module, DecisionConfig(rule="occupancy", free_threshold=0.9))
    with torch.no_grad():
        feats, logits = module.net.features(*inputs)
        expected = module.predict_labels(feats, logits).numpy()
    assert (labels == expected).mean() > 0.999
    assert (expected != logits.argmax(1).numpy()).mean() > 0.05  # the rule decides differently from the argmax


def test_the_graph_takes_the_datasets_cameras(tmp_path):
    """Export and bench build their inputs with the prepared dataset's camera count (SemanticKITTI: 1),
    else the nuScenes rig's 6; ``--cams`` overrides."""
    from test_evaluate_preddir import write_prepared

    from h3o.bench.run import camera_count
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.data.classes import SEMANTICKITTI_CLASSES

    write_prepared(tmp_path / "kitti", SEMANTICKITTI_CLASSES, 0, {}, {"val": []})
    cfg = to_object(load_config([], [f"data.root={tmp_path / 'kitti'}"]))
    assert camera_count(cfg)[0] == 1 and camera_count(cfg, 2) == (2, "--cams")
    cfg.data.root = str(tmp_path / "none")
    assert camera_count(cfg)[0] == 6
    with pytest.raises(ValueError, match="1 to 6"):
        camera_count(cfg, 7)
