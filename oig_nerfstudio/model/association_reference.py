"""The 3D-2D association's slow, obviously-correct reference path (docs/method.md, "Association").

As the official code's stage 3 does it: in every training view, one projection for the visibility (the
leaves with fewer than ``min_visible`` visible Gaussians are skipped, and those whose root is absent from
the view when the inputs carry the root gate), then every other leaf rendered
*alone*, one ``rasterization`` call per (leaf, view), and scored against every mask of the view by the
same rules as the fast path (:func:`~oig_nerfstudio.model.association.score_pairs`). The tests compare
:func:`~oig_nerfstudio.model.association.associate_fast` with :func:`associate_reference`.
"""

from __future__ import annotations

import time
from typing import Optional, Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.association import (
    AssociationInputs,
    AssociationResult,
    _progress,
    camera_depths,
    gate_pairs,
    pair_stats,
    render_view,
    scene_depth,
    score_pairs,
    sort_by_leaf_view,
    visible_pixels,
)


def visible_gaussians(backend: str, inputs: AssociationInputs, view: int) -> Tensor:
    """Gaussians visible in one view at the view's size: projected radius > 0 (beyond the near plane). [N] bool"""
    W, H = int(inputs.sizes[view, 0]), int(inputs.sizes[view, 1])
    proj = rendering.project(backend, inputs.means, inputs.quats, inputs.scales, inputs.opacities,
                             inputs.viewmats[view : view + 1], inputs.Ks[view : view + 1], W, H,
                             rasterize_mode=inputs.rasterize_mode, near_plane=inputs.near_plane)
    return proj.radii[0] > 0


@torch.no_grad()
def render_leaf_reference(backend: str, inputs: AssociationInputs, leaf: int, view: int,
                          subset: Optional[Tensor] = None, colors: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """The leaf rendered alone in one view at the view's size: alpha [H, W] and feature [H, W, C].
    ``subset`` [N] bool: only the leaf's Gaussians in it (the visible ones, as the reference renders).
    ``colors`` [N, D]: composite these per-Gaussian values instead of ``inputs.leaf_features``."""
    sel = inputs.leaf_ids == leaf
    if subset is not None:
        sel = sel & subset
    colors = inputs.leaf_features if colors is None else colors
    render, alpha = render_view(backend, inputs, view, colors, sel)
    return alpha, render


@torch.no_grad()
def associate_reference(backend: str, inputs: AssociationInputs, progress: bool = True) -> AssociationResult:
    """Slow, obviously-correct association: in every view, every leaf with at least ``min_visible``
    visible Gaussians (and its root present in the view, with the root gate) rendered alone, one call each."""
    t0 = time.perf_counter()
    M = inputs.mask_areas.shape[1]
    L, V = inputs.num_leaves, inputs.viewmats.shape[0]
    C = inputs.leaf_features.shape[1]
    with_depth = inputs.overlap == "visible_coverage"
    leaves, views, masks, scores = [], [], [], []
    p_leaf, p_view, p_sil, p_score = [], [], [], []
    calls = 0
    with _progress("Association (reference): views", V, progress) as advance:
        for view in range(V):
            visible = visible_gaussians(backend, inputs, view)
            if with_depth:  # the leaf's own depth as one more channel of its alone-render
                scene = scene_depth(backend, inputs, view)
                colors = torch.cat([inputs.leaf_features, camera_depths(inputs, view)[:, None]], 1)
            open_leaves = gate_pairs(inputs, torch.arange(L, device=inputs.means.device),
                                     torch.full((L,), view, dtype=torch.long, device=inputs.means.device)).tolist()
            for leaf in range(L):
                if not open_leaves[leaf]:
                    continue  # the reference's `bClusterOccur[root] == False: continue`
                subset = (inputs.leaf_ids == leaf) & visible
                if int(subset.sum()) < inputs.min_visible:
                    continue  # the reference's `filter_idx.sum() < 10: continue`
                if with_depth:
                    alpha, render = render_leaf_reference(backend, inputs, leaf, view, subset=subset, colors=colors)
                    feat, seen = render[..., :C], visible_pixels(alpha, render[..., C], scene,
                                                                 inputs.visibility_tolerance)[None]
                else:
                    alpha, feat = render_leaf_reference(backend, inputs, leaf, view, subset=subset)
                    seen = None
                calls += 1
                H, W = alpha.shape
                ids = inputs.mask_maps[view, :H, :W]
                valid = torch.ones_like(ids, dtype=torch.bool)
                inter, sil_area, leaf_feat = pair_stats(alpha[None], feat[None], ids[None], valid[None],
                                                        inputs.silhouette_threshold, M, inputs.unpremultiply,
                                                        visible=seen)
                seen_area = None
                if seen is not None:
                    seen_area = ((alpha[None] > inputs.silhouette_threshold) & seen).flatten(1).sum(1)
                v = torch.tensor([view], device=alpha.device)
                best, score = score_pairs(inputs, v, inter, sil_area, leaf_feat, visible_area=seen_area)
                p_leaf.append(leaf)
                p_view.append(view)
                p_sil.append(int(sil_area[0]))
                p_score.append(float(score[0]))
                if int(best[0]) >= 0:
                    leaves.append(leaf)
                    views.append(view)
                    masks.append(int(best[0]))
                    scores.append(float(score[0]))
            advance()
    device = inputs.means.device
    rendering.maybe_cuda_sync(device)
    return sort_by_leaf_view(AssociationResult(
        torch.tensor(leaves, dtype=torch.long, device=device),
        torch.tensor(views, dtype=torch.long, device=device),
        torch.tensor(masks, dtype=torch.long, device=device),
        torch.tensor(scores, dtype=torch.float32, device=device),
        time.perf_counter() - t0,
        num_pairs_rendered=calls,
        num_calls=calls,
        pair_leaf=torch.tensor(p_leaf, dtype=torch.long, device=device),
        pair_view=torch.tensor(p_view, dtype=torch.long, device=device),
        pair_silhouette=torch.tensor(p_sil, dtype=torch.long, device=device),
        pair_best_score=torch.tensor(p_score, dtype=torch.float32, device=device),
        overlap=inputs.overlap,
    ))
