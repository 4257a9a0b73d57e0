"""Shared evaluation arithmetic: binary-mask IoU and the class confusion matrix.

Both protocols of docs/method.md ("Evaluation") reduce to these two counts: the LeRF-OVS protocol
to one binary IoU per (frame, category) pair, the ScanNet protocol to a per-class confusion matrix
over the points of a scene. Everything here is pure numpy; torch tensors are accepted where noted and
converted with ``.detach().cpu().numpy()``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def to_numpy(array: Any) -> np.ndarray:
    """Return ``array`` as a numpy array; torch tensors are detached and moved to the CPU first."""
    if hasattr(array, "detach"):  # torch.Tensor, without importing torch here
        array = array.detach().cpu().numpy()
    return np.asarray(array)


def binary_iou(pred: Any, gt: Any) -> float:
    """Intersection over union of two binary masks of the same shape.

    Args:
        pred: bool [H, W] (any shape, any array-like; non-zero counts as True): the prediction.
            A missing prediction is passed as an all-False mask, which scores 0 against a
            non-empty ground truth, as the LeRF-OVS protocol requires.
        gt: bool [H, W]: the ground truth, same shape as ``pred``.

    Returns:
        ``|pred & gt| / |pred | gt|`` in [0, 1]. Convention: two empty masks agree perfectly and
        score 1.0 (nothing to find, nothing found). The LeRF-OVS label loader never produces an
        empty ground-truth mask (it reports and drops such categories), so this case does not
        reach the published metrics.

    Raises:
        ValueError: the shapes differ (resize one first, e.g. with ``lerf_ovs.resize_mask``).

    Example:
        >>> binary_iou(np.eye(2, dtype=bool), np.ones((2, 2), dtype=bool))
        0.5
    """
    pred_np = to_numpy(pred).astype(bool, copy=False)
    gt_np = to_numpy(gt).astype(bool, copy=False)
    if pred_np.shape != gt_np.shape:
        raise ValueError(
            f"binary_iou: prediction has shape {pred_np.shape} but ground truth has shape "
            f"{gt_np.shape}; resize one to the other's resolution first (lerf_ovs.resize_mask)"
        )
    union = int(np.count_nonzero(pred_np | gt_np))
    if union == 0:
        return 1.0
    return int(np.count_nonzero(pred_np & gt_np)) / union


def confusion_matrix(pred: Any, gt: Any, num_classes: int, ignore_index: int = -1) -> np.ndarray:
    """Class confusion counts over the points whose ground truth is a class.

    Args:
        pred: int [N]: predicted class per point, in ``[0, num_classes)``; any negative value means
            "no prediction in this class list" (the point then counts as a miss for its
            ground-truth class and as a false positive for none).
        gt: int [N]: ground-truth class per point, in ``[0, num_classes)`` or ``ignore_index``.
        num_classes: C, the number of classes.
        ignore_index: ground-truth value of points left out entirely (their prediction is not
            counted either, so they can never be false positives).

    Returns:
        int64 [C, C + 1]: entry (g, p) counts the non-ignored points of ground truth g predicted
        as p; column C counts those with no prediction. Computed with one ``np.bincount`` of
        ``g * (C + 1) + p``.

    Raises:
        ValueError: shapes differ, or a value lies outside the ranges above.
    """
    pred_np = to_numpy(pred)
    gt_np = to_numpy(gt)
    if pred_np.ndim != 1 or gt_np.ndim != 1 or pred_np.shape != gt_np.shape:
        raise ValueError(
            f"confusion_matrix: need pred [N] and gt [N] of one length, got pred "
            f"{pred_np.shape} and gt {gt_np.shape}"
        )
    for name, values in (("pred", pred_np), ("gt", gt_np)):
        if values.size and not np.issubdtype(values.dtype, np.integer):
            raise ValueError(f"confusion_matrix: {name} must hold integers, got dtype {values.dtype}")
    if num_classes < 1:
        raise ValueError(f"confusion_matrix: num_classes must be at least 1, got {num_classes}")
    gt_np = gt_np.astype(np.int64, copy=False)
    pred_np = pred_np.astype(np.int64, copy=False)

    valid = gt_np != ignore_index
    bad_gt = valid & ((gt_np < 0) | (gt_np >= num_classes))
    if bad_gt.any():
        raise ValueError(
            f"confusion_matrix: ground truth holds {np.unique(gt_np[bad_gt])[:10].tolist()}, outside "
            f"[0, {num_classes}) and not the ignore index {ignore_index}"
        )
    if (pred_np >= num_classes).any():
        raise ValueError(
            f"confusion_matrix: prediction holds {np.unique(pred_np[pred_np >= num_classes])[:10].tolist()}, "
            f"not below num_classes={num_classes}"
        )
    g = gt_np[valid]
    p = pred_np[valid]
    p = np.where(p < 0, num_classes, p)  # "no prediction" column
    counts = np.bincount(g * (num_classes + 1) + p, minlength=num_classes * (num_classes + 1))
    return counts.reshape(num_classes, num_classes + 1).astype(np.int64, copy=False)
