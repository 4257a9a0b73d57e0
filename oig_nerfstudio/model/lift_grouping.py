"""Mask lifting, step 2: masks that hold the same Gaussians across views become one instance.

Beyond the reference (the training-free lifting path, docs/method.md "Lifting"). From the entries of
:mod:`oig_nerfstudio.model.lift_weights` (entry (g, a, w): Gaussian g blends into mask a with weight w;
``member`` when that is most of its weight in a's view, ``centre`` when its projected centre lies on a):

1. **Mask graph.** With ``A[a, g] = w`` for the members of mask a (0 otherwise), ``B[b, g] = 1`` for the
   members of mask b and ``Vis[v, g] = 1`` when g is visible in view v,

       shared[a, b] = sum_g A[a, g] B[b, g],      seen[a, v] = sum_g A[a, g] Vis[v, g],
       r(a -> b) = shared[a, b] / seen[a, view(b)]

   is the share of mask a's lifted weight, among its Gaussians visible in b's view, that lies in mask b.
   Masks of one view are never linked. Member weights are positive, so ``shared[a, b] > 0`` exactly when a
   and b have a member in common, and only such pairs can be linked: :func:`mask_overlaps_sparse` computes
   ``shared[a, b]`` and ``shared[b, a]`` on the pairs a < b of masks from different views with a common
   member alone (each Gaussian pairs its member entries; chunks of a bounded number of pairs are summed by
   the key ``a * M + b`` and merged), and ``seen`` from the member entries times their Gaussians'
   visibility, so that memory grows with the pairs, not with M^2 (M: the masks of all views).
   :func:`containment_sparse` and :func:`mask_links_sparse` give r and the links below on those pairs. The
   dense :func:`mask_overlaps` (products over chunks of Gaussians), :func:`containment` and
   :func:`mask_links` give the same links in the same order; they are faster while the [M, M] matrices are
   small, and :func:`group_masks` takes the cheaper path by a cost estimate (:func:`choose_graph`).
   :func:`mask_overlaps_reference` (one entry at a time) is the reference.
2. **Parts** (leaves): connected components of the masks linked both ways, ``min(r(a -> b), r(b -> a)) >=
   link_share``: the same segment seen from two views. **Objects** (roots): components of those links plus
   the containment links ``max(r) >= object_containment`` with ``min(r) >= object_min_share`` (a part's mask
   lies inside the whole object's mask of another view); every part lies inside one object, since its
   links are object links too. :func:`connected_components` (label propagation with pointer jumping) has
   the union-find :func:`connected_components_reference` as its reference; both label a component by its
   smallest node.
3. **Gaussians.** A part seen in fewer than ``min_views`` views is dropped; every Gaussian goes to the part
   that its centre votes for most: in each view where it is visible, its blending weight inside the mask under
   its projected centre, as a share of its whole blending weight (LUDVIG's normalisation),
   ``sum_{(g, a) : a in part, centre} w / sum_v W_g(v)``, when that share reaches ``assign_share``; the others
   stay unassigned (-1). A Gaussian larger than a small object it sits on thus goes to the object (most of its
   footprint lies on the floor, its centre does not), and one whose centre is hidden behind another object
   votes for it with the little weight it has there.
   :func:`assign_gaussians` (segment sums) has :func:`assign_gaussians_reference` (a loop over Gaussians) as
   its reference.
4. **Matches.** In every view, a part's matched mask is the part's mask there with the most member weight:
   the (leaf, view, mask) triples the language binding aggregates (:func:`part_matches`; its reference
   :func:`part_matches_reference`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Dict, List, Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model.lift_weights import LiftVotes

_EPS = 1e-12


@dataclass
class LiftGroups:
    """Parts and objects of a lifting (:func:`group_masks`)."""

    part_of_gaussian: Tensor
    """Part of every Gaussian (0..P-1), -1 when no part claims it. [N] int64"""
    share: Tensor
    """The share of the Gaussian's blending weight that its part holds (0 when unassigned). [N]"""
    object_of_part: Tensor
    """Object (0..O-1) of every part. [P] int64"""
    part_of_mask: Tensor
    """Part of every global mask, -1 when none. [M_total] int64"""
    matches: Tensor
    """(part, view, local mask id) of every matched mask, sorted by (part, view). [K, 3] int64"""
    match_weight: Tensor
    """Member weight of every matched mask. [K]"""
    num_links: int = 0
    num_object_links: int = 0
    seconds: float = 0.0

    @property
    def num_parts(self) -> int:
        return int(self.object_of_part.numel())

    @property
    def num_objects(self) -> int:
        return int(self.object_of_part.max()) + 1 if self.object_of_part.numel() else 0


# ----------------------------------------------------------------------------------------------
# mask graph
# ----------------------------------------------------------------------------------------------
def _members(votes: LiftVotes) -> Tuple[Tensor, Tensor, Tensor]:
    sel = votes.member
    return votes.gaussian[sel], votes.mask[sel], votes.weight[sel]


@torch.no_grad()
def mask_overlaps(votes: LiftVotes, max_elements: int = 1 << 26) -> Tuple[Tensor, Tensor]:
    """``shared`` [M, M] and ``seen`` [M, V] of the module docstring, as dense products over chunks of
    Gaussians (each chunk's ``A`` is [M, n] with ``M x n <= max_elements``): the cross-check of
    :func:`mask_overlaps_sparse`, which :func:`group_masks` uses."""
    g, m, w = _members(votes)
    device = votes.visible.device
    M, (V, N) = votes.num_masks, votes.visible.shape
    shared = torch.zeros(M, M, device=device)
    seen = torch.zeros(M, V, device=device)
    if M == 0 or g.numel() == 0:
        return shared, seen
    chunk = max(1, int(max_elements) // M)
    bounds = torch.searchsorted(g, torch.arange(0, N + chunk, chunk, device=g.device).clamp_max(N))
    for i, start in enumerate(range(0, N, chunk)):
        lo, hi = int(bounds[i]), int(bounds[i + 1])
        if lo == hi:
            continue
        n = min(chunk, N - start)
        A = torch.zeros(M, n, device=device)
        A[m[lo:hi], g[lo:hi] - start] = w[lo:hi]
        shared += A @ (A > 0).float().T
        seen += A @ votes.visible[:, start : start + n].float().T
    return shared, seen


@torch.no_grad()
def mask_overlaps_reference(votes: LiftVotes) -> Tuple[Tensor, Tensor]:
    """:func:`mask_overlaps` by sums over Python sets, one mask pair at a time; the tests' reference."""
    g, m, w = (t.cpu().tolist() for t in _members(votes))
    M, (V, _) = votes.num_masks, votes.visible.shape
    weights: Dict[int, Dict[int, float]] = {a: {} for a in range(M)}
    for gi, a, wi in zip(g, m, w):
        weights[a][gi] = wi
    visible = votes.visible.cpu()
    shared = torch.zeros(M, M, dtype=torch.float64)
    seen = torch.zeros(M, V, dtype=torch.float64)
    for a in range(M):
        for b in range(M):
            shared[a, b] = sum(x for gi, x in weights[a].items() if gi in weights[b])
        for v in range(V):
            seen[a, v] = sum(x for gi, x in weights[a].items() if bool(visible[v, gi]))
    return shared.float(), seen.float()


def containment(shared: Tensor, seen: Tensor, mask_view: Tensor) -> Tensor:
    """``r[a, b] = shared[a, b] / seen[a, view(b)]``; 0 within a view and where ``seen`` is 0. [M, M]"""
    den = seen[:, mask_view.to(seen.device)]
    r = torch.where(den > 0, shared / den.clamp_min(_EPS), torch.zeros_like(shared))
    same = mask_view[:, None] == mask_view[None, :]
    return r.masked_fill(same.to(r.device), 0.0)


def mask_links(r: Tensor, link_share: float, object_containment: float,
               object_min_share: float) -> Tuple[Tensor, Tensor]:
    """Part links (both ways >= ``link_share``) and object links (part links, plus one way >=
    ``object_containment`` with the other >= ``object_min_share``), each as pairs a < b. [E, 2] each"""
    lo, hi = torch.minimum(r, r.T), torch.maximum(r, r.T)
    upper = torch.triu(torch.ones_like(r, dtype=torch.bool), diagonal=1)
    part = upper & (lo >= link_share) & (hi > 0)
    obj = part | (upper & (hi >= object_containment) & (lo >= object_min_share) & (hi > 0))
    return torch.nonzero(part), torch.nonzero(obj)


# sparse mask graph: only the pairs of masks from different views that share a member
_PAIRS_PER = 32  # a chunk enumerates max_elements // _PAIRS_PER pairs: each holds some 32 floats of indices, keys, sums


DENSE_FLOPS_PER_PAIR = {"cpu": 24000.0, "cuda": 4200.0}
"""How many floating-point operations of the dense products cost as much as one co-member pair of the sparse path
(its enumeration, sort and sums), per device type: :func:`choose_graph`'s exchange rate, measured with
``benchmarks/bench.py lift_graph`` (docs/benchmarks.md). On CUDA the sparse path is about as fast as the dense one
at the smallest measured size and faster above it, so the rate is the one at that size."""


def choose_graph(votes: LiftVotes, max_elements: int) -> str:
    """"dense" or "sparse" for :func:`group_masks`' ``graph="auto"``: the dense [M, M] products cost about
    2 M^2 N operations and the [M, M] matrices must fit ``max_elements``; the sparse path costs one unit per
    co-member pair, sum_g k_g (k_g - 1) / 2 for a Gaussian that is a member of k_g masks. Dense when it fits and
    its operations are at most :data:`DENSE_FLOPS_PER_PAIR` times the pairs."""
    M, N = votes.num_masks, votes.visible.shape[1]
    if M * M > int(max_elements):
        return "sparse"
    k = torch.bincount(votes.gaussian[votes.member], minlength=N).double()
    pairs = float((k * (k - 1) / 2).sum())
    rate = DENSE_FLOPS_PER_PAIR["cuda" if votes.visible.is_cuda else "cpu"]
    return "dense" if 2.0 * M * M * N <= rate * pairs else "sparse"


def _sorted_members(votes: LiftVotes) -> Tuple[Tensor, Tensor, Tensor]:
    """The member entries with a positive weight (the only ones that add to ``shared`` and ``seen``), sorted by
    Gaussian. [E'] each"""
    g, m, w = _members(votes)
    keep = w > 0
    g, m, w = g[keep], m[keep], w[keep]
    if g.numel() > 1 and not bool((g[1:] >= g[:-1]).all()):
        order = torch.argsort(g, stable=True)
        g, m, w = g[order], m[order], w[order]
    return g, m, w


def _entry_chunks(counts: Tensor, budget: int) -> List[Tuple[int, int]]:
    """Consecutive ranges ``[lo, hi)`` of entries whose ``counts`` add up to at most ``budget`` (an entry with
    more is a range of its own); entries counting 0 are left out where a range would hold nothing else."""
    cum = torch.cumsum(counts.cpu(), 0)
    total = int(cum[-1]) if cum.numel() else 0
    ranges: List[Tuple[int, int]] = []
    lo, done = 0, 0
    while done < total:
        lo = int(torch.searchsorted(cum, done, right=True))  # the first entry with a count left to enumerate
        hi = max(lo + 1, int(torch.searchsorted(cum, done + int(budget), right=True)))
        ranges.append((lo, hi))
        done = int(cum[hi - 1])
    return ranges


@torch.no_grad()
def mask_overlaps_sparse(votes: LiftVotes, max_elements: int = 1 << 26) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """``shared`` of the module docstring on the pairs of masks from different views that share a member
    Gaussian (every other pair of masks from different views has ``shared`` 0 both ways), and the dense ``seen``.

    Each Gaussian's member entries (sorted by Gaussian) form its mask pairs: entry i pairs with the entries j > i
    of its Gaussian. Chunks of entries enumerate at most ``max_elements // 32`` pairs at once (an entry with more
    partners than that, a chunk of its own); each chunk's pairs are reduced by the key ``a * M + b``
    (``torch.unique`` and ``index_add_``), and the chunks' sums are merged the same way whenever the pending ones
    outgrow the merged ones. ``seen`` adds every member entry's weight times its Gaussian's visibility row,
    ``max_elements // 4`` (entry, view) values at a time. Both sum in float64 and return float32: the
    reference's values, so an r that is exactly a threshold (1, say) stays exact, where the dense float32
    products of :func:`mask_overlaps` may round it below.

    Returns:
        pairs ``(a, b)``, ``a < b``, sorted row-major (as ``torch.nonzero`` on an upper triangle sorts them)
        [P, 2] int64; ``shared[a, b]`` [P]; ``shared[b, a]`` [P]; ``seen`` [M, V].
    """
    device = votes.visible.device
    M, (V, N) = votes.num_masks, votes.visible.shape
    g, m, w = (t.to(device) for t in _sorted_members(votes))
    seen = torch.zeros(M, V, dtype=torch.float64, device=device)
    empty = torch.zeros(0, device=device)
    if M == 0 or g.numel() == 0:
        return torch.zeros(0, 2, dtype=torch.long, device=device), empty, empty.clone(), seen.float()
    w64 = w.double()
    rows = max(1, int(max_elements) // (4 * max(1, V)))
    for lo in range(0, g.numel(), rows):
        vis = votes.visible[:, g[lo : lo + rows]].T.to(torch.float64)
        seen.index_add_(0, m[lo : lo + rows], vis * w64[lo : lo + rows, None])
    # entry i's partners: the entries after it of the same Gaussian
    per_gaussian = torch.bincount(g, minlength=N)
    first = torch.cumsum(per_gaussian, 0) - per_gaussian
    index = torch.arange(g.numel(), device=device)
    rest = per_gaussian[g] - 1 - (index - first[g])
    view = votes.mask_view.to(device)
    keys = torch.zeros(0, dtype=torch.long, device=device)
    ab = ba = torch.zeros(0, dtype=torch.float64, device=device)
    pending: List[Tuple[Tensor, Tensor, Tensor]] = []

    def merge(parts: List[Tuple[Tensor, Tensor, Tensor]]) -> Tuple[Tensor, Tensor, Tensor]:
        k, x, y = (torch.cat(t) for t in zip(*parts))
        unique, inverse = torch.unique(k, return_inverse=True)
        zeros = torch.zeros(unique.numel(), dtype=torch.float64, device=device)
        return unique, zeros.index_add(0, inverse, x), zeros.index_add(0, inverse, y)

    for lo, hi in _entry_chunks(rest, max(1, int(max_elements) // _PAIRS_PER)):
        count = rest[lo:hi]
        n = int(count.sum())
        i = torch.repeat_interleave(index[lo:hi], count, output_size=n)
        start = torch.repeat_interleave(torch.cumsum(count, 0) - count, count, output_size=n)
        j = i + 1 + (torch.arange(n, device=device) - start)
        a, b = m[i], m[j]
        other = view[a] != view[b]  # masks of one view are never linked
        i, j, a, b = i[other], j[other], a[other], b[other]
        if a.numel() == 0:
            continue
        swap = a > b
        low, high = torch.where(swap, b, a), torch.where(swap, a, b)
        w_low, w_high = torch.where(swap, w64[j], w64[i]), torch.where(swap, w64[i], w64[j])
        pending.append(merge([(low * M + high, w_low, w_high)]))
        if sum(p[0].numel() for p in pending) >= max(int(max_elements) // _PAIRS_PER, keys.numel()):
            keys, ab, ba = merge([(keys, ab, ba)] + pending)
            pending = []
    if pending:
        keys, ab, ba = merge([(keys, ab, ba)] + pending)
    pairs = torch.stack([keys // M, keys % M], 1)
    return pairs, ab.float(), ba.float(), seen.float()


def containment_sparse(pairs: Tensor, shared_ab: Tensor, shared_ba: Tensor, seen: Tensor,
                       mask_view: Tensor) -> Tuple[Tensor, Tensor]:
    """:func:`containment` on the pairs of :func:`mask_overlaps_sparse`: ``r(a -> b)`` and ``r(b -> a)``, with
    the same float32 operations (so the same values bit for bit). [P] each"""
    view = mask_view.to(seen.device)
    a, b = pairs[:, 0], pairs[:, 1]

    def ratio(shared: Tensor, den: Tensor) -> Tensor:
        return torch.where(den > 0, shared / den.clamp_min(_EPS), torch.zeros_like(shared))

    return ratio(shared_ab, seen[a, view[b]]), ratio(shared_ba, seen[b, view[a]])


def mask_links_sparse(pairs: Tensor, r_ab: Tensor, r_ba: Tensor, link_share: float, object_containment: float,
                      object_min_share: float) -> Tuple[Tensor, Tensor]:
    """:func:`mask_links` on the pairs of :func:`mask_overlaps_sparse` (every other pair has r 0 both ways, so
    no link): the same part and object links, in the same order. [E, 2] each"""
    lo, hi = torch.minimum(r_ab, r_ba), torch.maximum(r_ab, r_ba)
    part = (lo >= link_share) & (hi > 0)
    obj = part | ((hi >= object_containment) & (lo >= object_min_share) & (hi > 0))
    return pairs[part], pairs[obj]


# ----------------------------------------------------------------------------------------------
# connected components
# ----------------------------------------------------------------------------------------------
def connected_components(num_nodes: int, edges: Tensor) -> Tensor:
    """Component of every node, labelled by its smallest node, by hooking and pointer jumping. [n] int64

    Args:
        edges: undirected edges. [E, 2] int64
    """
    device = edges.device
    labels = torch.arange(int(num_nodes), device=device)
    if edges.numel() == 0:
        return labels
    u, v = edges[:, 0].long(), edges[:, 1].long()
    while True:
        lu, lv = labels[u], labels[v]
        low = torch.minimum(lu, lv)
        new = labels.clone()
        for idx in (u, v, lu, lv):  # the nodes and their current roots take the smaller label
            new.scatter_reduce_(0, idx, low, reduce="amin")
        while True:  # pointer jumping: every node points at its root
            jumped = new[new]
            if torch.equal(jumped, new):
                break
            new = jumped
        if torch.equal(new, labels):
            return labels
        labels = new


def connected_components_reference(num_nodes: int, edges: Tensor) -> Tensor:
    """:func:`connected_components` by a union-find in Python (union by the smaller root). [n] int64"""
    parent = list(range(int(num_nodes)))

    def find(x: int) -> int:
        while parent[x] != x:
            x = parent[x]
        return x

    for a, b in edges.cpu().tolist():
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    return torch.tensor([find(x) for x in range(int(num_nodes))], dtype=torch.long)


def views_per_component(labels: Tensor, mask_view: Tensor) -> Tensor:
    """Distinct views among the masks of every component label (indexed by label). [M]"""
    M = labels.numel()
    V = int(mask_view.max()) + 1 if mask_view.numel() else 1
    pairs = torch.unique(labels * V + mask_view.to(labels.device))
    return torch.bincount(pairs // V, minlength=M)


# ----------------------------------------------------------------------------------------------
# Gaussians to parts
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def assign_gaussians(votes: LiftVotes, part_of_mask: Tensor, num_parts: int,
                     assign_share: float) -> Tuple[Tensor, Tensor]:
    """Every Gaussian's part (module docstring, step 3; ties to the smaller part) and its share. [N] each"""
    N = votes.total_weight.numel()
    device = votes.total_weight.device
    part = part_of_mask.to(device)[votes.mask]
    ok = (part >= 0) & votes.centre
    g, p, w = votes.gaussian[ok], part[ok], votes.weight[ok]
    best_part = torch.full((N,), -1, dtype=torch.long, device=device)
    best_share = torch.zeros(N, device=device)
    if g.numel() == 0 or num_parts == 0:
        return best_part, best_share
    keys, inverse = torch.unique(g * num_parts + p, return_inverse=True)
    sums = torch.zeros(keys.numel(), device=device).index_add_(0, inverse, w)
    kg, kp = keys // num_parts, keys % num_parts
    share = sums / votes.total_weight[kg].clamp_min(_EPS)
    top = torch.full((N,), float("-inf"), device=device).scatter_reduce(0, kg, share, reduce="amax")
    cand = torch.where(share == top[kg], kp, torch.full_like(kp, num_parts))
    chosen = torch.full((N,), num_parts, dtype=torch.long, device=device).scatter_reduce(0, kg, cand, reduce="amin")
    has = chosen < num_parts
    best_share[has] = top[has]
    keep = has & (best_share >= assign_share)
    best_part[keep] = chosen[keep]
    best_share[~keep] = 0.0
    return best_part, best_share


@torch.no_grad()
def assign_gaussians_reference(votes: LiftVotes, part_of_mask: Tensor, num_parts: int,
                               assign_share: float) -> Tuple[Tensor, Tensor]:
    """:func:`assign_gaussians` with a dictionary of sums per Gaussian; the tests' reference."""
    N = votes.total_weight.numel()
    sums: List[Dict[int, float]] = [dict() for _ in range(N)]
    parts = part_of_mask.cpu().tolist()
    for g, a, w, on in zip(votes.gaussian.cpu().tolist(), votes.mask.cpu().tolist(), votes.weight.cpu().tolist(),
                           votes.centre.cpu().tolist()):
        if on and parts[a] >= 0:
            sums[g][parts[a]] = sums[g].get(parts[a], 0.0) + w
    total = votes.total_weight.cpu().tolist()
    best_part = torch.full((N,), -1, dtype=torch.long)
    best_share = torch.zeros(N)
    for g in range(N):
        if not sums[g]:
            continue
        share, p = max((s / max(total[g], _EPS), -p) for p, s in sums[g].items())
        if share >= assign_share:
            best_part[g], best_share[g] = -p, share
    return best_part, best_share


# ----------------------------------------------------------------------------------------------
# matches and the whole grouping
# ----------------------------------------------------------------------------------------------
def part_matches(votes: LiftVotes, part_of_mask: Tensor) -> Tuple[Tensor, Tensor]:
    """(part, view, local mask) of every part's heaviest mask in every view, sorted by (part, view), and that
    mask's member weight. [K, 3], [K]"""
    device = part_of_mask.device
    g, m, w = _members(votes)
    weight = torch.zeros(votes.num_masks, device=device).index_add_(0, m.to(device), w.to(device))
    a = torch.nonzero(part_of_mask >= 0).flatten()
    if a.numel() == 0:
        return torch.zeros(0, 3, dtype=torch.long, device=device), torch.zeros(0, device=device)
    part, view = part_of_mask[a], votes.mask_view.to(device)[a]
    V = int(votes.visible.shape[0])
    # heaviest first within each (part, view), ties to the smaller mask id; then keep the first of each
    order = torch.argsort(weight[a], descending=True, stable=True)
    order = order[torch.argsort((part * V + view)[order], stable=True)]
    key = (part * V + view)[order]
    first = torch.ones_like(key, dtype=torch.bool)
    first[1:] = key[1:] != key[:-1]
    pick = a[order[first]]
    out = torch.stack([part_of_mask[pick], votes.mask_view.to(device)[pick], votes.mask_local.to(device)[pick]], 1)
    return out, weight[pick]


def part_matches_reference(votes: LiftVotes, part_of_mask: Tensor) -> Tuple[Tensor, Tensor]:
    """:func:`part_matches` with a dictionary of each (part, view)'s heaviest mask; the tests' reference."""
    weight: Dict[int, float] = {}
    for a, w, member in zip(votes.mask.tolist(), votes.weight.tolist(), votes.member.tolist()):
        if member:
            weight[a] = weight.get(a, 0.0) + w
    best: Dict[Tuple[int, int], Tuple[float, int]] = {}
    views, parts = votes.mask_view.tolist(), part_of_mask.tolist()
    for a in range(votes.num_masks):
        if parts[a] < 0:
            continue
        key, cand = (parts[a], views[a]), (weight.get(a, 0.0), -a)  # heaviest, then the smaller mask id
        if key not in best or cand > best[key]:
            best[key] = cand
    rows = sorted((p, v, int(votes.mask_local[-neg_mask]), w) for (p, v), (w, neg_mask) in best.items())
    matches = torch.tensor([r[:3] for r in rows], dtype=torch.long).reshape(-1, 3)
    return matches.to(part_of_mask.device), torch.tensor([r[3] for r in rows], dtype=torch.float32)


@torch.no_grad()
def group_masks(votes: LiftVotes, link_share: float, object_containment: float, object_min_share: float,
                min_views: int, assign_share: float, reference: bool = False,
                max_elements: int = 1 << 26, graph: str = "auto") -> LiftGroups:
    """Parts, objects, every Gaussian's part and the matches (the module docstring's four steps).

    The mask graph: ``graph="dense"`` (:func:`mask_overlaps`, [M, M] products over chunks of Gaussians: fastest
    while few masks pair with many Gaussians), ``"sparse"`` (:func:`mask_overlaps_sparse`, only the co-member
    pairs: memory bounded for any number of masks), ``"auto"`` the cheaper of the two by a cost estimate
    (:func:`choose_graph`). ``max_elements`` also bounds every chunk. ``reference=True`` runs every step's reference (the
    tests compare the two)."""
    t0 = time.perf_counter()
    device = votes.visible.device
    M = votes.num_masks
    if reference:
        shared, seen = (t.to(device) for t in mask_overlaps_reference(votes))
        r = containment(shared, seen, votes.mask_view)
        part_edges, object_edges = mask_links(r, link_share, object_containment, object_min_share)
    elif graph == "dense" or (graph == "auto" and choose_graph(votes, max_elements) == "dense"):
        shared, seen = mask_overlaps(votes, max_elements)
        r = containment(shared, seen, votes.mask_view)
        part_edges, object_edges = mask_links(r, link_share, object_containment, object_min_share)
        del shared, r
    elif graph in ("auto", "sparse"):
        pairs, shared_ab, shared_ba, seen = mask_overlaps_sparse(votes, max_elements)
        r_ab, r_ba = containment_sparse(pairs, shared_ab, shared_ba, seen, votes.mask_view)
        part_edges, object_edges = mask_links_sparse(pairs, r_ab, r_ba, link_share, object_containment,
                                                     object_min_share)
    else:
        raise ValueError(f"graph must be 'auto', 'dense' or 'sparse', got {graph!r}")
    components = connected_components_reference if reference else connected_components
    part_label = components(M, part_edges).to(device)
    object_label = components(M, object_edges).to(device)
    # candidate parts: components seen in at least min_views views, numbered by their smallest mask
    views = views_per_component(part_label, votes.mask_view)
    candidate = torch.nonzero(views >= int(min_views)).flatten()
    number = torch.full((M,), -1, dtype=torch.long, device=device)
    number[candidate] = torch.arange(candidate.numel(), device=device)
    part_of_mask = number[part_label]
    assign = assign_gaussians_reference if reference else assign_gaussians
    part, share = (t.to(device) for t in assign(votes, part_of_mask, int(candidate.numel()), assign_share))
    # parts that got Gaussians, renumbered in order; their objects, renumbered in order of first part
    used = torch.unique(part[part >= 0])
    renumber = torch.full((max(1, int(candidate.numel())),), -1, dtype=torch.long, device=device)
    renumber[used] = torch.arange(used.numel(), device=device)
    part_of_mask = torch.where(part_of_mask >= 0, renumber[part_of_mask.clamp_min(0)], part_of_mask)
    part = torch.where(part >= 0, renumber[part.clamp_min(0)], part)
    first_mask = candidate[used]  # the smallest mask of each used part
    obj_label = object_label[first_mask]
    _, object_of_part = torch.unique(obj_label, return_inverse=True)
    if object_of_part.numel():  # objects numbered in the order of their first part
        firsts = torch.full((int(object_of_part.max()) + 1,), object_of_part.numel(), dtype=torch.long, device=device)
        firsts.scatter_reduce_(0, object_of_part, torch.arange(object_of_part.numel(), device=device), reduce="amin")
        rank = torch.argsort(torch.argsort(firsts))
        object_of_part = rank[object_of_part]
    matches, weight = (part_matches_reference if reference else part_matches)(votes, part_of_mask)
    return LiftGroups(part, share, object_of_part.long(), part_of_mask, matches, weight,
                      num_links=int(part_edges.shape[0]), num_object_links=int(object_edges.shape[0]),
                      seconds=time.perf_counter() - t0)
