"""Tests of oig_nerfstudio.model.adaptive_k2: the reference's per-root mask count (``train.py``
``construct_pseudo_ins_feat(mode="leaf")``), worked out by hand from its rules."""

import pytest
import torch

from oig_nerfstudio.model.adaptive_k2 import MAX_MASKS, masks_in_root, reference_k2_per_root


def test_masks_in_root_by_hand():
    """A 2x4 view, C = 1, the root rendered alone:

        mask map      0     0     1     1          alpha   0.95 0.95 0.95 0.5
                      2     2     2     3                  0.95 0.5  0.5  0.95
        render        0.4   0.4   0.9   -                  (silhouette: alpha > 0.9, 5 pixels)
                      0.2   -     -     0.1
        table (pseudo features) 0.45, 0.1, 0.6, 0; mask 3 dropped by the variance filter.

    Cover |B_j ∩ S| / |B_j|: mask 0 1.0, mask 1 0.5, mask 2 1/3 (> 0.2; its IoU 1/7 would not be), mask 3 (dropped).
    Root mean over B_j ∩ S: 0.4, 0.9, 0.2. Mask 0: L1 0.05 kept; mask 1: L1 0.8 < 0.9 but L2 0.8 >= 0.5: not;
    mask 2: 0.4 / 0.4 kept. Count 2."""
    mask = torch.tensor([[0, 0, 1, 1], [2, 2, 2, 3]])
    alpha = torch.tensor([[0.95, 0.95, 0.95, 0.5], [0.95, 0.5, 0.5, 0.95]])
    render = torch.tensor([[0.4, 0.4, 0.9, 0.3], [0.2, 0.1, 0.1, 0.1]]).unsqueeze(-1)
    table = torch.tensor([[0.45], [0.1], [0.6], [0.0]])
    keep = torch.tensor([True, True, True, False])
    assert masks_in_root(alpha, render, mask, table, keep) == 2
    # the dropped mask 3 (fully covered, its feature matching) would count if kept
    table3 = table.clone()
    table3[3] = 0.1
    assert masks_in_root(alpha, render, mask, table3, torch.ones(4, dtype=torch.bool)) == 3
    # below the silhouette threshold nothing is covered
    assert masks_in_root(alpha * 0.9, render, mask, table, keep) == 0


def test_more_than_ten_masks_count_as_ten():
    mask = torch.arange(12).reshape(1, 12)
    alpha = torch.ones(1, 12)
    render = torch.full((1, 12, 1), 0.5)
    table = torch.full((12, 1), 0.5)
    assert masks_in_root(alpha, render, mask, table, torch.ones(12, dtype=torch.bool)) == MAX_MASKS == 10
    assert masks_in_root(alpha[:, :7], render[:, :7], mask[:, :7], table[:7], torch.ones(7, dtype=torch.bool)) == 7


def test_leaf_slots_are_count_plus_one_capped_at_k2():
    """iClusterSubNum starts at 1 (a root never seen keeps 1), then min(count + 1, k2)."""
    assert reference_k2_per_root(torch.tensor([1, 2, 9, 10]), k2=10).tolist() == [2, 3, 10, 10]
    assert reference_k2_per_root(torch.tensor([1, 4]), k2=5).tolist() == [2, 5]
    with pytest.raises(ValueError, match="k2"):
        reference_k2_per_root(torch.tensor([1]), k2=0)
