"""The auxiliary-head plugin is closed: a fourth head defined in this file alone is read, flipped,
trained, scored, reported (printed report, sweep tables), drawn and benched without any other file
knowing it.

The toy head renders a per-voxel scalar, "height": the ego z of the surface a pixel sees, a
(N, 1, h, w) map with NaN for "no label" (unlike the built-in heads' 0 / 255), stored as float16.
"""

import io

import lightning as L
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from PIL import Image
from torch import nn
from torchmetrics.aggregation import MeanMetric

from h3o.bench.inputs import label_stats, synthetic_train_batch
from h3o.data.aux_labels import DEFAULT_LABELS, LabelSpec
from h3o.data.contract import collate
from h3o.data.datamodule import DataConfig, H3ODataModule
from h3o.data.dataset import PreparedDataset
from h3o.data.prepared import (
    DatasetMeta,
    sample_dir,
    save_labels2d,
    write_meta,
    write_occ_labels,
    write_sample_json,
    write_split,
)
from h3o.data.transforms import Transform, TransformConfig, flip_sample
from h3o.lit.module import H3OModule, OptimConfig
from h3o.metrics.report import print_report
from h3o.model.heads.base import AuxHead
from h3o.model.net import ModelConfig
from h3o.sweeps.plan import Run, Sweep
from h3o.sweeps.stats import aggregate
from h3o.sweeps.tables import csv_table, markdown_table, runs_csv
from h3o.viz import figures as viz
from h3o.viz import model_figures as pictures

# ----------------------------------------------------------------------------- the toy head


class HeightLabels(LabelSpec):
    """Ego z (m) of the surface seen by each pixel; NaN = no label. A flip mirrors the map (z is
    unchanged by the mirror in ego y)."""

    key = "height"
    name = "height"
    channels = 1
    stored_dtype = np.float16
    no_label = float("nan")

    def synthetic_label(self, view):
        z = view.points[..., 2].masked_fill(~view.hit, float("nan"))
        return z.unsqueeze(1)  # (N, 1, h, w), dense like the normals


HEIGHT = HeightLabels()
LABELS = (*DEFAULT_LABELS, HEIGHT)


class HeightHead(AuxHead):
    """Composites a per-voxel height volume along each ray; L1 against the labelled pixels."""

    labels = HEIGHT

    def __init__(self, feat_channels: int, weight: float = 0.1):
        super().__init__(weight)
        self.head = nn.Conv3d(feat_channels, 1, 1)

    def prepare(self, feats):
        return self.head(feats)

    def render(self, fields, volume):
        return fields.composite(volume)  # (R, 1)

    def loss(self, rendered, target, ctx=None):  # rendered, target: (R, 1)
        ok = ~torch.isnan(target[:, 0])
        if ctx is not None:
            ok = ctx.mask(ok)  # the renderer's rays that may be supervised
        return (rendered[ok] - target[ok]).abs().mean() if ok.any() else rendered.sum() * 0.0

    def score_metric(self, num_classes, free_id):
        return MeanMetric()

    def update_score(self, metric, rendered, labels):
        target = labels[:, :, 0]  # (B, N, h, w)
        ok = ~torch.isnan(target)
        metric.update((rendered[..., 0][ok] - target[ok]).abs())

    def score_results(self, metric):
        return {"height_mae": float(metric.compute())}


# ----------------------------------------------------------------------------- a tiny dataset and model

RANGE_MIN, RANGE_MAX, VOXEL = [-12.8, -12.8, -1.0], [12.8, 12.8, 5.4], 1.6  # grid (16, 16, 4)
# camera 1 m above the ego origin looking along ego +x: columns = camera x, y, z axes in the ego frame
CAM2EGO = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
K = np.array([[8.0, 0.0, 16.0], [0.0, 8.0, 8.0], [0.0, 0.0, 1.0]])  # images 16 x 32
KL = np.array([[1.5, 0.0, 2.5], [0.0, 2.0, 1.5], [0.0, 0.0, 1.0]])  # labels 4 x 6


def tiny_cfg() -> ModelConfig:
    cfg = OmegaConf.merge(
        OmegaConf.structured(ModelConfig),
        {
            "grid": {"range_min": RANGE_MIN, "range_max": RANGE_MAX, "voxel_size": VOXEL},
            "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
            "occ_head": {"channels": 8, "num_blocks": 1},
            "renderer": {"rays_per_sample": 64, "ray_chunk": 64},
        },
    )
    return OmegaConf.to_object(cfg)


def height_of_depth(depth: np.ndarray) -> np.ndarray:
    """(1, h, w) depth labels -> (1, 1, h, w) ego z of their points (NaN where no depth)."""
    h, w = depth.shape[-2:]
    v, u = np.mgrid[0:h, 0:w]
    rays = np.linalg.inv(KL) @ np.stack([u, v, np.ones_like(u)]).reshape(3, -1)  # camera z = 1
    z = CAM2EGO[2, :3] @ (rays * depth.reshape(1, -1)) + CAM2EGO[2, 3]
    return np.where(depth > 0, z.reshape(depth.shape), np.nan)[:, None]


def make_dataset(root, tokens=("a", "b", "v")):
    write_meta(root, DatasetMeta("toy", [f"c{i}" for i in range(18)], 17, RANGE_MIN, RANGE_MAX, VOXEL, ["CAM"]))
    write_split(root, "train", ["a", "b"])
    write_split(root, "val", ["v"])
    rng = np.random.default_rng(0)
    for t in tokens:
        d = sample_dir(root, t)
        d.mkdir(parents=True)
        Image.fromarray(rng.integers(0, 255, (16, 32, 3), dtype=np.uint8)).save(d / "CAM.png")
        depth = rng.random((1, 4, 6)) * 8 + 1
        depth[0, 0] = 0.0  # the top row is sky
        maps = {"depth": depth, "semantics": np.where(depth > 0, rng.integers(0, 17, depth.shape), 255),
                "normals": np.zeros((1, 3, 4, 6)), "height": height_of_depth(depth)}
        save_labels2d(d / "labels2d.npz", maps, KL[None], LABELS)
        write_occ_labels(d / "labels.npz", rng.integers(0, 18, (16, 16, 4)), np.ones((16, 16, 4)), np.ones((16, 16, 4)))
        cam = {"name": "CAM", "image": "CAM.png", "image_size": [16, 32], "cam2img": K.tolist(), "cam2ego": CAM2EGO.tolist()}
        write_sample_json(root, t, [cam])


# ----------------------------------------------------------------------------- tests


def test_stored_read_and_flipped_by_its_spec(tmp_path):
    make_dataset(tmp_path)
    with np.load(tmp_path / "samples" / "a" / "labels2d.npz") as z:
        # the paper's keys keep their stored dtypes; the new head's map sits beside them in its own
        assert {k: str(z[k].dtype) for k in z.files} == {"depth": "float32", "semantics": "uint8", "normals": "float16",
                                                        "height": "float16", "label_intrinsics": "float32"}
        depth = z["depth"]
    s = PreparedDataset(tmp_path, "train", labels=LABELS)[0]
    assert s["height"].shape == (1, 1, 4, 6) and s["height"].dtype == torch.float32
    assert torch.isnan(s["height"][0, 0, 0]).all() and not torch.isnan(s["height"][0, 0, 1:]).any()
    # pixel (u=0, v=3) of depth d: camera y = (3 - 1.5) / 2 * d = 0.75 d below the camera, 1 m above ground
    want = 1.0 - 0.75 * float(depth[0, 3, 0])
    assert float(s["height"][0, 0, 3, 0]) == pytest.approx(want, abs=2e-3 * abs(want) + 1e-3)  # float16 storage
    assert "height" not in PreparedDataset(tmp_path, "train")[0]  # only the heads asked for are read

    flip = Transform(TransformConfig(flip_prob=1.0, seed=0), train=True, labels=LABELS)
    f = PreparedDataset(tmp_path, "train", flip, labels=LABELS)[0]
    assert torch.allclose(f["height"], s["height"].flip(-1), rtol=0, atol=0, equal_nan=True)
    assert torch.equal(f["depth"], s["depth"].flip(-1))
    n = f["normals"]
    assert torch.equal(n[:, 0], -s["normals"].flip(-1)[:, 0]) and torch.equal(n[:, 1:], s["normals"].flip(-1)[:, 1:])
    raw = PreparedDataset(tmp_path, "train", labels=LABELS).raw(0)
    with pytest.raises(ValueError, match="height"):  # a map no spec says how to flip is refused, not left as it is
        flip_sample(raw)


def test_trains_and_scores_through_the_lightning_module(tmp_path):
    make_dataset(tmp_path)
    torch.manual_seed(0)
    module = H3OModule(tiny_cfg(), OptimConfig(lr=1e-2), free_id=17, class_names=[f"c{i}" for i in range(18)],
                       extra_heads={"height": HeightHead(8)})
    assert list(module.renderer.heads) == ["depth", "semantics", "normals", "height"]
    before = module.renderer.heads["height"].head.weight.detach().clone()
    assert module.label_specs() == list(LABELS)  # what h3o.fit gives its datamodule
    dm = H3ODataModule(DataConfig(root=str(tmp_path), transform=TransformConfig(flip_prob=0.5, seed=0)), labels=module.label_specs())
    trainer = L.Trainer(max_steps=2, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1)
    trainer.fit(module, datamodule=dm)
    metrics = trainer.callback_metrics
    assert torch.isfinite(metrics["train/height"]) and float(metrics["train/height"]) > 0
    assert not torch.equal(module.renderer.heads["height"].head.weight, before)  # its loss reached its parameters
    assert "val/height_mae" in metrics and torch.isfinite(metrics["val/height_mae"])

    # the evaluation's results, the printed report and a sweep's tables carry its score as they carry the paper's
    module.enable_full_eval(rayiou=False)
    trainer.validate(module, datamodule=dm, verbose=False)
    results = module.eval_results
    mae = results["reconstruction"]["height_mae"]
    assert mae == pytest.approx(float(trainer.callback_metrics["val/height_mae"])) and mae > 0
    report = io.StringIO()
    print_report(results, module.class_names, file=report)
    line = next(ln for ln in report.getvalue().splitlines() if ln.strip().startswith("height"))
    assert f"mae {mae:.3f}" in line or f"mae {mae:.2f}" in line
    assert any(ln.strip().startswith("depth") and "abs_rel" in ln for ln in report.getvalue().splitlines())
    runs = [Run("all", seed, tmp_path / f"r{seed}", None, "done", results=results | {"reconstruction": {**results["reconstruction"], "height_mae": v}})
            for seed, v in ((0, 1.0), (1, 3.0))]
    rows = aggregate(runs)
    assert rows[0]["metrics"]["height_mae"][:2] == pytest.approx((2.0, 2.0 ** 0.5))
    md = markdown_table(Sweep("s", [], [], [0, 1], str(tmp_path), []), rows)
    def cells(prefix):
        return [c.strip() for c in next(ln for ln in md.splitlines() if ln.startswith(prefix)).strip("|").split("|")]
    cells = dict(zip(cells("| variant"), cells("| all")))
    assert cells["height_mae"] == "2.000 ± 1.414" and "depth_abs_rel" in cells
    assert "height_mae_mean" in csv_table(rows).splitlines()[0] and "height_mae" in runs_csv(runs).splitlines()[0]

    # and the pictures: the rendered height beside its label
    sample = dm.val_set[0]
    out = pictures.predict_and_render(module, sample)
    assert out["maps"]["height"].shape == (1, 4, 6)
    fig = viz.plot_rendered_maps(out["maps"], sample, specs=pictures.head_label_specs(module))
    assert len(fig.axes) == 4 * 2 and "height" in [t.get_text() for ax in fig.axes for t in ax.texts]


def test_drawn_by_its_spec():
    label = torch.tensor([[[[float("nan"), 0.0], [1.0, 2.0]]]])  # (N=1, 1, 2, 2)
    maps = viz.rendered_to_maps({"height": torch.tensor([[[[0.0], [1.0]], [[1.0], [2.0]]]])}, [HEIGHT])
    assert maps["height"].shape == (1, 2, 2)
    style = HEIGHT.display_style(label.numpy(), 18)
    img = HEIGHT.image(HEIGHT.display_label(label.numpy())[0], True, style)
    assert img.shape == (2, 2, 4) and img[0, 0, 3] == 0 and (img[..., 3].reshape(-1)[1:] == 255).all()  # NaN: transparent
    fig = viz.plot_rendered_maps(maps, {"height": label}, specs=[HEIGHT])
    assert len(fig.axes) == 2


def test_benched_from_the_synthetic_scene():
    cfg = tiny_cfg()
    b = synthetic_train_batch(cfg, 2, (32, 64), (8, 16), lidar_fraction=0.2, labels=LABELS)
    hgt = b["height"][0, :, 0]  # (N, h, w)
    hit = (b["normals"][0] != 0).any(1)
    assert torch.equal(~torch.isnan(hgt), hit)  # dense: every pixel that sees the ground or the wall
    assert hgt[hit].min() > -1e-4 and hgt[hit].max() < 4.0 + 1e-4  # ground z = 0, wall 4 m high
    s = label_stats(b, LABELS)
    assert s["height_fraction"] == s["normals_fraction"] and 0 < s["depth_fraction"] < s["height_fraction"]
    torch.manual_seed(0)
    module = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)],
                       extra_heads={"height": HeightHead(8)})
    terms = module.compute_losses(collate([{k: v[0] if torch.is_tensor(v) else v[0] for k, v in b.items()}]))
    assert torch.isfinite(terms["height"]) and terms["total"] > terms["occ"]
    terms["total"].backward()
    assert module.renderer.heads["height"].head.weight.grad.abs().sum() > 0
