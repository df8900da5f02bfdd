"""``trainer.compile``: torch.compile (in place, ``nn.Module.compile``) of model stages before training, with a
fallback to eager where the compiler fails, and the first steps' times that show what compiling cost."""

from __future__ import annotations

import time
import warnings

import lightning as L

from h3o.model.net import H3ONet
from h3o.model.stages import STAGES, check_stages


def compile_stages(net: H3ONet, stages: list[str], backend: str = "inductor") -> list[str]:
    """Compile ``net``'s named stages in place (their state-dict keys stay as they are, so checkpoints
    load either way); a stage the compiler cannot take runs eager with a warning, at wrap time or at its
    first call (``torch._dynamo.config.suppress_errors``). Returns the stages wrapped."""
    check_stages(stages, "trainer.compile")
    # deferred: the compiler stack loads only when trainer.compile names a stage
    import torch._dynamo

    torch._dynamo.config.suppress_errors = True  # a graph the compiler cannot take falls back to eager
    done = []
    for name in [s for s in STAGES if s in stages]:
        try:
            getattr(net, name).compile(backend=backend)
            done.append(name)
        except Exception as e:  # no compiler, an unknown backend: train eager
            warnings.warn(f"trainer.compile: {name} not compiled ({type(e).__name__}: {e}); it runs eager", stacklevel=2)
    return done


class FirstStepsTimer(L.Callback):
    """Prints the wall time of the first two training batches once: the first includes compiling."""

    def __init__(self, label: str):
        self.label = label
        self.times: list[float] = []
        self._t = 0.0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if len(self.times) < 2:
            self._t = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if len(self.times) < 2:
            self.times.append(time.perf_counter() - self._t)
            if len(self.times) == 2 and trainer.is_global_zero:
                print(f"[h3o] {self.label}: first training step {self.times[0]:.1f} s (compiling included), "
                      f"the second {self.times[1]:.2f} s", flush=True)
