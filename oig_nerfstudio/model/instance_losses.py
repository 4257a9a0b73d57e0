"""Stage 1 losses: class-agnostic instance features learnt from SAM masks.

The paper's appendix "Contrastive Feature Learning" (METHOD.md section 2) trains a 6-D feature
per Gaussian so that the rendered feature map ``M^f`` is constant inside every SAM mask and
different between masks:

- :func:`mask_mean_features` computes the per-mask mean feature ``mbar_i`` (the paper's
  ``B_i . M^f / sum B_i``) with one scatter, no loop over masks and no sort;
- :func:`intra_mask_smoothing_loss` is the intra-mask smoothing loss ``L_s``;
- :func:`inter_mask_contrastive_loss` is the inter-mask contrastive loss ``L_c``;
- :func:`instance_stage_losses` gives both from one pass over the masked pixels (what training uses).

Conventions: a rendered feature map is ``[H, W, C]`` float (C = 6 in the method; any C works),
a mask map is ``[H, W]`` int64 holding mask ids ``>= 0`` and ``-1`` where no mask covers the
pixel. Ids need not be contiguous: only ids that own at least one pixel are masks here, so a
mask id without pixels (a gap) simply does not take part. Every function is device-agnostic,
vectorised and differentiable; the loss weights are applied by the caller.

Example::

    means, counts, ids = mask_mean_features(feat_map, mask_map)
    loss = 0.1 * intra_mask_smoothing_loss(feat_map, mask_map) + inter_mask_contrastive_loss(means)
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Tuple

import torch
from torch import Tensor

SmoothingForm = Literal["mean_l2", "mean_squared"]
ContrastiveForm = Literal["inverse_square_plus_one", "inverse_square"]


class _MaskStats(NamedTuple):
    """Per-mask statistics shared by the losses (internal).

    Pixels are addressed by *slot*: a mask's slot is its (dense) id, and every unmasked pixel goes to
    one extra slot ``S`` whose sums are computed and thrown away, so nothing is gathered, sorted or
    compacted per pixel (on a GPU the sort of ``torch.unique`` and the sorted backward of boolean
    indexing were most of the losses' time)."""

    means: Tensor  # [M, C] mean feature of every mask that owns a pixel, ids ascending
    counts: Tensor  # [M] int64 pixels of every mask
    ids: Tensor  # [M] int64 mask id of every row, ascending
    flat_feat: Tensor  # [HW, C] the feature map, flattened
    slot: Tensor  # [HW] int64 slot of every pixel: its mask's dense id, S where no mask covers it
    slot_means: Tensor  # [S + 1, C] mean feature per slot (0 for slots without pixels and for slot S)
    rows: Tensor  # [M] int64 slot of every row of ``means``


def _check_feature_and_mask_maps(feat: Tensor, mask_map: Tensor) -> None:
    if feat.dim() != 3:
        raise ValueError(f"feature map must be [H, W, C], got shape {tuple(feat.shape)}")
    if not feat.is_floating_point():
        raise ValueError(f"feature map must be a float tensor, got {feat.dtype}")
    if mask_map.shape != feat.shape[:2]:
        raise ValueError(
            f"mask map must be [H, W] = {tuple(feat.shape[:2])} like the feature map, got {tuple(mask_map.shape)}"
        )
    if mask_map.dtype.is_floating_point or mask_map.dtype == torch.bool:
        raise ValueError(f"mask map must hold integer mask ids (-1 = no mask), got {mask_map.dtype}")
    if mask_map.device != feat.device:
        raise ValueError(f"feature map is on {feat.device} but mask map is on {mask_map.device}")


def _mask_stats(feat: Tensor, mask_map: Tensor) -> _MaskStats:
    _check_feature_and_mask_maps(feat, mask_map)
    channels = feat.shape[-1]
    flat_feat = feat.reshape(-1, channels)
    flat_mask = mask_map.reshape(-1).long()
    masked = flat_mask >= 0
    id_of_slot = None
    num_slots = int(flat_mask.max()) + 1 if flat_mask.numel() else 0  # (one host sync)
    if num_slots > max(flat_mask.numel(), 1 << 16):
        # ids far sparser than the pixels (e.g. 10**9): number the ids present densely first
        present_ids, inverse = torch.unique(torch.where(masked, flat_mask, -1), sorted=True, return_inverse=True)
        has_unmasked = int(present_ids[0] < 0)
        id_of_slot = present_ids[has_unmasked:]
        flat_mask = inverse - has_unmasked
        num_slots = id_of_slot.shape[0]
    num_slots = max(num_slots, 0)  # every id negative (e.g. only -1 or -2): no mask
    slot = torch.where(masked, flat_mask, num_slots)  # slot num_slots: the unmasked pixels
    counts_all = torch.zeros(num_slots + 1, dtype=torch.long, device=feat.device).index_add_(
        0, slot, torch.ones_like(slot))
    sums = flat_feat.new_zeros(num_slots + 1, channels).index_add_(0, slot, flat_feat)
    # mbar_i = (B_i . M^f) / sum(B_i); slots without pixels stay 0; the unmasked pixels' slot gets 0
    means_all = sums[:num_slots] / counts_all[:num_slots].clamp_min(1).unsqueeze(-1).to(sums.dtype)
    slot_means = torch.cat([means_all, means_all.new_zeros(1, channels)])
    rows = torch.nonzero(counts_all[:num_slots] > 0).squeeze(1)  # (one host sync, M rows)
    ids = rows if id_of_slot is None else id_of_slot[rows]
    return _MaskStats(slot_means.index_select(0, rows), counts_all.index_select(0, rows), ids, flat_feat, slot,
                      slot_means, rows)


def mask_mean_features(feat: Tensor, mask_map: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Mean rendered feature inside every mask of a view (the paper's ``mbar_i``).

    Args:
        feat: rendered instance-feature map. [H, W, C]
        mask_map: mask id per pixel, ``-1`` = no mask; ids may have gaps. [H, W] int64

    Returns:
        ``(means, counts, ids)``: the mean feature of each of the M masks that own at least one
        pixel [M, C] (differentiable w.r.t. ``feat``), their pixel counts [M] int64, and their
        ids in ascending order [M] int64. M = 0 when no pixel is masked.

    Example::

        >>> feat = torch.tensor([[[0.0], [2.0]], [[4.0], [9.0]]])   # [2, 2, 1]
        >>> masks = torch.tensor([[5, 5], [5, -1]])
        >>> mask_mean_features(feat, masks)
        (tensor([[2.]]), tensor([3]), tensor([5]))
    """
    stats = _mask_stats(feat, mask_map)
    return stats.means, stats.counts, stats.ids


def _safe_norm(squared: Tensor) -> Tensor:
    """sqrt with a zero (not NaN) gradient where its argument is exactly 0."""
    positive = squared > 0
    root = torch.where(positive, squared, torch.ones_like(squared)).sqrt()
    return torch.where(positive, root, torch.zeros_like(squared))


def intra_mask_smoothing_loss(feat: Tensor, mask_map: Tensor, form: SmoothingForm = "mean_l2") -> Tensor:
    """Intra-mask smoothing loss ``L_s``: pixels of a mask are pulled to the mask's mean feature.

    The paper writes ``L_s = sum_i sum_{p in B_i} ||M^f_p - mbar_i||^2`` (a sum, so it grows with
    the resolution). Two normalised forms are offered:

    - ``"mean_l2"`` (default): the official release's form (OpenGaussian's ``cohesion_loss``),
      the L2 distance (not squared) ``||M^f_p - mbar_i||`` averaged over the pixels of each mask,
      then averaged over the masks, so every mask counts equally whatever its area. It is the
      default because the published numbers were produced by that code (weight 0.1 there).
    - ``"mean_squared"``: the paper's ``L_s`` divided by the number of masked pixels
      (resolution-independent, big masks weigh more).

    The means are not detached (as in the release). Pixels with id ``-1`` are ignored.

    Args:
        feat: rendered instance-feature map. [H, W, C]
        mask_map: mask id per pixel, ``-1`` = no mask. [H, W] int64
        form: ``"mean_l2"`` or ``"mean_squared"``, see above.

    Returns:
        The loss, a 0-d tensor; a differentiable 0 when no pixel is masked.

    Example::

        loss = 0.1 * intra_mask_smoothing_loss(feat_map, mask_map)
    """
    _check_smoothing_form(form)
    return _smoothing_from_stats(feat, _mask_stats(feat, mask_map), form)


def _check_smoothing_form(form: str) -> None:
    if form not in ("mean_l2", "mean_squared"):
        raise ValueError(f"form must be 'mean_l2' or 'mean_squared', got {form!r}")


def _smoothing_from_stats(feat: Tensor, stats: _MaskStats, form: SmoothingForm) -> Tensor:
    if stats.rows.numel() == 0:
        return feat.sum() * 0.0
    num_slots = stats.slot_means.shape[0]
    # ||M^f_p - mbar_i||^2 for every pixel p (of mask i); the unmasked pixels' slot is dropped below
    squared = (stats.flat_feat - stats.slot_means.index_select(0, stats.slot)).square().sum(-1)  # [HW]
    if form == "mean_squared":
        per_slot = squared.new_zeros(num_slots).index_add_(0, stats.slot, squared)
        return per_slot.index_select(0, stats.rows).sum() / stats.counts.sum().to(squared.dtype)
    dist = _safe_norm(squared)  # [HW]
    per_slot = dist.new_zeros(num_slots).index_add_(0, stats.slot, dist)
    return (per_slot.index_select(0, stats.rows) / stats.counts.to(dist.dtype)).mean()


def inter_mask_contrastive_loss(
    means: Tensor,
    form: ContrastiveForm = "inverse_square_plus_one",
    eps: float = 1e-2,
    rank_weighted: bool = False,
) -> Tensor:
    """Inter-mask contrastive loss ``L_c``: mean features of different masks are pushed apart.

    ``L_c = 1 / (m (m + 1)) * sum_{i != j} g(||mbar_i - mbar_j||^2)`` with ``m`` masks and

    - ``"inverse_square_plus_one"`` (default): ``g(d^2) = 1 / (d^2 + 1)``, the official release's
      kernel (OpenGaussian's ``separation_loss``, epsilon = 1). It is the default because the
      published numbers were produced by that code, and because it is bounded (at most 1 per
      pair), so means that coincide at initialisation cannot blow the loss up.
    - ``"inverse_square"``: the paper's ``g(d^2) = 1 / d^2``, guarded as ``1 / max(d^2, eps)``
      so coinciding means give a finite value (and a zero gradient for that pair).

    Both use the paper's normalisation ``1 / (m (m + 1))``; the release divides by
    ``m (m - 1)`` instead, a constant factor for a given ``m`` that the caller's weight absorbs.

    With ``rank_weighted=True`` every pair is also multiplied by the release's rank-based weight:
    in each row i the off-diagonal kernels are ranked (ascending) and the r-th of them
    (r = 1..m-1) gets ``0.1 + 0.9 r / (m - 1)``, so the closest pairs weigh 1 and the farthest
    about 0.1. Weights are constants (no gradient through the ranking). The release's late
    "weights below 0.9 set to 0.1 after epoch 10" switch is not reproduced.

    Args:
        means: mean feature of each mask of a view, e.g. from :func:`mask_mean_features`. [M, C]
        form: ``"inverse_square_plus_one"`` or ``"inverse_square"``, see above.
        eps: the guard of ``"inverse_square"``; ignored by the default form.
        rank_weighted: apply the release's rank-based pair weights.

    Returns:
        The loss, a 0-d tensor; a differentiable 0 when fewer than two masks are given.

    Example::

        means, _, _ = mask_mean_features(feat_map, mask_map)
        loss = inter_mask_contrastive_loss(means)
    """
    if form not in ("inverse_square_plus_one", "inverse_square"):
        raise ValueError(f"form must be 'inverse_square_plus_one' or 'inverse_square', got {form!r}")
    if means.dim() != 2:
        raise ValueError(f"means must be [M, C], got shape {tuple(means.shape)}")
    if form == "inverse_square" and not eps > 0:
        raise ValueError(f"eps must be > 0 for the 'inverse_square' form, got {eps}")
    m = means.shape[0]
    if m < 2:
        return means.sum() * 0.0
    d2 = (means.unsqueeze(1) - means.unsqueeze(0)).square().sum(-1)  # [M, M] ||mbar_i - mbar_j||^2
    if form == "inverse_square":
        kernel = 1.0 / d2.clamp_min(eps)
    else:
        kernel = 1.0 / (d2 + 1.0)
    off_diagonal = ~torch.eye(m, dtype=torch.bool, device=means.device)
    kernel = torch.where(off_diagonal, kernel, torch.zeros_like(kernel))
    if rank_weighted:
        with torch.no_grad():
            # diagonal (0) ranks first in each row, the off-diagonal kernels (> 0) rank 1..m-1
            rank = kernel.argsort(dim=1).argsort(dim=1).to(kernel.dtype)
            weight = 0.1 + 0.9 * rank / (m - 1)
        kernel = kernel * weight
    return kernel.sum() / (m * (m + 1))  # 1 / (m (m + 1)) sum_{i != j}


def instance_stage_losses(
    feat: Tensor,
    mask_map: Tensor,
    smooth_form: SmoothingForm = "mean_l2",
    contrast_form: ContrastiveForm = "inverse_square_plus_one",
) -> Tuple[Tensor, Tensor]:
    """``(L_s, L_c)`` of one view from a single pass over its masked pixels.

    The same values and gradients as ``intra_mask_smoothing_loss(feat, mask_map, smooth_form)`` and
    ``inter_mask_contrastive_loss(mask_mean_features(feat, mask_map)[0], contrast_form)`` (the
    reference, compared in the tests), but the per-mask statistics (every pixel's slot, the scatter of
    the sums and counts) are computed once instead of twice: forward and backward take half the time of
    the two functions on the CPU at 960x540 (``bench.py instance_losses``).

    Example::

        ls, lc = instance_stage_losses(feat_map, mask_map)
        loss = 0.1 * ls + lc
    """
    _check_smoothing_form(smooth_form)
    stats = _mask_stats(feat, mask_map)
    return _smoothing_from_stats(feat, stats, smooth_form), inter_mask_contrastive_loss(stats.means, contrast_form)
