"""The training-split statistics read the samples that train: ``data.limit_train`` cuts them."""

import pytest
from test_losses import tiny_dataset

from h3o.data.datamodule import DataConfig
from h3o.eval.label_stats import class_frequencies, train_histograms, train_label_counts


def test_limit_train_cuts_the_samples_the_class_frequencies_count(tmp_path):
    """tiny_dataset: sample a holds 16 voxels of class 0 inside mask_camera, b 22 of class 1 and 8 free. With
    data.limit_train=1 only a trains, so the frequencies are all class 0 (all samples: 16/46, 22/46, 0, 8/46)."""
    tiny_dataset(tmp_path)
    cut = DataConfig(root=str(tmp_path), limit_train=1)
    assert train_label_counts(cut) == {"samples": 1, "with_3d_labels": 1}
    assert class_frequencies(cut).tolist() == pytest.approx([1.0, 0.0, 0.0, 0.0])
    hist = train_histograms(cut)
    assert hist.shape == (2, 4) and hist[:, 0].tolist() == [8.0, 8.0] and hist[:, 1:].sum() == 0
    whole = DataConfig(root=str(tmp_path))
    assert class_frequencies(whole).tolist() == pytest.approx([16 / 46, 22 / 46, 0.0, 8 / 46])
    assert class_frequencies(DataConfig(root=str(tmp_path), limit_train=2)).tolist() == pytest.approx(
        [16 / 46, 22 / 46, 0.0, 8 / 46])
