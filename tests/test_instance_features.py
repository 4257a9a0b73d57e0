"""The rendered instance feature (normalize(f) + 1) / 2 with its written-out gradient, against autograd's."""

import pytest
import torch

from oig_nerfstudio.model.instance_features import NORMALIZE_EPS, half_normalized, half_normalized_reference

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
]


@pytest.mark.parametrize("device", DEVICES)
def test_values_equal_the_plain_expression_to_the_bit_and_gradients_to_rounding(device):
    g = torch.Generator().manual_seed(0)
    f = (torch.randn(500, 6, generator=g) * torch.rand(500, 1, generator=g) * 3).to(device)
    f[:3] = 0.0  # zero features: the clamp holds the norm at eps
    f[3] = NORMALIZE_EPS / 2  # below the bound
    up = torch.randn(500, 6, generator=g).to(device)
    grads = []
    for fn in (half_normalized, half_normalized_reference):
        x = f.clone().requires_grad_(True)
        y = fn(x)
        (y * up).sum().backward()
        grads.append((y.detach(), x.grad))
    (y1, g1), (y2, g2) = grads
    assert torch.equal(y1, y2)
    torch.testing.assert_close(g1, g2, rtol=1e-5, atol=1e-6)
    # the clamped rows: g / (2 eps), to rounding (CUDA divides by a Python scalar as a product with its reciprocal)
    torch.testing.assert_close(g1[:3], up[:3] / (2 * NORMALIZE_EPS), rtol=1e-6, atol=0.0)


def test_gradcheck_in_float64():
    g = torch.Generator().manual_seed(1)
    f = torch.randn(7, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(half_normalized, (f,))


def test_the_models_rendered_features_use_it_and_keep_the_stages_gradients():
    """OpenInsGaussianModel.rendered_instance_features: the same values as the plain expression, and the gradient
    of the instance features through it."""
    from oig_test_helpers import make_model

    m = make_model(num_downscales=0)
    got = m.rendered_instance_features()
    assert torch.equal(got.detach(), half_normalized_reference(m.ins_feat.detach()))
    got.square().sum().backward()
    want_f = m.ins_feat.detach().clone().requires_grad_(True)
    half_normalized_reference(want_f).square().sum().backward()
    torch.testing.assert_close(m.ins_feat.grad, want_f.grad, rtol=1e-5, atol=1e-6)
