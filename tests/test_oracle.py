"""The 2D-label ceiling (``python -m h3o.oracle``): a free logit volume fitted to one scene's 2D labels."""

import json

import pytest
import torch

from h3o.data.aux_labels import DEPTH_LABELS, NORMAL_LABELS, SEMANTIC_LABELS
from h3o.data.dataset import PreparedDataset
from h3o.data.synthetic import SyntheticConfig, ensure_dataset
from h3o.eval.oracle import fit_oracle, oracle_model_config, place_labels, placeable_pixels
from h3o.model.net import ModelConfig


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracle") / "data"
    ensure_dataset(SyntheticConfig(train=1, val=2, image_size=[48, 88], label_size=[24, 44]), root)
    return root


def model_config():
    m = ModelConfig(num_classes=18)
    m.grid.range_min, m.grid.range_max, m.grid.voxel_size = [-25.6, -25.6, -1.0], [25.6, 25.6, 5.4], 0.8
    m.renderer.rays_per_sample = 0
    return m


def test_oracle_config_reads_the_volume_as_logits_and_features():
    m = oracle_model_config(model_config())
    assert m.renderer.density_from == "occupancy" and m.aux.semantics.from_occupancy and m.occ_head.channels == 18


def test_fitted_volume_learns_the_scene_from_its_2d_labels(tiny):
    """From a nearly empty volume (every voxel free: mIoU 0 inside mask_camera), a few steps of 1024
    rays of one scene lower the rendered losses; the score is the argmax of the volume inside the mask."""
    ds = PreparedDataset(str(tiny), "val", None, 1, require_occ=True, labels=(DEPTH_LABELS, SEMANTIC_LABELS, NORMAL_LABELS))
    m = model_config()
    m.renderer.rays_per_sample = 1024
    vol, r = fit_oracle(ds[0], m, free_id=17, steps=6, lr=0.1)
    assert vol.shape == (1, 18, 64, 64, 8) and r.token == "syn_val_000000"
    assert r.last_loss < 0.95 * r.first_loss and r.rays_per_step == 1024
    assert r.miou == 0.0 and bool((vol.argmax(1) == 17).float().mean() > 0.99)  # still nearly empty after 6 steps: all free


def test_placed_labels_known_answer():
    """A camera at the origin looking along ego +x, 3x3 label pixels (focal 1, centre pixel on the axis):
    depth 1.22 puts the axis pixel's point at x = 1.22 m (voxel x 8 of 0.2 m from -0.5, y 2, z 2) and the
    pixel left of it at (1.22, 1.22, 0) (voxel 8, 8, 2); two points of class 2 and one of class 5 share the
    axis voxel (the third through a second camera), which takes 2; a pixel without depth, one labelled
    255 and one labelled free place nothing; every other voxel is free (17)."""
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]])
    depth = torch.zeros(2, 3, 3)
    sem = torch.full((2, 3, 3), 255, dtype=torch.long)
    depth[0, 1, 1], sem[0, 1, 1] = 1.22, 2
    depth[1, 1, 1], sem[1, 1, 1] = 1.26, 2
    depth[0, 1, 0], sem[0, 1, 0] = 1.22, 5  # u = 0: one unit left of the axis at z = 1, so y = +1.22
    depth[0, 0, 0], sem[0, 0, 0] = 1.22, 255  # no class
    depth[0, 2, 2], sem[0, 2, 2] = 1.22, 17  # free
    sem[0, 0, 1] = 4  # no depth
    cams = torch.stack([T, T])
    lab = place_labels(cams, torch.stack([K, K]), depth, sem, [-0.5, -0.5, -0.5], [3.5, 3.5, 0.5], 0.2, 18, 17)
    assert lab.shape == (20, 20, 5)
    want = torch.full((20, 20, 5), 17, dtype=torch.long)
    want[8, 2, 2] = 2  # x = 1.22 and 1.26 m
    want[8, 8, 2] = 5  # y = 1.22 m
    assert torch.equal(lab, want)
    assert placeable_pixels(depth, sem, 18, 17).sum() == 3  # the three points placed, not the free one
    sem[1, 1, 1] = 5  # now one point each of 2 and 5 share the axis voxel: the lower id wins
    depth[1, 1, 0], sem[1, 1, 0] = 1.26, 2  # and a class-2 point beside the class-5 one
    lab = place_labels(cams, torch.stack([K, K]), depth, sem, [-0.5, -0.5, -0.5], [3.5, 3.5, 0.5], 0.2, 18, 17)
    assert lab[8, 2, 2] == 2 and lab[8, 8, 2] == 2


def test_placement_command_scores_the_placed_labels(tiny, tmp_path, capsys):
    """--placement fits nothing: the record says so (method, no steps) and its score is that of the placed
    volume inside mask_camera, far above the empty volume's 0."""
    from h3o.oracle import main

    out = tmp_path / "p.json"
    assert main(["--conf", "conf/synthetic.yaml", f"data.root={tiny}", "data.synthetic=null", "--scenes", "1", "--placement",
                 "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["method"] == "placement" and res["steps"] == 0 and res["rays_per_sample"] == 0
    assert res["scenes"][0]["miou"] > 10 and res["scenes"][0]["rays_per_step"] > 100
    assert "placed-label mIoU over 1 scenes" in capsys.readouterr().out


def test_oracle_command(tiny, tmp_path, capsys):
    from h3o.oracle import main

    out = tmp_path / "o.json"
    assert main(["--conf", "conf/synthetic.yaml", f"data.root={tiny}", "data.synthetic=null", "--scenes", "1", "--steps", "3",
                 "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert len(res["scenes"]) == 1 and res["steps"] == 3 and res["rays_per_sample"] == 1024
    assert "oracle mIoU over 1 scenes" in capsys.readouterr().out


@pytest.fixture(scope="module")
def tiny_nb(tmp_path_factory):
    root = tmp_path_factory.mktemp("oracle_nb") / "data"
    ensure_dataset(SyntheticConfig(train=1, val=1, image_size=[48, 88], label_size=[24, 44], neighbours=2), root)
    return root


def test_oracle_and_bench_render_the_neighbouring_poses_they_are_given(tiny_nb, tmp_path):
    """data.neighbour_views reaches the oracle's and the bench's samples: their rays then include
    neighbour rays (drawn from the same per-sample budget), and none without it."""
    from h3o.bench.measure import spec_for, train_job
    from h3o.bench.run import training_data
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.oracle import main

    got = {}
    for k in (0, 2):
        out = tmp_path / f"o{k}.json"
        assert main(["--conf", "conf/synthetic.yaml", f"data.root={tiny_nb}", "data.synthetic=null", "data.transform.flip_prob=0",
                     f"data.neighbour_views={k}", "--scenes", "1", "--steps", "2", "--json", str(out)]) == 0
        got[k] = json.loads(out.read_text())
    assert got[0]["scenes"][0]["neighbour_rays_per_step"] == 0 and got[2]["neighbour_views"] == 2
    assert 0 < got[2]["scenes"][0]["neighbour_rays_per_step"] < got[2]["scenes"][0]["rays_per_step"] == 1024
    cfg = to_object(load_config(["conf/synthetic.yaml"], [f"data.root={tiny_nb}", "data.synthetic=null", "data.transform.flip_prob=0",
                                                           "data.neighbour_views=2", "data.batch_size=1", "model.backbone.channels=8",
                                                           "model.occ_head.channels=8"]))
    data = training_data(cfg, cfg.model)
    assert data["neighbours"] == 2
    res = train_job(spec_for(cfg.model, image_size=[48, 88], label_size=[24, 44], n_cams=6, device="cpu", amp="none",
                             repeats=1, data=data, rays_per_sample=64))
    assert 0 < res["neighbour_rays"] < res["num_rays"] == 64


def test_oracle_resumes_from_its_json_and_refuses_other_settings(tiny, tmp_path, capsys, monkeypatch):
    """The JSON is written after each scene: a run stopped in its second scene resumes with that scene only;
    a file of other settings, or holding more scenes than asked, is refused and left as it was; a
    corrupt one is named."""
    import h3o.eval.oracle as library
    import h3o.oracle as oracle

    out = tmp_path / "o.json"
    args = ["--conf", "conf/synthetic.yaml", f"data.root={tiny}", "data.synthetic=null", "--steps", "2", "--json", str(out)]
    real, calls = library.fit_oracle, []

    def stop_at_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # stopped in the middle of the second scene
        return real(*a, **k)

    monkeypatch.setattr(library, "fit_oracle", stop_at_second)
    with pytest.raises(KeyboardInterrupt):
        oracle.main(args + ["--scenes", "2"])
    assert [s["token"] for s in json.loads(out.read_text())["scenes"]] == ["syn_val_000000"]
    monkeypatch.setattr(library, "fit_oracle", lambda *a, **k: calls.append(1) or real(*a, **k))
    calls.clear()
    assert oracle.main(args + ["--scenes", "2"]) == 0 and len(calls) == 1  # the first scene from the file
    both = out.read_text()
    assert [s["token"] for s in json.loads(both)["scenes"]] == ["syn_val_000000", "syn_val_000001"] and "(from " in capsys.readouterr().out
    for extra, message in ((["--scenes", "2", "--lr", "0.05"], "other settings (lr)"), (["--scenes", "1"], "holds 2 scenes")):
        with pytest.raises(SystemExit):
            oracle.main(args + extra)
        assert message in capsys.readouterr().err and out.read_text() == both
    out.write_text("{not json")
    with pytest.raises(SystemExit):
        oracle.main(args + ["--scenes", "2"])
    assert str(out) in capsys.readouterr().err
