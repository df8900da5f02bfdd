"""Skipped training steps under DDP: two CPU processes over gloo take the same decision, and a skip
moves nothing (weights, AdamW moments)."""

import warnings

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from test_lit_reconstruction import batch, tiny_cfg

from h3o.lit.module import H3OModule, OptimConfig


def make_module(heads: bool) -> H3OModule:
    torch.manual_seed(0)
    cfg = tiny_cfg()
    if not heads:
        cfg.aux.depth = cfg.aux.semantics = cfg.aux.normals = None
    m = H3OModule(cfg, OptimConfig(on_nonfinite="skip"), free_id=17, class_names=[str(i) for i in range(18)])
    m.log = lambda *a, **k: None
    return m


def case_batch(rank: int, case: str) -> dict:
    b = batch(B=1)
    if case == "one_rank_unlabelled" and rank == 0 or case == "no_rank_labelled":
        b["occ"][:] = 255
        b["mask_camera"][:] = False
        b["has_occ"][:] = False
    if case == "one_rank_nonfinite" and rank == 1:
        b["images"][0, 0, :, 0, 0] = float("nan")
    return b


def step(m: H3OModule, b: dict) -> dict:
    """One training step's loss and backward, as DDP would run it: what each rank returned."""
    m.zero_grad(set_to_none=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loss = m.training_step(b, 0)
    loss.backward()
    grads = [p.grad for p in m.parameters() if p.requires_grad]
    return {
        "loss": float(loss.detach()),
        "all_grads": all(g is not None for g in grads),
        "grad_abs": float(sum(g.abs().sum() for g in grads if g is not None)),
        "skipped": m.skipped_steps,
        "live": m._window_live,
        "warned": [str(w.message) for w in caught if "step skipped" in str(w.message)],
    }


CASES = {"one_rank_unlabelled": False, "no_rank_labelled": False, "one_rank_nonfinite": True}


def _worker(rank, world, init_file, out_file):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        res = {}
        for case, heads in CASES.items():
            m = make_module(heads)
            m._window_live = False
            res[case] = step(m, case_batch(rank, case))
        # what reached each loss: rank 0's batch has no 3D label, rank 1's has; both heads-models step
        m = make_module(heads=True)
        b = case_batch(rank, "one_rank_unlabelled")
        local: dict = {}
        torch.manual_seed(rank)
        m.compute_losses(b, counts=local)  # this rank's own counts, no collective
        torch.manual_seed(rank)
        step(m, b)
        res["local_counts"] = {k: v for k, v in local.items() if isinstance(v, int)}
        res["supervision"] = dict(m.supervision)
        torch.save(res, f"{out_file}.{rank}")
    finally:
        dist.destroy_process_group()


def test_two_ranks_decide_together(tmp_path):
    out = tmp_path / "res"
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(out)), nprocs=2, join=True)
    r0, r1 = (torch.load(f"{out}.{r}") for r in (0, 1))
    # 3D only, one rank without a 3D label: the global batch is supervised, both ranks step; the
    # unlabelled one contributes a zero loss with zero gradients to the all-reduce
    a, b = r0["one_rank_unlabelled"], r1["one_rank_unlabelled"]
    assert a["live"] and b["live"] and a["loss"] == 0.0 and b["loss"] > 0.0 and b["grad_abs"] > 0.0
    assert a["all_grads"] and a["grad_abs"] == 0.0
    # no rank has a 3D label: both skip (a zero loss reaching every parameter), no skip counted
    for r in (r0, r1):
        c = r["no_rank_labelled"]
        assert not c["live"] and c["loss"] == 0.0 and c["all_grads"] and c["grad_abs"] == 0.0 and c["skipped"] == 0
    # rank 1's loss is NaN: both skip, both count it and say so; rank 0 names the other rank
    for r in (r0, r1):
        c = r["one_rank_nonfinite"]
        assert not c["live"] and c["loss"] == 0.0 and c["all_grads"] and c["grad_abs"] == 0.0 and c["skipped"] == 1
    assert "another rank" in r0["one_rank_nonfinite"]["warned"][0]
    assert "non-finite loss term(s)" in r1["one_rank_nonfinite"]["warned"][0]
    # the supervision counts are the global batch's on every rank: rank 0 saw no 3D voxel, rank 1 did
    l0, l1 = r0["local_counts"], r1["local_counts"]
    assert l0.get("occ_voxels", 0) == 0 and l1["occ_voxels"] > 0 and l0["num_rays"] > 0
    total = {k: l0.get(k, 0) + l1.get(k, 0) for k in l0.keys() | l1.keys()}
    assert r0["supervision"] == r1["supervision"] == total


def test_a_skipped_window_moves_no_weight_nor_moment():
    m = make_module(heads=False)
    opt = torch.optim.AdamW(m.parameters(), lr=0.1, weight_decay=0.1)
    before = {k: v.detach().clone() for k, v in m.state_dict().items()}

    def closure():  # what a skipping rank's backward leaves: zero gradients on every parameter
        for p in m.parameters():
            p.grad = torch.zeros_like(p)
        return torch.zeros(())

    m._window_live = False
    m.optimizer_step(0, 0, opt, closure)
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())
    assert len(opt.state) == 0 and all(p.grad is None for p in m.parameters())
    # a supervised window steps: weight decay alone moves the weights
    m._window_live = True
    m.optimizer_step(0, 0, opt, closure)
    assert not torch.equal(before["net.occ_head.classifier.weight"], m.state_dict()["net.occ_head.classifier.weight"])
    assert len(opt.state) > 0 and not m._window_live
