"""h3o.core.structured: stored dicts back into config dataclasses, their differences, and the config checks."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import pytest
from omegaconf import OmegaConf

from h3o.core.structured import dataclass_from_dict


@dataclass
class Inner:
    """A nested block."""

    size: float = 0.4
    """A float field."""


@dataclass
class Outer:
    """A toy schema."""

    name: str = "a"
    """A string field."""
    inner: Inner = field(default_factory=Inner)
    """A nested dataclass."""
    tags: list[int] = field(default_factory=lambda: [1, 2])
    """A list field."""


def test_defaults_fill_missing_fields_and_nesting_is_rebuilt():
    got = dataclass_from_dict(Outer, {"inner": {"size": 0.8}}, "test")
    assert got == Outer(inner=Inner(size=0.8))
    assert isinstance(got.inner, Inner)
    assert dataclass_from_dict(Outer, None, "test") == Outer()
    assert dataclass_from_dict(Outer, OmegaConf.create({"name": "b"}), "test") == Outer(name="b")


def test_model_config_roundtrip_matches_the_old_expression():
    from h3o.model.net import ModelConfig

    d = asdict(ModelConfig())
    d["grid"]["voxel_size"] = 0.8
    old = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ModelConfig), d))
    assert dataclass_from_dict(ModelConfig, d, "checkpoint") == old


@pytest.mark.parametrize(
    "data, match",
    [
        ({"nmae": "x"}, r"ckpt a\.ckpt: Key 'nmae' not in 'Outer'"),
        ({"inner": {"size": "big"}}, r"ckpt a\.ckpt: .*could not be converted to Float \(key: inner\.size\)"),
        ({"inner": {"sise": 1.0}}, r"Did you mean: 'size'\? \(key: inner\.sise\)"),
        ([1, 2], r"ckpt a\.ckpt: expected a mapping of Outer fields, got list"),
    ],
)
def test_errors_name_the_source_and_the_key(data, match):
    with pytest.raises(ValueError, match=match):
        dataclass_from_dict(Outer, data, "ckpt a.ckpt")


def test_config_differences_visit_the_stored_keys_only():
    from h3o.core.structured import MISSING, config_differences

    stored = {"a": 1, "b": {"c": [1, 2], "d": "x", "gone": 3}, "e": (0.5,)}
    now = {"a": 2, "b": {"c": (1, 2), "d": "y", "new": 4}, "e": [0.5], "f": 1}
    assert config_differences(stored, now) == [("a", 1, 2), ("b.d", "x", "y"), ("b.gone", 3, MISSING)]
    assert config_differences(stored, now, "model")[0] == ("model.a", 1, 2)
    assert config_differences(stored, stored) == []


def test_module_built_directly_runs_the_config_checks():
    from h3o.lit.module import H3OModule
    from h3o.lit.optim import OptimConfig
    from h3o.model.net import ModelConfig

    names = [str(i) for i in range(18)]
    with pytest.raises(ValueError, match=r"^model\.occ_mask must be 'camera', 'lidar' or 'none', got 'x'$"):
        H3OModule(ModelConfig(occ_mask="x"), OptimConfig(), 17, names)
    with pytest.raises(ValueError, match=r"^optim\.lr must be > 0"):
        H3OModule(ModelConfig(), OptimConfig(lr=0.0), 17, names)
