"""Mask non-maximum suppression of SAM masks, LangSplat style (docs/method.md, "Preprocessing").

LangSplat cleans every level of SAM masks with ``masks_update`` -> ``mask_nms`` (its
``preprocess.py``), called with ``iou_thr=0.8, score_thr=0.7, inner_thr=0.5``. Its semantics,
reproduced exactly here (the masks are first sorted by score = stability x predicted IoU,
descending; "higher" below means earlier in that order):

- **IoU rule.** Mask j is dropped when its IoU with *any* higher-scoring mask is > ``iou_thr``.
  LangSplat takes the column maximum of the upper-triangular IoU matrix, so a higher-scoring mask
  suppresses even when it was itself suppressed ("fast NMS", not greedy NMS).
- **Score rule.** Mask j is dropped when its score is <= ``score_thr`` (kept iff ``score > thr``).
- **Containment rules.** For a pair (i, j), i higher, with ``r_i = |i & j| / |i|`` and
  ``r_j = |i & j| / |j|``:

  * if ``r_i < 0.5`` and ``r_j >= 0.85`` (the lower mask j lies inside the bigger higher mask i),
    ``inner[i, j] = 1 - r_j * r_i``;
  * if ``r_i >= 0.85`` and ``r_j < 0.5`` (the higher mask i lies inside the bigger lower mask j),
    ``inner[j, i] = 1 - r_j * r_i``.

  Two column maxima are taken: ``inner_u`` over ``triu(inner, 1)`` (drops the lower mask of the
  first case) and ``inner_l`` over ``tril(inner, 1)`` (drops the higher mask of the second case;
  LangSplat's ``diagonal=1`` also admits the first superdiagonal, which is reproduced). A mask is
  dropped by either rule when that maximum is > ``1 - inner_thr``. Since ``r < 0.5`` forces
  ``1 - r_i * r_j > 0.5``, with ``inner_thr = 0.5`` every contained pair suppresses.
- **Fallback.** For the score rule and for each containment rule separately: if that rule keeps
  no mask at all, the 3 best-scoring masks (fewer if there are fewer) are let through by it.
  (LangSplat's own fallback indexes a 1-D tensor with two indices and would raise; its evident
  intent is implemented.) The IoU rule needs none: the best mask always passes it.
- A mask is kept iff it passes all four rules. The result lists the kept masks' indices in
  descending score order (stable sort: equal scores keep their input order).

Degenerate inputs, where LangSplat would divide by zero: ``|i & j| / |i|`` is 0 for an empty mask
i and an IoU with an empty union is 0, so empty masks never suppress or get suppressed by overlap.

:func:`mask_nms` is the vectorised version (intersections of all pairs from one matrix product of
the flattened masks, on the masks' device, pixel chunks bounding memory; the rules as whole-matrix
operations, no Python loop over pairs). :func:`mask_nms_reference` is the slow pairwise double
loop, the test reference for :func:`mask_nms`; both give bit-identical decisions (same float32
arithmetic for every ratio).
"""

from __future__ import annotations

from typing import List, Sequence

import numpy as np
import torch
from torch import Tensor

CONTAIN_LOW = 0.5
"""LangSplat's constant: a mask with less than this share of its area in the pair's intersection
is the *containing* mask of the pair."""
CONTAIN_HIGH = 0.85
"""LangSplat's constant: a mask with at least this share of its area in the intersection is the
*contained* mask of the pair."""
FALLBACK_TOP_K = 3
"""When one rule keeps no mask at all, this many best-scoring masks pass that rule."""

# Pixels per chunk of the intersection matrix product. A float32 sum of 0/1 products is exact
# below 2**24, so every chunk's partial counts are exact and they are accumulated in int64.
_MAX_PIXEL_CHUNK = 1 << 22
_CHUNK_BYTES = 1 << 28  # float32 working copy of one chunk of all masks: at most 256 MiB


def _check_inputs(masks: Tensor, scores: Tensor) -> None:
    if not isinstance(masks, Tensor) or not isinstance(scores, Tensor):
        raise TypeError("masks and scores must be torch tensors")
    if masks.dim() != 3:
        raise ValueError(f"masks must be [N, H, W], got shape {tuple(masks.shape)}")
    if scores.dim() != 1 or scores.shape[0] != masks.shape[0]:
        raise ValueError(
            f"scores must be [N] with N = {masks.shape[0]} (one per mask), got shape {tuple(scores.shape)}"
        )


def _sorted_order(scores: Tensor) -> Tensor:
    """Indices sorting ``scores`` descending; ties keep their input order."""
    return torch.sort(scores.float(), descending=True, stable=True).indices


def pairwise_intersections(masks: Tensor) -> Tensor:
    """Pixel counts of every pairwise intersection, exact.

    Args:
        masks: [N, H, W] bool (any dtype; nonzero = inside).

    Returns:
        [N, N] int64, entry (i, j) = |masks[i] & masks[j]| (the diagonal holds the areas).
    """
    n = masks.shape[0]
    flat = masks.flatten(1)
    if flat.dtype != torch.bool:
        flat = flat != 0
    total = torch.zeros((n, n), dtype=torch.int64, device=masks.device)
    step = max(1024, min(_MAX_PIXEL_CHUNK, _CHUNK_BYTES // (4 * max(n, 1))))
    for start in range(0, flat.shape[1], step):
        chunk = flat[:, start : start + step].float()
        # 0/1 inputs and chunk sums < 2**24: exact in float32 (and in TF32 on CUDA).
        total += torch.round(chunk @ chunk.T).to(torch.int64)
    return total


def mask_nms(
    masks: Tensor,
    scores: Tensor,
    iou_thr: float = 0.8,
    score_thr: float = 0.7,
    inner_thr: float = 0.5,
) -> Tensor:
    """LangSplat's mask NMS, vectorised (see the module docstring for the exact rules).

    Args:
        masks: [N, H, W] bool masks, on any device (the work runs there).
        scores: [N] float, stability score x predicted IoU of each mask.
        iou_thr: drop a mask whose IoU with a higher-scoring mask is > this.
        score_thr: drop a mask whose score is <= this.
        inner_thr: drop a mask in a containment pair when ``1 - r_i r_j > 1 - inner_thr``.

    Returns:
        [K] int64 indices into ``masks`` of the kept masks, best score first, on ``masks.device``.

    Example:
        >>> keep = mask_nms(masks, stability * pred_iou)  # LangSplat's defaults
        >>> masks = masks[keep.sort().values]  # kept masks in their original order, as LangSplat
    """
    _check_inputs(masks, scores)
    device = masks.device
    n = masks.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    scores = scores.to(device)
    order = _sorted_order(scores)
    s = scores.float()[order]
    inter_i = pairwise_intersections(masks[order])
    area_i = torch.diagonal(inter_i)
    inter = inter_i.float()
    area = area_i.float()
    zero = torch.zeros((), dtype=torch.float32, device=device)

    union_i = area_i[:, None] + area_i[None, :] - inter_i
    iou = torch.where(union_i > 0, inter / union_i.clamp_min(1).float(), zero)
    # R[a, b] = |a & b| / |a| (row's share), C[a, b] = |a & b| / |b| (column's share).
    row_share = torch.where(area_i[:, None] > 0, inter / area.clamp_min(1)[:, None], zero)
    col_share = torch.where(area_i[None, :] > 0, inter / area.clamp_min(1)[None, :], zero)
    value = 1 - col_share * row_share
    # Entry [a, b], a < b: case 1 of pair (a, b); a > b: case 2 of pair (b, a). Both read
    # "row mask contains column mask": row share < 0.5, column share >= 0.85.
    offdiag = ~torch.eye(n, dtype=torch.bool, device=device)
    contains = offdiag & (row_share < CONTAIN_LOW) & (col_share >= CONTAIN_HIGH)
    inner = torch.where(contains, value, zero)

    iou_max = torch.triu(iou, diagonal=1).max(dim=0).values
    inner_u = torch.triu(inner, diagonal=1).max(dim=0).values
    inner_l = torch.tril(inner, diagonal=1).max(dim=0).values  # LangSplat: diagonal=1

    def f32(x: float) -> Tensor:  # thresholds compared in float32, as in the reference
        return torch.tensor(float(np.float32(x)), dtype=torch.float32, device=device)

    keep = iou_max <= f32(iou_thr)
    keep_conf = s > f32(score_thr)
    keep_u = inner_u <= f32(1 - inner_thr)
    keep_l = inner_l <= f32(1 - inner_thr)
    top = min(FALLBACK_TOP_K, n)
    for rule in (keep_conf, keep_u, keep_l):
        if not bool(rule.any()):
            rule[:top] = True
    keep = keep & keep_conf & keep_u & keep_l
    return order[keep]


def mask_nms_reference(
    masks: Tensor,
    scores: Tensor,
    iou_thr: float = 0.8,
    score_thr: float = 0.7,
    inner_thr: float = 0.5,
) -> Tensor:
    """Slow pairwise reference of :func:`mask_nms` (same arguments, same result).

    Mirrors LangSplat's ``mask_nms`` line by line: a Python double loop over the score-sorted
    pairs fills the IoU and containment matrices from per-pair pixel counts, then every column
    maximum and rule is evaluated by explicit loops. Ratios are computed in float32 (as LangSplat's
    float tensors), so the decisions match :func:`mask_nms` bit for bit.

    Args:
        masks: [N, H, W] bool masks.
        scores: [N] float scores.
        iou_thr, score_thr, inner_thr: as in :func:`mask_nms`.

    Returns:
        [K] int64 indices of the kept masks, best score first (CPU tensor).
    """
    _check_inputs(masks, scores)
    f32 = np.float32
    n = masks.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.int64)
    order = _sorted_order(scores.cpu()).tolist()
    s = [f32(scores[k].item()) for k in order]
    m = [masks[k].cpu().numpy().astype(bool) for k in order]
    area = [int(x.sum()) for x in m]

    def ratio(num: int, den: int) -> np.float32:
        return f32(num) / f32(den) if den > 0 else f32(0.0)

    iou = [[f32(0.0)] * n for _ in range(n)]
    inner = [[f32(0.0)] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            intersection = int(np.logical_and(m[i], m[j]).sum())
            union = int(np.logical_or(m[i], m[j]).sum())
            iou[i][j] = ratio(intersection, union)
            r_i = ratio(intersection, area[i])
            r_j = ratio(intersection, area[j])
            if i == j:
                continue
            if r_i < CONTAIN_LOW and r_j >= CONTAIN_HIGH:
                inner[i][j] = f32(1.0) - r_j * r_i
            if r_i >= CONTAIN_HIGH and r_j < CONTAIN_LOW:
                inner[j][i] = f32(1.0) - r_j * r_i

    def column_max(mat: List[List[np.float32]], rows_of_column) -> List[np.float32]:
        out = []
        for col in range(n):
            out.append(max([mat[row][col] for row in rows_of_column(col)], default=f32(0.0)))
        return out

    # triu(diagonal=1): rows above the diagonal; tril(diagonal=1): rows up to one above it.
    iou_max = column_max(iou, lambda col: range(0, col))
    inner_u = column_max(inner, lambda col: range(0, col))
    inner_l = column_max(inner, lambda col: range(max(col - 1, 0), n))
    # Every other entry of the triangles is 0, so including it or not does not change the max
    # (all values are >= 0).

    thr_iou, thr_score, thr_inner = f32(iou_thr), f32(score_thr), f32(1 - inner_thr)
    keep = [iou_max[k] <= thr_iou for k in range(n)]
    keep_conf = [s[k] > thr_score for k in range(n)]
    keep_u = [inner_u[k] <= thr_inner for k in range(n)]
    keep_l = [inner_l[k] <= thr_inner for k in range(n)]
    for rule in (keep_conf, keep_u, keep_l):
        if not any(rule):
            for k in range(min(FALLBACK_TOP_K, n)):
                rule[k] = True
    kept = [order[k] for k in range(n) if keep[k] and keep_conf[k] and keep_u[k] and keep_l[k]]
    return torch.tensor(kept, dtype=torch.int64)


def select_kept(keep: Tensor, n: int) -> Tensor:
    """Kept indices in their original (input) order, as LangSplat's ``filter`` returns them.

    Args:
        keep: [K] int64 indices from :func:`mask_nms`.
        n: number of masks given to the NMS.

    Returns:
        [K] int64 sorted ascending.
    """
    if keep.numel() and (int(keep.min()) < 0 or int(keep.max()) >= n):
        raise ValueError(f"kept indices must lie in [0, {n}), got range [{int(keep.min())}, {int(keep.max())}]")
    return torch.sort(keep).values


__all__: Sequence[str] = (
    "mask_nms",
    "mask_nms_reference",
    "pairwise_intersections",
    "select_kept",
    "CONTAIN_LOW",
    "CONTAIN_HIGH",
    "FALLBACK_TOP_K",
)
