"""The cached rasterization of the frozen-geometry stages (model/frozen_geometry.py) against the
uncached render: the same images, alphas and feature gradients, on the CPU reference rasterizer and
(with a CUDA GPU) on gsplat."""

import pytest
import torch

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.frozen_geometry import FrozenGeometryCache, build_view_geometry, render_cached

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="gsplat's kernels need a CUDA GPU")


def scene(n=300, channels=6, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.8
    means[:, 2] += 4.0
    means[:7, 2] = -3.0  # behind the camera: never visible, left out of the cached view
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.08 + 0.01
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    feats = torch.rand(n, channels, generator=g)
    W, H = 72, 56
    viewmat = torch.eye(4)[None]
    viewmat[0, 0, 3] = 0.2
    K = torch.tensor([[[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]]])
    return [t.to(device) for t in (means, quats, scales, opac, feats, viewmat, K)], (W, H)


def uncached(backend, tensors, size, mode):
    means, quats, scales, opac, feats, viewmat, K = tensors
    f = feats.clone().requires_grad_(True)
    img, alpha, _ = rendering.rasterization(
        backend, means=means, quats=quats, scales=scales, opacities=opac, colors=f, viewmats=viewmat, Ks=K,
        width=size[0], height=size[1], packed=False, near_plane=0.01, far_plane=1e10, render_mode="RGB",
        sh_degree=None, sparse_grad=False, absgrad=False, rasterize_mode=mode,
    )
    return img[0], alpha[0], f


def cached(backend, tensors, size, mode):
    means, quats, scales, opac, feats, viewmat, K = tensors
    geom = build_view_geometry(backend, means, quats, scales, opac, viewmat, K, size[0], size[1], mode)
    f = feats.clone().requires_grad_(True)
    img, alpha = render_cached(backend, geom, f)
    return img, alpha, f, geom


def compare(backend, device, mode, channels):
    tensors, size = scene(channels=channels, device=device)
    img_a, alpha_a, fa = uncached(backend, tensors, size, mode)
    img_b, alpha_b, fb, geom = cached(backend, tensors, size, mode)
    assert geom.gaussian_ids.numel() < tensors[0].shape[0]  # the invisible ones are not cached
    torch.testing.assert_close(img_b, img_a, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(alpha_b, alpha_a, atol=1e-6, rtol=1e-5)
    w = torch.linspace(0.5, 1.5, img_a.numel(), device=img_a.device).reshape(img_a.shape)
    (img_a * w).sum().backward()
    (img_b * w).sum().backward()
    torch.testing.assert_close(fb.grad, fa.grad, atol=1e-6, rtol=1e-5)
    assert float(fa.grad.abs().sum()) > 0


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
@pytest.mark.parametrize("channels", [6, 12])
def test_cached_equals_uncached_on_the_torch_rasterizer(mode, channels):
    compare("torch", "cpu", mode, channels)


@cuda
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
@pytest.mark.parametrize("channels", [6, 12])
def test_cached_equals_uncached_on_gsplat(mode, channels):
    compare("gsplat", "cuda", mode, channels)


def compare_subset(backend, device, mode):
    """A subset rendered over the whole view's cached geometry, its members at opacity factor 1 and the others at 0,
    against the subset projected and rendered alone: the same image, alpha and member gradients, none for the
    others."""
    tensors, size = scene(channels=6, device=device)
    means, quats, scales, opac, feats, viewmat, K = tensors
    g = torch.Generator().manual_seed(3)
    members = torch.randperm(means.shape[0], generator=g)[:120].sort().values.to(device)
    alone = [t.index_select(0, members) for t in (means, quats, scales, opac, feats)] + [viewmat, K]
    img_a, alpha_a, fa = uncached(backend, alone, size, mode)
    geom = build_view_geometry(backend, means, quats, scales, opac, viewmat, K, size[0], size[1], mode)
    weights = torch.zeros(means.shape[0], device=device).index_fill_(0, members, 1.0)
    fb = feats.clone().requires_grad_(True)
    img_b, alpha_b = render_cached(backend, geom, fb, weights)
    assert float(alpha_a.sum()) > 0 and float((alpha_b - render_cached(backend, geom, feats)[1]).abs().max()) > 0.1
    torch.testing.assert_close(img_b, img_a, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(alpha_b, alpha_a, atol=1e-6, rtol=1e-5)
    w = torch.linspace(0.5, 1.5, img_a.numel(), device=device).reshape(img_a.shape)
    (img_a * w).sum().backward()
    (img_b * w).sum().backward()
    torch.testing.assert_close(fb.grad.index_select(0, members), fa.grad, atol=1e-6, rtol=1e-5)
    others = torch.ones(means.shape[0], dtype=torch.bool, device=device).index_fill_(0, members, False)
    assert float(fa.grad.abs().sum()) > 0 and torch.equal(fb.grad[others], torch.zeros_like(fb.grad[others]))


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_a_subset_over_the_cached_view_equals_its_own_render_on_the_torch_rasterizer(mode):
    compare_subset("torch", "cpu", mode)


@cuda
@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_a_subset_over_the_cached_view_equals_its_own_render_on_gsplat(mode):
    compare_subset("gsplat", "cuda", mode)


def test_cache_keeps_what_fits_and_rebuilds_the_rest():
    tensors, size = scene()
    means, quats, scales, opac, _, viewmat, K = tensors
    built = []

    def build():
        built.append(1)
        return build_view_geometry("torch", means, quats, scales, opac, viewmat, K, size[0], size[1])

    one = build_view_geometry("torch", means, quats, scales, opac, viewmat, K, size[0], size[1]).nbytes()
    cache = FrozenGeometryCache(budget_bytes=int(1.5 * one))  # room for one view
    for step in range(6):
        cache.get(step % 2, ("key",), build)
    assert len(cache.views) == 1 and cache.hits == 2 and cache.misses == 4 and len(built) == 4
    cache.get(0, ("other Gaussians",), build)  # a new key (e.g. a loaded checkpoint) empties the cache
    assert cache.misses == 5 and list(cache.views) == [0]
    assert FrozenGeometryCache(0).get(0, ("key",), build) is not None  # budget 0: nothing kept, still renders


def test_the_models_cached_render_splits_several_channel_groups_as_it_renders_one():
    """OpenInsGaussianModel.render_frozen: one channel group comes back as rendered; several are rendered in one pass
    and split, each equal to its own render, and each group's gradient reaches only its own input."""
    from oig_test_helpers import camera, make_model

    torch.manual_seed(0)
    m = make_model(num_downscales=0)
    m.train()
    a = torch.rand(m.num_points, 3, requires_grad=True)
    b = torch.rand(m.num_points, 2, requires_grad=True)
    both = m.render_frozen(camera(), {"a": a, "b": b})
    alone_a, alone_b = m.render_frozen(camera(), {"a": a})["a"], m.render_frozen(camera(), {"b": b})["b"]
    torch.testing.assert_close(both["a"], alone_a)
    torch.testing.assert_close(both["b"], alone_b)
    assert both["a"].shape[-1] == 3 and both["b"].shape[-1] == 2 and both["accumulation"].shape[-1] == 1
    (both["a"].sum() + 2 * both["b"].sum()).backward()
    grad_a, grad_b = a.grad.clone(), b.grad.clone()
    a.grad = b.grad = None
    (alone_a.sum() + 2 * alone_b.sum()).backward()
    torch.testing.assert_close(grad_a, a.grad)
    torch.testing.assert_close(grad_b, b.grad)
