"""Tests of the datamanager's masks on a subset of the training views (``mask_every``).

The scene is the SYNTHETIC tiny one (ground-truth masks, stand-in embeddings in the LangSplat layout); CLIP, where
it runs, is a small ConvNeXt with random weights: these tests check which views get masks and which views the
steps draw, not the features.
"""

import pytest
import torch

from oig_nerfstudio.data.datamanager import OIGDataManagerConfig
from oig_nerfstudio.data.dataparser import OIGDataParserConfig
from oig_nerfstudio.preprocess.feature_cache import FeatureCache
from oig_nerfstudio.preprocess.per_image import PreprocessConfig

SMALL_CLIP = "convnext_tiny"


def _datamanager(scene, **kw):
    return OIGDataManagerConfig(dataparser=OIGDataParserConfig(data=scene), **kw).setup(device="cpu")


def test_mask_every_keeps_the_masks_of_every_nth_view_and_blanks_the_rest(tiny_scene):
    full = _datamanager(tiny_scene, mask_source="langsplat")
    every3 = _datamanager(tiny_scene, mask_source="langsplat", mask_every=3)
    n = len(full.train_dataset)
    assert every3.masked_views() == list(range(0, n, 3))
    assert full.masked_views() == list(range(n))
    for v in range(n):
        kept, mine = full.train_mask_maps[v], every3.train_mask_maps[v]
        assert mine.shape == kept.shape and mine.dtype == torch.int16
        if v % 3 == 0:
            assert torch.equal(mine, kept)
            assert torch.equal(every3.train_mask_features[v], full.train_mask_features[v])
        else:
            assert bool((mine == -1).all())
            assert every3.train_mask_features[v].shape == (0, full.embedding_dim)
    # the embedding table holds the kept views' rows only, and looks them up by (view, mask) as before
    assert every3._feature_table.shape[0] == sum(int(full.train_mask_features[v].shape[0]) for v in range(0, n, 3))
    views, masks = torch.tensor([3, 6, 6]), torch.tensor([0, 0, 1])
    assert torch.equal(every3.mask_embeddings(views, masks), full.mask_embeddings(views, masks))


def test_after_the_rgb_stage_the_steps_draw_only_views_with_masks(tiny_scene):
    full = _datamanager(tiny_scene, mask_source="langsplat")
    every2 = _datamanager(tiny_scene, mask_source="langsplat", mask_every=2)
    n, start = len(full.train_dataset), 30
    full.masked_steps_from = every2.masked_steps_from = start
    masked = every2.masked_views()
    # the RGB stage: every view, in the same order as without the option
    before = [every2.train_view_at(s) for s in range(start)]
    assert before == [full.train_view_at(s) for s in range(start)]
    assert sorted(before[:n]) == list(range(n))
    # from the first step past it: passes over the masked views, each a permutation of them, fixed by the step
    after = [every2.train_view_at(s) for s in range(start, start + 3 * len(masked))]
    for p in range(3):
        assert sorted(after[p * len(masked):(p + 1) * len(masked)]) == masked
    again = _datamanager(tiny_scene, mask_source="langsplat", mask_every=2)
    again.masked_steps_from = start
    assert [again.train_view_at(s) for s in range(start + 5, start + 12)] == after[5:12]  # a resumed run: same views
    # with every view masked, the switch changes nothing
    assert [full.train_view_at(s) for s in range(start, start + 10)] == [
        _datamanager(tiny_scene, mask_source="langsplat").train_view_at(s) for s in range(start, start + 10)]


@pytest.mark.parametrize("bad", [0, -2, 1.5])
def test_mask_every_must_be_a_whole_number_from_one(tiny_scene, bad):
    with pytest.raises(ValueError, match="mask_every must be a whole number >= 1"):
        _datamanager(tiny_scene, mask_source="langsplat", mask_every=bad)


@pytest.mark.slow
def test_mask_every_preprocesses_only_the_views_with_masks(tiny_scene, tmp_path):
    """SAM-style preprocessing (CLIP on the ground-truth masks), in the background and then read: only every
    4th view is computed and cached; the others have no masks."""
    cache = tmp_path / "cache"
    dm = _datamanager(tiny_scene, mask_source="gt", mask_every=4, cache_dir=cache,
                      preprocess=PreprocessConfig(clip_model=SMALL_CLIP, random_weights=True))
    assert dm.start_background_preprocessing()
    names = [p.stem for p in dm.train_dataset.image_filenames]
    maps = dm.train_mask_maps  # waits for the background process
    store = FeatureCache(cache)
    assert [v for v, name in enumerate(names) if store.path_for(name).exists()] == dm.masked_views()
    for v, m in enumerate(maps):
        assert bool((m >= 0).any()) == (v % 4 == 0)
        assert (dm.train_mask_features[v].shape[0] > 0) == (v % 4 == 0)


def test_the_pipeline_tells_the_datamanager_where_the_rgb_stage_ends(trained_pipeline):
    """The switch to the views with masks (``mask_every``) is the first step past the RGB stage, set by the pipeline."""
    dm, model = trained_pipeline.datamanager, trained_pipeline.model
    assert dm.masked_steps_from == model.schedule.rgb_end > 0
