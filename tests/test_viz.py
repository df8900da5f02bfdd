"""h3o.viz.figures: the array functions give known answers and the pictures show their input."""

import io

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from h3o.data.classes import IGNORE_INDEX, OCC3D_CLASSES, OCC3D_FREE
from h3o.data.contract import IMAGENET_MEAN, IMAGENET_STD
from h3o.viz import figures as viz

CAR = OCC3D_CLASSES.index("car")
VEG = OCC3D_CLASSES.index("vegetation")


def png_pixels(fig) -> np.ndarray:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    buf.seek(0)
    return (imread(buf)[..., :3] * 255).round().astype(np.uint8)


def colour_fraction(img: np.ndarray, rgb) -> float:
    return float((np.abs(img.astype(int) - np.asarray(rgb, int)).sum(-1) <= 6).mean())


def test_palette_is_fixed_and_distinct():
    assert viz.palette(18) is viz.OCC3D_PALETTE and viz.OCC3D_PALETTE.shape == (18, 3)
    assert len({tuple(c) for c in viz.OCC3D_PALETTE}) == 18
    assert tuple(viz.OCC3D_PALETTE[CAR]) == (0, 150, 245)
    assert viz.palette(20).shape == (20, 3)


def test_bev_labels_takes_the_topmost_occupied_voxel_and_respects_the_mask():
    occ = np.full((3, 2, 4), OCC3D_FREE)
    occ[0, 0, 0] = 11  # road at the bottom
    occ[0, 0, 2] = CAR  # car above it
    occ[1, 1, 1] = VEG
    mask = np.ones_like(occ, bool)
    mask[0, 0, 2] = False  # the car is unobserved
    bev = viz.bev_labels(occ, OCC3D_FREE)
    assert bev[0, 0] == CAR and bev[1, 1] == VEG and bev[2, 0] == OCC3D_FREE
    assert viz.bev_labels(occ, OCC3D_FREE, mask)[0, 0] == 11
    with pytest.raises(ValueError, match=r"\(X, Y, Z\)"):
        viz.bev_labels(occ[..., 0], OCC3D_FREE)


def test_bev_errors_codes():
    F = OCC3D_FREE
    gt = np.array([[F, CAR, CAR, F, CAR]])
    pred = np.array([[F, CAR, F, VEG, VEG]])
    assert viz.bev_errors(pred, gt, F).tolist() == [[0, 1, 3, 2, 4]]


def test_bev_image_puts_forward_up_and_left_left():
    a = np.zeros((4, 5), int)
    a[3, 4] = 1  # most forward (+x), most left (+y)
    assert viz.bev_image(a)[0, 0] == 1


def test_plot_bev_of_a_one_class_grid_shows_that_colour():
    occ = np.full((32, 32, 4), OCC3D_FREE)
    occ[..., 0] = CAR
    img = png_pixels(viz.plot_bev(occ, occ, OCC3D_FREE))
    assert colour_fraction(img, viz.OCC3D_PALETTE[CAR]) > 0.15  # two of three panels are car-blue
    assert colour_fraction(img, viz.ERROR_RGB[1]) > 0.07  # the error panel says "correct"
    assert colour_fraction(img, viz.ERROR_RGB[2]) < 0.01  # and shows no false positive


def test_project_occupancy_known_pixel_and_nearest_wins():
    # A camera at the origin looking along +x (camera z = ego x), 100 x 100 px, f = 50, c = (49.5, 49.5).
    cam2ego = torch.eye(4)
    cam2ego[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[50.0, 0.0, 49.5], [0.0, 50.0, 49.5], [0.0, 0.0, 1.0]])
    occ = np.full((10, 1, 1), OCC3D_FREE)
    occ[9, 0, 0] = VEG  # far voxel, centre (9.5, 0, 0) with range_min (0, -0.5, -0.5)
    occ[4, 0, 0] = CAR  # near voxel on the same ray
    proj = viz.project_occupancy(occ, cam2ego[None], K[None], (100, 100), (0.0, -0.5, -0.5), 1.0, OCC3D_FREE)
    assert proj.shape == (1, 100, 100)
    assert proj[0, 50, 50] == CAR  # (49.5 + 0) rounds to the pixel at the principal point
    # The near voxel (depth 4.5 m) is a square of half-width min(floor(50 / (2 * 4.5)), 4) = 4 px; the
    # far one (9.5 m, half-width 2) lies behind it, hidden.
    assert (proj == CAR).sum() == 81 and (proj[0, 46:55, 46:55] == CAR).all() and (proj == VEG).sum() == 0
    occ[4, 0, 0] = OCC3D_FREE
    proj = viz.project_occupancy(occ, cam2ego[None], K[None], (100, 100), (0.0, -0.5, -0.5), 1.0, OCC3D_FREE)
    assert (proj == VEG).sum() == 25 and proj[0, 50, 50] == VEG
    # Nearest wins per pixel whatever the order: a near voxel beside (not in front of) a far one.
    occ[:] = OCC3D_FREE
    occ[9, 0, 0], occ[5, 0, 0] = VEG, CAR
    proj = viz.project_occupancy(occ, cam2ego[None], K[None], (100, 100), (0.0, -0.5, -0.5), 1.0, OCC3D_FREE, max_radius=1)
    assert (proj == CAR).sum() == 9 and (proj == VEG).sum() == 0


def test_zbuffer_shared_with_the_lidar_labels_keeps_the_nearest_and_the_value_dtype():
    """The one z-buffer (h3o.data.lidar2d.zbuffer) behind project_occupancy and the LiDAR 2D labels."""
    from h3o.data.lidar2d import zbuffer

    pix = np.array([2, 0, 2, 2, 0])
    depth = np.array([5.0, 3.0, 1.5, 1.5, 4.0], np.float32)
    classes = np.array([7, 300, 9, 11, 4], np.int64)  # 300 would not fit the LiDAR labels' uint8
    d, v = zbuffer(pix, depth, classes, 4)
    assert d.tolist() == [3.0, 0.0, 1.5, 0.0]
    assert v.dtype == np.int64 and v.tolist() == [300, IGNORE_INDEX, 9, IGNORE_INDEX]  # a tie: first in input order
    d8, v8 = zbuffer(pix, depth, (classes % 200).astype(np.uint8), 4)
    assert v8.dtype == np.uint8 and v8.tolist() == [100, IGNORE_INDEX, 9, IGNORE_INDEX]
    assert zbuffer(pix, depth, None, 4)[1] is None


def test_camera_overlay_blends_the_projected_class_colour():
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    images = ((torch.zeros(2, 3, 40, 60) - mean) / std)  # black images in the contract's normalisation
    assert viz.denormalise(images).max() == 0
    proj = np.full((2, 40, 60), IGNORE_INDEX)
    proj[0] = CAR
    img = png_pixels(viz.plot_camera_overlay(images, proj, alpha=1.0))
    assert colour_fraction(img, viz.OCC3D_PALETTE[CAR]) > 0.1
    with pytest.raises(ValueError, match="differ"):
        viz.plot_camera_overlay(images, proj[:1])


def test_rendered_maps_beside_labels():
    N, h, w = 2, 12, 20
    rendered = {"depth": torch.full((N, h, w, 2), 5.0), "semantics": torch.zeros(N, h, w, 18), "normals": torch.zeros(N, h, w, 3)}
    rendered["semantics"][..., CAR] = 1.0
    rendered["normals"][..., 2] = -1.0
    maps = viz.rendered_to_maps(rendered)
    assert maps["depth"].shape == (N, h, w) and (maps["semantics"] == CAR).all()
    labels = {"depth": torch.full((N, h, w), 5.0), "semantics": torch.full((N, h, w), VEG), "normals": torch.zeros(N, 3, h, w)}
    img = png_pixels(viz.plot_rendered_maps(maps, labels))
    assert colour_fraction(img, viz.OCC3D_PALETTE[CAR]) > 0.01 and colour_fraction(img, viz.OCC3D_PALETTE[VEG]) > 0.01
    assert viz.normals_rgb(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])).tolist() == [[127, 127, 0], [0, 0, 0]]
    with pytest.raises(ValueError, match="no rendered map"):
        viz.plot_rendered_maps({}, labels)


def test_iou_bars_and_voxels_write_pngs(tmp_path):
    fig = viz.plot_iou_bars({"car": 80.0, "bus": None, "vegetation": 10.0}, reference={"car": 5.0})
    img = png_pixels(fig)
    assert colour_fraction(img, viz.OCC3D_PALETTE[CAR]) > 0.02
    occ = np.full((8, 8, 4), OCC3D_FREE)
    occ[1:5, 1:5, 0] = VEG
    p = viz.save_png(viz.plot_voxels_3d(occ, OCC3D_FREE, range_min=(-4, -4, 0), voxel_size=1.0), tmp_path / "a" / "v.png")
    assert p.is_file()
    img = (imread(p)[..., :3] * 255).round().astype(np.uint8)
    assert colour_fraction(img, viz.OCC3D_PALETTE[VEG]) > 0.002


def test_evaluate_viz_writes_the_pictures_of_n_samples(tmp_path):
    """``python -m h3o.evaluate --conf ... --ckpt ... --viz 1``, with an untrained tiny model."""
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.data.synthetic import SyntheticConfig, ensure_dataset
    from h3o.evaluate import main
    from h3o.train.run import build_module

    root = tmp_path / "syn"
    ensure_dataset(SyntheticConfig(train=2, val=2, image_size=[48, 88], label_size=[24, 44]), root)
    overrides = [f"data.root={root}", "data.synthetic=null", "data.num_workers=0", "trainer.progress_bar=false",
                 "model.backbone.channels=8", "model.occ_head.channels=8", "model.occ_head.num_blocks=1"]
    cfg = to_object(load_config(["conf/synthetic.yaml"], overrides))
    torch.manual_seed(0)
    module = build_module(cfg)
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    ckpt.parent.mkdir(parents=True)
    torch.save({"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict()}, ckpt)
    results = main(["--conf", "conf/synthetic.yaml", *overrides, "--ckpt", str(ckpt), "--no-rayiou", "--viz", "1"])
    viz_dir = tmp_path / "run" / "viz"
    tok = "syn_val_000000"
    names = sorted(p.name for p in viz_dir.glob("*.png"))
    assert names == sorted([f"{tok}_{k}.png" for k in ("bev", "voxels_gt", "voxels_pred", "cameras", "rendered")] + ["per_class_iou.png"])
    assert results["num_samples"] == 2
    # The GT BEV panel of a real scene shows road (driveable_surface) in its palette colour.
    img = (imread(viz_dir / f"{tok}_bev.png")[..., :3] * 255).round().astype(np.uint8)
    assert colour_fraction(img, viz.OCC3D_PALETTE[OCC3D_CLASSES.index("driveable_surface")]) > 0.01
