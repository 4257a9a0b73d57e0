"""Hand-made association scenes shared by the association tests (test_association.py,
test_association_reference.py, test_mask_votes.py): SYNTHETIC Gaussians and masks, tiny views."""

import torch

from oig_nerfstudio.model import association as A
from oig_nerfstudio.model import association_reference as R


def hand_scene(min_visible: int = A.MIN_VISIBLE) -> A.AssociationInputs:
    """A 32 x 32 view from the origin along +z (OpenCV axes) and three leaves of stacked Gaussians:

    - leaf 0: 10 Gaussians at (-0.25, -0.25, 2), one of them moved behind the camera: 9 visible;
    - leaf 1: 10 Gaussians at (0.25, -0.25, 2): 10 visible;
    - leaf 2: 11 Gaussians at (0, 0.3, 2), one of them behind the camera: 10 visible.

    Each leaf's mask is its own silhouette (alpha > 0.8 of the leaf rendered alone) and features are 0,
    so a leaf that is not skipped matches its mask with IoU 1 and score exactly 1.
    """
    centres = {0: (-0.25, -0.25, 2.0), 1: (0.25, -0.25, 2.0), 2: (0.0, 0.3, 2.0)}
    sizes = {0: 10, 1: 10, 2: 11}
    means, leaf_ids = [], []
    for leaf, n in sizes.items():
        pts = torch.tensor(centres[leaf]).repeat(n, 1)
        if leaf in (0, 2):
            pts[0] = torch.tensor([0.0, 0.0, -2.0])  # behind the camera: radius 0
        means.append(pts)
        leaf_ids += [leaf] * n
    means = torch.cat(means)
    N = means.shape[0]
    K = torch.tensor([[[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]])
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=torch.full((N, 3), 0.05),
        opacities=torch.full((N,), 0.9), leaf_ids=torch.tensor(leaf_ids), leaf_features=torch.zeros(N, 2),
        viewmats=torch.eye(4)[None], Ks=K, sizes=torch.tensor([[32, 32]]),
        mask_maps=torch.full((1, 32, 32), -1, dtype=torch.long), mask_areas=torch.zeros(1, 3, dtype=torch.long),
        mask_features=torch.zeros(1, 3, 2), num_leaves=3, silhouette_threshold=0.8, score_threshold=0.2,
        min_visible=min_visible)
    for leaf in range(3):
        alpha, _ = R.render_leaf_reference("torch", inputs, leaf, 0)
        assert int((inputs.mask_maps[0][alpha > 0.8] >= 0).sum()) == 0  # silhouettes do not overlap
        inputs.mask_maps[0][alpha > 0.8] = leaf
    inputs.mask_areas = torch.bincount(inputs.mask_maps[0][inputs.mask_maps[0] >= 0], minlength=3)[None]
    assert bool((inputs.mask_areas > 0).all())
    return inputs


def cluttered_scene(overlap: str) -> A.AssociationInputs:
    """Random Gaussians in 6 leaves at depths 1.5-4 (so leaves occlude each other), 3 views of 32 x 24 and
    masks from the full scene's most opaque leaf per pixel."""
    g = torch.Generator().manual_seed(0)
    N, L, V, W, H = 120, 6, 3, 32, 24
    leaf_ids = torch.arange(N) % L
    leaf_colour = torch.rand(L, 2, generator=g) * 0.2
    centres = torch.rand(L, 3, generator=g) * torch.tensor([1.2, 1.0, 2.5]) + torch.tensor([-0.6, -0.5, 1.5])
    means = centres[leaf_ids] + 0.15 * torch.randn(N, 3, generator=g)
    viewmats = torch.eye(4).repeat(V, 1, 1)
    viewmats[:, 0, 3] = torch.tensor([0.0, 0.15, -0.15])
    K = torch.tensor([[27.0, 0.0, 16.0], [0.0, 27.0, 12.0], [0.0, 0.0, 1.0]]).repeat(V, 1, 1)
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1),
        scales=0.03 + 0.05 * torch.rand(N, 3, generator=g), opacities=0.5 + 0.5 * torch.rand(N, generator=g),
        leaf_ids=leaf_ids, leaf_features=leaf_colour[leaf_ids],
        viewmats=viewmats, Ks=K, sizes=torch.tensor([[W, H]] * V),
        mask_maps=torch.full((V, H, W), -1, dtype=torch.long), mask_areas=torch.zeros(V, L, dtype=torch.long),
        mask_features=torch.zeros(V, L, 2), num_leaves=L, silhouette_threshold=0.8, score_threshold=0.2,
        min_visible=5, overlap=overlap)
    for v in range(V):  # mask j: the pixels where leaf j is the nearest leaf with alpha > 0.5 (alone)
        best = torch.full((H, W), float("inf"))
        colors = torch.cat([inputs.leaf_features, A.camera_depths(inputs, v)[:, None]], 1)
        for leaf in range(L):
            alpha, render = R.render_leaf_reference("torch", inputs, leaf, v, colors=colors)
            depth = render[..., 2] / alpha.clamp_min(1e-12)
            take = (alpha > 0.5) & (depth < best)
            best = torch.where(take, depth, best)
            inputs.mask_maps[v][take] = leaf
        inputs.mask_areas[v] = torch.bincount(inputs.mask_maps[v][inputs.mask_maps[v] >= 0], minlength=L)
        inputs.mask_features[v] = leaf_colour
    return inputs
