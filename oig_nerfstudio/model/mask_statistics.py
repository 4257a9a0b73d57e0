"""Per-mask statistics of a rendered feature map, and the reference's mask filter.

Shared by the 3D-2D association (each mask's P^j and which masks it may match:
:func:`~oig_nerfstudio.model.association.build_inputs`) and the codebook stages' pseudo ground truth
(:func:`~oig_nerfstudio.model.codebook.pseudo_gt_table`): the mean feature of every SAM mask in a render,
its feature variance (the reference's ``mask_feature_mean(..., return_var=True)``), and the filter that drops
masks whose feature varies too much unless they are among the view's largest.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

MASK_VARIANCE = 0.006
"""Masks whose rendered feature varies more over their pixels are dropped (reference: 0.006)."""
LARGE_MASK_RATIO = 0.8
"""Masks with more than this fraction of the view's largest mask's pixels are kept whatever their variance."""


def mask_feature_statistics(feat: Tensor, mask_map: Tensor, num_masks: int) -> Tuple[Tensor, Tensor, Tensor]:
    """Mean feature, feature variance and pixel count of every mask of one view.

    The variance is the reference's (``mask_feature_mean(..., return_var=True)``): per channel, the
    mean squared deviation from the mask's mean over its pixels (population variance), then the
    mean over the channels (not the sum).

    Args:
        feat: rendered feature map. [H, W, C]
        mask_map: mask id per pixel, -1 none. [H, W] int64
        num_masks: M, ids run 0..M-1.

    Returns:
        means [M, C], variances [M], pixel counts [M] int64 (0, 0, 0 for masks without pixels).
    """
    ok = mask_map >= 0
    ids = mask_map[ok].long()
    f = feat[ok]
    C = feat.shape[-1]
    counts = torch.bincount(ids, minlength=num_masks)[:num_masks]
    n = counts.clamp_min(1).to(f.dtype)[:, None]
    means = f.new_zeros(num_masks, C).index_add_(0, ids, f) / n
    squared = f.new_zeros(num_masks, C).index_add_(0, ids, (f - means[ids]).square())
    return means, (squared / n).mean(dim=1), counts


def keep_masks(variances: Tensor, counts: Tensor, max_variance: float = MASK_VARIANCE,
               large_ratio: float = LARGE_MASK_RATIO) -> Tensor:
    """Masks of one view the association may match (the reference's pseudo-label filter).

    A mask is dropped when its feature variance exceeds ``max_variance`` (a mask spanning several
    objects in the render: probably a wrong segmentation), unless it has more than
    ``large_ratio`` x the pixels of the view's largest mask. Masks without pixels are never kept.

    Args:
        variances: [M] from :func:`mask_feature_statistics`.
        counts: [M] pixels per mask.

    Returns:
        [M] bool.
    """
    if counts.numel() == 0:
        return torch.zeros(0, dtype=torch.bool, device=counts.device)
    large = counts.to(torch.float64) > large_ratio * float(counts.max())
    return (counts > 0) & (~(variances > max_variance) | large)
