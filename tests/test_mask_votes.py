"""Per-Gaussian mask votes (oig_nerfstudio.model.mask_votes): the vectorised votes against their
one-Gaussian-at-a-time reference, and the mask-consistent selection they feed, on SYNTHETIC hand-made scenes."""

import pytest
import torch

from association_scenes import cluttered_scene
from oig_nerfstudio.model import association as A
from oig_nerfstudio.model import association_reference as R
from oig_nerfstudio.model import mask_votes as MV


@pytest.mark.parametrize("radius", [0, 1])
def test_mask_votes_match_their_reference_on_a_cluttered_random_scene(radius):
    """The per-Gaussian mask votes (vectorised per view) equal the one-Gaussian-at-a-time reference."""
    inputs = cluttered_scene("coverage")
    res = A.associate_fast("torch", inputs, progress=False)
    fast = MV.gaussian_mask_votes("torch", inputs, res, radius=radius, progress=False)
    ref = MV.gaussian_mask_votes_reference("torch", inputs, res, radius=radius)
    assert fast.shape == (inputs.means.shape[0], 2) and fast.dtype == torch.int32
    assert int(fast[:, 0].sum()) > 50 and 0 < int(fast[:, 1].sum()) < int(fast[:, 0].sum())
    assert torch.equal(fast, ref)
    assert bool((fast[:, 1] <= fast[:, 0]).all())


def test_mask_votes_flag_a_gaussian_outside_its_leafs_mask():
    """Leaf 0 is an object (10 stacked Gaussians) plus one Gaussian of the floor beside it; the one mask is the
    object's silhouette. Leaf 0 matches it; the object's Gaussians are visible and inside it, the floor one is
    visible and outside, and the hidden leaf 1 (matched by coverage) is behind the object: seen nowhere. The
    mask-consistent selection of leaf 0 keeps the object's Gaussians only."""
    from oig_nerfstudio.query.field import mask_consistent

    means = torch.cat([torch.tensor([0.0, 0.0, 2.0]).repeat(10, 1), torch.tensor([[0.35, 0.3, 2.0]]),
                       torch.tensor([0.0, 0.0, 3.0]).repeat(10, 1)])
    scales = torch.cat([torch.full((10, 3), 0.1), torch.full((1, 3), 0.02), torch.full((10, 3), 0.05)])
    N = means.shape[0]
    leaf_ids = torch.tensor([0] * 11 + [1] * 10)
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=scales,
        opacities=torch.full((N,), 0.9), leaf_ids=leaf_ids, leaf_features=torch.zeros(N, 2),
        viewmats=torch.eye(4)[None], Ks=torch.tensor([[[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]]),
        sizes=torch.tensor([[32, 32]]), mask_maps=torch.full((1, 32, 32), -1, dtype=torch.long),
        mask_areas=torch.zeros(1, 1, dtype=torch.long), mask_features=torch.zeros(1, 1, 2), num_leaves=2,
        silhouette_threshold=0.8, score_threshold=0.2, min_visible=5, overlap="coverage")
    obj = torch.zeros(N, dtype=torch.bool)
    obj[:10] = True
    alpha, _ = R.render_leaf_reference("torch", inputs, 0, 0, subset=obj)
    inputs.mask_maps[0][alpha > 0.8] = 0
    inputs.mask_areas = torch.bincount(inputs.mask_maps[0][inputs.mask_maps[0] >= 0], minlength=1)[None]
    res = R.associate_reference("torch", inputs, progress=False)
    assert res.leaf_index.tolist() == [0, 1] and res.mask_index.tolist() == [0, 0]
    votes = MV.gaussian_mask_votes("torch", inputs, res, progress=False)
    assert votes[:10].tolist() == [[1, 1]] * 10
    assert votes[10].tolist() == [1, 0]
    assert votes[11:].tolist() == [[0, 0]] * 10
    assert torch.equal(votes, MV.gaussian_mask_votes_reference("torch", inputs, res))
    leaf0 = leaf_ids == 0
    kept = mask_consistent(leaf0, votes, 0.5, min_views=1)
    assert torch.equal(kept, obj)
    assert torch.equal(mask_consistent(leaf0, votes, 0.5, min_views=2), leaf0)  # seen once: too little evidence
    assert torch.equal(mask_consistent(leaf0, votes, None), leaf0)
    assert torch.equal(mask_consistent(leaf0, None, 0.5), leaf0)
    with pytest.raises(ValueError, match="rebind"):
        mask_consistent(leaf0, votes[:5], 0.5)
