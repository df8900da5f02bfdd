"""Every config under conf/ loads and builds; typos and wrong types fail naming the key."""

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from h3o.config.load import load_config
from h3o.config.schema import to_object
from h3o.core.structured import ConfigError
from h3o.model.net import H3ONet, build_renderer

ROOT = Path(__file__).resolve().parents[1]
BASES = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "conf").glob("*.yaml"))
EXPERIMENTS = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "conf" / "experiments").glob("*.yaml"))


def build_on_meta(cfg):
    with torch.device("meta"):
        net = H3ONet(cfg.model)
        renderer = build_renderer(cfg.model, free_id=0)  # any id: building reads no data
    return net, renderer


@pytest.mark.parametrize("base", BASES)
def test_base_config_loads_and_builds(base, monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = to_object(load_config([base]))
    net, renderer = build_on_meta(cfg)
    assert net.grid_shape == tuple(cfg.model.grid.shape)
    assert sum(p.numel() for p in net.parameters()) > 0
    assert renderer is not None  # every base config trains with the auxiliary heads


@pytest.mark.parametrize("experiment", EXPERIMENTS)
@pytest.mark.parametrize("base", ["conf/synthetic.yaml", "conf/occ3d_nuscenes.yaml"])
def test_experiment_overrides_apply_to_bases(base, experiment, monkeypatch):
    """Each value the experiment file sets is the loaded config's."""
    monkeypatch.chdir(ROOT)
    loaded = load_config([base, experiment])
    leaves = list(yaml_leaves(OmegaConf.to_container(OmegaConf.load(experiment))))
    assert leaves
    for key, value in leaves:
        assert selected(loaded, key) == value, key
    build_on_meta(to_object(loaded))


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_changes_a_base(experiment, monkeypatch):
    """An experiment sets at least one value other than a base's (paper_heads is the paper's own
    setting, so a no-op on conf/occ3d_nuscenes.yaml, but not on the synthetic recipe)."""
    monkeypatch.chdir(ROOT)
    leaves = [(k, v) for k, v in yaml_leaves(OmegaConf.to_container(OmegaConf.load(experiment))) if k != "name"]
    assert any(selected(load_config([base]), k) != v for base in ("conf/synthetic.yaml", "conf/occ3d_nuscenes.yaml") for k, v in leaves)


def selected(cfg, key):
    """The plain value (dicts and lists as containers) at a dotted key, None where absent."""
    return OmegaConf.to_container(OmegaConf.create({"v": OmegaConf.select(cfg, key)}))["v"]


def yaml_leaves(tree, prefix=""):
    """(dotted key, value) of every leaf of a nested dict; None and lists are leaves."""
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            yield from yaml_leaves(v, key + ".")
        else:
            yield key, v


def test_paper_setting_values(monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = to_object(load_config(["conf/occ3d_nuscenes.yaml"]))
    assert cfg.model.backbone.name == "resnet101"
    assert cfg.data.transform.image_size == [352, 704]
    assert cfg.model.grid.shape == (200, 200, 16)
    assert cfg.optim.lr == 2e-4 and cfg.trainer.max_epochs == 24
    assert [cfg.model.aux.depth.weight, cfg.model.aux.semantics.weight, cfg.model.aux.normals.weight] == [0.05] * 3
    assert cfg.model.renderer.distortion_weight == 0.005 and cfg.model.renderer.step_ratio == 0.5
    kitti = to_object(load_config(["conf/semantickitti.yaml"]))
    assert kitti.model.grid.shape == (256, 256, 32) and kitti.data.transform.image_size == [192, 640]


def test_3d_only_experiment_builds_no_renderer(monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = to_object(load_config(["conf/synthetic.yaml", "conf/experiments/3d_only.yaml"]))
    assert build_renderer(cfg.model) is None


def test_typo_is_named_with_suggestion():
    with pytest.raises(ConfigError, match=r"depht.*(Did you mean|depth)"):
        load_config([], ["model.aux.depht.weight=0.1"])


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match="max_epochs"):
        load_config([], ["trainer.max_epochs=lots"])


def test_typo_in_file_names_the_file(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("model:\n  occ_haed: {channels: 8}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*occ_haed"):
        load_config([str(f)])


def test_missing_file_and_bad_override():
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(["conf/nope.yaml"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config([], ["model.aux.depth"])


def test_head_toggles_from_overrides():
    cfg = to_object(load_config([], ["model.aux.depth=null", "model.aux.normals.enabled=false"]))
    assert cfg.model.aux.depth is None and cfg.model.aux.normals.enabled is False
    with torch.device("meta"):
        r = build_renderer(cfg.model)
    assert list(r.heads) == ["semantics"]
