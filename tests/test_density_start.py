"""The two settings of the untrained density, ``renderer.initial_density`` and ``renderer.density_shift``,
and the depth head's ``inside_grid_only`` under ``free_rays``: combinations that would silently stack or do
nothing are refused at load, naming the keys."""

import pytest

from h3o.config.load import ConfigError, load_config
from h3o.model.renderer import RendererConfig


def test_initial_density_and_density_shift_do_not_stack():
    """Under density_from=features both move the start: softplus(softplus^-1(0.3) - 5) is 0.002 /m, neither
    setting's value. Each alone is accepted; both non-zero are refused naming both keys."""
    RendererConfig(initial_density=0.3).check()
    RendererConfig(density_shift=-5.0).check()
    with pytest.raises(ValueError, match=r"density_shift.*initial_density|initial_density.*density_shift"):
        RendererConfig(initial_density=0.3, density_shift=-5.0).check()
    with pytest.raises(ConfigError, match=r"model\.renderer.*density_shift.*initial_density"):
        load_config(["conf/occ3d_nuscenes.yaml"], ["model.renderer.density_shift=-5.0"])
    cfg = load_config(["conf/occ3d_nuscenes.yaml"], ["model.renderer.density_shift=-5.0", "model.renderer.initial_density=0"])
    assert cfg.model.renderer.density_shift == -5.0
