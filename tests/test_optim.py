"""The learning-rate schedule by hand, and its rebasing on a resume with another optim.lr."""

from types import SimpleNamespace

import pytest
from test_model import tiny_model_cfg

from h3o.lit.module import H3OModule
from h3o.lit.optim import OptimConfig, lr_factor


def test_lr_factor_by_hand():
    # warm-up over 4 steps, cosine from 1 to 0.01 over steps 4..14
    assert [lr_factor(s, 4, 14) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, 4, 14) == 1.0
    assert lr_factor(9, 4, 14) == pytest.approx(0.505)  # half-way: (1 + 0.01) / 2
    assert lr_factor(14, 4, 14) == pytest.approx(0.01) and lr_factor(30, 4, 14) == pytest.approx(0.01)
    assert lr_factor(0, 0, 10) == 1.0 and lr_factor(5, 0, 10) == pytest.approx(0.505)


def module(lr, mult=1.0, wd=0.01, total=14):
    m = H3OModule(tiny_model_cfg([]), OptimConfig(lr=lr, backbone_lr_mult=mult, weight_decay=wd, warmup_steps=4),
                  free_id=17, class_names=[str(i) for i in range(18)])
    m._trainer = SimpleNamespace(estimated_stepping_batches=total)  # all configure_optimizers reads of it
    conf = m.configure_optimizers()
    return m, conf["optimizer"], conf["lr_scheduler"]["scheduler"]


def lrs(opt):
    return [g["lr"] for g in opt.param_groups]


def test_schedule_of_the_optimiser_groups():
    _, opt, sched = module(lr=1e-3, mult=0.5)
    seen = []
    for _ in range(15):
        seen.append(lrs(opt))
        opt.step()
        sched.step()
    for step, (backbone, rest) in enumerate(seen):
        assert rest == pytest.approx(1e-3 * lr_factor(step, 4, 14)) and backbone == pytest.approx(0.5 * rest)
    assert seen[0][1] == pytest.approx(2.5e-4) and seen[9][1] == pytest.approx(5.05e-4) and seen[14][1] == pytest.approx(1e-5)


def test_resume_with_another_lr_keeps_the_schedule_position():
    """Trained 9 steps at lr 1e-3, resumed with lr 2e-4, backbone x0.5, weight decay 0.05: the
    optimiser continues at the new peak times the schedule factor of step 9, then of step 10."""
    _, opt, sched = module(lr=1e-3)
    for _ in range(9):
        opt.step()
        sched.step()
    ck = {"optimizer_states": [opt.state_dict()], "lr_schedulers": [sched.state_dict()]}
    resumed, opt2, sched2 = module(lr=2e-4, mult=0.5, wd=0.05)
    resumed.on_load_checkpoint(ck)
    opt2.load_state_dict(ck["optimizer_states"][0])
    sched2.load_state_dict(ck["lr_schedulers"][0])
    assert lrs(opt2) == pytest.approx([1e-4 * 0.505, 2e-4 * 0.505])
    assert [g["weight_decay"] for g in opt2.param_groups] == [0.05, 0.05]
    opt2.step()
    sched2.step()
    assert lrs(opt2) == pytest.approx([1e-4 * lr_factor(10, 4, 14), 2e-4 * lr_factor(10, 4, 14)])
