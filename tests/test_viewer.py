"""The 3D viewer: the page's data (known answers), the HTML's structure, both sources of the command, and the
page itself in a real headless browser (Debian's chromium + chromium-driver through selenium): it loads with
no console error and no network, draws, and its switches change the pixels as they should."""

from __future__ import annotations

import base64
import html.parser
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from h3o.core.io import save_npz_atomic
from h3o.data.classes import OCC3D_CLASSES
from h3o.data.colours import OCC3D_PALETTE
from h3o.data.rig import nuscenes_rig
from h3o.eval.viewer_sources import pick
from h3o.metrics import Occ3DMIoU
from h3o.viz.figures import ERROR_RGB
from h3o.viz.viewer_page import viewer_html, write_viewer
from h3o.viz.viewer_scene import ViewerConfig, camera_payload, frustum_corners, sample_iou, scene_payload, union_voxels

REPO = Path(__file__).resolve().parents[1]
OCC3D_GT = REPO / "tests" / "fixtures" / "occ3d_sample" / "labels.npz"
FREE, CAR, PEDESTRIAN, ROAD, VEGETATION = 17, 4, 7, 11, 16


def decode(payload: dict, key: str) -> np.ndarray:
    dtype = np.uint32 if key == "index" else np.uint8
    return np.frombuffer(base64.b64decode(payload["voxels"][key]), dtype=np.dtype(dtype).newbyteorder("<"))


# ------------------------------------------------------------------------------------ the page's data


def test_union_voxels_known_answer():
    gt = np.full((2, 3, 4), FREE, np.uint8)
    pred = gt.copy()
    gt[0, 0, 0], pred[0, 0, 0] = CAR, CAR  # correct
    gt[1, 2, 3] = PEDESTRIAN  # missed
    pred[0, 1, 2] = VEGETATION  # false occupied
    gt[1, 0, 1], pred[1, 0, 1] = ROAD, CAR  # wrong class
    mask = np.ones(gt.shape, bool)
    mask[1, 2, 3] = False
    v = union_voxels(gt, pred, FREE, mask)
    lin = lambda x, y, z: (x * 3 + y) * 4 + z
    assert v["index"].tolist() == [lin(0, 0, 0), lin(0, 1, 2), lin(1, 0, 1), lin(1, 2, 3)]
    assert v["gt"].tolist() == [CAR, FREE, ROAD, PEDESTRIAN]
    assert v["pred"].tolist() == [CAR, VEGETATION, CAR, FREE]
    assert v["error"].tolist() == [1, 2, 4, 3]  # correct, false occupied, wrong class, missed
    assert v["mask"].tolist() == [1, 1, 1, 0]
    with pytest.raises(ValueError, match=r"mask must be \(2, 3, 4\)"):
        union_voxels(gt, pred, FREE, mask[:1])


def test_sample_iou_equals_the_evaluation_metric():
    g = torch.Generator().manual_seed(0)
    gt = torch.randint(0, 18, (8, 8, 4), generator=g)
    pred = torch.where(torch.rand(gt.shape, generator=g) < 0.7, gt, torch.randint(0, 18, gt.shape, generator=g))
    mask = torch.rand(gt.shape, generator=g) < 0.8
    miou, per_class = sample_iou(gt, pred, 18, FREE, mask)
    metric = Occ3DMIoU(18, FREE)
    metric.update(pred[None], gt[None], mask[None])
    assert miou == pytest.approx(float(metric.compute()["miou"]) * 100, abs=0.01)
    assert len(per_class) == 18


def test_unknown_ground_truth_is_not_a_class_and_not_scored():
    """GT 255 (SemanticKITTI's invalid voxels, inside mask_camera): drawn as no GT class, counted as outside
    the mask, listed only where the prediction occupies it; the sample's IoU ignores it as the metric does."""
    gt = np.full((2, 2, 2), FREE, np.uint8)
    pred = gt.copy()
    gt[0, 0, 0] = pred[0, 0, 0] = CAR  # correct
    gt[0, 0, 1], pred[0, 0, 1] = 255, CAR  # unknown GT, predicted car
    gt[1, 1, 1] = 255  # unknown GT, predicted free: nothing to draw
    mask = np.ones(gt.shape, bool)
    v = union_voxels(gt, pred, FREE, mask)
    assert v["index"].tolist() == [0, 1] and v["gt"].tolist() == [CAR, FREE] and v["mask"].tolist() == [1, 0]
    miou, per_class = sample_iou(gt, pred, 18, FREE, mask)
    assert miou == 100.0 and per_class[CAR] == 100.0  # the car on the unknown voxel is no false positive
    scene = scene_payload(gt, pred, class_names=OCC3D_CLASSES, free_id=FREE, range_min=(0, 0, 0), voxel_size=1.0, token="t")
    assert scene["has_mask"] and scene["miou"] == 100.0  # the page offers the switch that hides the unknown voxels


def test_folder_mode_on_semantickitti_style_labels_equals_the_evaluation(tmp_path):
    """A prepared SemanticKITTI-style dataset (free 0, GT 255 inside the mask) as --gt-dir: the page is written
    with the dataset's grid and camera, and its mIoU is the one h3o.evaluate gives the same files."""
    from test_evaluate_preddir import write_prepared

    from h3o.data.classes import SEMANTICKITTI_CLASSES
    from h3o.evaluate import main as evaluate
    from h3o.view import main

    rng = np.random.default_rng(0)
    gt = rng.choice([0, 0, 0, 1, 9, 255], size=(8, 8, 2)).astype(np.uint8)
    pred = np.where(rng.random(gt.shape) < 0.7, gt, rng.choice([0, 1, 9, 15], size=gt.shape)).astype(np.uint8)
    pred[pred == 255] = 1
    root = tmp_path / "kitti"
    write_prepared(root, SEMANTICKITTI_CLASSES, 0, {"08_000000": (gt, np.ones_like(gt))}, {"val": ["08_000000"]}, images=True)
    save_npz_atomic(tmp_path / "pred" / "08_000000.npz", semantics=pred)
    written = main(["--pred-dir", str(tmp_path / "pred"), "--gt-dir", str(root), "--out", str(tmp_path / "out")])
    p = _Tags()
    p.feed(written[0].read_text())
    scene = json.loads(p.scripts["h3o-scene"])
    assert scene["grid"]["shape"] == [8, 8, 2] and scene["classes"]["free_id"] == 0 and scene["cameras"][0]["name"] == "front"
    assert 255 not in decode(scene, "gt").tolist()
    res = evaluate(["--pred-dir", str(tmp_path / "pred"), "--gt-dir", str(root), "--no-rayiou"])
    assert 0 < res["miou"] < 100 and scene["miou"] == pytest.approx(res["miou"], abs=0.005)


def test_frustum_corners_known_answer():
    K = np.array([[[100.0, 0, 49.5], [0, 100.0, 29.5], [0, 0, 1]]])
    c2e = np.eye(4)[None].copy()
    c = frustum_corners(c2e, K, (60, 100), depth=2.0)
    assert c.shape == (1, 5, 3)
    np.testing.assert_allclose(c[0, 0], [0, 0, 0])
    np.testing.assert_allclose(c[0, 1], [-1.0, -0.6, 2.0])  # top-left: ((-0.5 - 49.5) / 100 * 2, (-0.5 - 29.5) / 100 * 2)
    np.testing.assert_allclose(c[0, 3], [1.0, 0.6, 2.0])  # bottom-right
    # a camera looking forward (+x ego) from 1.5 m up: camera z -> ego x, camera x -> ego -y, camera y -> ego -z
    c2e[0, :3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    c2e[0, :3, 3] = [0, 0, 1.5]
    c = frustum_corners(c2e, K, (60, 100), depth=2.0)
    np.testing.assert_allclose(c[0, 0], [0, 0, 1.5])
    np.testing.assert_allclose(c[0, 1], [2.0, 1.0, 2.1])  # top-left is ahead, to the left and up


def test_camera_payload_scales_images_and_checks_counts():
    rig = nuscenes_rig((90, 160))
    images = np.zeros((6, 90, 160, 3), np.uint8)
    cams = camera_payload(rig.cam2ego, rig.cam2img, rig.image_size, rig.camera_names, images, ViewerConfig(image_width=40))
    assert [c["name"] for c in cams] == rig.camera_names and all(np.shape(c["corners"]) == (5, 3) for c in cams)
    im = Image.open(io.BytesIO(base64.b64decode(cams[0]["image"].split(",", 1)[1])))
    assert im.format == "JPEG" and im.size == (40, 22)
    with pytest.raises(ValueError, match="6 cameras, 2 names"):
        camera_payload(rig.cam2ego, rig.cam2img, rig.image_size, ["a", "b"])


def test_viewer_config_names_the_bad_field():
    with pytest.raises(ValueError, match="viewer.ego_box"):
        ViewerConfig(ego_box=(1, 0, 0, 1, 0, 1)).check()


class _Tags(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.scripts, self._in = [], {}, None

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag == "script":
            self._in = dict(attrs).get("id") or f"script{len(self.scripts)}"
            self.scripts[self._in] = ""

    def handle_endtag(self, tag):
        self._in = None

    def handle_data(self, data):
        if self._in:
            self.scripts[self._in] += data


def small_scene(cameras=True):
    """A 24 x 24 x 4 grid: a road layer; in the GT a pedestrian block, in the prediction a vegetation block
    elsewhere instead; a car tower that both have, outside mask_camera."""
    gt = np.full((24, 24, 4), FREE, np.uint8)
    gt[:, :, 1] = ROAD
    pred = gt.copy()
    gt[16:20, 3:7, 2:4] = PEDESTRIAN
    pred[3:7, 16:20, 2:4] = VEGETATION
    gt[2:4, 2:4, 2:4] = pred[2:4, 2:4, 2:4] = CAR
    mask = np.ones(gt.shape, bool)
    mask[2:4, 2:4, 2:4] = False
    cams = None
    if cameras:
        rig = nuscenes_rig((24, 44))
        images = np.zeros((6, 24, 44, 3), np.uint8)
        images[:] = (90, 90, 110)
        cams = camera_payload(rig.cam2ego, rig.cam2img, rig.image_size, rig.camera_names, images, ViewerConfig(frustum_depth=1.0))
    payload = scene_payload(gt, pred, class_names=OCC3D_CLASSES, free_id=FREE, range_min=[-6.0, -6.0, -1.0], voxel_size=0.5,
                            token="tiny </script> scene", mask=mask, cameras=cams, source="test")
    return gt, pred, mask, payload


def test_html_is_self_contained_and_holds_the_scene(tmp_path):
    gt, pred, mask, payload = small_scene()
    path = write_viewer(tmp_path / "v" / "tiny.html", payload)
    text = path.read_text(encoding="utf-8")
    assert list(tmp_path.joinpath("v").iterdir()) == [path]  # written atomically, nothing else left
    p = _Tags()
    p.feed(text)
    urls = [v for _, attrs in p.tags for k, v in attrs.items() if k in ("src", "href")]
    assert urls == [], f"the page must not load anything: {urls}"
    assert [t for t, _ in p.tags if t in ("link", "iframe", "img")] == []
    assert "THREE" in p.scripts["script0"] and "three.js" in text and "h3oViewer" in text
    scene = json.loads(p.scripts["h3o-scene"])  # the token's "</script>" did not end the element
    assert scene == json.loads(json.dumps(payload))
    assert scene["token"] == "tiny </script> scene" and "&lt;/script&gt;" in text.split("<title>")[1].split("</title>")[0]
    v = union_voxels(gt, pred, FREE, mask)
    for key in ("index", "gt", "pred", "error", "mask"):
        np.testing.assert_array_equal(decode(scene, key), v[key])
    assert scene["classes"]["colours"] == OCC3D_PALETTE.tolist() and len(scene["cameras"]) == 6
    for tag in ('id="layer-gt"', 'id="layer-pred"', 'id="layer-err"', 'id="mask-camera"', 'id="reset-view"', 'id="class-legend"'):
        assert tag in text


def test_occ3d_size_page_stays_small():
    """A real Occ3D-nuScenes GT (200 x 200 x 16, 39k occupied voxels) against a shifted copy: about 50k voxels."""
    with np.load(OCC3D_GT) as z:
        gt, mask = z["semantics"], z["mask_camera"].astype(bool)
    pred = np.roll(gt, 2, axis=0)
    rig = nuscenes_rig((900, 1600))
    cams = camera_payload(rig.cam2ego, rig.cam2img, rig.image_size, rig.camera_names, np.full((6, 900, 1600, 3), 128, np.uint8))
    payload = scene_payload(gt, pred, class_names=OCC3D_CLASSES, free_id=FREE, range_min=[-40, -40, -1], voxel_size=0.4,
                            token="occ3d", mask=mask, cameras=cams)
    text = viewer_html(payload)
    assert payload["voxels"]["count"] > 45_000
    assert len(text.encode()) < 5e6, f"{len(text) / 1e6:.1f} MB"  # docs/VIEWER.md: 1.25 MB, written in 0.1-0.25 s


def test_pick_names_missing_tokens():
    assert pick(["a", "b", "c"], None, 2, "split") == [0, 1]
    assert pick(["a", "b", "c"], ["c", "a"], 1, "split") == [2, 0]
    with pytest.raises(ValueError, match="split 'val' has no sample zz"):
        pick(["a", "b"], ["a", "zz"], 1, "split 'val'")


# ------------------------------------------------------------------------------------ the command


def test_help_names_both_modes(capsys):
    from h3o.view import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--pred-dir" in out and "--ckpt" in out and "--out" in out


def _folders(tmp_path, tokens=("tok_a", "tok_b")):
    with np.load(OCC3D_GT) as z:
        gt = {k: z[k] for k in ("semantics", "mask_lidar", "mask_camera")}
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gts"
    for i, tok in enumerate(tokens):
        save_npz_atomic(gt_dir / "scene-0001" / tok / "labels.npz", **gt)
        save_npz_atomic(pred_dir / f"{tok}.npz", semantics=np.roll(gt["semantics"], i + 1, axis=1))
    return pred_dir, gt_dir


def test_folder_mode_writes_one_page_per_sample(tmp_path, capsys):
    from h3o.view import main

    pred_dir, gt_dir = _folders(tmp_path)
    written = main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--out", str(tmp_path / "out"), "--limit", "2"])
    assert [p.name for p in written] == ["tok_a.html", "tok_b.html"]
    p = _Tags()
    p.feed(written[1].read_text())
    scene = json.loads(p.scripts["h3o-scene"])
    assert scene["grid"]["shape"] == [200, 200, 16] and len(scene["cameras"]) == 6  # the nominal rig's frustums
    assert "nominal nuScenes rig" in scene["source"] and "tok_b" in capsys.readouterr().out
    assert main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--out", str(tmp_path / "one"), "--tokens", "tok_b"])[0].name == "tok_b.html"


@pytest.mark.parametrize("args, expect", [
    (["--tokens", "nope"], "has no sample nope"),
    (["--limit", "0"], "--limit must be >= 1"),
    (["--conf", "x.yaml"], "give --conf FILE --ckpt CKPT"),
    (["model.x=1"], "key=value overrides belong to the checkpoint mode"),
])
def test_folder_mode_errors_name_the_problem(tmp_path, capsys, args, expect):
    from h3o.view import main

    pred_dir, gt_dir = _folders(tmp_path, ("tok_a",))
    with pytest.raises(SystemExit) as e:
        main(["--pred-dir", str(pred_dir), "--gt-dir", str(gt_dir), "--out", str(tmp_path / "out"), *args])
    assert e.value.code != 0 and expect in capsys.readouterr().err


def test_checkpoint_mode_runs_the_model_on_the_validation_split(tmp_path):
    """An untrained tiny model saved as an h3o checkpoint, on one generated synthetic validation scene."""
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.data.synthetic import SyntheticConfig, generate
    from h3o.lit.module import H3OModule
    from h3o.view import main

    data = tmp_path / "data"
    generate(SyntheticConfig(train=0, val=1, image_size=(48, 88), label_size=(24, 44)), data, progress=False)
    overrides = [f"data.root={data}", "data.num_workers=0", "model.backbone.channels=8", "model.occ_head.channels=8",
                 "model.occ_head.num_blocks=1", "model.occ_head.coarse_blocks=0"]
    conf = str(REPO / "conf" / "synthetic.yaml")
    cfg = to_object(load_config([conf], overrides))
    module = H3OModule(cfg.model, cfg.optim, free_id=FREE, class_names=OCC3D_CLASSES)
    ckpt = tmp_path / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    written = main(["--conf", conf, "--ckpt", str(ckpt), "--out", str(tmp_path / "out"), *overrides])
    assert [p.name for p in written] == ["syn_val_000000.html"]
    p = _Tags()
    p.feed(written[0].read_text())
    scene = json.loads(p.scripts["h3o-scene"])
    assert scene["grid"]["shape"] == [64, 64, 8] and [c["name"] for c in scene["cameras"]][0] == "CAM_FRONT"
    assert all(c["image"].startswith("data:image/jpeg;base64,") for c in scene["cameras"])
    assert str(ckpt) in scene["source"]
    # the folder mode on the same dataset, with its cameras: the GT as the prediction is all correct
    with np.load(data / "samples" / "syn_val_000000" / "labels.npz") as z:
        save_npz_atomic(tmp_path / "pred" / "syn_val_000000.npz", semantics=z["semantics"])
    written = main(["--pred-dir", str(tmp_path / "pred"), "--gt-dir", str(data / "samples"), "--data-root", str(data),
                    "--out", str(tmp_path / "out2")])
    p = _Tags()
    p.feed(written[0].read_text())
    folder_scene = json.loads(p.scripts["h3o-scene"])
    assert folder_scene["grid"] == scene["grid"] and folder_scene["cameras"][0]["corners"] == scene["cameras"][0]["corners"]
    assert set(decode(folder_scene, "error").tolist()) == {1} and folder_scene["miou"] == 100.0


# ------------------------------------------------------------------------------------ in a real browser


@pytest.fixture(scope="module")
def browser():
    """The headless chromium of ``python -m h3o.viz.viewer_shot``, its page area 900 x 600."""
    pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install -e '.[dev]')")
    from h3o.viz.viewer_shot import ShotError, open_browser

    try:
        d = open_browser((900, 600))
    except ShotError as e:
        pytest.skip(f"no headless browser ({e}; .ci/run installs them) to test the viewer page in a browser")
    yield d
    d.quit()


@pytest.fixture(scope="module")
def page(browser, tmp_path_factory):
    """The small scene's page, loaded once (``viewer_shot.wait_ready``: a page that does not load, or reports
    errors, fails here); each test leaves the panel as it found it."""
    from h3o.viz.viewer_shot import wait_ready

    _, _, _, payload = small_scene()
    path = write_viewer(tmp_path_factory.mktemp("viewer") / "tiny.html", payload)
    browser.get(path.as_uri())
    wait_ready(browser, 30)
    return browser


def shot(d) -> np.ndarray:
    from h3o.viz.viewer_shot import next_frame

    next_frame(d)  # the frame of the last change drawn
    png = d.find_element("css selector", "#view canvas").screenshot_as_png
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def share(img: np.ndarray, rgb, tol: float = 0.12) -> float:
    """Fraction of pixels of colour ``rgb`` up to the page's face shading (a brightness factor <= 1):
    same channel ratios (within ``tol``) and at least 45% of its brightness."""
    a = img.astype(np.float64) / 255
    c = np.asarray(rgb, np.float64) / 255
    top = a.max(-1, keepdims=True)
    same = (np.abs(a / np.maximum(top, 1e-3) - c / c.max()) < tol).all(-1)
    return float((same & (top[..., 0] > 0.45 * c.max())).mean())


def click(d, element_id):
    d.find_element("id", element_id).click()


def test_page_loads_offline_without_console_errors(page):
    assert page.execute_script("return document.documentElement.dataset.h3oReady") == "1"
    assert page.execute_script("return window.h3oErrors") == []
    severe = [e for e in page.get_log("browser") if e["level"] == "SEVERE"]
    assert severe == [], severe
    fetched = page.execute_script("return performance.getEntriesByType('resource').map(e => e.name)")
    assert [u for u in fetched if not u.startswith(("data:", "blob:"))] == []
    assert page.execute_script("return document.getElementById('title').textContent") == "tiny </script> scene"


def test_canvas_is_not_blank_and_shows_the_gt_classes(page):
    img = shot(page)
    background = (np.abs(img.astype(int) - [244, 244, 246]).sum(-1) <= 6).mean()
    assert background < 0.9, f"{background:.0%} of the canvas is background"
    assert share(img, OCC3D_PALETTE[ROAD]) > 0.05
    assert share(img, OCC3D_PALETTE[PEDESTRIAN]) > 0.002
    assert share(img, OCC3D_PALETTE[VEGETATION]) == 0  # a class of the prediction only


def test_a_class_toggle_hides_exactly_that_class(page):
    before = shot(page)
    click(page, f"class-{PEDESTRIAN}")
    after = shot(page)
    click(page, f"class-{PEDESTRIAN}")
    assert share(before, OCC3D_PALETTE[PEDESTRIAN]) > 0.002 and share(after, OCC3D_PALETTE[PEDESTRIAN]) == 0
    assert share(after, OCC3D_PALETTE[ROAD]) >= share(before, OCC3D_PALETTE[ROAD]) * 0.95
    np.testing.assert_array_equal(shot(page), before)


def test_layers_switch_to_prediction_and_error(page):
    gt_img = shot(page)
    click(page, "layer-pred")
    pred_img = shot(page)
    assert share(pred_img, OCC3D_PALETTE[PEDESTRIAN]) == 0 and share(pred_img, OCC3D_PALETTE[VEGETATION]) > 0.002
    assert (np.abs(pred_img.astype(int) - gt_img).sum(-1) > 30).mean() > 0.002
    click(page, "layer-err")
    err_img = shot(page)
    assert share(err_img, ERROR_RGB[3]) > 0.002  # the missed pedestrian
    assert share(err_img, ERROR_RGB[2]) > 0.002  # the false occupied vegetation
    assert share(err_img, OCC3D_PALETTE[ROAD]) == 0  # the correct road is grey here
    click(page, "err-3")
    assert share(shot(page), ERROR_RGB[3]) == 0
    click(page, "err-3")
    click(page, "layer-gt")
    np.testing.assert_array_equal(shot(page), gt_img)


def test_mask_camera_switch_shows_the_unobserved_voxels(page):
    inside = shot(page)
    click(page, "mask-camera")
    everything = shot(page)
    click(page, "mask-camera")
    assert share(inside, OCC3D_PALETTE[CAR]) == 0 and share(everything, OCC3D_PALETTE[CAR]) > 0.001


def test_orbit_and_reset_view(page):
    from selenium.webdriver import ActionChains

    home = shot(page)
    canvas = page.find_element("css selector", "#view canvas")
    ActionChains(page).move_to_element(canvas).click_and_hold().move_by_offset(120, 40).release().perform()
    moved = shot(page)
    assert (np.abs(moved.astype(int) - home).sum(-1) > 30).mean() > 0.05
    click(page, "reset-view")
    np.testing.assert_array_equal(shot(page), home)


def test_viewer_shot_command_writes_the_layer_asked_for(browser, tmp_path, capsys):
    """``python -m h3o.viz.viewer_shot``: a PNG of exactly the size asked for, showing the layer asked for (the
    error layer's missed and false-occupied colours, the ground-truth layer its road), and clear errors for a
    missing page."""
    from h3o.viz.viewer_shot import main as shot_main

    _, _, _, payload = small_scene()
    page_path = write_viewer(tmp_path / "tiny.html", payload)
    for layer in ("err", "gt"):
        assert shot_main([str(page_path), "--out", str(tmp_path / f"{layer}.png"), "--layer", layer, "--size", "640", "400"]) == 0
    err = np.asarray(Image.open(tmp_path / "err.png").convert("RGB"))
    gt = np.asarray(Image.open(tmp_path / "gt.png").convert("RGB"))
    assert err.shape == gt.shape == (400, 640, 3)
    assert share(err, ERROR_RGB[3]) > 0.002 and share(err, ERROR_RGB[2]) > 0.002
    # the ground truth: its road, and of the missed colour only the legend's swatch
    assert share(gt, ERROR_RGB[3]) < share(err, ERROR_RGB[3]) / 10 and share(gt, OCC3D_PALETTE[ROAD]) > 0.05
    with pytest.raises(SystemExit):
        shot_main([str(tmp_path / "absent.html"), "--out", str(tmp_path / "x.png")])
    assert "absent.html: no such page" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
