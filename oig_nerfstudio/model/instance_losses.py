"""Stage 1 losses: class-agnostic instance features learnt from SAM masks.

The paper's appendix "Contrastive Feature Learning" (docs/method.md) trains a 6-D feature
per Gaussian so that the rendered feature map ``M^f`` is constant inside every SAM mask and
different between masks:

- :func:`mask_mean_features` computes the per-mask mean feature ``mbar_i`` (the paper's
  ``B_i . M^f / sum B_i``) with one scatter, no loop over masks and no sort;
- :func:`intra_mask_smoothing_loss` is the intra-mask smoothing loss ``L_s``;
- :func:`inter_mask_contrastive_loss` is the inter-mask contrastive loss ``L_c``;
- :func:`instance_stage_losses` gives both from one pass over the masked pixels (what training uses).

Conventions: a rendered feature map is ``[H, W, C]`` float (C = 6 in the method; any C works),
a mask map is ``[H, W]`` int64 holding mask ids ``>= 0`` and ``-1`` where no mask covers the
pixel. Which ids are masks (``pixelless_ids``): ``"count"`` (default, the reference's
``get_SAM_mask_and_feat``, which one-hot encodes the ids 0..max of the view's map) makes every id
from 0 to the map's largest a mask, so an id that owns no pixel (a SAM mask painted over by
others, or lost to the resize) has the mean 0 and enters L_c's pairs and its m (m - 1), and L_s's
mean over masks with a 0; ``"skip"`` keeps only the ids that own a pixel. An optional ``valid`` map ``[H, W]``
bool restricts the pixels each mask *mean* averages (the reference's mask ∩ rendered alpha > 0.7;
a mask without a valid pixel gets the mean 0, as there); the smoothing distances still run over
every pixel of the mask. Every function is device-agnostic, vectorised and differentiable; the
loss weights are applied by the caller.

Example::

    valid = accumulation[..., 0] > 0.7
    means, counts, ids = mask_mean_features(feat_map, mask_map, valid)
    loss = 0.1 * intra_mask_smoothing_loss(feat_map, mask_map, valid=valid) + inter_mask_contrastive_loss(means)
"""

from __future__ import annotations

import functools
from typing import Dict, Literal, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

SmoothingForm = Literal["mean_l2", "mean_squared"]
PixellessIds = Literal["count", "skip"]
ContrastiveForm = Literal["inverse_square_plus_one", "inverse_square"]
ContrastiveNormalization = Literal["pairs", "paper"]

RANK_WEIGHT_MIN = 0.1
"""The rank weight of each row's farthest pair (the closest gets 1)."""
LATE_RANK_WEIGHT_CUT = 0.9
"""After the switch, rank weights below this drop to :data:`RANK_WEIGHT_MIN` (reference)."""


SCATTER_GROUPS_CUDA = 64
"""On CUDA, per-mask sums scatter into this many interleaved copies of the slots, added up afterwards: a view has
a few dozen masks over a million pixels, and the atomic additions of one plain scatter queue up on a few
addresses (most of the instance step's GPU time). The per-pixel gather of the means reads the same copies, so its
backward scatters as little into one address. On the CPU the scatter is sequential: one copy."""


class MaskLayout(NamedTuple):
    """What the losses need of one mask map beyond its pixels, computed once per map (:func:`mask_layout`; the
    model keeps it per training view, since a view's masks never change): the number of slots, their pixel
    counts and the masks. No per-pixel tensor is kept (a view's slots follow from its map in one pass), except
    for maps whose ids are far sparser than their pixels.

    Pixels are addressed by *slot*: a mask's slot is its (dense) id, and every unmasked pixel goes to one extra
    slot ``S`` whose sums are computed and thrown away, so nothing is gathered, sorted or compacted per pixel
    (on a GPU the sort of ``torch.unique`` and the sorted backward of boolean indexing were most of the losses'
    time)."""

    shape: Tuple[int, int]  # (H, W) of the map
    groups: int  # interleaved copies of the slots the sums scatter into (1: a plain scatter)
    num_slots: int  # S
    counts_all: Tensor  # [S + 1] int64 pixels per slot
    rows: Tensor  # [M] int64 slot of every mask
    ids: Tensor  # [M] int64 mask id of every mask, ascending
    pixelless_ids: str  # the rule that chose the masks
    dense_slot: Optional[Tensor] = None  # [HW] int64 slot per pixel, kept only for ids renumbered densely
    ids_from_minus_one: bool = False  # every id of the map in -1 .. S - 1 (then a pixel's slot is its id mod S + 1)
    constants: Optional[Dict] = None  # per-mask constants of the written-out losses, made at their first use


class MaskStats(NamedTuple):
    """Per-mask statistics shared by the losses (internal)."""

    means: Tensor  # [M, C] mean feature of every mask (over its valid pixels; 0 without any), ids ascending
    counts: Tensor  # [M] int64 pixels of every mask (all of them, valid or not; 0 for a pixel-less id)
    ids: Tensor  # [M] int64 mask id of every row, ascending
    flat_feat: Tensor  # [HW, C] the feature map, flattened
    slot: Tensor  # [HW] int64 slot of every pixel: its mask's dense id, S where no mask covers it
    spread: Tensor  # [HW] int64 the scatters' target: slot + (S + 1) * (pixel % groups)
    slot_means: Tensor  # [S + 1, C] mean feature per slot (0 for slots without valid pixels and for slot S)
    rows: Tensor  # [M] int64 slot of every row of ``means``
    layout: MaskLayout  # the map's layout


@functools.lru_cache(maxsize=4)
def _pixel_groups(num_pixels: int, groups: int, device: torch.device) -> Tensor:
    """``arange(num_pixels) % groups`` [HW] int64, made once per map size (shared by every view of that size; read
    only)."""
    return torch.arange(num_pixels, device=device) % groups


def pixel_slots(mask_map: Tensor, layout: MaskLayout) -> Tuple[Tensor, Tensor]:
    """Every pixel's slot [HW] and the scatters' target among the interleaved copies [HW] (int64), from the map
    and its layout: one or two elementwise passes (the training step's), no host sync."""
    num_slots = layout.num_slots
    if layout.dense_slot is not None:
        slot = layout.dense_slot
    elif layout.ids_from_minus_one:  # ids in -1 .. S - 1: -1 mod (S + 1) is S, the unmasked pixels' slot
        flat = mask_map.reshape(-1)
        slot = flat.remainder(num_slots + 1) if flat.dtype == torch.long else flat.long().remainder_(num_slots + 1)
    else:
        flat = mask_map.reshape(-1).long()
        slot = torch.where(flat >= 0, flat, num_slots)
    if layout.groups <= 1:
        return slot, slot
    return slot, torch.add(slot, _pixel_groups(slot.numel(), layout.groups, slot.device), alpha=num_slots + 1)


def scatter_sum(values: Tensor, spread: Tensor, layout: MaskLayout) -> Tensor:
    """Per-slot sums of per-pixel values: ``[HW, ...] -> [S + 1, ...]`` (differentiable), through the layout's
    interleaved copies of the slots (``spread`` from :func:`pixel_slots`: the same sums, fewer colliding atomic
    additions on a GPU)."""
    n = layout.num_slots + 1
    if layout.groups <= 1:
        return values.new_zeros((n,) + tuple(values.shape[1:])).index_add_(0, spread, values)
    out = values.new_zeros((n * layout.groups,) + tuple(values.shape[1:])).index_add_(0, spread, values)
    return out.view((layout.groups, n) + tuple(values.shape[1:])).sum(0)


def gather_slots(slot_values: Tensor, slot: Tensor, spread: Tensor, layout: MaskLayout) -> Tensor:
    """Every pixel's row of per-slot values: ``[S + 1, ...] -> [HW, ...]`` (differentiable). The gather reads the
    layout's interleaved copies of the slots (``spread``), so that its backward, a scatter of every pixel's
    gradient into the slots, has as few colliding atomic additions as :func:`scatter_sum`; the copies' gradients
    are added up by the tiling's backward. (Autograd's path; the written backward of :func:`instance_stage_losses`
    scatters nothing through its gathers, so it reads the plain slots.)"""
    if layout.groups <= 1:
        return slot_values.index_select(0, slot)
    tiled = slot_values.repeat((layout.groups,) + (1,) * (slot_values.dim() - 1))
    return tiled.index_select(0, spread)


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


def _check_valid(valid: Optional[Tensor], mask_map: Tensor) -> None:
    if valid is None:
        return
    if valid.dtype != torch.bool or valid.shape != mask_map.shape:
        raise ValueError(
            f"valid must be a bool map [H, W] = {tuple(mask_map.shape)} like the mask map (e.g. accumulation[..., 0] > "
            f"0.7), got {valid.dtype} of shape {tuple(valid.shape)}"
        )
    if valid.device != mask_map.device:
        raise ValueError(f"valid is on {valid.device} but the mask map is on {mask_map.device}")


def _check_pixelless_ids(pixelless_ids: str) -> None:
    if pixelless_ids not in ("count", "skip"):
        raise ValueError(f"pixelless_ids must be 'count' (every id 0..max is a mask, the reference) or 'skip' (only ids "
                         f"owning a pixel), got {pixelless_ids!r}")


def mask_layout(mask_map: Tensor, pixelless_ids: PixellessIds = "count", groups: Optional[int] = None) -> MaskLayout:
    """The slots of one mask map (:class:`MaskLayout`): what the losses need of it, whatever the features.
    Reads the largest and the smallest id back from the device (one host sync): compute it once per map.

    Args:
        mask_map: mask id per pixel, ``-1`` = no mask. [H, W] integer
        pixelless_ids: which ids are masks (module docstring).
        groups: interleaved copies of the slots for the scatters; default :data:`SCATTER_GROUPS_CUDA` on CUDA, 1 else.
    """
    if mask_map.dim() != 2 or mask_map.dtype.is_floating_point or mask_map.dtype == torch.bool:
        raise ValueError(f"mask map must be [H, W] integer mask ids (-1 = no mask), got {mask_map.dtype} of shape "
                         f"{tuple(mask_map.shape)}")
    _check_pixelless_ids(pixelless_ids)
    flat_mask = mask_map.reshape(-1).long()
    masked = flat_mask >= 0
    id_of_slot = None
    largest, smallest = torch.stack([flat_mask.max(), flat_mask.min()]).tolist() if flat_mask.numel() else (-1, -1)
    num_slots = int(largest) + 1  # (one host sync, for both ends)
    if num_slots > max(flat_mask.numel(), 1 << 16):
        if pixelless_ids == "count":
            raise ValueError(
                f"mask ids up to {num_slots - 1} in a map of {flat_mask.numel()} pixels: counting every id from 0 to the "
                "largest as a mask (the reference's rule) would make that many masks; number the masks densely, or "
                "pass pixelless_ids='skip' to count only the ids that own a pixel"
            )
        # ids far sparser than the pixels (e.g. 10**9): number the ids present densely first
        present_ids, inverse = torch.unique(torch.where(masked, flat_mask, -1), sorted=True, return_inverse=True)
        has_unmasked = int(present_ids[0] < 0)
        id_of_slot = present_ids[has_unmasked:]
        flat_mask = inverse - has_unmasked
        num_slots = id_of_slot.shape[0]
    num_slots = max(num_slots, 0)  # every id negative (e.g. only -1 or -2): no mask
    slot = torch.where(masked, flat_mask, num_slots)  # slot num_slots: the unmasked pixels
    counts_all = torch.zeros(num_slots + 1, dtype=torch.long, device=mask_map.device).index_add_(
        0, slot, torch.ones_like(slot))
    if pixelless_ids == "count":  # every id 0..max is a mask, with or without pixels (the reference's one-hot)
        rows = torch.arange(num_slots, device=mask_map.device)
    else:
        rows = torch.nonzero(counts_all[:num_slots] > 0).squeeze(1)  # (one host sync, M rows)
    ids = rows if id_of_slot is None else id_of_slot[rows]
    if groups is None:
        groups = SCATTER_GROUPS_CUDA if mask_map.is_cuda else 1
    return MaskLayout(tuple(mask_map.shape), max(1, int(groups)), num_slots, counts_all, rows, ids, pixelless_ids,
                      slot if id_of_slot is not None else None, ids_from_minus_one=int(smallest) >= -1, constants={})


def _checked_layout(feat: Tensor, mask_map: Tensor, valid: Optional[Tensor], pixelless_ids: str,
                    layout: Optional[MaskLayout]) -> MaskLayout:
    """Checks the maps, and the caller's layout against them (made from the map when None)."""
    _check_feature_and_mask_maps(feat, mask_map)
    _check_valid(valid, mask_map)
    if layout is None:
        return mask_layout(mask_map, pixelless_ids)
    if layout.pixelless_ids != pixelless_ids:
        raise ValueError(f"the mask layout counts pixel-less ids as {layout.pixelless_ids!r}, not {pixelless_ids!r}")
    if layout.shape != tuple(mask_map.shape) or layout.counts_all.device != feat.device:
        raise ValueError(f"the mask layout was made for a {layout.shape} map on {layout.counts_all.device}, not this "
                         f"{tuple(mask_map.shape)} one on {feat.device}: make it from this map (mask_layout)")
    return layout


def mask_stats(feat: Tensor, mask_map: Tensor, valid: Optional[Tensor] = None,
               pixelless_ids: PixellessIds = "count", layout: Optional[MaskLayout] = None) -> MaskStats:
    """The per-mask statistics (:class:`MaskStats`) of one view; ``pixelless_ids`` says which ids are masks
    (module docstring). ``layout``: the map's :func:`mask_layout`, when the caller keeps it (then no host sync)."""
    layout = _checked_layout(feat, mask_map, valid, pixelless_ids, layout)
    channels = feat.shape[-1]
    flat_feat = feat.reshape(-1, channels)
    num_slots = layout.num_slots
    slot, spread = pixel_slots(mask_map, layout)
    if valid is None:
        sums = scatter_sum(flat_feat, spread, layout)
        mean_counts = layout.counts_all
    else:  # the mean runs over the mask's valid pixels only (the reference's mask ∩ alpha > 0.7)
        flat_valid = valid.reshape(-1).to(flat_feat.dtype)
        sums = scatter_sum(flat_feat * flat_valid.unsqueeze(-1), spread, layout)
        mean_counts = scatter_sum(flat_valid, spread, layout)  # whole numbers, exact in floating point
    # mbar_i = (B_i . V . M^f) / max(sum(B_i . V), 1): slots without (valid) pixels get 0, as the
    # reference's clamp(min=1) gives; the unmasked pixels' slot gets 0
    means_all = sums[:num_slots] / mean_counts[:num_slots].clamp_min(1).unsqueeze(-1).to(sums.dtype)
    slot_means = torch.cat([means_all, means_all.new_zeros(1, channels)])
    rows = layout.rows
    return MaskStats(slot_means.index_select(0, rows), layout.counts_all.index_select(0, rows), layout.ids, flat_feat,
                     slot, spread, slot_means, rows, layout)


def mask_mean_features(feat: Tensor, mask_map: Tensor, valid: Optional[Tensor] = None,
                       pixelless_ids: PixellessIds = "count") -> Tuple[Tensor, Tensor, Tensor]:
    """Mean rendered feature inside every mask of a view (the paper's ``mbar_i``).

    Args:
        feat: rendered instance-feature map. [H, W, C]
        mask_map: mask id per pixel, ``-1`` = no mask; ids may have gaps. [H, W] int64
        valid: optional bool map [H, W]: each mean averages only the mask's valid pixels
            (0 for a mask without any), as the reference's ``mask_feature_mean(..., image_mask)``.
        pixelless_ids: ``"count"``: every id 0..max is a mask (the reference; an id without pixels
            has the mean 0 and the count 0); ``"skip"``: only the ids that own a pixel.

    Returns:
        ``(means, counts, ids)``: the mean feature of each of the M masks [M, C] (differentiable
        w.r.t. ``feat``), their pixel counts [M] int64 (all pixels, valid or not), and their ids in
        ascending order [M] int64. M = 0 when no pixel is masked.

    Example::

        >>> feat = torch.tensor([[[0.0], [2.0]], [[4.0], [9.0]]])   # [2, 2, 1]
        >>> masks = torch.tensor([[2, 2], [2, -1]])
        >>> mask_mean_features(feat, masks)
        (tensor([[0.], [0.], [2.]]), tensor([0, 0, 3]), tensor([0, 1, 2]))
        >>> mask_mean_features(feat, masks, pixelless_ids="skip")
        (tensor([[2.]]), tensor([3]), tensor([2]))
    """
    stats = mask_stats(feat, mask_map, valid, pixelless_ids)
    return stats.means, stats.counts, stats.ids


def _safe_norm(squared: Tensor) -> Tensor:
    """sqrt with a zero (not NaN) gradient where its argument is exactly 0."""
    positive = squared > 0
    root = torch.where(positive, squared, torch.ones_like(squared)).sqrt()
    return torch.where(positive, root, torch.zeros_like(squared))


def intra_mask_smoothing_loss(
    feat: Tensor, mask_map: Tensor, form: SmoothingForm = "mean_l2", valid: Optional[Tensor] = None,
    pixelless_ids: PixellessIds = "count",
) -> Tensor:
    """Intra-mask smoothing loss ``L_s``: pixels of a mask are pulled to the mask's mean feature.

    The paper writes ``L_s = sum_i sum_{p in B_i} ||M^f_p - mbar_i||^2`` (a sum, so it grows with
    the resolution). Two normalised forms are offered:

    - ``"mean_l2"`` (default): the official release's form (OpenGaussian's ``cohesion_loss``),
      the L2 distance (not squared) ``||M^f_p - mbar_i||`` averaged over the pixels of each mask,
      then averaged over the masks, so every mask counts equally whatever its area (an id without
      pixels counts with a 0 under ``pixelless_ids="count"``, as the reference's pixel count clamped
      to 1). It is the default because the published numbers were produced by that code (weight 0.1 there).
    - ``"mean_squared"``: the paper's ``L_s`` divided by the number of masked pixels
      (resolution-independent, big masks weigh more).

    The means are not detached (as in the release). Pixels with id ``-1`` are ignored. With
    ``valid``, each mask's mean averages only its valid pixels (the reference: rendered alpha > 0.7),
    while the distances to it still run over, and are averaged over, all the mask's pixels.

    Args:
        feat: rendered instance-feature map. [H, W, C]
        mask_map: mask id per pixel, ``-1`` = no mask. [H, W] int64
        form: ``"mean_l2"`` or ``"mean_squared"``, see above.
        valid: optional bool map [H, W] of the pixels the means average.
        pixelless_ids: which ids are masks (module docstring).

    Returns:
        The loss, a 0-d tensor; a differentiable 0 when no pixel is masked.

    Example::

        loss = 0.1 * intra_mask_smoothing_loss(feat_map, mask_map)
    """
    _check_smoothing_form(form)
    return _smoothing_from_stats(feat, mask_stats(feat, mask_map, valid, pixelless_ids), form)


def _check_smoothing_form(form: str) -> None:
    if form not in ("mean_l2", "mean_squared"):
        raise ValueError(f"form must be 'mean_l2' or 'mean_squared', got {form!r}")


def _smoothing_from_stats(feat: Tensor, stats: MaskStats, form: SmoothingForm) -> Tensor:
    if stats.rows.numel() == 0:
        return feat.sum() * 0.0
    # ||M^f_p - mbar_i||^2 for every pixel p (of mask i); the unmasked pixels' slot is dropped below
    mean_of_pixel = gather_slots(stats.slot_means, stats.slot, stats.spread, stats.layout)  # [HW, C]
    squared = (stats.flat_feat - mean_of_pixel).square().sum(-1)  # [HW]
    if form == "mean_squared":
        per_slot = scatter_sum(squared, stats.spread, stats.layout)
        return per_slot.index_select(0, stats.rows).sum() / stats.counts.sum().to(squared.dtype)
    dist = _safe_norm(squared)  # [HW]
    per_slot = scatter_sum(dist, stats.spread, stats.layout)
    # per mask: distances summed over its pixels / its pixel count clamped to 1 (a pixel-less id: 0)
    return (per_slot.index_select(0, stats.rows) / stats.counts.clamp_min(1).to(dist.dtype)).mean()


def rank_weights(kernel: Tensor, late: bool = False) -> Tensor:
    """The reference's rank-based pair weights (OpenGaussian's ``separation_loss``), no gradient.

    In each row i the kernels are ranked ascending (``argsort().argsort()``, ties by column): the
    diagonal (0) ranks 0 and the off-diagonal kernels rank r = 1..m-1, the weight being
    ``0.1 + 0.9 r / (m - 1)``: the row's closest mask (largest kernel) weighs 1, its farthest
    ``0.1 + 0.9 / (m - 1)``. ``late`` (the reference's steps after the switch): weights below 0.9
    become 0.1. Computed in float32 with the reference's expression, so the 0.9 cut falls the same way.

    Args:
        kernel: [m, m] pair kernels with a zero diagonal, every off-diagonal one > 0.

    Returns:
        [m, m] weights in ``kernel``'s dtype.
    """
    m = kernel.shape[0]
    with torch.no_grad():
        order = kernel.argsort(dim=1, stable=True)
        # the rank of every entry in its row: the inverse permutation of the order, which is what a second stable
        # argsort gives (a permutation has no ties), written as one scatter
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(m, device=kernel.device).expand(m, m)).float()
        weight = (rank / (m - 1)) * (1.0 - RANK_WEIGHT_MIN) + RANK_WEIGHT_MIN
        if late:
            weight = torch.where(weight < LATE_RANK_WEIGHT_CUT, torch.full_like(weight, RANK_WEIGHT_MIN), weight)
    return weight.to(kernel.dtype)


def _check_contrastive_options(form: str, eps: float, rank_weighted: bool, late_rank_weights: bool,
                               normalization: str) -> None:
    if form not in ("inverse_square_plus_one", "inverse_square"):
        raise ValueError(f"form must be 'inverse_square_plus_one' or 'inverse_square', got {form!r}")
    if normalization not in ("pairs", "paper"):
        raise ValueError(f"normalization must be 'pairs' (m(m-1)) or 'paper' (m(m+1)), got {normalization!r}")
    if late_rank_weights and not rank_weighted:
        raise ValueError("late_rank_weights changes the rank weights: it needs rank_weighted=True")
    if form == "inverse_square" and not eps > 0:
        raise ValueError(f"eps must be > 0 for the 'inverse_square' form, got {eps}")


def _check_contrastive_args(means: Tensor, form: str, eps: float, rank_weighted: bool, late_rank_weights: bool,
                            normalization: str) -> None:
    _check_contrastive_options(form, eps, rank_weighted, late_rank_weights, normalization)
    if means.dim() != 2:
        raise ValueError(f"means must be [M, C], got shape {tuple(means.shape)}")


def inter_mask_contrastive_loss(
    means: Tensor,
    form: ContrastiveForm = "inverse_square_plus_one",
    eps: float = 1e-2,
    rank_weighted: bool = True,
    late_rank_weights: bool = False,
    normalization: ContrastiveNormalization = "pairs",
) -> Tensor:
    """Inter-mask contrastive loss ``L_c``: mean features of different masks are pushed apart.

    ``L_c = 1 / Z * sum_{i != j} w_ij g(||mbar_i - mbar_j||^2)`` with ``m`` masks and

    - ``"inverse_square_plus_one"`` (default): ``g(d^2) = 1 / (d^2 + 1)``, the official release's
      kernel (OpenGaussian's ``separation_loss``, epsilon = 1). It is the default because the
      published numbers were produced by that code, and because it is bounded (at most 1 per
      pair), so means that coincide at initialisation cannot blow the loss up.
    - ``"inverse_square"``: the paper's ``g(d^2) = 1 / d^2``, guarded as ``1 / max(d^2, eps)``
      so coinciding means give a finite value (and a zero gradient for that pair).

    ``Z`` is ``m (m - 1)``, the number of ordered pairs (``normalization="pairs"``, the release,
    default), or the paper's ``m (m + 1)`` (``"paper"``).

    ``w_ij`` (``rank_weighted=True``, the release, default) are :func:`rank_weights`: within each
    row i the pairs are ranked by their kernel, 0.1 for the farthest mask to 1 for the closest;
    with ``late_rank_weights`` (the release from 5k steps into the instance stage on) every weight
    below 0.9 drops to 0.1, so each mask is pushed mostly from its nearest neighbours. Weights are
    constants (no gradient through the ranking). ``rank_weighted=False``: every ``w_ij = 1``.

    Args:
        means: mean feature of each mask of a view, e.g. from :func:`mask_mean_features`. [M, C]
        form: ``"inverse_square_plus_one"`` or ``"inverse_square"``, see above.
        eps: the guard of ``"inverse_square"``; ignored by the default form.
        rank_weighted: apply the release's rank-based pair weights.
        late_rank_weights: the release's late weights (below 0.9 -> 0.1); needs ``rank_weighted``.
        normalization: ``"pairs"`` (m (m - 1)) or ``"paper"`` (m (m + 1)).

    Returns:
        The loss, a 0-d tensor; a differentiable 0 when fewer than two masks are given.

    Example::

        means, _, _ = mask_mean_features(feat_map, mask_map, accumulation[..., 0] > 0.7)
        loss = inter_mask_contrastive_loss(means, late_rank_weights=step - instance_start >= 5000)
    """
    _check_contrastive_args(means, form, eps, rank_weighted, late_rank_weights, normalization)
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
        kernel = kernel * rank_weights(kernel, late=late_rank_weights)
    pairs = m * (m - 1) if normalization == "pairs" else m * (m + 1)
    return kernel.sum() / pairs


def contrastive_loss_and_gradient(
    means: Tensor,
    form: ContrastiveForm = "inverse_square_plus_one",
    eps: float = 1e-2,
    rank_weighted: bool = True,
    late_rank_weights: bool = False,
    normalization: ContrastiveNormalization = "pairs",
) -> Tuple[Tensor, Tensor]:
    """:func:`inter_mask_contrastive_loss` and its gradient w.r.t. ``means`` [M, C], in closed form (no autograd
    graph: what the fused instance losses use). With ``d2_ij = ||mbar_i - mbar_j||^2`` and ``Z`` the pair count,
    ``dL/dd2_ij = w_ij g'(d2_ij) / Z`` (``g' = -1 / (d2 + 1)^2``, or ``-1 / d2^2`` where ``d2 > eps`` and 0 where the
    guard holds it), and ``dL/dmbar_i = 2 sum_j (dL/dd2_ij + dL/dd2_ji) (mbar_i - mbar_j)``; the rank weights are
    constants, as in the autograd form."""
    _check_contrastive_args(means, form, eps, rank_weighted, late_rank_weights, normalization)
    return _contrastive_closed_form(means, form, eps, rank_weighted, late_rank_weights, normalization)


def _contrastive_closed_form(means: Tensor, form: str, eps: float, rank_weighted: bool, late_rank_weights: bool,
                             normalization: str) -> Tuple[Tensor, Tensor]:
    """:func:`contrastive_loss_and_gradient` with its arguments already checked (the fused losses check once)."""
    m = means.shape[0]
    if m < 2:
        return means.new_zeros(()), torch.zeros_like(means)
    diff = means.unsqueeze(1) - means.unsqueeze(0)  # [M, M, C] mbar_i - mbar_j
    d2 = diff.square().sum(-1)
    if form == "inverse_square":
        guarded = d2.clamp_min(eps)
        kernel = 1.0 / guarded
        slope = torch.where(d2 >= eps, -kernel.square(), torch.zeros_like(d2))
    else:
        kernel = 1.0 / (d2 + 1.0)
        slope = -kernel.square()
    kernel.fill_diagonal_(0.0)  # no pair of a mask with itself (both are fresh tensors: nothing else reads them)
    slope.fill_diagonal_(0.0)
    if rank_weighted:
        weight = rank_weights(kernel, late=late_rank_weights)
        kernel, slope = kernel * weight, slope * weight
    pairs = m * (m - 1) if normalization == "pairs" else m * (m + 1)
    coef = (slope + slope.T) * (2.0 / pairs)  # [M, M] dL/dd2_ij + dL/dd2_ji, times 2
    return kernel.sum() / pairs, (coef.unsqueeze(-1) * diff).sum(1)


def _mask_constants(layout: MaskLayout, dtype: torch.dtype, smooth_form: str) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    """What the written-out losses need of a layout whatever the features, made once per layout, dtype and form
    (read only): the masks' pixel counts clamped to 1 [M], L_s's weight per slot [S + 1] (d L_s / d of a pixel's
    term; 0 for slot S) and, for ``mean_squared``, its total pixel count."""
    key = (dtype, smooth_form)
    hit = layout.constants.get(key) if layout.constants is not None else None
    if hit is None:
        rows = layout.rows
        counts = layout.counts_all.index_select(0, rows).clamp_min(1).to(dtype)  # [M]
        slot_weight = torch.zeros(layout.num_slots + 1, dtype=dtype, device=rows.device)
        total = None
        if smooth_form == "mean_squared":
            total = layout.counts_all.index_select(0, rows).sum().to(dtype)
            slot_weight.index_fill_(0, rows, 1.0).div_(total)
        else:
            slot_weight.index_copy_(0, rows, 1.0 / (counts * rows.numel()))
        hit = (counts, slot_weight, total)
        if layout.constants is not None:
            layout.constants[key] = hit
    return hit


class _FusedInstanceLosses(torch.autograd.Function):
    """``(L_s, L_c)`` with a hand-written backward (:func:`instance_stage_losses`): the forward runs without an
    autograd graph and the backward is a few passes over the pixels, where autograd would replay every
    elementwise step of the forward (each a kernel launch and an autograd node: host time the GPU waits for)."""

    @staticmethod
    def forward(ctx, flat_feat: Tensor, flat_valid: Optional[Tensor], mask_map: Tensor, layout: MaskLayout,
                smooth_form: str, contrast_args: Tuple) -> Tuple[Tensor, Tensor]:
        num_slots, channels = layout.num_slots, flat_feat.shape[-1]
        slot, spread = pixel_slots(mask_map, layout)
        if flat_valid is None:
            sums = scatter_sum(flat_feat, spread, layout)
            mean_counts = layout.counts_all
        else:
            sums = scatter_sum(flat_feat * flat_valid.unsqueeze(-1), spread, layout)
            mean_counts = scatter_sum(flat_valid, spread, layout)
        denom = mean_counts[:num_slots].clamp_min(1).to(sums.dtype)  # [S]
        slot_means = torch.cat([sums[:num_slots] / denom.unsqueeze(-1), sums.new_zeros(1, channels)])  # [S + 1, C]
        rows = layout.rows
        counts, slot_weight, total = _mask_constants(layout, flat_feat.dtype, smooth_form)
        # the gathers read the plain slots: nothing scatters back through them here (the backward is written out),
        # so the interleaved copies gather_slots reads for autograd's scatter would only cost a tiling each
        diff = flat_feat - slot_means.index_select(0, slot)  # [HW, C] M^f_p - mbar_i
        squared = diff.square().sum(-1)  # [HW]
        if smooth_form == "mean_squared":
            per_slot = scatter_sum(squared, spread, layout)
            ls = per_slot.index_select(0, rows).sum() / total
            pixel_scale = 2.0 * slot_weight.index_select(0, slot)  # d ||x||^2 / dx = 2 x
        else:
            dist = squared.sqrt()  # no autograd here: sqrt's infinite slope at 0 never enters
            per_slot = scatter_sum(dist, spread, layout)
            ls = (per_slot.index_select(0, rows) / counts).mean()
            # d ||x|| / dx = x / ||x||; where x = 0 the pixel's diff is 0, so any finite scale gives _safe_norm's
            # zero gradient
            inverse = torch.where(dist > 0, dist, 1.0).reciprocal_()
            pixel_scale = slot_weight.index_select(0, slot).mul_(inverse)
        lc, mean_grad = _contrastive_closed_form(slot_means.index_select(0, rows), *contrast_args)
        ctx.save_for_backward(diff, pixel_scale, mean_grad, denom, flat_valid)
        ctx.layout, ctx.slot, ctx.spread = layout, slot, spread
        return ls, lc

    @staticmethod
    def backward(ctx, grad_ls: Tensor, grad_lc: Tensor):
        diff, pixel_scale, mean_grad, denom, flat_valid = ctx.saved_tensors
        layout, slot, spread = ctx.layout, ctx.slot, ctx.spread
        num_slots = layout.num_slots
        direct = diff * (pixel_scale * grad_ls).unsqueeze(-1)  # dL/dM^f_p through the pixel's own term
        # dL/dmbar_i: -(the pixels' terms summed over the mask) + L_c's gradient
        grad_means = scatter_sum(direct, spread, layout).neg_()
        grad_means.index_add_(0, layout.rows, mean_grad * grad_lc)
        # mbar_i = sums_i / denom_i: each (valid) pixel of the mask receives dL/dmbar_i / denom_i
        per_slot = torch.cat([grad_means[:num_slots] / denom.unsqueeze(-1), grad_means.new_zeros(1, diff.shape[-1])])
        through_mean = per_slot.index_select(0, slot)
        if flat_valid is not None:
            through_mean = through_mean * flat_valid.unsqueeze(-1)
        return direct + through_mean, None, None, None, None, None


def instance_stage_losses(
    feat: Tensor,
    mask_map: Tensor,
    smooth_form: SmoothingForm = "mean_l2",
    contrast_form: ContrastiveForm = "inverse_square_plus_one",
    valid: Optional[Tensor] = None,
    rank_weighted: bool = True,
    late_rank_weights: bool = False,
    contrast_normalization: ContrastiveNormalization = "pairs",
    pixelless_ids: PixellessIds = "count",
    layout: Optional[MaskLayout] = None,
    backward: Literal["written", "autograd"] = "written",
) -> Tuple[Tensor, Tensor]:
    """``(L_s, L_c)`` of one view from a single pass over its masked pixels, with a hand-written backward.

    The same values and gradients as ``intra_mask_smoothing_loss(feat, mask_map, smooth_form, valid)``
    and ``inter_mask_contrastive_loss(mask_mean_features(feat, mask_map, valid)[0], contrast_form,
    rank_weighted=..., late_rank_weights=..., normalization=...)`` (the reference, compared in the
    tests), but the per-mask statistics (every pixel's slot, the scatter of the sums and counts) are
    computed once instead of twice, and the gradient is written out (:class:`_FusedInstanceLosses`): one autograd
    node in place of the few dozen autograd would record and replay, host time that counts where the step waits on
    the host. Both losses are differentiable w.r.t. ``feat`` only (no double backward).

    Args:
        valid: optional bool map [H, W] of the pixels the mask means average (training passes the
            reference's rendered alpha > 0.7).
        rank_weighted, late_rank_weights, contrast_normalization: see :func:`inter_mask_contrastive_loss`.
        pixelless_ids: ``"count"``: every id 0..max of the map is a mask (the reference: an id without
            pixels has the mean 0, enters L_c's pairs and m (m - 1), and L_s's mean with a 0); ``"skip"``.
        layout: the mask map's :func:`mask_layout` (made with the same ``pixelless_ids``), kept by the caller.
        backward: ``"written"`` (the hand-written one) or ``"autograd"``: the same pass with its backward left to
            autograd (the baseline of ``benchmarks/bench.py instance_losses``; the same values and gradients).

    Example::

        ls, lc = instance_stage_losses(feat_map, mask_map, valid=accumulation[..., 0] > 0.7)
        loss = 0.1 * ls + lc
    """
    _check_smoothing_form(smooth_form)
    _check_pixelless_ids(pixelless_ids)
    contrast_args = (contrast_form, 1e-2, rank_weighted, late_rank_weights, contrast_normalization)
    _check_contrastive_options(*contrast_args)  # no tensor made for it: this runs at every training step
    if backward == "autograd":
        stats = mask_stats(feat, mask_map, valid, pixelless_ids, layout)
        lc = inter_mask_contrastive_loss(stats.means, contrast_form, rank_weighted=rank_weighted,
                                         late_rank_weights=late_rank_weights, normalization=contrast_normalization)
        return _smoothing_from_stats(feat, stats, smooth_form), lc
    if backward != "written":
        raise ValueError(f"backward must be 'written' or 'autograd', got {backward!r}")
    layout = _checked_layout(feat, mask_map, valid, pixelless_ids, layout)
    if layout.rows.numel() == 0:  # no mask: two differentiable zeros
        zero = feat.sum() * 0.0
        return zero, zero.clone()
    flat_valid = None if valid is None else valid.reshape(-1).to(feat.dtype)
    return _FusedInstanceLosses.apply(feat.reshape(-1, feat.shape[-1]), flat_valid, mask_map, layout, smooth_form,
                                      contrast_args)
