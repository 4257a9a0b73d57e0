"""Tests of oig_nerfstudio.preprocess.mask_nms: the vectorised LangSplat mask NMS against its reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oig_nerfstudio.preprocess.mask_nms import (
    mask_nms,
    mask_nms_reference,
    pairwise_intersections,
    select_kept,
)

H, W = 24, 32


def _rect(rng: np.random.Generator) -> np.ndarray:
    m = np.zeros((H, W), dtype=bool)
    y0, x0 = rng.integers(0, H - 1), rng.integers(0, W - 1)
    y1, x1 = rng.integers(y0 + 1, H + 1), rng.integers(x0 + 1, W + 1)
    m[y0:y1, x0:x1] = True
    return m


def _blob(rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W]
    cy, cx = rng.uniform(0, H), rng.uniform(0, W)
    ry, rx = rng.uniform(1, H / 2), rng.uniform(1, W / 2)
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0


def _random_set(rng: np.random.Generator):
    n = int(rng.integers(0, 22))
    masks = []
    for _ in range(n):
        kind = rng.random()
        if kind < 0.35 or not masks:
            masks.append(_rect(rng))
        elif kind < 0.6:
            masks.append(_blob(rng))
        elif kind < 0.75:  # duplicate, possibly with a few pixels flipped
            m = masks[rng.integers(len(masks))].copy()
            flip = rng.random((H, W)) < rng.uniform(0, 0.05)
            masks.append(m ^ flip)
        elif kind < 0.9:  # nested: a piece of an earlier mask
            m = masks[rng.integers(len(masks))] & _rect(rng)
            masks.append(m)
        elif kind < 0.95:  # a container of an earlier mask
            masks.append(masks[rng.integers(len(masks))] | _rect(rng))
        else:  # empty mask (degenerate)
            masks.append(np.zeros((H, W), dtype=bool))
    arr = np.stack(masks) if masks else np.zeros((0, H, W), dtype=bool)
    mode = rng.random()
    if mode < 0.15:  # all below the score threshold: the top-3 fallback
        scores = rng.uniform(0.0, 0.7, n)
    elif mode < 0.3:  # many ties
        scores = rng.choice([0.5, 0.75, 0.9], n)
    else:
        scores = rng.uniform(0.5, 1.0, n)
    return torch.from_numpy(arr), torch.from_numpy(scores.astype(np.float32))


@pytest.mark.slow
@pytest.mark.parametrize("thresholds", [(0.8, 0.7, 0.5), (0.5, 0.3, 0.2), (0.95, 0.9, 0.8)])
def test_vectorised_matches_reference_on_random_sets(thresholds):
    iou_thr, score_thr, inner_thr = thresholds
    rng = np.random.default_rng(1234)
    for _ in range(120):
        masks, scores = _random_set(rng)
        fast = mask_nms(masks, scores, iou_thr, score_thr, inner_thr)
        ref = mask_nms_reference(masks, scores, iou_thr, score_thr, inner_thr)
        assert fast.tolist() == ref.tolist(), (masks.shape[0], scores.tolist())


def test_empty_and_single():
    empty = mask_nms(torch.zeros(0, H, W, dtype=torch.bool), torch.zeros(0))
    assert empty.shape == (0,) and empty.dtype == torch.int64
    assert mask_nms_reference(torch.zeros(0, H, W, dtype=torch.bool), torch.zeros(0)).shape == (0,)
    one = torch.zeros(1, H, W, dtype=torch.bool)
    one[0, 2:9, 3:7] = True
    for score in (0.95, 0.1):  # a low score is rescued by the top-3 fallback
        assert mask_nms(one, torch.tensor([score])).tolist() == [0]
        assert mask_nms_reference(one, torch.tensor([score])).tolist() == [0]


def test_rules_by_hand():
    big = torch.zeros(H, W, dtype=torch.bool)
    big[0:20, 0:20] = True
    small = torch.zeros(H, W, dtype=torch.bool)
    small[2:8, 2:8] = True
    other = torch.zeros(H, W, dtype=torch.bool)
    other[20:24, 24:32] = True
    # Duplicate: the lower-scoring copy goes, the result is in score order.
    masks = torch.stack([big, other, big.clone()])
    assert mask_nms(masks, torch.tensor([0.8, 0.9, 0.85])).tolist() == [1, 2]
    # Small inside a higher-scoring big one: the small one goes (upper-triangle rule) ...
    masks = torch.stack([big, small, other])
    assert mask_nms(masks, torch.tensor([0.9, 0.8, 0.75])).tolist() == [0, 2]
    # ... and also when the small one scores higher (LangSplat's lower-triangle rule).
    assert mask_nms(masks, torch.tensor([0.8, 0.9, 0.75])).tolist() == [0, 2]
    # Score rule: <= 0.7 goes, unless nothing passes, then the best 3 pass that rule.
    assert mask_nms(torch.stack([big, other]), torch.tensor([0.9, 0.7])).tolist() == [0]
    four = torch.zeros(4, H, W, dtype=torch.bool)
    for k in range(4):
        four[k, k * 6 : k * 6 + 5, :5] = True
    assert mask_nms(four, torch.tensor([0.1, 0.4, 0.3, 0.2])).tolist() == [1, 2, 3]
    assert select_kept(torch.tensor([2, 0]), 3).tolist() == [0, 2]


def test_intersections_exact_and_chunked():
    rng = np.random.default_rng(0)
    masks = torch.from_numpy(rng.random((5, 300, 301)) < 0.5)
    inter = pairwise_intersections(masks)
    flat = masks.reshape(5, -1).numpy().astype(np.int64)
    np.testing.assert_array_equal(inter.numpy(), flat @ flat.T)


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="one per mask"):
        mask_nms(torch.zeros(3, 4, 4, dtype=torch.bool), torch.zeros(2))
    with pytest.raises(ValueError, match=r"\[N, H, W\]"):
        mask_nms(torch.zeros(4, 4, dtype=torch.bool), torch.zeros(4))
