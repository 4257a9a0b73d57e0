"""End-to-end behaviour of a short ns-train run on a SYNTHETIC scene (CPU, reference rasterizer).

The scene has known ground truth and stand-in embeddings (one vector per class plus noise), so these
tests check that every stage does its job; the figures are not results on real data.
Floors (measured on the tiny scene at the time of writing): leaf purity ~0.95, object coverage
~0.7, held-out PSNR ~19 dB against ~13 dB untrained, every object query selects its object.
Margins on 2026-12-17 (2-core AMD EPYC host): purity 0.97 (floor 0.85), mean object coverage 0.73
(floor 0.5), each object query's selection 0.88-0.98 its object (floor 0.6).
"""

import json
from types import SimpleNamespace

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
    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModel

    stats = {"rgb": {"steps": 3, "seconds": 0.3}, "instance": {"steps": 3, "seconds": 0.4}}
    model = SimpleNamespace(_final_step=5, codebook=None, datamanager=None, _run_dir=tmp_path / "run",
                            stage_stats=stats, language_info={}, config=SimpleNamespace(record_stage_stats=False))
    OpenInsGaussianModel.final_step_cb(model, 4)
    assert not (tmp_path / "run" / "stage_stats.json").exists()  # not the last step yet
    OpenInsGaussianModel.final_step_cb(model, 5)
    assert json.loads((tmp_path / "run" / "stage_stats.json").read_text()) == {"stages": stats, "language": {}}


def _stats_stub(tmp_path, stage_at):
    """The stage-statistics methods of the model on a stand-in holding only what they use (CPU: no
    synchronisation to wait for; the calls that would synchronise are counted)."""
    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModel

    class Stub:
        step_cb = OpenInsGaussianModel.step_cb
        stats_cb = OpenInsGaussianModel.stats_cb
        _close_stats_window = OpenInsGaussianModel._close_stats_window
        syncs = 0

        def _stats_sync_now(self):
            self.syncs += 1
            return OpenInsGaussianModel._stats_sync_now(self)

    stub = Stub()
    stub.__dict__.update(config=SimpleNamespace(record_stage_stats=True), device=torch.device("cpu"), stage_at=stage_at,
                         _stats_stage=None, _step_start=None, _stats_first_pending=False, _stats_window_steps=0,
                         stage_stats={}, _run_dir=tmp_path / "run", language_info={}, num_points=7)
    return stub


def test_stage_stats_written_when_a_stage_ends(tmp_path):
    """Each completed stage's figures reach stage_stats.json at the next stage's first step, so a run cut
    short (e.g. by a time limit) keeps them."""
    model = _stats_stub(tmp_path, lambda step: "rgb" if step < 3 else "instance")
    path = tmp_path / "run" / "stage_stats.json"
    for step in range(3):
        model.step_cb(SimpleNamespace(optimizers={}), step)
        model.stats_cb(step)
    assert not path.exists()  # the RGB stage is still running
    model.step_cb(SimpleNamespace(optimizers={}), 3)
    written = json.loads(path.read_text())["stages"]
    assert list(written) == ["rgb"] and written["rgb"]["steps"] == 3


def test_stage_stats_synchronise_per_window_not_per_step(tmp_path):
    """The step times are taken from one synchronisation to the next: after a stage's first step, every
    STATS_WINDOW steps and when the stage ends; every step is counted once and the figures add up."""
    from oig_nerfstudio.model.openinsgaussian import STATS_WINDOW

    n = 2 * STATS_WINDOW + 50  # the first step, two full windows and a last, shorter one
    model = _stats_stub(tmp_path, lambda step: "rgb" if step < n else "instance")
    for step in range(n + 1):
        model.step_cb(SimpleNamespace(optimizers={}), step)
        model.stats_cb(step)
    rgb = model.stage_stats["rgb"]
    # rgb: start, first step, two windows, end; instance: start, first step
    assert rgb["steps"] == n and model.syncs == 1 + 1 + 2 + 1 + 1 + 1
    assert rgb["first_step_ms"] + (n - 1) * rgb["ms_per_step"] == pytest.approx(1000 * rgb["seconds"], rel=1e-9)
    assert model.stage_stats["instance"]["steps"] == 1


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
