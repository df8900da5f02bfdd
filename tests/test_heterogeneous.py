"""Samples without 3D labels, the 3D-label budget knob, and the occupancy loss that skips them."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from h3o.data.contract import collate
from h3o.data.datamodule import DataConfig, H3ODataModule, occ_label_tokens
from h3o.data.dataset import PreparedDataset, occ_budget_tokens
from h3o.data.prepared import (
    DatasetMeta,
    has_occ_labels,
    load_occ_labels,
    sample_dir,
    write_labels2d,
    write_meta,
    write_occ_labels,
    write_sample_json,
    write_split,
)
from h3o.model.losses import occupancy_ce

RANGE_MIN, RANGE_MAX, VOXEL = [-2.0, -2.0, -1.0], [2.0, 2.0, 1.0], 1.0  # grid (4, 4, 2)


def make_dataset(root, train=("a", "b", "c", "d", "e"), val=("v0",), no_occ=("c",)):
    meta = DatasetMeta("tiny", [f"c{i}" for i in range(4)], 3, RANGE_MIN, RANGE_MAX, VOXEL, ["CAM"])
    write_meta(root, meta)
    write_split(root, "train", list(train))
    write_split(root, "val", list(val))
    rng = np.random.default_rng(0)
    for t in [*train, *val]:
        d = sample_dir(root, t)
        d.mkdir(parents=True)
        Image.fromarray(rng.integers(0, 255, (8, 12, 3), dtype=np.uint8)).save(d / "CAM.png")
        write_labels2d(d / "labels2d.npz", rng.random((1, 4, 6)) * 5, rng.integers(0, 3, (1, 4, 6)), np.zeros((1, 3, 4, 6)), np.eye(3)[None])
        occ = None
        if t not in no_occ:
            write_occ_labels(d / "labels.npz", rng.integers(0, 4, (4, 4, 2)), np.ones((4, 4, 2)), np.ones((4, 4, 2)))
            occ = "labels.npz"
        cam = {"name": "CAM", "image": "CAM.png", "image_size": [8, 12], "cam2img": np.eye(3).tolist(), "cam2ego": np.eye(4).tolist()}
        write_sample_json(root, t, [cam], occ_path=occ)
    return meta


def test_sample_without_3d_labels_loads_ignored(tmp_path):
    make_dataset(tmp_path)
    assert not has_occ_labels(tmp_path, "c") and has_occ_labels(tmp_path, "a")
    with pytest.raises(ValueError, match="sample c: has no 3D labels"):
        load_occ_labels(tmp_path, "c", DatasetMeta("tiny", ["x"] * 4, 3, RANGE_MIN, RANGE_MAX, VOXEL, ["CAM"]))
    ds = PreparedDataset(tmp_path, "train")
    batch = collate([ds[1], ds[2]])  # b (labelled), c (not)
    assert batch["has_occ"].tolist() == [True, False]
    assert (batch["occ"][1] == 255).all() and not batch["mask_camera"][1].any() and not batch["mask_lidar"][1].any()
    assert batch["depth"][1].abs().sum() > 0  # its 2D labels are there


def test_validation_refuses_a_sample_without_3d_labels(tmp_path):
    make_dataset(tmp_path, val=("v0", "v1"), no_occ=("v1",))
    ds = PreparedDataset(tmp_path, "val", require_occ=True)
    ds[0]
    with pytest.raises(ValueError, match="sample v1 of split 'val' has no 3D labels"):
        ds[1]


def test_occ_budget_is_seeded_and_order_free():
    tokens = [f"t{i:02d}" for i in range(50)]
    kept = occ_budget_tokens(tokens, 0.2, seed=3)
    assert len(kept) == 10 and kept <= set(tokens)
    assert kept == occ_budget_tokens(tokens[::-1], 0.2, seed=3)  # independent of the split's order
    assert kept != occ_budget_tokens(tokens, 0.2, seed=4)
    assert occ_budget_tokens(tokens, 1.0) == set(tokens) and occ_budget_tokens(tokens, 0.0) == set()
    with pytest.raises(ValueError, match="occ_label_fraction"):
        occ_budget_tokens(tokens, 1.5)


def test_datamodule_budget_drops_train_labels_only(tmp_path, capsys):
    make_dataset(tmp_path, no_occ=())
    cfg = DataConfig(root=str(tmp_path), occ_label_fraction=0.4, occ_label_seed=1)
    kept = occ_label_tokens(cfg)
    assert len(kept) == 2
    dm = H3ODataModule(cfg)
    dm.setup("fit")
    assert "2 of 5 training samples keep their 3D labels" in capsys.readouterr().out
    has = {t: bool(dm.train_set[i]["has_occ"]) for i, t in enumerate(dm.train_set.tokens)}
    assert {t for t, h in has.items() if h} == kept
    assert bool(dm.val_set[0]["has_occ"])  # validation unaffected
    assert occ_label_tokens(DataConfig(root=str(tmp_path))) is None


def test_occupancy_ce_normalises_over_labelled_voxels_of_the_batch():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 3, 3, 2, generator=g, requires_grad=True)
    target = torch.randint(0, 4, (2, 3, 3, 2), generator=g)
    w = torch.tensor([1.0, 2.0, 0.5, 3.0])
    unlabelled = target.clone()
    unlabelled[1] = 255
    mask = torch.ones(2, 3, 3, 2, dtype=torch.bool)
    mask[1] = False
    # sample 1 has no 3D labels: the loss is sample 0's alone (weighted mean over its voxels)
    want = F.cross_entropy(logits[:1], target[:1], weight=w)
    assert torch.allclose(occupancy_ce(logits, unlabelled, mask, w), want)
    lp = -F.log_softmax(logits[0], 0).gather(0, target[0][None])[0]
    assert torch.allclose(want, (w[target[0]] * lp).sum() / w[target[0]].sum())  # by hand
    # no labelled voxel in the batch: 0 with a finite (zero) gradient
    none = occupancy_ce(logits, torch.full_like(target, 255), None, w)
    none.backward()
    assert none.item() == 0.0 and torch.isfinite(logits.grad).all() and logits.grad.abs().sum() == 0


def test_budget_tokens_are_written_to_the_run_folder(tmp_path):
    from types import SimpleNamespace

    make_dataset(tmp_path / "data", no_occ=())
    dm = H3ODataModule(DataConfig(root=str(tmp_path / "data"), occ_label_fraction=0.6))
    dm.trainer = SimpleNamespace(is_global_zero=True, default_root_dir=str(tmp_path / "run"))
    dm.setup("fit")
    written = (tmp_path / "run" / "occ_label_tokens.txt").read_text().split()
    assert set(written) == occ_label_tokens(dm.cfg) and len(written) == 3


def test_a_batch_without_3d_labels_trains_its_2d_losses():
    from test_lit_reconstruction import batch, tiny_cfg

    from h3o.lit.module import H3OModule, OptimConfig

    m = H3OModule(tiny_cfg(), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    b = batch(B=2)
    b["occ"][1] = 255
    b["mask_camera"][1] = False
    b["has_occ"][1] = False
    torch.manual_seed(0)
    terms = m.compute_losses(b)
    with torch.no_grad():
        _, logits = m.net.features(b["images"], b["intrinsics"], b["cam2ego"])
    assert torch.allclose(terms["occ"], occupancy_ce(logits[:1], b["occ"][:1], b["mask_camera"][:1]), atol=1e-6)
    # no 3D label in the whole batch: the 3D term is 0, the 2D terms still train the network
    b["occ"][:] = 255
    b["mask_camera"][:] = False
    m.zero_grad()
    terms = m.compute_losses(b)
    assert terms["occ"].item() == 0.0 and all(terms[k] > 0 for k in ("depth", "semantics", "normals"))
    terms["total"].backward()
    grads = [p.grad for p in m.parameters() if p.grad is not None]
    assert all(torch.isfinite(g).all() for g in grads)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.net.occ_head.blocks.parameters())
    assert m.net.occ_head.classifier.weight.grad is None or m.net.occ_head.classifier.weight.grad.abs().sum() == 0


def test_semantic_ce_class_weights_by_hand():
    from h3o.model.losses import semantic_ce

    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]])
    target = torch.tensor([0, 1, 255])
    w = torch.tensor([1.0, 3.0, 1.0])
    nll = -F.log_softmax(logits, -1)
    want = (1.0 * nll[0, 0] + 3.0 * nll[1, 1]) / 4.0
    assert torch.allclose(semantic_ce(logits, target, w), want)
    assert torch.allclose(semantic_ce(logits, target), (nll[0, 0] + nll[1, 1]) / 2)


def test_3d_only_takes_no_optimiser_step_on_a_batch_without_3d_labels(monkeypatch):
    from test_lit_reconstruction import batch, tiny_cfg

    from h3o.lit.module import H3OModule, OptimConfig

    cfg = tiny_cfg()
    cfg.aux.depth = cfg.aux.semantics = cfg.aux.normals = None
    m = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    assert m.renderer is None
    monkeypatch.setattr(m, "log", lambda *a, **k: None)
    b = batch(B=2)
    b["has_occ"][1] = False
    assert torch.is_tensor(m.training_step(b, 0))  # one labelled sample: a step
    b["has_occ"][0] = False
    assert m.training_step(b, 0) is None  # none: Lightning skips the optimiser step


def test_epoch_sampler_draws_a_full_epoch_from_a_pool():
    """A 3D-only model under a budget: an epoch of n indices, all from the 3D-labelled pool, each pool
    member as often as the others (within one), different orders per epoch."""
    from collections import Counter

    from h3o.data.datamodule import EpochSampler

    s = EpochSampler(10, shuffle=True, seed=3, pool=[1, 4, 7])
    first = [i for _, i in s]
    assert len(first) == 10 and set(first) == {1, 4, 7}
    assert max(Counter(first).values()) - min(Counter(first).values()) <= 1
    s.set_epoch(1)
    assert [i for _, i in s] != first
    with pytest.raises(ValueError, match="empty"):
        EpochSampler(4, True, 0, pool=[])


def test_3d_only_datamodule_draws_from_the_kept_samples(tmp_path, capsys):
    make_dataset(tmp_path / "data", no_occ=())
    cfg = DataConfig(root=str(tmp_path / "data"), occ_label_fraction=0.6)
    heads = H3ODataModule(cfg)
    heads.setup("fit")
    assert heads.train_pool is None
    only = H3ODataModule(cfg, labels=(), only_3d_labelled=True)
    only.setup("fit")
    kept = occ_label_tokens(cfg)
    assert {only.train_set.tokens[i] for i in only.train_pool} == kept
    assert len(list(only.train_dataloader())) == len(list(heads.train_dataloader()))  # as many batches, so updates
    batches = list(only.train_dataloader())
    assert all(bool(b["has_occ"].all()) for b in batches)
    assert "each epoch draws its" in capsys.readouterr().out


def test_epoch_sampler_mixes_a_share_of_the_pool_into_every_batch():
    """share 0.5 at batch 2: one pool index and one other in every pair; each side's members as often
    as each other (within one); share 0.3: 3 of every 10 positions from the pool."""
    from collections import Counter

    from h3o.data.datamodule import EpochSampler

    s = EpochSampler(12, shuffle=True, seed=5, pool=[2, 9], share=0.5)
    order = [i for _, i in s]
    assert len(order) == 12 and all(sum(i in (2, 9) for i in order[k:k + 2]) == 1 for k in range(0, 12, 2))
    pool_counts, rest_counts = Counter(i for i in order if i in (2, 9)), Counter(i for i in order if i not in (2, 9))
    assert sorted(pool_counts.values()) == [3, 3] and set(rest_counts.values()) == {1} and len(rest_counts) == 6
    order = [i for _, i in EpochSampler(20, shuffle=False, seed=0, pool=[0, 1], share=0.3)]
    assert [i in (0, 1) for i in order[:10]] == [False, False, False, True, False, False, True, False, False, True]
    with pytest.raises(ValueError, match="share"):
        EpochSampler(4, True, 0, pool=[1], share=0.0)
    with pytest.raises(ValueError, match="no position"):
        EpochSampler(2, True, 0, pool=[0, 1], share=0.5)


def test_heads_datamodule_mixes_the_labelled_share(tmp_path, capsys):
    """``data.occ_labelled_share: 0.5`` for a model with rendered heads under a budget: every batch of 2
    holds one 3D-labelled sample, the epoch keeps its length; 0 leaves the draw as it was."""
    make_dataset(tmp_path / "data", no_occ=())
    cfg = DataConfig(root=str(tmp_path / "data"), occ_label_fraction=0.4, batch_size=2, occ_labelled_share=0.5)
    mixed = H3ODataModule(cfg)
    mixed.setup("fit")
    plain = H3ODataModule(DataConfig(root=str(tmp_path / "data"), occ_label_fraction=0.4, batch_size=2))
    plain.setup("fit")
    assert plain.train_pool is None and {mixed.train_set.tokens[i] for i in mixed.train_pool} == occ_label_tokens(cfg)
    batches = list(mixed.train_dataloader())
    assert len(batches) == len(list(plain.train_dataloader()))
    assert all(int(b["has_occ"].sum()) == 1 for b in batches if len(b["has_occ"]) == 2)
    assert "occ_labelled_share=0.5" in capsys.readouterr().out
    with pytest.raises(ValueError, match="occ_labelled_share"):
        DataConfig(occ_labelled_share=1.5).check()


def test_skipped_steps_do_not_advance_the_schedule_nor_count_as_updates(monkeypatch):
    """The learning-rate schedule steps on optimiser updates only, and ``updates`` counts them."""
    from test_lit_reconstruction import tiny_cfg

    from h3o.lit.module import H3OModule, OptimConfig

    m = H3OModule(tiny_cfg(), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    calls = []

    class Sched:
        def step(self, *a):
            calls.append(a)

    class Opt:
        def step(self, closure=None):
            closure()

        def zero_grad(self, set_to_none=True):
            pass

    for live in (True, False, True):
        m._window_live = live
        m.optimizer_step(0, 0, Opt(), lambda: 1.0)
        m.lr_scheduler_step(Sched(), None)
    assert m.updates == 2 and len(calls) == 2
