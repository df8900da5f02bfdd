"""ONNX export of the inference graph, checked against onnxruntime on the same input."""

import onnx
import pytest
import torch
from omegaconf import OmegaConf

from h3o.bench.inputs import synthetic_inputs
from h3o.export import check_onnx, export_onnx, main
from h3o.model.net import H3ONet, ModelConfig

TINY = {
    "name": "tiny",
    "data": {"transform": {"image_size": [32, 64]}},
    "model": {
        "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
        "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
        "occ_head": {"channels": 8, "num_blocks": 1},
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
