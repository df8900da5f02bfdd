"""h3o.model.fold: batch norms folded into their convolutions give the same eval outputs."""

import pytest
import timm
import torch
from omegaconf import OmegaConf
from torch import nn

from h3o.model.fold import fold_batchnorm
from h3o.model.net import H3ONet, ModelConfig


def randomise_norms(module: nn.Module, seed: int = 0) -> None:
    """Running statistics and affine parameters far from the identity, so a wrong fold shows."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g))
            m.running_var.copy_(torch.rand(n, generator=g) * 2 + 0.1)
            m.weight.data.copy_(torch.randn(n, generator=g))
            m.bias.data.copy_(torch.randn(n, generator=g))


def norms(module: nn.Module) -> int:
    return sum(isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)) for m in module.modules())


def test_one_pair_by_hand():
    """conv 1x1 without bias, then BN: y = g (w x - mean) / sqrt(var + eps) + b, in float64."""
    seq = nn.Sequential(nn.Conv2d(1, 1, 1, bias=False), nn.BatchNorm2d(1, eps=0.0)).double().eval()
    seq[0].weight.data.fill_(2.0)
    seq[1].running_mean.fill_(1.0)
    seq[1].running_var.fill_(4.0)
    seq[1].weight.data.fill_(3.0)
    seq[1].bias.data.fill_(0.5)
    assert fold_batchnorm(seq) == 1 and isinstance(seq[1], nn.Identity)
    x = torch.tensor([[[[0.0, 1.0, -2.0]]]], dtype=torch.float64)
    # 3 * (2x - 1) / 2 + 0.5 = 3x - 1
    assert torch.equal(seq(x), 3 * x - 1)


@pytest.mark.parametrize("name", ["resnet18", "resnet50"])
def test_timm_resnets_fold_every_norm_and_keep_their_outputs(name):
    torch.manual_seed(0)
    body = timm.create_model(name, pretrained=False, features_only=True, out_indices=(1, 2, 3)).eval()
    randomise_norms(body)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        ref = body(x)
        n = norms(body)
        assert fold_batchnorm(body) == n and norms(body) == 0
        out = body(x)
    for a, b in zip(out, ref):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4 * b.abs().max().item())


def test_h3o_net_with_coarse_level_and_channels_last():
    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), {
        "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
        "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
        "occ_head": {"channels": 8, "num_blocks": 1, "coarse_blocks": 1},
    }))
    torch.manual_seed(0)
    net = H3ONet(cfg).eval()
    randomise_norms(net)
    images = torch.rand(1, 2, 3, 64, 96)
    K = torch.tensor([[40.0, 0, 48], [0, 40.0, 32], [0, 0, 1]]).expand(1, 2, 3, 3)
    cam2ego = torch.eye(4).repeat(1, 2, 1, 1)
    cam2ego[0, :, :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera z forward = ego x
    cam2ego[0, 1, :3, :3] = cam2ego[0, 1, :3, :3] * torch.tensor([-1.0, -1.0, 1.0])[:, None]  # looking back
    cam2ego[0, :, 2, 3] = 1.5
    with torch.no_grad():
        ref = net(images, K, cam2ego)
        n = norms(net)
        assert fold_batchnorm(net) == n and norms(net) == 0  # the transposed conv's norm too
        out = net(images, K, cam2ego)
    assert torch.allclose(out, ref, rtol=1e-4, atol=1e-4 * ref.abs().max().item())
    w = net.occ_head.blocks[0].conv1.weight
    assert w.is_contiguous(memory_format=torch.channels_last_3d)


def test_training_mode_is_refused():
    with pytest.raises(ValueError, match="training mode"):
        fold_batchnorm(nn.Sequential(nn.Conv2d(1, 1, 1), nn.BatchNorm2d(1)))


def test_inference_modules_are_folded_and_predict_in_the_resolved_precision():
    """h3o.eval.loading.prepare_for_inference folds every norm of the network in place (same logits to
    float rounding); predict_split runs under the precision it is given (bf16 autocast: bf16 logits
    internally, uint8 class ids out), and the fp32 path gives the unfolded model's argmax."""
    from h3o.core.hardware import autocast_ctx
    from h3o.eval.loading import prepare_for_inference
    from h3o.lit.module import H3OModule
    from h3o.lit.optim import OptimConfig

    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), {
        "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
        "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
        "occ_head": {"channels": 8, "num_blocks": 1}, "aux": {"depth": None, "semantics": None, "normals": None}}))
    torch.manual_seed(0)
    module = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    randomise_norms(module.net)
    from h3o.bench.inputs import synthetic_inputs

    images, K, T = synthetic_inputs(6, (32, 64), seed=1)
    with torch.no_grad():
        ref = module(images, K, T)
        assert norms(module.net) > 0
        assert prepare_for_inference(module) is module and norms(module.net) == 0
        folded = module(images, K, T)
        assert torch.allclose(folded, ref, atol=1e-4, rtol=1e-4)
        assert (folded.argmax(1) == ref.argmax(1)).double().mean() > 0.999
        with autocast_ctx("cpu", "bf16"):
            low = module(images, K, T)
        assert low.dtype == torch.bfloat16 and (low.float().argmax(1) == ref.argmax(1)).double().mean() > 0.9
        with autocast_ctx("cpu", "none"):
            assert module(images, K, T).dtype == torch.float32
