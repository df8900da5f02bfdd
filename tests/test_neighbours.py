"""Neighbouring-pose labels: the synthetic generator's poses against its own scene, the prepared format and
its reader, the movable-class drop, and the renderer casting neighbour rays through the current volume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from h3o.core.geometry import pixel_rays
from h3o.data.aux_labels import DEFAULT_LABELS, DENSE_SEMANTIC_LABELS
from h3o.data.classes import OCC3D_CLASSES, movable_ids
from h3o.data.dataset import PreparedDataset
from h3o.data.prepared import sample_dir
from h3o.data.synthetic import SyntheticConfig, differing_fields, ensure_dataset, grid_preset
from h3o.data.synthetic.neighbours import neighbour_offsets
from h3o.data.synthetic.raycast import intersect
from h3o.data.synthetic.sample import simulate

SMALL = dict(image_size=[48, 88], label_size=[24, 44])
ALL_LABELS = (*DEFAULT_LABELS, DENSE_SEMANTIC_LABELS)


def test_offsets_are_symmetric_and_odd_counts_refused():
    assert neighbour_offsets(0) == [] and neighbour_offsets(2) == [-1, 1] and neighbour_offsets(6) == [-3, -2, -1, 1, 2, 3]
    with pytest.raises(ValueError, match="even"):
        neighbour_offsets(3)
    with pytest.raises(ValueError, match="neighbours"):
        ensure_dataset(SyntheticConfig(train=1, val=0, neighbours=3), "/nonexistent/never")


def test_static_point_seen_from_a_neighbour_lies_where_the_current_pose_sees_it():
    """Every surface point a neighbour camera sees (its pixel-centre ray at the exact depth, placed with the
    stored neighbour pose) lies on the scene's surface as the current cameras see it: the ray from a
    current camera to the point meets nothing before it (to 1e-4 m), and where that camera sees it
    unoccluded it meets the surface exactly there."""
    s = simulate(SyntheticConfig(train=1, val=0, seed=5, neighbours=2, neighbour_step_m=4.0, **SMALL), "train", 0, grid_preset("cpu"))
    nb, scene, rig = s["neighbours"], s["scene"], s["rig"]
    assert nb["cam2ego"].shape == (2, 6, 4, 4) and list(nb["offsets"]) == [-1, 1]
    moved = nb["cam2ego"][1, :, :3, 3] - rig.cam2ego[:, :3, 3]  # the ego drove 4 m along its street
    assert np.allclose(np.linalg.norm(moved, axis=1), 4.0, atol=1e-5) and np.allclose(moved[:, 2], 0.0, atol=1e-6)
    assert np.allclose(moved[0, :2] / 4.0, [np.cos(scene.ground.yaw), np.sin(scene.ground.yaw)], atol=1e-5)
    o, d = pixel_rays(torch.from_numpy(nb["cam2ego"][1].astype(np.float64)), torch.from_numpy(s["label_K"]), (24, 44))
    t = nb["exact_depth"][1].reshape(6, -1)
    hit = np.isfinite(t)
    pts = (o.numpy() + t[..., None] * d.numpy())[hit]
    rng = np.random.default_rng(0)
    pts = pts[rng.choice(len(pts), 200, replace=False)]
    cam = rig.cam2ego[0, :3, 3]  # from the current front camera to each point: o + u (p - o), the point at u = 1
    dirs = pts - cam
    n_prim = len(scene.prims["cls"])
    ray, prim = np.repeat(np.arange(len(pts)), n_prim), np.tile(np.arange(n_prim), len(pts))
    th, _ = intersect(scene.prims, np.broadcast_to(cam, dirs.shape)[ray], dirs[ray], prim)
    first = np.full(len(pts), np.inf)
    np.minimum.at(first, ray, th)
    with np.errstate(divide="ignore", invalid="ignore"):
        ground = np.where(dirs[:, 2] < 0, -cam[2] / dirs[:, 2], np.inf)
    first = np.minimum(first, ground)
    dist = np.linalg.norm(dirs, axis=1)
    on_surface = np.abs(first - 1.0) * dist < 1e-4
    before = (first < 1.0 - 1e-4 / dist)  # occluded from the current camera: something lies in front
    assert (on_surface | before).all(), "a neighbour's surface point lies in free space as the current pose sees it"
    assert on_surface.mean() > 0.3


def test_neighbour_views_are_written_read_nearest_first_and_movable_pixels_dropped(tmp_path):
    cfg = SyntheticConfig(train=1, val=1, seed=2, neighbours=4, **SMALL)
    root = ensure_dataset(cfg, tmp_path / "nb")
    assert (sample_dir(root, "syn_train_000000") / "neighbours.npz").is_file()
    assert differing_fields(root, cfg) == []
    two = PreparedDataset(root, "train", labels=ALL_LABELS, neighbours=2, drop_dynamic=False)[0]
    assert two["nb_offsets"].tolist() == [-1, 1] and two["nb_cam2ego"].shape == (2, 6, 4, 4)
    assert two["nb_depth"].shape == (2, 6, 24, 44) and two["nb_normals"].shape == (2, 6, 3, 24, 44)
    four = PreparedDataset(root, "train", labels=ALL_LABELS, neighbours=4, drop_dynamic=False)[0]
    assert four["nb_offsets"].tolist() == [-1, 1, -2, 2] and torch.equal(four["nb_depth"][:2], two["nb_depth"])
    plain = PreparedDataset(root, "train", labels=ALL_LABELS)[0]
    assert not any(k.startswith("nb_") for k in plain) and torch.equal(plain["depth"], two["depth"])
    dropped = PreparedDataset(root, "train", labels=ALL_LABELS, neighbours=2)[0]
    movable = torch.tensor(movable_ids(OCC3D_CLASSES))
    moving = torch.isin(two["nb_semantics_dense"], movable) | torch.isin(two["nb_semantics"], movable)
    assert moving.any(), "the scene should show some vehicle or pedestrian"
    assert (dropped["nb_semantics_dense"][moving] == 255).all() and (dropped["nb_depth"][moving] == 0).all()
    assert (dropped["nb_normals"].permute(0, 1, 3, 4, 2)[moving] == 0).all()
    assert torch.equal(dropped["nb_depth"][~moving], two["nb_depth"][~moving])
    assert torch.equal(dropped["semantics_dense"], two["semantics_dense"])  # the current views keep every label
    with pytest.raises(ValueError, match="syn_train_000000.*neighbour_views=6.*holds 4"):
        PreparedDataset(root, "train", labels=ALL_LABELS, neighbours=6)[0]


def test_a_dataset_without_neighbours_still_loads_and_names_the_sample_when_asked_for_them(tmp_path):
    root = ensure_dataset(SyntheticConfig(train=1, val=0, seed=2, **SMALL), tmp_path / "plain")
    assert not (sample_dir(root, "syn_train_000000") / "neighbours.npz").exists()
    PreparedDataset(root, "train")[0]
    with pytest.raises(FileNotFoundError, match="syn_train_000000.*no neighbour views"):
        PreparedDataset(root, "train", neighbours=2)[0]


def _renderer(aux, **cfg):
    from h3o.model.heads import build_heads
    from h3o.model.renderer import RendererConfig, VolumeRenderer

    heads = build_heads(aux, 4, 5)
    return VolumeRenderer(RendererConfig(jitter=False, checkpoint=False, near=0.0, distortion_weight=0.0, **cfg), heads, 4,
                          [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4).eval()


def _view(yaw: float, shift: float):
    """A camera at ego (shift, 0, 0) looking along ego +x turned by ``yaw``, and a 5x5 label image."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = torch.eye(4)
    look = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32) @ look
    T[0, 3] = shift
    K = torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]])
    return T[None, None], K[None, None]


def test_neighbour_rays_join_the_draw_with_their_weight():
    """Neighbour views are more cameras whose rays count ``neighbour_weight``: the depth loss over a current
    and a neighbour view is (n1 m1 + w n2 m2) / (n1 + w n2) of each view's own mean loss (m) and ray count
    (n); weight 0 renders the current view alone; every drawn neighbour ray is counted."""
    from h3o.model.heads import AuxConfig
    from h3o.model.heads.depth import DepthHeadConfig

    torch.manual_seed(0)
    aux = AuxConfig(semantics=None, normals=None, depth=DepthHeadConfig(free_rays=False))
    feats = torch.randn(1, 4, 40, 40, 10) * 0.5
    T1, K1 = _view(0.0, 0.0)
    T2, K2 = _view(0.4, -1.5)
    d1 = torch.full((1, 1, 5, 5), 3.0)
    d2 = torch.full((1, 1, 5, 5), 4.5)
    d2[..., 0, :] = 0.0  # an unlabelled row: no ray there
    current = {"cam2ego": T1, "label_intrinsics": K1, "depth": d1, "token": ["a"]}
    neighbour_alone = {"cam2ego": T2, "label_intrinsics": K2, "depth": d2, "token": ["b"]}
    both = dict(current, nb_cam2ego=T2[:, None], nb_label_intrinsics=K2[:, None], nb_depth=d2[:, None])  # K = 1
    w = 0.3
    r = _renderer(aux, neighbour_weight=w, beyond_grid="supervise")
    with torch.no_grad():
        m1, i1 = r(feats, current)
        m2, i2 = r(feats, neighbour_alone)
        mb, ib = r(feats, both)
    n1, n2 = i1["rays/depth"], i2["rays/depth"]
    assert (n1, n2) == (25, 20) and ib["rays/depth"] == 45 and ib["rays/neighbour"] == 20 and "rays/neighbour" not in i1
    expected = (n1 * m1["depth"] + w * n2 * m2["depth"]) / (n1 + w * n2)
    assert torch.allclose(mb["depth"], expected, rtol=1e-5)
    off = _renderer(aux, neighbour_weight=0.0, beyond_grid="supervise")
    off.load_state_dict(r.state_dict())
    with torch.no_grad():
        mo, io = off(feats, both)
    assert torch.equal(mo["depth"], m1["depth"]) and io["num_rays"] == 25
    drawn = _renderer(aux, neighbour_weight=w, beyond_grid="supervise", rays_per_sample=30)
    with torch.no_grad():
        _, idr = drawn(feats, both)
    assert idr["num_rays"] == 30 and 0 < idr["rays/neighbour"] < 30  # one budget over both views


def test_neighbour_views_are_appended_pose_by_pose_after_the_current_cameras():
    """B = 1, N = 2 cameras, K = 2 poses: the merged batch holds the N current cameras, then pose 0's N, then
    pose 1's, for the camera keys and each named label; a label without its ``nb_`` twin is refused."""
    from h3o.model.renderer import append_neighbour_views

    N, K = 2, 2
    cam = torch.arange(N, dtype=torch.float32).view(1, N, 1, 1).expand(1, N, 4, 4)
    nb_cam = (10 + torch.arange(K * N, dtype=torch.float32)).view(1, K, N, 1, 1).expand(1, K, N, 4, 4)
    depth = torch.zeros(1, N, 3, 5)
    nb_depth = torch.ones(1, K, N, 3, 5) * torch.arange(1, K + 1).view(1, K, 1, 1, 1)
    batch = {"cam2ego": cam, "nb_cam2ego": nb_cam, "label_intrinsics": cam[..., :3, :3], "nb_label_intrinsics": nb_cam[..., :3, :3],
             "depth": depth, "nb_depth": nb_depth, "semantics": torch.zeros(1, N, 3, 5, dtype=torch.long)}
    merged = append_neighbour_views(batch, ["depth"])
    assert merged["cam2ego"][0, :, 0, 0].tolist() == [0, 1, 10, 11, 12, 13]
    assert merged["label_intrinsics"].shape == (1, 6, 3, 3)
    assert merged["depth"][0, :, 0, 0].tolist() == [0, 0, 1, 1, 2, 2]
    assert merged["semantics"].shape == (1, N, 3, 5)  # not named: left as it is
    with pytest.raises(ValueError, match="nb_semantics"):
        append_neighbour_views(batch, ["depth", "semantics"])


def test_weighted_losses_equal_the_plain_ones_at_unit_weight_and_count_each_ray_as_weighted():
    from h3o.model.losses import depth_l1, normal_loss, semantic_ce

    torch.manual_seed(1)
    pred, target, valid = torch.rand(10), torch.rand(10), torch.rand(10) > 0.3
    ones = torch.ones(10)
    assert torch.allclose(depth_l1(pred, target, valid, ones), depth_l1(pred, target, valid))
    w = torch.rand(10)
    err = (pred - target).abs()
    assert torch.allclose(depth_l1(pred, target, valid, w), (w * err)[valid].sum() / w[valid].sum())
    logits, labels = torch.randn(10, 5), torch.randint(0, 5, (10,))
    labels[::3] = 255
    cw = torch.rand(5) + 0.5
    assert torch.allclose(semantic_ce(logits, labels, cw, ones), semantic_ce(logits, labels, cw))
    doubled = torch.cat([logits, logits[:1]]), torch.cat([labels, labels[:1]])  # weight 2 = the ray counted twice
    two = torch.ones(10)
    two[0] = 2.0
    assert torch.allclose(semantic_ce(logits, labels, cw, two), semantic_ce(*doubled, cw))
    n = torch.nn.functional.normalize(torch.randn(10, 3), dim=1)
    m = torch.nn.functional.normalize(torch.randn(10, 3), dim=1)
    assert torch.allclose(normal_loss(n, m, valid, 1.0, 0.5, ones), normal_loss(n, m, valid, 1.0, 0.5))
