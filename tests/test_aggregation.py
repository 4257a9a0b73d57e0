"""Tests of oig_nerfstudio.model.aggregation (attention-driven aggregation, paper section 3.4)."""

import pytest
import torch
import torch.nn.functional as F

from oig_nerfstudio.model.aggregation import (
    aggregate_leaves,
    aggregate_leaves_reference,
    attention_aggregate,
    attention_weights,
    mean_aggregate,
)

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
]


def test_identical_views_give_the_mean():
    f = F.normalize(torch.rand(8), dim=0)
    feats = f.expand(5, 8).clone()
    torch.testing.assert_close(attention_weights(feats), torch.full((5,), 0.2))
    torch.testing.assert_close(attention_aggregate(feats), f)
    torch.testing.assert_close(attention_aggregate(feats), mean_aggregate(feats))


def test_views_symmetric_around_the_mean_give_the_mean():
    # [1, +-0.3, 0] and [1, 0, +-0.3]: every view has the same cosine to the mean [1, 0, 0]
    feats = torch.tensor([[1.0, 0.3, 0.0], [1.0, -0.3, 0.0], [1.0, 0.0, 0.3], [1.0, 0.0, -0.3]])
    torch.testing.assert_close(attention_weights(feats), torch.full((4,), 0.25))
    torch.testing.assert_close(attention_aggregate(feats), mean_aggregate(feats))
    torch.testing.assert_close(attention_aggregate(feats), torch.tensor([1.0, 0.0, 0.0]))


@pytest.mark.parametrize("outlier", ["orthogonal", "opposite"])
def test_outlier_view_is_down_weighted(outlier):
    gen = torch.Generator().manual_seed(0)
    inlier_dir = F.normalize(torch.randn(16, generator=gen), dim=0)
    inliers = F.normalize(inlier_dir + 0.1 * torch.randn(4, 16, generator=gen), dim=-1)
    if outlier == "orthogonal":
        other = torch.randn(16, generator=gen)
        odd = F.normalize(other - (other @ inlier_dir) * inlier_dir, dim=0)
    else:
        odd = -inlier_dir
    feats = torch.cat([inliers, odd.unsqueeze(0)])
    w = attention_weights(feats)
    assert w[-1] < w[:-1].min()
    cos = lambda v: float(v @ inlier_dir)  # both outputs are unit vectors
    assert cos(attention_aggregate(feats)) > cos(mean_aggregate(feats))


def test_temperature_limits():
    feats = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]])
    # T -> large: uniform weights, the mean
    torch.testing.assert_close(attention_weights(feats, temperature=1e6), torch.full((3,), 1 / 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(attention_aggregate(feats, temperature=1e6), mean_aggregate(feats), atol=1e-5, rtol=0)
    # T -> small: all the weight on the view closest to the mean
    sims = F.cosine_similarity(feats, feats.mean(0, keepdim=True))
    w = attention_weights(feats, temperature=1e-3)
    assert int(w.argmax()) == int(sims.argmax()) and w.max() > 0.999
    closest = F.normalize(feats[sims.argmax()], dim=0)
    torch.testing.assert_close(attention_aggregate(feats, 1e-3), closest, atol=1e-4, rtol=0)
    # the weights are the softmax of the cosines (paper Eq. W_i, T = 1)
    torch.testing.assert_close(attention_weights(feats), torch.softmax(sims, 0))


def test_outputs_are_unit_vectors():
    feats = torch.randn(6, 32)
    assert attention_aggregate(feats).norm().item() == pytest.approx(1.0)
    assert mean_aggregate(feats).norm().item() == pytest.approx(1.0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("method", ["attention", "mean"])
@pytest.mark.parametrize("temperature", [1.0, 0.1])
def test_batched_equals_reference(device, method, temperature):
    gen = torch.Generator().manual_seed(1)
    num_leaves = 40
    leaf_index = torch.randint(0, num_leaves, (300,), generator=gen)
    leaf_index[leaf_index == 7] = 8  # leaf 7 has no view at all
    feats = F.normalize(torch.randn(300, 64, generator=gen), dim=-1)
    feats, leaf_index = feats.to(device), leaf_index.to(device)
    fast = aggregate_leaves(feats, leaf_index, num_leaves, method, temperature, min_views=3)
    ref = aggregate_leaves_reference(feats, leaf_index, num_leaves, method, temperature, min_views=3)
    torch.testing.assert_close(fast.embeddings, ref.embeddings, atol=1e-5, rtol=1e-5)
    assert torch.equal(fast.num_views, ref.num_views) and torch.equal(fast.valid, ref.valid)
    assert fast.num_views[7] == 0 and not fast.valid[7]


def test_min_views_masks_leaves():
    feats = F.normalize(torch.randn(6, 4), dim=-1)
    leaf_index = torch.tensor([0, 0, 0, 1, 1, 3])  # 3, 2, 0, 1 views
    out = aggregate_leaves(feats, leaf_index, 4, min_views=2)
    assert out.num_views.tolist() == [3, 2, 0, 1]
    assert out.valid.tolist() == [True, True, False, False]
    assert torch.all(out.embeddings[2:] == 0)
    torch.testing.assert_close(out.embeddings[0], attention_aggregate(feats[:3]))
    torch.testing.assert_close(out.embeddings[1], attention_aggregate(feats[3:5]))
    # min_views = 1 keeps the single-view leaf: its embedding is that view
    out1 = aggregate_leaves(feats, leaf_index, 4, method="mean")
    torch.testing.assert_close(out1.embeddings[3], feats[5])


def test_segment_softmax_is_stable_for_large_logits():
    feats = F.normalize(torch.randn(10, 8), dim=-1)
    leaf_index = torch.tensor([0] * 5 + [1] * 5)
    out = aggregate_leaves(feats, leaf_index, 2, temperature=1e-4)  # logits up to 1e4
    assert torch.isfinite(out.embeddings).all()
    ref = aggregate_leaves_reference(feats, leaf_index, 2, temperature=1e-4)
    torch.testing.assert_close(out.embeddings, ref.embeddings, atol=1e-5, rtol=1e-5)


def test_bad_inputs_raise():
    feats = torch.randn(4, 8)
    with pytest.raises(ValueError, match="zero views"):
        attention_aggregate(torch.zeros(0, 8))
    with pytest.raises(ValueError, match="temperature"):
        attention_aggregate(feats, temperature=0.0)
    with pytest.raises(ValueError, match=r"\[0, num_leaves\)"):
        aggregate_leaves(feats, torch.tensor([0, 1, 2, 3]), 3)
    with pytest.raises(ValueError, match="min_views"):
        aggregate_leaves(feats, torch.tensor([0, 1, 2, 2]), 3, min_views=0)
    with pytest.raises(ValueError, match="method"):
        aggregate_leaves(feats, torch.tensor([0, 1, 2, 2]), 3, method="max")
    with pytest.raises(ValueError, match=r"leaf_index must be \[M\]"):
        aggregate_leaves(feats, torch.tensor([0, 1]), 3)
    empty = aggregate_leaves(torch.zeros(0, 8), torch.zeros(0, dtype=torch.long), 2)
    assert empty.embeddings.shape == (2, 8) and not empty.valid.any()
