"""Tests of oig_nerfstudio.model.codebook (stage 2: two-level codebook, STE, pseudo-GT loss)."""

import pytest
import torch

from oig_nerfstudio.model.codebook import (
    TwoLevelCodebook,
    adaptive_k2_per_root,
    coarse_points,
    count_masks_per_root,
    fit_coarse,
    fit_fine,
    fit_two_level_codebook,
    pseudo_gt_feature_map,
    pseudo_gt_l1_loss,
    quantize,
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
    book = fit_two_level_codebook(feat, xyz, k1=2, k2=2, pos_weight=1.0, iters=20)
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
    res = fit_coarse(feat, xyz, k1=2, pos_weight=0.5, iters=20)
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
    fine = fit_fine(feat, coarse_ids, k2_per_root=k2_per_root, k2=3, iters=20, seed=4)
    assert fine.centers.shape == (2, 3, 6)
    assert fine.valid.tolist() == [[True, False, False], [True, True, False]]
    direct = segmented_kmeans(feat, coarse_ids, torch.tensor([1, 2]), 3, iters=20, seed=4)
    assert torch.equal(fine.labels, direct.labels)
    book = TwoLevelCodebook(torch.zeros(2, 9), coarse_ids, feature_dim=6).with_fine(fine)
    assert book.num_leaves == 3
    assert same_partition(book.leaf_ids[obj == 1], part[obj == 1])
    # an int k2_per_root larger than the members is capped by them
    few = fit_fine(feat[:3], torch.tensor([0, 0, 1]), k2_per_root=10)
    assert few.valid.sum(1).tolist() == [2, 1]


def test_warm_start_keeps_a_converged_fit():
    feat, xyz, _, _ = two_objects_two_parts(seed=3)
    first = fit_coarse(feat, xyz, k1=2, iters=20)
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
