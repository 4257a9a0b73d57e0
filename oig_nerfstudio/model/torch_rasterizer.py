"""Pure-PyTorch reference rasterizer: gsplat's ``rasterization`` without CUDA.

This module mirrors ``gsplat.rendering.rasterization`` (gsplat 1.4.0) step by step so that the
same model trains on a machine without a GPU, and so that every fast path of this project has a
slow, readable reference to be tested against:

- :func:`spherical_harmonics` mirrors ``gsplat.spherical_harmonics``;
- :func:`fully_fused_projection` mirrors ``gsplat.fully_fused_projection`` (packed=False): EWA
  projection of 3D Gaussians, the 0.3 px screen-space blur, 3-sigma radii and the same culling;
- :func:`rasterize_to_pixels` mirrors ``gsplat.rasterize_to_pixels``: the same tile
  intersection (16 px tiles, a Gaussian is evaluated on every pixel of every tile its 3-sigma box
  touches), the same front-to-back order, the same ``alpha = min(0.999, o * exp(-sigma))``, the
  same skip of ``alpha < 1/255`` and the same early stop once transmittance would fall to 1e-4.
  Autograd differentiates it; ``absgrad=True`` accumulates the per-pixel absolute gradient of the
  2D means exactly as gsplat's backward kernel does (``means2d.absgrad``);
- :func:`rasterization` is the drop-in replacement of gsplat's entry point: same arguments,
  same outputs, and the ``meta`` entries (``radii``, ``means2d``, ``gaussian_ids``, ``width``,
  ``height``, ``n_cameras``, ...) that ``gsplat.strategy.DefaultStrategy`` reads, so densification
  runs on a CPU too.

Any number of channels is rendered in one pass (RGB plus the 6-D instance feature, for instance).
It is meant for test-sized images (tens of thousands of pixels, thousands of Gaussians): memory
is bounded by processing tiles in chunks, time is far from the CUDA kernels.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

ALPHA_THRESHOLD = 1.0 / 255.0  # gsplat skips Gaussians whose alpha at a pixel is below this
ALPHA_MAX = 0.999  # gsplat clamps alpha to this
TRANSMITTANCE_MIN = 1e-4  # gsplat stops a pixel once transmittance would fall to this

# Real spherical-harmonics constants (the 3DGS / Plenoxels convention gsplat uses).
_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
_C4 = (
    2.5033429417967046,
    -1.7701307697799304,
    0.9461746957575601,
    -0.6690465435572892,
    0.10578554691520431,
    -0.6690465435572892,
    0.47308734787878004,
    -1.7701307697799304,
    0.6258357354491761,
)


def sh_bases(degree: int, dirs: Tensor) -> Tensor:
    """Real SH basis functions up to ``degree`` (0-4) at unit directions.

    Args:
        degree: highest SH band to evaluate.
        dirs: unit view directions. [..., 3]

    Returns:
        The ``(degree + 1) ** 2`` basis values. [..., (degree + 1) ** 2]
    """
    if not 0 <= degree <= 4:
        raise ValueError(f"spherical harmonics degree must be in 0..4, got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            _C2[0] * xy,
            _C2[1] * yz,
            _C2[2] * (2.0 * zz - xx - yy),
            _C2[3] * xz,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * xy * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    if degree >= 4:
        out += [
            _C4[0] * xy * (xx - yy),
            _C4[1] * yz * (3 * xx - yy),
            _C4[2] * xy * (7 * zz - 1),
            _C4[3] * yz * (7 * zz - 3),
            _C4[4] * (zz * (35 * zz - 30) + 3),
            _C4[5] * xz * (7 * zz - 3),
            _C4[6] * (xx - yy) * (7 * zz - 1),
            _C4[7] * xz * (xx - 3 * yy),
            _C4[8] * (xx * (xx - 3 * yy) - yy * (3 * xx - yy)),
        ]
    return torch.stack(out, dim=-1)


def spherical_harmonics(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Evaluate SH colours; mirrors ``gsplat.spherical_harmonics`` (no +0.5 offset).

    Args:
        degree: SH degree to use; may be lower than the coefficients hold.
        dirs: view directions, need not be normalised. [..., 3]
        coeffs: SH coefficients. [..., K, 3] with K >= (degree + 1) ** 2

    Returns:
        Colours. [..., 3]
    """
    num_bases = (degree + 1) ** 2
    if coeffs.shape[-2] < num_bases:
        raise ValueError(f"SH degree {degree} needs {num_bases} coefficients, got {coeffs.shape[-2]}")
    bases = sh_bases(degree, F.normalize(dirs, p=2, dim=-1))  # [..., num_bases]
    return (bases[..., None] * coeffs[..., :num_bases, :]).sum(dim=-2)


def quat_scale_to_covar(quats: Tensor, scales: Tensor) -> Tensor:
    """3D covariances R S S^T R^T from (unnormalised, wxyz) quaternions and scales.

    Args:
        quats: [N, 4]
        scales: [N, 3]

    Returns:
        Covariances. [N, 3, 3]
    """
    w, x, y, z = F.normalize(quats, p=2, dim=-1).unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)
    M = R * scales[:, None, :]
    return M @ M.transpose(-1, -2)


def fully_fused_projection(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    calc_compensations: bool = False,
    covars: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Optional[Tensor]]:
    """Project 3D Gaussians to the image planes; mirrors ``gsplat.fully_fused_projection``.

    Pinhole cameras only (the datamanager undistorts images). Invalid entries (behind the near
    plane, degenerate, outside the image, or radius <= ``radius_clip``) have radius 0.

    Args:
        means: [N, 3]
        quats: [N, 4] (wxyz, any norm); ignored when ``covars`` is given
        scales: [N, 3]; ignored when ``covars`` is given
        viewmats: world-to-camera matrices. [C, 4, 4]
        Ks: intrinsics. [C, 3, 3]
        width, height: image size in pixels.
        eps2d: screen-space blur added to the 2D covariance.
        near_plane, far_plane: depth range kept.
        radius_clip: Gaussians with radius <= this (pixels) are skipped.
        calc_compensations: also return the antialiasing opacity compensation.
        covars: optional full 3D covariances. [N, 3, 3]

    Returns:
        radii [C, N] int32, means2d [C, N, 2], depths [C, N], conics [C, N, 3],
        compensations [C, N] or None.
    """
    if covars is None:
        covars = quat_scale_to_covar(quats, scales)
    R = viewmats[:, :3, :3]  # [C, 3, 3]
    t = viewmats[:, :3, 3]  # [C, 3]
    means_c = torch.einsum("cij,nj->cni", R, means) + t[:, None, :]  # [C, N, 3]
    covars_c = torch.einsum("cij,njk,clk->cnil", R, covars, R)  # [C, N, 3, 3]

    x, y, z = means_c.unbind(-1)  # [C, N]
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]  # [C, 1]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    # Guard the division for Gaussians behind the camera; they are culled below anyway.
    z_safe = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    rz = 1.0 / z_safe
    tx = z_safe * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x * rz))
    ty = z_safe * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y * rz))
    zero = torch.zeros_like(z)
    J = torch.stack([fx * rz, zero, -fx * tx * rz * rz, zero, fy * rz, -fy * ty * rz * rz], dim=-1)
    J = J.reshape(*z.shape, 2, 3)
    cov2d = J @ covars_c @ J.transpose(-1, -2)  # [C, N, 2, 2]
    means2d = torch.stack([fx * x * rz + cx, fy * y * rz + cy], dim=-1)  # [C, N, 2]

    a, b, c = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det_orig = a * c - b * b
    a, c = a + eps2d, c + eps2d
    det = a * c - b * b
    det_safe = torch.where(det > 0, det, torch.ones_like(det))
    compensations = torch.sqrt(torch.clamp(det_orig / det_safe, min=0.0)) if calc_compensations else None
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)  # [C, N, 3]

    with torch.no_grad():
        half_trace = 0.5 * (a + c)
        v1 = half_trace + torch.sqrt(torch.clamp(half_trace * half_trace - det, min=0.01))
        radius = torch.ceil(3.0 * torch.sqrt(torch.clamp(v1, min=0.0)))
        valid = (z >= near_plane) & (z <= far_plane) & (det > 0) & (radius > radius_clip)
        mx, my = means2d[..., 0], means2d[..., 1]
        valid &= (mx + radius > 0) & (mx - radius < width) & (my + radius > 0) & (my - radius < height)
        valid &= torch.isfinite(means2d).all(-1) & torch.isfinite(conics).all(-1)
        radii = torch.where(valid, radius, torch.zeros_like(radius)).to(torch.int32)
    return radii, means2d, z, conics, compensations


def take_rows(x: Tensor, index: Tensor) -> Tensor:
    """``x[index]`` for an integer ``index`` of any shape, with a bit-reproducible backward on CPU.

    Advanced indexing differentiates through ``index_put_(accumulate=True)``, whose multi-threaded
    CPU kernel sums repeated indices in a run-dependent order; ``index_select``'s backward
    (``index_add_``) gives the same bits every run (``test_backward_is_bit_reproducible_with_threads``).
    """
    return x.index_select(0, index.reshape(-1)).reshape(*index.shape, *x.shape[1:])


def _tile_ranges(means2d: Tensor, radii: Tensor, tile_size: int, tile_width: int, tile_height: int):
    """Inclusive-min / exclusive-max tile ranges of each Gaussian, as gsplat's ``isect_tiles``."""
    r = radii.to(means2d.dtype) / tile_size
    t = means2d.detach() / tile_size
    tmin_x = torch.clamp(torch.floor(t[..., 0] - r), 0, tile_width).long()
    tmin_y = torch.clamp(torch.floor(t[..., 1] - r), 0, tile_height).long()
    tmax_x = torch.clamp(torch.ceil(t[..., 0] + r), 0, tile_width).long()
    tmax_y = torch.clamp(torch.ceil(t[..., 1] + r), 0, tile_height).long()
    count = (tmax_x - tmin_x) * (tmax_y - tmin_y) * (radii > 0)
    return tmin_x, tmin_y, tmax_x, count


def isect_tiles(
    means2d: Tensor, radii: Tensor, depths: Tensor, tile_size: int, tile_width: int, tile_height: int
) -> Tuple[Tensor, Tensor, Tensor]:
    """Tile/Gaussian intersections of one camera, sorted by (tile, depth); mirrors ``isect_tiles``.

    Args:
        means2d: [N, 2]
        radii: [N]
        depths: [N]

    Returns:
        tiles_per_gauss [N] int32, tile ids [M] int64 and Gaussian ids [M] int64 of the M
        intersections, sorted by tile and, inside a tile, front to back (ties by Gaussian index).
    """
    tmin_x, tmin_y, tmax_x, count = _tile_ranges(means2d, radii, tile_size, tile_width, tile_height)
    depth_order = torch.sort(depths.detach(), stable=True).indices  # front to back
    cnt = count[depth_order]
    gids = torch.repeat_interleave(depth_order, cnt)
    # local offset of each intersection inside its Gaussian's tile rectangle
    starts = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(gids.numel(), device=means2d.device) - torch.repeat_interleave(starts, cnt)
    nx = (tmax_x - tmin_x)[gids].clamp_min(1)
    tile_x = tmin_x[gids] + local % nx
    tile_y = tmin_y[gids] + local // nx
    tile_ids = tile_y * tile_width + tile_x
    tile_ids, order = torch.sort(tile_ids, stable=True)  # keeps depth order inside a tile
    return count.to(torch.int32), tile_ids, gids[order]


def _composite_one_camera(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    tile_size: int,
    background: Optional[Tensor],
    absgrad_buffer: Optional[Tensor],
    max_elements: int,
) -> Tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of one image, tile by tile (see module docstring).

    Args:
        means2d [N, 2], conics [N, 3], colors [N, D], opacities [N], radii [N], depths [N].
        background: [D] or None.
        absgrad_buffer: [N, 2] tensor receiving the per-pixel absolute 2D-mean gradients.

    Returns:
        colors [H, W, D] and alphas [H, W, 1].
    """
    device, dtype = means2d.device, means2d.dtype
    D = colors.shape[-1]
    tile_width = math.ceil(width / tile_size)
    tile_height = math.ceil(height / tile_size)
    n_tiles = tile_width * tile_height
    _, tile_ids, gids = isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height)

    out_color = torch.zeros(n_tiles, tile_size * tile_size, D, device=device, dtype=dtype)
    out_T = torch.ones(n_tiles, tile_size * tile_size, device=device, dtype=dtype)
    if tile_ids.numel() > 0:
        counts = torch.bincount(tile_ids, minlength=n_tiles)
        offsets = torch.cumsum(counts, 0) - counts
        rank = torch.arange(tile_ids.numel(), device=device) - offsets[tile_ids]
        active = torch.nonzero(counts > 0).squeeze(1)  # tiles that see any Gaussian
        kmax = int(counts.max())
        table = torch.full((n_tiles, kmax), -1, dtype=torch.long, device=device)
        table[tile_ids, rank] = gids

        # pixel centres of a tile, row-major: (x + 0.5, y + 0.5)
        py, px = torch.meshgrid(
            torch.arange(tile_size, device=device, dtype=dtype),
            torch.arange(tile_size, device=device, dtype=dtype),
            indexing="ij",
        )
        local_xy = torch.stack([px.reshape(-1), py.reshape(-1)], dim=-1) + 0.5  # [P, 2]
        P = tile_size * tile_size
        chunk = max(1, max_elements // max(1, P * kmax))
        new_color, new_T = [], []
        for start in range(0, active.numel(), chunk):
            tiles = active[start : start + chunk]  # [t]
            idx = table[tiles]  # [t, K]
            pad = idx < 0
            idx_safe = idx.clamp_min(0)
            origin = torch.stack([tiles % tile_width, tiles // tile_width], dim=-1).to(dtype) * tile_size
            pix = origin[:, None, :] + local_xy[None]  # [t, P, 2]
            m2 = take_rows(means2d, idx_safe)  # [t, K, 2]
            # separate x / y differences keep every [t, P, K] tensor contiguous
            dx = m2[:, None, :, 0] - pix[:, :, None, 0]  # [t, P, K]
            dy = m2[:, None, :, 1] - pix[:, :, None, 1]
            if absgrad_buffer is not None and dx.requires_grad:
                dx.register_hook(_absgrad_hook(absgrad_buffer, idx_safe, pad, 0))
                dy.register_hook(_absgrad_hook(absgrad_buffer, idx_safe, pad, 1))
            con = take_rows(conics, idx_safe)[:, None]  # [t, 1, K, 3]
            sigma = 0.5 * (con[..., 0] * dx * dx + con[..., 2] * dy * dy) + con[..., 1] * dx * dy
            alpha = torch.clamp_max(take_rows(opacities, idx_safe)[:, None, :] * torch.exp(-sigma), ALPHA_MAX)
            skip = pad[:, None, :] | (sigma < 0) | (alpha < ALPHA_THRESHOLD)
            alpha = alpha.masked_fill(skip, 0.0)  # [t, P, K]
            T_incl = torch.cumprod(1.0 - alpha, dim=-1)
            T_excl = torch.cat([torch.ones_like(T_incl[..., :1]), T_incl[..., :-1]], dim=-1)
            # gsplat stops a pixel before the Gaussian that would bring T to 1e-4 (a prefix mask)
            weights = (alpha * T_excl).masked_fill(T_incl <= TRANSMITTANCE_MIN, 0.0)
            new_color.append(torch.bmm(weights, take_rows(colors, idx_safe)))  # [t, P, D]
            # transmittance left after the composited prefix: 1 - sum of weights (telescoping)
            new_T.append(1.0 - weights.sum(-1))
        out_color = out_color.index_put((active,), torch.cat(new_color))
        out_T = out_T.index_put((active,), torch.cat(new_T))

    # [tiles, P, ...] -> [H, W, ...]
    def untile(x: Tensor) -> Tensor:
        x = x.reshape(tile_height, tile_width, tile_size, tile_size, -1).permute(0, 2, 1, 3, 4)
        return x.reshape(tile_height * tile_size, tile_width * tile_size, -1)[:height, :width]

    color = untile(out_color)
    T = untile(out_T[..., None])
    if background is not None:
        color = color + T * background
    return color, 1.0 - T


def _absgrad_hook(buffer: Tensor, idx: Tensor, pad: Tensor, axis: int):
    """Backward hook adding sum over pixels of |dL/dmean2d[axis]| into ``buffer`` (gsplat's absgrad)."""

    def hook(grad: Tensor) -> None:
        g = grad.abs().sum(dim=1).masked_fill(pad, 0.0)  # [t, K]
        buffer[:, axis].index_add_(0, idx.reshape(-1), g.reshape(-1))

    return hook


def rasterize_to_pixels(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    radii: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    absgrad_buffer: Optional[Tensor] = None,
    max_elements: int = 1 << 22,
) -> Tuple[Tensor, Tensor]:
    """Alpha-composite projected Gaussians; mirrors ``gsplat.rasterize_to_pixels`` (packed=False).

    Args:
        means2d: [C, N, 2]
        conics: [C, N, 3]
        colors: [C, N, D]
        opacities: [C, N]
        radii: [C, N]; entries with radius 0 are not drawn.
        depths: [C, N], the compositing order (front to back).
        width, height: image size.
        tile_size: tile edge in pixels (gsplat's is 16).
        backgrounds: [C, D] or None.
        absgrad_buffer: optional [C, N, 2] tensor receiving the absolute 2D-mean gradients.
        max_elements: bound on pixel x Gaussian pairs evaluated at once (memory).

    Returns:
        render_colors [C, H, W, D] and render_alphas [C, H, W, 1].
    """
    colors_out, alphas_out = [], []
    for c in range(means2d.shape[0]):
        col, alpha = _composite_one_camera(
            means2d[c],
            conics[c],
            colors[c],
            opacities[c],
            radii[c],
            depths[c],
            width,
            height,
            tile_size,
            None if backgrounds is None else backgrounds[c],
            None if absgrad_buffer is None else absgrad_buffer[c],
            max_elements,
        )
        colors_out.append(col)
        alphas_out.append(alpha)
    return torch.stack(colors_out), torch.stack(alphas_out)


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = True,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: str = "classic",
    channel_chunk: int = 32,
    distributed: bool = False,
    camera_model: str = "pinhole",
    covars: Optional[Tensor] = None,
    max_elements: int = 1 << 22,
) -> Tuple[Tensor, Tensor, Dict]:
    """Drop-in, pure-PyTorch replacement of ``gsplat.rendering.rasterization``.

    Same arguments and outputs as gsplat 1.4.0 (``sparse_grad`` and ``channel_chunk`` are
    accepted and have no effect; ``distributed`` and non-pinhole cameras are not supported).

    Args:
        means: [N, 3]
        quats: [N, 4]
        scales: [N, 3]
        opacities: [N]
        colors: [(C,) N, D] post-activation values, or [(C,) N, K, 3] SH coefficients when
            ``sh_degree`` is set.
        viewmats: [C, 4, 4]
        Ks: [C, 3, 3]
        width, height: image size.
        render_mode: "RGB", "D", "ED", "RGB+D" or "RGB+ED" (depth appended as last channel).
        absgrad: store the absolute 2D-mean gradients in ``meta["means2d"].absgrad``.
        rasterize_mode: "classic" or "antialiased".

    Returns:
        render_colors [C, H, W, X], render_alphas [C, H, W, 1], and ``meta``.

    Example:
        >>> colors, alphas, meta = rasterization(means, quats, scales, opacities, rgb, viewmats, Ks, 64, 48)
    """
    if distributed:
        raise ValueError("the torch reference rasterizer does not support distributed rendering")
    if camera_model != "pinhole":
        raise ValueError(f"the torch reference rasterizer supports pinhole cameras only, got {camera_model!r}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise ValueError(f"unknown rasterize_mode {rasterize_mode!r}; use 'classic' or 'antialiased'")
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"unknown render_mode {render_mode!r}")
    N = means.shape[0]
    C = viewmats.shape[0]

    radii, means2d, depths, conics, compensations = fully_fused_projection(
        means,
        quats,
        scales,
        viewmats,
        Ks,
        width,
        height,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
        radius_clip=radius_clip,
        calc_compensations=rasterize_mode == "antialiased",
        covars=covars,
    )
    opac = opacities[None, :].expand(C, N)
    if compensations is not None:
        opac = opac * compensations

    if sh_degree is None:
        cols = colors if colors.dim() == 3 else colors[None].expand(C, -1, -1)
    else:
        campos = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3]
        dirs = means[None, :, :] - campos[:, None, :]  # [C, N, 3]
        shs = colors if colors.dim() == 4 else colors[None].expand(C, -1, -1, -1)
        cols = torch.clamp_min(spherical_harmonics(sh_degree, dirs, shs) + 0.5, 0.0)

    if render_mode in ("RGB+D", "RGB+ED"):
        cols = torch.cat([cols, depths[..., None]], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(C, 1)], dim=-1)
    elif render_mode in ("D", "ED"):
        cols = depths[..., None]
        if backgrounds is not None:
            backgrounds = backgrounds.new_zeros(C, 1)

    meta: Dict = {}
    if packed:
        # gsplat's packed layout: one row per visible (camera, Gaussian) pair; the packed 2D means
        # are the tensor whose gradient DefaultStrategy reads, so the dense one is built from them.
        camera_ids, gaussian_ids = torch.nonzero(radii > 0, as_tuple=True)
        means2d_packed = means2d[camera_ids, gaussian_ids]
        means2d_dense = torch.zeros_like(means2d).index_put((camera_ids, gaussian_ids), means2d_packed)
        meta.update(
            camera_ids=camera_ids,
            gaussian_ids=gaussian_ids,
            radii=radii[camera_ids, gaussian_ids],
            means2d=means2d_packed,
            depths=depths[camera_ids, gaussian_ids],
            conics=conics[camera_ids, gaussian_ids],
            opacities=opac[camera_ids, gaussian_ids],
        )
    else:
        means2d_dense = means2d
        meta.update(
            camera_ids=None,
            gaussian_ids=None,
            radii=radii,
            means2d=means2d,
            depths=depths,
            conics=conics,
            opacities=opac,
        )

    absgrad_buffer = None
    if absgrad:
        # filled by backward hooks inside the compositor, as gsplat's backward kernel fills it
        absgrad_buffer = torch.zeros(C, N, 2, device=means.device, dtype=means.dtype)
        if packed:
            meta["means2d"].absgrad = _PackedAbsgrad(absgrad_buffer, camera_ids, gaussian_ids)  # type: ignore[attr-defined]
        else:
            meta["means2d"].absgrad = absgrad_buffer  # type: ignore[attr-defined]

    render_colors, render_alphas = rasterize_to_pixels(
        means2d_dense,
        conics,
        cols,
        opac,
        radii,
        depths,
        width,
        height,
        tile_size=tile_size,
        backgrounds=backgrounds,
        absgrad_buffer=absgrad_buffer,
        max_elements=max_elements,
    )
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )

    tile_width = math.ceil(width / tile_size)
    tile_height = math.ceil(height / tile_size)
    with torch.no_grad():
        tiles_per_gauss = torch.stack(
            [_tile_ranges(means2d[c], radii[c], tile_size, tile_width, tile_height)[3] for c in range(C)]
        ).to(torch.int32)
    meta.update(
        tile_width=tile_width,
        tile_height=tile_height,
        tiles_per_gauss=tiles_per_gauss,
        width=width,
        height=height,
        tile_size=tile_size,
        n_cameras=C,
    )
    return render_colors, render_alphas, meta


class _PackedAbsgrad:
    """Lazily gathers the packed rows of the dense absgrad buffer (filled during backward).

    DefaultStrategy calls ``.clone()`` on ``means2d.absgrad`` after backward; this object returns
    the packed [nnz, 2] view at that time.
    """

    def __init__(self, dense: Tensor, camera_ids: Tensor, gaussian_ids: Tensor):
        self.dense, self.camera_ids, self.gaussian_ids = dense, camera_ids, gaussian_ids

    def clone(self) -> Tensor:
        return self.dense[self.camera_ids, self.gaussian_ids].clone()
