"""Backend choice between gsplat's CUDA kernels and the pure-PyTorch reference rasterizer.

``auto`` uses gsplat on CUDA tensors and :mod:`oig_nerfstudio.model.torch_rasterizer` elsewhere.
Both expose the same ``rasterization`` call and the same ``meta`` entries, so the model and
gsplat's ``DefaultStrategy`` do not care which one ran.

Besides whole-scene rendering, the 3D-2D association needs *subset* renders: many images, each
showing only one leaf cluster's Gaussians. :func:`project` and :func:`rasterize_subsets` split the
work so that all Gaussians are projected once for all cameras, and each image then composites only
its own subset (see :mod:`oig_nerfstudio.model.association`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Literal, Optional, Sequence, Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model import torch_rasterizer

RasterizerBackend = Literal["auto", "gsplat", "torch"]
BACKENDS = ("auto", "gsplat", "torch")


def resolve_backend(name: str, device: torch.device) -> str:
    """The concrete backend ('gsplat' or 'torch') for a configured name and a device.

    Raises:
        ValueError: for an unknown name, or 'gsplat' asked for on a device that is not CUDA.
    """
    if name not in BACKENDS:
        raise ValueError(f"unknown rasterizer backend {name!r}: choose one of {', '.join(BACKENDS)}")
    device = torch.device(device)
    if name == "auto":
        return "gsplat" if device.type == "cuda" else "torch"
    if name == "gsplat" and device.type != "cuda":
        raise ValueError(
            "the gsplat backend needs a CUDA device (its kernels are CUDA only); on this machine use "
            "--pipeline.model.rasterizer-backend torch (or auto)"
        )
    return name


def get_viewmat(camera_to_world: Tensor) -> Tensor:
    """nerfstudio camera-to-world [C, 3, 4] (OpenGL axes) -> world-to-camera [C, 4, 4] (OpenCV axes)."""
    R = camera_to_world[:, :3, :3] * torch.tensor([[[1.0, -1.0, -1.0]]], device=camera_to_world.device)
    T = camera_to_world[:, :3, 3:4]
    R_inv = R.transpose(1, 2)
    viewmat = torch.zeros(R.shape[0], 4, 4, device=R.device, dtype=R.dtype)
    viewmat[:, 3, 3] = 1.0
    viewmat[:, :3, :3] = R_inv
    viewmat[:, :3, 3:4] = -torch.bmm(R_inv, T)
    return viewmat


def camera_intrinsics(camera, scale: float = 1.0) -> Tuple[Tensor, int, int]:
    """One camera's intrinsics [1, 3, 3] (on the camera's device) and its width and height, at ``scale`` times
    its resolution, without touching the camera: the numbers nerfstudio's ``rescale_output_resolution`` followed
    by ``get_intrinsics_matrices`` give (focal lengths and principal point times the float32 factor, sizes
    floored), which mutate the camera instead (and do not restore a size that the factor does not divide)."""
    # one read from the device: the four intrinsics (float32) and the two sizes (whole numbers, exact in float64)
    values = torch.stack([getattr(camera, n).reshape(-1)[0].double() for n in ("fx", "fy", "cx", "cy", "width",
                                                                                   "height")]).cpu()
    s = torch.tensor([float(scale)], dtype=torch.float32)
    fx, fy, cx, cy = (values[i : i + 1].float() * s for i in range(4))
    K = torch.zeros(1, 3, 3, dtype=torch.float32)
    K[0, 0, 0], K[0, 1, 1], K[0, 0, 2], K[0, 1, 2], K[0, 2, 2] = fx[0], fy[0], cx[0], cy[0], 1.0
    width, height = (int((values[i : i + 1].to(torch.int64) * s).to(torch.int64)[0]) for i in (4, 5))
    return K.to(camera.device), width, height


def join_channels(pieces: Sequence[Tensor]) -> Tensor:
    """Per-Gaussian channel groups side by side [N, sum of D], as the kernels want them (contiguous): one group is
    handed over as it is (no copy where it is contiguous already), several are concatenated."""
    return pieces[0].contiguous() if len(pieces) == 1 else torch.cat(list(pieces), dim=-1)


def split_channels(image: Tensor, names: List[str], sizes: List[int]) -> Dict[str, Tensor]:
    """A render's channel groups by name [..., D_k], the inverse of :func:`join_channels`: views (their backward
    copies nothing), and a render that holds exactly one group is that group itself. Channels past the groups (a
    depth channel) are left out."""
    if len(names) == 1 and image.shape[-1] == sizes[0]:
        return {names[0]: image}
    out: Dict[str, Tensor] = {}
    start = 0
    for name, size in zip(names, sizes):
        out[name] = image[..., start : start + size]
        start += size
    return out


def rasterization(backend: str, **kwargs):
    """Call ``rasterization`` of the chosen concrete backend with gsplat's keyword arguments."""
    if backend == "gsplat":
        from gsplat.rendering import rasterization as gsplat_rasterization

        kwargs.pop("max_elements", None)
        return gsplat_rasterization(**kwargs)
    if backend == "torch":
        return torch_rasterizer.rasterization(**kwargs)
    raise ValueError(f"rasterization needs a concrete backend ('gsplat' or 'torch'), got {backend!r}")


@dataclass
class Projection:
    """Gaussians projected into C cameras (non-packed layout, as ``fully_fused_projection``).

    radii [C, N] int32 (0 = not visible), means2d [C, N, 2], depths [C, N], conics [C, N, 3],
    opacities [C, N] (antialiasing compensation applied), width, height.
    """

    radii: Tensor
    means2d: Tensor
    depths: Tensor
    conics: Tensor
    opacities: Tensor
    width: int
    height: int


def project(
    backend: str,
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    rasterize_mode: str = "classic",
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
) -> Projection:
    """Project all Gaussians into all cameras once.

    Args:
        means [N, 3], quats [N, 4], scales [N, 3] (activated), opacities [N] (activated),
        viewmats [C, 4, 4], Ks [C, 3, 3], image size.
    """
    calc_comp = rasterize_mode == "antialiased"
    if backend == "gsplat":
        from gsplat import fully_fused_projection

        radii, means2d, depths, conics, comp = fully_fused_projection(
            means,
            None,
            quats,
            scales,
            viewmats,
            Ks,
            width,
            height,
            eps2d=eps2d,
            packed=False,
            near_plane=near_plane,
            far_plane=far_plane,
            calc_compensations=calc_comp,
        )
    else:
        radii, means2d, depths, conics, comp = torch_rasterizer.fully_fused_projection(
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
            calc_compensations=calc_comp,
        )
    opac = opacities[None, :].expand(viewmats.shape[0], -1)
    if comp is not None:
        opac = opac * comp
    return Projection(radii, means2d, depths, conics, opac, width, height)


def rasterize_subsets(
    backend: str,
    proj: Projection,
    colors: Tensor,
    image_camera: Tensor,
    entry_image: Tensor,
    entry_gaussian: Tensor,
    image_offset: Optional[Tensor] = None,
    width: Optional[int] = None,
    height: Optional[int] = None,
    tile_size: int = 16,
) -> Tuple[Tensor, Tensor]:
    """Render B images, image b showing only its own subset of Gaussians, from one projection.

    Each (image, Gaussian) entry says that Gaussian ``entry_gaussian[e]`` is drawn in image
    ``entry_image[e]``, seen from camera ``image_camera[entry_image[e]]``. Nothing outside an
    image's subset occludes it. The result equals calling ``rasterization`` once per image with
    only that subset of Gaussians (the per-subset reference), which the tests check.

    Args:
        proj: all Gaussians projected into all C cameras.
        colors: per-Gaussian values to composite. [N, D]
        image_camera: camera index of each image. [B]
        entry_image: image index of each entry, sorted or not. [E]
        entry_gaussian: Gaussian index of each entry. [E]
        image_offset: optional pixel offset (x, y) of each image's top-left corner in its camera's
            image, multiples of ``tile_size`` so that tiles line up (crops). [B, 2]
        width, height: size of every output image (default: the projection's).

    Returns:
        renders [B, H, W, D] and alphas [B, H, W, 1].
    """
    B = int(image_camera.shape[0])
    W = proj.width if width is None else int(width)
    H = proj.height if height is None else int(height)
    cam = image_camera[entry_image]
    radii = proj.radii[cam, entry_gaussian]
    keep = radii > 0
    entry_image, entry_gaussian, cam, radii = entry_image[keep], entry_gaussian[keep], cam[keep], radii[keep]
    means2d = proj.means2d[cam, entry_gaussian]
    if image_offset is not None:
        # exact in floating point for integer offsets: the crop composites exactly as the full image
        means2d = means2d - image_offset[entry_image].to(means2d.dtype)
    conics = proj.conics[cam, entry_gaussian]
    depths = proj.depths[cam, entry_gaussian]
    opac = proj.opacities[cam, entry_gaussian]
    cols = colors[entry_gaussian]
    if backend == "gsplat":
        from gsplat import isect_offset_encode, isect_tiles, rasterize_to_pixels

        tile_w, tile_h = (W + tile_size - 1) // tile_size, (H + tile_size - 1) // tile_size
        image_ids = entry_image.to(torch.int64)
        _, isect_ids, flatten_ids = isect_tiles(
            means2d,
            radii,
            depths,
            tile_size,
            tile_w,
            tile_h,
            packed=True,
            n_cameras=B,
            camera_ids=image_ids,
            gaussian_ids=entry_gaussian.to(torch.int64),
        )
        offsets = isect_offset_encode(isect_ids, B, tile_w, tile_h)
        return rasterize_to_pixels(
            means2d, conics, cols.contiguous(), opac, W, H, tile_size, offsets, flatten_ids, packed=True
        )
    # torch reference: one dense compositing per image over its own entries
    renders, alphas = [], []
    order = torch.argsort(entry_image, stable=True)
    counts = torch.bincount(entry_image[order], minlength=B).tolist()
    start = 0
    for b in range(B):
        sl = order[start : start + counts[b]]
        start += counts[b]
        r, a = torch_rasterizer.rasterize_to_pixels(
            means2d[sl][None], conics[sl][None], cols[sl][None], opac[sl][None], radii[sl][None], depths[sl][None],
            W, H, tile_size=tile_size,
        )
        renders.append(r[0])
        alphas.append(a[0])
    if not renders:
        D = colors.shape[-1]
        return colors.new_zeros(0, H, W, D), colors.new_zeros(0, H, W, 1)
    return torch.stack(renders), torch.stack(alphas)


def maybe_cuda_sync(device: Optional[torch.device]) -> None:
    """Synchronise CUDA (for timings); no-op elsewhere."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
