"""trainer.compile: stages compiled in place (same outputs and state-dict keys), a failing compiler falls
back to eager with a warning, a bad stage name is refused, and fit reports the first steps' times."""

import copy

import pytest
import torch
from omegaconf import OmegaConf
from test_fit import tiny
from torch import nn

from h3o.config.load import load_config
from h3o.model.net import H3ONet, ModelConfig
from h3o.train.compile import compile_stages

TINY = {
    "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
    "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
    "occ_head": {"channels": 8, "num_blocks": 1},
}


def tiny_net() -> H3ONet:
    torch.manual_seed(0)
    return H3ONet(OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), TINY))).eval()


def test_compiled_stages_keep_outputs_and_state_dict_keys():
    net = tiny_net()
    plain = copy.deepcopy(net)
    assert compile_stages(net, ["occ_head", "backbone"], backend="eager") == ["backbone", "occ_head"]  # forward order
    assert list(net.state_dict()) == list(plain.state_dict())  # a checkpoint loads either way
    images, K = torch.randn(1, 2, 3, 32, 64), torch.eye(3).expand(1, 2, 3, 3).clone()
    K[..., 0, 2], K[..., 1, 2], K[..., 0, 0], K[..., 1, 1] = 32.0, 16.0, 30.0, 30.0
    cam2ego = torch.eye(4).expand(1, 2, 4, 4).clone()
    with torch.no_grad():
        assert torch.allclose(net(images, K, cam2ego), plain(images, K, cam2ego), atol=1e-6)


def test_a_stage_the_compiler_refuses_runs_eager_with_a_warning(monkeypatch):
    def broken(self, *a, **k):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(nn.Module, "compile", broken)
    net = tiny_net()
    with pytest.warns(UserWarning, match="lifter not compiled .*no compiler here"):
        assert compile_stages(net, ["lifter"]) == []


def test_unknown_stage_is_refused_naming_the_key():
    from h3o.core.structured import ConfigError

    with pytest.raises(ConfigError, match="compile.*nope"):
        load_config(["conf/synthetic.yaml"], ["trainer.compile=[nope]"])


def test_fit_with_a_compiled_head_reports_its_first_steps(tmp_path, capsys):
    from h3o.train.run import fit

    fit(load_config(["conf/synthetic.yaml"], [*tiny(tmp_path), "trainer.compile=[occ_head]", "trainer.compile_backend=eager"]),
        evaluate=False)
    out = capsys.readouterr().out
    assert "[h3o] torch.compile (eager) of occ_head: first training step" in out and "the second" in out
    assert (tmp_path / "runs" / "smoke" / "checkpoints" / "last.ckpt").is_file()
