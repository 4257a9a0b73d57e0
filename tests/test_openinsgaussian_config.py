"""Tests of oig_nerfstudio.model.openinsgaussian_config: the official scripts' per-scene presets
(docs/fidelity.md rows 8.x), set on a config and applied when the model is built."""

import pytest

from oig_nerfstudio.model import openinsgaussian as O
from oig_nerfstudio.model import openinsgaussian_config as C
from oig_test_helpers import make_model


@pytest.mark.parametrize("scene,expected", [
    ("figurines", dict(coarse_clusters=64, fine_clusters=10, position_weight=0.5, smooth_loss_weight=0.1, min_views=5)),
    ("waldo_kitchen", dict(coarse_clusters=64, fine_clusters=10, position_weight=0.5, smooth_loss_weight=0.1,
                           min_views=5)),
    ("teatime", dict(coarse_clusters=32, fine_clusters=10, position_weight=0.1, smooth_loss_weight=0.1, min_views=5)),
    ("ramen", dict(coarse_clusters=64, fine_clusters=10, position_weight=0.5, smooth_loss_weight=0.01, min_views=5)),
    ("scannet", dict(coarse_clusters=64, fine_clusters=5, position_weight=1.0, smooth_loss_weight=0.1, min_views=2)),
])
def test_scene_presets_are_the_official_scripts_settings(scene, expected):
    """scripts/train_lerf.sh, train_scannet.sh (k1, k2, pos_weight, loss_weight) and the occurrence thresholds of
    render_lerf_by_text.py (5) / eval_scannet.py (2)."""
    cfg = O.OpenInsGaussianModelConfig(scene_preset=scene, coarse_clusters=7, position_weight=9.0)
    assert C.apply_scene_preset(cfg) == expected
    assert {k: getattr(cfg, k) for k in expected} == expected


def test_scene_preset_is_applied_when_the_model_is_built(capsys):
    m = make_model(scene_preset="teatime", coarse_clusters=64)
    assert m.config.coarse_clusters == 32 and m.config.position_weight == 0.1
    assert "Scene preset teatime: coarse_clusters = 32" in capsys.readouterr().out.replace("\n", " ")
    assert make_model().config.coarse_clusters == 64  # "none" changes nothing
    with pytest.raises(ValueError, match="unknown scene_preset 'kitchen'"):
        C.apply_scene_preset(O.OpenInsGaussianModelConfig(scene_preset="kitchen"))
