"""Tests of oig_nerfstudio.model.instance_losses (stage 1: L_s and L_c), values worked out by hand."""

import math

import pytest
import torch

from oig_nerfstudio.model.instance_losses import (
    instance_stage_losses,
    inter_mask_contrastive_loss,
    intra_mask_smoothing_loss,
    mask_mean_features,
    rank_weights,
)

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
]


def map_2x3(device="cpu"):
    """A 2x3 map, C = 2, masks 0 and 3 (ids 1, 2 have no pixels), one -1 pixel.

    feat:                      mask:
        [0,0] [1,0] [0,2]          0  0  3
        [2,0] [5,5] [0,4]          0 -1  3
    mask 0 = {[0,0], [1,0], [2,0]} -> mean [1, 0], 3 pixels
    mask 3 = {[0,2], [0,4]}        -> mean [0, 3], 2 pixels
    pixel [5,5] is unmasked and must not matter.
    """
    feat = torch.tensor(
        [[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]], [[2.0, 0.0], [5.0, 5.0], [0.0, 4.0]]], device=device
    )
    mask = torch.tensor([[0, 0, 3], [0, -1, 3]], device=device)
    return feat, mask


def map_4x4():
    """A 4x4 map, C = 1, three masks and a -1 block.

    mask:          feat:
        0 0 1 1        0 2 5 5
        0 0 1 1        0 2 5 5
        2 2 -1 -1      3 9 7 7
        2 2 -1 -1      3 9 7 7
    mask 0 = {0,2,0,2} mean 1; mask 1 = {5,5,5,5} mean 5; mask 2 = {3,9,3,9} mean 6.
    """
    mask = torch.tensor([[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, -1, -1], [2, 2, -1, -1]])
    feat = torch.tensor([[0, 2, 5, 5], [0, 2, 5, 5], [3, 9, 7, 7], [3, 9, 7, 7]], dtype=torch.float32).unsqueeze(-1)
    return feat, mask


@pytest.mark.parametrize("device", DEVICES)
def test_mask_mean_features_with_gaps_and_unmasked_pixels(device):
    feat, mask = map_2x3(device)
    # the reference counts every id 0..3: ids 1, 2 own no pixel, mean 0, count 0
    means, counts, ids = mask_mean_features(feat, mask)
    torch.testing.assert_close(means, torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 3.0]], device=device))
    assert counts.tolist() == [3, 0, 0, 2] and ids.tolist() == [0, 1, 2, 3]
    means, counts, ids = mask_mean_features(feat, mask, pixelless_ids="skip")
    torch.testing.assert_close(means, torch.tensor([[1.0, 0.0], [0.0, 3.0]], device=device))
    assert counts.tolist() == [3, 2]
    assert ids.tolist() == [0, 3]  # skip: ids 1, 2 own no pixel, no row for them


def test_mask_mean_features_4x4():
    feat, mask = map_4x4()
    means, counts, ids = mask_mean_features(feat, mask)
    torch.testing.assert_close(means, torch.tensor([[1.0], [5.0], [6.0]]))
    assert counts.tolist() == [4, 4, 4] and ids.tolist() == [0, 1, 2]


def test_mask_mean_features_matches_loop_on_random_c6():
    gen = torch.Generator().manual_seed(0)
    feat = torch.rand(7, 9, 6, generator=gen)
    mask = torch.randint(-1, 5, (7, 9), generator=gen) * 2  # ids -2(-> none), 0, 2, 4, 6, 8
    mask[mask < 0] = -1
    means, counts, ids = mask_mean_features(feat, mask, pixelless_ids="skip")
    for row, i in enumerate(ids.tolist()):
        sel = mask == i
        torch.testing.assert_close(means[row], feat[sel].mean(0))
        assert counts[row] == sel.sum()
    assert set(ids.tolist()) == set(mask[mask >= 0].unique().tolist())
    means, counts, ids = mask_mean_features(feat, mask)  # count: the odd ids too, mean 0
    assert ids.tolist() == list(range(int(mask.max()) + 1))
    assert torch.all(means[1::2] == 0) and torch.all(counts[1::2] == 0)


def test_smoothing_mean_l2_by_hand():
    feat, mask = map_2x3()
    # mask 0: ||[0,0]-[1,0]|| = 1, ||[1,0]-[1,0]|| = 0, ||[2,0]-[1,0]|| = 1 -> per-mask mean 2/3
    # mask 3: ||[0,2]-[0,3]|| = 1, ||[0,4]-[0,3]|| = 1                     -> per-mask mean 1
    # release form: mean over masks; ids 1 and 2 own no pixel and count with 0 (the reference's pixel count
    # clamped to 1): (2/3 + 0 + 0 + 1) / 4 = 5/12; counting only ids with pixels: (2/3 + 1) / 2 = 5/6
    loss = intra_mask_smoothing_loss(feat, mask, form="mean_l2")
    assert loss.item() == pytest.approx(5.0 / 12.0)
    skip = intra_mask_smoothing_loss(feat, mask, form="mean_l2", pixelless_ids="skip")
    assert skip.item() == pytest.approx(5.0 / 6.0)
    # 4x4: mask 0 distances all 1, mask 1 all 0, mask 2 all 3 -> (1 + 0 + 3) / 3
    feat4, mask4 = map_4x4()
    assert intra_mask_smoothing_loss(feat4, mask4).item() == pytest.approx(4.0 / 3.0)


def test_smoothing_mean_squared_by_hand():
    feat, mask = map_2x3()
    # squared distances 1, 0, 1 (mask 0) and 1, 1 (mask 3): paper L_s = 4, over 5 masked pixels
    assert intra_mask_smoothing_loss(feat, mask, form="mean_squared").item() == pytest.approx(0.8)
    feat4, mask4 = map_4x4()
    # 4 * 1^2 + 4 * 0 + 4 * 3^2 = 40 over 12 masked pixels
    assert intra_mask_smoothing_loss(feat4, mask4, form="mean_squared").item() == pytest.approx(10.0 / 3.0)


def test_smoothing_gradient_ignores_unmasked_pixels():
    feat, mask = map_2x3()
    feat.requires_grad_(True)
    intra_mask_smoothing_loss(feat, mask, form="mean_squared").backward()
    # d/dx_p sum_p ||x_p - mean||^2 / P = 2 (x_p - mean) / P (the mean's own terms cancel), P = 5
    expected = torch.tensor(
        [[[-0.4, 0.0], [0.0, 0.0], [0.0, -0.4]], [[0.4, 0.0], [0.0, 0.0], [0.0, 0.4]]]
    )
    torch.testing.assert_close(feat.grad, expected)
    assert torch.all(feat.grad[1, 1] == 0)  # the -1 pixel gets no gradient


def test_smoothing_single_pixel_mask_has_finite_gradient():
    feat = torch.rand(2, 2, 6, requires_grad=True)
    mask = torch.tensor([[0, 1], [1, -1]])  # mask 0 has one pixel: distance exactly 0
    loss = intra_mask_smoothing_loss(feat, mask, form="mean_l2")
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(feat.grad).all()


def test_smoothing_no_masked_pixel_is_differentiable_zero():
    feat = torch.rand(3, 4, 6, requires_grad=True)
    mask = torch.full((3, 4), -1)
    for form in ("mean_l2", "mean_squared"):
        loss = intra_mask_smoothing_loss(feat, mask, form=form)
        assert loss.item() == 0.0
        loss.backward()
        assert torch.all(feat.grad == 0)


def test_contrastive_by_hand_two_masks():
    means = torch.tensor([[1.0, 0.0], [0.0, 3.0]])  # the 2x3 map's means: d^2 = 1 + 9 = 10
    # the paper: m = 2, 1 / (m (m + 1)) = 1/6, two ordered pairs, no weights
    paper = dict(rank_weighted=False, normalization="paper")
    assert inter_mask_contrastive_loss(means, "inverse_square", **paper).item() == pytest.approx(2 * (1 / 10) / 6)
    assert inter_mask_contrastive_loss(means, **paper).item() == pytest.approx(2 * (1 / 11) / 6)  # 1/33
    # the default (reference): 1 / (m (m - 1)) = 1/2; each row's only pair ranks r = 1 = m - 1: weight 1
    assert inter_mask_contrastive_loss(means).item() == pytest.approx(2 * (1 / 11) / 2)


def test_contrastive_by_hand_three_masks():
    feat, mask = map_4x4()
    means, _, _ = mask_mean_features(feat, mask)  # 1, 5, 6: d^2 = 16 (0,1), 25 (0,2), 1 (1,2)
    # the paper, m = 3: normalisation 1 / (m (m + 1)) = 1 / 12, no weights
    paper = dict(rank_weighted=False, normalization="paper")
    expected_paper = 2 * (1 / 16 + 1 / 25 + 1 / 1) / 12
    expected_unweighted = 2 * (1 / 17 + 1 / 26 + 1 / 2) / 12
    assert inter_mask_contrastive_loss(means, "inverse_square", **paper).item() == pytest.approx(expected_paper)
    assert inter_mask_contrastive_loss(means, "inverse_square_plus_one", **paper).item() == pytest.approx(
        expected_unweighted)


def test_contrastive_rank_weights_by_hand_three_masks():
    """The reference's L_c (OpenGaussian's separation_loss): kernel 1 / (d^2 + 1), normalised by
    m (m - 1) = 6, each pair weighted by the rank of its kernel within its row (ascending, the zero
    diagonal first): the r-th (r = 1, 2) off-diagonal kernel weighs 0.1 + 0.9 r / (m - 1), so 0.55 and 1.
    After the switch (5k steps into the instance stage) weights under 0.9 become 0.1.

    Means 1, 5, 6 (C = 1): d^2 = 16 (0,1), 25 (0,2), 1 (1,2); kernels 1/17, 1/26, 1/2.
        row 0: 1/26 (r=1, 0.55), 1/17 (r=2, 1)     after: 0.1, 1
        row 1: 1/17 (r=1, 0.55), 1/2  (r=2, 1)     after: 0.1, 1
        row 2: 1/26 (r=1, 0.55), 1/2  (r=2, 1)     after: 0.1, 1
    """
    means = torch.tensor([[1.0], [5.0], [6.0]])
    before = (0.55 / 26 + 1 / 17 + 0.55 / 17 + 1 / 2 + 0.55 / 26 + 1 / 2) / 6
    after = (0.1 / 26 + 1 / 17 + 0.1 / 17 + 1 / 2 + 0.1 / 26 + 1 / 2) / 6
    assert inter_mask_contrastive_loss(means).item() == pytest.approx(before)
    assert inter_mask_contrastive_loss(means, late_rank_weights=True).item() == pytest.approx(after)
    kernel = 1.0 / (torch.tensor([[0.0, 16, 25], [16, 0, 1], [25, 1, 0]]) + 1.0) * (1 - torch.eye(3))
    torch.testing.assert_close(rank_weights(kernel), torch.tensor([[0.1, 1.0, 0.55], [0.55, 0.1, 1.0],
                                                                    [0.55, 1.0, 0.1]]))
    # four masks: r = 1, 2, 3 -> 0.4, 0.7, 1.0 before, 0.1, 0.1, 1.0 after (the diagonal ranks 0: 0.1)
    means4 = torch.tensor([[0.0], [1.0], [3.0], [7.0]])
    k4 = 1.0 / ((means4 - means4.T).square() + 1.0) * (1 - torch.eye(4))
    w = rank_weights(k4)
    assert w[0].tolist() == pytest.approx([0.1, 1.0, 0.7, 0.4])  # row 0: mask 1 closest, mask 3 farthest
    assert rank_weights(k4, late=True)[0].tolist() == pytest.approx([0.1, 1.0, 0.1, 0.1])


def test_mask_means_over_alpha_above_07_by_hand():
    """The reference takes each mask's mean over mask ∩ (rendered alpha > 0.7); the smoothing distances
    still run over all the mask's pixels; a mask without such a pixel gets the mean 0 (clamp(min=1)).

    One row, C = 1:
        feature   0     2     4     1     1
        alpha     0.65  0.75  0.9   0.5   0.6
        mask      0     0     0     1     1
    mask 0: pixel at 0.65 out, 0.75 in -> mean (2 + 4) / 2 = 3 (all pixels: 2);
            L2 distances 3, 1, 1 -> per-mask 5/3
    mask 1: no pixel above 0.7 -> mean 0; distances 1, 1 -> per-mask 1
    L_s (mean over masks) = (5/3 + 1) / 2 = 4/3
    L_c: d^2 = 9, kernel 1/10 both ways, weight 1 (m = 2), over m (m - 1) = 2 -> 0.1
    """
    feat = torch.tensor([[[0.0], [2.0], [4.0], [1.0], [1.0]]])
    alpha = torch.tensor([[0.65, 0.75, 0.9, 0.5, 0.6]])
    mask = torch.tensor([[0, 0, 0, 1, 1]])
    valid = alpha > 0.7
    means, counts, _ = mask_mean_features(feat, mask, valid)
    assert means.flatten().tolist() == [3.0, 0.0] and counts.tolist() == [3, 2]
    assert intra_mask_smoothing_loss(feat, mask, valid=valid).item() == pytest.approx(4 / 3)
    ls, lc = instance_stage_losses(feat, mask, valid=valid)
    assert ls.item() == pytest.approx(4 / 3) and lc.item() == pytest.approx(0.1)
    # without the alpha restriction (the paper): mask 0's mean 2, distances 2, 0, 2; mask 1's mean 1
    assert intra_mask_smoothing_loss(feat, mask).item() == pytest.approx((4 / 3 + 0) / 2)
    # the gradient of the means reaches only the valid pixels (the 0.65 pixel only through its own distance)
    g = feat.clone().requires_grad_(True)
    mask_mean_features(g, mask, valid)[0].sum().backward()
    assert g.grad.flatten().tolist() == [0.0, 0.5, 0.5, 0.0, 0.0]


def test_pixelless_ids_count_as_masks_with_mean_zero_by_hand():
    """The reference one-hot encodes the ids 0..max of the view's map, so an id owning no pixel is a mask with
    mean 0 (its pixel count clamped to 1): it enters L_c's pairs and its N (N - 1), and L_s's mean over masks.

    One row, C = 1: features 0 2 3 3, ids 0 0 2 2 (id 1 owns no pixel):
        means m0 = 1, m1 = 0, m2 = 3
        L_s: mask 0 distances 1, 1 -> 1; id 1 -> 0; mask 2 -> 0;  mean over 3: 1/3   (skipping id 1: 1/2)
        L_c: d^2 (0,1) = 1, (0,2) = 4, (1,2) = 9: kernels 1/2, 1/5, 1/10; in each row the smaller kernel
             ranks 1 (weight 0.1 + 0.9 / 2 = 0.55), the larger 2 (weight 1):
             row 0: 1/2 + 0.55/5, row 1: 1/2 + 0.55/10, row 2: 1/5 + 0.55/10  -> 1.42 / (3 x 2)
             (skipping id 1: 2 x 1/5 / (2 x 1) = 0.2)
    """
    feat = torch.tensor([[[0.0], [2.0], [3.0], [3.0]]])
    mask = torch.tensor([[0, 0, 2, 2]])
    ls, lc = instance_stage_losses(feat, mask)
    assert ls.item() == pytest.approx(1 / 3) and lc.item() == pytest.approx(1.42 / 6)
    ls, lc = instance_stage_losses(feat, mask, pixelless_ids="skip")
    assert ls.item() == pytest.approx(1 / 2) and lc.item() == pytest.approx(0.2)
    with pytest.raises(ValueError, match="pixelless_ids"):
        instance_stage_losses(feat, mask, pixelless_ids="drop")


def _official_level_losses(seg, level, feat_chw, alpha, iteration=30001):
    """The official code's stage-1 losses of one view, re-implemented step by step from OpenGaussian's /
    OpenInsGaussian's ``train.py`` (``cohesion_loss``, ``separation_loss``) and ``utils/opengs_utlis.py``
    (``get_SAM_mask_and_feat``, ``mask_feature_mean`` with an image mask), on LangSplat's ``[4, H, W]`` map of
    global ids: the level's ids shifted by the previous level's largest + 1, -1 kept, + 1, one-hot over
    0..max, the id-0 plane (unmasked pixels) dropped. Returns (L_c, L_s, the level's ids as a map, -1 none)."""
    import torch.nn.functional as F

    mask_id = seg[level].clone()
    if level > 0:
        mask_id = mask_id - (seg[level - 1].max() + 1)
    if mask_id.min() < 0:
        mask_id = mask_id.clamp_min(-1)
    mask_id = mask_id + 1
    one_hot = F.one_hot(mask_id.long(), num_classes=int(mask_id.max()) + 1)
    mask_bool = one_hot.permute(2, 0, 1)[1:]  # [N, H, W]
    image_mask = (alpha > 0.7).float()
    n, c = mask_bool.shape[0], feat_chw.shape[0]
    feat_x = feat_chw.unsqueeze(0).expand(n, *feat_chw.shape)
    masks_x = mask_bool.unsqueeze(1).expand(-1, c, -1, -1)
    image_x = image_mask.unsqueeze(0).expand(n, c, -1, -1)
    counts = (masks_x * image_x).sum(dim=(2, 3)).clamp(min=1)
    means = (feat_x * masks_x.float() * image_x).sum(dim=[2, 3]) / counts  # [N, C]
    # cohesion_loss
    masked = feat_x * mask_bool.unsqueeze(1)
    dist = (masked - means.unsqueeze(-1).unsqueeze(-1)).norm(p=2, dim=1) * mask_bool
    ls = (dist.sum(dim=[1, 2]) / mask_bool.sum(dim=[1, 2]).clamp(min=1)).mean()
    # separation_loss
    d2 = (means.unsqueeze(1).expand(-1, n, -1) - means.unsqueeze(0).expand(n, -1, -1)).pow(2).sum(2)
    inverse = 1.0 / (d2 + 1)
    inverse.masked_fill_(torch.eye(n).bool(), 0)
    weight = (inverse.argsort().argsort().float() / (n - 1)) * (1.0 - 0.1) + 0.1
    if iteration > 35_000:
        weight[weight < 0.9] = 0.1
    lc = (inverse * weight).sum() / (n * (n - 1))
    return lc, ls, mask_id - 1


@pytest.mark.parametrize("iteration", [30001, 36000])
def test_losses_equal_the_official_code_with_pixelless_ids(iteration):
    """On a LangSplat-style map whose level has three ids without a pixel (two inside its range, one where the
    previous level's last id owns no pixel, which shifts the range), the losses equal the official code's
    (re-implemented above), before and after the rank-weight switch; counting only the ids with pixels does not."""
    g = torch.Generator().manual_seed(2)
    H, W = 20, 24
    seg = torch.full((4, H, W), -1, dtype=torch.long)
    seg[2] = torch.randint(0, 9, (H, W), generator=g)  # level m: global rows 0..9, row 9 owns no pixel
    whole = torch.randint(10, 17, (H, W), generator=g)  # level l: global rows 10..16
    whole[(whole == 12) | (whole == 14)] = 15  # rows 12 and 14 own no pixel
    whole[torch.rand(H, W, generator=g) < 0.1] = -1
    seg[3] = whole
    feat = torch.rand(6, H, W, generator=g) * 0.3 + torch.rand(6, 1, 1, generator=g)
    alpha = torch.rand(H, W, generator=g)
    ref_c, ref_s, ids = _official_level_losses(seg, 3, feat, alpha, iteration)
    assert sorted(set(ids[ids >= 0].tolist())) == [1, 2, 4, 6, 7]  # shifted by 9: ids 0, 3, 5 own no pixel
    late = iteration > 35_000
    ls, lc = instance_stage_losses(feat.permute(1, 2, 0), ids, valid=alpha > 0.7, late_rank_weights=late)
    torch.testing.assert_close(lc, ref_c)
    torch.testing.assert_close(ls, ref_s)
    ls_skip, lc_skip = instance_stage_losses(feat.permute(1, 2, 0), ids, valid=alpha > 0.7, late_rank_weights=late,
                                             pixelless_ids="skip")
    assert abs(float(lc_skip) - float(ref_c)) > 1e-3 and abs(float(ls_skip) - float(ref_s)) > 1e-3


def test_contrastive_fewer_than_two_masks_is_differentiable_zero():
    for m in (0, 1):
        means = torch.rand(m, 6, requires_grad=True)
        loss = inter_mask_contrastive_loss(means)
        assert loss.item() == 0.0
        loss.backward()
        assert means.grad is not None and torch.all(means.grad == 0)


@pytest.mark.parametrize("form", ["inverse_square_plus_one", "inverse_square"])
def test_contrastive_coinciding_means_finite(form):
    means = torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.0, 1.0]], requires_grad=True)
    loss = inter_mask_contrastive_loss(means, form, eps=1e-2, rank_weighted=False, normalization="paper")
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(means.grad).all()
    # pair (0, 1) contributes 1/max(0, eps) = 100 (paper) or 1/(0 + 1) = 1 (release); d^2 = 0.5 to mask 2
    per_pair = 100.0 if form == "inverse_square" else 1.0
    other = 1 / 0.5 if form == "inverse_square" else 1 / 1.5
    assert loss.item() == pytest.approx(2 * (per_pair + 2 * other) / 12)


def test_contrastive_gradient_pushes_means_apart():
    means = torch.tensor([[0.4, 0.5], [0.6, 0.5]], requires_grad=True)
    inter_mask_contrastive_loss(means).backward()
    # gradient descent moves mask 0 left and mask 1 right
    assert means.grad[0, 0] > 0 and means.grad[1, 0] < 0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("smooth_form", ["mean_l2", "mean_squared"])
@pytest.mark.parametrize("contrast_form", ["inverse_square_plus_one", "inverse_square"])
@pytest.mark.parametrize("variant", ["reference", "reference_late", "paper"])
def test_one_pass_losses_match_the_separate_functions(device, smooth_form, contrast_form, variant):
    """instance_stage_losses (one pass, what training uses) gives the values and the gradient of the two
    separate losses (the reference), on a map with gaps in its ids and unmasked pixels."""
    g = torch.Generator().manual_seed(3)
    feat = torch.rand(60, 80, 6, generator=g).to(device)
    mask_map = torch.randint(-1, 9, (60, 80), generator=g)
    mask_map[mask_map == 4] = 7  # a gap: id 4 owns no pixel
    mask_map = mask_map.to(device)
    valid = (torch.rand(60, 80, generator=g) > 0.3).to(device) if variant != "paper" else None
    opts = dict(rank_weighted=variant != "paper", late_rank_weights=variant == "reference_late",
                normalization="paper" if variant == "paper" else "pairs")
    ref_feat = feat.clone().requires_grad_(True)
    ref_s = intra_mask_smoothing_loss(ref_feat, mask_map, form=smooth_form, valid=valid)
    ref_c = inter_mask_contrastive_loss(mask_mean_features(ref_feat, mask_map, valid)[0], form=contrast_form, **opts)
    (0.1 * ref_s + ref_c).backward()
    one_feat = feat.clone().requires_grad_(True)
    ls, lc = instance_stage_losses(one_feat, mask_map, smooth_form=smooth_form, contrast_form=contrast_form,
                                   valid=valid, rank_weighted=opts["rank_weighted"],
                                   late_rank_weights=opts["late_rank_weights"],
                                   contrast_normalization=opts["normalization"])
    (0.1 * ls + lc).backward()
    torch.testing.assert_close(ls, ref_s)
    torch.testing.assert_close(lc, ref_c)
    torch.testing.assert_close(one_feat.grad, ref_feat.grad)
    assert one_feat.grad.abs().sum() > 0
    # no masked pixel: two differentiable zeros
    ls, lc = instance_stage_losses(one_feat, torch.full_like(mask_map, -1))
    assert ls.item() == 0.0 and lc.item() == 0.0 and ls.requires_grad and lc.requires_grad


def test_bad_inputs_raise():
    feat, mask = map_2x3()
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        mask_mean_features(feat, mask[:, :2])
    with pytest.raises(ValueError, match="integer"):
        mask_mean_features(feat, mask.float())
    with pytest.raises(ValueError, match=r"\[H, W, C\]"):
        mask_mean_features(feat[0], mask)
    with pytest.raises(ValueError, match="form"):
        intra_mask_smoothing_loss(feat, mask, form="l1")
    with pytest.raises(ValueError, match="form"):
        instance_stage_losses(feat, mask, smooth_form="l1")
    with pytest.raises(ValueError, match="form"):
        inter_mask_contrastive_loss(torch.rand(3, 6), form="cosine")
    with pytest.raises(ValueError, match=r"\[M, C\]"):
        inter_mask_contrastive_loss(torch.rand(3))
    with pytest.raises(ValueError, match="normalization"):
        inter_mask_contrastive_loss(torch.rand(3, 6), normalization="m2")
    with pytest.raises(ValueError, match="rank_weighted"):
        inter_mask_contrastive_loss(torch.rand(3, 6), rank_weighted=False, late_rank_weights=True)
    with pytest.raises(ValueError, match="bool map"):
        mask_mean_features(feat, mask, valid=torch.ones(2, 3))
    with pytest.raises(ValueError, match="bool map"):
        instance_stage_losses(feat, mask, valid=torch.ones(3, 2, dtype=torch.bool))
    assert math.isfinite(inter_mask_contrastive_loss(torch.rand(4, 6)).item())


def test_smoothing_loss_backward_is_bit_reproducible_with_threads(several_torch_threads):
    """The per-pixel gather of each mask's mean is an ``index_select``: on a multi-threaded CPU,
    advanced indexing's backward (``index_put_`` accumulate) adds the ~50k pixels of a mask in a
    run-dependent order, so repeated backward passes differed in their last bits."""
    g = torch.Generator().manual_seed(0)
    feat = torch.rand(480, 640, 6, generator=g).requires_grad_(True)
    mask_map = torch.randint(-1, 6, (480, 640), generator=g)
    grads = []
    for _ in range(4):
        feat.grad = None
        intra_mask_smoothing_loss(feat, mask_map).backward()
        grads.append(feat.grad.clone())
    for later in grads[1:]:
        assert torch.equal(grads[0], later)


def _loop_reference_losses(feat, mask_map, smooth_form, contrast_form, valid=None, rank_weighted=False, late=False,
                           normalization="paper", pixelless_ids="skip"):
    """The losses written the obvious way, one mask at a time (the slow reference).

    The masks are the ids owning a pixel (``pixelless_ids="skip"``) or every id 0..max (``"count"``, the
    official code's one-hot: an id without pixels has the mean 0 and the smoothing term 0). Each mask's
    mean averages its pixels where ``valid`` (0 when it has none, as the official code's clamp(min=1));
    the smoothing runs over all its pixels. The rank weight of pair (a, b) is computed from the rank of
    b's kernel among row a's off-diagonal kernels, as the official code's ``0.1 + 0.9 r / (m - 1)`` in
    float32 (and < 0.9 -> 0.1 late)."""
    means, smooth_terms, squared_sum, pixels = [], [], 0.0, 0
    present = sorted(set(mask_map[mask_map >= 0].tolist()))
    for i in (present if pixelless_ids == "skip" else range(max(present) + 1)):
        pix = feat[mask_map == i]  # [n_i, C]
        if pix.shape[0] == 0:  # an id without pixels (counted): mean 0, nothing to smooth
            means.append(feat.new_zeros(feat.shape[-1]))
            smooth_terms.append(feat.sum() * 0.0)
            continue
        if valid is None:
            mean = pix.mean(0)
        else:
            inside = valid[mask_map == i]
            mean = pix[inside].sum(0) / max(int(inside.sum()), 1)
        means.append(mean)
        sq = (pix - mean).square().sum(-1)
        smooth_terms.append(torch.sqrt(sq + 1e-30).mean())
        squared_sum, pixels = squared_sum + sq.sum(), pixels + pix.shape[0]
    ls = squared_sum / pixels if smooth_form == "mean_squared" else torch.stack(smooth_terms).mean()
    m = len(means)

    def kernel(a, b):
        d2 = (means[a] - means[b]).square().sum()
        return 1.0 / (d2 + 1.0) if contrast_form == "inverse_square_plus_one" else 1.0 / d2.clamp_min(1e-2)

    lc = 0.0
    for a in range(m):
        row = {b: kernel(a, b) for b in range(m) if b != a}
        value = {b: float(k.detach()) for b, k in row.items()}
        for b, k in row.items():
            w = 1.0
            if rank_weighted:
                r = 1 + sum(1 for c, kc in value.items() if kc < value[b] or (kc == value[b] and c < b))
                w = float(torch.tensor(float(r)) / (m - 1) * (1.0 - 0.1) + 0.1)  # float32, as the official code
                if late and w < 0.9:
                    w = 0.1
            lc = lc + w * k
    return ls, lc / (m * (m + 1) if normalization == "paper" else m * (m - 1))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("smooth_form", ["mean_l2", "mean_squared"])
@pytest.mark.parametrize("ids", ["dense_with_gaps", "gaps_skipped", "sparse"])
@pytest.mark.parametrize("variant", ["reference", "reference_late", "paper"])
def test_one_pass_losses_match_a_loop_over_masks(device, smooth_form, ids, variant):
    """The slot-based statistics (no sort, no gather) against a per-mask loop: values and gradients, on
    a map with id gaps (counted as masks, the reference, or skipped) and unmasked pixels, and with ids far
    sparser than the pixels (10**9, skipped: the statistics number them densely first; counting them is
    refused); the reference's variant with alpha-restricted means (one mask without any valid pixel),
    rank weights and m (m - 1), before and after the switch."""
    g = torch.Generator().manual_seed(5)
    feat = torch.rand(30, 40, 6, generator=g, dtype=torch.float64)
    mask_map = torch.randint(-1, 7, (30, 40), generator=g)
    mask_map[mask_map == 2] = 5
    valid = None
    if variant != "paper":
        valid = torch.rand(30, 40, generator=g) > 0.3  # e.g. accumulation > 0.7
        valid[mask_map == 3] = False  # mask 3 has no valid pixel: its mean is 0
    if ids == "sparse":
        mask_map = torch.where(mask_map >= 0, mask_map * 10**9 + 3, -1)
    pixelless = "count" if ids == "dense_with_gaps" else "skip"
    if ids == "dense_with_gaps":
        mask_map[mask_map == 0] = 1  # a leading gap too: id 0 owns no pixel
    opts = dict(rank_weighted=variant != "paper", late=variant == "reference_late",
                normalization="paper" if variant == "paper" else "pairs")
    if ids == "sparse":
        with pytest.raises(ValueError, match="pixelless_ids='skip'"):
            instance_stage_losses(feat.to(device), mask_map.to(device))
    for form in ("inverse_square_plus_one", "inverse_square"):
        ref_feat = feat.clone().requires_grad_(True)
        ref_s, ref_c = _loop_reference_losses(ref_feat, mask_map, smooth_form, form, valid, **opts,
                                              pixelless_ids=pixelless)
        (0.1 * ref_s + ref_c).backward()
        one_feat = feat.clone().to(device).requires_grad_(True)
        ls, lc = instance_stage_losses(one_feat, mask_map.to(device), smooth_form=smooth_form, contrast_form=form,
                                       valid=None if valid is None else valid.to(device),
                                       rank_weighted=opts["rank_weighted"], late_rank_weights=opts["late"],
                                       contrast_normalization=opts["normalization"], pixelless_ids=pixelless)
        (0.1 * ls + lc).backward()
        torch.testing.assert_close(ls.cpu(), ref_s)
        torch.testing.assert_close(lc.cpu(), ref_c)
        torch.testing.assert_close(one_feat.grad.cpu(), ref_feat.grad)
        assert one_feat.grad[mask_map < 0].abs().max() == 0
    means, counts, got_ids = mask_mean_features(feat, mask_map, pixelless_ids="skip")
    assert got_ids.tolist() == sorted(set(mask_map[mask_map >= 0].tolist()))
    assert counts.tolist() == [int((mask_map == i).sum()) for i in got_ids.tolist()]


class _FakeModel:
    """What ``OpenInsGaussianModel.get_loss_dict`` reads in the instance stage (no Gaussians needed)."""

    training = True
    stage = "instance"

    def __init__(self, step, schedule, **config):
        from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModelConfig

        self.config = OpenInsGaussianModelConfig(**config)
        self.step, self.schedule = step, schedule

    def _batch_mask(self, batch, shape):
        return batch["ins_mask"]

    def _mask_layout(self, batch, mask):
        return None


@pytest.mark.parametrize("pretrained", [False, True])
def test_model_passes_the_reference_settings(monkeypatch, pretrained):
    """get_loss_dict: valid = rendered alpha > 0.7, rank weights on, the late weights from 5000 steps after the
    instance stage's start (not an absolute step), m (m - 1), the ids without pixels counted; the config fields
    change each of them."""
    from oig_nerfstudio.model import openinsgaussian as O
    from oig_nerfstudio.model.schedule import StageSchedule

    schedule = StageSchedule(30000, 40000, 50000, 70000)
    if pretrained:
        schedule = schedule.skip_rgb()  # the instance stage starts at step 0
    start = schedule.start_of("instance")
    seen = {}

    def spy(feat, mask, **kw):
        seen.update(kw)
        return feat.sum() * 0, feat.sum() * 0

    monkeypatch.setattr(O.il, "instance_stage_losses", spy)
    feat = torch.rand(1, 3, 6)
    outputs = {"instance_feature": feat, "accumulation": torch.tensor([[[0.65], [0.75], [0.9]]])}
    batch = {"ins_mask": torch.zeros(1, 3, dtype=torch.long)}
    O.OpenInsGaussianModel.get_loss_dict(_FakeModel(start + 4999, schedule), outputs, batch)
    assert seen["valid"].tolist() == [[False, True, True]]
    assert seen["rank_weighted"] is True and seen["late_rank_weights"] is False
    assert seen["contrast_normalization"] == "pairs"
    assert seen["pixelless_ids"] == "count"
    O.OpenInsGaussianModel.get_loss_dict(_FakeModel(start + 5000, schedule), outputs, batch)
    assert seen["late_rank_weights"] is True
    O.OpenInsGaussianModel.get_loss_dict(_FakeModel(start + 100, schedule, contrast_rank_switch_step=100), outputs, batch)
    assert seen["late_rank_weights"] is True
    O.OpenInsGaussianModel.get_loss_dict(_FakeModel(start + 10**6, schedule, contrast_rank_switch_step=-1,
                                                    instance_mean_alpha_threshold=None,
                                                    contrast_loss_normalization="paper"), outputs, batch)
    assert seen["late_rank_weights"] is False and seen["valid"] is None and seen["contrast_normalization"] == "paper"
    O.OpenInsGaussianModel.get_loss_dict(_FakeModel(start + 10**6, schedule, contrast_rank_weights=False),
                                         outputs, batch)
    assert seen["rank_weighted"] is False and seen["late_rank_weights"] is False
    O.OpenInsGaussianModel.get_loss_dict(_FakeModel(start, schedule, instance_pixelless_ids="skip"), outputs, batch)
    assert seen["pixelless_ids"] == "skip"


def test_a_kept_layout_and_interleaved_scatters_give_the_same_losses_and_gradients():
    """The model keeps each view's mask layout (no host sync per step) and, on CUDA, scatters into interleaved
    copies of the slots (the sums' scatters and the means' gather alike): the losses and their gradients are those of
    the plain path, for both smoothing forms."""
    from oig_nerfstudio.model.instance_losses import instance_stage_losses, mask_layout

    gen = torch.Generator().manual_seed(3)
    masks = torch.randint(-1, 9, (23, 31), generator=gen)
    masks[masks == 4] = -1  # a pixel-less id inside the range
    valid = torch.rand(23, 31, generator=gen) > 0.3
    base = torch.rand(23, 31, 6, generator=gen)
    for form in ("mean_l2", "mean_squared"):
        results = []
        for layout in (None, mask_layout(masks), mask_layout(masks, groups=7)):
            feat = base.clone().requires_grad_(True)
            ls, lc = instance_stage_losses(feat, masks, smooth_form=form, valid=valid, layout=layout)
            (0.1 * ls + lc).backward()
            results.append((ls.detach(), lc.detach(), feat.grad))
        for ls, lc, grad in results[1:]:
            torch.testing.assert_close(ls, results[0][0])
            torch.testing.assert_close(lc, results[0][1])
            torch.testing.assert_close(grad, results[0][2])
    with pytest.raises(ValueError, match="pixel-less ids"):
        instance_stage_losses(base, masks, layout=mask_layout(masks, pixelless_ids="skip"))
    with pytest.raises(ValueError, match="made for a"):
        instance_stage_losses(base[:20], masks[:20], layout=mask_layout(masks))
    with pytest.raises(ValueError, match="backward must be"):
        instance_stage_losses(base, masks, backward="numeric")


@pytest.mark.parametrize("form", ["inverse_square_plus_one", "inverse_square"])
@pytest.mark.parametrize("variant", ["reference", "reference_late", "paper"])
def test_the_contrastive_gradient_in_closed_form_is_autograds(form, variant):
    """contrastive_loss_and_gradient (what the fused losses use) gives the value of inter_mask_contrastive_loss
    and the gradient autograd finds for it, with two coinciding means (a zero distance: the guard of the
    paper's form holds it, and its pair gets no gradient)."""
    from oig_nerfstudio.model.instance_losses import contrastive_loss_and_gradient

    g = torch.Generator().manual_seed(11)
    means = torch.rand(9, 6, generator=g, dtype=torch.float64)
    means[4] = means[2]
    opts = dict(rank_weighted=variant != "paper", late_rank_weights=variant == "reference_late",
                normalization="paper" if variant == "paper" else "pairs")
    leaf = means.clone().requires_grad_(True)
    ref = inter_mask_contrastive_loss(leaf, form, **opts)
    ref.backward()
    value, grad = contrastive_loss_and_gradient(means, form, 1e-2, **opts)
    torch.testing.assert_close(value, ref.detach())
    torch.testing.assert_close(grad, leaf.grad)
    one_value, one_grad = contrastive_loss_and_gradient(means[:1], form)
    assert one_value.item() == 0.0 and one_grad.abs().max() == 0


@pytest.mark.parametrize("smooth_form", ["mean_l2", "mean_squared"])
@pytest.mark.parametrize("with_valid", [False, True])
def test_the_fused_losses_pass_gradcheck_and_equal_autograds_one_pass(smooth_form, with_valid):
    """The hand-written backward of instance_stage_losses against finite differences (float64, interleaved slot
    copies, a pixel-less id, unmasked pixels), and its values and gradients against the same one pass with its
    backward left to autograd, under both upstream weights at once (0.1 L_s + L_c)."""
    from oig_nerfstudio.model.instance_losses import instance_stage_losses, mask_layout

    g = torch.Generator().manual_seed(4)
    masks = torch.randint(-1, 6, (7, 9), generator=g)
    masks[masks == 3] = -1
    valid = (torch.rand(7, 9, generator=g) > 0.3) if with_valid else None
    layout = mask_layout(masks, groups=5)
    feat = torch.rand(7, 9, 4, generator=g, dtype=torch.float64, requires_grad=True)

    def both(f):
        ls, lc = instance_stage_losses(f, masks, smooth_form=smooth_form, valid=valid, layout=layout)
        return 0.1 * ls + lc

    assert torch.autograd.gradcheck(both, (feat,))
    fused = both(feat)
    fused.backward()
    grad = feat.grad.clone()
    feat.grad = None
    ls, lc = instance_stage_losses(feat, masks, smooth_form=smooth_form, valid=valid, layout=layout,
                                   backward="autograd")
    (0.1 * ls + lc).backward()
    torch.testing.assert_close(fused.detach(), (0.1 * ls + lc).detach())
    torch.testing.assert_close(grad, feat.grad)


def test_the_fused_losses_refuse_unknown_contrastive_options_before_any_work():
    """The training path checks its contrastive options once per call (no tensor made for it), and refuses the same
    options the separate loss does, with its message."""
    feat, mask = torch.rand(4, 5, 6), torch.randint(-1, 3, (4, 5))
    for options, message in ((dict(contrast_form="inverse_cube"), "form must be"),
                             (dict(rank_weighted=False, late_rank_weights=True), "needs rank_weighted"),
                             (dict(contrast_normalization="masks"), "normalization must be")):
        with pytest.raises(ValueError, match=message):
            instance_stage_losses(feat, mask, **options)


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.int16])
@pytest.mark.parametrize("groups", [1, 4])
def test_pixel_slots_by_the_remainder_equal_the_plain_rule(dtype, groups):
    """A map whose ids lie in -1 .. S - 1 gets its slots as id mod (S + 1); other maps (ids below -1) keep the plain
    rule: both give every masked pixel its id's slot, every other pixel slot S, and the interleaved targets
    slot + (S + 1) * (pixel % groups)."""
    from oig_nerfstudio.model import instance_losses as il

    g = torch.Generator().manual_seed(3)
    for low in (-1, -3):
        mask_map = torch.randint(low, 7, (9, 11), generator=g).to(dtype)
        mask_map[0, 0] = 6  # the largest id is present
        layout = il.mask_layout(mask_map, groups=groups)
        assert layout.ids_from_minus_one == (low == -1)
        slot, spread = il.pixel_slots(mask_map, layout)
        flat = mask_map.reshape(-1).long()
        want = torch.where(flat >= 0, flat, layout.num_slots)
        assert slot.dtype == torch.long and torch.equal(slot, want)
        pixel = torch.arange(flat.numel())
        assert torch.equal(spread, want + (layout.num_slots + 1) * (pixel % groups))
        assert torch.equal(mask_map.reshape(-1).long(), flat)  # the map is left as it was


def test_rank_weights_equal_the_references_double_argsort_with_ties():
    """The ranks come from one argsort and the scatter of its inverse permutation; the reference ranks by a second
    stable argsort. The two agree, ties included (kernels drawn from four values), before and after the switch."""
    g = torch.Generator().manual_seed(5)
    for m in (2, 3, 9, 33):
        kernel = torch.randint(1, 5, (m, m), generator=g).float() / 4
        kernel.fill_diagonal_(0.0)
        rank = kernel.argsort(dim=1, stable=True).argsort(dim=1, stable=True).float()
        for late in (False, True):
            want = (rank / (m - 1)) * 0.9 + 0.1
            if late:
                want = torch.where(want < 0.9, torch.full_like(want, 0.1), want)
            assert torch.equal(rank_weights(kernel, late=late), want)


def test_one_kept_layout_serves_every_form_and_dtype_as_a_fresh_one():
    """The written-out losses keep per-mask constants in the layout (counts, L_s's slot weights), per dtype and
    smoothing form: a layout used for one form and dtype gives the others the same values and gradients as a layout
    made for them alone."""
    from oig_nerfstudio.model.instance_losses import mask_layout

    g = torch.Generator().manual_seed(11)
    masks = torch.randint(-1, 6, (7, 9), generator=g)
    kept = mask_layout(masks)
    for dtype in (torch.float32, torch.float64, torch.float32):
        for form in ("mean_l2", "mean_squared", "mean_l2"):
            base = torch.rand(7, 9, 3, generator=g).to(dtype)
            got, want = [], []
            for layout, out in ((kept, got), (mask_layout(masks), want)):
                feat = base.clone().requires_grad_(True)
                ls, lc = instance_stage_losses(feat, masks, smooth_form=form, layout=layout)
                (0.1 * ls + lc).backward()
                out += [ls.detach(), lc.detach(), feat.grad]
            for a, b in zip(got, want):
                assert a.dtype == dtype and torch.equal(a, b)
    assert len(kept.constants) == 4  # two dtypes x two forms


@pytest.mark.parametrize("backward", ["written", "autograd"])
def test_a_view_without_masks_gives_zero_instance_losses_that_still_reach_the_features(monkeypatch, backward):
    """get_loss_dict in the instance stage on a view whose mask map holds no mask: both losses are 0 and keep a graph
    (the trainer's backward reaches the features with zero gradients instead of failing), on either backward."""
    from oig_nerfstudio.model import openinsgaussian as O
    from oig_nerfstudio.model.schedule import StageSchedule

    real = O.il.instance_stage_losses
    monkeypatch.setattr(O.il, "instance_stage_losses", lambda *a, **k: real(*a, **k, backward=backward))
    schedule = StageSchedule(30000, 40000, 50000, 70000)
    feat = torch.rand(2, 3, 6, requires_grad=True)
    outputs = {"instance_feature": feat, "accumulation": torch.ones(2, 3, 1)}
    batch = {"ins_mask": torch.full((2, 3), -1, dtype=torch.long)}
    losses = O.OpenInsGaussianModel.get_loss_dict(_FakeModel(schedule.start_of("instance"), schedule), outputs, batch)
    assert [float(v) for v in losses.values()] == [0.0, 0.0]
    sum(losses.values()).backward()
    assert feat.grad is not None and feat.grad.abs().max() == 0
