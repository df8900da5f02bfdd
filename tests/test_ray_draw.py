"""The class-balanced ray draw: weighted sampling without replacement at any number of candidate pixels."""

import itertools

import pytest
import torch

from h3o.model.rays import draw_rays, weighted_draw


def _inclusion(p: list[float], k: int) -> list[float]:
    """Exact probability that each item is in a draw of ``k`` without replacement where each next item is
    chosen with probability proportional to ``p`` among the items left (sums over the ordered draws)."""
    out = [0.0] * len(p)
    for order in itertools.permutations(range(len(p)), k):
        prob, left = 1.0, 1.0
        for i in order:
            prob *= p[i] / left
            left -= p[i]
        for i in order:
            out[i] += prob
    return out


@pytest.mark.parametrize("k", [1, 2])
def test_weighted_draw_frequencies_match_the_sequential_draw(k):
    """k = 1: item i is drawn with probability p_i; k = 2: with p_i + sum_j p_j p_i / (1 - p_j) (worked out by
    ``_inclusion``). Over n = 20000 seeded draws a frequency has standard deviation sqrt(q (1 - q) / n) <= 0.0036;
    5 of them bound each frequency's error (a false failure about once in 1.7 million per item)."""
    p = [0.5, 0.3, 0.15, 0.05]
    w = torch.tensor(p, dtype=torch.float64) * 7.0  # only the proportions matter
    g = torch.Generator().manual_seed(0)
    n = 20000
    hits = torch.zeros(len(p), dtype=torch.float64)
    for _ in range(n):
        d = weighted_draw(w.log(), k, g)
        assert d.numel() == k and d.unique().numel() == k
        hits[d] += 1
    q = torch.tensor(_inclusion(p, k), dtype=torch.float64)
    assert torch.allclose(q.sum(), torch.tensor(float(k), dtype=torch.float64))
    sigma = (q * (1 - q) / n).sqrt()
    assert ((hits / n - q).abs() <= 5 * sigma).all(), (hits / n, q)


def test_weighted_draw_never_takes_a_zero_weight():
    w = torch.tensor([0.0, 1.0, 0.0, 2.0, 0.0])
    g = torch.Generator().manual_seed(1)
    assert all(sorted(weighted_draw(w.log(), 2, g).tolist()) == [1, 3] for _ in range(50))


def test_balanced_draw_above_two_to_the_24_candidates():
    """6 cameras x 900 x 1600 pixels x 7 poses is 60 M candidates, beyond the 2^24 categories of
    ``torch.multinomial``; the draw works there and still prefers the 10 pixels of a rare class (each weighs
    e^(0.005 (2^24 / 10 - 1)), about e^8389, against 1: all 10 are drawn)."""
    P = 2**24 + 10
    usable = torch.ones(1, P, dtype=torch.bool)
    classes = torch.zeros(P, dtype=torch.long)
    classes[-10:] = 1
    g = torch.Generator().manual_seed(0)
    idx = draw_rays(usable, 100, "balanced", g, classes)
    assert idx.numel() == 100 and idx.unique().numel() == 100
    assert torch.equal(idx, idx.sort().values)
    assert (idx >= P - 10).sum() == 10
