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


def test_near_plane_is_0_2_source_units_in_every_render():
    """The reference rasterizer draws nothing nearer than 0.2 (its scene's, i.e. the source, units): here
    ``near_plane`` x the dataparser scale in scene units, for the renders and the frozen-geometry cache alike.
    Every Gaussian sits 0.15 scene units in front of the camera: culled at scale 1 (near plane 0.2), drawn at
    scale 0.5 (0.1 scene units) or with near_plane 0.1."""
    feat = {"f": torch.ones(40, 1)}
    for metadata, config, drawn in (({}, {}, False), ({"dataparser_scale": 0.5}, {}, True),
                                    ({}, {"near_plane": 0.1}, True)):
        m = make_model(metadata, **config)
        with torch.no_grad():
            m.gauss_params["means"][:] = torch.tensor([0.0, 0.0, 1.85]) + 0.01 * m.gauss_params["means"]
            m.gauss_params["scales"][:] = -6.0
        assert m.scene_near_plane() == (0.1 if drawn else 0.2)
        with torch.no_grad():
            alpha = m.render(camera(), feat, rgb=False)["accumulation"]
            frozen = m.render_frozen(camera(), feat)["accumulation"]
        assert bool((alpha.max() > 0.5) == drawn), (metadata, config)
        torch.testing.assert_close(frozen, alpha)
