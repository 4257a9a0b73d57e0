"""End-to-end behaviour of a short ns-train run on a SYNTHETIC scene (CPU, reference rasterizer).

The scene has known ground truth and stand-in embeddings (one vector per class plus noise), so these
tests check that every stage does its job; the figures are not results on real data.
The floors asserted below (leaf purity, object coverage, held-out PSNR above the untrained one, every
object query selecting mostly its object) leave a margin for float rounding across CPUs.
"""

import json

import numpy as np
import pytest
import torch

from oig_nerfstudio.synthetic.ground_truth import (
    cluster_quality,
    instance_names,
    object_names,
    pipeline_gaussian_labels,
    selection_majority,
)
from oig_test_helpers import eval_psnr


@pytest.fixture(scope="module")
def labels(trained_pipeline, tiny_scene):
    return pipeline_gaussian_labels(trained_pipeline, tiny_scene)


def test_rgb_training_learns(trained_run, trained_pipeline):
    """Held-out PSNR clearly above the untrained model's (same config, step 0)."""
    from nerfstudio.utils.eval_utils import eval_setup

    trained = eval_psnr(trained_pipeline)
    config, fresh, _, _ = eval_setup(trained_run, test_mode="test")
    # rebuild the pipeline without loading the checkpoint: the untrained Gaussians of the same run
    untrained_pipe = config.pipeline.setup(device="cpu", test_mode="test")
    untrained = eval_psnr(untrained_pipe)
    assert trained > untrained + 3.0, (trained, untrained)


def test_leaves_are_pure_and_cover_instances(trained_pipeline, tiny_scene, labels):
    book = trained_pipeline.model.codebook
    q = cluster_quality(book.leaf_ids, labels)
    things = object_names(tiny_scene)
    objects = [c for k, c in q.per_instance_coverage.items() if k in things]  # the floor spans many leaves
    assert q.purity >= 0.85, q
    assert np.mean(objects) >= 0.5, q


def test_every_object_query_selects_its_object(trained_pipeline, tiny_scene, labels):
    from oig_nerfstudio.query.session import QuerySession

    session = QuerySession.for_pipeline(trained_pipeline)
    for inst, name in object_names(tiny_scene).items():
        majority, share = selection_majority(labels, session.query(name).selected)
        assert majority == inst and share >= 0.6, (name, majority, share)


def test_text_matching_nothing_still_answers(trained_pipeline, tiny_scene, tmp_path):
    """A text far from every leaf: the best leaf comes back with a low score, no crash."""
    from oig_nerfstudio.query.session import QuerySession

    table = json.loads((tiny_scene / "text_embeddings.json").read_text())
    dim = len(next(iter(table.values())))
    v = np.random.default_rng(0).normal(size=dim)
    table["xylophone"] = (v / np.linalg.norm(v)).tolist()
    path = tmp_path / "table.json"
    path.write_text(json.dumps(table))
    session = QuerySession.for_pipeline(trained_pipeline, table=path)
    res = session.query("xylophone")
    good = session.query(next(iter(object_names(tiny_scene).values())))
    assert res.best_score < 0.5 < good.best_score


def test_language_binding_is_in_the_checkpoint(trained_pipeline):
    m = trained_pipeline.model
    assert m.codebook is not None and m.codebook.has_fine
    assert m.leaf_embeddings is not None and bool(m.leaf_valid.any())
    assert m.language_info["aggregation"] == "attention"
    assert set(m.stage_stats) == {"rgb", "instance", "coarse", "fine"}
    for st in m.stage_stats.values():  # the first step apart, the mean of the others, the total
        assert st["steps"] > 1 and st["first_step_ms"] > 0 and st["ms_per_step"] > 0
        assert st["first_step_ms"] + (st["steps"] - 1) * st["ms_per_step"] == pytest.approx(1000 * st["seconds"], rel=1e-6)


def test_point_labelling_gives_each_gaussian_a_text(trained_pipeline, tiny_scene, labels):
    from oig_nerfstudio.query.session import QuerySession

    names = instance_names(tiny_scene)
    texts = [names[k] for k in sorted(names)]
    scores = QuerySession.for_pipeline(trained_pipeline).label_points(texts)
    assert scores.shape == (trained_pipeline.model.num_points, len(texts))
    pred = scores.argmax(1).cpu()
    bound = trained_pipeline.model.leaf_valid[trained_pipeline.model.codebook.leaf_ids].cpu()
    objects = bound & torch.isin(labels.cpu(), torch.tensor(list(object_names(tiny_scene))))
    assert float((pred[objects] == labels.cpu()[objects]).float().mean()) >= 0.7


def test_frozen_geometry_render_equals_the_plain_render(trained_pipeline):
    """In the stages with frozen geometry a training step renders over the view's cached projection: the
    same features and alpha as the full render of those channels."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    was_training, step = model.training, model.step
    try:
        model.train()
        model.step = model.schedule.start_of("instance")
        camera, _ = dm.next_train(0)
        assert model._uses_frozen_geometry(camera)
        feats = model.rendered_instance_features()
        a = model.render_frozen(camera, {"f": feats})
        b = model.render(camera, {"f": feats}, rgb=False)
        torch.testing.assert_close(a["f"], b["f"], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(a["accumulation"], b["accumulation"], atol=1e-6, rtol=1e-5)
        assert model.frozen_cache.hits + model.frozen_cache.misses > 0
    finally:
        model.step = step
        model.train(was_training)
