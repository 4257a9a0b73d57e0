"""Mask lifting's grouping: every kernel against its reference (mask overlaps, connected components, the
Gaussians' parts, the whole grouping), hand-made part/object cases, and the parts of a SYNTHETIC cluttered
scene (tests/association_scenes.py) against its leaves."""

import pytest
import torch

from association_scenes import cluttered_scene
from oig_nerfstudio.model import lift_grouping as LG
from oig_nerfstudio.model import lift_weights as LW

KW = dict(link_share=0.5, object_containment=0.8, object_min_share=0.15, min_views=2, assign_share=0.3)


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


def test_grouping_equals_its_reference(votes):
    fast = LG.group_masks(votes, **KW)
    ref = LG.group_masks(votes, reference=True, **KW)
    assert fast.num_parts >= 3
    assert torch.equal(fast.part_of_gaussian, ref.part_of_gaussian)
    assert torch.equal(fast.object_of_part, ref.object_of_part)
    assert torch.equal(fast.part_of_mask, ref.part_of_mask)
    assert torch.equal(fast.matches, ref.matches)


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
