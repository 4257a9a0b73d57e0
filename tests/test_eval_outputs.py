"""Viewer/eval display helpers (oig_nerfstudio.model.eval_outputs)."""

import torch

from oig_nerfstudio.model.eval_outputs import _cached_projection, cluster_palette, feature_projection


class _FakeModel:
    def __init__(self, feats):
        self.gauss_params = {"ins_feat": torch.nn.Parameter(feats)}

    def rendered_instance_features(self):
        return (torch.nn.functional.normalize(self.gauss_params["ins_feat"], dim=-1) + 1) / 2


def test_feature_projection_is_deterministic_and_in_range():
    x = torch.randn(500, 6, generator=torch.Generator().manual_seed(0))
    a, b = feature_projection(x), feature_projection(x.clone())
    assert torch.equal(a, b) and a.shape == (500, 3)
    assert float(a.min()) >= 0 and float(a.max()) <= 1


def test_projection_is_cached_until_the_features_change():
    m = _FakeModel(torch.randn(300, 6))
    a = _cached_projection(m)
    assert _cached_projection(m) is a
    with torch.no_grad():
        m.gauss_params["ins_feat"].mul_(-1)
    assert _cached_projection(m) is not a


def test_cluster_palette_is_deterministic():
    assert torch.equal(cluster_palette(12, "cpu"), cluster_palette(12, "cpu"))
    assert cluster_palette(12, "cpu").shape == (12, 3)
