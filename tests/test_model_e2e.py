"""End-to-end behaviour of a short ns-train run on a SYNTHETIC scene (CPU, reference rasterizer).

The scene has known ground truth and stand-in embeddings (one vector per class plus noise), so these
tests check that every stage does its job; the figures are not results on real data.
Floors (measured on the tiny scene at the time of writing): leaf purity ~0.95, object coverage
~0.7, held-out PSNR ~19 dB against ~13 dB untrained, every object query selects its object.
Margins on 2026-12-17 (2-core AMD EPYC host): purity 0.97 (floor 0.85), mean object coverage 0.73
(floor 0.5), each object query's selection 0.88-0.98 its object (floor 0.6).
"""

import json

import numpy as np
import pytest
import torch

from oig_nerfstudio.eval.synthetic_gt import (
    cluster_quality,
    instance_names,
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


def test_leaves_are_pure_and_cover_instances(trained_pipeline, labels):
    book = trained_pipeline.model.codebook
    q = cluster_quality(book.leaf_ids, labels)
    objects = [c for k, c in q.per_instance_coverage.items() if k != 0]  # the floor spans many leaves
    assert q.purity >= 0.85, q
    assert np.mean(objects) >= 0.5, q


def test_every_object_query_selects_its_object(trained_pipeline, tiny_scene, labels):
    from oig_nerfstudio.query.session import QuerySession

    session = QuerySession.for_model(trained_pipeline.model)
    for inst, name in instance_names(tiny_scene).items():
        if inst == 0:
            continue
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
    session = QuerySession.for_model(trained_pipeline.model, table=path)
    res = session.query("xylophone")
    good = session.query(instance_names(tiny_scene)[1])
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


def test_stage_stats_written_when_training_stops_before_the_codebook(tmp_path):
    """A run cut short before the codebook stage (e.g. RGB and instance stages only, for timing) binds no
    language but still writes stage_stats.json at its last step."""
    from types import SimpleNamespace

    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModel

    stats = {"rgb": {"steps": 3, "seconds": 0.3}, "instance": {"steps": 3, "seconds": 0.4}}
    model = SimpleNamespace(_final_step=5, codebook=None, datamanager=None, _run_dir=tmp_path / "run",
                            stage_stats=stats, language_info={})
    OpenInsGaussianModel.final_step_cb(model, 4)
    assert not (tmp_path / "run" / "stage_stats.json").exists()  # not the last step yet
    OpenInsGaussianModel.final_step_cb(model, 5)
    assert json.loads((tmp_path / "run" / "stage_stats.json").read_text()) == {"stages": stats, "language": {}}


def test_stage_stats_written_when_a_stage_ends(tmp_path):
    """Each completed stage's figures reach stage_stats.json at the next stage's first step, so a run cut
    short (e.g. by a time limit) keeps them."""
    from types import SimpleNamespace

    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModel

    model = SimpleNamespace(config=SimpleNamespace(record_stage_stats=True), device=torch.device("cpu"),
                            stage_at=lambda step: "rgb" if step < 3 else "instance", _stats_stage=None,
                            stage_stats={}, _run_dir=tmp_path / "run", language_info={}, num_points=7)
    path = tmp_path / "run" / "stage_stats.json"
    for step in range(3):
        OpenInsGaussianModel.step_cb(model, SimpleNamespace(optimizers={}), step)
        OpenInsGaussianModel.stats_cb(model, step)
    assert not path.exists()  # the RGB stage is still running
    OpenInsGaussianModel.step_cb(model, SimpleNamespace(optimizers={}), 3)
    written = json.loads(path.read_text())["stages"]
    assert list(written) == ["rgb"] and written["rgb"]["steps"] == 3


def test_point_labelling_gives_each_gaussian_a_text(trained_pipeline, tiny_scene, labels):
    from oig_nerfstudio.query.session import QuerySession

    names = instance_names(tiny_scene)
    texts = [names[k] for k in sorted(names)]
    scores = QuerySession.for_model(trained_pipeline.model).label_points(texts)
    assert scores.shape == (trained_pipeline.model.num_points, len(texts))
    pred = scores.argmax(1).cpu()
    bound = trained_pipeline.model.leaf_valid[trained_pipeline.model.codebook.leaf_ids].cpu()
    objects = bound & (labels.cpu() > 0)
    assert float((pred[objects] == labels.cpu()[objects]).float().mean()) >= 0.7
