"""The core rescue (oig_nerfstudio.model.rescue) on a SYNTHETIC leaf that floor Gaussians keep under the
association threshold."""

import math

import pytest
import torch

from oig_nerfstudio.model import association as A
from oig_nerfstudio.model import association_reference as R
from oig_nerfstudio.model import mask_votes as MV
from oig_nerfstudio.model import rescue as RS


def _bled_leaf_inputs():
    """SYNTHETIC: leaf 0 is an object (10 stacked Gaussians at the centre) plus a ring of 24 floor Gaussians
    around it at the same depth, which took the object's features; three views a little apart; each view's one
    mask is the object's silhouette alone. The ring makes the leaf's silhouette several times the mask, so
    its coverage stays under the threshold in every view."""
    angles = torch.arange(24) * (2 * math.pi / 24)
    ring = torch.stack([0.4 * torch.cos(angles), 0.4 * torch.sin(angles), torch.full((24,), 2.0)], 1)
    means = torch.cat([torch.tensor([0.0, 0.0, 2.0]).repeat(10, 1), ring])
    scales = torch.cat([torch.full((10, 3), 0.08), torch.full((24, 3), 0.08)])
    N = means.shape[0]
    viewmats = torch.eye(4).repeat(3, 1, 1)
    viewmats[:, 0, 3] = torch.tensor([0.0, 0.05, -0.05])
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=scales,
        opacities=torch.full((N,), 0.9), leaf_ids=torch.zeros(N, dtype=torch.long), leaf_features=torch.zeros(N, 2),
        viewmats=viewmats, Ks=torch.tensor([[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]).repeat(3, 1, 1),
        sizes=torch.tensor([[32, 32]] * 3), mask_maps=torch.full((3, 32, 32), -1, dtype=torch.long),
        mask_areas=torch.zeros(3, 1, dtype=torch.long), mask_features=torch.zeros(3, 1, 2), num_leaves=1,
        silhouette_threshold=0.8, score_threshold=0.2, min_visible=5, overlap="coverage")
    obj = torch.arange(N) < 10
    for v in range(3):
        alpha, _ = R.render_leaf_reference("torch", inputs, 0, v, subset=obj)
        inputs.mask_maps[v][alpha > 0.8] = 0
    inputs.mask_areas = (inputs.mask_maps == 0).flatten(1).sum(1, keepdim=True)
    return inputs, obj


def test_core_rescue_binds_a_leaf_that_floor_gaussians_keep_under_the_threshold():
    """The bled leaf is matched nowhere (below the threshold in all three views); its core, the Gaussians inside
    its best mask in at least half of the views that see them, is the object, which matches the mask in every
    view: the leaf gets those matches, and its mask votes then leave the ring out of a mask-consistent
    selection. With a share above 1 no core exists and nothing is added."""
    from oig_nerfstudio.query.field import mask_consistent

    inputs, obj = _bled_leaf_inputs()
    base = R.associate_reference("torch", inputs, progress=False)
    assert base.leaf_index.numel() == 0
    assert A.leaf_outcomes(base, torch.tensor([34]), 2) == ["below_threshold"]
    assert float(base.pair_best_score.max()) < 0.2
    got, info = RS.rescue_cores("torch", inputs, base, min_views=2)
    assert info == {"leaves_tried": 1, "leaves_rescued": 1}
    assert got.leaf_index.tolist() == [0, 0, 0] and got.view_index.tolist() == [0, 1, 2]
    assert got.mask_index.tolist() == [0, 0, 0] and bool((got.score > 0.8).all())
    assert A.leaf_outcomes(got, torch.tensor([34]), 2) == ["bound"]
    votes = MV.gaussian_mask_votes("torch", inputs, got, progress=False)
    assert torch.equal(mask_consistent(torch.ones(34, dtype=torch.bool), votes, 0.3), obj)
    none, info = RS.rescue_cores("torch", inputs, base, min_views=2, share=1.01)
    assert none.leaf_index.numel() == 0 and info == {"leaves_tried": 1, "leaves_rescued": 0}
    inputs.overlap = "visible_coverage"
    with pytest.raises(ValueError, match="visible_coverage"):
        RS.rescue_cores("torch", inputs, base, min_views=2)
