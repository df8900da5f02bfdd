"""``python -m h3o.predict --frames DIR``: the user's own frames (a calibration file and one image per camera
per frame), written here as a user would from the synthetic benchmark and from the real nuScenes fixture
keyframe's tables, run through an untrained tiny model."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import test_nuscenes_tables as nf
import torch
import yaml
from PIL import Image

from h3o.config.load import load_config
from h3o.config.schema import to_object
from h3o.data.classes import OCC3D_CLASSES
from h3o.data.frames import FramesError, parse_cam2ego, parse_intrinsics, quaternion_matrix, read_calibration
from h3o.data.nuscenes.converter import CAMERAS
from h3o.data.synthetic import SyntheticConfig, generate
from h3o.eval.frames import frames_dataset
from h3o.eval.loading import dataset_for, load_module
from h3o.lit.module import H3OModule
from h3o.predict import main

REPO = Path(__file__).resolve().parents[1]
CONF = str(REPO / "conf" / "synthetic.yaml")
FREE = 17
SIZE = (48, 88)


def overrides(data: Path) -> list[str]:
    return [f"data.root={data}", "data.num_workers=0", "model.backbone.channels=8", "model.occ_head.channels=8",
            "model.occ_head.num_blocks=1", "model.occ_head.coarse_blocks=0"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Two synthetic validation scenes at 48 x 88 and an untrained tiny model (random classifier) saved as an
    h3o checkpoint."""
    tmp = tmp_path_factory.mktemp("frames")
    data = tmp / "data"
    generate(SyntheticConfig(train=0, val=2, image_size=SIZE, label_size=(24, 44)), data, progress=False)
    cfg = to_object(load_config([CONF], overrides(data)))
    torch.manual_seed(0)
    module = H3OModule(cfg.model, cfg.optim, free_id=FREE, class_names=OCC3D_CLASSES)
    with torch.no_grad():  # classes that vary with the image features (the initial bias makes every voxel free)
        module.net.occ_head.classifier.weight.normal_(0.0, 1.0)
        module.net.occ_head.classifier.bias.zero_()
    ckpt = tmp / "m.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    return tmp, data, ckpt, cfg


def run(world, frames: Path, out: Path, *extra: str) -> int:
    _, data, ckpt, _ = world
    try:
        return main(["--conf", CONF, "--ckpt", str(ckpt), "--out", str(out), "--frames", str(frames), *extra, *overrides(data)])
    except SystemExit as e:
        return e.code


def page_scene(path: Path) -> dict:
    m = re.search(r'<script type="application/json" id="h3o-scene">(.*?)</script>', path.read_text(), re.S)
    return json.loads(m.group(1))


def sample_json(data: Path, token: str) -> dict:
    return json.loads((data / "samples" / token / "sample.json").read_text())


def write_synthetic_frames(data: Path, folder: Path, form: str = "matrix", fmt: str = "json") -> list[str]:
    """The validation scenes of ``data`` as a user's frames folder: ``folder/<token>/<CAM>.png`` (the stored
    images, lossless) and one calibration of the rig; ``form`` 'matrix' (3x3 K, 4x4 cam2ego) or 'params'
    (fx, fy, cx, cy; quaternion and translation). Returns the tokens."""
    tokens = (data / "splits" / "val.txt").read_text().split()
    rigs = [[(c["cam2img"], c["cam2ego"]) for c in sample_json(data, t)["cameras"]] for t in tokens]
    assert all(r == rigs[0] for r in rigs)  # one rig for every scene (the generator's rig is not jittered)
    cams = []
    for c in sample_json(data, tokens[0])["cameras"]:
        K, T = np.asarray(c["cam2img"]), np.asarray(c["cam2ego"])
        if form == "matrix":
            intr, ext = K.tolist(), T.tolist()
        else:
            intr = {k: float(K[i, j]) for k, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items()}
            ext = {"rotation": nf.matrix_to_quat(T[:3, :3]), "translation": T[:3, 3].tolist()}
        cams.append({"name": c["name"], "image_size": list(c["image_size"]), "intrinsics": intr, "cam2ego": ext})
    folder.mkdir(parents=True)
    text = json.dumps({"cameras": cams}, indent=1) if fmt == "json" else yaml.safe_dump({"cameras": cams})
    (folder / f"calibration.{fmt}").write_text(text)
    for t in tokens:
        (folder / t).mkdir()
        for c in sample_json(data, t)["cameras"]:
            shutil.copy(data / "samples" / t / c["image"], folder / t / f"{c['name']}.png")
    return tokens


def test_frames_predict_what_the_split_predicts(world, tmp_path):
    """The same images and calibration through --frames and through the prepared split: identical inputs,
    logits, class ids; a viewer page per frame showing the prediction without ground truth."""
    tmp, data, ckpt, cfg = world
    tokens = write_synthetic_frames(data, tmp_path / "frames")
    assert run(world, tmp_path / "frames", tmp_path / "out") == 0
    assert main(["--conf", CONF, "--ckpt", str(ckpt), "--out", str(tmp_path / "split"), *overrides(data)]) == 0
    frames, split = frames_dataset(cfg, tmp_path / "frames"), dataset_for(cfg.data)
    assert frames.tokens == split.tokens == tokens
    module = load_module(ckpt)
    for i, t in enumerate(tokens):
        a, b = frames[i], split[i]
        for k in ("images", "intrinsics", "cam2ego"):
            assert torch.equal(a[k], b[k]), k
        with torch.no_grad():
            la = module.net(a["images"][None], a["intrinsics"][None], a["cam2ego"][None])
            lb = module.net(b["images"][None], b["intrinsics"][None], b["cam2ego"][None])
        assert torch.equal(la, lb)
        with np.load(tmp_path / "out" / f"{t}.npz") as z, np.load(tmp_path / "split" / f"{t}.npz") as s:
            pred = z["semantics"]
            assert pred.dtype == np.uint8 and pred.shape == (64, 64, 8) and np.array_equal(pred, s["semantics"])
        assert len(np.unique(pred)) > 3  # an untrained model: many classes, so the equality above says something
        scene = page_scene(tmp_path / "out" / f"{t}.html")
        assert scene["has_gt"] is False and scene["has_mask"] is False and scene["miou"] is None
        assert scene["voxels"]["count"] == int((pred != FREE).sum())
        assert [c["name"] for c in scene["cameras"]] == [c["name"] for c in sample_json(data, t)["cameras"]]
        assert all(c["image"].startswith("data:image/jpeg;base64,") for c in scene["cameras"])


def test_a_second_run_skips_written_frames_and_no_pages_writes_none(world, tmp_path, capsys):
    _, data, _, _ = world
    write_synthetic_frames(data, tmp_path / "frames")
    assert run(world, tmp_path / "frames", tmp_path / "out", "--no-pages") == 0
    assert sorted(p.suffix for p in (tmp_path / "out").iterdir()) == [".npz", ".npz"]
    assert run(world, tmp_path / "frames", tmp_path / "out", "--no-pages") == 0
    assert "2 already in" in capsys.readouterr().out


@pytest.mark.parametrize("form,fmt", [("params", "json"), ("matrix", "yaml"), ("params", "yaml")])
def test_every_calibration_form_reads_as_the_matrices(world, tmp_path, form, fmt):
    """fx/fy/cx/cy and quaternion + translation, in JSON or YAML, give the stored 3x3 and 4x4 matrices."""
    _, data, _, _ = world
    write_synthetic_frames(data, tmp_path / "frames", form, fmt)
    cams = read_calibration(tmp_path / "frames" / f"calibration.{fmt}")
    stored = sample_json(data, "syn_val_000000")["cameras"]
    assert [c.name for c in cams] == [c["name"] for c in stored]
    for c, s in zip(cams, stored):
        assert c.image_size == tuple(s["image_size"])
        np.testing.assert_allclose(c.intrinsics, s["cam2img"], atol=1e-9)
        np.testing.assert_allclose(c.cam2ego, s["cam2ego"], atol=1e-6)


def test_cameras_of_other_image_sizes_are_resized_each_to_the_model_input(world, tmp_path):
    """CAM_BACK given at half size (its intrinsics halved, pixel-centre convention): it reaches the model at the
    input size with the intrinsics of the full-size camera, the other cameras as before."""
    _, data, _, cfg = world
    tokens = write_synthetic_frames(data, tmp_path / "frames")
    cal = tmp_path / "frames" / "calibration.json"
    doc = json.loads(cal.read_text())
    back = next(c for c in doc["cameras"] if c["name"] == "CAM_BACK")
    K = np.asarray(back["intrinsics"])
    K[:2, :2] *= 0.5
    K[:2, 2] = (K[:2, 2] + 0.5) * 0.5 - 0.5
    back["intrinsics"], back["image_size"] = K.tolist(), [SIZE[0] // 2, SIZE[1] // 2]
    cal.write_text(json.dumps(doc))
    for t in tokens:
        im = tmp_path / "frames" / t / "CAM_BACK.png"
        Image.open(im).resize((SIZE[1] // 2, SIZE[0] // 2), Image.BILINEAR).save(im)
    assert run(world, tmp_path / "frames", tmp_path / "out") == 0
    s, full = frames_dataset(cfg, tmp_path / "frames")[0], dataset_for(cfg.data)[0]
    assert s["images"].shape == full["images"].shape == (6, 3, *SIZE)
    torch.testing.assert_close(s["intrinsics"], full["intrinsics"], rtol=0, atol=1e-4)
    i = [c["name"] for c in sample_json(data, tokens[0])["cameras"]].index("CAM_BACK")
    others = [j for j in range(6) if j != i]
    assert torch.equal(s["images"][others], full["images"][others]) and not torch.equal(s["images"][i], full["images"][i])


@pytest.mark.parametrize("transform", [["data.transform.image_size=[32,64]"],
                                       ["data.transform.image_size=[40,64]", "data.transform.keep_aspect=true"]])
def test_a_configured_input_size_resizes_as_validation_does(world, tmp_path, transform):
    """With data.transform.image_size (stretched, or scaled and cropped) the frames reach the model as the
    validation split's same images do: identical images and intrinsics."""
    _, data, _, _ = world
    write_synthetic_frames(data, tmp_path / "frames")
    cfg = to_object(load_config([CONF], [*overrides(data), *transform]))
    frames, split = frames_dataset(cfg, tmp_path / "frames"), dataset_for(cfg.data)
    h, w = (int(v) for v in transform[0].split("=")[1].strip("[]").split(","))
    for i in range(len(split)):
        a, b = frames[i], split[i]
        assert a["images"].shape == (6, 3, h, w) and torch.equal(a["images"], b["images"])
        assert torch.equal(a["intrinsics"], b["intrinsics"])


def test_quaternion_and_intrinsics_known_answers():
    h = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_matrix([h, 0, 0, h]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)  # 90 deg about z
    np.testing.assert_allclose(quaternion_matrix([0, 1, 0, 0]), np.diag([1, -1, -1]), atol=1e-12)  # 180 deg about x
    T = parse_cam2ego({"rotation": [1, 0, 0, 0], "translation": [1.5, -2, 0.25]})
    assert T.tolist() == [[1, 0, 0, 1.5], [0, 1, 0, -2], [0, 0, 1, 0.25], [0, 0, 0, 1]]
    assert parse_intrinsics({"fx": 100, "fy": 90, "cx": 50.5, "cy": 30}).tolist() == [[100, 0, 50.5], [0, 90, 30], [0, 0, 1]]


def nuscenes_frames(tmp: Path) -> Path:
    """The fixture keyframe as a user's frames folder, its calibration written from the nuScenes tables
    (calibrated_sensor: quaternion, translation, camera_intrinsic; sample_data: the image files) in YAML."""
    root, _ = nf.build(tmp / "tables")
    tables = {n: json.loads((root / nf.VERSION / f"{n}.json").read_text()) for n in ("sensor", "calibrated_sensor", "sample_data")}
    channel = {s["token"]: s["channel"] for s in tables["sensor"]}
    calib = {c["token"]: c for c in tables["calibrated_sensor"]}
    folder = tmp / "frames"
    (folder / nf.TOKEN).mkdir(parents=True)
    cams = {}
    for sd in tables["sample_data"]:
        c = calib[sd["calibrated_sensor_token"]]
        name = channel[c["sensor_token"]]
        if name not in CAMERAS:
            continue
        cams[name] = {"name": name, "image_size": [sd["height"], sd["width"]], "intrinsics": c["camera_intrinsic"],
                      "cam2ego": {"rotation": c["rotation"], "translation": c["translation"]}}
        shutil.copy(root / sd["filename"], folder / nf.TOKEN / f"{name}.jpg")
    (folder / "calibration.yaml").write_text(yaml.safe_dump({"cameras": [cams[n] for n in CAMERAS]}))
    return folder


def test_the_nuscenes_keyframe_from_its_tables(world, tmp_path):
    """Six 1600 x 900 JPEGs resized to the model's 48 x 88, the intrinsics scaled by hand, the cameras where
    the fixture puts them, one prediction of the Occ3D layout and its page."""
    _, _, _, cfg = world
    folder = nuscenes_frames(tmp_path)
    assert run(world, folder, tmp_path / "out") == 0
    fx = nf.fixture_json()
    ds = frames_dataset(cfg, folder)
    s = ds[0]
    assert ds.tokens == [nf.TOKEN] and s["images"].shape == (6, 3, *SIZE)
    sx, sy = SIZE[1] / 1600, SIZE[0] / 900
    for i, name in enumerate(CAMERAS):
        K = np.asarray(fx["cameras"][name]["cam2img"])
        want = [[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5], [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]]
        np.testing.assert_allclose(s["intrinsics"][i].numpy(), want, rtol=1e-6, atol=1e-4)
        np.testing.assert_allclose(s["cam2ego"][i].numpy(), fx["cameras"][name]["cam2ego"], atol=1e-5)
    with np.load(tmp_path / "out" / f"{nf.TOKEN}.npz") as z:
        assert z["semantics"].dtype == np.uint8 and z["semantics"].shape == (64, 64, 8)
    scene = page_scene(tmp_path / "out" / f"{nf.TOKEN}.html")
    assert [c["name"] for c in scene["cameras"]] == list(CAMERAS)
    for c in scene["cameras"]:  # each frustum starts at its camera's centre, the translation of cam2ego
        np.testing.assert_allclose(c["corners"][0], np.asarray(fx["cameras"][c["name"]]["cam2ego"])[:3, 3], atol=1e-4)


# ------------------------------------------------------------------------------------ errors


def _edit_calibration(folder: Path, change) -> None:
    path = folder / "calibration.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _set(cam: int, key: str, value):
    def change(doc):
        doc["cameras"][cam][key] = value
    return change


def _drop_image(folder: Path):
    (folder / "syn_val_000001" / "CAM_BACK.png").unlink()


def _resize_image(folder: Path):
    Image.new("RGB", (40, 30)).save(folder / "syn_val_000000" / "CAM_FRONT_LEFT.png")


def _no_frames(folder: Path):
    for d in folder.iterdir():
        if d.is_dir():
            shutil.rmtree(d)


def _singular(doc):
    doc["cameras"][2]["cam2ego"][1] = list(doc["cameras"][2]["cam2ego"][0])  # two equal rows: no rotation


CASES = {
    "missing image": (_drop_image, "frame syn_val_000001: no image of camera CAM_BACK"),
    "wrong image size": (_resize_image, "frame syn_val_000000: camera CAM_FRONT_LEFT: "),
    "camera count": (lambda f: _edit_calibration(f, lambda d: d["cameras"].pop()),
                     "the calibration has 5 camera(s) (CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT) but the model was trained with 6"),
    "missing key": (lambda f: _edit_calibration(f, lambda d: d["cameras"][1].pop("intrinsics")),
                    "camera CAM_FRONT_RIGHT: missing key 'intrinsics'"),
    "unknown key": (lambda f: _edit_calibration(f, _set(0, "intrinsic", [])), "camera CAM_FRONT: unknown key 'intrinsic'"),
    "no cameras key": (lambda f: _edit_calibration(f, lambda d: d.pop("cameras")), "calibration.json: missing key 'cameras'"),
    "non-finite": (lambda f: _edit_calibration(f, lambda d: d["cameras"][3]["cam2ego"][0].__setitem__(3, float("nan"))),
                   "camera CAM_BACK: cam2ego holds a non-finite value"),
    "non-finite focal": (lambda f: _edit_calibration(f, lambda d: d["cameras"][0]["intrinsics"][0].__setitem__(0, float("inf"))),
                         "camera CAM_FRONT: intrinsics holds a non-finite value"),
    "singular rotation": (lambda f: _edit_calibration(f, _singular), "camera CAM_FRONT_LEFT: cam2ego: not a rigid transform"),
    "zero quaternion": (lambda f: _edit_calibration(f, _set(4, "cam2ego", {"rotation": [0, 0, 0, 0], "translation": [0, 0, 1]})),
                        "camera CAM_BACK_LEFT: rotation [w, x, y, z] = [0.0, 0.0, 0.0, 0.0] is not a unit quaternion"),
    "bad image size": (lambda f: _edit_calibration(f, _set(5, "image_size", [48])), "camera CAM_BACK_RIGHT: image_size must be [H, W]"),
    "repeated camera": (lambda f: _edit_calibration(f, _set(1, "name", "CAM_FRONT")), "camera CAM_FRONT is listed more than once"),
    "negative focal": (lambda f: _edit_calibration(f, lambda d: d["cameras"][2]["intrinsics"][1].__setitem__(1, -5.0)),
                       "camera CAM_FRONT_LEFT: intrinsics: focal lengths must be > 0"),
    "scaled quaternion": (lambda f: _edit_calibration(f, _set(0, "cam2ego", {"rotation": [2, 0, 0, 0], "translation": [0, 0, 1]})),
                          "camera CAM_FRONT: rotation [w, x, y, z] = [2.0, 0.0, 0.0, 0.0] is not a unit quaternion (norm 2)"),
    "two calibrations": (lambda f: (f / "calibration.yaml").write_text("cameras: []"),
                         "several calibration files (calibration.json, calibration.yaml)"),
    "two images of a camera": (lambda f: shutil.copy(f / "syn_val_000000" / "CAM_BACK.png", f / "syn_val_000000" / "CAM_BACK.jpg"),
                               "frame syn_val_000000: camera CAM_BACK has several images (CAM_BACK.jpg, CAM_BACK.png)"),
    "corrupt json": (lambda f: (f / "calibration.json").write_text("{cameras: ["), "calibration.json: unreadable"),
    "no calibration": (lambda f: (f / "calibration.json").unlink(), "no calibration file (calibration.json or"),
    "empty folder": (_no_frames, "no frame folders"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_errors_name_the_file_camera_or_frame(world, tmp_path, capsys, case):
    """Each problem stops the command before the model runs, with one error line naming where it is."""
    _, data, _, _ = world
    write_synthetic_frames(data, tmp_path / "frames")
    spoil, expect = CASES[case]
    spoil(tmp_path / "frames")
    assert run(world, tmp_path / "frames", tmp_path / "out") in (1, 2)
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and expect in err, err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_a_calibration_error_names_the_file(tmp_path):
    (tmp_path / "calibration.yaml").write_text("cameras: [{name: front, image_size: [4, 4], intrinsics: {fx: 1}, cam2ego: []}]")
    with pytest.raises(FramesError, match=r"calibration.yaml: camera front: intrinsics lacks \['fy', 'cx', 'cy'\]"):
        read_calibration(tmp_path / "calibration.yaml")


def test_a_yaml_calibration_that_does_not_parse_names_the_file(tmp_path):
    (tmp_path / "calibration.yaml").write_text("cameras: [{name: front\n")
    with pytest.raises(FramesError, match=r"calibration.yaml: not valid YAML"):
        read_calibration(tmp_path / "calibration.yaml")


def test_the_page_of_a_frame_opens_on_the_prediction(world, tmp_path):
    """In a real browser: the page of a frame shows the prediction layer, without the ground-truth and error
    layers (hidden, and their keys do nothing)."""
    pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install -e '.[dev]')")
    from h3o.viz.viewer_shot import ShotError, open_browser, wait_ready

    _, data, _, _ = world
    tokens = write_synthetic_frames(data, tmp_path / "frames")
    assert run(world, tmp_path / "frames", tmp_path / "out") == 0
    try:
        d = open_browser((900, 600))
    except ShotError as e:
        pytest.skip(f"no headless browser ({e}; .ci/run installs them) to test the viewer page in a browser")
    try:
        d.get((tmp_path / "out" / f"{tokens[0]}.html").as_uri())
        wait_ready(d, 30)
        state = "return [document.documentElement.dataset.h3oLayer, document.getElementById('layer-pred').checked, " \
                "document.getElementById('layer-gt').parentElement.hidden, document.getElementById('layer-err').parentElement.hidden, " \
                "[...window.h3oViewer.groups.values()].filter((g) => g.mesh.visible).length]"
        layer, checked, gt_hidden, err_hidden, visible = d.execute_script(state)
        assert (layer, checked, gt_hidden, err_hidden) == ("pred", True, True, True) and visible > 0
        d.find_element("tag name", "body").send_keys("1")
        assert d.execute_script(state)[0] == "pred"
    finally:
        d.quit()


def test_frames_and_split_exclude_each_other(world, tmp_path, capsys):
    assert run(world, tmp_path, tmp_path / "out", "--split", "val") == 2
    assert "--split and --frames exclude each other" in capsys.readouterr().err
