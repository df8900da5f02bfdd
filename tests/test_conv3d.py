"""The depth-sliced weight gradient of the 3D convolution (h3o.model.conv3d) against PyTorch's own."""

import platform

import pytest
import torch
import torch.nn.functional as F

import h3o.model.conv3d as conv3d_mod
from h3o.config.load import ConfigError, load_config
from h3o.core.hardware import avx2_or_below
from h3o.model.conv3d import Conv3d, conv3d_depth_sliced, depth_sliced_weight_grad
from h3o.model.occ_head import OccHead, OccHeadConfig

CASES = [  # (kernel, stride, padding, input spatial size)
    ((3, 3, 3), (1, 1, 1), (1, 1, 1), (5, 4, 3)),
    ((3, 3, 3), (2, 2, 2), (1, 1, 1), (6, 5, 4)),  # the head's downsampling convolution, odd and even sizes
    ((2, 3, 1), (2, 1, 1), (0, 1, 0), (5, 3, 4)),  # depth 2 with stride 2: the last depth is never read
    ((3, 1, 3), (1, 1, 2), (2, 0, 1), (3, 4, 5)),  # padding wider than half the kernel in depth
]


@pytest.mark.parametrize("kernel,stride,padding,size", CASES)
def test_gradcheck_float64(kernel, stride, padding, size):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, *size, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(4, 3, *kernel, dtype=torch.float64, generator=g, requires_grad=True)
    b = torch.randn(4, dtype=torch.float64, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: conv3d_depth_sliced(x, w, b, stride, padding), (x, w, b))


@pytest.mark.parametrize("kernel,stride,padding,size", CASES)
@pytest.mark.parametrize("channels_last", [True, False])
def test_weight_grad_equals_pytorchs_in_float32(kernel, stride, padding, size, channels_last):
    g = torch.Generator().manual_seed(1)
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    x = torch.randn(2, 8, *(2 * s for s in size), generator=g).contiguous(memory_format=fmt)
    w = torch.randn(16, 8, *kernel, generator=g).contiguous(memory_format=fmt)
    y = F.conv3d(x, w, stride=stride, padding=padding)
    gy = torch.randn(y.shape, generator=g).contiguous(memory_format=fmt)
    ref = torch.ops.aten.convolution_backward(gy, x, w, None, list(stride), list(padding), [1, 1, 1], False,
                                              [0, 0, 0], 1, [False, True, False])[1]
    got = depth_sliced_weight_grad(x, gy, w, stride, padding)
    assert got.shape == ref.shape and got.stride() == w.stride()
    assert float((got - ref).abs().max() / ref.abs().max()) < 1e-5


def test_a_hand_computed_weight_gradient():
    # x = 1 everywhere on a 1x1x3x1x1 input, kernel (3, 1, 1), padding 1 in depth, dL/dy = (1, 2, 3):
    # tap a reads input depth d + a - 1, so dW[a] = sum of dy over the outputs whose input exists:
    # a = 0 -> outputs 1, 2 (2 + 3 = 5); a = 1 -> all (6); a = 2 -> outputs 0, 1 (1 + 2 = 3)
    x = torch.ones(1, 1, 3, 1, 1)
    gy = torch.tensor([1.0, 2.0, 3.0]).view(1, 1, 3, 1, 1)
    got = depth_sliced_weight_grad(x, gy, torch.empty(1, 1, 3, 1, 1), (1, 1, 1), (1, 0, 0))
    assert got.flatten().tolist() == [5.0, 6.0, 3.0]


def test_auto_takes_the_depth_slices_only_in_fp32_cpu_training(monkeypatch):
    monkeypatch.setattr(conv3d_mod, "avx2_or_below", lambda: True)  # the CPU kind where they are measured faster
    calls = []
    real = conv3d_mod.depth_sliced_weight_grad
    monkeypatch.setattr(conv3d_mod, "depth_sliced_weight_grad", lambda *a: calls.append(1) or real(*a))
    conv = Conv3d(4, 4, 3, padding=1, bias=False)
    ref = torch.nn.Conv3d(4, 4, 3, padding=1, bias=False)
    assert conv.state_dict().keys() == ref.state_dict().keys()
    x = torch.randn(1, 4, 4, 4, 4)
    conv(x).sum().backward()
    assert calls == [1]
    with torch.no_grad():
        conv(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        conv(x).float().sum().backward()
    Conv3d(4, 4, 3, padding=1, weight_grad="onednn")(x).sum().backward()
    monkeypatch.setattr(conv3d_mod, "avx2_or_below", lambda: False)  # an AVX-512 CPU: oneDNN's own under auto
    Conv3d(4, 4, 3, padding=1, bias=False)(x).sum().backward()
    Conv3d(4, 4, (1, 3, 3), padding=(0, 1, 1), weight_grad="depth_slices")(x).sum().backward()  # depth 1: PyTorch's
    assert calls == [1]


@pytest.mark.parametrize("isa_cap, capability, expect", [
    ("", "AVX2", True), ("", "AVX512", False), ("AVX2", "AVX512", True), ("avx512_core_amx", "AVX2", False),
    ("DEFAULT", "AVX512", False), ("AVX10_1_512", "AVX2", False),
])
def test_the_vector_level_rule(monkeypatch, isa_cap, capability, expect):
    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", isa_cap)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    avx2_or_below.cache_clear()
    try:
        assert avx2_or_below() is expect
    finally:
        avx2_or_below.cache_clear()


@pytest.mark.parametrize("machine, isa_cap, capability, expect", [
    ("aarch64", "", "DEFAULT", False), ("arm64", "", "DEFAULT", False), ("aarch64", "", "SVE256", False),
    ("aarch64", "SVE_256", "SVE256", False), ("ppc64le", "", "VSX", False), ("riscv64", "", "DEFAULT", False),
    ("x86_64", "", "DEFAULT", True), ("AMD64", "", "AVX2", True), ("i686", "", "DEFAULT", True),
])
def test_the_vector_level_rule_is_false_off_x86(monkeypatch, machine, isa_cap, capability, expect):
    """AVX2 and AVX-512 are x86 levels: an ARM, POWER or RISC-V CPU (whose ATen capability reads 'DEFAULT' or
    'SVE256', never 'AVX512') is not a CPU of AVX2 or below, so the measured x86 rule does not apply there."""
    monkeypatch.setattr(platform, "machine", lambda: machine)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", isa_cap)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    avx2_or_below.cache_clear()
    try:
        assert avx2_or_below() is expect
    finally:
        avx2_or_below.cache_clear()


def test_the_heads_gradients_equal_pytorchs():
    torch.manual_seed(0)
    cfg = OccHeadConfig(channels=8, num_blocks=1, coarse_blocks=1, weight_grad="depth_slices")
    head = OccHead(cfg, 5, 4)
    ref = OccHead(OccHeadConfig(channels=8, num_blocks=1, coarse_blocks=1, weight_grad="onednn"), 5, 4)
    ref.load_state_dict(head.state_dict())
    x = torch.randn(2, 5, 8, 6, 4)
    grads = []
    for h in (head, ref):
        h.zero_grad()
        _, logits = h(x)
        (logits.square().mean()).backward()
        grads.append({n: p.grad.clone() for n, p in h.named_parameters()})
    for name, g in grads[1].items():
        assert float((grads[0][name] - g).abs().max()) <= 1e-5 * float(g.abs().max()) + 1e-8, name


def test_a_weight_grad_typo_names_the_key():
    with pytest.raises(ConfigError, match=r"model\.occ_head\.weight_grad must be one of"):
        load_config(["conf/synthetic.yaml"], ["model.occ_head.weight_grad=ondnn"])
