"""3D-2D association: the batched fast path against the per-leaf, per-view reference, and against
ground truth, on a trained SYNTHETIC scene (stand-in embeddings; masks are the GT instance masks)."""

import pytest
import torch

from oig_nerfstudio.model import association as A


def test_fast_path_matches_reference(trained_pipeline):
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    inputs = A.build_inputs(model, dm)
    ref = A.associate_reference(model.backend, inputs)
    fast = A.associate_fast(model.backend, inputs, views_per_group=7, batch_pixels=1 << 14, keep_renders=True)
    assert ref.leaf_index.numel() > 20
    assert torch.equal(fast.leaf_index, ref.leaf_index)
    assert torch.equal(fast.view_index, ref.view_index)
    assert torch.equal(fast.mask_index, ref.mask_index)
    torch.testing.assert_close(fast.score, ref.score, atol=1e-4, rtol=0)
    # every crop equals the leaf-only full-image render, and nothing of the leaf lies outside the crop
    checked = 0
    for leaf, view, x0, y0, alpha, feat in fast.renders[:: max(1, len(fast.renders) // 40)]:
        full_a, full_f = A.render_leaf_reference(model.backend, inputs, leaf, view)
        h, w = min(alpha.shape[0], full_a.shape[0] - y0), min(alpha.shape[1], full_a.shape[1] - x0)
        torch.testing.assert_close(alpha[:h, :w], full_a[y0 : y0 + h, x0 : x0 + w].cpu(), atol=1e-4, rtol=0)
        torch.testing.assert_close(feat[:h, :w], full_f[y0 : y0 + h, x0 : x0 + w].cpu(), atol=1e-4, rtol=0)
        outside = full_a.clone()
        outside[y0 : y0 + h, x0 : x0 + w] = 0
        assert float(outside.abs().max()) < 1e-6
        checked += 1
    assert checked >= 10
    assert fast.num_calls < ref.num_calls / 5  # far fewer rasterization calls


def test_association_recovers_ground_truth_matches(trained_pipeline, tiny_scene):
    """Matched masks belong to the leaf's own ground-truth instance (synthetic GT)."""
    from oig_nerfstudio.eval.synthetic_gt import mask_instances, pipeline_gaussian_labels

    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    inputs = A.build_inputs(model, dm)
    res = A.associate_fast(model.backend, inputs)
    labels = pipeline_gaussian_labels(trained_pipeline, tiny_scene)
    L = model.codebook.num_leaves
    conf = torch.zeros(L, int(labels.max()) + 1)
    conf.index_put_((model.codebook.leaf_ids.cpu(), labels.cpu()), torch.ones(labels.numel()), accumulate=True)
    leaf_instance = conf.argmax(1)
    names = [p.name for p in dm.train_dataset.image_filenames]
    mask_inst = mask_instances(tiny_scene, names, dm.train_mask_maps)
    agree = [int(leaf_instance[l]) == int(mask_inst[v][m]) for l, v, m in
             zip(res.leaf_index.tolist(), res.view_index.tolist(), res.mask_index.tolist())]
    assert len(agree) > 20
    assert sum(agree) / len(agree) >= 0.9, sum(agree) / len(agree)


def test_score_threshold_and_empty_silhouettes():
    """A leaf with an empty silhouette never matches; a weak match under the threshold is dropped."""
    inputs = A.AssociationInputs(
        means=torch.zeros(1, 3), quats=torch.zeros(1, 4), scales=torch.zeros(1, 3), opacities=torch.zeros(1),
        leaf_ids=torch.zeros(1, dtype=torch.long), leaf_features=torch.zeros(1, 2), viewmats=torch.zeros(1, 4, 4),
        Ks=torch.zeros(1, 3, 3), sizes=torch.tensor([[4, 4]]), mask_maps=torch.zeros(1, 4, 4, dtype=torch.long),
        mask_areas=torch.tensor([[10, 6]]), mask_features=torch.tensor([[[0.5, 0.5], [0.0, 0.0]]]), num_leaves=1,
        silhouette_threshold=0.5, score_threshold=0.2)
    views = torch.tensor([0, 0, 0])
    inter = torch.tensor([[0.0, 0.0], [8.0, 0.0], [1.0, 0.0]])
    sil = torch.tensor([0, 10, 10])
    feat = torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5]])
    best, score = A.score_pairs(inputs, views, inter, sil, feat)
    # pair 1: IoU 8 / (10 + 10 - 8) = 2/3, feature distance 0 -> S = 2/3 > 0.2
    assert best.tolist() == [-1, 0, -1]
    assert abs(float(score[1]) - 2 / 3) < 1e-6
    # pair 2: IoU 1 / 19 ~ 0.053 < 0.2 -> no match
    assert abs(float(score[2]) - 1 / 19) < 1e-6


def _keep_language(model):
    """The model's language state, to put back after a test rebinds it (the pipeline is session-wide)."""
    names = ("leaf_embeddings", "leaf_num_views", "leaf_valid", "language_info")
    return {n: getattr(model, n) for n in names}


def test_binding_nothing_warns_and_leaves_no_language(trained_pipeline, monkeypatch):
    """No leaf-mask match at all (under-trained instance features): a warning that says what to change,
    and a graceful result (no leaf valid, finite embeddings); too few views per leaf: the other warning."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    kept = _keep_language(model)
    empty = torch.zeros(0, dtype=torch.long)
    try:
        monkeypatch.setattr(A, "associate_leaves", lambda *a, **k: A.AssociationResult(
            empty, empty, empty, torch.zeros(0), seconds=0.0))
        with pytest.warns(RuntimeWarning, match="no leaf matched any mask.*ins-feat.optimizer.lr"):
            info = model.bind_language(dm)
        assert info["num_matches"] == 0 and info["num_bound_leaves"] == 0
        assert not bool(model.leaf_valid.any()) and bool(torch.isfinite(model.leaf_embeddings).all())
        monkeypatch.undo()
        monkeypatch.setattr(model.config, "min_views", 10**6)
        with pytest.warns(RuntimeWarning, match="no leaf was matched in >= min_views=1000000"):
            info = model.bind_language(dm)
        assert info["num_matches"] > 0 and info["num_bound_leaves"] == 0
    finally:
        for n, v in kept.items():
            setattr(model, n, v)
