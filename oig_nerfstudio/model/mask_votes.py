"""Per-Gaussian mask votes (beyond the reference: the mask-consistent selection; docs/method.md).

After the association, for every view where a Gaussian's leaf is matched: is the Gaussian's centre
visible there, and does it lie in the leaf's matched mask? The query's mask-consistent selection
(``QueryConfig.mask_consistency``, :func:`~oig_nerfstudio.query.field.mask_consistent`) leaves out the
Gaussians of a leaf that land outside its masks. :func:`gaussian_mask_votes` is vectorised per view;
:func:`gaussian_mask_votes_reference` is the one-Gaussian-at-a-time reference the tests compare it with.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model.association import AssociationInputs, AssociationResult, _progress, scene_depth

MASK_VOTE_COLUMNS = ("visible", "inside")
"""Columns of :func:`gaussian_mask_votes`: views where the Gaussian's centre is visible and its leaf matched,
and those of them where the centre lies in the leaf's matched mask."""


def _centre_pixels(inputs: AssociationInputs, view: int) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every Gaussian's centre in one view: pixel column and row (floor of the projected position), camera
    depth, and whether it is in front of the camera and inside the view. [N] each"""
    W, H = int(inputs.sizes[view, 0]), int(inputs.sizes[view, 1])
    vm, K = inputs.viewmats[view], inputs.Ks[view]
    cam = inputs.means @ vm[:3, :3].T + vm[:3, 3]
    z = cam[:, 2]
    zs = z.clamp_min(1e-9)
    x = torch.floor(K[0, 0] * cam[:, 0] / zs + K[0, 2])
    y = torch.floor(K[1, 1] * cam[:, 1] / zs + K[1, 2])
    inside = (z > 0) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
    return x.clamp(0, W - 1).long(), y.clamp(0, H - 1).long(), z, inside


@torch.no_grad()
def gaussian_mask_votes(backend: str, inputs: AssociationInputs, res: AssociationResult, radius: int = 0,
                        progress: bool = True) -> Tensor:
    """Does each Gaussian lie in the masks its leaf was matched to? [N, 2] int32 (``MASK_VOTE_COLUMNS``).

    For every view where a Gaussian's leaf is matched (a triple of ``res``), the Gaussian's centre counts
    as *visible* when it projects inside the view, in front of the camera, no more than
    ``inputs.visibility_tolerance`` (relative) behind the full scene's expected depth at its pixel; it
    counts as *inside* when, besides, a pixel within ``radius`` pixels (a square window) of it belongs to
    the leaf's matched mask. A leaf that mixes an object with a patch of the floor around it is matched
    to the object's masks, and the floor Gaussians then land outside them in the views that see them:
    the query can leave them out (``QueryConfig.mask_consistency``)."""
    N = inputs.means.shape[0]
    dev = inputs.means.device
    votes = torch.zeros(N, 2, dtype=torch.int32, device=dev)
    views = torch.unique(res.view_index.to(dev))
    leaf_ids = inputs.leaf_ids.to(dev)
    with _progress("Association: mask votes", int(views.numel()), progress) as advance:
        for v in views.tolist():
            sel = res.view_index.to(dev) == v
            matched = torch.full((inputs.num_leaves,), -1, dtype=torch.long, device=dev)
            matched[res.leaf_index.to(dev)[sel]] = res.mask_index.to(dev)[sel].long()
            target = matched[leaf_ids]
            x, y, z, in_view = _centre_pixels(inputs, v)
            depth = scene_depth(backend, inputs, v)
            d = depth[y, x]
            visible = (target >= 0) & in_view & (d > 0) & (z <= d * (1.0 + inputs.visibility_tolerance))
            H, W = depth.shape
            hit = torch.zeros(N, dtype=torch.bool, device=dev)
            for dy in range(-radius, radius + 1):
                for dx in range(-radius, radius + 1):
                    yy, xx = y + dy, x + dx
                    ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
                    hit |= ok & (inputs.mask_maps[v, yy.clamp(0, H - 1), xx.clamp(0, W - 1)] == target)
            votes[:, 0] += visible.int()
            votes[:, 1] += (visible & hit).int()
            advance()
    return votes


@torch.no_grad()
def gaussian_mask_votes_reference(backend: str, inputs: AssociationInputs, res: AssociationResult,
                                  radius: int = 0) -> Tensor:
    """:func:`gaussian_mask_votes` one matched (leaf, view, mask) triple and one Gaussian at a time, in
    Python: slow and obviously right, the tests' reference."""
    N = inputs.means.shape[0]
    votes = torch.zeros(N, 2, dtype=torch.int32)
    depths = {}
    for leaf, view, mask in zip(res.leaf_index.tolist(), res.view_index.tolist(), res.mask_index.tolist()):
        if view not in depths:
            depths[view] = scene_depth(backend, inputs, view).cpu()
        depth = depths[view]
        H, W = depth.shape
        vm, K = inputs.viewmats[view].cpu(), inputs.Ks[view].cpu()
        for g in torch.nonzero(inputs.leaf_ids.cpu() == leaf).flatten().tolist():
            p = inputs.means[g].cpu()
            c = vm[:3, :3] @ p + vm[:3, 3]
            if float(c[2]) <= 0:
                continue
            u = float(K[0, 0] * c[0] / c[2] + K[0, 2])
            w = float(K[1, 1] * c[1] / c[2] + K[1, 2])
            x, y = int(torch.floor(torch.tensor(u))), int(torch.floor(torch.tensor(w)))
            if not (0 <= x < W and 0 <= y < H):
                continue
            d = float(depth[y, x])
            if d <= 0 or float(c[2]) > d * (1.0 + inputs.visibility_tolerance):
                continue
            votes[g, 0] += 1
            window = inputs.mask_maps[view, max(0, y - radius): y + radius + 1, max(0, x - radius): x + radius + 1]
            if bool((window.cpu() == mask).any()):
                votes[g, 1] += 1
    return votes
