"""The weight average (optim.ema_decay): its arithmetic by hand, what a fit averages, what a validation
scores, what a checkpoint keeps and what a loaded checkpoint predicts with."""

import lightning as L
import pytest
import torch
from test_fit import tiny

from h3o.config.load import ConfigError, load_config
from h3o.config.schema import to_object
from h3o.data.datamodule import H3ODataModule
from h3o.data.synthetic import ensure_dataset
from h3o.eval.loading import load_module
from h3o.lit.ema import decay_at, swap_tensors, update_average
from h3o.lit.module import H3OModule


def test_decay_warms_up_then_holds():
    assert decay_at(0.99, 0) == pytest.approx(0.1)  # (1 + 0) / (10 + 0)
    assert decay_at(0.99, 90) == pytest.approx(0.91)  # 91 / 100
    assert decay_at(0.99, 10_000) == 0.99


def test_update_and_swap_by_hand():
    a, w = [torch.zeros(2), torch.tensor([4.0])], [torch.tensor([1.0, 2.0]), torch.tensor([0.0])]
    update_average(a, w, 0.75)  # a <- 0.75 a + 0.25 w
    assert a[0].tolist() == [0.25, 0.5] and a[1].tolist() == [3.0]
    update_average(a, w, 0.5)
    assert a[0].tolist() == [0.625, 1.25] and a[1].tolist() == [1.5]
    swap_tensors(a, w)
    assert a[0].tolist() == [1.0, 2.0] and a[1].tolist() == [0.0] and w[0].tolist() == [0.625, 1.25] and w[1].tolist() == [1.5]


def test_ema_decay_is_checked_at_load():
    with pytest.raises(ConfigError, match="optim.ema_decay"):
        load_config(["conf/synthetic.yaml"], ["optim.ema_decay=1.0"])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The tiny synthetic dataset of ``tiny()`` (test_fit), generated once."""
    tmp = tmp_path_factory.mktemp("ema")
    cfg = to_object(load_config(["conf/synthetic.yaml"], tiny(tmp)))
    ensure_dataset(cfg.data.synthetic, cfg.data.root)
    return tmp


def test_a_fit_averages_every_update_and_validation_scores_the_average(data, tmp_path):
    """Three updates with ema_decay 0.5: the average is the warm-up recursion of the live weights after
    each update (computed here in float64 from snapshots); a validation runs on the average and gives the
    live weights back; the checkpoint keeps both; a loaded checkpoint predicts with the average."""
    cfg = to_object(load_config(["conf/synthetic.yaml"], [*tiny(data), "data.batch_size=1", "optim.ema_decay=0.5", "optim.lr=0.01"]))
    torch.manual_seed(0)
    module = H3OModule(cfg.model, cfg.optim, free_id=17, class_names=[f"c{i}" for i in range(18)])
    names = module.weight_average.names
    assert names == [n for n, _ in module._averaged()] and any(n.endswith("running_mean") for n in names)

    def live():
        return [t.detach().double().clone() for _, t in module._averaged()]

    class Record(L.Callback):
        def __init__(self):
            self.after, self.seen_in_validation = [], []

        def on_train_start(self, trainer, pl_module):
            self.start = live()

        def on_train_batch_end(self, trainer, pl_module, *args):
            self.after.append(live())

        def on_validation_batch_start(self, trainer, pl_module, *args):
            self.seen_in_validation.append(live())

    rec = Record()
    trainer = L.Trainer(max_steps=3, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1, callbacks=[rec])
    trainer.fit(module, datamodule=H3ODataModule(cfg.data, labels=module.data_label_specs()))
    assert module.updates == 3 and len(rec.after) == 3
    expected = rec.start
    for n, snapshot in enumerate(rec.after):
        d = min(0.5, (1 + n) / (10 + n))  # 0.1, 0.18, 0.25: the warm-up still rules
        expected = [d * a + (1 - d) * w for a, w in zip(expected, snapshot)]
    got = [t.double() for t in module.weight_average.tensors()]
    assert max(float((g - e).abs().max()) for g, e in zip(got, expected)) < 1e-5
    assert any(float((g - w).abs().max()) > 1e-4 for g, w in zip(got, rec.after[-1]))  # not the live weights

    trainer.validate(module, datamodule=H3ODataModule(cfg.data, labels=module.data_label_specs()), verbose=False)
    inside = rec.seen_in_validation[-1]
    assert max(float((v - g).abs().max()) for v, g in zip(inside, got)) == 0  # scored with the average
    assert max(float((v - w).abs().max()) for v, w in zip(live(), rec.after[-1])) == 0  # live weights back

    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    sd = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    first = names[0]
    assert torch.equal(sd[first].double(), rec.after[-1][0]) and torch.equal(sd["weight_average.w0"].double(), got[0])
    loaded = load_module(path)
    assert loaded.weight_average is None
    assert max(float((t.double() - g).abs().max()) for (_, t), g in zip(loaded._averaged(), got)) == 0


def test_a_resume_may_turn_the_average_on_or_off():
    """on_load_checkpoint: a checkpoint without an average resumed with ema_decay > 0 starts the average at
    its weights; one with an average resumed with ema_decay 0 drops it (Lightning then loads strictly)."""
    cfg = to_object(load_config(["conf/synthetic.yaml"], ["model.backbone.channels=8", "model.occ_head.channels=8",
                                                          "model.occ_head.num_blocks=1"]))
    plain = H3OModule(cfg.model, cfg.optim, free_id=17, class_names=[f"c{i}" for i in range(18)])
    cfg.optim.ema_decay = 0.9
    averaged = H3OModule(cfg.model, cfg.optim, free_id=17, class_names=[f"c{i}" for i in range(18)])
    ck = {"state_dict": dict(plain.state_dict())}
    averaged.on_load_checkpoint(ck)
    averaged.load_state_dict(ck["state_dict"])
    first = averaged.weight_average.names[0]
    assert torch.equal(averaged.weight_average.tensors()[0], plain.state_dict()[first])
    ck = {"state_dict": dict(averaged.state_dict())}
    plain.on_load_checkpoint(ck)
    plain.load_state_dict(ck["state_dict"])  # strict: no weight_average.* key is left
