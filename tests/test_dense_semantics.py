"""Dense 2D semantics: the synthetic segmenter model, its files, the nuScenes --seg-dir maps and the head."""

import numpy as np
import pytest
import test_nuscenes_tables as nf
import torch
from PIL import Image

from h3o.data.classes import IGNORE_INDEX
from h3o.data.nuscenes.converter import CAMERAS, convert
from h3o.data.prepared import sample_dir
from h3o.data.synthetic import SyntheticConfig, grid_preset
from h3o.data.synthetic.sample import simulate
from h3o.data.synthetic.scene import CAR, TERRAIN, TRUCK, VEGETATION
from h3o.data.synthetic.segmenter import CONFUSED_AS, confuse_regions, displace_boundaries


def test_confusion_relabels_whole_regions():
    classes = np.array([[[CAR, CAR, TERRAIN], [CAR, TERRAIN, IGNORE_INDEX]]], np.uint8)
    objects = np.array([[[4, 4, 0], [4, 0, 0]]])
    rng = np.random.default_rng(0)
    assert np.array_equal(confuse_regions(classes, objects, rng, 0.0), classes)
    every = confuse_regions(classes, objects, rng, 1.0)  # the car (object 4) and the camera's terrain
    assert np.array_equal(every, np.array([[[TRUCK, TRUCK, VEGETATION], [TRUCK, VEGETATION, IGNORE_INDEX]]]))
    assert CONFUSED_AS[CAR] == TRUCK and all(v != k for k, v in CONFUSED_AS.items())


def test_boundaries_move_by_at_most_the_displacement():
    rng = np.random.default_rng(1)
    labels = np.zeros((2, 40, 60), np.uint8)
    labels[:, :, 30:] = 5  # one vertical boundary at x = 29.5
    assert np.array_equal(displace_boundaries(labels, rng, 0.0), labels)
    out = displace_boundaries(labels, rng, 2.0)
    changed = out != labels
    cols = np.nonzero(changed.any((0, 1)))[0]
    assert changed.any() and cols.min() >= 28 and cols.max() <= 31  # within 2 px of the boundary
    assert np.array_equal(displace_boundaries(labels, np.random.default_rng(1), 2.0)[0], displace_boundaries(labels, np.random.default_rng(1), 2.0)[0])


def test_synthetic_dense_semantics_label_every_surface_pixel_nearly_right():
    cfg = SyntheticConfig(seed=3)
    agree = []
    for i in range(3):
        s = simulate(cfg, "val", i, grid_preset("cpu"))
        dense, exact = s["semantics_dense"], s["sem_lab"]
        hit = np.isfinite(s["depth_lab"])
        # every pixel that sees a surface is labelled, the sky is not, up to the moved boundaries
        assert ((dense != IGNORE_INDEX) != hit).mean() < 0.05  # up to 3.0 % measured (seed 3)
        assert (dense != IGNORE_INDEX).sum() > 1.5 * (s["semantics"] != IGNORE_INDEX).sum()  # LiDAR: 45 % of 48x88 pixels
        agree.append((dense == exact)[hit].mean())
    assert 0.8 < np.mean(agree) < 0.99, agree  # a segmenter's errors: some, not most (0.76, 0.95, 0.86 measured)
    clean = simulate(SyntheticConfig(seed=3, seg_boundary_px=0.0, seg_confusion=0.0), "val", 0, grid_preset("cpu"))
    assert np.array_equal(clean["semantics_dense"], clean["sem_lab"])


def test_nuscenes_seg_dir_maps_are_resampled_to_the_labels(tmp_path):
    root, gts = nf.build(tmp_path)
    seg = tmp_path / "seg"
    fx = nf.fixture_json()
    for n, ch in enumerate(CAMERAS):  # 1600 x 900 maps: top half unlabelled (255), bottom left class n, right 11
        m = np.full((900, 1600), IGNORE_INDEX, np.uint8)
        m[450:, :800], m[450:, 800:] = n, 11
        p = seg / "samples" / ch / (fx["cameras"][ch]["path"][:-4] + ".png")
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(m).save(p)
    convert(root, gts, nf.VERSION, tmp_path / "out", label_size=(90, 160), seg_dir=seg)
    z = np.load(sample_dir(tmp_path / "out", nf.TOKEN) / "labels2d.npz")
    d = z["semantics_dense"]
    assert d.shape == (6, 90, 160) and d.dtype == np.uint8
    for n in range(6):
        assert (d[n, :45] == IGNORE_INDEX).all() and (d[n, 45:, :80] == n).all() and (d[n, 45:, 80:] == 11).all()
    # a camera's map missing, or a class id out of range: the sample and the file are named
    (seg / "samples" / "CAM_BACK" / (fx["cameras"]["CAM_BACK"]["path"][:-4] + ".png")).unlink()
    with pytest.raises(Exception, match="missing semantic map .*CAM_BACK"):
        convert(root, gts, nf.VERSION, tmp_path / "out2", label_size=(90, 160), seg_dir=seg)
    bad = np.full((900, 1600), 40, np.uint8)
    Image.fromarray(bad).save(seg / "samples" / "CAM_BACK" / (fx["cameras"]["CAM_BACK"]["path"][:-4] + ".png"))
    with pytest.raises(Exception, match="holds class 40"):
        convert(root, gts, nf.VERSION, tmp_path / "out3", label_size=(90, 160), seg_dir=seg)


def test_dense_head_trains_and_scores_beside_the_lidar_one():
    from test_lit_reconstruction import batch, tiny_cfg

    from h3o.lit.module import H3OModule
    from h3o.lit.optim import OptimConfig
    from h3o.model.heads.semantics import DenseSemanticHeadConfig

    cfg = tiny_cfg()
    cfg.aux.semantics_dense = DenseSemanticHeadConfig(weight=0.2)
    m = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    assert [s.key for s in m.label_specs()] == ["depth", "semantics", "normals", "semantics_dense"]
    assert m.renderer.loss_weights()["semantics_dense"] == 0.2
    b = batch(B=1)
    b["semantics_dense"] = torch.randint(0, 17, b["semantics"].shape, generator=torch.Generator().manual_seed(2))
    torch.manual_seed(0)
    terms = m.compute_losses(b)
    assert terms["semantics_dense"] > 0 and terms["semantics_dense"] != terms["semantics"]
    m.log = lambda *a, **k: None
    m.enable_full_eval(rayiou=False)
    with torch.no_grad():
        m.validation_step(b, 0)
    m.on_validation_epoch_end()
    rec = m.eval_results["reconstruction"]
    assert {"semantics_miou", "semantics_dense_miou"} <= set(rec)
