"""Adaptive k2: how many leaves each root gets at the fine codebook stage.

As in the reference, a root is split into as many leaves as the masks it covers in a view (the
maximum over a few training views), capped at k2 (``fine_clusters``). A root covers a mask when
enough of the root's Gaussian centres project into it: boundary and occluded Gaussians that fall
into a neighbouring mask are ignored (:func:`drop_minor_masks`). The counting itself is
:func:`oig_nerfstudio.model.codebook.count_masks_per_root`; see docs/method.md, "Codebook".
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from oig_nerfstudio.model.codebook import TwoLevelCodebook, adaptive_k2_per_root, count_masks_per_root
from oig_nerfstudio.model.rendering import get_viewmat

MAX_VIEWS = 16
"""Training views (evenly spaced) whose masks are counted."""


def drop_minor_masks(point_mask_ids: Tensor, roots: Tensor, num_roots: int, min_share: float) -> Tensor:
    """Ignore (view, root, mask) overlaps holding less than ``min_share`` of the root's projected
    centres in that view, or fewer than 3 centres, so that a root counts the masks it really covers.

    Args:
        point_mask_ids: [V, N] mask id under each Gaussian centre per view (-1 none).
        roots: [N] root id of each Gaussian.

    Returns:
        [V, N] the same ids with the minor overlaps set to -1.
    """
    V, N = point_mask_ids.shape
    ids = point_mask_ids.long()
    ok = ids >= 0
    if not bool(ok.any()):
        return ids
    M = int(ids.max()) + 1
    view = torch.arange(V, device=ids.device)[:, None].expand(V, N)
    vr = view * num_roots + roots[None].expand(V, N)
    key = vr * M + ids.clamp_min(0)
    triple = torch.bincount(key[ok], minlength=V * num_roots * M)
    total = torch.bincount(vr[ok], minlength=V * num_roots)
    share = triple[key].float() / total[vr].clamp_min(1).float()
    keep = ok & (share >= min_share) & (triple[key] >= 3)
    return torch.where(keep, ids, torch.full_like(ids, -1))


def mask_ids_at_centres(means: Tensor, camera, mask_map: Tensor) -> Tensor:
    """Mask id under each Gaussian centre's projection in one view (-1 outside the image or no mask).

    Args:
        means: [N, 3] Gaussian centres.
        camera: one nerfstudio camera (``Cameras`` of shape [1]) on the means' device.
        mask_map: [H, W] mask ids of that view (any resolution: the projection is scaled to it).

    Returns:
        [N] int64.
    """
    viewmat = get_viewmat(camera.camera_to_worlds)
    K = camera.get_intrinsics_matrices().to(means.device)[0]
    H, W = mask_map.shape
    sx, sy = W / float(camera.width.item()), H / float(camera.height.item())
    pc = means @ viewmat[0, :3, :3].T + viewmat[0, :3, 3]
    z = pc[:, 2]
    u = ((K[0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K[0, 2]) * sx).floor().long()
    v = ((K[1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K[1, 2]) * sy).floor().long()
    ok = (z > 0.01) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = torch.full_like(u, -1)
    out[ok] = mask_map.long()[v[ok], u[ok]]
    return out


@torch.no_grad()
def fine_k_per_root(means: Tensor, codebook: TwoLevelCodebook, cameras, mask_maps: Sequence[Tensor], k2: int,
                    min_share: float = 0.1) -> Tensor:
    """k2 per root: the number of masks the root covers in a view (maximum over up to
    :data:`MAX_VIEWS` evenly spaced views), at least 1, at most ``k2``.

    Args:
        means: [N, 3] Gaussian centres.
        codebook: the coarse codebook (``coarse_ids`` [N], ``num_roots``).
        cameras: the training cameras (nerfstudio ``Cameras`` [V]).
        mask_maps: V mask maps [H, W] (-1 = no mask).
        k2: the cap (``fine_clusters``).

    Returns:
        [num_roots] int64.
    """
    device = means.device
    n_views = len(mask_maps)
    views = torch.linspace(0, n_views - 1, steps=min(n_views, MAX_VIEWS)).round().long().unique()
    ids = [mask_ids_at_centres(means, cameras[v : v + 1].to(device), mask_maps[v].to(device)) for v in views.tolist()]
    roots = codebook.coarse_ids.to(device)
    point_mask_ids = drop_minor_masks(torch.stack(ids), roots, codebook.num_roots, min_share=min_share)
    counts = count_masks_per_root(codebook.coarse_ids, point_mask_ids, codebook.num_roots)
    return adaptive_k2_per_root(counts, k2)
