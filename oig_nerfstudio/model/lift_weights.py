"""Mask lifting, step 1: every Gaussian's alpha-blending weight inside every mask of every view.

Beyond the reference (the training-free lifting path, docs/method.md "Lifting"). A pixel p of view v
composites the Gaussians covering it front to back; Gaussian g's blending weight there is

    w_g(p) = T_g(p) alpha_g(p),      T_g(p) = prod_{j in front of g} (1 - alpha_j(p)),

and its weight inside mask k of view v is ``w_g(v, k) = sum_{p in mask k} w_g(p)``; ``W_g(v)``, the sum
over every pixel of the view, is its whole contribution there (about 0 when it is hidden or outside).

Two implementations compute exactly the same ``[N, K + 1]`` table per view (column 0: the pixels of no
mask, column k + 1: mask k):

- :func:`mask_weights` (the fast path): the rendered value of a per-Gaussian colour ``c_g`` is
  ``I(p) = sum_g w_g(p) c_g``, linear in the colours, so the gradient of ``sum_p onehot_k(p) I_k(p)``
  with respect to ``c_g[k]`` is ``sum_{p in mask k} w_g(p)``: one rasterization and one backward pass
  with K + 1 channels give the whole table, for several views of one size at once (gsplat's kernels on
  CUDA, the PyTorch rasterizer elsewhere);
- :func:`mask_weights_reference`: per pixel, the Gaussians of the pixel's tile in depth order, alpha
  and transmittance accumulated in Python with gsplat's rules (alpha clamped to 0.999, skipped below
  1/255, the pixel done before the Gaussian that would bring T to 1e-4); slow and obviously right.

:func:`lift_votes` turns the tables into sparse votes: a Gaussian is a *member* of the mask that holds most of
its weight in a view (the mask graph's evidence, :mod:`oig_nerfstudio.model.lift_grouping`), and it *votes*,
in every view, for the mask under its projected centre, with its blending weight inside that mask (Occam's
LGS picks the pixel under the centre; the weight here is the Gaussian's whole T alpha inside the mask there,
so an occluded centre votes with about 0). :func:`lift_votes_reference` does the same from the reference
tables, one (Gaussian, view) at a time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Iterator, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.association import AssociationInputs, _progress
from oig_nerfstudio.model.torch_rasterizer import ALPHA_MAX, ALPHA_THRESHOLD, TRANSMITTANCE_MIN


@dataclass
class LiftVotes:
    """Every Gaussian's votes for the masks it blends into (:func:`lift_votes`).

    Masks are numbered globally: view v's mask k is ``mask_offset[v] + k``. An entry is a (Gaussian, mask) pair
    of a view where the Gaussian is visible and either a member of the mask or has its centre on it (or both);
    entries are sorted by (Gaussian, mask).
    """

    gaussian: Tensor
    """Gaussian of each entry. [E] int64"""
    mask: Tensor
    """Global mask of each entry. [E] int64"""
    weight: Tensor
    """w_g(v, k), the Gaussian's blending weight inside the mask. [E] float32"""
    member: Tensor
    """The Gaussian belongs to the mask: w_g(v, k) >= member_share x W_g(v). [E] bool"""
    centre: Tensor
    """The Gaussian's projected centre lies on the mask: its vote. [E] bool"""
    visible: Tensor
    """Gaussian g is visible in view v: W_g(v) >= min_weight. [V, N] bool"""
    total_weight: Tensor
    """sum_v W_g(v) over the views where the Gaussian is visible: what its votes are shares of (LUDVIG's
    normalisation). [N]"""
    mask_view: Tensor
    """View of every global mask. [M_total] int64"""
    mask_local: Tensor
    """Id of every global mask inside its view's mask map. [M_total] int64"""
    seconds: float = 0.0

    @property
    def num_masks(self) -> int:
        return int(self.mask_view.numel())

    @property
    def mask_offset(self) -> Tensor:
        """First global id of every view's masks. [V] int64"""
        V = self.visible.shape[0]
        counts = torch.bincount(self.mask_view, minlength=V)
        return torch.cumsum(counts, 0) - counts


def masks_per_view(inputs: AssociationInputs) -> Tensor:
    """Masks of every view: one more than its largest mask id (0 for a view without masks). [V] int64"""
    flat = inputs.mask_maps.flatten(1)
    return (flat.max(dim=1).values + 1).clamp_min(0).long()


def global_masks(inputs: AssociationInputs):
    """The global numbering of the views' masks: (view [M_total], local id [M_total], offset [V])."""
    counts = masks_per_view(inputs).to(inputs.mask_maps.device)
    V = counts.numel()
    view = torch.repeat_interleave(torch.arange(V, device=counts.device), counts)
    offset = torch.cumsum(counts, 0) - counts
    local = torch.arange(view.numel(), device=counts.device) - offset[view]
    return view, local, offset


def onehot_targets(mask_maps: Tensor, channels: int, sizes: Tensor) -> Tensor:
    """Per pixel, the one-hot of its column in the weight table (0: no mask, k + 1: mask k); zero rows for
    pixels outside their view's size (padding). [B, H, W, channels]"""
    B, H, W = mask_maps.shape
    ys = torch.arange(H, device=mask_maps.device)[None, :, None]
    xs = torch.arange(W, device=mask_maps.device)[None, None, :]
    inside = (ys < sizes[:, 1, None, None]) & (xs < sizes[:, 0, None, None])
    onehot = F.one_hot((mask_maps + 1).clamp(0, channels - 1), channels).float()
    return onehot * inside[..., None]


def mask_weights(backend: str, inputs: AssociationInputs, views: Tensor,
                 channels: Optional[int] = None) -> Tuple[Tensor, Tensor]:
    """The weight tables of several views of one size, by one rasterization and its backward pass, and the
    column under every Gaussian's projected centre (0: no mask, k + 1: mask k; -1: not drawn or outside the
    view). [B, N, K + 1], [B, N] int64

    Args:
        backend: concrete rasterizer backend.
        inputs: the Gaussians, cameras and mask maps (:func:`oig_nerfstudio.model.lifting.build_lift_inputs`).
        views: the views, all of one size. [B]
        channels: K + 1 (default: one more than the most masks of these views).
    """
    views = views.to(inputs.means.device)
    sizes = inputs.sizes[views]
    W, H = int(sizes[0, 0]), int(sizes[0, 1])
    if bool((sizes[:, 0] != W).any() or (sizes[:, 1] != H).any()):
        raise ValueError("mask_weights renders views of one size at a time: group the views by size")
    if channels is None:
        channels = int(masks_per_view(inputs)[views].max()) + 1
    N = inputs.means.shape[0]
    colors = torch.zeros(views.numel(), N, channels, device=inputs.means.device, requires_grad=True)
    with torch.enable_grad():
        render, _, meta = rendering.rasterization(
            backend, means=inputs.means, quats=inputs.quats, scales=inputs.scales, opacities=inputs.opacities,
            colors=colors, viewmats=inputs.viewmats[views], Ks=inputs.Ks[views], width=W, height=H, packed=False,
            rasterize_mode=inputs.rasterize_mode,
        )
        maps = inputs.mask_maps[views, :H, :W]
        target = onehot_targets(maps, channels, sizes)
        (grad,) = torch.autograd.grad(render, colors, grad_outputs=target)
    return grad.detach(), centre_columns(meta["means2d"].detach(), meta["radii"], maps)


def centre_columns(means2d: Tensor, radii: Tensor, maps: Tensor) -> Tensor:
    """The weight-table column under every Gaussian's projected centre (its floor pixel): 0 no mask, k + 1 mask
    k, -1 when the Gaussian is not drawn (radius 0) or its centre lies outside the view. [B, N] int64"""
    B, H, W = maps.shape
    if radii.dim() == 3:  # gsplat versions with a radius per axis
        radii = radii.max(dim=-1).values
    x, y = torch.floor(means2d[..., 0]).long(), torch.floor(means2d[..., 1]).long()
    inside = (radii > 0) & (x >= 0) & (x < W) & (y >= 0) & (y < H)
    b = torch.arange(B, device=maps.device)[:, None].expand_as(x)
    col = maps[b, y.clamp(0, H - 1), x.clamp(0, W - 1)] + 1
    return torch.where(inside, col, torch.full_like(col, -1))


@torch.no_grad()
def mask_weights_reference(inputs: AssociationInputs, view: int, tile: int = 16) -> Tuple[Tensor, Tensor]:
    """:func:`mask_weights` of one view, one pixel and one Gaussian at a time (gsplat's compositing rules,
    see the module docstring), and the column under every Gaussian's centre; the tests' reference.
    [N, K + 1], [N]"""
    W, H = int(inputs.sizes[view, 0]), int(inputs.sizes[view, 1])
    proj = rendering.project("torch", inputs.means.cpu(), inputs.quats.cpu(), inputs.scales.cpu(),
                             inputs.opacities.cpu(), inputs.viewmats[view : view + 1].cpu(),
                             inputs.Ks[view : view + 1].cpu(), W, H, rasterize_mode=inputs.rasterize_mode)
    radii, means2d, conics = proj.radii[0], proj.means2d[0], proj.conics[0]
    depths, opac = proj.depths[0], proj.opacities[0]
    mask_map = inputs.mask_maps[view].cpu()
    channels = int(masks_per_view(inputs)[view]) + 1
    N = inputs.means.shape[0]
    out = torch.zeros(N, channels, dtype=torch.float64)
    drawn = torch.nonzero(radii > 0).flatten()
    r = radii[drawn].double()
    tw, th = math.ceil(W / tile), math.ceil(H / tile)
    # gsplat's tile range of each drawn Gaussian: a Gaussian is evaluated only on the tiles its box touches
    m = means2d[drawn].double()
    tmin_x = torch.floor((m[:, 0] - r) / tile).clamp(0, tw)
    tmax_x = torch.ceil((m[:, 0] + r) / tile).clamp(0, tw)
    tmin_y = torch.floor((m[:, 1] - r) / tile).clamp(0, th)
    tmax_y = torch.ceil((m[:, 1] + r) / tile).clamp(0, th)
    order = torch.sort(depths[drawn], stable=True).indices  # front to back
    centre = torch.full((N,), -1, dtype=torch.long)
    for g in drawn.tolist():
        x, y = math.floor(float(means2d[g, 0])), math.floor(float(means2d[g, 1]))
        if 0 <= x < W and 0 <= y < H:
            centre[g] = int(mask_map[y, x]) + 1
    for y in range(H):
        for x in range(W):
            tx, ty = x // tile, y // tile
            column = int(mask_map[y, x]) + 1
            T = 1.0
            for i in order.tolist():
                if not (tmin_x[i] <= tx < tmax_x[i] and tmin_y[i] <= ty < tmax_y[i]):
                    continue
                g = int(drawn[i])
                dx, dy = float(means2d[g, 0]) - (x + 0.5), float(means2d[g, 1]) - (y + 0.5)
                a, b, c = (float(v) for v in conics[g])
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                alpha = min(ALPHA_MAX, float(opac[g]) * math.exp(-sigma))
                if sigma < 0 or alpha < ALPHA_THRESHOLD:
                    continue
                if T * (1.0 - alpha) <= TRANSMITTANCE_MIN:
                    break
                out[g, column] += T * alpha
                T *= 1.0 - alpha
    return out.float(), centre


def view_batches(inputs: AssociationInputs, max_elements: int) -> Iterator[Tensor]:
    """The views in batches of one size whose weight tables (views x N x channels) and renders (views x
    pixels x channels) stay under ``max_elements`` (at least one view per batch)."""
    N = max(1, inputs.means.shape[0])
    channels = masks_per_view(inputs).cpu() + 1
    sizes = inputs.sizes.cpu()
    key = sizes[:, 0] * 100003 + sizes[:, 1]
    for size in torch.unique(key).tolist():
        group = torch.nonzero(key == size).flatten()
        pixels = int(sizes[group[0], 0]) * int(sizes[group[0], 1])
        per_batch = max(1, int(max_elements) // (max(N, pixels) * int(channels[group].max())))
        for s in range(0, group.numel(), per_batch):
            yield group[s : s + per_batch]


def _entries(w: Tensor, centre: Tensor, min_weight: float, member_share: float):
    """One view's table [N, K + 1] and centre columns [N] -> (Gaussian, local mask, weight, member, centre) of its
    entries, its visibility [N] and every visible Gaussian's whole weight W_g(v) [N]."""
    total = w.sum(1)
    visible = total >= min_weight
    masks = w[:, 1:]
    member = visible[:, None] & (masks > 0) & (masks >= member_share * total[:, None])
    on = torch.zeros_like(member)
    has = visible & (centre >= 1)
    on[torch.nonzero(has).flatten(), centre[has] - 1] = True
    g, k = torch.nonzero(member | (on & (masks > 0)), as_tuple=True)
    return g, k, masks[g, k], member[g, k], on[g, k], visible, torch.where(visible, total, torch.zeros_like(total))


@torch.no_grad()
def lift_votes(backend: str, inputs: AssociationInputs, min_weight: float, member_share: float,
               max_elements: int = 1 << 27, progress: bool = True) -> LiftVotes:
    """Every Gaussian's entries in every view (see :class:`LiftVotes`), from :func:`mask_weights`.

    Args:
        min_weight: a Gaussian is visible in a view when its whole blending weight there, W_g(v), is at least this.
        member_share: the Gaussian belongs to the mask when w_g(v, k) >= member_share x W_g(v).
        max_elements: weight-table entries (views x N x channels) computed at once (memory bound).
    """
    t0 = time.perf_counter()
    device = inputs.means.device
    V, N = inputs.viewmats.shape[0], inputs.means.shape[0]
    mask_view, mask_local, offset = global_masks(inputs)
    counts = masks_per_view(inputs).tolist()
    visible = torch.zeros(V, N, dtype=torch.bool, device=device)
    total = torch.zeros(N, device=device)
    parts: List = []
    with _progress("Lifting: blending weights per mask", V, progress) as advance:
        for views in view_batches(inputs, max_elements):
            tables, centres = mask_weights(backend, inputs, views)
            for i, v in enumerate(views.tolist()):
                K = counts[v]
                g, k, weight, member, on, vis, whole = _entries(tables[i, :, : K + 1], centres[i], min_weight,
                                                                member_share)
                parts.append((g, offset[v] + k, weight, member, on))
                visible[v] = vis
                total += whole
            advance(views.numel())
    votes = _sorted_votes(parts, device)
    rendering.maybe_cuda_sync(device)
    return LiftVotes(*votes, visible, total, mask_view, mask_local, time.perf_counter() - t0)


def _sorted_votes(parts, device):
    if parts:
        g, m, w, member, centre = (torch.cat([p[i] for p in parts]) for i in range(5))
    else:
        g = m = torch.zeros(0, dtype=torch.long, device=device)
        w = torch.zeros(0, device=device)
        member = centre = torch.zeros(0, dtype=torch.bool, device=device)
    order = torch.argsort(g * (int(m.max()) + 1 if m.numel() else 1) + m)
    return g[order].long(), m[order].long(), w[order].float(), member[order], centre[order]


@torch.no_grad()
def lift_votes_reference(inputs: AssociationInputs, min_weight: float, member_share: float) -> LiftVotes:
    """:func:`lift_votes` from :func:`mask_weights_reference`, each (Gaussian, view) tested in Python."""
    V, N = inputs.viewmats.shape[0], inputs.means.shape[0]
    mask_view, mask_local, offset = (t.cpu() for t in global_masks(inputs))
    visible = torch.zeros(V, N, dtype=torch.bool)
    total = torch.zeros(N)
    rows = []
    for v in range(V):
        w, centre = mask_weights_reference(inputs, v)
        for g in range(N):
            whole = float(w[g].sum())
            if whole < min_weight:
                continue
            visible[v, g] = True
            total[g] += whole
            c = int(centre[g])
            for k in range(w.shape[1] - 1):
                x = float(w[g, k + 1])
                member, on = x > 0 and x >= member_share * whole, x > 0 and c == k + 1
                if member or on:
                    rows.append((g, int(offset[v]) + k, x, member, on))
    rows.sort(key=lambda r: (r[0], r[1]))
    g = torch.tensor([r[0] for r in rows], dtype=torch.long)
    m = torch.tensor([r[1] for r in rows], dtype=torch.long)
    w = torch.tensor([r[2] for r in rows], dtype=torch.float32)
    member = torch.tensor([r[3] for r in rows], dtype=torch.bool)
    on = torch.tensor([r[4] for r in rows], dtype=torch.bool)
    return LiftVotes(g, m, w, member, on, visible, total, mask_view, mask_local)
