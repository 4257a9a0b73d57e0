"""Mask lifting's grouping: every kernel against its reference (mask overlaps, connected components, the
Gaussians' parts, the whole grouping), the sparse mask graph against the dense one and the reference (several
chunks, hand-made cases, no pairs, no masks), hand-made part/object cases, and the parts of a SYNTHETIC cluttered
scene (tests/association_scenes.py) against its leaves."""

import pytest
import torch

from association_scenes import cluttered_scene
from oig_nerfstudio.model import lift_grouping as LG
from oig_nerfstudio.model import lift_weights as LW

KW = dict(link_share=0.5, object_containment=0.8, object_min_share=0.15, min_views=2, assign_share=0.3)
KW_LINKS = (KW["link_share"], KW["object_containment"], KW["object_min_share"])


@pytest.fixture(scope="module")
def votes():
    return LW.lift_votes("torch", cluttered_scene("iou"), 0.02, 0.5, progress=False)


def hand_votes(view_masks, weights=None):
    """Votes where, in view v, Gaussian g is a member (weight 1) of mask ``view_masks[v][g]``."""
    V, N = len(view_masks), len(view_masks[0])
    counts = [max(m) + 1 for m in view_masks]
    offset = [sum(counts[:v]) for v in range(V)]
    rows = sorted((g, offset[v] + view_masks[v][g]) for v in range(V) for g in range(N))
    g = torch.tensor([r[0] for r in rows])
    m = torch.tensor([r[1] for r in rows])
    w = torch.ones(len(rows)) if weights is None else weights
    mask_view = torch.repeat_interleave(torch.arange(V), torch.tensor(counts))
    mask_local = torch.cat([torch.arange(c) for c in counts])
    ones = torch.ones(len(rows), dtype=torch.bool)
    return LW.LiftVotes(g, m, w, ones, ones.clone(), torch.ones(V, N, dtype=torch.bool), torch.full((N,), float(V)),
                        mask_view, mask_local)


def test_mask_overlaps_equal_their_reference(votes):
    shared, seen = LG.mask_overlaps(votes, max_elements=votes.num_masks * 7)  # chunks of 7 Gaussians
    ref_shared, ref_seen = LG.mask_overlaps_reference(votes)
    assert float(shared.sum()) > 10
    torch.testing.assert_close(shared, ref_shared, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(seen, ref_seen, atol=1e-5, rtol=1e-5)
    whole, _ = LG.mask_overlaps(votes)
    torch.testing.assert_close(whole, shared, atol=1e-5, rtol=1e-5)


def test_connected_components_equal_union_find():
    g = torch.Generator().manual_seed(0)
    for n, e in ((1, 0), (50, 0), (200, 150), (200, 400), (64, 63)):
        edges = torch.randint(0, n, (e, 2), generator=g)
        if n == 64:  # a path 63 - 62 - ... - 0: the longest chain of labels to propagate
            edges = torch.stack([torch.arange(1, 64), torch.arange(0, 63)], 1).flip(0)
        fast = LG.connected_components(n, edges)
        assert torch.equal(fast, LG.connected_components_reference(n, edges))
        assert bool((fast <= torch.arange(n)).all())  # labelled by the smallest node
    assert torch.equal(LG.connected_components(64, edges), torch.zeros(64, dtype=torch.long))


def test_assignment_equals_its_reference(votes):
    g = torch.Generator().manual_seed(1)
    part_of_mask = torch.randint(-1, 4, (votes.num_masks,), generator=g)
    for share in (0.0, 0.3, 0.9):
        fast = LG.assign_gaussians(votes, part_of_mask, 4, share)
        ref = LG.assign_gaussians_reference(votes, part_of_mask, 4, share)
        assert torch.equal(fast[0], ref[0])
        torch.testing.assert_close(fast[1], ref[1], atol=1e-6, rtol=1e-5)
    assert int((fast[0] >= 0).sum()) < int((LG.assign_gaussians(votes, part_of_mask, 4, 0.0)[0] >= 0).sum())


def test_matches_equal_their_reference(votes):
    g = torch.Generator().manual_seed(2)
    part_of_mask = torch.randint(-1, 3, (votes.num_masks,), generator=g)
    fast = LG.part_matches(votes, part_of_mask)
    ref = LG.part_matches_reference(votes, part_of_mask)
    assert fast[0].shape[0] >= 5 and torch.equal(fast[0], ref[0])
    torch.testing.assert_close(fast[1].cpu(), ref[1], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("graph", ["auto", "dense", "sparse"])
def test_grouping_equals_its_reference(votes, graph):
    fast = LG.group_masks(votes, graph=graph, **KW)
    ref = LG.group_masks(votes, reference=True, **KW)
    assert fast.num_parts >= 3
    assert torch.equal(fast.part_of_gaussian, ref.part_of_gaussian)
    assert torch.equal(fast.object_of_part, ref.object_of_part)
    assert torch.equal(fast.part_of_mask, ref.part_of_mask)
    assert torch.equal(fast.matches, ref.matches)


def test_auto_graph_takes_the_cheaper_path_within_the_memory_budget(votes, monkeypatch):
    """``graph="auto"``: dense while its M^2 N operations cost at most the exchange rate times the co-member
    pairs and M * M fits ``max_elements``; sparse otherwise. The pairs counted by hand on a hand case."""
    calls = []
    for name in ("mask_overlaps", "mask_overlaps_sparse"):
        monkeypatch.setattr(LG, name, lambda *a, _f=getattr(LG, name), _n=name, **k: calls.append(_n) or _f(*a, **k))
    M, N = votes.num_masks, votes.visible.shape[1]
    k = torch.bincount(votes.gaussian[votes.member], minlength=N).double()
    rate = 2.0 * M * M * N / float((k * (k - 1) / 2).sum())  # the rate at which both cost the same
    monkeypatch.setitem(LG.DENSE_FLOPS_PER_PAIR, "cpu", rate * 1.01)
    LG.group_masks(votes, max_elements=M * M, **KW)
    LG.group_masks(votes, max_elements=M * M - 1, **KW)  # the [M, M] matrices do not fit
    monkeypatch.setitem(LG.DENSE_FLOPS_PER_PAIR, "cpu", rate * 0.99)
    LG.group_masks(votes, max_elements=M * M, **KW)
    assert calls == ["mask_overlaps", "mask_overlaps_sparse", "mask_overlaps_sparse"]
    # G0-G3 members of a mask in each of 3 views: 3 pairs each; G4 of 2 masks: 1 pair; 12 + 1 = 13 pairs
    hand = hand_votes([[0, 0, 1, 1, 1], [0, 0, 0, 1, 1], [1, 1, 0, 0, 2]])
    keep = ~((hand.gaussian == 4) & (hand.mask_view[hand.mask] == 2))
    hand = LW.LiftVotes(hand.gaussian[keep], hand.mask[keep], hand.weight[keep], hand.member[keep], hand.centre[keep],
                        hand.visible, hand.total_weight, hand.mask_view, hand.mask_local)
    M = hand.num_masks  # 2 + 2 + 3
    monkeypatch.setitem(LG.DENSE_FLOPS_PER_PAIR, "cpu", 2.0 * M * M * 5 / 13)
    assert LG.choose_graph(hand, 1 << 20) == "dense"
    monkeypatch.setitem(LG.DENSE_FLOPS_PER_PAIR, "cpu", 2.0 * M * M * 5 / 13.5)
    assert LG.choose_graph(hand, 1 << 20) == "sparse"
    with pytest.raises(ValueError, match="graph must be"):
        LG.group_masks(votes, graph="csr", **KW)


def test_parts_recover_the_cluttered_scenes_leaves(votes):
    """Each part is mostly one leaf, and different parts are different leaves (masks: each pixel's nearest leaf)."""
    leaf_ids = cluttered_scene("iou").leaf_ids
    groups = LG.group_masks(votes, **KW)
    majority = []
    for p in range(groups.num_parts):
        counts = torch.bincount(leaf_ids[groups.part_of_gaussian == p], minlength=6)
        assert float(counts.max()) / float(counts.sum()) >= 0.65, counts.tolist()
        majority.append(int(counts.argmax()))
    assert len(set(majority)) == len(majority) >= 4
    # a matched mask is its part's mask in its view; one per (part, view)
    m = groups.matches
    assert torch.equal(groups.part_of_mask[votes.mask_offset[m[:, 1]] + m[:, 2]], m[:, 0])
    assert torch.unique(m[:, 0] * 10 + m[:, 1]).numel() == m.shape[0]


def test_parts_inside_one_object_by_hand():
    """View 0 sees the object whole (one mask), views 1 and 2 see its two parts (G0-3, G4-9): two parts, one
    object; with a lower link share the whole-object mask joins the larger part instead."""
    votes = hand_votes([[0] * 10, [0] * 4 + [1] * 6, [0] * 4 + [1] * 6])
    groups = LG.group_masks(votes, **{**KW, "link_share": 0.7})
    assert groups.part_of_gaussian.tolist() == [0] * 4 + [1] * 6
    assert groups.object_of_part.tolist() == [0, 0]  # r(part -> whole) = 1 >= 0.8, r(whole -> part) >= 0.4
    assert groups.part_of_mask.tolist() == [-1, 0, 1, 0, 1]  # the whole mask: one view only, no part
    assert groups.matches.tolist() == [[0, 1, 0], [0, 2, 0], [1, 1, 1], [1, 2, 1]]
    looser = LG.group_masks(votes, **KW)  # r(whole -> G4-9) = 0.6 >= 0.5: the whole mask links with that part
    assert looser.part_of_mask.tolist() == [0, 1, 0, 1, 0]  # parts numbered by their smallest mask
    assert looser.part_of_gaussian.tolist() == [1] * 4 + [0] * 6  # G0-3: 2 of their 3 views in part 1
    shared, seen = LG.mask_overlaps(votes)
    r = LG.containment(shared, seen, votes.mask_view)
    assert abs(float(r[0, 2]) - 0.6) < 1e-6 and float(r[2, 0]) == 1.0 and float(r[1, 3]) == 1.0
    assert float(r[1, 2]) == 0.0  # masks of one view are never linked


def test_a_small_object_in_a_large_mask_stays_its_own_object():
    """A mask that merges a table (G2-19) with a small object on it (G0-1): the object holds 0.1 of the
    merged mask's weight, under object_min_share, so it stays a root of its own."""
    votes = hand_votes([[0] * 20, [0] * 2 + [1] * 18, [0] * 2 + [1] * 18])
    groups = LG.group_masks(votes, **KW)
    assert groups.part_of_gaussian.tolist() == [1] * 2 + [0] * 18  # the table's part holds mask 0
    assert groups.num_objects == 2
    merged = LG.group_masks(votes, **{**KW, "object_min_share": 0.05})
    assert merged.num_objects == 1 and merged.num_parts == 2


def test_unclaimed_gaussians_stay_unassigned():
    """Gaussians with no vote (no mask covers them) and those whose best part holds under assign_share of their
    weight are unassigned (-1)."""
    votes = hand_votes([[0] * 6, [0] * 6])
    keep = votes.gaussian < 4  # G4, G5: no votes at all
    votes = LW.LiftVotes(votes.gaussian[keep], votes.mask[keep], votes.weight[keep], votes.member[keep],
                         votes.centre[keep], votes.visible, votes.total_weight, votes.mask_view, votes.mask_local)
    votes.total_weight[3] = 100.0  # G3 blends mostly outside the masks
    groups = LG.group_masks(votes, **KW)
    assert groups.part_of_gaussian.tolist() == [0, 0, 0, -1, -1, -1]
    assert groups.share.tolist()[:3] == [1.0, 1.0, 1.0] and groups.share.tolist()[3:] == [0.0, 0.0, 0.0]


# ----------------------------------------------------------------------------------------------
# the sparse mask graph against the dense one and the reference
# ----------------------------------------------------------------------------------------------
THRESHOLDS = [(0.5, 0.8, 0.15), (0.3, 0.6, 0.05), (0.7, 0.9, 0.3), (0.6, 1.0, 0.4), (0.0, 0.0, 0.0)]
CUDA = pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(),
                                                                          reason="no CUDA")])


def on(votes, device):
    """The votes on ``device``."""
    fields = (votes.gaussian, votes.mask, votes.weight, votes.member, votes.centre, votes.visible,
              votes.total_weight, votes.mask_view, votes.mask_local)
    return LW.LiftVotes(*(t.to(device) for t in fields))


def counted_chunks(monkeypatch):
    """Records the number of pair chunks of every :func:`LG.mask_overlaps_sparse` call."""
    counts = []
    chunks = LG._entry_chunks

    def counting(*args):
        ranges = chunks(*args)
        counts.append(len(ranges))
        return ranges

    monkeypatch.setattr(LG, "_entry_chunks", counting)
    return counts


def sparse_as_dense(votes, max_elements):
    """``shared`` [M, M] filled from the sparse pairs (0 elsewhere), and ``seen``; checks the pairs' order."""
    pairs, ab, ba, seen = LG.mask_overlaps_sparse(votes, max_elements)
    M = votes.num_masks
    assert pairs.dtype == torch.long and pairs.shape == (ab.numel(), 2) == (ba.numel(), 2)
    key = pairs[:, 0] * M + pairs[:, 1]
    assert bool((pairs[:, 0] < pairs[:, 1]).all()) and bool((key[1:] > key[:-1]).all())  # row-major, no repeats
    view = votes.mask_view.to(pairs.device)
    assert bool((view[pairs[:, 0]] != view[pairs[:, 1]]).all())
    shared = torch.zeros(M, M, dtype=ab.dtype, device=ab.device)
    shared[pairs[:, 0], pairs[:, 1]] = ab
    shared[pairs[:, 1], pairs[:, 0]] = ba
    return shared, seen


def assert_sparse_equals_reference(votes, max_elements):
    """The sparse pairs are exactly the co-member pairs of different views, with the reference's values."""
    shared, seen = sparse_as_dense(votes, max_elements)
    ref_shared, ref_seen = LG.mask_overlaps_reference(votes)
    other = votes.mask_view.cpu()[:, None] != votes.mask_view.cpu()[None, :]
    ref_shared = ref_shared * other
    assert torch.equal(shared.cpu() > 0, ref_shared > 0)
    torch.testing.assert_close(shared.cpu(), ref_shared, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(seen.cpu(), ref_seen, atol=1e-6, rtol=1e-6)


def assert_sparse_links_equal_dense(votes, max_elements, thresholds=THRESHOLDS, exact=True):
    """The sparse links equal the dense ``mask_links(containment(...))`` exactly (count, values and order), for
    every threshold set, on the reference's ``shared`` and ``seen`` and, where the dense products are ``exact``
    (weights whose float32 sums round the same in any order), on those of :func:`LG.mask_overlaps`. Returns
    the numbers of part and object links."""
    sources = [LG.mask_overlaps_reference] + ([LG.mask_overlaps] if exact else [])
    dense = [LG.containment(*(t.to(votes.visible.device) for t in f(votes)), votes.mask_view) for f in sources]
    pairs, ab, ba, sparse_seen = LG.mask_overlaps_sparse(votes, max_elements)
    r_ab, r_ba = LG.containment_sparse(pairs, ab, ba, sparse_seen, votes.mask_view)
    for r in dense:  # r on the pairs, and 0 on every other pair
        torch.testing.assert_close(r_ab, r[pairs[:, 0], pairs[:, 1]], atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(r_ba, r[pairs[:, 1], pairs[:, 0]], atol=1e-6, rtol=1e-6)
        rest = r.clone()
        rest[pairs[:, 0], pairs[:, 1]] = rest[pairs[:, 1], pairs[:, 0]] = 0.0
        assert rest.numel() == 0 or float(rest.abs().max()) == 0.0
    counts = []
    for kw in thresholds:
        part, obj = LG.mask_links_sparse(pairs, r_ab, r_ba, *kw)
        for r in dense:
            dense_part, dense_object = LG.mask_links(r, *kw)
            assert torch.equal(part, dense_part), kw
            assert torch.equal(obj, dense_object), kw
        counts.append((part.shape[0], obj.shape[0]))
    return counts


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_sparse_overlaps_equal_the_reference(votes, monkeypatch, device):
    chunks = counted_chunks(monkeypatch)
    votes = on(votes, device)
    for max_elements in (1 << 26, 32 * 7, 32, 1):  # one chunk; 7 pairs a chunk; 1 pair a chunk (twice)
        assert_sparse_equals_reference(votes, max_elements)
    assert chunks[0] == 1 and chunks[1] > 3 and chunks[2] == chunks[3] > chunks[1]
    shared, _ = sparse_as_dense(votes, 32 * 7)
    assert int((shared > 0).sum()) >= 20


def test_sparse_overlaps_of_entries_in_any_order(votes):
    """Entries shuffled and weighted at random (a pair's smaller mask may come second): the reference's values."""
    g = torch.Generator().manual_seed(3)
    order = torch.randperm(votes.gaussian.numel(), generator=g)
    weight = torch.rand(order.numel(), generator=g) + 0.1
    shuffled = LW.LiftVotes(votes.gaussian[order], votes.mask[order], weight, votes.member[order],
                            votes.centre[order], votes.visible, votes.total_weight, votes.mask_view, votes.mask_local)
    assert_sparse_equals_reference(shuffled, 32 * 5)
    a = LG.mask_overlaps_sparse(shuffled, 32 * 5)
    b = LG.mask_overlaps_sparse(shuffled, 1 << 26)
    assert torch.equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:]):
        torch.testing.assert_close(x, y, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("device", ["cpu", CUDA])
def test_sparse_links_equal_the_dense_links(votes, device):
    votes = on(votes, device)
    counts = assert_sparse_links_equal_dense(votes, 32 * 3)
    assert counts[0][0] >= 5 and any(p < o for p, o in counts)  # part links, and containments beside them
    assert assert_sparse_links_equal_dense(votes, 1 << 26) == counts


HAND = {
    "parts inside one object": [[0] * 10, [0] * 4 + [1] * 6, [0] * 4 + [1] * 6],
    "a small object in a large mask": [[0] * 20, [0] * 2 + [1] * 18, [0] * 2 + [1] * 18],
    "views cut differently": [[0] * 3 + [1] * 3 + [2] * 4, [0] * 5 + [1] * 5, [0, 1] * 5, [0] * 10,
                              [2] * 3 + [0] * 3 + [1] * 4],
}


@pytest.mark.parametrize("case", sorted(HAND))
@pytest.mark.parametrize("weighted", [False, True])
def test_sparse_graph_of_hand_cases(case, weighted):
    """Ties at the thresholds (r = 0.6, 0.4, 1.0 exactly) fall the same way as the reference's. With random
    weights, the dense float32 products may round an r of 1 below 1 (the sparse sums, in float64, do not), so
    they are compared on unit weights alone."""
    votes = hand_votes(HAND[case])
    if weighted:
        g = torch.Generator().manual_seed(4)
        votes = hand_votes(HAND[case], torch.rand(votes.gaussian.numel(), generator=g) + 0.1)
    assert_sparse_equals_reference(votes, 32 * 2)
    counts = assert_sparse_links_equal_dense(votes, 32 * 2, THRESHOLDS + [(0.4, 0.6, 0.1), (1.0, 1.0, 1.0)],
                                             exact=not weighted)
    assert counts[0][0] > 0 and counts[-1][0] > 0


def hidden(votes, hide, drop_entries=True):
    """The votes with Gaussian g not visible in view v where ``hide[v, g]``; its entries there left out too
    (as lift_votes makes them), or, with ``drop_entries=False``, kept (members not visible in their view)."""
    visible = votes.visible & ~hide
    keep = visible[votes.mask_view[votes.mask], votes.gaussian] if drop_entries else torch.ones_like(votes.member)
    return LW.LiftVotes(votes.gaussian[keep], votes.mask[keep], votes.weight[keep], votes.member[keep],
                        votes.centre[keep], visible, votes.total_weight, votes.mask_view, votes.mask_local)


@pytest.mark.parametrize("case", sorted(HAND))
def test_sparse_graph_of_partly_visible_hand_cases(case):
    """Gaussians hidden in some views: ``seen[a, v]`` depends on v, so r(a -> b) must divide by b's view."""
    g = torch.Generator().manual_seed(5)
    votes = hand_votes(HAND[case])
    votes = hand_votes(HAND[case], torch.rand(votes.gaussian.numel(), generator=g) + 0.1)
    votes = hidden(votes, torch.rand(votes.visible.shape, generator=g) < 0.3)
    assert_sparse_equals_reference(votes, 32 * 2)
    counts = assert_sparse_links_equal_dense(votes, 32 * 2, THRESHOLDS + [(0.4, 0.6, 0.1)], exact=False)
    assert counts[0][0] > 0


def test_a_pair_whose_members_are_not_seen_has_no_link():
    """Members hidden in their own view (not as lift_votes makes them): their pair shares a Gaussian but has
    ``seen`` 0 and r 0 both ways, so not even zero thresholds link it."""
    votes = hand_votes([[0] * 4, [0] * 4, [0] * 2 + [1] * 2])
    hide = torch.zeros_like(votes.visible)
    hide[0, :] = hide[1, :] = True  # views 0 and 1 see none of their members
    votes = hidden(votes, hide, drop_entries=False)
    pairs, ab, ba, seen = LG.mask_overlaps_sparse(votes, 32)
    r_ab, r_ba = LG.containment_sparse(pairs, ab, ba, seen, votes.mask_view)
    assert pairs[0].tolist() == [0, 1] and float(ab[0]) == 4.0 and float(r_ab[0]) == float(r_ba[0]) == 0.0
    assert_sparse_equals_reference(votes, 32)
    counts = assert_sparse_links_equal_dense(votes, 32)
    assert counts[-1] == (4, 4)  # zero thresholds: view 2's masks with views 0 and 1's (r > 0 one way), not (0, 1)


def test_group_masks_is_the_same_for_any_chunk_budget(votes):
    whole = LG.group_masks(votes, graph="dense", **KW)
    for max_elements in (32, 32 * 11):
        chunked = LG.group_masks(votes, max_elements=max_elements, graph="sparse", **KW)
        assert (chunked.num_links, chunked.num_object_links) == (whole.num_links, whole.num_object_links)
        assert torch.equal(chunked.part_of_mask, whole.part_of_mask)
        assert torch.equal(chunked.part_of_gaussian, whole.part_of_gaussian)
        assert torch.equal(chunked.object_of_part, whole.object_of_part)


def test_masks_sharing_no_gaussian_have_no_pair():
    """View 0's masks hold G0-4, view 1's G5-9 (no pair across views); G0 is a member of two masks of view 0
    (a pair within a view, never one of the graph)."""
    votes = hand_votes([[0] * 3 + [1] * 7, [0] * 5 + [1] * 5])
    keep = ((votes.mask_view[votes.mask] == 0) & (votes.gaussian < 5)) | (
        (votes.mask_view[votes.mask] == 1) & (votes.gaussian >= 5))
    g, m = votes.gaussian[keep], votes.mask[keep]
    g, m = torch.cat([g, torch.tensor([0])]), torch.cat([m, torch.tensor([1])])  # G0 also in view 0's mask 1
    order = torch.argsort(g * 10 + m)
    g, m = g[order], m[order]
    ones = torch.ones(g.numel(), dtype=torch.bool)
    votes = LW.LiftVotes(g, m, torch.ones(g.numel()), ones, ones.clone(), votes.visible, votes.total_weight,
                         votes.mask_view, votes.mask_local)
    pairs, ab, ba, seen = LG.mask_overlaps_sparse(votes, 32)
    assert pairs.shape == (0, 2) and ab.numel() == ba.numel() == 0
    assert seen.tolist() == [[3.0, 3.0], [3.0, 3.0], [0.0, 0.0], [5.0, 5.0]]  # G0 counted in both view-0 masks
    assert_sparse_equals_reference(votes, 32)
    assert assert_sparse_links_equal_dense(votes, 32) == [(0, 0)] * len(THRESHOLDS)
    dense, _ = LG.mask_overlaps(votes)
    assert float(dense[0, 1]) == 1.0  # the dense products do see the pair within view 0


def test_sparse_graph_without_masks_or_members():
    # no mask at all
    empty = torch.zeros(0, dtype=torch.long)
    no_entry = torch.zeros(0, dtype=torch.bool)
    votes = LW.LiftVotes(empty, empty.clone(), torch.zeros(0), no_entry, no_entry.clone(),
                         torch.ones(2, 5, dtype=torch.bool), torch.ones(5), empty.clone(), empty.clone())
    pairs, ab, ba, seen = LG.mask_overlaps_sparse(votes)
    assert pairs.shape == (0, 2) and ab.numel() == ba.numel() == 0 and seen.shape == (0, 2)
    part, obj = LG.mask_links_sparse(pairs, *LG.containment_sparse(pairs, ab, ba, seen, votes.mask_view), *KW_LINKS)
    assert part.shape == obj.shape == (0, 2)
    assert LG.group_masks(votes, **KW).num_parts == 0
    # masks, but every entry only a centre vote (no member)
    votes = hand_votes([[0] * 4 + [1] * 2, [0] * 6])
    votes = LW.LiftVotes(votes.gaussian, votes.mask, votes.weight, torch.zeros_like(votes.member), votes.centre,
                         votes.visible, votes.total_weight, votes.mask_view, votes.mask_local)
    pairs, ab, ba, seen = LG.mask_overlaps_sparse(votes)
    assert pairs.shape == (0, 2) and torch.equal(seen, torch.zeros(3, 2))
    assert assert_sparse_links_equal_dense(votes, 32) == [(0, 0)] * len(THRESHOLDS)
    groups = LG.group_masks(votes, **KW)
    assert groups.num_links == 0 and groups.part_of_mask.tolist() == [-1, -1, -1]

