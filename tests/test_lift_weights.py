"""Mask lifting's blending weights: the backward-pass kernel against the per-pixel reference, by hand on one
Gaussian, and the votes against their one-(Gaussian, view)-at-a-time reference. SYNTHETIC Gaussians and
masks (tests/association_scenes.py)."""

import math

import pytest
import torch

from association_scenes import cluttered_scene
from oig_nerfstudio.model import lift_weights as LW


@pytest.fixture(scope="module")
def scene():
    return cluttered_scene("iou")


def test_backward_pass_weights_equal_the_per_pixel_reference(scene):
    views = torch.arange(scene.viewmats.shape[0])
    fast, centre = LW.mask_weights("torch", scene, views)
    assert fast.shape[:2] == (3, scene.means.shape[0]) and centre.shape == (3, scene.means.shape[0])
    for v in range(3):
        ref, ref_centre = LW.mask_weights_reference(scene, v)
        torch.testing.assert_close(fast[v, :, : ref.shape[1]], ref, atol=1e-5, rtol=1e-5)
        assert float(fast[v, :, ref.shape[1]:].abs().sum()) == 0.0
        assert float(ref[:, 1:].sum()) > 10.0  # the masks hold real weight
        assert torch.equal(centre[v], ref_centre) and int((ref_centre >= 1).sum()) > 20
    # one view at a time gives the same tables as the batch
    torch.testing.assert_close(LW.mask_weights("torch", scene, views[1:2])[0][0], fast[1, :, : fast.shape[2]],
                               atol=1e-6, rtol=0)


def test_weights_sum_to_the_rendered_alpha(scene):
    """Every pixel's blending weights add up to its alpha: sum_g W_g(v) is the view's summed alpha."""
    from oig_nerfstudio.model.association import render_view

    tables, _ = LW.mask_weights("torch", scene, torch.arange(3))
    for v in range(3):
        _, alpha = render_view("torch", scene, v, torch.ones(scene.means.shape[0], 1))
        torch.testing.assert_close(tables[v].sum(), alpha.sum(), atol=1e-3, rtol=1e-5)


def test_one_gaussian_by_hand():
    """One Gaussian straight ahead, opacity 0.5: its weight in a pixel is its alpha there (T = 1)."""
    from oig_nerfstudio.model.association import AssociationInputs

    K = torch.tensor([[[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]]])
    maps = torch.full((1, 8, 8), -1, dtype=torch.long)
    maps[0, :, 4:] = 0  # the right half is mask 0
    inputs = AssociationInputs(
        means=torch.tensor([[0.0, 0.0, 2.0]]), quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        scales=torch.full((1, 3), 0.25), opacities=torch.tensor([0.5]), leaf_ids=torch.zeros(1, dtype=torch.long),
        leaf_features=torch.zeros(1, 1), viewmats=torch.eye(4)[None], Ks=K, sizes=torch.tensor([[8, 8]]),
        mask_maps=maps, mask_areas=torch.tensor([[32]]), mask_features=torch.zeros(1, 1, 1), num_leaves=1,
        silhouette_threshold=0.8, score_threshold=0.2)
    w, centre = (t[0] for t in LW.mask_weights("torch", inputs, torch.tensor([0])))
    assert centre.tolist() == [1]  # the centre (4, 4) lies in the right half: mask 0, column 1
    # sigma = 1 px^2 + 0.3 blur; the pixel centres sit at +-0.5, +-1.5, ... from the projected centre (4, 4)
    var = (8.0 * 0.25 / 2.0) ** 2 + 0.3
    alpha = [[0.5 * math.exp(-0.5 * ((x + 0.5 - 4) ** 2 + (y + 0.5 - 4) ** 2) / var) for x in range(8)] for y in range(8)]
    alpha = torch.tensor(alpha).clamp_max(0.999)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    torch.testing.assert_close(w[0, 1], alpha[:, 4:].sum(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(w[0, 0], alpha[:, :4].sum(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(w[0], LW.mask_weights_reference(inputs, 0)[0][0], atol=1e-6, rtol=1e-6)


def test_votes_equal_their_reference(scene):
    kw = dict(min_weight=0.02, member_share=0.5)
    fast = LW.lift_votes("torch", scene, max_elements=1 << 12, progress=False, **kw)  # one view per batch
    ref = LW.lift_votes_reference(scene, **kw)
    assert fast.gaussian.numel() > 50
    assert torch.equal(fast.gaussian, ref.gaussian) and torch.equal(fast.mask, ref.mask)
    assert torch.equal(fast.member, ref.member) and torch.equal(fast.centre, ref.centre)
    assert torch.equal(fast.visible, ref.visible)
    torch.testing.assert_close(fast.weight, ref.weight, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fast.total_weight, ref.total_weight, atol=1e-4, rtol=1e-5)
    assert torch.equal(fast.mask_view, ref.mask_view) and torch.equal(fast.mask_local, ref.mask_local)
    assert int(fast.member.sum()) > 20 and int(fast.centre.sum()) > 20
    # at most one centre vote per (Gaussian, view); members and centre votes mostly agree
    key = fast.gaussian[fast.centre] * 3 + fast.mask_view[fast.mask[fast.centre]]
    assert torch.unique(key).numel() == key.numel()
    assert float((fast.member & fast.centre).sum()) / float(fast.centre.sum()) > 0.6


def test_views_are_batched_by_size_within_the_memory_bound(scene):
    channels = int(LW.masks_per_view(scene).max()) + 1
    per_view = max(scene.means.shape[0], 32 * 24) * channels  # the larger of the table and the render
    assert [b.tolist() for b in LW.view_batches(scene, max_elements=2 * per_view)] == [[0, 1], [2]]
    assert [b.tolist() for b in LW.view_batches(scene, max_elements=1)] == [[0], [1], [2]]  # at least one view
    with pytest.raises(ValueError, match="one size"):
        mixed = cluttered_scene("iou")
        mixed.sizes = torch.tensor([[32, 24], [16, 24], [32, 24]])
        LW.mask_weights("torch", mixed, torch.tensor([0, 1]))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat's kernels need a CUDA GPU")
def test_gsplat_weights_equal_the_torch_rasterizers(scene):
    """The backward-pass weights through gsplat's CUDA kernels equal those through the torch rasterizer (whose
    tables equal the per-pixel reference above)."""
    from dataclasses import fields, replace

    cuda = replace(scene, **{f.name: getattr(scene, f.name).cuda() for f in fields(scene)
                             if isinstance(getattr(scene, f.name), torch.Tensor)})
    views = torch.arange(scene.viewmats.shape[0])
    ref, ref_centre = LW.mask_weights("torch", scene, views)
    fast, centre = LW.mask_weights("gsplat", cuda, views.cuda())
    torch.testing.assert_close(fast.cpu(), ref, atol=1e-4, rtol=1e-4)
    assert torch.equal(centre.cpu(), ref_centre)
