"""The decision rule from logits to classes, by hand."""

import math

import pytest
import torch

from h3o.model.decision import DecisionConfig, decide


def logits_of(probs):
    """(1, K, V, 1, 1) logits whose softmax over K is ``probs`` (V rows of K)."""
    return torch.log(torch.tensor(probs)).T.reshape(1, len(probs[0]), len(probs), 1, 1)


def test_argmax_and_occupancy_rules_by_hand():
    # K = 3, free = 2; p per voxel
    p = [[0.35, 0.25, 0.40], [0.10, 0.10, 0.80], [0.60, 0.10, 0.30], [0.20, 0.25, 0.55]]
    z = logits_of(p)
    assert decide(z, 2, DecisionConfig()).flatten().tolist() == [2, 2, 0, 2]
    occ = DecisionConfig(rule="occupancy", free_threshold=0.5)
    # p_free < 0.5 -> the most likely other class: voxel 0 (0.40) and 2 (0.30) are occupied
    assert decide(z, 2, occ).flatten().tolist() == [0, 2, 0, 2]
    # class weights (1, 1, e): free's logit drops by 1, voxel 3's p_free 0.55 -> 0.55/e / (0.45 + 0.55/e) = 0.31
    w = torch.tensor([1.0, 1.0, math.e])
    assert decide(z, 2, occ, w).flatten().tolist() == [0, 2, 0, 1]
    assert decide(z, 2, DecisionConfig(rule="occupancy", free_threshold=0.3)).flatten().tolist() == [2, 2, 2, 2]


def test_decision_config_checks():
    with pytest.raises(ValueError, match="rule"):
        DecisionConfig(rule="threshold").check()
    with pytest.raises(ValueError, match="free_threshold"):
        DecisionConfig(rule="occupancy", free_threshold=1.0).check()
