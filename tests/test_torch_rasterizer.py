"""Tests of the pure-PyTorch reference rasterizer (oig_nerfstudio.model.torch_rasterizer).

On CPU: the projection and SH against gsplat's own pure-torch implementations, the compositing
against an independent per-pixel loop written from gsplat's kernel, gradients by finite
differences, absgrad by per-pixel autograd, packed vs non-packed meta, and DefaultStrategy
densification driven by the reference's ``meta``. Parity with gsplat's CUDA kernels is in
``test_gsplat_parity.py`` (skipped without CUDA).
"""

import math

import pytest
import torch

from oig_nerfstudio.model import torch_rasterizer as tr


def random_gaussians(n=60, seed=0, dtype=torch.float32, spread=0.6, depth=3.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * spread
    means[:, 2] += depth
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.08 + 0.02
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05
    return means, quats, scales, opac


def camera(width=40, height=32, f=40.0, dtype=torch.float32):
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)[None]
    return torch.eye(4, dtype=dtype)[None], K


def composite_loop(means2d, conics, colors, opac, radii, depths, width, height, tile=16):
    """Per-pixel loop written from gsplat's rasterize_to_pixels kernel (the obviously-correct one)."""
    D = colors.shape[-1]
    out = torch.zeros(height, width, D, dtype=means2d.dtype)
    T_out = torch.ones(height, width, dtype=means2d.dtype)
    order = sorted(range(means2d.shape[0]), key=lambda i: (float(depths[i]), i))
    for y in range(height):
        for x in range(width):
            tx, ty = x // tile, y // tile
            T = 1.0
            for i in order:
                if radii[i] <= 0:
                    continue
                mx, my = float(means2d[i, 0]), float(means2d[i, 1])
                r = float(radii[i]) / tile
                if not (math.floor(mx / tile - r) <= tx < math.ceil(mx / tile + r)):
                    continue
                if not (math.floor(my / tile - r) <= ty < math.ceil(my / tile + r)):
                    continue
                dx, dy = mx - (x + 0.5), my - (y + 0.5)
                a, b, c = (float(v) for v in conics[i])
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                alpha = min(0.999, float(opac[i]) * math.exp(-sigma))
                if sigma < 0 or alpha < 1 / 255:
                    continue
                next_T = T * (1 - alpha)
                if next_T <= 1e-4:
                    break
                out[y, x] += alpha * T * colors[i]
                T = next_T
            T_out[y, x] = T
    return out, 1 - T_out


def test_projection_matches_gsplat_torch_impl():
    from gsplat.cuda import _torch_impl as ref

    means, quats, scales, _ = random_gaussians(200)
    vm, K = camera(64, 48, 50.0)
    covars, _ = ref._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    r_radii, r_m2, r_d, r_con, r_comp = ref._fully_fused_projection(means, covars, vm, K, 64, 48, calc_compensations=True)
    radii, m2, d, con, comp = tr.fully_fused_projection(means, quats, scales, vm, K, 64, 48, calc_compensations=True)
    assert torch.equal(radii, r_radii)
    v = radii > 0
    assert v.sum() > 50
    torch.testing.assert_close(m2[v], r_m2[v])
    torch.testing.assert_close(d[v], r_d[v])
    torch.testing.assert_close(con[v], r_con[v], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(comp[v], r_comp[v])


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_spherical_harmonics_match_gsplat_torch_impl(degree):
    from gsplat.cuda._torch_impl import _spherical_harmonics

    g = torch.Generator().manual_seed(degree)
    dirs = torch.randn(50, 3, generator=g)
    coeffs = torch.randn(50, 25, 3, generator=g)
    torch.testing.assert_close(tr.spherical_harmonics(degree, dirs, coeffs), _spherical_harmonics(degree, dirs, coeffs))


@pytest.mark.parametrize("channels", [1, 3, 9])
def test_compositing_matches_per_pixel_loop(channels):
    means, quats, scales, opac = random_gaussians(40, seed=channels)
    vm, K = camera(40, 32)
    radii, m2, d, con, _ = tr.fully_fused_projection(means, quats, scales, vm, K, 40, 32)
    colors = torch.rand(40, channels, generator=torch.Generator().manual_seed(1))
    img, alpha = tr.rasterize_to_pixels(m2, con, colors[None], opac[None], radii, d, 40, 32)
    ref_img, ref_alpha = composite_loop(m2[0], con[0], colors, opac, radii[0], d[0], 40, 32)
    torch.testing.assert_close(img[0], ref_img, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(alpha[0, ..., 0], ref_alpha, atol=1e-5, rtol=1e-4)


def test_front_gaussian_occludes_back_one():
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]])
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2)
    scales = torch.full((2, 3), 0.5)
    opac = torch.tensor([0.99, 0.99])
    colors = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]])
    vm, K = camera(32, 32, 32.0)
    img, alpha, _ = tr.rasterization(means, quats, scales, opac, colors, vm, K, 32, 32)
    centre = img[0, 16, 16]
    assert centre[0] > 0.95 and centre[1] < 0.05
    assert alpha[0, 16, 16, 0] > 0.98


def test_gradients_match_finite_differences():
    torch.manual_seed(0)
    means, quats, scales, opac = random_gaussians(12, seed=3, dtype=torch.float64, spread=0.3)
    colors = torch.rand(12, 3, dtype=torch.float64)
    vm, K = camera(24, 20, 30.0, dtype=torch.float64)
    w = torch.rand(1, 20, 24, 3, dtype=torch.float64)

    def loss(m, q, s, o, c):
        img, alpha, _ = tr.rasterization(m, q, s, o, c, vm, K, 24, 20, packed=False)
        return (img * w).sum() + alpha.sum()

    inputs = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
    value = loss(*inputs)
    grads = torch.autograd.grad(value, inputs)
    eps = 1e-6
    g = torch.Generator().manual_seed(5)
    for k, (x, gx) in enumerate(zip(inputs, grads)):
        for _ in range(3):
            direction = torch.randn(x.shape, generator=g, dtype=torch.float64)
            args_p = [t.detach().clone() for t in inputs]
            args_m = [t.detach().clone() for t in inputs]
            args_p[k] = args_p[k] + eps * direction
            args_m[k] = args_m[k] - eps * direction
            fd = (loss(*args_p) - loss(*args_m)) / (2 * eps)
            an = (gx * direction).sum()
            assert abs(float(fd - an)) <= 1e-4 * max(1.0, abs(float(fd))), (k, float(fd), float(an))


def test_absgrad_is_sum_of_per_pixel_absolute_gradients():
    means, quats, scales, opac = random_gaussians(15, seed=7, spread=0.3)
    means.requires_grad_(True)
    colors = torch.rand(15, 2)
    vm, K = camera(20, 16, 25.0)
    img, alpha, meta = tr.rasterization(means, quats, scales, opac, colors, vm, K, 20, 16, packed=False, absgrad=True)
    meta["means2d"].retain_grad()
    img.sum().backward(retain_graph=True)
    absgrad = meta["means2d"].absgrad[0].clone()  # (the per-pixel backward passes below add to it)
    expected = torch.zeros_like(absgrad)
    for y in range(16):
        for x in range(20):
            (g,) = torch.autograd.grad(img[0, y, x].sum(), meta["means2d"], retain_graph=True)
            expected += g[0].abs()
    torch.testing.assert_close(absgrad, expected, atol=1e-5, rtol=1e-4)
    assert float(absgrad.sum()) > float(meta["means2d"].grad[0].abs().sum()) > 0  # |sum| < sum |.|


def test_packed_and_dense_agree():
    means, quats, scales, opac = random_gaussians(50, seed=2)
    colors = torch.rand(50, 4)
    vm, K = camera(40, 32)
    a, aa, dense = tr.rasterization(means, quats, scales, opac, colors, vm, K, 40, 32, packed=False)
    b, bb, packed = tr.rasterization(means, quats, scales, opac, colors, vm, K, 40, 32, packed=True)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(aa, bb)
    sel = dense["radii"][0] > 0
    assert torch.equal(packed["gaussian_ids"], torch.nonzero(sel).squeeze(1))
    assert packed["means2d"].shape == (int(sel.sum()), 2)
    for key in ("width", "height", "n_cameras", "radii", "means2d", "gaussian_ids", "tile_width", "tiles_per_gauss"):
        assert key in packed and key in dense


@pytest.mark.parametrize("mode", ["RGB+D", "RGB+ED", "D", "ED"])
def test_depth_modes(mode):
    means = torch.tensor([[0.0, 0.0, 2.5]])
    vm, K = camera(16, 16, 16.0)
    img, alpha, _ = tr.rasterization(means, torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 1.0),
                                     torch.tensor([0.9]), torch.ones(1, 3), vm, K, 16, 16, render_mode=mode)
    depth = img[0, 8, 8, -1]
    if mode.endswith("ED"):
        assert abs(float(depth) - 2.5) < 1e-4
    else:
        assert abs(float(depth) - 2.5 * float(alpha[0, 8, 8, 0])) < 1e-4


def test_default_strategy_densifies_with_reference_meta():
    """gsplat's DefaultStrategy reads the reference's meta and grows Gaussians on CPU."""
    from gsplat.strategy import DefaultStrategy

    means, quats, scales, opac = random_gaussians(30, seed=4)
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(means), "quats": torch.nn.Parameter(quats),
        "scales": torch.nn.Parameter(torch.log(scales)), "opacities": torch.nn.Parameter(torch.logit(opac)),
        "colors": torch.nn.Parameter(torch.rand(30, 3)),
    })
    opts = {k: torch.optim.Adam([v], lr=1e-3) for k, v in params.items()}
    strategy = DefaultStrategy(refine_start_iter=0, refine_every=2, grow_grad2d=1e-9, absgrad=True, verbose=False)
    state = strategy.initialize_state()
    vm, K = camera(40, 32)
    target = torch.rand(1, 32, 40, 3)
    for step in range(3):
        img, _, meta = tr.rasterization(params["means"], params["quats"], torch.exp(params["scales"]),
                                        torch.sigmoid(params["opacities"]), params["colors"], vm, K, 40, 32,
                                        packed=False, absgrad=True)
        strategy.step_pre_backward(params, opts, state, step, meta)
        ((img - target) ** 2).mean().backward()
        for o in opts.values():
            o.step()
            o.zero_grad()
        strategy.step_post_backward(params, opts, state, step, meta, packed=False)
    assert params["means"].shape[0] > 30


def test_unknown_options_are_rejected():
    means, quats, scales, opac = random_gaussians(5)
    vm, K = camera()
    with pytest.raises(ValueError, match="rasterize_mode"):
        tr.rasterization(means, quats, scales, opac, torch.rand(5, 3), vm, K, 40, 32, rasterize_mode="fancy")
    with pytest.raises(ValueError, match="pinhole"):
        tr.rasterization(means, quats, scales, opac, torch.rand(5, 3), vm, K, 40, 32, camera_model="fisheye")


@pytest.mark.slow
def test_backward_is_bit_reproducible_with_threads(several_torch_threads):
    """Two backward passes give bit-identical gradients on a multi-threaded CPU.

    The compositing gathers per-tile Gaussian rows with repeated indices; gathered by advanced
    indexing, their backward is ``index_put_(accumulate=True)``, whose CPU kernel adds in a
    thread-dependent order (about 1e-7 relative noise that the instance stage then amplifies
    into different instances from run to run). ``index_select``'s backward does not.
    """
    means, quats, scales, opac = random_gaussians(3000, seed=3, spread=0.8)
    scales = scales * 3
    colors = torch.rand(3000, 6, generator=torch.Generator().manual_seed(4))
    vm, K = camera(128, 96, 100.0)
    leaves = [t.clone().requires_grad_(True) for t in (means, scales, opac, colors)]
    grads = []
    for _ in range(3):
        for t in leaves:
            t.grad = None
        img, alpha, _ = tr.rasterization(leaves[0], quats, leaves[1], leaves[2], leaves[3], vm, K, 128, 96)
        (img.square().sum() + alpha.sum()).backward()
        grads.append([t.grad.clone() for t in leaves])
    for later in grads[1:]:
        for g0, g in zip(grads[0], later):
            assert torch.equal(g0, g)
