"""K-means in PyTorch for the two-level codebook (docs/method.md, "Codebook").

- :func:`kmeans` is Lloyd's algorithm over all points (the codebook's coarse level: 1e6 Gaussians
  x 9-D x k1 = 64), with distances computed in chunks of points so memory stays bounded.
- :func:`segmented_kmeans` runs an independent k-means inside every segment, all segments at
  once (the fine level: k2 clusters inside each of the k1 coarse clusters).
- :func:`kmeans_init` gives the initial centres (k-means++ or random points) that :func:`kmeans`
  uses, so a test can hand the same start to the reference.
- :func:`kmeans_reference` is a slow, obviously-correct NumPy Lloyd's algorithm following the
  same rules (same start, same empty-cluster rule, same stopping rule); it is the tests'
  reference for :func:`kmeans`, and, run per segment, for :func:`segmented_kmeans`.

Rules shared by all of them:

- ties in the assignment go to the lowest centre index;
- a cluster left empty by an update follows the ``empty`` rule: ``"zero"`` (the official code's
  ``cluster_assign``: the centre is its members' sum over its count plus a tiny epsilon, i.e. the
  origin) or ``"farthest"``: re-seeded at the point farthest from its centre under the current
  assignment (the e empty clusters, in index order, take the e farthest points, ties by point index);
  both are deterministic;
- iterations stop early once an assignment repeats the previous one (with ``"farthest"``: and no
  cluster is empty), the centres are then a fixed point, so the result is that of running all
  ``iters`` iterations; the returned labels are the assignment to the returned centres.

Randomness comes only from a ``torch.Generator`` seeded with ``seed`` on the data's device: the
same seed on the same device gives identical results, and the global RNG state is untouched.
Bit-identical on a GPU too: every sum over points (the centres' member sums, the offsets, the
k-means++ cumulative weights) is accumulated in 64-bit fixed point (:func:`order_free_index_sum`,
:func:`order_free_cumsum`), where the order of the additions cannot change the result, instead of
the float atomics of ``index_add_`` or CUDA's float ``cumsum`` (both listed as nondeterministic by
``torch.use_deterministic_algorithms``). The result also does not depend on the order of the points.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

InitMethod = Literal["kmeans++", "random"]
EmptyRule = Literal["farthest", "zero"]

DEFAULT_CHUNK_SIZE = 65536  # points per distance chunk: 65536 x 64 centres x 4 B = 16 MiB


class KMeansResult(NamedTuple):
    """Result of :func:`kmeans`."""

    centers: Tensor
    """Cluster centres. [k', D] with k' = min(k, N)"""
    labels: Tensor
    """Index of the nearest centre of every point. [N] int64"""
    inertia: Tensor
    """Sum of squared distances of the points to their centres. 0-d tensor"""


class SegmentedKMeansResult(NamedTuple):
    """Result of :func:`segmented_kmeans`."""

    centers: Tensor
    """Centres of every segment; invalid slots are 0. [S, kmax, D]"""
    labels: Tensor
    """Local index (0..k_s-1) of the nearest centre of the point's own segment. [N] int64"""
    valid: Tensor
    """Which slots are real centres: slot j of segment s is valid iff j < min(k_s, n_s). [S, kmax] bool"""


FIXED_POINT_BITS = 62
"""Sums in fixed point stay below 2**62 in magnitude (int64 holds 2**63)."""


def _fixed_point_exponent(peak: float, count: int) -> int:
    """Binary exponent e such that ``count`` values of magnitude <= ``peak``, each scaled by 2**e and rounded
    to an integer, sum to less than 2**62 in magnitude."""
    _, p = math.frexp(peak)  # peak < 2**p
    return FIXED_POINT_BITS - p - max(1, int(count)).bit_length()


def order_free_index_sum(values: Tensor, index: Tensor, num_rows: int) -> Tensor:
    """``zeros(num_rows, D).index_add_(0, index, values)`` whose result does not depend on the order of
    the additions: bit-identical on every run of a GPU (where ``index_add_`` adds floats atomically in a
    run-dependent order) and whatever the order of the rows.

    The values are scaled by a power of two (exact) and rounded to 64-bit integers, added as integers
    (exact, so in any order) and scaled back in float64. The scale puts the largest possible sum just
    under 2**62: each value is rounded to ``2**-e`` with ``2**e`` about ``2**62 / (n max|v|)``, e.g.
    about 1e-9 of the largest value for a million points, far below float32's own rounding. Non-finite
    values fall back to ``index_add_`` (they would make the centres non-finite anyway).

    Args:
        values: [n, D] float. index: [n] int64 rows in ``[0, num_rows)``.

    Returns:
        [num_rows, D] in ``values``' dtype.
    """
    out_shape = (int(num_rows),) + tuple(values.shape[1:])
    if values.shape[0] == 0:
        return values.new_zeros(out_shape)
    peak = float(values.detach().abs().max())  # one host sync
    if not math.isfinite(peak):
        return values.new_zeros(out_shape).index_add_(0, index, values)
    if peak == 0.0:
        return values.new_zeros(out_shape)
    scale = 2.0 ** _fixed_point_exponent(peak, values.shape[0])
    fixed = torch.round(values.double() * scale).long()
    sums = torch.zeros(out_shape, dtype=torch.long, device=values.device).index_add_(0, index, fixed)
    return (sums.double() / scale).to(values.dtype)


def order_free_cumsum(weights: Tensor) -> Tensor:
    """Cumulative sum of non-negative float64 ``weights`` [n], bit-identical on every run (CUDA's float
    ``cumsum`` is not): the weights rounded to 64-bit fixed point (as :func:`order_free_index_sum`), summed
    as integers, scaled back. [n] float64"""
    if weights.numel() == 0:
        return weights.double()
    peak = float(weights.max())
    if not math.isfinite(peak) or peak <= 0.0:
        return weights.double().cumsum(0)
    scale = 2.0 ** _fixed_point_exponent(peak, weights.numel())
    return torch.round(weights.double() * scale).long().cumsum(0).double() / scale


def _generator(seed: int, device: torch.device) -> torch.Generator:
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    return gen


def _as_points(x: Tensor) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"points must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2:
        raise ValueError(f"points must be [N, D], got shape {tuple(x.shape)}")
    if x.shape[0] == 0:
        raise ValueError("k-means needs at least one point, got N = 0 (is the model empty?)")
    if x.shape[1] == 0:
        raise ValueError("points must have at least one dimension, got D = 0")
    x = x.detach()
    if not x.is_floating_point() or x.dtype in (torch.float16, torch.bfloat16):
        x = x.float()  # distances and means in at least single precision
    return x


def _check_k(k: int) -> int:
    k = int(k)
    if k < 1:
        raise ValueError(f"the number of clusters k must be >= 1, got {k}")
    return k


def _check_init(init: str) -> None:
    if init not in ("kmeans++", "random"):
        raise ValueError(f"init must be 'kmeans++' or 'random', got {init!r}")


def _check_empty(empty: str) -> None:
    if empty not in ("farthest", "zero"):
        raise ValueError(f"empty must be 'farthest' or 'zero', got {empty!r}")


def _assign(x: Tensor, centers: Tensor, chunk_size: int) -> Tuple[Tensor, Tensor]:
    """Nearest centre of every point and its squared distance, in chunks of points.

    Returns labels [N] int64 and squared distances [N].
    """
    c2 = centers.square().sum(-1)  # [k]
    labels, mind2 = [], []
    for start in range(0, x.shape[0], chunk_size):
        xc = x[start : start + chunk_size]
        # ||x - c||^2 = ||x||^2 - 2 x.c + ||c||^2, clamped against rounding below 0
        d2 = (xc.square().sum(-1, keepdim=True) - 2.0 * (xc @ centers.T) + c2).clamp_min_(0.0)
        idx = d2.argmin(dim=1)  # ties -> lowest index
        labels.append(idx)
        mind2.append((xc - centers[idx]).square().sum(-1))  # exact distance to the chosen centre
    return torch.cat(labels), torch.cat(mind2)


def kmeans_init(
    x: Tensor,
    k: int,
    method: InitMethod = "kmeans++",
    seed: int = 0,
) -> Tensor:
    """Initial centres for :func:`kmeans`: k-means++ (D^2 sampling) or k distinct random points.

    k is clamped to N. k-means++ draws the first centre uniformly, then each next centre with
    probability proportional to the squared distance to the nearest centre chosen so far
    (uniformly again if every point already coincides with a centre).

    Args:
        x: points. [N, D]
        k: number of centres (>= 1; clamped to N).
        method: ``"kmeans++"`` or ``"random"``.
        seed: seed of the generator (on ``x``'s device).

    Returns:
        Initial centres, rows of ``x``. [min(k, N), D]
    """
    x = _as_points(x)
    k = min(_check_k(k), x.shape[0])
    _check_init(method)
    n = x.shape[0]
    gen = _generator(seed, x.device)
    if method == "random":
        return x[torch.randperm(n, generator=gen, device=x.device)[:k]].clone()
    chosen = torch.empty(k, dtype=torch.long, device=x.device)
    chosen[0] = torch.randint(n, (1,), generator=gen, device=x.device)
    mind2 = (x - x[chosen[0]]).square().sum(-1)
    for j in range(1, k):
        cum = order_free_cumsum(mind2.double())
        total = cum[-1]
        u = torch.rand((), generator=gen, device=x.device, dtype=torch.float64)
        by_weight = torch.searchsorted(cum, (u * total).reshape(1), right=True).clamp_max(n - 1)
        uniform = (u * n).long().clamp_max(n - 1).reshape(1)
        # D^2 sampling; uniform when every point sits on a chosen centre (total == 0)
        pick = torch.where(total > 0, by_weight, uniform)
        chosen[j] = pick[0]
        mind2 = torch.minimum(mind2, (x - x[pick]).square().sum(-1))
    return x[chosen].clone()


def kmeans(
    x: Tensor,
    k: int,
    iters: int = 10,
    seed: int = 0,
    init: InitMethod = "kmeans++",
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    init_centers: Optional[Tensor] = None,
    empty: EmptyRule = "farthest",
) -> KMeansResult:
    """Lloyd's k-means, chunked, deterministic for a given seed.

    ``k`` larger than the number of points N is clamped to N (every point becomes its own
    centre), so ``centers`` has ``min(k, N)`` rows, unless ``init_centers`` gives the centres
    (then their number, even above N). Empty clusters follow ``empty`` (see the module
    docstring). Points are detached: k-means is not differentiable.

    Args:
        x: points, e.g. ``[feature, pos_weight * xyz]`` of every Gaussian. [N, D]
        k: number of clusters (>= 1).
        iters: maximum number of Lloyd iterations (assignment + update); stops early at a
            fixed point. 0 returns the initial centres and the assignment to them.
        seed: seed of the initialisation's generator.
        init: ``"kmeans++"`` (default) or ``"random"``; ignored when ``init_centers`` is given.
        chunk_size: points per distance chunk (memory ~ chunk_size x k floats).
        init_centers: start from these centres instead (e.g. the previous fit, to re-assign
            periodically during training). [k, D]
        empty: ``"farthest"`` (re-seed an empty cluster at the farthest point) or ``"zero"``
            (its centre becomes the origin, as the official code's).

    Returns:
        :class:`KMeansResult` ``(centers [k', D], labels [N] int64, inertia 0-d)``.

    Example::

        >>> x = torch.cat([torch.randn(100, 9), torch.randn(100, 9) + 20])
        >>> res = kmeans(x, k=2, seed=0)
        >>> res.centers.shape, res.labels.shape
        (torch.Size([2, 9]), torch.Size([200]))
    """
    x = _as_points(x)
    n, dim = x.shape
    iters = int(iters)
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    chunk_size = int(chunk_size)
    _check_empty(empty)
    if init_centers is None:
        k = min(_check_k(k), n)
        _check_init(init)
        centers = kmeans_init(x, k, init, seed)
    else:
        if init_centers.dim() != 2 or init_centers.shape[1] != dim or init_centers.shape[0] < 1:
            raise ValueError(f"init_centers must be [k, {dim}] with k >= 1, got shape {tuple(init_centers.shape)}")
        centers = init_centers.detach().to(device=x.device, dtype=x.dtype).clone()
        k = centers.shape[0]
    # Distances are translation invariant: centring the data keeps ||x||^2 - 2x.c + ||c||^2 accurate.
    offset = order_free_index_sum(x, torch.zeros(n, dtype=torch.long, device=x.device), 1)[0] / n
    xs = x - offset
    centers = centers - offset

    labels, mind2 = _assign(xs, centers, chunk_size)
    for _ in range(iters):
        counts = torch.bincount(labels, minlength=k)
        sums = order_free_index_sum(xs, labels, k)
        new_centers = sums / counts.clamp_min(1).unsqueeze(-1).to(xs.dtype)
        is_empty = counts == 0
        any_empty = bool(is_empty.any())
        if any_empty and empty == "farthest":
            # re-seed the empty clusters, in index order, at the farthest points (ties by index)
            order = torch.sort(mind2, descending=True, stable=True).indices
            empty_idx = is_empty.nonzero().squeeze(1)
            new_centers[empty_idx] = xs[order[: empty_idx.shape[0]]]
        elif any_empty:
            new_centers[is_empty] = -offset  # the origin of the original coordinates
        centers = new_centers
        new_labels, mind2 = _assign(xs, centers, chunk_size)
        converged = (empty == "zero" or not any_empty) and torch.equal(new_labels, labels)
        labels = new_labels
        if converged:
            break
    return KMeansResult(centers + offset, labels, mind2.sum())


def _segment_layout(segment: Tensor, num_segments: int) -> Tuple[Tensor, Tensor]:
    """Points per segment [S] and the start of every segment in segment-sorted order [S]."""
    sizes = torch.bincount(segment, minlength=num_segments)
    starts = sizes.cumsum(0) - sizes
    return sizes, starts


def _sort_within_segments(segment: Tensor, key: Tensor, descending: bool) -> Tensor:
    """Point order sorted by segment, then by ``key`` inside each segment, ties by point index."""
    by_key = torch.sort(key, descending=descending, stable=True).indices
    return by_key[torch.sort(segment[by_key], stable=True).indices]


def _segmented_init(
    x: Tensor, segment: Tensor, k_eff: Tensor, kmax: int, method: str, gen: torch.Generator
) -> Tensor:
    """Initial centres [S, kmax, D] of every segment (invalid slots 0), all segments at once."""
    n, dim = x.shape
    num_segments = k_eff.shape[0]
    sizes, starts = _segment_layout(segment, num_segments)
    centers = x.new_zeros(num_segments, kmax, dim)
    if method == "random":
        # a random order inside each segment; its first k_s points are the centres
        order = _sort_within_segments(segment, torch.rand(n, generator=gen, device=x.device), descending=False)
        pos = torch.arange(n, device=x.device) - starts[segment[order]]
        take = pos < k_eff[segment[order]]
        centers[segment[order][take], pos[take]] = x[order][take]
        return centers
    order = torch.sort(segment, stable=True).indices  # points grouped by segment
    xs, ss = x[order], segment[order]
    nonempty = sizes > 0
    zeros64 = torch.zeros(num_segments, dtype=torch.float64, device=x.device)
    # first centre: uniform inside each segment
    u = torch.rand(num_segments, generator=gen, device=x.device, dtype=torch.float64)
    first = starts + (u * sizes).long().clamp_max((sizes - 1).clamp_min(0))
    first = torch.where(nonempty, first, torch.zeros_like(first)).clamp_max(n - 1)
    centers[:, 0] = torch.where(nonempty.unsqueeze(-1), xs[first], centers[:, 0])
    mind2 = (xs - centers[ss, 0]).square().sum(-1)
    for j in range(1, kmax):
        active = k_eff > j  # segments that still need a centre in slot j
        cum = order_free_cumsum(mind2.double())
        base = torch.where(starts > 0, cum[(starts - 1).clamp(0, n - 1)], zeros64)
        end = cum[(starts + sizes - 1).clamp(0, n - 1)]
        total = torch.where(nonempty, end - base, zeros64)  # sum of the segment's weights
        u = torch.rand(num_segments, generator=gen, device=x.device, dtype=torch.float64)
        by_weight = torch.searchsorted(cum, base + u * total, right=True)
        uniform = starts + (u * sizes).long()
        # D^2 sampling inside the segment; uniform where every point sits on a chosen centre
        pick = torch.where(total > 0, by_weight, uniform)
        pick = torch.minimum(torch.maximum(pick, starts), starts + sizes - 1).clamp(0, n - 1)
        new = xs[pick]  # [S, D]
        centers[:, j] = torch.where(active.unsqueeze(-1), new, centers[:, j])
        d2_new = (xs - centers[ss, j]).square().sum(-1)
        mind2 = torch.where(active[ss], torch.minimum(mind2, d2_new), mind2)
    return centers


def _segmented_assign(
    x: Tensor, segment: Tensor, centers: Tensor, valid: Tensor, chunk_size: int
) -> Tuple[Tensor, Tensor]:
    """Nearest valid centre of each point's own segment; labels [N] int64, squared distances [N]."""
    labels, mind2 = [], []
    for start in range(0, x.shape[0], chunk_size):
        xc = x[start : start + chunk_size]
        sc = segment[start : start + chunk_size]
        d2 = (xc.unsqueeze(1) - centers[sc]).square().sum(-1)  # [c, kmax], own segment's centres only
        d2 = d2.masked_fill(~valid[sc], float("inf"))
        m, idx = d2.min(dim=1)  # ties -> lowest slot
        labels.append(idx)
        mind2.append(m)
    return torch.cat(labels), torch.cat(mind2)


def segmented_kmeans(
    x: Tensor,
    segment: Tensor,
    k_per_segment: Tensor,
    kmax: int,
    iters: int = 10,
    seed: int = 0,
    init: InitMethod = "kmeans++",
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    init_centers: Optional[Tensor] = None,
    empty: EmptyRule = "farthest",
) -> SegmentedKMeansResult:
    """Independent k-means inside every segment, all segments at once (the codebook's fine level).

    A point is only compared with the centres of its own segment (other segments' and invalid
    slots are masked with +inf), and the update is one order-free index sum
    (:func:`order_free_index_sum`) over ``segment * kmax + label``. Segment s gets ``k_eff_s = min(k_s, n_s)`` clusters (n_s its
    number of points; a segment without points gets none). Within each segment it follows the
    same rules as :func:`kmeans` (ties, empty-cluster re-seeding at the segment's farthest points,
    early stop once no segment changes), so with the same start it gives, segment by segment,
    what :func:`kmeans` gives on that segment's points.

    Args:
        x: points, e.g. the instance features of every Gaussian. [N, D]
        segment: segment of every point, in ``[0, S)``. [N] int64
        k_per_segment: wanted clusters per segment, each in ``1..kmax``. [S] int64
        kmax: largest number of clusters in a segment (the slot count).
        iters: maximum number of Lloyd iterations.
        seed: seed of the initialisation's generator.
        init: ``"kmeans++"`` (default) or ``"random"``, inside each segment.
        chunk_size: points per distance chunk (memory ~ chunk_size x kmax x D floats).
        init_centers: start from these centres instead; only the valid slots are read. [S, kmax, D]
        empty: ``"farthest"`` (re-seed an empty slot at its segment's farthest point) or
            ``"zero"`` (its centre becomes the origin, as the official code's).

    Returns:
        :class:`SegmentedKMeansResult` ``(centers [S, kmax, D], labels [N] local index in
        [0, k_eff_s), valid [S, kmax] bool)``.

    Example::

        >>> x = torch.randn(1000, 6); seg = torch.randint(0, 64, (1000,))
        >>> res = segmented_kmeans(x, seg, torch.full((64,), 10), kmax=10)
        >>> res.centers.shape, int(res.labels.max()) < 10
        (torch.Size([64, 10, 6]), True)
    """
    x = _as_points(x)
    n, dim = x.shape
    kmax = _check_k(kmax)
    iters = int(iters)
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    chunk_size = int(chunk_size)
    _check_init(init)
    _check_empty(empty)
    if segment.shape != (n,):
        raise ValueError(f"segment must be [N] = [{n}], got shape {tuple(segment.shape)}")
    if segment.dtype.is_floating_point or segment.dtype == torch.bool:
        raise ValueError(f"segment must hold integer segment ids, got {segment.dtype}")
    k_per_segment = torch.as_tensor(k_per_segment, device=x.device)
    if k_per_segment.dim() != 1 or k_per_segment.shape[0] < 1:
        raise ValueError(f"k_per_segment must be [S] with S >= 1, got shape {tuple(k_per_segment.shape)}")
    if k_per_segment.dtype.is_floating_point:
        raise ValueError(f"k_per_segment must be integer, got {k_per_segment.dtype}")
    num_segments = k_per_segment.shape[0]
    segment = segment.to(device=x.device, dtype=torch.long)
    k_per_segment = k_per_segment.long()
    if int(k_per_segment.min()) < 1 or int(k_per_segment.max()) > kmax:
        raise ValueError(
            f"every k_per_segment must be in 1..kmax = 1..{kmax}, got range "
            f"{int(k_per_segment.min())}..{int(k_per_segment.max())}"
        )
    if int(segment.min()) < 0 or int(segment.max()) >= num_segments:
        raise ValueError(
            f"segment ids must be in [0, S) = [0, {num_segments}), got range {int(segment.min())}..{int(segment.max())}"
        )

    sizes = torch.bincount(segment, minlength=num_segments)
    k_eff = torch.minimum(k_per_segment, sizes)  # clamp k_s to the segment's number of points
    slots = torch.arange(kmax, device=x.device)
    valid = slots.unsqueeze(0) < k_eff.unsqueeze(1)  # [S, kmax]

    if init_centers is None:
        centers = _segmented_init(x, segment, k_eff, kmax, init, _generator(seed, x.device))
    else:
        if init_centers.shape != (num_segments, kmax, dim):
            raise ValueError(
                f"init_centers must be [S, kmax, D] = [{num_segments}, {kmax}, {dim}], got {tuple(init_centers.shape)}"
            )
        centers = init_centers.detach().to(device=x.device, dtype=x.dtype).clone()
    centers = torch.where(valid.unsqueeze(-1), centers, torch.zeros_like(centers))
    # per-segment translation keeps distances accurate as in kmeans(); invalid slots stay at 0
    offsets = order_free_index_sum(x, segment, num_segments) / sizes.clamp_min(1).unsqueeze(-1).to(x.dtype)
    xs = x - offsets[segment]
    centers = torch.where(valid.unsqueeze(-1), centers - offsets.unsqueeze(1), centers)

    _, starts = _segment_layout(segment, num_segments)
    labels, mind2 = _segmented_assign(xs, segment, centers, valid, chunk_size)
    for _ in range(iters):
        flat = segment * kmax + labels
        counts = torch.bincount(flat, minlength=num_segments * kmax).reshape(num_segments, kmax)
        sums = order_free_index_sum(xs, flat, num_segments * kmax).reshape(num_segments, kmax, dim)
        new_centers = sums / counts.clamp_min(1).unsqueeze(-1).to(xs.dtype)
        is_empty = valid & (counts == 0)
        any_empty = bool(is_empty.any())
        if any_empty and empty == "farthest":
            # the e-th empty slot of segment s (in slot order) takes the segment's e-th farthest point
            order = _sort_within_segments(segment, mind2, descending=True)
            empty_rank = is_empty.long().cumsum(1) - 1  # [S, kmax]
            s_idx, j_idx = is_empty.nonzero(as_tuple=True)
            new_centers[s_idx, j_idx] = xs[order[starts[s_idx] + empty_rank[s_idx, j_idx]]]
        elif any_empty:
            s_idx, j_idx = is_empty.nonzero(as_tuple=True)
            new_centers[s_idx, j_idx] = -offsets[s_idx]  # the origin of the original coordinates
        centers = torch.where(valid.unsqueeze(-1), new_centers, torch.zeros_like(new_centers))
        new_labels, mind2 = _segmented_assign(xs, segment, centers, valid, chunk_size)
        converged = (empty == "zero" or not any_empty) and torch.equal(new_labels, labels)
        labels = new_labels
        if converged:
            break
    centers = torch.where(valid.unsqueeze(-1), centers + offsets.unsqueeze(1), torch.zeros_like(centers))
    return SegmentedKMeansResult(centers, labels, valid)


def kmeans_reference(
    x: np.ndarray, init_centers: np.ndarray, iters: int = 10, empty: EmptyRule = "farthest"
) -> Tuple[np.ndarray, np.ndarray, float]:
    """Slow NumPy Lloyd's algorithm, the tests' reference for :func:`kmeans`.

    Float64, explicit point-by-centre differences, the same rules as :func:`kmeans` (ties to the
    lowest index, empty clusters by the ``empty`` rule, early stop at a fixed point). Running it
    on each segment's points mirrors :func:`segmented_kmeans`. With ``empty="zero"`` and all
    ``iters`` iterations it is the official code's ``cluster_assign`` (without its 1e-6 in the
    counts).

    Args:
        x: points. [N, D]
        init_centers: initial centres, e.g. from :func:`kmeans_init`. [k, D]
        iters: maximum number of iterations.
        empty: ``"farthest"`` or ``"zero"`` (see the module docstring).

    Returns:
        ``(centers [k, D], labels [N], inertia)``.
    """
    x = np.asarray(x, dtype=np.float64)
    centers = np.array(init_centers, dtype=np.float64, copy=True)
    k = centers.shape[0]

    def assign(c: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        d2 = ((x[:, None, :] - c[None, :, :]) ** 2).sum(-1)
        lab = d2.argmin(1)  # first minimum on ties
        return lab, d2[np.arange(x.shape[0]), lab]

    labels, mind2 = assign(centers)
    for _ in range(iters):
        new_centers = np.zeros_like(centers)
        empty_ids = []
        for j in range(k):
            members = x[labels == j]
            if len(members) == 0:
                empty_ids.append(j)
            else:
                new_centers[j] = members.mean(0)
        farthest = np.argsort(-mind2, kind="stable")
        for e, j in enumerate(empty_ids):
            new_centers[j] = x[farthest[e]] if empty == "farthest" else 0.0
        new_labels, mind2 = assign(new_centers)
        centers = new_centers
        converged = (empty == "zero" or not empty_ids) and np.array_equal(new_labels, labels)
        labels = new_labels
        if converged:
            break
    return centers, labels, float(mind2.sum())
