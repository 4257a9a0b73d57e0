"""Attention-driven feature aggregation, the paper's second contribution (docs/method.md, "Aggregation").

Each leaf of the codebook is matched to one SAM mask in some views; every match brings the
mask's language feature ``F_i``. The leaf's language embedding is

    F_mean = 1/N sum_i F_i                              (paper Eq. F_mean)
    S_i = cos(F_i, F_mean)                              (paper Eq. S_i)
    W = softmax(S / T)                                  (paper Eq. W_i; official code T = 1)
    F_object = sum_i W_i F_i                            (paper Eq. F_object)

so views that agree with the consensus weigh more than occluded or noisy ones. Mean aggregation
(OpenGaussian's) stays selectable as the ablation baseline.

The outputs are L2-normalised: the paper leaves ``F_object`` unnormalised, but everything
downstream (text queries, neighbouring-leaf tests) compares embeddings by cosine, so the
direction is all that matters and a unit vector is the convenient form. Input features are used
as given (the fused CLIP features are normally unit vectors already).

- :func:`attention_weights`, :func:`attention_aggregate`, :func:`mean_aggregate`: one leaf;
- :func:`aggregate_leaves`: all leaves at once, each with its own number of matched views,
  vectorised with segment sums (``index_add``) and a segment softmax stabilised by a per-leaf
  maximum (``scatter_reduce`` amax);
- :func:`aggregate_leaves_reference`: the tests' reference for :func:`aggregate_leaves`, a
  Python loop over leaves calling the single-leaf functions.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

AggregationMethod = Literal["attention", "mean"]

_COS_EPS = 1e-12  # guard of the cosine's denominator (a zero mean gives S = 0, not NaN)


class LeafEmbeddings(NamedTuple):
    """Result of :func:`aggregate_leaves`."""

    embeddings: Tensor
    """Unit language embedding of every leaf, 0 for invalid leaves. [L, D]"""
    num_views: Tensor
    """Matched views of every leaf. [L] int64"""
    valid: Tensor
    """Leaves with at least ``min_views`` matched views. [L] bool"""


def _cosine(a: Tensor, b: Tensor) -> Tensor:
    """Cosine similarity along the last dimension, 0 where either vector is 0."""
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(_COS_EPS)


def _check_views(feats: Tensor) -> None:
    if feats.dim() != 2:
        raise ValueError(f"view features must be [V, D], got shape {tuple(feats.shape)}")
    if feats.shape[0] == 0:
        raise ValueError("cannot aggregate zero views: a leaf needs at least one matched view")
    if not feats.is_floating_point():
        raise ValueError(f"view features must be float, got {feats.dtype}")


def _check_temperature(temperature: float) -> float:
    temperature = float(temperature)
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return temperature


def attention_weights(feats: Tensor, temperature: float = 1.0) -> Tensor:
    """The attention weights ``W = softmax(cos(F_i, F_mean) / T)`` of one leaf's views.

    Args:
        feats: the leaf's matched view features. [V, D]
        temperature: softmax temperature T (> 0); large T tends to uniform weights, small T
            puts all the weight on the view(s) closest to the mean.

    Returns:
        The weights, summing to 1. [V]
    """
    _check_views(feats)
    temperature = _check_temperature(temperature)
    mean = feats.mean(0)  # F_mean
    sim = _cosine(feats, mean.unsqueeze(0))  # S_i
    return torch.softmax(sim / temperature, dim=0)  # W_i


def attention_aggregate(feats: Tensor, temperature: float = 1.0) -> Tensor:
    """Attention-driven aggregation of one leaf's view features, L2-normalised.

    Args:
        feats: the leaf's matched view features. [V, D]
        temperature: softmax temperature T (official code: 1).

    Returns:
        ``F_object / ||F_object||``. [D]

    Example::

        >>> feats = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        >>> attention_aggregate(feats)       # leans to [1, 0] more than the mean does
        tensor([0.9525, 0.3045])
    """
    weights = attention_weights(feats, temperature)
    return F.normalize((weights.unsqueeze(-1) * feats).sum(0), dim=-1)  # sum_i W_i F_i


def mean_aggregate(feats: Tensor) -> Tensor:
    """Mean aggregation (OpenGaussian's, the ablation baseline), L2-normalised.

    Args:
        feats: the leaf's matched view features. [V, D]

    Returns:
        ``F_mean / ||F_mean||``. [D]
    """
    _check_views(feats)
    return F.normalize(feats.mean(0), dim=-1)


def _check_leaves(view_feats: Tensor, leaf_index: Tensor, num_leaves: int, method: str, min_views: int) -> None:
    if view_feats.dim() != 2:
        raise ValueError(f"view_feats must be [M, D], got shape {tuple(view_feats.shape)}")
    if not view_feats.is_floating_point():
        raise ValueError(f"view_feats must be float, got {view_feats.dtype}")
    if leaf_index.shape != (view_feats.shape[0],):
        raise ValueError(f"leaf_index must be [M] = [{view_feats.shape[0]}], got {tuple(leaf_index.shape)}")
    if leaf_index.dtype.is_floating_point or leaf_index.dtype == torch.bool:
        raise ValueError(f"leaf_index must be integer, got {leaf_index.dtype}")
    if int(num_leaves) < 0:
        raise ValueError(f"num_leaves must be >= 0, got {num_leaves}")
    if method not in ("attention", "mean"):
        raise ValueError(f"method must be 'attention' or 'mean', got {method!r}")
    if int(min_views) < 1:
        raise ValueError(f"min_views must be >= 1, got {min_views}")
    if leaf_index.numel() > 0 and (int(leaf_index.min()) < 0 or int(leaf_index.max()) >= int(num_leaves)):
        raise ValueError(
            f"leaf_index must be in [0, num_leaves) = [0, {int(num_leaves)}), "
            f"got range {int(leaf_index.min())}..{int(leaf_index.max())}"
        )


def aggregate_leaves(
    view_feats: Tensor,
    leaf_index: Tensor,
    num_leaves: int,
    method: AggregationMethod = "attention",
    temperature: float = 1.0,
    min_views: int = 1,
) -> LeafEmbeddings:
    """Aggregate every leaf's matched view features at once, each leaf with its own view count.

    Args:
        view_feats: one language feature per (leaf, view) match, all leaves concatenated. [M, D]
        leaf_index: the leaf of every match, in ``[0, num_leaves)``. [M] int64
        num_leaves: L.
        method: ``"attention"`` (the paper's, default) or ``"mean"`` (the ablation baseline).
        temperature: softmax temperature of ``"attention"`` (official code: 1).
        min_views: leaves with fewer matched views are invalid, with a zero embedding
            (release: 5 on LeRF, 2 on ScanNet).

    Returns:
        :class:`LeafEmbeddings` ``(embeddings [L, D] unit or 0, num_views [L] int64, valid [L] bool)``.

    Example::

        out = aggregate_leaves(feats, leaf_of_match, book.num_leaves, min_views=5)
        scores = out.embeddings @ text_embedding          # cosine; invalid leaves score 0
        scores[~out.valid] = -1.0
    """
    _check_leaves(view_feats, leaf_index, num_leaves, method, min_views)
    num_leaves = int(num_leaves)
    leaf_index = leaf_index.long().to(view_feats.device)
    dim = view_feats.shape[1]
    num_views = torch.bincount(leaf_index, minlength=num_leaves)
    sums = view_feats.new_zeros(num_leaves, dim).index_add_(0, leaf_index, view_feats)
    means = sums / num_views.clamp_min(1).unsqueeze(-1).to(view_feats.dtype)  # F_mean per leaf
    if method == "mean":
        pooled = means
    else:
        temperature = _check_temperature(temperature)
        logits = _cosine(view_feats, means[leaf_index]) / temperature  # S_i / T
        # segment softmax: subtract each leaf's maximum for stability
        peak = logits.new_full((num_leaves,), float("-inf")).scatter_reduce(
            0, leaf_index, logits, reduce="amax", include_self=True
        )
        expo = (logits - peak[leaf_index]).exp()
        denom = logits.new_zeros(num_leaves).index_add_(0, leaf_index, expo)
        weights = expo / denom[leaf_index]  # W_i within each leaf
        pooled = view_feats.new_zeros(num_leaves, dim).index_add_(0, leaf_index, weights.unsqueeze(-1) * view_feats)
    valid = num_views >= int(min_views)
    embeddings = torch.where(valid.unsqueeze(-1), F.normalize(pooled, dim=-1), torch.zeros_like(pooled))
    return LeafEmbeddings(embeddings, num_views, valid)


def aggregate_leaves_reference(
    view_feats: Tensor,
    leaf_index: Tensor,
    num_leaves: int,
    method: AggregationMethod = "attention",
    temperature: float = 1.0,
    min_views: int = 1,
) -> LeafEmbeddings:
    """Slow reference of :func:`aggregate_leaves`: a loop over leaves calling the one-leaf functions.

    Same arguments and result as :func:`aggregate_leaves`; used by the tests only.
    """
    _check_leaves(view_feats, leaf_index, num_leaves, method, min_views)
    num_leaves = int(num_leaves)
    dim = view_feats.shape[1]
    embeddings = view_feats.new_zeros(num_leaves, dim)
    num_views = torch.zeros(num_leaves, dtype=torch.long, device=view_feats.device)
    for leaf in range(num_leaves):
        feats = view_feats[leaf_index == leaf]
        num_views[leaf] = feats.shape[0]
        if feats.shape[0] < int(min_views):
            continue
        if method == "attention":
            embeddings[leaf] = attention_aggregate(feats, temperature)
        else:
            embeddings[leaf] = mean_aggregate(feats)
    return LeafEmbeddings(embeddings, num_views, num_views >= int(min_views))
