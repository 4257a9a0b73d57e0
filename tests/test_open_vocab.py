"""Tests of oig_nerfstudio.eval.open_vocab on hand-made stand-ins for a trained pipeline.

- ScanNet: ``evaluate_scannet`` (what ns-eval calls) with a text table keyed as the official
  ``assets/text_features_oig.json`` (NYU40 spellings: ``showercurtain``) runs to the end; a text
  the table lacks is a message, never an exception; points with sigmoid(opacity) < 0.1 are ignored.
- LeRF-OVS: the Gaussians rendered for a selection in one view: visibility (the rasterizer's
  radius, near plane in original units) and the scale filter in original units.
"""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from nerfstudio.cameras.cameras import Cameras

from oig_nerfstudio.eval.open_vocab import OpenVocabEvalConfig, evaluate_scannet, rendered_subset, visible_gaussians
from oig_nerfstudio.eval.scannet import NYU40_LABELS, SCANNET19, query_texts

REFERENCE_KEYS = query_texts(SCANNET19) + ["spoon", "Stainless steel pots"]  # as the official table's


def logit(p):
    return float(np.log(p / (1 - p)))


def scannet_stub(tmp_path, table_keys=REFERENCE_KEYS):
    """6 Gaussians in 4 leaves. Leaves 0, 1, 2 carry the embeddings of wall, showercurtain, chair;
    leaf 3 is unbound. GT (NYU40): wall, wall, showercurtain, chair, chair, bathtub; Gaussian 1 has
    opacity 0.05."""
    scene = tmp_path / "scene"
    scene.mkdir(parents=True)
    np.save(scene / "points3D_labels.npy", np.array([1, 1, 28, 5, 5, 36], dtype=np.int32))
    (scene / "labels.json").write_text(json.dumps({str(k): v for k, v in NYU40_LABELS.items()}))
    dim = len(table_keys)
    table = {k: F.one_hot(torch.tensor(i), dim).float().tolist() for i, k in enumerate(table_keys)}
    path = tmp_path / "text_features_oig.json"
    path.write_text(json.dumps(table))
    vec = {k: torch.tensor(v) for k, v in table.items()}
    emb = torch.stack([vec.get(k, torch.zeros(dim)) for k in ("wall", "showercurtain", "chair")] + [torch.zeros(dim)])
    book = SimpleNamespace(leaf_ids=torch.tensor([0, 0, 1, 2, 2, 3]), num_leaves=4)
    opac = torch.tensor([[logit(0.9)], [logit(0.05)], [logit(0.9)], [logit(0.9)], [logit(0.9)], [logit(0.9)]])
    model = SimpleNamespace(num_points=6, gauss_params={"opacities": opac}, codebook=book, leaf_embeddings=emb,
                            leaf_valid=torch.tensor([True, True, True, False]), device=torch.device("cpu"),
                            config=SimpleNamespace(text_embeddings=None, query_neighbours=True))
    dm = SimpleNamespace(config=SimpleNamespace(dataparser=SimpleNamespace(data=scene)))
    return SimpleNamespace(model=model, datamanager=dm), path


def test_scannet_eval_with_the_reference_table_runs_to_the_end(tmp_path):
    pipeline, table = scannet_stub(tmp_path)
    out = evaluate_scannet(pipeline, OpenVocabEvalConfig(text_embeddings=table))
    assert out.problems == []
    # 19 classes: Gaussian 1 (opacity 0.05) is ignored. wall: Gaussian 0 hit, Gaussian 5 (bathtub,
    # unbound leaf: all texts tie, the first text wall wins) a false positive: 1/2; showercurtain 1;
    # chair 1; bathtub 0. mAcc: 1, 1, 1, 0.
    assert out.metrics["scannet19_miou"] == pytest.approx((0.5 + 1 + 1 + 0) / 4)
    assert out.metrics["scannet19_macc"] == pytest.approx(0.75)
    # 15 and 10 classes: showercurtain and bathtub are outside the lists, their points ignored
    for key in ("15", "10"):
        assert out.metrics[f"scannet{key}_miou"] == pytest.approx(1.0)
    # without the opacity rule Gaussian 1 is a second wall hit: wall 2/3
    kept = evaluate_scannet(pipeline, OpenVocabEvalConfig(text_embeddings=table, scannet_min_opacity=0.0))
    assert kept.metrics["scannet19_miou"] == pytest.approx((2 / 3 + 1 + 1 + 0) / 4)


def test_scannet_missing_text_is_a_message_not_a_crash(tmp_path):
    pipeline, table = scannet_stub(tmp_path)
    # the paper's spelling is not a key of the reference table: the 19-class list is skipped
    out = evaluate_scannet(pipeline, OpenVocabEvalConfig(text_embeddings=table, scannet_query_texts="paper"))
    assert "scannet19_miou" not in out.metrics and "scannet10_miou" in out.metrics and "scannet15_miou" in out.metrics
    assert len(out.problems) == 1
    assert "19-class" in out.problems[0] and "'shower curtain'" in out.problems[0] and "'showercurtain'" in out.problems[0]
    # a table without a class of every list: everything skipped, with messages
    pipeline, table = scannet_stub(tmp_path / "b", table_keys=[k for k in REFERENCE_KEYS if k != "wall"])
    out = evaluate_scannet(pipeline, OpenVocabEvalConfig(text_embeddings=table))
    assert not any(k.startswith("scannet") for k in out.metrics)
    assert sum("'wall'" in p for p in out.problems) == 3 and "no class list" in out.problems[-1]
    # a table that does not exist
    out = evaluate_scannet(pipeline, OpenVocabEvalConfig(text_embeddings=tmp_path / "nowhere.json"))
    assert out.metrics == {} and "does not exist" in out.problems[0]


def lerf_stub(scale_factor):
    """A camera at the origin looking down -z (64 x 48, f = 50) and 7 Gaussians, in scene units
    (scene = scale_factor x original):
    0-2 in view at depth 5, scale 0.04 (0.08 original at factor 0.5); 3 in view, scale 0.06
    (0.12 original); 4 behind the camera; 5 at depth 0.08 (0.16 original, before the 0.2 near
    plane); 6 far outside the image."""
    means = torch.tensor([[0.0, 0.0, -5.0], [0.1, 0.0, -5.0], [0.0, 0.1, -5.0], [0.1, 0.1, -5.0],
                          [0.0, 0.0, 5.0], [0.0, 0.0, -0.08], [100.0, 0.0, -5.0]])
    scales = torch.full((7, 3), 0.04)
    scales[3] = 0.06
    params = {"means": means, "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(7, 1), "scales": scales.log(),
              "opacities": torch.full((7, 1), 2.0)}
    model = SimpleNamespace(gauss_params=params, backend="torch", device=torch.device("cpu"),
                            config=SimpleNamespace(rasterize_mode="classic"))
    camera = Cameras(camera_to_worlds=torch.eye(4)[None, :3, :], fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    return model, camera


def test_visibility_and_scale_filter_in_original_units():
    model, camera = lerf_stub(0.5)
    assert visible_gaussians(model, camera, near_plane=0.2 * 0.5).tolist() == [True] * 4 + [False] * 3
    # our renders' near plane (0.01 scene units) would draw Gaussian 5
    assert bool(visible_gaussians(model, camera, near_plane=0.01)[5])
    selected = torch.ones(7, dtype=torch.bool)
    cfg = OpenVocabEvalConfig(lerf_min_gaussians=3, lerf_min_after_outliers=3, lerf_outlier_removal=False)
    keep = rendered_subset(model, camera, selected, cfg, scale=0.5)
    # 0-2: visible and 0.08 < 0.1 original; 3 is 0.12 original (0.06 in scene units would pass)
    assert keep.tolist() == [True] * 3 + [False] * 4
    # at dataparser scale 1 the scene is in original units: 3 is 0.06 < 0.1, 5 is 0.08 < 0.2 deep
    assert rendered_subset(model, camera, selected, cfg, scale=1.0).tolist() == [True] * 4 + [False] * 3
    # fewer than lerf_min_gaussians: no prediction; the earlier rule renders the whole selection
    assert rendered_subset(model, camera, selected, OpenVocabEvalConfig(), scale=0.5) is None
    assert rendered_subset(model, camera, selected, OpenVocabEvalConfig(lerf_selection="all"), scale=0.5) is selected


def test_lerf_frames_are_found_in_the_train_and_the_eval_split():
    """render_lerf_by_text.py renders the labelled frames from the train and the test cameras: the eval's camera
    table lists both splits, so a labelled frame held out by the LLFF rule (every 8th) is still evaluated."""
    from oig_nerfstudio.eval.lerf_ovs import match_frames_to_cameras
    from oig_nerfstudio.eval.open_vocab import _camera_table

    class Split(list):
        def __init__(self, names):
            super().__init__(names)
            self.image_filenames = names

    names = [f"images/frame_{i:05d}.jpg" for i in range(1, 17)]
    train = Split([n for i, n in enumerate(names) if i % 8 != 0])
    held_out = Split([n for i, n in enumerate(names) if i % 8 == 0])  # frame_00001, frame_00009
    dm = SimpleNamespace(train_dataset=train, eval_dataset=held_out, cached_train=[], cached_eval=[])
    splits, table = _camera_table(dm)
    assert list(table) == ["train", "eval"] and table["eval"] == held_out.image_filenames
    cameras, problems = match_frames_to_cameras(["frame_00009.jpg", "frame_00003.jpg"], table)
    assert cameras == {"frame_00009.jpg": ("eval", 1), "frame_00003.jpg": ("train", 1)} and not problems
    empty = SimpleNamespace(train_dataset=train, eval_dataset=Split([]), cached_train=[], cached_eval=[])
    assert list(_camera_table(empty)[1]) == ["train"]


def test_whole_object_keys_rebind_with_coverage_and_restore_the_models_binding(monkeypatch):
    """The *_whole keys: language rebound with the coverage overlap for the eval (the model's IoU binding
    restored afterwards, also its config), queries with the language expansion; the keys get _whole."""
    from oig_nerfstudio.eval import open_vocab as OV

    emb = torch.eye(3)
    model = SimpleNamespace(leaf_embeddings=emb, leaf_num_views=torch.tensor([5, 5, 5]),
                            leaf_valid=torch.ones(3, dtype=torch.bool), query_state=None, codebook=object(),
                            language_info={"aggregation": "mean", "association_overlap": "iou"},
                            config=SimpleNamespace(association_overlap="iou"))
    pipe = SimpleNamespace(model=model, datamanager=object())
    seen = {}

    def fake_bind(m, dm, aggregation=None, mask_votes=None, purpose=None):
        seen["bind"] = (m.config.association_overlap, aggregation)
        seen["purpose"] = purpose
        m.leaf_embeddings = torch.zeros(3, 3)
        m.language_info = {"aggregation": aggregation, "association_overlap": m.config.association_overlap}

    def fake_eval(p, config, output_path=None):
        seen["eval"] = (config.query.language_expansion, float(p.model.leaf_embeddings.sum()))
        return OV.EvalOutcome(metrics={"lerf_ovs_miou": 0.5, "lerf_ovs_macc@0.25": 1.0, "per_query": []},
                              problems=["a problem"])

    monkeypatch.setattr(OV, "bind_language", fake_bind)
    monkeypatch.setattr(OV, "evaluate_lerf_ovs", fake_eval)
    out = OV.evaluate_lerf_ovs_whole(pipe, OpenVocabEvalConfig())
    assert seen["bind"] == ("coverage", "mean") and seen["eval"] == (0.9, 0.0)  # evaluated on the rebound language
    assert "whole-object rebinding" in seen["purpose"]  # its log line says what it is
    assert out.metrics == {"lerf_ovs_miou_whole": 0.5, "lerf_ovs_macc@0.25_whole": 1.0, "lerf_ovs_per_query_whole": []}
    assert out.problems == ["whole-object selection: a problem"]
    assert model.leaf_embeddings is emb and model.config.association_overlap == "iou"
    assert model.language_info["association_overlap"] == "iou"
    # a rebinding that fails (no masks, say) is a message, and the model's binding stays
    def failing_bind(m, dm, aggregation=None, mask_votes=None, purpose=None):
        m.leaf_embeddings = torch.zeros(3, 3)
        raise RuntimeError("no masks")

    monkeypatch.setattr(OV, "bind_language", failing_bind)
    out = OV.evaluate_lerf_ovs_whole(pipe, OpenVocabEvalConfig())
    assert out.metrics == {} and "no masks" in out.problems[0] and model.leaf_embeddings is emb
    # a model already bound with the coverage overlap is evaluated as it is
    seen.clear()
    model.language_info["association_overlap"] = "coverage"
    OV.evaluate_lerf_ovs_whole(pipe, OpenVocabEvalConfig())
    assert "bind" not in seen and seen["eval"] == (0.9, 3.0)


def test_standard_keys_rebind_with_the_reference_settings_and_the_trained_binding_gets_its_own(monkeypatch):
    """A model bound with the core rescue and the coverage overlap: the standard keys are evaluated on language
    rebound with every reference setting (rescue off, IoU, attention, no mask votes), the trained binding's under
    *_trained; the model's binding and config are restored afterwards. A reference-bound model is not rebound."""
    from oig_nerfstudio.eval import open_vocab as OV
    from oig_nerfstudio.model.language import REFERENCE_BINDING

    emb = torch.eye(3)
    trained = {**REFERENCE_BINDING, "association_rescue": True, "association_overlap": "coverage"}
    model = SimpleNamespace(leaf_embeddings=emb, leaf_num_views=torch.tensor([5, 5, 5]),
                            leaf_valid=torch.ones(3, dtype=torch.bool), query_state=None, codebook=object(),
                            gaussian_mask_votes=None, language_info={"binding": dict(trained)},
                            config=SimpleNamespace(**{**trained, "aggregation": "attention"}))
    pipe = SimpleNamespace(model=model, datamanager=object())
    seen = []

    def fake_bind(m, dm, aggregation=None, mask_votes=None, purpose=None):
        seen.append(("bind", {k: getattr(m.config, k) for k in REFERENCE_BINDING}, aggregation, mask_votes))
        m.leaf_embeddings = torch.zeros(3, 3)
        m.language_info = {"binding": {k: getattr(m.config, k) for k in REFERENCE_BINDING}}

    def fake_lerf(p, config, output_path=None):
        rescue = p.model.language_info["binding"]["association_rescue"]
        seen.append(("lerf", rescue, output_path))
        return OV.EvalOutcome(metrics={"lerf_ovs_miou": 0.3 if rescue else 0.7, "per_query": []})

    def fake_scannet(p, config):
        rescue = p.model.language_info["binding"]["association_rescue"]
        return OV.EvalOutcome(metrics={"scannet19_miou": 0.2 if rescue else 0.4})

    monkeypatch.setattr(OV, "bind_language", fake_bind)
    monkeypatch.setattr(OV, "evaluate_lerf_ovs", fake_lerf)
    monkeypatch.setattr(OV, "evaluate_scannet", fake_scannet)
    out = OV.evaluate_standard_keys(pipe, OpenVocabEvalConfig(), output_path="renders")
    assert out.metrics == {"lerf_ovs_miou": 0.7, "per_query": [], "scannet19_miou": 0.4, "lerf_ovs_miou_trained": 0.3,
                           "lerf_ovs_per_query_trained": [], "scannet19_miou_trained": 0.2}
    binds = [s for s in seen if s[0] == "bind"]
    assert len(binds) == 1 and binds[0][1] == REFERENCE_BINDING and binds[0][2] == "attention" and binds[0][3] is False
    assert ("lerf", False, "renders") in seen and ("lerf", True, None) in seen  # the renders: the standard keys'
    assert "association_rescue = True" in out.problems[0] and "association_overlap = coverage" in out.problems[0]
    assert model.leaf_embeddings is emb and model.language_info["binding"] == trained
    assert model.config.association_rescue is True and model.config.association_overlap == "coverage"
    # bound with the reference's settings: evaluated as it is, no *_trained keys
    seen.clear()
    model.language_info = {"binding": dict(REFERENCE_BINDING)}
    out = OV.evaluate_standard_keys(pipe, OpenVocabEvalConfig())
    assert out.metrics == {"lerf_ovs_miou": 0.7, "per_query": [], "scannet19_miou": 0.4} and out.problems == []
    assert not any(s[0] == "bind" for s in seen)


def test_a_lifted_run_is_re_aggregated_for_the_standard_keys_but_keeps_its_matches(monkeypatch):
    """A lifted run bound with the mean: the standard keys re-aggregate its matches by attention (the reference's
    aggregation); its association settings (the lifting's, overlap "lift") are not the association's to redo, and
    a lifted run bound by attention is evaluated as it is, whatever its config says of the association."""
    from oig_nerfstudio.eval import open_vocab as OV
    from oig_nerfstudio.model.language import LIFT_OVERLAP

    emb = torch.eye(3)
    model = SimpleNamespace(leaf_embeddings=emb, leaf_num_views=torch.tensor([5, 5, 5]),
                            leaf_valid=torch.ones(3, dtype=torch.bool), query_state=None, codebook=object(),
                            gaussian_mask_votes=None,
                            language_info={"association_overlap": LIFT_OVERLAP,
                                           "binding": {"aggregation": "mean", "attention_temperature": 1.0}},
                            config=SimpleNamespace(aggregation="mean", attention_temperature=1.0,
                                                   association_overlap="coverage", association_rescue=True))
    pipe = SimpleNamespace(model=model, datamanager=object())
    binds = []

    def fake_bind(m, dm, aggregation=None, mask_votes=None, purpose=None):
        binds.append((aggregation, m.config.association_overlap, m.config.association_rescue))
        m.language_info = {"association_overlap": LIFT_OVERLAP, "binding": {"aggregation": aggregation,
                                                                            "attention_temperature": 1.0}}

    def fake_lerf(p, config, output_path=None):
        return OV.EvalOutcome(metrics={"lerf_ovs_miou": 0.6 if p.model.language_info["binding"]["aggregation"]
                                       == "attention" else 0.5})

    monkeypatch.setattr(OV, "bind_language", fake_bind)
    monkeypatch.setattr(OV, "evaluate_lerf_ovs", fake_lerf)
    monkeypatch.setattr(OV, "evaluate_scannet", lambda p, c: OV.EvalOutcome())
    out = OV.evaluate_standard_keys(pipe, OpenVocabEvalConfig())
    assert out.metrics == {"lerf_ovs_miou": 0.6, "lerf_ovs_miou_trained": 0.5}
    assert binds == [("attention", "coverage", True)]  # only the aggregation set to the reference's
    assert model.config.aggregation == "mean" and model.leaf_embeddings is emb
    binds.clear()
    model.language_info = {"association_overlap": LIFT_OVERLAP,
                           "binding": {"aggregation": "attention", "attention_temperature": 1.0}}
    assert OV.evaluate_standard_keys(pipe, OpenVocabEvalConfig()).metrics == {"lerf_ovs_miou": 0.6} and not binds


def test_standard_keys_of_a_rescue_bound_model_are_the_reference_bindings(trained_pipeline):
    """The trained SYNTHETIC scene bound with the core rescue: ns-eval's standard keys equal those of the same model
    bound with the reference's settings; the rescue binding's own numbers are the *_trained keys; the model keeps
    its rescue binding."""
    from oig_nerfstudio.eval.open_vocab import evaluate_lerf_ovs
    from oig_nerfstudio.model.language import bind_language

    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    cfg = trained_pipeline.config.open_vocab_eval
    names = ("leaf_embeddings", "leaf_num_views", "leaf_valid", "gaussian_mask_votes", "query_state")
    saved = {k: getattr(model, k) for k in names}
    info = dict(model.language_info)
    try:
        reference = evaluate_lerf_ovs(trained_pipeline, cfg).metrics  # the fixture's binding: the reference's
        model.config.association_rescue = True
        bind_language(model, dm)
        assert model.language_info["binding"]["association_rescue"] is True
        rescued = evaluate_lerf_ovs(trained_pipeline, cfg).metrics
        rescue_embeddings = model.leaf_embeddings.clone()
        metrics = trained_pipeline.open_vocab_metrics()
        for key in ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_macc@0.5"):
            assert metrics[key] == reference[key] and metrics[key + "_trained"] == rescued[key]
        assert torch.equal(model.leaf_embeddings, rescue_embeddings) and model.config.association_rescue is True
    finally:
        model.config.association_rescue = False
        for k, v in saved.items():
            setattr(model, k, v)
        model.language_info = info


def test_whole_object_keys_on_a_trained_synthetic_scene(trained_pipeline):
    """ns-eval's standard keys stay the reference's, and the *_whole keys sit beside them (SYNTHETIC scene,
    stand-in embeddings); the model's own binding is unchanged afterwards."""
    model = trained_pipeline.model
    before = model.leaf_embeddings.clone()
    metrics = trained_pipeline.open_vocab_metrics()
    for key in ("lerf_ovs_miou", "lerf_ovs_macc@0.25"):
        assert key in metrics and key + "_whole" in metrics
        assert 0.0 <= metrics[key + "_whole"] <= 1.0
    assert torch.equal(model.leaf_embeddings, before)
