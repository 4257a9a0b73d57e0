"""Parity of the pure-PyTorch reference rasterizer with gsplat's CUDA kernels (needs a CUDA GPU).

Forward images and alphas, and gradients w.r.t. means, quats, scales, opacities and colours, for
several channel counts, SH and post-activation colours, classic and antialiased modes, packed
and dense layouts. Both run on the same CUDA tensors. Skipped cleanly without CUDA.

Set ``OIG_PARITY_REPORT=<file>`` to append the measured maximum errors as JSON lines.
"""

import json
import os

import pytest
import torch

from oig_nerfstudio.model import torch_rasterizer as tr

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat's kernels need a CUDA GPU")


def scene(n, channels, sh_degree, seed=0, device="cuda"):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.8
    means[:, 2] += 4.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.06 + 0.01
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    if sh_degree is None:
        colors = torch.rand(n, channels, generator=g)
    else:
        colors = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.3
    C = 2
    viewmats = torch.eye(4).repeat(C, 1, 1)
    viewmats[1, 0, 3] = 0.3
    W, H = 120, 90
    K = torch.tensor([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]]).repeat(C, 1, 1)
    return [t.to(device) for t in (means, quats, scales, opac, colors, viewmats, K)], (W, H)


def run(fn, tensors, size, **kw):
    means, quats, scales, opac, colors, viewmats, K = [t.clone().requires_grad_(i < 5) for i, t in enumerate(tensors)]
    W, H = size
    img, alpha, meta = fn(means=means, quats=quats, scales=scales, opacities=opac, colors=colors,
                          viewmats=viewmats, Ks=K, width=W, height=H, **kw)
    w = torch.linspace(0.5, 1.5, img.numel(), device=img.device).reshape(img.shape)
    ((img * w).sum() + alpha.sum()).backward()
    return img.detach(), alpha.detach(), [t.grad for t in (means, quats, scales, opac, colors)]


@cuda
@pytest.mark.parametrize("channels,sh_degree", [(3, None), (9, None), (3, 3)])
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
@pytest.mark.parametrize("packed", [False, True])
def test_matches_gsplat(channels, sh_degree, mode, packed):
    from gsplat.rendering import rasterization

    tensors, size = scene(3000, channels, sh_degree)
    kw = dict(sh_degree=sh_degree, rasterize_mode=mode, packed=packed)
    ref = run(rasterization, tensors, size, **kw)
    ours = run(tr.rasterization, tensors, size, **kw)
    report = {"channels": channels, "sh_degree": sh_degree, "mode": mode, "packed": packed,
              "image_max_abs": float((ours[0] - ref[0]).abs().max()),
              "alpha_max_abs": float((ours[1] - ref[1]).abs().max())}
    torch.testing.assert_close(ours[0], ref[0], atol=2e-4, rtol=1e-3)
    torch.testing.assert_close(ours[1], ref[1], atol=2e-4, rtol=1e-3)
    for name, g_ours, g_ref in zip(("means", "quats", "scales", "opacities", "colors"), ours[2], ref[2]):
        scale = g_ref.abs().max().clamp_min(1e-12)
        err = (g_ours - g_ref).abs().max() / scale
        report[f"grad_{name}_max_rel"] = float(err)
        report[f"grad_{name}_max_abs"] = float((g_ours - g_ref).abs().max())
        assert err < 5e-3, (name, float(err))
    path = os.environ.get("OIG_PARITY_REPORT")
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(report) + "\n")


@cuda
def test_subset_rasterization_matches_gsplat_backend():
    """The association's subset renders (rendering.rasterize_subsets) agree between backends."""
    from oig_nerfstudio.model import rendering

    tensors, (W, H) = scene(2000, 7, None, seed=3)
    means, quats, scales, opac, colors, viewmats, K = tensors
    outs = {}
    for backend in ("gsplat", "torch"):
        proj = rendering.project(backend, means, quats, scales, opac, viewmats, K, W, H)
        subset = torch.arange(2000, device="cuda") % 5
        image_camera = torch.tensor([0, 1, 0, 1, 0], device="cuda")
        outs[backend] = rendering.rasterize_subsets(
            backend, proj, colors, image_camera=image_camera, entry_image=subset,
            entry_gaussian=torch.arange(2000, device="cuda"),
        )
    torch.testing.assert_close(outs["torch"][0], outs["gsplat"][0], atol=2e-4, rtol=1e-3)
    torch.testing.assert_close(outs["torch"][1], outs["gsplat"][1], atol=2e-4, rtol=1e-3)
