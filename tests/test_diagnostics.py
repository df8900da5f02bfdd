"""The gradient-share diagnostic: per-term gradients on the occupancy features add up and scale."""

import copy
import math

import pytest
import torch
from test_lit_reconstruction import batch, tiny_cfg

from h3o.diagnostics import format_shares
from h3o.lit.gradients import feature_gradient_shares, loss_terms_from_features, term_gradients
from h3o.lit.module import H3OModule, OptimConfig


def make(enabled=("depth", "semantics", "normals"), weights=None):
    cfg = tiny_cfg(list(enabled))
    for name, w in (weights or {}).items():
        getattr(cfg.aux, name).weight = w
    m = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    m.renderer.eval()  # no jitter: two forward passes give the same rays and samples
    return m


def test_term_gradients_sum_to_the_total_gradient():
    torch.manual_seed(0)
    m = make()
    b = batch(B=2)
    grads, terms, weights = term_gradients(m, b, rays_per_sample=0)
    assert set(grads) == {"occ", "depth", "semantics", "normals", "distortion"}
    feats, terms2, _ = loss_terms_from_features(m, b, rays_per_sample=0)
    total = sum(weights[k] * v for k, v in terms2.items())
    (g_total,) = torch.autograd.grad(total, feats)
    assert torch.allclose(sum(grads.values()), g_total, atol=1e-6, rtol=1e-4)
    assert all(grads[k].abs().sum() > 0 for k in grads)


def test_shares_scale_with_the_weights_and_sum_to_one():
    b = batch(B=1)
    torch.manual_seed(0)
    a = feature_gradient_shares(make(weights={"depth": 0.05}), b, rays_per_sample=0)
    torch.manual_seed(0)
    c = feature_gradient_shares(make(weights={"depth": 0.5}), b, rays_per_sample=0)
    assert c["depth"]["grad_norm"] == pytest.approx(10 * a["depth"]["grad_norm"], rel=1e-4)
    assert c["occ"]["grad_norm"] == pytest.approx(a["occ"]["grad_norm"], rel=1e-5)
    assert sum(s["share"] for s in a.values()) == pytest.approx(1.0)
    assert a["occ"]["cos_occ"] == pytest.approx(1.0) and a["occ"]["voxels_reached"] == 1.0
    assert 0 < a["depth"]["voxels_reached"] < 1  # the rays of one camera touch part of the grid
    assert "depth" in format_shares(a)


def test_3d_only_has_all_the_share():
    m = H3OModule(tiny_cfg([]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    s = feature_gradient_shares(m, batch())
    assert list(s) == ["occ"] and s["occ"]["share"] == 1.0 and math.isfinite(s["occ"]["grad_norm"])


def _saved(module, path):
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "global_step": 0}, path)
    return path


def test_a_checkpoint_is_diagnosed_under_the_commands_loss_weights(tmp_path):
    """``--ckpt`` loads the weights into the command's config: its loss weights apply (they did not)."""
    from h3o.eval.loading import load_weights_into
    from h3o.lit.checkpoints import CheckpointError

    torch.manual_seed(0)
    trained = make()
    ckpt = _saved(trained, tmp_path / "m.ckpt")
    now = make(weights={"depth": 0.5})
    diffs = load_weights_into(now, ckpt)
    assert diffs == ["model.aux.depth.weight: 0.05 in checkpoint, 0.5 now"]
    assert all(torch.equal(a, b) for a, b in zip(now.state_dict().values(), trained.state_dict().values()))
    assert now.renderer.loss_weights()["depth"] == 0.5
    # a head the checkpoint has and the command turns off is dropped; one it lacks is refused
    fewer = make(enabled=("depth", "semantics"))
    assert any(d.startswith("model.aux.normals") for d in load_weights_into(fewer, ckpt))
    with pytest.raises(CheckpointError, match="no weights for"):
        load_weights_into(make(), _saved(make(enabled=("depth",)), tmp_path / "depth_only.ckpt"))
    # a model key the checkpoint lacks (added to the schema since) counts where the command sets it off
    # its default: the checkpoint was trained with the default
    from dataclasses import asdict

    from h3o.lit.checkpoints import check_compatible

    old = torch.load(ckpt, weights_only=True)
    del old["hyper_parameters"]["model"]["lifter"]["chunk"], old["hyper_parameters"]["model"]["occ_head"]["channels"]
    defaults = asdict(type(trained.model_cfg)())
    cfg = copy.deepcopy(trained.model_cfg)
    cfg.lifter.chunk, cfg.occ_head.channels = defaults["lifter"]["chunk"], defaults["occ_head"]["channels"]
    assert check_compatible(old, "old.ckpt", cfg) == []  # both at their defaults
    cfg.lifter.chunk += 1
    assert check_compatible(old, "old.ckpt", cfg) == [
        f"model.lifter.chunk: absent in checkpoint (default {cfg.lifter.chunk - 1}), {cfg.lifter.chunk} now"]
    cfg.occ_head.channels += 4
    with pytest.raises(CheckpointError, match=r"old.ckpt .*model.occ_head.channels: absent in checkpoint \(default "
                       + str(cfg.occ_head.channels - 4) + r"\), " + str(cfg.occ_head.channels) + " now"):
        check_compatible(old, "old.ckpt", cfg)


def test_the_command_diagnoses_the_objective_fit_trains(tmp_path, monkeypatch, capsys):
    """``model.class_weighting: log_inverse``: the module diagnosed carries the class weights fit computes,
    tempered by the config's ``model.class_weight_power`` (it was built without them, so its 3D loss was not
    the trained one)."""
    from pathlib import Path

    from test_trust import make_dataset, overrides

    from h3o import diagnostics
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.eval.label_stats import log_inverse_class_weights

    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    make_dataset(tmp_path / "data")
    argv = ["--conf", "conf/synthetic.yaml", *overrides(tmp_path), "model.class_weighting=log_inverse", "--batches", "1"]
    seen, shares = [], diagnostics.feature_gradient_shares
    monkeypatch.setattr(diagnostics, "feature_gradient_shares", lambda module, batch: (seen.append(module), shares(module, batch))[1])
    assert diagnostics.main(argv) == 0
    cfg = to_object(load_config(["conf/synthetic.yaml"], argv[2:-2]))
    expected, _ = log_inverse_class_weights(cfg.data, power=float(cfg.model.class_weight_power))
    assert len(seen) == 1 and seen[0].class_weights is not None
    assert seen[0].class_weights.tolist() == pytest.approx(expected) and len(set(expected)) > 1
    out = capsys.readouterr().out
    assert "class weights (log_inverse" in out and "mean over 1 training batches" in out
