"""The movable-class rule of the neighbour views decides from the LiDAR semantics whatever heads are on."""

from __future__ import annotations

import torch

from h3o.data.aux_labels import DEFAULT_LABELS
from h3o.data.classes import OCC3D_CLASSES, movable_ids
from h3o.data.dataset import PreparedDataset
from h3o.data.synthetic import SyntheticConfig, ensure_dataset

SMALL = dict(image_size=[48, 88], label_size=[24, 44])


def test_a_depth_only_run_drops_the_neighbour_rays_of_movable_objects(tmp_path):
    """A depth-only config (no semantic head) reads no semantic map for its heads, yet the neighbour depth of
    every pixel the LiDAR labels as a movable class is cleared, and only those; the sample holds the same keys
    as without the rule (the semantics used for the decision are not handed on)."""
    from h3o.config.load import load_config
    from h3o.config.schema import to_object
    from h3o.model.heads import data_label_specs, label_specs

    root = ensure_dataset(SyntheticConfig(train=1, val=0, seed=2, neighbours=2, **SMALL), tmp_path / "nb")
    cfg = to_object(load_config(["conf/synthetic.yaml"], [
        "data.neighbour_views=2", "data.transform.flip_prob=0", "model.aux.semantics=null", "model.aux.normals=null"]))
    labels = data_label_specs(label_specs(cfg.model.aux), cfg.model.renderer)  # what fit's datamodule reads
    assert [s.key for s in labels] == ["depth"] and cfg.data.neighbour_drop_dynamic
    full = PreparedDataset(root, "train", labels=DEFAULT_LABELS, neighbours=2, drop_dynamic=False)[0]
    moving = torch.isin(full["nb_semantics"], torch.tensor(movable_ids(OCC3D_CLASSES)))
    assert moving.any() and (full["nb_depth"][moving] > 0).all(), "the scene should show a LiDAR-labelled vehicle"
    kept = PreparedDataset(root, "train", labels=labels, neighbours=2, drop_dynamic=False)[0]
    dropped = PreparedDataset(root, "train", labels=labels, neighbours=cfg.data.neighbour_views,
                              drop_dynamic=cfg.data.neighbour_drop_dynamic)[0]
    assert set(dropped) == set(kept) and "nb_semantics" not in dropped and "semantics" not in dropped
    assert (dropped["nb_depth"][moving] == 0).all()
    assert torch.equal(dropped["nb_depth"][~moving], full["nb_depth"][~moving])
    assert torch.equal(dropped["depth"], full["depth"])  # the current views keep every label

