"""The sample contract: a raw sample (numpy, as ``h3o.data.prepared.load_raw_sample`` reads it and
``h3o.data.transforms`` changes it) as torch tensors with ImageNet-normalised images, and batches of it.

The contract's keys, shapes and dtypes are documented in ``docs/FORMAT.md`` ("The sample contract").
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.enhance import normalize

from h3o.data.aux_labels import DEFAULT_LABELS

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def to_contract(raw: dict, labels=DEFAULT_LABELS) -> dict:
    """Turn a raw sample (numpy) into the sample contract (torch, normalised images).

    Returns ``images`` float32 (N, 3, H, W) ImageNet-normalised, ``intrinsics`` (N, 3, 3), ``cam2ego``
    (N, 4, 4), ``occ`` int64 (X, Y, Z), ``mask_camera``/``mask_lidar`` bool (X, Y, Z), the map of each
    spec of ``labels`` in the raw sample (``LabelSpec.to_tensor``: ``depth`` (N, h, w), ``semantics``
    int64 (N, h, w), ``normals`` (N, 3, h, w), ...) with ``label_intrinsics`` (N, 3, 3), ``has_occ``
    bool scalar (False: no 3D labels, ``occ`` all 255 and masks empty), ``token`` str; for a raw sample
    with ``neighbours`` also ``nb_cam2ego`` (K, N, 4, 4) (each neighbour camera in this sample's ego
    frame), ``nb_label_intrinsics`` (K, N, 3, 3), ``nb_offsets`` int64 (K,) and ``nb_<key>`` (K, N, [C,] h, w)
    for each spec.
    """
    img = torch.from_numpy(np.ascontiguousarray(raw["images"])).permute(0, 3, 1, 2).float() / 255.0
    out = {
        "token": raw["token"],
        "images": normalize(img, torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)),
        "intrinsics": torch.as_tensor(np.asarray(raw["intrinsics"], np.float32)),
        "cam2ego": torch.as_tensor(np.asarray(raw["cam2ego"], np.float32)),
        "occ": torch.as_tensor(np.asarray(raw["occ"]).astype(np.int64)),
        "mask_camera": torch.as_tensor(np.asarray(raw["mask_camera"]).astype(bool)),
        "mask_lidar": torch.as_tensor(np.asarray(raw["mask_lidar"]).astype(bool)),
        "has_occ": torch.tensor(bool(raw.get("has_occ", True))),
    }
    if "label_intrinsics" in raw:
        for spec in labels:
            if spec.key in raw:
                out[spec.key] = spec.to_tensor(raw[spec.key])
        out["label_intrinsics"] = torch.as_tensor(np.asarray(raw["label_intrinsics"], np.float32))
    nb = raw.get("neighbours")
    if nb is not None:
        out["nb_cam2ego"] = torch.as_tensor(np.asarray(nb["cam2ego"], np.float32))
        out["nb_label_intrinsics"] = torch.as_tensor(np.asarray(nb["label_intrinsics"], np.float32))
        out["nb_offsets"] = torch.as_tensor(np.asarray(nb["offsets"], np.int64))
        for spec in labels:
            if spec.key in nb:
                out[f"nb_{spec.key}"] = spec.to_tensor(nb[spec.key])
    return out


def collate(samples: list[dict]) -> dict:
    """Stack samples of the contract into a batch (leading B); ``token`` becomes a list."""
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = torch.stack(vals) if torch.is_tensor(vals[0]) else vals
    return out
