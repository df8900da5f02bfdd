"""Reading h3o checkpoints safely: one reader for every command (fit --resume, evaluate, predict, export, viz).

``torch.load(weights_only=False)`` unpickles arbitrary objects, so a checkpoint received from someone
else could run code when opened. Every checkpoint is read with ``weights_only=True``: tensors, plain
containers and numbers only. h3o stores its hyper-parameters as plain dicts and Lightning 2.6 stores
only plain types too (loop and callback state, optimizer and LambdaLR state dicts), so nothing needs to
be allow-listed; ``SAFE_GLOBALS`` is where a class would go if a future Lightning stored one.
"""

from __future__ import annotations

import pickle
from dataclasses import asdict
from pathlib import Path

import torch

from h3o.core.structured import MISSING, added_keys, config_differences, schema_defaults

SAFE_GLOBALS: list = []
"""Classes allowed in checkpoints beyond torch's weights-only defaults (none needed with Lightning 2.6)."""

TRAINING_ONLY_KEYS = (
    "model.renderer", "model.aux", "model.class_weight", "model.occ_mask", "model.lovasz_weight", "model.decision",
    "model.backbone.weights", "model.backbone.frozen_stages", "model.backbone.channels_last",
    "model.lifter.chunk", "model.lifter.sparse", "model.lifter.sampler",
    "model.occ_head.channels_last", "model.occ_head.weight_grad",
)
"""Model settings a checkpoint may differ in from the command's config: they change no weight of the
network (losses, rendering, initial weights, the decision rule, and speed-only choices of memory layout,
sampler and gradient kernel); every other model key shapes the network and must match. Prefixes of keys."""


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, unsafe, not h3o's, non-finite or from another model config."""


def read_checkpoint(path: str | Path, map_location: str = "cpu") -> dict:
    """Read ``path`` with ``weights_only=True`` and check it is a finite h3o checkpoint.

    Returns the checkpoint dict. Raises CheckpointError naming the file (and the offending object,
    key or tensor): a file that would need arbitrary unpickling is refused, never executed.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} does not exist")
    try:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            ck = torch.load(p, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()
        why = next((line for line in first if "Unsupported global" in line or "GLOBAL" in line), first[0] if first else "")
        raise CheckpointError(
            f"refusing checkpoint {p}: it holds objects other than tensors and plain values, which could run "
            f"code when loaded ({why.strip()}); only load checkpoints from people you trust, re-saved as plain data"
        ) from None
    except Exception as e:
        raise CheckpointError(f"checkpoint {p} is unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ck, dict) or "state_dict" not in ck:
        raise CheckpointError(f"{p} is not an h3o checkpoint (no state_dict)")
    hp = ck.get("hyper_parameters")
    if not isinstance(hp, dict) or not isinstance(hp.get("model"), dict):
        raise CheckpointError(f"{p} is not an h3o checkpoint (no model hyper-parameters)")
    bad = nonfinite_tensors(ck["state_dict"])
    if bad:
        raise CheckpointError(f"checkpoint {p} holds non-finite values in {len(bad)} tensor(s): {', '.join(bad[:5])}")
    return ck


def read_compatible(path: str | Path, model_cfg) -> dict:
    """``read_checkpoint`` plus ``check_compatible``: the checkpoint dict of a network like ``model_cfg``."""
    ck = read_checkpoint(path)
    check_compatible(ck, path, model_cfg)
    return ck


def all_finite(t: torch.Tensor) -> bool:
    """Whether every element of the floating-point tensor ``t`` is finite. A NaN or an Inf makes the sum
    non-finite, so a finite sum answers at the cost of one reduction (about 5x faster than
    ``isfinite().all()`` on a CPU); only a non-finite sum, which finite values give when it overflows,
    takes the element-wise check."""
    return bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())


def nonfinite_tensors(tree, prefix: str = "") -> list[str]:
    """Names of the floating-point tensors in a nested dict/list ``tree`` holding NaN or Inf."""
    if torch.is_tensor(tree):
        return [prefix or "tensor"] if tree.is_floating_point() and not all_finite(tree) else []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, (list, tuple)) else ()
    out: list[str] = []
    for k, v in items:
        out += nonfinite_tensors(v, f"{prefix}.{k}" if prefix else str(k))
    return out


def check_compatible(ck: dict, path: str | Path, model_cfg) -> list[str]:
    """Refuse a checkpoint whose network config differs from ``model_cfg`` (a ModelConfig); names the keys.
    A key the checkpoint lacks (added to the schema since it was written) counts where ``model_cfg`` sets it
    off its default, which is what the checkpoint was trained with. Returns the differences in
    ``TRAINING_ONLY_KEYS``, which are allowed (``config_diff``'s format)."""
    diffs = config_diff(asdict(model_cfg), ck["hyper_parameters"]["model"], "model", schema_defaults(type(model_cfg)))
    structural = [d for d in diffs if not d.startswith(TRAINING_ONLY_KEYS)]
    if structural:
        raise CheckpointError(f"checkpoint {path} was trained with another model config: " + "; ".join(structural[:8]))
    return [d for d in diffs if d.startswith(TRAINING_ONLY_KEYS)]


def config_diff(a, b, prefix: str, defaults=None) -> list[str]:
    """Differences between config dicts ``a`` (now) and ``b`` (checkpoint), sorted by key, as
    ``"<key>: <value> in checkpoint, <value> now"`` (``h3o.core.structured.config_differences``). With
    ``defaults`` (the schema's defaults of ``a``'s keys), a key of ``a`` that ``b`` lacks counts where ``a``'s
    value is not the default: ``"<key>: absent in checkpoint (default <value>), <value> now"``."""
    diffs = [(key, f"{old!r} in checkpoint", None if new is MISSING else new)
             for key, old, new in config_differences(b, a, prefix) if old != (None if new is MISSING else new)]
    if defaults is not None:
        diffs += [(key, f"absent in checkpoint (default {d!r})", now) for key, now, d in added_keys(b, a, defaults, prefix)]
    return [f"{key}: {old}, {new!r} now" for key, old, new in sorted(diffs, key=lambda d: d[0])]
