"""Tests of oig_nerfstudio.model.instance_losses (stage 1: L_s and L_c), values worked out by hand."""

import math

import pytest
import torch

from oig_nerfstudio.model.instance_losses import (
    instance_stage_losses,
    inter_mask_contrastive_loss,
    intra_mask_smoothing_loss,
    mask_mean_features,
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
    means, counts, ids = mask_mean_features(feat, mask)
    torch.testing.assert_close(means, torch.tensor([[1.0, 0.0], [0.0, 3.0]], device=device))
    assert counts.tolist() == [3, 2]
    assert ids.tolist() == [0, 3]  # ids 1, 2 own no pixel: no row for them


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
    means, counts, ids = mask_mean_features(feat, mask)
    for row, i in enumerate(ids.tolist()):
        sel = mask == i
        torch.testing.assert_close(means[row], feat[sel].mean(0))
        assert counts[row] == sel.sum()
    assert set(ids.tolist()) == set(mask[mask >= 0].unique().tolist())


def test_smoothing_mean_l2_by_hand():
    feat, mask = map_2x3()
    # mask 0: ||[0,0]-[1,0]|| = 1, ||[1,0]-[1,0]|| = 0, ||[2,0]-[1,0]|| = 1 -> per-mask mean 2/3
    # mask 3: ||[0,2]-[0,3]|| = 1, ||[0,4]-[0,3]|| = 1                     -> per-mask mean 1
    # release form: mean over masks = (2/3 + 1) / 2 = 5/6
    loss = intra_mask_smoothing_loss(feat, mask, form="mean_l2")
    assert loss.item() == pytest.approx(5.0 / 6.0)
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
    # m = 2, 1 / (m (m + 1)) = 1/6, two ordered pairs
    assert inter_mask_contrastive_loss(means, "inverse_square").item() == pytest.approx(2 * (1 / 10) / 6)  # 1/30
    assert inter_mask_contrastive_loss(means).item() == pytest.approx(2 * (1 / 11) / 6)  # 1/33, default form


def test_contrastive_by_hand_three_masks():
    feat, mask = map_4x4()
    means, _, _ = mask_mean_features(feat, mask)  # 1, 5, 6: d^2 = 16 (0,1), 25 (0,2), 1 (1,2)
    # m = 3: normalisation 1 / 12
    expected_paper = 2 * (1 / 16 + 1 / 25 + 1 / 1) / 12
    expected_ref = 2 * (1 / 17 + 1 / 26 + 1 / 2) / 12
    assert inter_mask_contrastive_loss(means, "inverse_square").item() == pytest.approx(expected_paper)
    assert inter_mask_contrastive_loss(means, "inverse_square_plus_one").item() == pytest.approx(expected_ref)
    # rank weights (release), per row, weight of the r-th smallest off-diagonal kernel = 0.1 + 0.9 r / 2:
    # row 0: 1/26 (r=1, 0.55), 1/17 (r=2, 1.0); row 1: 1/17 (0.55), 1/2 (1.0); row 2: 1/26 (0.55), 1/2 (1.0)
    expected_rank = (1 / 17 + 0.55 / 26 + 0.55 / 17 + 0.5 + 0.55 / 26 + 0.5) / 12
    got = inter_mask_contrastive_loss(means, rank_weighted=True).item()
    assert got == pytest.approx(expected_rank)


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
    loss = inter_mask_contrastive_loss(means, form, eps=1e-2)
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
def test_one_pass_losses_match_the_separate_functions(device, smooth_form, contrast_form):
    """instance_stage_losses (one pass, what training uses) gives the values and the gradient of the two
    separate losses (the reference), on a map with gaps in its ids and unmasked pixels."""
    g = torch.Generator().manual_seed(3)
    feat = torch.rand(60, 80, 6, generator=g).to(device)
    mask_map = torch.randint(-1, 9, (60, 80), generator=g)
    mask_map[mask_map == 4] = 7  # a gap: id 4 owns no pixel
    mask_map = mask_map.to(device)
    ref_feat = feat.clone().requires_grad_(True)
    ref_s = intra_mask_smoothing_loss(ref_feat, mask_map, form=smooth_form)
    ref_c = inter_mask_contrastive_loss(mask_mean_features(ref_feat, mask_map)[0], form=contrast_form)
    (0.1 * ref_s + ref_c).backward()
    one_feat = feat.clone().requires_grad_(True)
    ls, lc = instance_stage_losses(one_feat, mask_map, smooth_form=smooth_form, contrast_form=contrast_form)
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


def _loop_reference_losses(feat, mask_map, smooth_form, contrast_form):
    """The losses written the obvious way, one mask at a time (the slow reference)."""
    means, smooth_terms, squared_sum, pixels = [], [], 0.0, 0
    for i in sorted(set(mask_map[mask_map >= 0].tolist())):
        pix = feat[mask_map == i]  # [n_i, C]
        mean = pix.mean(0)
        means.append(mean)
        sq = (pix - mean).square().sum(-1)
        smooth_terms.append(torch.sqrt(sq + 1e-30).mean())
        squared_sum, pixels = squared_sum + sq.sum(), pixels + pix.shape[0]
    ls = squared_sum / pixels if smooth_form == "mean_squared" else torch.stack(smooth_terms).mean()
    m = len(means)
    lc = 0.0
    for a in range(m):
        for b in range(m):
            if a != b:
                d2 = (means[a] - means[b]).square().sum()
                lc = lc + (1.0 / (d2 + 1.0) if contrast_form == "inverse_square_plus_one" else 1.0 / d2.clamp_min(1e-2))
    return ls, lc / (m * (m + 1))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("smooth_form", ["mean_l2", "mean_squared"])
@pytest.mark.parametrize("ids", ["dense_with_gaps", "sparse"])
def test_one_pass_losses_match_a_loop_over_masks(device, smooth_form, ids):
    """The slot-based statistics (no sort, no gather) against a per-mask loop: values and gradients, on
    a map with id gaps and unmasked pixels, and with ids far sparser than the pixels (10**9: the
    statistics number them densely first)."""
    g = torch.Generator().manual_seed(5)
    feat = torch.rand(30, 40, 6, generator=g, dtype=torch.float64)
    mask_map = torch.randint(-1, 7, (30, 40), generator=g)
    mask_map[mask_map == 2] = 5
    if ids == "sparse":
        mask_map = torch.where(mask_map >= 0, mask_map * 10**9 + 3, -1)
    for form in ("inverse_square_plus_one", "inverse_square"):
        ref_feat = feat.clone().requires_grad_(True)
        ref_s, ref_c = _loop_reference_losses(ref_feat, mask_map, smooth_form, form)
        (0.1 * ref_s + ref_c).backward()
        one_feat = feat.clone().to(device).requires_grad_(True)
        ls, lc = instance_stage_losses(one_feat, mask_map.to(device), smooth_form=smooth_form, contrast_form=form)
        (0.1 * ls + lc).backward()
        torch.testing.assert_close(ls.cpu(), ref_s)
        torch.testing.assert_close(lc.cpu(), ref_c)
        torch.testing.assert_close(one_feat.grad.cpu(), ref_feat.grad)
        assert one_feat.grad[mask_map < 0].abs().max() == 0
    means, counts, got_ids = mask_mean_features(feat, mask_map)
    assert got_ids.tolist() == sorted(set(mask_map[mask_map >= 0].tolist()))
    assert counts.tolist() == [int((mask_map == i).sum()) for i in got_ids.tolist()]
