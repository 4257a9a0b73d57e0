"""Cached rasterization for the stages with frozen geometry (instance, coarse, fine).

From the instance stage on, means, scales, rotations and opacities no longer change, so each training
view's projection, tile intersections and depth sort are the same at every step. They are computed
once per view (:func:`build_view_geometry`) and kept while they fit a memory budget
(:class:`FrozenGeometryCache`); a step then only composites the instance-feature channels
(:func:`render_cached`), forward and backward for the features alone.

The cached path equals the uncached render (``rasterization`` with the same Gaussians and the
feature channels as colours) to float rounding, on the CPU reference rasterizer and on gsplat;
``tests/test_frozen_geometry.py`` checks both, forward and backward.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, fields
from typing import Callable, Dict, Optional, Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model import rendering, torch_rasterizer

TILE_SIZE = 16
"""Tile edge in pixels (gsplat's)."""


@dataclass
class ViewGeometry:
    """One view's frozen part of the rasterization, for its visible Gaussians only.

    gaussian_ids [V] int64 (the visible Gaussians, ascending), means2d [V, 2], conics [V, 3],
    opacities [V] (antialiasing compensation applied), radii [V] int32, depths [V]; for gsplat also
    the tile intersections: isect_offsets [1, tile_h, tile_w] int32 and flatten_ids [M] int32
    (indices into the V visible entries, sorted by tile and depth).
    """

    gaussian_ids: Tensor
    means2d: Tensor
    conics: Tensor
    opacities: Tensor
    radii: Tensor
    depths: Tensor
    width: int
    height: int
    isect_offsets: Optional[Tensor] = None
    flatten_ids: Optional[Tensor] = None

    def nbytes(self) -> int:
        """Memory held by this view's tensors."""
        total = 0
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                total += v.numel() * v.element_size()
        return total


@torch.no_grad()
def build_view_geometry(backend: str, means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                        viewmat: Tensor, K: Tensor, width: int, height: int,
                        rasterize_mode: str = "classic", near_plane: float = 0.01) -> ViewGeometry:
    """Project the Gaussians into one view and intersect them with its tiles.

    Args:
        backend: 'gsplat' or 'torch'.
        means [N, 3], quats [N, 4], scales [N, 3] (activated), opacities [N] (activated),
        viewmat [1, 4, 4], K [1, 3, 3], the image size; near_plane: nearest depth drawn (the model's).
    """
    proj = rendering.project(backend, means, quats, scales, opacities, viewmat, K, width, height,
                             rasterize_mode=rasterize_mode, near_plane=near_plane)
    ids = torch.nonzero(proj.radii[0] > 0, as_tuple=True)[0]
    geom = ViewGeometry(
        gaussian_ids=ids,
        means2d=proj.means2d[0, ids].contiguous(),
        conics=proj.conics[0, ids].contiguous(),
        opacities=proj.opacities[0, ids].contiguous(),
        radii=proj.radii[0, ids].contiguous(),
        depths=proj.depths[0, ids].contiguous(),
        width=int(width),
        height=int(height),
    )
    if backend == "gsplat":
        from gsplat import isect_offset_encode, isect_tiles

        tile_w, tile_h = (width + TILE_SIZE - 1) // TILE_SIZE, (height + TILE_SIZE - 1) // TILE_SIZE
        _, isect_ids, flatten_ids = isect_tiles(
            geom.means2d[None], geom.radii[None], geom.depths[None], TILE_SIZE, tile_w, tile_h, packed=False
        )
        geom.isect_offsets = isect_offset_encode(isect_ids, 1, tile_w, tile_h)
        geom.flatten_ids = flatten_ids
    return geom


def render_cached(backend: str, geom: ViewGeometry, colors: Tensor,
                  weights: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Composite per-Gaussian values over a view's cached geometry.

    Args:
        colors: [N, D] for all Gaussians (gradients flow back to it).
        weights: optional [N] factors of the Gaussians' opacities. 1 for the members of a subset and 0 for the
            others renders the subset alone, exactly: a Gaussian of zero opacity composites nothing and leaves the
            transmittance, the tile lists keep the members in the order of their own sort, and the zero-opacity
            Gaussians receive no gradient.

    Returns:
        render [H, W, D] and alpha [H, W, 1] (no background).
    """
    cols = colors.index_select(0, geom.gaussian_ids)
    opacities = geom.opacities if weights is None else geom.opacities * weights.index_select(0, geom.gaussian_ids)
    if backend == "gsplat":
        from gsplat import rasterize_to_pixels

        render, alpha = rasterize_to_pixels(
            geom.means2d[None], geom.conics[None], cols[None].contiguous(), opacities[None],
            geom.width, geom.height, TILE_SIZE, geom.isect_offsets, geom.flatten_ids, packed=False,
        )
    else:
        render, alpha = torch_rasterizer.rasterize_to_pixels(
            geom.means2d[None], geom.conics[None], cols[None], opacities[None], geom.radii[None],
            geom.depths[None], geom.width, geom.height, tile_size=TILE_SIZE,
        )
    return render.squeeze(0), alpha.squeeze(0)  # views: their backward copies nothing (a select's would)


class FrozenGeometryCache:
    """Per-view geometry kept within a memory budget; views past it are rebuilt when used.

    The first views to be seen fill the budget and stay (training cycles through all views, so an
    eviction policy would only trade one rebuilt view for another). ``hits`` and ``misses`` count
    cached and rebuilt steps.

    Args:
        budget_bytes: the most memory the kept views may hold (0: keep none, every step rebuilds).
    """

    def __init__(self, budget_bytes: int):
        self.budget_bytes = int(budget_bytes)
        self.views: "OrderedDict[int, ViewGeometry]" = OrderedDict()
        self.nbytes = 0
        self.hits = 0
        self.misses = 0
        self.key: Optional[Tuple] = None

    def clear(self) -> None:
        self.views.clear()
        self.nbytes = 0

    def get(self, view: int, key: Tuple, build: Callable[[], ViewGeometry]) -> ViewGeometry:
        """The geometry of ``view``; ``key`` identifies the frozen Gaussians (a change empties the cache)."""
        if key != self.key:
            self.clear()
            self.key = key
        geom = self.views.get(view)
        if geom is not None:
            self.hits += 1
            return geom
        self.misses += 1
        geom = build()
        size = geom.nbytes()
        if self.nbytes + size <= self.budget_bytes:
            self.views[view] = geom
            self.nbytes += size
        return geom

    def summary(self) -> Dict[str, float]:
        return {"views": len(self.views), "gb": self.nbytes / 2**30, "hits": self.hits, "misses": self.misses}
