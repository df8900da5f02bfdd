"""3D labels accumulated from LiDAR 2D labels as Occ3D builds its ground truth (``data.train_occ: accumulated``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from h3o.data.accumulate import accumulated_labels, accumulated_sample_labels
from h3o.data.classes import IGNORE_INDEX

RMIN, RMAX, VOX = [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4
FREE, K = 17, 18


def camera(x=0.0):
    """A camera at (x, 0.2, 0.2) looking along ego +x, 5x5 label pixels, pixel (2, 2) on the axis."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    T[:3, 3] = torch.tensor([x, 0.2, 0.2], dtype=torch.float64)
    return T, torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def one_view(depth_at_centre: float, cls: int):
    depth = torch.zeros(1, 5, 5, dtype=torch.float64)
    sem = torch.full((1, 5, 5), IGNORE_INDEX, dtype=torch.int64)
    depth[0, 2, 2], sem[0, 2, 2] = depth_at_centre, cls
    return depth, sem


def test_one_return_by_hand():
    """The return at 4.2 m lies in voxel (30, 20, 5) ([4.0, 4.4) m): it takes the class; the ray from the camera
    (x = 0, voxel 20) crosses voxels 20..29 first: free; every other voxel is unobserved (255). A sky pixel and a
    pixel without a return add nothing."""
    T, Kmat = camera()
    depth, sem = one_view(4.2, 4)
    depth[0, 0, 0] = -1.0  # sky
    labels = accumulated_labels(T[None], Kmat[None], depth, sem, RMIN, RMAX, VOX, K, FREE)
    assert labels.shape == (40, 40, 10) and labels.dtype == torch.uint8
    axis = labels[:, 20, 5]
    assert axis[30] == 4 and (axis[20:30] == FREE).all() and (axis[31:] == IGNORE_INDEX).all() and (axis[:20] == IGNORE_INDEX).all()
    assert int((labels != IGNORE_INDEX).sum()) == 11


def test_a_return_of_no_class_is_occupied_not_free_and_points_outvote():
    """A return labelled 255 makes its voxel occupied of no known class (255), even where another ray crosses it;
    a voxel with returns of two classes takes the more frequent one."""
    T, Kmat = camera()
    far_T, _ = camera(-2.0)  # a second view 2 m behind: its ray crosses voxel 30 (free there) to a return at 8 m
    d1, s1 = one_view(4.2, IGNORE_INDEX)
    d2, s2 = one_view(7.9, 4)
    labels = accumulated_labels(torch.stack([T, far_T]), torch.stack([Kmat, Kmat]), torch.cat([d1, d2]), torch.cat([s1, s2]),
                                RMIN, RMAX, VOX, K, FREE)
    axis = labels[:, 20, 5]
    assert axis[30] == IGNORE_INDEX and axis[29] == FREE and axis[15] == FREE  # x = -2 is voxel 15
    assert axis[34] == 4  # (-2 + 7.9 = 5.9 m: voxel 34)
    d3, s3 = one_view(4.3, 2)  # two more returns in voxel 30, of class 2, against one of class 4
    labels = accumulated_labels(torch.stack([T, T, T]), torch.stack([Kmat] * 3), torch.cat([one_view(4.2, 4)[0], d3, d3]),
                                torch.cat([one_view(4.2, 4)[1], s3, s3]), RMIN, RMAX, VOX, K, FREE)
    assert labels[30, 20, 5] == 2


def test_neighbour_movables_smear_unless_dropped():
    """A neighbouring pose 2 m behind sees a car (class 4 is car in Occ3D) at 5.9 m (voxel 34): accumulated it stays
    where the car *was*; with the movable classes dropped it is gone, and so is its ray's free space."""
    T, Kmat = camera()
    d, s = one_view(4.2, 1)
    nd, ns = one_view(7.9, 4)
    far_T, _ = camera(-2.0)
    raw = {"cam2ego": T[None].numpy(), "label_intrinsics": Kmat[None].numpy(), "depth": d.numpy(), "semantics": s.numpy(),
           "neighbours": {"cam2ego": far_T[None, None].numpy(), "label_intrinsics": Kmat[None, None].numpy(),
                          "depth": nd[None].numpy(), "semantics": ns[None].numpy()}}
    smeared = accumulated_sample_labels(raw, RMIN, RMAX, VOX, K, FREE)
    dropped = accumulated_sample_labels(raw, RMIN, RMAX, VOX, K, FREE, dynamic_ids=[4])
    assert isinstance(smeared, np.ndarray) and smeared[34, 20, 5] == 4 and smeared[15, 20, 5] == FREE
    assert dropped[34, 20, 5] == IGNORE_INDEX and dropped[15, 20, 5] == IGNORE_INDEX and dropped[30, 20, 5] == 1


def test_training_reads_accumulated_labels_and_validation_exact(tmp_path):
    """The data option: a training sample's 3D labels are the accumulation of its own and its neighbours' LiDAR
    labels; the validation split keeps the stored ones; labelled voxels agree with the exact labels mostly
    (a return's voxel is the surface the exact labels hold)."""
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.data.datamodule import H3ODataModule
    from h3o.data.prepared import load_raw_sample, read_meta
    from h3o.data.synthetic import SyntheticConfig, ensure_dataset

    root = ensure_dataset(SyntheticConfig(train=1, val=1, seed=2, neighbours=2, image_size=[48, 88], label_size=[24, 44]), tmp_path / "nb")
    cfg = to_object(load_config(overrides=[f"data.root={root}", "data.train_occ=accumulated", "data.accumulate_poses=2",
                                           "data.synthetic.train=1", "data.synthetic.val=1", "data.synthetic.neighbours=2",
                                           "data.synthetic.image_size=[48,88]", "data.synthetic.label_size=[24,44]",
                                           "data.transform.flip_prob=0.0"]))
    dm = H3ODataModule(cfg.data)
    dm.setup("fit")
    got = dm.train_set[0]["occ"]
    meta = read_meta(root)
    raw = load_raw_sample(root, "syn_train_000000", meta, neighbours=2)
    want = accumulated_sample_labels(raw, meta.range_min, meta.range_max, meta.voxel_size, meta.num_classes, meta.free_id,
                                     dm.train_set.dynamic_ids.tolist())
    assert torch.equal(got, torch.as_tensor(want).to(got.dtype))
    exact = torch.as_tensor(raw["occ"]).long()
    labelled = got != IGNORE_INDEX
    assert 0.02 < float(labelled.float().mean()) < 0.9  # occluded and unscanned voxels teach nothing
    occupied = labelled & (got != meta.free_id)
    assert float((got[occupied].long() == exact[occupied]).float().mean()) > 0.5
    # observed free is truly free for most voxels: 89 % here; a ray grazing the ground crosses the corners of ground
    # voxels (0.8 m) before its return, which Occ3D's ray casting also calls free
    assert float((exact[labelled & (got == meta.free_id)] == meta.free_id).float().mean()) > 0.85
    assert torch.equal(dm.val_set[0]["occ"].long(), torch.as_tensor(load_raw_sample(root, "syn_val_000000", meta)["occ"]).long())
    with pytest.raises(Exception, match="train_occ"):
        load_config(overrides=["data.train_occ=accumulate"])
