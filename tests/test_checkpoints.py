"""Which model settings a checkpoint may differ in from the command's config (``h3o.lit.checkpoints``)."""

import copy
from dataclasses import asdict

import pytest
from test_lit_reconstruction import tiny_cfg

from h3o.lit.checkpoints import CheckpointError, check_compatible
from h3o.model.net import H3ONet, ModelConfig

# (key path under model, a value other than the default): settings of speed or of the loss, no weight
NO_WEIGHT_SETTINGS = [
    (("lifter", "sampler"), "grid_sample"),
    (("lifter", "sparse"), False),
    (("lifter", "chunk"), 4096),
    (("occ_head", "weight_grad"), "depth_slices"),
    (("occ_head", "channels_last"), False),
    (("backbone", "channels_last"), False),
    (("lovasz_weight",), 0.5),
    (("renderer", "ray_chunk"), 128),
    (("decision", "free_threshold"), 0.7),
]


def _with(cfg: ModelConfig, path, value) -> ModelConfig:
    out = copy.deepcopy(cfg)
    obj = out
    for name in path[:-1]:
        obj = getattr(obj, name)
    setattr(obj, path[-1], value)
    return out


def _checkpoint(cfg: ModelConfig) -> dict:
    return {"state_dict": {}, "hyper_parameters": {"model": asdict(cfg)}}


def _weight_shapes(cfg: ModelConfig) -> dict:
    return {k: tuple(v.shape) for k, v in H3ONet(cfg).state_dict().items()}


@pytest.mark.parametrize(("path", "value"), NO_WEIGHT_SETTINGS, ids=[".".join(p) for p, _ in NO_WEIGHT_SETTINGS])
def test_a_setting_that_changes_no_weight_does_not_block_loading(path, value):
    """A checkpoint trained with the setting off its default is accepted by a default config, the
    difference is reported, and the network built under either config has the same weights."""
    now = tiny_cfg([])
    trained = _with(now, path, value)
    key = "model." + ".".join(path)
    assert check_compatible(_checkpoint(trained), "speed.ckpt", now) == [
        f"{key}: {value!r} in checkpoint, {getattr_path(now, path)!r} now"]
    assert _weight_shapes(trained) == _weight_shapes(now)  # the claim the key list rests on


def getattr_path(cfg, path):
    for name in path:
        cfg = getattr(cfg, name)
    return cfg


@pytest.mark.parametrize(("path", "value"), [(("occ_head", "channels"), 16), (("lifter", "append_count"), True),
                                             (("backbone", "name"), "resnet34")])
def test_a_setting_that_shapes_the_weights_is_refused(path, value):
    now = tiny_cfg([])
    trained = _with(now, path, value)
    assert _weight_shapes(trained) != _weight_shapes(now)
    with pytest.raises(CheckpointError, match=r"speed.ckpt .*model\." + r"\.".join(path)):
        check_compatible(_checkpoint(trained), "speed.ckpt", now)
