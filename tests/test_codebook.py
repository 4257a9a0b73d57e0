"""Tests of oig_nerfstudio.model.codebook (stage 2: two-level codebook, STE, pseudo-GT loss).

The expected values of the "by hand" tests are worked out from the official code's rules
(``scene/kmeans_quantize.py``, ``train.py``; docs/fidelity.md rows 6.x), not from this package's output.
"""

import pytest
import torch

from oig_nerfstudio.model.codebook import (
    TwoLevelCodebook,
    adaptive_k2_per_root,
    coarse_points,
    count_masks_per_root,
    fit_coarse,
    fit_fine,
    fit_fine_root,
    fit_two_level_codebook,
    init_fine_random,
    masked_pixel_loss,
    pseudo_gt_feature_map,
    pseudo_gt_from_table,
    pseudo_gt_l1_loss,
    pseudo_gt_table,
    quantize,
    to_source_frame,
)
from oig_nerfstudio.model.kmeans import kmeans_init, segmented_kmeans

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
]


def two_objects_two_parts(per_part=60, seed=0, device="cpu"):
    """Two objects far apart in space (x = -1 and x = +1), each with two feature clusters.

    Returns feat [N, 6], xyz [N, 3], object id [N] and part id (0..3) [N].
    """
    gen = torch.Generator().manual_seed(seed)
    part_feats = torch.tensor(
        [
            [0.9, 0.1, 0.1, 0.1, 0.1, 0.1],
            [0.1, 0.9, 0.1, 0.1, 0.1, 0.1],
            [0.1, 0.1, 0.9, 0.1, 0.1, 0.1],
            [0.1, 0.1, 0.1, 0.9, 0.1, 0.1],
        ]
    )
    part = torch.arange(4).repeat_interleave(per_part)
    obj = part // 2
    feat = part_feats[part] + 0.01 * torch.randn(len(part), 6, generator=gen)
    xyz = torch.zeros(len(part), 3)
    xyz[:, 0] = 2.0 * obj.float() - 1.0
    xyz = xyz + 0.05 * torch.randn(len(part), 3, generator=gen)
    perm = torch.randperm(len(part), generator=gen)
    return feat[perm].to(device), xyz[perm].to(device), obj[perm].to(device), part[perm].to(device)


def same_partition(a, b):
    a, b = a.cpu().long(), b.cpu().long()
    pairs = torch.unique(a * (int(b.max()) + 1) + b)
    return len(pairs) == len(torch.unique(a)) == len(torch.unique(b))


@pytest.mark.parametrize("device", DEVICES)
def test_two_level_codebook_recovers_objects_and_parts(device):
    feat, xyz, obj, part = two_objects_two_parts(device=device)
    book = fit_two_level_codebook(feat, xyz, k1=2, k2=2, pos_weight=1.0, iters=20, init="kmeans++", empty="farthest")
    assert same_partition(book.coarse_ids, obj)
    assert same_partition(book.leaf_ids, part)
    assert book.num_leaves == 4 and book.num_roots == 2
    assert sorted(book.leaf_ids.unique().tolist()) == [0, 1, 2, 3]  # compact leaf ids
    # every leaf's root is its members' root, its centre its fine centre
    torch.testing.assert_close(book.leaf_to_coarse[book.leaf_ids], book.coarse_ids)
    torch.testing.assert_close(book.leaf_to_fine[book.leaf_ids], book.fine_ids)
    torch.testing.assert_close(book.leaf_centers, book.fine_centers[book.leaf_to_coarse, book.leaf_to_fine])
    assert book.leaf_features().shape == (240, 6) and book.coarse_features().shape == (240, 6)


def test_coarse_uses_weighted_coordinates():
    feat, xyz, obj, _ = two_objects_two_parts(seed=1)
    res = fit_coarse(feat, xyz, k1=2, pos_weight=0.5, iters=20, init="kmeans++")
    assert res.centers.shape == (2, 9)
    for r in range(2):
        members = res.labels == r
        # a root centre is the mean of its members' [f, 0.5 xyz]
        torch.testing.assert_close(res.centers[r, 6:], 0.5 * xyz[members].mean(0), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(res.centers[r, :6], feat[members].mean(0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(coarse_points(feat, xyz, 0.5)[:, 6:], 0.5 * xyz)


def test_fine_equals_segmented_kmeans_and_adaptive_k2():
    feat, xyz, obj, part = two_objects_two_parts(seed=2)
    coarse_ids = obj  # use the true objects as roots
    # root 0 overlaps one mask, root 1 two: root 0 gets one leaf
    k2_per_root = adaptive_k2_per_root(torch.tensor([1, 2]), k2=10)
    fine = fit_fine(feat, coarse_ids, k2_per_root=k2_per_root, k2=3, iters=20, seed=4, init="kmeans++")
    assert fine.centers.shape == (2, 3, 6)
    assert fine.valid.tolist() == [[True, False, False], [True, True, False]]
    direct = segmented_kmeans(feat, coarse_ids, torch.tensor([1, 2]), 3, iters=20, seed=4, empty="zero")
    assert torch.equal(fine.labels, direct.labels)
    book = TwoLevelCodebook(torch.zeros(2, 9), coarse_ids, feature_dim=6).with_fine(fine)
    assert book.num_leaves == 3
    assert same_partition(book.leaf_ids[obj == 1], part[obj == 1])
    # an int k2_per_root larger than the members is capped by them
    few = fit_fine(feat[:3], torch.tensor([0, 0, 1]), k2_per_root=10)
    assert few.valid.sum(1).tolist() == [2, 1]


def test_warm_start_keeps_a_converged_fit():
    feat, xyz, _, _ = two_objects_two_parts(seed=3)
    first = fit_coarse(feat, xyz, k1=2, iters=20, init="kmeans++")
    again = fit_coarse(feat, xyz, k1=2, iters=5, init_centers=first.centers)
    assert torch.equal(first.labels, again.labels)
    init = torch.stack([kmeans_init(feat[first.labels == r], 2, seed=r) for r in range(2)])
    fine = fit_fine(feat, first.labels, k2_per_root=2, iters=20, init_centers=init)
    fine_again = fit_fine(feat, first.labels, k2_per_root=2, iters=5, init_centers=fine.centers)
    assert torch.equal(fine.labels, fine_again.labels)


def test_state_dict_round_trip():
    feat, xyz, _, _ = two_objects_two_parts(seed=4)
    book = fit_two_level_codebook(feat, xyz, k1=3, k2=2, pos_weight=0.5)
    state = book.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    loaded = TwoLevelCodebook.from_state_dict({k: v.clone() for k, v in state.items()})
    for key, value in state.items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert loaded.pos_weight == 0.5 and loaded.feature_dim == 6 and loaded.num_leaves == book.num_leaves
    assert loaded.feature_space == "raw"
    old = {k: v for k, v in state.items() if k != "feature_space"}  # saved before the raw space existed
    assert TwoLevelCodebook.from_state_dict(old).feature_space == "rendered"
    rendered = fit_two_level_codebook(feat, xyz, k1=3, k2=2, feature_space="rendered")
    assert TwoLevelCodebook.from_state_dict(rendered.state_dict()).feature_space == "rendered"
    # coarse-only codebooks round-trip too
    coarse_only = TwoLevelCodebook.from_coarse(fit_coarse(feat, xyz, k1=3), feature_dim=6)
    reloaded = TwoLevelCodebook.from_state_dict(coarse_only.state_dict())
    assert not reloaded.has_fine and torch.equal(reloaded.coarse_ids, coarse_only.coarse_ids)
    with pytest.raises(RuntimeError, match="fine level"):
        reloaded.leaf_features()
    with pytest.raises(KeyError, match="missing"):
        TwoLevelCodebook.from_state_dict({"coarse_ids": state["coarse_ids"]})
    partial = dict(state)
    del partial["leaf_ids"]
    with pytest.raises(KeyError, match="leaf_ids"):
        TwoLevelCodebook.from_state_dict(partial)
    assert book.to("cpu").num_leaves == book.num_leaves


def test_quantize_straight_through():
    feat = torch.rand(5, 6, requires_grad=True)
    centers = torch.rand(5, 6)
    out = quantize(feat, centers)
    torch.testing.assert_close(out, centers)  # forward: the centres
    upstream = torch.randn(5, 6)
    out.backward(upstream)
    torch.testing.assert_close(feat.grad, upstream)  # backward: the identity
    with pytest.raises(ValueError, match="shape"):
        quantize(feat, centers[:4])


def test_pseudo_gt_feature_map_by_hand():
    # feat (C = 2)            mask
    #   [0,0] [1,0] [0,2]       0  0  3
    #   [2,0] [5,5] [0,4]       0 -1  3       -> mask 0 mean [1, 0], mask 3 mean [0, 3]
    feat = torch.tensor(
        [[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]], [[2.0, 0.0], [5.0, 5.0], [0.0, 4.0]]], requires_grad=True
    )
    mask = torch.tensor([[0, 0, 3], [0, -1, 3]])
    pseudo, valid = pseudo_gt_feature_map(feat, mask)
    expected = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 3.0]], [[1.0, 0.0], [0.0, 0.0], [0.0, 3.0]]])
    torch.testing.assert_close(pseudo, expected)
    assert valid.tolist() == [[True, True, True], [True, False, True]]
    assert not pseudo.requires_grad  # detached

    # L1: |pred - pseudo| summed over channels / C, averaged over the 5 valid pixels
    pred = torch.zeros(2, 3, 2, requires_grad=True)
    # per valid pixel mean abs: [1,0] -> 0.5 (x3 pixels of mask 0), [0,3] -> 1.5 (x2) => (1.5 + 3) / 5
    loss = pseudo_gt_l1_loss(pred, pseudo, valid)
    assert loss.item() == pytest.approx(0.9)
    loss.backward()
    assert torch.all(pred.grad[1, 1] == 0)  # the invalid pixel gets no gradient
    assert pred.grad[0, 0].tolist() == pytest.approx([-0.1, 0.0])  # sign(0 - 1) / (5 * 2), |0-0| -> 0


def test_pseudo_gt_l1_nothing_valid_is_zero():
    pred = torch.rand(3, 3, 6, requires_grad=True)
    loss = pseudo_gt_l1_loss(pred, torch.rand(3, 3, 6), torch.zeros(3, 3, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.all(pred.grad == 0)
    with pytest.raises(ValueError, match="valid"):
        pseudo_gt_l1_loss(pred, pred.detach(), torch.ones(2, 3, dtype=torch.bool))


def test_count_masks_per_root_by_hand():
    coarse_ids = torch.tensor([0, 0, 0, 1, 1, 2])
    point_mask_ids = torch.tensor(
        [
            [4, 7, 7, 2, 2, -1],  # view 0: root 0 sees masks {4, 7}, root 1 {2}, root 2 none
            [4, 5, 6, 2, 3, -1],  # view 1: root 0 {4, 5, 6}, root 1 {2, 3}, root 2 none
        ]
    )
    counts = count_masks_per_root(coarse_ids, point_mask_ids, num_roots=4)
    assert counts.tolist() == [3, 2, 0, 0]  # max over views; root 3 has no Gaussian
    assert adaptive_k2_per_root(counts, k2=2).tolist() == [2, 2, 1, 1]
    assert count_masks_per_root(coarse_ids, torch.full((2, 6), -1), 3).tolist() == [0, 0, 0]


def test_count_masks_per_root_matches_loop():
    gen = torch.Generator().manual_seed(0)
    coarse_ids = torch.randint(0, 5, (200,), generator=gen)
    ids = torch.randint(-1, 9, (4, 200), generator=gen)
    counts = count_masks_per_root(coarse_ids, ids, 5)
    for r in range(5):
        per_view = [len(set(ids[v, coarse_ids == r].tolist()) - {-1}) for v in range(4)]
        assert counts[r] == max(per_view)


def test_bad_inputs_raise():
    feat, xyz, obj, _ = two_objects_two_parts()
    with pytest.raises(ValueError, match=r"xyz must be \[N, 3\]"):
        fit_coarse(feat, xyz[:, :2])
    with pytest.raises(ValueError, match="k must be >= 1"):
        fit_coarse(feat, xyz, k1=0)
    with pytest.raises(ValueError, match="coarse_ids"):
        fit_fine(feat, obj[:-1])
    with pytest.raises(ValueError, match="k2 must be >= 1"):
        fit_fine(feat, obj, k2_per_root=0)
    with pytest.raises(ValueError, match="num_roots"):
        fit_fine(feat, obj, k2_per_root=torch.tensor([2, 2]), num_roots=3)


# ---- the official code's rules, by hand --------------------------------------------------------------------


def test_coarse_reference_rule_by_hand():
    """fit_coarse's defaults are the reference's cluster_assign(mode="root"): points [f, pos_weight * xyz], Lloyd
    from the given centres, an empty cluster's centre at the origin, a final assignment.

    Four Gaussians (C = 1), pos_weight 0.5: points (f, 0.5 x): p0 (0, 0), p1 (0.2, 0), p2 (1, 2), p3 (1.2, 2);
    start c0 = p0, c1 = (10, 10, ...) far away. Iteration 1: everything on c0 -> c0 = (0.6, 1), c1 empty -> 0.
    Iteration 2: p0, p1 go to c1 = 0 -> c1 = (0.1, 0), c0 = (1.1, 2); then a fixed point."""
    feat = torch.tensor([[0.0], [0.2], [1.0], [1.2]])
    xyz = torch.tensor([[0.0, 0, 0], [0, 0, 0], [4, 0, 0], [4, 0, 0]])
    init = torch.tensor([[0.0, 0, 0, 0], [10.0, 10, 10, 10]])
    res = fit_coarse(feat, xyz, k1=2, pos_weight=0.5, init_centers=init)
    assert res.labels.tolist() == [1, 1, 0, 0]
    torch.testing.assert_close(res.centers, torch.tensor([[1.1, 2.0, 0, 0], [0.1, 0.0, 0, 0]]))
    # random Gaussians start it: with k1 = N every point is its own centre
    own = fit_coarse(feat, xyz, k1=4, pos_weight=0.5, seed=3)
    assert sorted(own.labels.tolist()) == [0, 1, 2, 3]


def test_to_source_frame_undoes_the_dataparser():
    """x' = s (R x + t) with R a 90 degree turn about z, t = (1, 2, 3), s = 2: x = (1, 0, 0) -> R x = (0, 1, 0),
    + t = (1, 3, 3), x 2 = (2, 6, 6); to_source_frame gives back (1, 0, 0)."""
    R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T = torch.cat([R, torch.tensor([[1.0], [2.0], [3.0]])], dim=1)
    back = to_source_frame(torch.tensor([[2.0, 6.0, 6.0]]), T, 2.0)
    torch.testing.assert_close(back, torch.tensor([[1.0, 0.0, 0.0]]))
    torch.testing.assert_close(to_source_frame(torch.tensor([[2.0, 6.0, 6.0]]), None, 2.0), torch.tensor([[1.0, 3, 3]]))
    with pytest.raises(ValueError, match="positive"):
        to_source_frame(torch.zeros(1, 3), None, 0.0)


def _two_root_book(fine_centers, fine_ids, valid):
    """Roots: Gaussians 0-2 in root 0, 3-4 in root 1 (C = 1, k2 = 2)."""
    coarse_ids = torch.tensor([0, 0, 0, 1, 1])
    book = TwoLevelCodebook(torch.zeros(2, 4), coarse_ids, feature_dim=1)
    from oig_nerfstudio.model.kmeans import SegmentedKMeansResult

    return book.with_fine(SegmentedKMeansResult(fine_centers, fine_ids, valid))


def test_fit_fine_root_reassigns_one_root_by_hand():
    """The reference's cluster_assign(mode="leaf", selected_leaf=0): root 0's members f = 0, 0.1, 1 against its
    slots (0, 5) (slot 1 a random Gaussian of root 1). Iteration 1: all on slot 0 -> 0.3667, slot 1 empty -> 0.
    Iteration 2: 0 and 0.1 go to slot 1 -> 0.05, 1 stays -> 1.0; then a fixed point. Root 1 is untouched."""
    feat = torch.tensor([[0.0], [0.1], [1.0], [5.0], [5.2]])
    centers = torch.tensor([[[0.0], [5.0]], [[5.0], [5.2]]])
    book = _two_root_book(centers, torch.tensor([0, 0, 0, 0, 1]), torch.ones(2, 2, dtype=torch.bool))
    out = fit_fine_root(book, feat, root=0, iters=5)
    torch.testing.assert_close(out.fine_centers[0], torch.tensor([[1.0], [0.05]]))
    assert out.fine_ids.tolist() == [1, 1, 0, 0, 1]
    torch.testing.assert_close(out.fine_centers[1], centers[1])
    # leaves are renumbered compactly in (root, slot) order: (0,0), (0,1), (1,0), (1,1)
    assert out.leaf_ids.tolist() == [1, 1, 0, 2, 3]
    torch.testing.assert_close(out.leaf_features()[:, 0], torch.tensor([0.05, 0.05, 1.0, 5.0, 5.2]))
    # one iteration: the final assignment to (0.3667, 0)
    one = fit_fine_root(book, feat, root=0, iters=1)
    assert one.fine_ids.tolist()[:3] == [1, 1, 0]
    torch.testing.assert_close(one.fine_centers[0, :, 0], torch.tensor([1.1 / 3, 0.0]))
    # a root whose adaptive k2 gives it one slot keeps one
    single = _two_root_book(centers, torch.tensor([0, 0, 0, 0, 1]), torch.tensor([[True, False], [True, True]]))
    assert fit_fine_root(single, feat, root=0).fine_ids.tolist()[:3] == [0, 0, 0]


def test_init_fine_random_slots_are_random_gaussians_and_labels_the_nearest():
    gen = torch.Generator().manual_seed(0)
    feat = torch.rand(40, 6, generator=gen)
    coarse_ids = torch.arange(40) % 4
    res = init_fine_random(feat, coarse_ids, torch.tensor([1, 2, 3, 3]), k2=3, num_roots=4, seed=5)
    assert res.valid.tolist() == [[True, False, False], [True, True, False], [True] * 3, [True] * 3]
    chosen = res.centers[res.valid]
    # every valid slot holds the feature of a Gaussian of ANY root, all distinct (12 slots <= 40 Gaussians)
    match = (chosen.unsqueeze(1) - feat.unsqueeze(0)).abs().amax(-1) < 1e-7
    assert match.sum(1).tolist() == [1] * 9 and len(set(match.float().argmax(1).tolist())) == 9
    assert any(int(coarse_ids[int(j)]) != r for j, r in zip(match.float().argmax(1), res.valid.nonzero()[:, 0]))
    assert torch.all(res.centers[~res.valid] == 0)
    # every Gaussian on the nearest valid slot of its own root (no iteration)
    for i in range(40):
        r = int(coarse_ids[i])
        d = (res.centers[r] - feat[i]).square().sum(-1).masked_fill(~res.valid[r], float("inf"))
        assert int(res.labels[i]) == int(d.argmin())
    again = init_fine_random(feat, coarse_ids, torch.tensor([1, 2, 3, 3]), k2=3, num_roots=4, seed=5)
    assert torch.equal(again.centers, res.centers)


def test_pseudo_gt_table_by_hand():
    """C = 2 on a 3x3 view:
        mask 0: (0, 0), (0.2, 0)                    -> mean (0.1, 0), variance (0.01 + 0) / 2 = 0.005: kept
        mask 1: (0, 0), (0.4, 0)                    -> variance (0.04 + 0) / 2 = 0.02 > 0.006: dropped (row 0)
        mask 2: (0, 0), (1, 0), (0, 1), (1, 1)      -> variance 0.25, but 4 > 0.8 x 4 (the largest): kept
        one pixel without a mask -> 0
    (the channel SUM of mask 0's variance, 0.01, would drop it)."""
    feat = torch.tensor([
        [[0.0, 0.0], [0.2, 0.0], [0.0, 0.0]],
        [[0.4, 0.0], [0.0, 0.0], [1.0, 0.0]],
        [[0.0, 1.0], [1.0, 1.0], [9.0, 9.0]],
    ])
    mask = torch.tensor([[0, 0, 1], [1, 2, 2], [2, 2, -1]])
    table, keep = pseudo_gt_table(feat, mask, 3)
    assert keep.tolist() == [True, False, True]
    torch.testing.assert_close(table, torch.tensor([[0.1, 0.0], [0.0, 0.0], [0.5, 0.5]]))
    pseudo, inside = pseudo_gt_from_table(table, mask)
    torch.testing.assert_close(pseudo[0, 1], torch.tensor([0.1, 0.0]))
    torch.testing.assert_close(pseudo[1, 0], torch.tensor([0.0, 0.0]))  # dropped mask
    torch.testing.assert_close(pseudo[2, 2], torch.tensor([0.0, 0.0]))  # no mask
    torch.testing.assert_close(pseudo[2, 1], torch.tensor([0.5, 0.5]))
    assert inside.sum() == 8
    _, keep_all = pseudo_gt_table(feat, mask, 3, max_variance=float("inf"))
    assert keep_all.tolist() == [True, True, True]
    with pytest.raises(ValueError, match="rebuild"):
        pseudo_gt_from_table(table[:2], mask)


def test_masked_pixel_loss_on_2x2_with_one_pixel_under_alpha_07():
    """alpha [[0.9, 0.8], [0.6, 0.75]]: the pixel at 0.6 is not supervised. pred (0.5, 0.5) everywhere;
    pseudo (0, 0), (1, 0.5) / (0.5, 0.5), (0.5, 1). Channel-summed L1 per kept pixel: 1.0, 0.5, 0.5 -> 2 / 3
    (not / 4 pixels, not / (3 x 2) values); L2: 0.5, 0.25, 0.25 -> 1 / 3."""
    alpha = torch.tensor([[0.9, 0.8], [0.6, 0.75]])
    pred = torch.full((2, 2, 2), 0.5, requires_grad=True)
    pseudo = torch.tensor([[[0.0, 0.0], [1.0, 0.5]], [[9.0, 9.0], [0.5, 1.0]]])
    keep = alpha > 0.7
    l1 = masked_pixel_loss(pred, pseudo, keep, "l1")
    assert l1.item() == pytest.approx(2.0 / 3.0)
    assert masked_pixel_loss(pred, pseudo, keep, "l2").item() == pytest.approx(1.0 / 3.0)
    l1.backward()
    assert torch.all(pred.grad[1, 0] == 0)
    assert pred.grad[0, 0].tolist() == pytest.approx([1 / 3, 1 / 3])
    none = masked_pixel_loss(pred, pseudo, torch.zeros(2, 2, dtype=torch.bool))
    assert none.item() == 0.0 and none.requires_grad
    with pytest.raises(ValueError, match="form"):
        masked_pixel_loss(pred, pseudo, keep, "huber")


def test_rendered_leaf_features_of_a_raw_codebook():
    feat = torch.tensor([[3.0, 4.0], [0.0, 2.0]])
    book = TwoLevelCodebook(torch.zeros(1, 5), torch.tensor([0, 0]), feature_dim=2)
    from oig_nerfstudio.model.kmeans import SegmentedKMeansResult

    book = book.with_fine(SegmentedKMeansResult(feat.reshape(1, 2, 2), torch.tensor([0, 1]), torch.ones(1, 2, dtype=torch.bool)))
    torch.testing.assert_close(book.rendered_leaf_features(), torch.tensor([[0.8, 0.9], [0.5, 1.0]]))
