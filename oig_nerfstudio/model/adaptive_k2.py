"""Adaptive k2: how many leaf slots each root gets at the fine codebook stage.

Two rules (``--pipeline.model.adaptive-k2-rule``; docs/fidelity.md row 6.6):

- ``reference``, the official code's (``train.py`` ``construct_pseudo_ins_feat(mode="leaf")``),
  at the fine stage's start: in every training view, each root is rendered alone from its visible
  Gaussians whose three scales are below 0.5 (source units), when it has at least 100 of them and
  its alpha exceeds 0.8 somewhere (:func:`root_mask_counts_fast`, the library's; the per-root, per-view
  reference :func:`root_mask_counts`, as the official code loops). Its silhouette is alpha > 0.9; the
  pseudo-GT masks covered by it for more than 0.2 of their own area are candidates, kept when the
  mask's pseudo feature and the root's mean rendered feature over the covered pixels differ by
  less than 0.9 (L1) and 0.5 (L2); more than 10 kept count as 10 (:func:`masks_in_root`). A root
  with no kept mask does not "occur" in that view (the fine loss skips it there). The count is
  the maximum over the views, at least 1, and the root gets ``min(count + 1, k2)`` slots
  (:func:`reference_k2_per_root`).
- ``centres``, this package's earlier rule: the number of masks a root's projected centres fall in
  (maximum over a few views), ignoring masks holding few of them (:func:`drop_minor_masks`), at
  least 1, at most k2 (:func:`fine_k_per_root`; the counting itself is
  :func:`oig_nerfstudio.model.codebook.count_masks_per_root`).

See docs/method.md, "Codebook".
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.association import crop_batches, crop_mask_ids, visible_pairs
from oig_nerfstudio.model.codebook import TwoLevelCodebook, adaptive_k2_per_root, count_masks_per_root
from oig_nerfstudio.model.rendering import get_viewmat

ROOT_MIN_GAUSSIANS = 100
"""A root is rendered in a view only with at least this many visible, small Gaussians (reference: 100)."""
ROOT_MAX_SCALE = 0.5
"""Only Gaussians whose three scales are below this (source units) are rendered (reference: 0.5)."""
ROOT_MIN_ALPHA = 0.8
"""A rendered root occurs in the view only if its alpha exceeds this somewhere (reference: 0.8)."""
ROOT_SILHOUETTE = 0.9
"""The root's silhouette: alpha above this (reference: 0.9)."""
MIN_COVER = 0.2
"""A mask is a candidate when the silhouette covers more than this share of its pixels (reference: 0.2)."""
MAX_L1 = 0.9
"""A candidate counts when the L1 distance of its pseudo feature to the root's render is below this."""
MAX_L2 = 0.5
"""... and the L2 distance below this (reference: 0.9 and 0.5)."""
MAX_MASKS = 10
"""More kept masks than this count as this many (reference: 10)."""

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


def mask_ids_at_centres(means: Tensor, camera, mask_map: Tensor, near_plane: float = 0.01) -> Tensor:
    """Mask id under each Gaussian centre's projection in one view (-1 outside the image or no mask).

    Args:
        means: [N, 3] Gaussian centres.
        camera: one nerfstudio camera (``Cameras`` of shape [1]) on the means' device.
        mask_map: [H, W] mask ids of that view (any resolution: the projection is scaled to it).
        near_plane: centres nearer the camera (scene units) are not counted.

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
    ok = (z > near_plane) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = torch.full_like(u, -1)
    out[ok] = mask_map.long()[v[ok], u[ok]]
    return out


@torch.no_grad()
def fine_k_per_root(means: Tensor, codebook: TwoLevelCodebook, cameras, mask_maps: Sequence[Tensor], k2: int,
                    min_share: float = 0.1, near_plane: float = 0.01) -> Tensor:
    """k2 per root: the number of masks the root covers in a view (maximum over up to
    :data:`MAX_VIEWS` evenly spaced views), at least 1, at most ``k2``.

    Args:
        means: [N, 3] Gaussian centres.
        codebook: the coarse codebook (``coarse_ids`` [N], ``num_roots``).
        cameras: the training cameras (nerfstudio ``Cameras`` [V]).
        mask_maps: V mask maps [H, W] (-1 = no mask).
        k2: the cap (``fine_clusters``).
        near_plane: centres nearer the camera (scene units) are not counted (the model's near plane).

    Returns:
        [num_roots] int64.
    """
    device = means.device
    n_views = len(mask_maps)
    views = torch.linspace(0, n_views - 1, steps=min(n_views, MAX_VIEWS)).round().long().unique()
    ids = [mask_ids_at_centres(means, cameras[v : v + 1].to(device), mask_maps[v].to(device), near_plane)
           for v in views.tolist()]
    roots = codebook.coarse_ids.to(device)
    point_mask_ids = drop_minor_masks(torch.stack(ids), roots, codebook.num_roots, min_share=min_share)
    counts = count_masks_per_root(codebook.coarse_ids, point_mask_ids, codebook.num_roots)
    return adaptive_k2_per_root(counts, k2)


# ----------------------------------------------------------------------------------------------
# the official code's rule
# ----------------------------------------------------------------------------------------------
def masks_in_root(alpha: Tensor, render: Tensor, mask_map: Tensor, table: Tensor, keep: Tensor) -> int:
    """How many pseudo-GT masks one root rendered alone holds in one view (the reference's test).

    Args:
        alpha: the root's alpha. [H, W]
        render: the root's rendered continuous features (premultiplied). [H, W, C]
        mask_map: mask id per pixel, -1 none. [H, W] int64
        table: the view's pseudo-GT table (the mean feature of every mask). [M, C]
        keep: masks the variance filter kept (the others are empty in the reference). [M] bool

    Returns:
        The number of kept masks, at most :data:`MAX_MASKS` (0: the root does not occur here).
    """
    M = table.shape[0]
    if M == 0:
        return 0
    sil = alpha > ROOT_SILHOUETTE
    ok = mask_map >= 0
    ids = mask_map[ok].long()
    area = torch.bincount(ids, minlength=M)[:M].to(render.dtype)
    inside = sil[ok]
    inter_ids = ids[inside]
    inter = torch.bincount(inter_ids, minlength=M)[:M].to(render.dtype)
    cover = inter / (area + 1e-6)
    candidates = keep & (cover > MIN_COVER)
    # the root's mean rendered feature over mask ∩ silhouette
    b = render.new_zeros(M, render.shape[-1]).index_add_(0, inter_ids, render[ok][inside]) / inter.clamp_min(1)[:, None]
    d = table.to(render.dtype) - b
    l1, l2 = d.abs().sum(1), d.square().sum(1).sqrt()
    kept = candidates & (l1 < MAX_L1) & (l2 < MAX_L2)
    return min(int(kept.sum()), MAX_MASKS)


def reference_k2_per_root(counts: Tensor, k2: int) -> Tensor:
    """Leaf slots per root from the reference's counts: ``min(count + 1, k2)`` (counts start at 1). [k1]"""
    if int(k2) < 1:
        raise ValueError(f"k2 must be >= 1, got {k2}")
    return (counts.long() + 1).clamp(max=int(k2)).clamp_min(1)


def _visible(model, camera, means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor) -> Tensor:
    """Gaussians with a positive projected radius in one view, beyond the model's near plane (the reference's
    ``radii > 0``). [N] bool"""
    viewmat = get_viewmat(camera.camera_to_worlds)
    K = camera.get_intrinsics_matrices().to(means.device)
    W, H = int(camera.width.item()), int(camera.height.item())
    proj = rendering.project(model.backend, means, quats, scales, opacities, viewmat, K, W, H,
                             rasterize_mode=model.config.rasterize_mode, near_plane=model.scene_near_plane())
    r = proj.radii[0]
    return (r > 0).all(-1) if r.dim() == 2 else r > 0


@torch.no_grad()
def root_mask_counts(model, cameras, mask_maps: Sequence[Tensor], tables: Sequence[Tensor],
                     keeps: Sequence[Tensor], source_scale: float = 1.0,
                     progress: Optional[object] = None) -> Tuple[Tensor, Tensor]:
    """The reference's per-root mask counts and per-view root occurrence (module docstring): each root
    rendered alone in each view, one rasterization per (root, view) as the official code does; slow and
    obviously right, kept as the tests' reference for :func:`root_mask_counts_fast`.

    Args:
        model: the model (its Gaussians, coarse codebook and continuous features are read).
        cameras: the training cameras (nerfstudio ``Cameras`` [V]), at the mask maps' resolution.
        mask_maps: V mask maps [H, W] (-1 none).
        tables, keeps: each view's pseudo-GT table [M, C] and kept masks [M]
            (:func:`~oig_nerfstudio.model.codebook.pseudo_gt_table`).
        source_scale: the dataparser scale (Gaussian scales / it = source units).
        progress: called with 1 after each view (a progress bar's advance), or None.

    Returns:
        ``(counts [k1] int64, at least 1; occurs [V, k1] bool)``.
    """
    book: TwoLevelCodebook = model.codebook
    device = model.device
    k1 = book.num_roots
    p = model.gauss_params
    means, quats = p["means"].detach(), p["quats"].detach()
    scales = torch.exp(p["scales"].detach())
    opac = torch.sigmoid(p["opacities"].detach()).squeeze(-1)
    feat = model.rendered_instance_features().detach()
    roots = book.coarse_ids.to(device)
    small = (scales / float(source_scale) < ROOT_MAX_SCALE).all(dim=1)
    counts = torch.ones(k1, dtype=torch.long)
    occurs = torch.zeros(len(mask_maps), k1, dtype=torch.bool)
    for v in range(len(mask_maps)):
        camera = cameras[v : v + 1].to(device)
        camera.metadata = {"cam_idx": v}
        cand = _visible(model, camera, means, quats, scales, opac) & small
        per_root = torch.bincount(roots[cand], minlength=k1)
        mask_map = mask_maps[v].to(device).long()
        for r in torch.nonzero(per_root >= ROOT_MIN_GAUSSIANS).squeeze(1).tolist():
            out = model.render(camera, {"f": feat}, rgb=False, subset=cand & (roots == r))
            alpha = out["accumulation"][..., 0]
            if alpha.shape != mask_map.shape:
                raise ValueError(f"view {v}: the render is {tuple(alpha.shape)} but its mask map "
                                 f"{tuple(mask_map.shape)}: the mask maps must be at the training resolution")
            if float(alpha.max()) <= ROOT_MIN_ALPHA:
                continue
            n = masks_in_root(alpha, out["f"], mask_map, tables[v].to(device), keeps[v].to(device))
            if n > 0:
                occurs[v, r] = True
                counts[r] = max(int(counts[r]), n)
        if progress is not None:
            progress(1)
    return counts, occurs


@torch.no_grad()
def root_mask_counts_fast(model, cameras, mask_maps: Sequence[Tensor], tables: Sequence[Tensor],
                          keeps: Sequence[Tensor], source_scale: float = 1.0, progress: Optional[object] = None,
                          views_per_group: int = 16, batch_pixels: int = 1 << 24,
                          tile: int = 16) -> Tuple[Tensor, Tensor]:
    """:func:`root_mask_counts`, batched: the same counts and occurrences.

    The views of a group (of one image size) are projected once; every (root, view) pair with at least
    :data:`ROOT_MIN_GAUSSIANS` visible small Gaussians is rendered as a crop covering the tiles its
    Gaussians touch, many crops per rasterization call, each compositing only its own root
    (:func:`oig_nerfstudio.model.rendering.rasterize_subsets`, the association's machinery); the
    reference's test (:func:`masks_in_root`) then runs on all crops of a call at once, with each mask's
    area taken over its whole view. Arguments and result as :func:`root_mask_counts`, plus the batching:
    ``views_per_group`` cameras projected together, ``batch_pixels`` crop pixels per rasterization call.
    """
    book: TwoLevelCodebook = model.codebook
    device = model.device
    k1 = book.num_roots
    V = len(mask_maps)
    p = model.gauss_params
    means, quats = p["means"].detach(), p["quats"].detach()
    scales = torch.exp(p["scales"].detach())
    opac = torch.sigmoid(p["opacities"].detach()).squeeze(-1)
    feat = model.rendered_instance_features().detach()
    small = (scales / float(source_scale) < ROOT_MAX_SCALE).all(dim=1)
    roots = book.coarse_ids.to(device)
    groups = torch.where(small, roots, torch.full_like(roots, k1))  # k1: not rendered (a scale too large)
    counts = torch.ones(k1, dtype=torch.long)
    occurs = torch.zeros(V, k1, dtype=torch.bool)
    views = []
    for v in range(V):
        camera = cameras[v : v + 1].to(device)
        camera.metadata = {"cam_idx": v}
        viewmat, K, W, H = model._view(camera)
        if tuple(mask_maps[v].shape) != (H, W):
            raise ValueError(f"view {v}: the render is {(H, W)} but its mask map {tuple(mask_maps[v].shape)}: "
                             "the mask maps must be at the training resolution")
        views.append((viewmat[0], K[0], W, H))
    # a view without a kept mask (e.g. one of the views mask_every leaves out) counts nothing: not rendered
    active = [v for v in range(V) if bool(keeps[v].any())]
    if progress is not None:
        for _ in range(V - len(active)):
            progress(1)
    a0 = 0
    while a0 < len(active):
        W, H = views[active[a0]][2], views[active[a0]][3]
        a1 = a0 + 1
        while a1 < len(active) and a1 - a0 < views_per_group and views[active[a1]][2:] == (W, H):
            a1 += 1
        vs = active[a0:a1]
        proj = rendering.project(model.backend, means, quats, scales, opac,
                                 torch.stack([views[v][0] for v in vs]), torch.stack([views[v][1] for v in vs]),
                                 W, H, rasterize_mode=model.config.rasterize_mode, near_plane=model.scene_near_plane())
        pairs = visible_pairs(proj, groups, k1 + 1, tile, ROOT_MIN_GAUSSIANS)
        real = torch.nonzero(pairs.leaf < k1).squeeze(1)
        maps = torch.stack([mask_maps[v].to(device).long() for v in vs])  # [G, H, W]
        size = torch.tensor([[W, H]], device=device)
        M = max([int(tables[v].shape[0]) for v in vs] + [1])
        table = torch.zeros(len(vs), M, feat.shape[1], device=device)
        keep = torch.zeros(len(vs), M, dtype=torch.bool, device=device)
        area = torch.zeros(len(vs), M, device=device)
        for i, v in enumerate(vs):
            m = int(tables[v].shape[0])
            table[i, :m] = tables[v].to(device, table.dtype)
            keep[i, :m] = keeps[v].to(device)
            ids = maps[i][maps[i] >= 0]
            area[i, :m] = torch.bincount(ids, minlength=m)[:m].to(area.dtype)
        batches = crop_batches(pairs, real, tile, batch_pixels) if real.numel() else []
        for sel, entry_image, entry_gaussian, offset, cw, ch in batches:
            B = sel.numel()
            render, alpha = rendering.rasterize_subsets(
                model.backend, proj, feat, image_camera=pairs.view[sel], entry_image=entry_image,
                entry_gaussian=entry_gaussian, image_offset=offset, width=cw, height=ch, tile_size=tile)
            g = pairs.view[sel]  # view within the group
            _, _, inside, ids = crop_mask_ids(maps, g, offset, cw, ch, size.expand(B, 2))
            a = alpha[..., 0] * inside
            seen = a.flatten(1).amax(1) > ROOT_MIN_ALPHA  # [B]
            # masks_in_root over every crop at once
            hit = (a > ROOT_SILHOUETTE) & (ids >= 0) & (ids < M)
            img, yy, xx = torch.nonzero(hit, as_tuple=True)
            key = img * M + ids[img, yy, xx]
            inter = torch.bincount(key, minlength=B * M).view(B, M).to(render.dtype)
            fsum = render.new_zeros(B * M, render.shape[-1]).index_add_(0, key, render[img, yy, xx])
            mean = fsum.view(B, M, -1) / inter.clamp_min(1)[..., None]
            cover = inter / (area[g] + 1e-6)
            d = table[g] - mean
            kept = keep[g] & (cover > MIN_COVER) & (d.abs().sum(-1) < MAX_L1) & (d.square().sum(-1).sqrt() < MAX_L2)
            got = kept.sum(1).clamp(max=MAX_MASKS).cpu()
            ok = (seen.cpu() & (got > 0)).nonzero().squeeze(1)
            pair_roots = pairs.leaf[sel].cpu()
            gv = torch.tensor(vs)[g.cpu()]
            occurs[gv[ok], pair_roots[ok]] = True
            counts.scatter_reduce_(0, pair_roots[ok], got[ok], reduce="amax")
        if progress is not None:
            for _ in vs:
                progress(1)
        a0 = a1
    return counts, occurs
