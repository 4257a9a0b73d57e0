"""Tests of oig_nerfstudio.model.openinsgaussian on a small model built without data: the render's scale
factor, and the RGB stage's rules from the official code (docs/fidelity.md rows 7.x). The codebook stages'
rules are in test_codebook_stages.py, the per-scene presets in test_openinsgaussian_config.py."""

import torch

from oig_test_helpers import camera, make_model


def test_render_scale_factor_shrinks_every_gaussian():
    """scale_factor 0.5 renders what log-scales lowered by log 2 render."""
    m = make_model()
    feat = {"f": torch.ones(m.num_points, 1)}
    with torch.no_grad():
        half = m.render(camera(), feat, rgb=False, scale_factor=0.5)["accumulation"]
        full = m.render(camera(), feat, rgb=False)["accumulation"]
        m.gauss_params["scales"] -= torch.log(torch.tensor(2.0))
        smaller = m.render(camera(), feat, rgb=False)["accumulation"]
    torch.testing.assert_close(half, smaller)
    assert not torch.allclose(half, full)


# ---- RGB stage (7) -----------------------------------------------------------------------------------------


def test_densification_stops_at_15000():
    m = make_model()
    assert m.config.stop_split_at == 15000 and m.strategy.refine_stop_iter == 15000


def test_rgb_background_is_black_as_the_reference():
    m = make_model()
    assert m.config.background_color == "black"
    torch.testing.assert_close(m._get_background_color(), torch.zeros(3))
    assert make_model(background_color="random").config.background_color == "random"
