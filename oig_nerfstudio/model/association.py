"""Instance-level 3D-2D association (paper appendix "Instance-Level 3D-2D Association").

For every leaf cluster i and training view, the leaf is rendered *alone* (only its own Gaussians,
so nothing occludes it) and compared with every SAM mask j of that view:

    S_ij = IoU(binarise(M^i), B^j) * (1 - ||M^i - P^j||_1)

as the official code's stage 3 does it (``construct_pseudo_ins_feat(mode="lang")`` in
OpenGaussian's / OpenInsGaussian's ``train.py``):

- a (leaf, view) pair is skipped when fewer than ``min_visible`` (10) of the leaf's Gaussians are
  visible in the view (projected radius > 0 with the model's near plane, the reference's ``radii > 0``),
  and when the leaf's root is absent from the view (``root_occurs``: the adaptive k2's per-view test at
  the fine stage's start, the reference's ``bClusterOccur``: fewer than 100 visible Gaussians with all
  scales below 0.5, alpha never above 0.8, or no pseudo-GT mask kept);
- ``binarise``: alpha > ``silhouette_threshold`` (0.8);
- ``M^i`` in the feature term is the leaf's mean rendered feature over its silhouette pixels: the
  *continuous* instance features ``(normalize(f) + 1) / 2`` of its Gaussians, alpha-blended
  (premultiplied, black background) and averaged over the silhouette's pixels, with no division by
  alpha (the reference's ``pair_mask_feature_mean``);
- ``P^j`` is mask j filled with its mean feature in the end-of-training render of the same
  continuous features over the whole scene; a mask whose rendered feature varies too much over its
  pixels (the variance per channel, averaged over the channels, above 0.006) is dropped, unless it
  has more than 0.8 x the pixels of the view's largest mask (likely background, where a large
  variance is unavoidable): the reference's filtered pseudo labels;
- the L1 distance is the L1 norm of the difference of the two C-dimensional mean features (the sum
  over channels, features in [0, 1]); pairs whose features differ by more than 1 score below 0 and
  are never matched, which is what lets the feature term veto occluded or unrelated masks;
- the best mask is the leaf's match in that view when S > ``association_threshold`` (0.2).

Beyond the reference, ``overlap="coverage"`` (``association_overlap``) replaces the IoU by the share
of the leaf's silhouette inside the mask, ``|sil & B^j| / |sil|``: a leaf that is one fragment of an
object (a small part of the object's mask, so a small IoU) then still scores high against its
object's mask and inherits the object's language. ``overlap="visible_coverage"`` is the same share
counted only over the silhouette pixels where the leaf is actually visible in the full scene: the
leaf's alone-render gives its expected depth (alpha-weighted, divided by its alpha), one render of all
Gaussians per view gives the scene's, and a silhouette pixel counts when the leaf's depth there is at
most ``visibility_tolerance`` (relative, default 5%) behind the scene's; the score is
``|visible sil & B^j| / |visible sil|`` times the same feature term (the leaf's mean feature over its
whole silhouette), and a leaf with no visible silhouette pixel in a view is unmatched there. A floor
patch hidden behind an object then no longer "covers" the object's mask. Both paths compute every
overlap from the same intersections, so they agree for each of them.

Every rendered (leaf, view) pair's silhouette size and best score (matched or not) are kept on the
result, so :func:`leaf_outcomes` can say why a leaf got no language.

Two implementations compute exactly the same thing:

- :func:`~oig_nerfstudio.model.association_reference.associate_reference`: per view, one projection
  for the visibility, then one ``rasterization`` call per visible leaf, as the reference does; slow
  and obviously right, kept as the tests' reference;
- :func:`associate_fast` (here): all Gaussians are projected once per group of views, then every (leaf,
  view) pair with enough visible Gaussians is rendered as a *crop* covering only the tiles its
  Gaussians touch, many crops per rasterization call, each crop compositing only its own leaf's
  Gaussians. Crops are aligned to the 16-px tile grid and offsets are integers, so each crop
  composites exactly like the full-image, leaf-only render (a test checks this to 1e-4). Views of
  one group are projected at the group's largest size: give the views one size (as datasets do)
  for the two paths to agree on visibility.

What lives where: this module holds the inputs and the result, the score, the scene depth and
visibility, and the fast path; the per-mask statistics and the mask filter (shared with the codebook's
pseudo ground truth) are :mod:`~oig_nerfstudio.model.mask_statistics`; the per-leaf reference is
:mod:`~oig_nerfstudio.model.association_reference`; the per-Gaussian mask votes are
:mod:`~oig_nerfstudio.model.mask_votes`; the core rescue is :mod:`~oig_nerfstudio.model.rescue`; and
:func:`~oig_nerfstudio.model.language.associate_leaves`, the entry point that picks a path for a trained
model, is in :mod:`~oig_nerfstudio.model.language`.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, List, Optional, Tuple

import torch
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.mask_statistics import keep_masks, mask_feature_statistics
from oig_nerfstudio.progress import loop_progress

MIN_VISIBLE = 10
"""A (leaf, view) pair is skipped when fewer of the leaf's Gaussians are visible (reference: 10)."""
VISIBILITY_TOLERANCE = 0.05
"""visible_coverage: a silhouette pixel counts when the leaf's depth is at most this fraction behind the scene's."""
NEAR_PLANE = 0.2
"""Nearest depth drawn (scene units) when the inputs do not say: the reference rasterizer's 0.2 at scale 1."""


@dataclass
class AssociationInputs:
    """Everything the association reads, at association resolution.

    means [N,3], quats [N,4], scales [N,3] (activated), opacities [N] (activated),
    leaf_ids [N], leaf_features [N, C] (the per-Gaussian features a leaf is rendered with: the
    continuous rendered instance features by default), viewmats [V,4,4], Ks [V,3,3], sizes [V,2]
    (width, height), mask_maps [V,H,W] int64 (-1 none, padded with -1), mask_areas [V, M] (pixels
    per mask), mask_features [V, M, C] (P^j), num_leaves; mask_keep [V, M] bool (masks that may be
    matched; None: all), min_visible (visible Gaussians a pair needs), unpremultiply (divide the
    leaf's summed feature by its summed alpha instead of its pixel count: not the reference),
    overlap ("iou", the reference, "coverage": the share of the silhouette inside the mask, or
    "visible_coverage": that share over the silhouette pixels visible in the full scene),
    visibility_tolerance (visible_coverage: how far, relative to the scene's depth, the leaf's depth
    may lie behind it), near_plane (nearest depth drawn, scene units: the model's), leaf_roots [L] and
    root_occurs [V, k1] bool (the root gate: a leaf is not matched in a view where its root is absent;
    None: no gate).
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    leaf_ids: Tensor
    leaf_features: Tensor
    viewmats: Tensor
    Ks: Tensor
    sizes: Tensor
    mask_maps: Tensor
    mask_areas: Tensor
    mask_features: Tensor
    num_leaves: int
    silhouette_threshold: float
    score_threshold: float
    rasterize_mode: str = "classic"
    mask_keep: Optional[Tensor] = None
    min_visible: int = MIN_VISIBLE
    unpremultiply: bool = False
    overlap: str = "iou"
    visibility_tolerance: float = VISIBILITY_TOLERANCE
    near_plane: float = NEAR_PLANE
    leaf_roots: Optional[Tensor] = None
    root_occurs: Optional[Tensor] = None

    @property
    def width(self) -> int:
        return int(self.sizes[:, 0].max())

    @property
    def height(self) -> int:
        return int(self.sizes[:, 1].max())


@dataclass
class AssociationResult:
    """Matched (leaf, view, mask) triples with their scores; ``seconds`` is the time taken.

    ``pair_*``: every rendered (leaf, view) pair, matched or not, sorted by (leaf, view): its leaf,
    view, silhouette pixels and best score over the usable masks (-1 when none is usable). ``overlap``:
    the overlap term the scores used.
    """

    leaf_index: Tensor
    view_index: Tensor
    mask_index: Tensor
    score: Tensor
    seconds: float
    num_pairs_rendered: int = 0
    num_calls: int = 0
    pair_leaf: Optional[Tensor] = None
    pair_view: Optional[Tensor] = None
    pair_silhouette: Optional[Tensor] = None
    pair_best_score: Optional[Tensor] = None
    overlap: str = "iou"


OVERLAPS = ("iou", "coverage", "visible_coverage")
"""Overlap terms of the score: the reference's IoU, the share of the leaf's silhouette inside the mask, or
that share over the silhouette pixels where the leaf is visible in the full scene."""


@contextmanager
def _progress(description: str, total: int, enabled: bool = True) -> Iterator:
    """A transient progress bar on a terminal, plain lines in a log (:func:`oig_nerfstudio.progress.loop_progress`);
    yields ``advance(n)``."""
    with loop_progress(description, total, enabled=enabled, console=CONSOLE, transient=True) as advance:
        yield advance


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------
def downscale_mask_map(mask_map: Tensor, factor: int, height: int, width: int) -> Tensor:
    """Nearest downscale by an integer factor, sampling each block's centre pixel. [h, w]"""
    if factor > 1:
        mask_map = mask_map[factor // 2 :: factor, factor // 2 :: factor]
    out = torch.full((height, width), -1, dtype=torch.long, device=mask_map.device)
    h, w = min(height, mask_map.shape[0]), min(width, mask_map.shape[1])
    out[:h, :w] = mask_map[:h, :w].long()
    return out


@torch.no_grad()
def build_inputs(model, datamanager, progress: bool = True) -> AssociationInputs:
    """Collect cameras, masks, P^j and the Gaussians from a trained model and its datamanager."""
    cfg = model.config
    book = model.codebook
    if book is None or not book.has_fine:
        raise RuntimeError("association needs the fine codebook (leaf clusters): train through the fine stage first")
    device = model.device
    d = max(1, int(cfg.association_downscale))
    cams = datamanager.train_dataset.cameras
    V = len(cams)
    cams_small = cams.to(device)
    cams_small = type(cams_small)(
        camera_to_worlds=cams_small.camera_to_worlds,
        fx=cams_small.fx / d,
        fy=cams_small.fy / d,
        cx=cams_small.cx / d,
        cy=cams_small.cy / d,
        width=(cams_small.width // d),
        height=(cams_small.height // d),
        camera_type=cams_small.camera_type,
    )
    viewmats = rendering.get_viewmat(cams_small.camera_to_worlds)
    Ks = cams_small.get_intrinsics_matrices().to(device)
    sizes = torch.stack([cams_small.width[:, 0], cams_small.height[:, 0]], -1).long()
    W, H = int(sizes[:, 0].max()), int(sizes[:, 1].max())
    maps = [
        downscale_mask_map(datamanager.train_mask_maps[v].to(device), d, int(sizes[v, 1]), int(sizes[v, 0]))
        for v in range(V)
    ]
    mask_maps = torch.full((V, H, W), -1, dtype=torch.long, device=device)
    for v, m in enumerate(maps):
        mask_maps[v, : m.shape[0], : m.shape[1]] = m
    M = max(1, int(mask_maps.max()) + 1)

    continuous = model.rendered_instance_features().detach()  # (normalize(f) + 1) / 2, [N, C]
    if cfg.association_leaf_feature == "continuous":
        leaf_features = continuous
    elif cfg.association_leaf_feature == "codebook":
        leaf_features = book.rendered_leaf_features().to(device)  # per Gaussian
    else:
        raise ValueError(f"association_leaf_feature must be 'continuous' or 'codebook', got {cfg.association_leaf_feature!r}")
    if cfg.association_mask_feature == "final":
        mask_source = continuous
    elif cfg.association_mask_feature == "pseudo_gt":
        mask_source = model.pgt_features.to(device) if model.pgt_features is not None else continuous
    else:
        raise ValueError(f"association_mask_feature must be 'final' or 'pseudo_gt', got {cfg.association_mask_feature!r}")

    # P^j: per-mask mean of the full-scene render; the variance filter of the reference's pseudo labels
    C = mask_source.shape[1]
    mask_features = torch.zeros(V, M, C, device=device)
    mask_areas = torch.zeros(V, M, dtype=torch.long, device=device)
    mask_keep = torch.zeros(V, M, dtype=torch.bool, device=device)
    with _progress("Association: mask features", V, progress) as advance:
        for v in range(V):
            out = model.render(cams_small[v : v + 1], {"p": mask_source}, rgb=False)
            f = out["p"][: maps[v].shape[0], : maps[v].shape[1]]
            mask_features[v], var, mask_areas[v] = mask_feature_statistics(f, maps[v], M)
            mask_keep[v] = keep_masks(var, mask_areas[v], cfg.association_mask_variance)
            advance()

    leaf_roots, root_occurs = root_gate(model, V)
    p = model.gauss_params
    return AssociationInputs(
        means=p["means"].detach(),
        quats=p["quats"].detach(),
        scales=torch.exp(p["scales"].detach()),
        opacities=torch.sigmoid(p["opacities"].detach()).squeeze(-1),
        leaf_ids=book.leaf_ids.to(device),
        leaf_features=leaf_features,
        viewmats=viewmats,
        Ks=Ks,
        sizes=sizes,
        mask_maps=mask_maps,
        mask_areas=mask_areas,
        mask_features=mask_features,
        num_leaves=int(book.num_leaves),
        silhouette_threshold=float(cfg.silhouette_threshold),
        score_threshold=float(cfg.association_threshold),
        rasterize_mode=cfg.rasterize_mode,
        mask_keep=mask_keep,
        min_visible=int(cfg.association_min_visible),
        unpremultiply=bool(cfg.association_unpremultiply),
        overlap=str(getattr(cfg, "association_overlap", "iou")),
        visibility_tolerance=float(getattr(cfg, "association_visibility_tolerance", VISIBILITY_TOLERANCE)),
        near_plane=float(model.scene_near_plane()),
        leaf_roots=leaf_roots,
        root_occurs=root_occurs,
    )


def root_gate(model, num_views: int) -> Tuple[Optional[Tensor], Optional[Tensor]]:
    """The association's root gate of a trained model: each leaf's root [L] and the roots occurring per
    training view [V, k1] (``model.root_occurs``, from the adaptive k2 at the fine stage's start), or
    (None, None) when ``association_root_gate`` is off or the model has no per-view roots (adaptive k2 off or by
    the earlier rule: then, with a log line, no gate)."""
    book = model.codebook
    if not bool(getattr(model.config, "association_root_gate", True)):
        return None, None
    occurs = getattr(model, "root_occurs", None)
    if occurs is None:
        CONSOLE.log("Association: no per-view root occurrence (it comes from the reference's adaptive k2 at the fine "
                    "stage's start), so no root gate: every root is tried in every view")
        return None, None
    if tuple(occurs.shape) != (num_views, book.num_roots):
        CONSOLE.log(f"[yellow]Association: the roots per view were found for {tuple(occurs.shape)} (views, roots) "
                    f"but the binding has {num_views} views and {book.num_roots} roots: no root gate")
        return None, None
    return book.leaf_to_coarse.to(model.device).long(), occurs.to(model.device).bool()


def gate_pairs(inputs: AssociationInputs, leaf: Tensor, view: Tensor) -> Tensor:
    """Which (leaf, view) pairs the root gate lets through (all without a gate). [P] bool"""
    if inputs.root_occurs is None or inputs.leaf_roots is None:
        return torch.ones_like(leaf, dtype=torch.bool)
    return inputs.root_occurs[view, inputs.leaf_roots[leaf]]


# ----------------------------------------------------------------------------------------------
# scoring, shared by both paths
# ----------------------------------------------------------------------------------------------
def score_pairs(
    inputs: AssociationInputs, views: Tensor, inter: Tensor, sil_area: Tensor, leaf_feat: Tensor,
    visible_area: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """S_ij for B (leaf, view) pairs against every mask of their view; best mask and its score.

    The overlap term is the IoU (reference) or, with ``inputs.overlap == "coverage"``, the share of
    the silhouette inside the mask, ``inter / sil_area``; with ``"visible_coverage"``, ``inter`` counts
    the visible silhouette pixels only and the share is ``inter / visible_area`` (a pair without a
    visible silhouette pixel is unmatched).

    Args:
        views: view of each pair. [B]
        inter: silhouette/mask intersections. [B, M]
        sil_area: silhouette pixels. [B]
        leaf_feat: the leaf's mean rendered feature over its silhouette. [B, C]
        visible_area: visible silhouette pixels (:func:`visible_pixels`), needed by visible_coverage. [B]

    Returns:
        best mask [B] (-1 when no mask scores above the threshold) and its score [B]; masks without
        pixels or dropped by ``mask_keep`` score -1.
    """
    area = inputs.mask_areas[views].to(inter.dtype)  # [B, M]
    if inputs.overlap == "iou":
        union = sil_area[:, None].to(inter.dtype) + area - inter
        overlap = inter / union.clamp_min(1)
    elif inputs.overlap == "coverage":
        overlap = inter / sil_area[:, None].to(inter.dtype).clamp_min(1)
    elif inputs.overlap == "visible_coverage":
        if visible_area is None:
            raise ValueError("the visible_coverage overlap needs visible_area (the visible silhouette pixels per pair)")
        overlap = inter / visible_area[:, None].to(inter.dtype).clamp_min(1)
    else:
        raise ValueError(f"association overlap must be one of {OVERLAPS}, got {inputs.overlap!r}")
    dist = (leaf_feat[:, None, :] - inputs.mask_features[views]).abs().sum(-1)  # L1 distance of the mean features
    score = overlap * (1.0 - dist)
    usable = area > 0
    if inputs.mask_keep is not None:
        usable = usable & inputs.mask_keep[views]
    score = torch.where(usable, score, torch.full_like(score, -1.0))
    best_score, best = score.max(dim=1)
    ok = (best_score > inputs.score_threshold) & (sil_area > 0)
    if inputs.overlap == "visible_coverage":
        ok = ok & (visible_area > 0)
    return torch.where(ok, best, torch.full_like(best, -1)), best_score


def pair_stats(alpha: Tensor, feat: Tensor, ids: Tensor, valid: Tensor, thr: float, M: int,
               unpremultiply: bool = False, visible: Optional[Tensor] = None):
    """Per-image statistics of B renders. alpha [B,h,w], feat [B,h,w,C] (premultiplied), ids [B,h,w]
    (-1 none), valid [B,h,w] (pixel inside the camera image) -> inter [B,M], sil_area [B], leaf_feat
    [B,C]: the summed feature over the silhouette divided by its pixel count (the reference), or by its
    summed alpha (``unpremultiply``). ``visible`` [B,h,w] bool (:func:`visible_pixels`): ``inter``
    counts only the silhouette pixels where the leaf is visible (``sil_area`` and ``leaf_feat`` stay
    over the whole silhouette)."""
    B = alpha.shape[0]
    sil = (alpha > thr) & valid
    sil_area = sil.flatten(1).sum(1)
    f_sum = (feat * sil[..., None]).flatten(1, 2).sum(1)
    if unpremultiply:
        leaf_feat = f_sum / (alpha * sil).flatten(1).sum(1).clamp_min(1e-12)[:, None]
    else:
        leaf_feat = f_sum / sil_area.clamp_min(1).to(f_sum.dtype)[:, None]
    hit = sil & (ids >= 0)
    if visible is not None:
        hit = hit & visible
    key = (torch.arange(B, device=alpha.device)[:, None, None] * M + ids.clamp_min(0))[hit]
    inter = torch.bincount(key, minlength=B * M).reshape(B, M).to(alpha.dtype)
    return inter, sil_area, leaf_feat


# ----------------------------------------------------------------------------------------------
# scene depth and visibility, shared by both paths and the mask votes
# ----------------------------------------------------------------------------------------------
def camera_depths(inputs: AssociationInputs, view: int) -> Tensor:
    """Every Gaussian's depth in one view (camera-space z of its mean, as the projection's). [N]"""
    vm = inputs.viewmats[view]
    return inputs.means @ vm[2, :3] + vm[2, 3]


def render_view(backend: str, inputs: AssociationInputs, view: int, colors: Tensor,
                sel: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Composite per-Gaussian ``colors`` [N, D] of the Gaussians in ``sel`` ([N] bool; all when None) in one
    view at the view's size: render [H, W, D] and alpha [H, W]."""
    if sel is not None:
        means, quats, scales, opacities, colors = (inputs.means[sel], inputs.quats[sel], inputs.scales[sel],
                                                   inputs.opacities[sel], colors[sel])
    else:
        means, quats, scales, opacities = inputs.means, inputs.quats, inputs.scales, inputs.opacities
    W, H = int(inputs.sizes[view, 0]), int(inputs.sizes[view, 1])
    render, alpha, _ = rendering.rasterization(
        backend, means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
        viewmats=inputs.viewmats[view : view + 1], Ks=inputs.Ks[view : view + 1], width=W, height=H,
        packed=False, rasterize_mode=inputs.rasterize_mode, near_plane=inputs.near_plane)
    return render[0], alpha[0, ..., 0]


@torch.no_grad()
def scene_depth(backend: str, inputs: AssociationInputs, view: int) -> Tensor:
    """Expected depth of the full scene (all Gaussians, alpha-weighted, divided by the alpha) in one view
    at the view's size. [H, W] (0 where nothing is rendered)"""
    render, alpha = render_view(backend, inputs, view, camera_depths(inputs, view)[:, None])
    return render[..., 0] / alpha.clamp_min(1e-12)


def visible_pixels(alpha: Tensor, depth_sum: Tensor, scene: Tensor, tolerance: float) -> Tensor:
    """Pixels where a leaf rendered alone is visible in the full scene: its expected depth
    (``depth_sum / alpha``) at most ``tolerance`` x the scene's depth behind the scene's. All [..., h, w]."""
    return depth_sum / alpha.clamp_min(1e-12) <= scene * (1.0 + tolerance)


# ----------------------------------------------------------------------------------------------
# fast path: shared projection, tile-aligned crops, many crops per call
# ----------------------------------------------------------------------------------------------
@dataclass
class VisiblePairs:
    """(leaf, view) pairs of a group of views with enough visible Gaussians, and their entries."""

    leaf: Tensor  # [P]
    view: Tensor  # [P] (index into the group)
    tile_min: Tensor  # [P, 2] (x, y) in tiles, inclusive
    tile_max: Tensor  # [P, 2] exclusive
    entry_pair: Tensor  # [E] pair of each entry, sorted (over every visible pair, kept or not)
    entry_gaussian: Tensor  # [E]
    pair_start: Tensor  # [P] first entry of each pair
    pair_count: Tensor  # [P] visible Gaussians of the pair


def visible_pairs(proj: rendering.Projection, leaf_ids: Tensor, num_leaves: int, tile: int,
                  min_visible: int = 1) -> VisiblePairs:
    """The (leaf, view) pairs with at least ``min_visible`` visible Gaussians (radius > 0) and their crops."""
    C = proj.radii.shape[0]
    device = proj.radii.device
    cam, g = torch.nonzero(proj.radii > 0, as_tuple=True)
    leaf = leaf_ids[g]
    key = leaf * C + cam
    key, order = torch.sort(key, stable=True)
    cam, g = cam[order], g[order]
    uniq, inverse, counts = torch.unique_consecutive(key, return_inverse=True, return_counts=True)
    P = uniq.numel()
    r = proj.radii[cam, g].to(proj.means2d.dtype)
    m = proj.means2d[cam, g]
    tw = (proj.width + tile - 1) // tile
    th = (proj.height + tile - 1) // tile
    # gsplat's isect_tiles ranges, per Gaussian, then their union per pair
    tmin = torch.stack([torch.floor((m[:, 0] - r) / tile).clamp(0, tw), torch.floor((m[:, 1] - r) / tile).clamp(0, th)], -1)
    tmax = torch.stack([torch.ceil((m[:, 0] + r) / tile).clamp(0, tw), torch.ceil((m[:, 1] + r) / tile).clamp(0, th)], -1)
    pmin = torch.full((P, 2), float("inf"), device=device).scatter_reduce(
        0, inverse[:, None].expand(-1, 2), tmin, reduce="amin", include_self=True
    )
    pmax = torch.full((P, 2), float("-inf"), device=device).scatter_reduce(
        0, inverse[:, None].expand(-1, 2), tmax, reduce="amax", include_self=True
    )
    start = torch.cumsum(counts, 0) - counts
    keep = torch.nonzero(counts >= min_visible).squeeze(1)  # the reference's `filter_idx.sum() < 10: continue`
    return VisiblePairs(
        leaf=(uniq // C)[keep],
        view=(uniq % C)[keep],
        tile_min=pmin.long()[keep],
        tile_max=pmax.long()[keep],
        entry_pair=inverse,
        entry_gaussian=g,
        pair_start=start[keep],
        pair_count=counts[keep],
    )


def select_pairs(pairs: VisiblePairs, keep: Tensor) -> VisiblePairs:
    """The pairs where ``keep`` [P] bool is True (their entries stay where they are)."""
    if bool(keep.all()):
        return pairs
    return VisiblePairs(leaf=pairs.leaf[keep], view=pairs.view[keep], tile_min=pairs.tile_min[keep],
                        tile_max=pairs.tile_max[keep], entry_pair=pairs.entry_pair, entry_gaussian=pairs.entry_gaussian,
                        pair_start=pairs.pair_start[keep], pair_count=pairs.pair_count[keep])


def crop_batches(pairs: VisiblePairs, idx: Tensor, tile: int,
                 batch_pixels: int) -> Iterator[Tuple[Tensor, Tensor, Tensor, Tensor, int, int]]:
    """The pairs ``idx`` as batches of crops for :func:`~oig_nerfstudio.model.rendering.rasterize_subsets`.

    Pairs are bucketed by crop size (powers of two in tiles) so that a batch shares one canvas size, and a
    batch holds at most ``batch_pixels`` crop pixels (at least one pair). Yields ``(sel, entry_image,
    entry_gaussian, offset, width, height)``: the batch's pairs [B], each entry's image in the batch and
    Gaussian, each crop's top-left pixel (x, y) [B, 2], and the canvas size.
    """
    device = idx.device
    ext = (pairs.tile_max[idx] - pairs.tile_min[idx]).clamp_min(1)  # crop size in tiles
    bucket = torch.ceil(torch.log2(ext.float())).long()
    bkey = bucket[:, 0] * 64 + bucket[:, 1]
    for b in torch.unique(bkey).tolist():
        part = torch.nonzero(bkey == b).squeeze(1)
        cw = int(ext[part, 0].max()) * tile
        ch = int(ext[part, 1].max()) * tile
        per_call = max(1, batch_pixels // (cw * ch))
        for s in range(0, part.numel(), per_call):
            sel = idx[part[s : s + per_call]]
            counts = pairs.pair_count[sel]
            entry_image = torch.repeat_interleave(torch.arange(sel.numel(), device=device), counts)
            local = torch.arange(int(counts.sum()), device=device) - torch.repeat_interleave(
                torch.cumsum(counts, 0) - counts, counts
            )
            entry = torch.repeat_interleave(pairs.pair_start[sel], counts) + local
            yield sel, entry_image, pairs.entry_gaussian[entry], pairs.tile_min[sel] * tile, cw, ch


def crop_mask_ids(mask_maps: Tensor, maps: Tensor, offset: Tensor, width: int, height: int,
                  sizes: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """The mask ids under B crops of ``width`` x ``height`` pixels.

    Args:
        mask_maps: mask id per pixel, -1 none, padded with -1. [V, H, W]
        maps: the mask map of each crop. [B]
        offset: each crop's top-left pixel (x, y). [B, 2]
        sizes: each crop's view size (width, height). [B, 2]

    Returns:
        the crops' rows [B, h] and columns [B, w] in their views, which crop pixels lie inside their view
        [B, h, w], and the mask id under each crop pixel (-1 outside the view). [B, h, w]
    """
    H, W = mask_maps.shape[1:]
    ys = offset[:, 1, None] + torch.arange(height, device=offset.device)[None]
    xs = offset[:, 0, None] + torch.arange(width, device=offset.device)[None]
    inside = (ys[:, :, None] < sizes[:, 1, None, None]) & (xs[:, None, :] < sizes[:, 0, None, None])
    ids = mask_maps[maps[:, None, None], ys.clamp_max(H - 1)[:, :, None], xs.clamp_max(W - 1)[:, None, :]]
    return ys, xs, inside, torch.where(inside, ids, torch.full_like(ids, -1))


@torch.no_grad()
def associate_fast(
    backend: str,
    inputs: AssociationInputs,
    views_per_group: int = 16,
    batch_pixels: int = 1 << 25,
    tile: int = 16,
    keep_renders: bool = False,
    progress: bool = True,
) -> AssociationResult:
    """Batched association (see module docstring); same result as :func:`associate_reference`.

    Args:
        backend: concrete rasterizer backend.
        inputs: from :func:`build_inputs`.
        views_per_group: cameras projected together (memory: N x this).
        batch_pixels: crop pixels composited per rasterization call.
        keep_renders: also return every crop (for the tests): ``result.renders`` is a list of
            (leaf, view, x0, y0, alpha [h, w], feature [h, w, C]).
        progress: show a progress bar over the views (on a terminal).
    """
    t0 = time.perf_counter()
    device = inputs.means.device
    V = inputs.viewmats.shape[0]
    M = inputs.mask_areas.shape[1]
    W, H = inputs.width, inputs.height
    out_leaf, out_view, out_mask, out_score = [], [], [], []
    all_leaf, all_view, all_sil, all_score = [], [], [], []
    kept: List = []
    n_pairs = n_calls = 0
    C = inputs.leaf_features.shape[1]
    with_depth = inputs.overlap == "visible_coverage"
    # visible_coverage: the world position as 3 more channels; the alpha-weighted camera depth is linear in it
    colors = torch.cat([inputs.leaf_features, inputs.means], 1) if with_depth else inputs.leaf_features
    with _progress("Association: views", V, progress) as advance:
        for v0 in range(0, V, views_per_group):
            vs = torch.arange(v0, min(V, v0 + views_per_group), device=device)
            proj = rendering.project(
                backend,
                inputs.means,
                inputs.quats,
                inputs.scales,
                inputs.opacities,
                inputs.viewmats[vs],
                inputs.Ks[vs],
                W,
                H,
                rasterize_mode=inputs.rasterize_mode,
                near_plane=inputs.near_plane,
            )
            pairs = visible_pairs(proj, inputs.leaf_ids, inputs.num_leaves, tile, inputs.min_visible)
            pairs = select_pairs(pairs, gate_pairs(inputs, pairs.leaf, vs[pairs.view]))
            if with_depth:
                scene = torch.zeros(vs.numel(), H, W, device=device)
                for i, view in enumerate(vs.tolist()):
                    d = scene_depth(backend, inputs, view)
                    scene[i, : d.shape[0], : d.shape[1]] = d
            P = pairs.leaf.numel()
            n_pairs += P
            if P:
                for sel, entry_image, entry_gaussian, offset, cw, ch in crop_batches(
                    pairs, torch.arange(P, device=device), tile, batch_pixels
                ):
                    B = sel.numel()
                    n_calls += 1
                    render, alpha = rendering.rasterize_subsets(
                        backend,
                        proj,
                        colors,
                        image_camera=pairs.view[sel],
                        entry_image=entry_image,
                        entry_gaussian=entry_gaussian,
                        image_offset=offset,
                        width=cw,
                        height=ch,
                        tile_size=tile,
                    )
                    gview = vs[pairs.view[sel]]  # global view index
                    ys, xs, inside, ids = crop_mask_ids(inputs.mask_maps, gview, offset, cw, ch, inputs.sizes[gview])
                    a = alpha[..., 0]
                    seen = seen_area = None
                    if with_depth:
                        position = render[..., C:]  # alpha-weighted world position [B, ch, cw, 3]
                        vm = inputs.viewmats[gview]
                        depth_sum = (position * vm[:, None, None, 2, :3]).sum(-1) + vm[:, 2, 3, None, None] * a
                        crop = scene[pairs.view[sel][:, None, None], ys.clamp_max(H - 1)[:, :, None],
                                     xs.clamp_max(W - 1)[:, None, :]]
                        seen = visible_pixels(a, depth_sum, crop, inputs.visibility_tolerance) & inside
                        seen_area = ((a > inputs.silhouette_threshold) & seen).flatten(1).sum(1)
                        render = render[..., :C]
                    inter, sil_area, leaf_feat = pair_stats(a, render, ids, inside, inputs.silhouette_threshold, M,
                                                            inputs.unpremultiply, visible=seen)
                    best, score = score_pairs(inputs, gview, inter, sil_area, leaf_feat, visible_area=seen_area)
                    ok = best >= 0
                    all_leaf.append(pairs.leaf[sel])
                    all_view.append(gview)
                    all_sil.append(sil_area.long())
                    all_score.append(score.float())
                    out_leaf.append(pairs.leaf[sel][ok])
                    out_view.append(gview[ok])
                    out_mask.append(best[ok])
                    out_score.append(score[ok])
                    if keep_renders:
                        for i in range(B):
                            kept.append((int(pairs.leaf[sel][i]), int(gview[i]), int(offset[i, 0]), int(offset[i, 1]),
                                         (a[i] * inside[i]).cpu(), (render[i] * inside[i][..., None]).cpu()))
            advance(vs.numel())
    rendering.maybe_cuda_sync(device)

    def cat(xs: List[Tensor], dtype) -> Tensor:
        return torch.cat(xs) if xs else torch.zeros(0, dtype=dtype, device=device)

    res = AssociationResult(
        cat(out_leaf, torch.long),
        cat(out_view, torch.long),
        cat(out_mask, torch.long),
        cat(out_score, torch.float32),
        time.perf_counter() - t0,
        num_pairs_rendered=n_pairs,
        num_calls=n_calls,
        pair_leaf=cat(all_leaf, torch.long),
        pair_view=cat(all_view, torch.long),
        pair_silhouette=cat(all_sil, torch.long),
        pair_best_score=cat(all_score, torch.float32),
        overlap=inputs.overlap,
    )
    if keep_renders:
        res.renders = kept  # type: ignore[attr-defined]
    return sort_by_leaf_view(res)


def sort_by_leaf_view(res: AssociationResult) -> AssociationResult:
    """Order matches, and the rendered pairs, by (leaf, view), the reference's order."""
    if res.pair_leaf is not None and res.pair_leaf.numel():
        key = res.pair_leaf * (int(res.pair_view.max()) + 1) + res.pair_view
        order = torch.argsort(key)
        res.pair_leaf, res.pair_view = res.pair_leaf[order], res.pair_view[order]
        res.pair_silhouette, res.pair_best_score = res.pair_silhouette[order], res.pair_best_score[order]
    if res.leaf_index.numel() == 0:
        return res
    key = res.leaf_index * (int(res.view_index.max()) + 1) + res.view_index
    order = torch.argsort(key)
    res.leaf_index, res.view_index = res.leaf_index[order], res.view_index[order]
    res.mask_index, res.score = res.mask_index[order], res.score[order]
    return res

LEAF_OUTCOMES = ("bound", "empty", "never_visible", "no_silhouette", "below_threshold", "few_views")
"""Why a leaf has (or lacks) language, in the order :func:`leaf_outcomes` tests them."""


def leaf_outcomes(res: AssociationResult, leaf_sizes: Tensor, min_views: int) -> List[str]:
    """Why each leaf got language or not, one of :data:`LEAF_OUTCOMES` per leaf.

    ``empty``: no Gaussians; ``never_visible``: no view with ``min_visible`` visible Gaussians (no
    pair rendered); ``no_silhouette``: rendered, but its alpha never exceeds the silhouette
    threshold; ``below_threshold``: silhouettes, but no view's best score above the association
    threshold; ``few_views``: matched, in fewer than ``min_views`` views; ``bound``: matched in at
    least ``min_views`` views.

    Args:
        res: an association with its rendered pairs (``pair_*``, both paths record them).
        leaf_sizes: Gaussians per leaf. [L]
        min_views: the binding's ``min_views``.
    """
    if res.pair_leaf is None:
        raise ValueError("this association result has no rendered-pair record: run associate_fast / associate_reference")
    L = int(leaf_sizes.numel())
    dev = leaf_sizes.device
    rendered = torch.bincount(res.pair_leaf.to(dev), minlength=L)[:L]
    with_sil = torch.bincount(res.pair_leaf.to(dev)[res.pair_silhouette.to(dev) > 0], minlength=L)[:L]
    matched = torch.bincount(res.leaf_index.to(dev), minlength=L)[:L]
    out = []
    for i in range(L):
        if int(leaf_sizes[i]) == 0:
            out.append("empty")
        elif int(rendered[i]) == 0:
            out.append("never_visible")
        elif int(with_sil[i]) == 0:
            out.append("no_silhouette")
        elif int(matched[i]) == 0:
            out.append("below_threshold")
        elif int(matched[i]) < int(min_views):
            out.append("few_views")
        else:
            out.append("bound")
    return out
