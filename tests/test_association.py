"""3D-2D association: the batched fast path against the per-leaf, per-view reference, and against
ground truth, on a trained SYNTHETIC scene (stand-in embeddings; masks are the GT instance masks); the
official code's rules (silhouette alpha > 0.8, premultiplied leaf feature, dropped masks never matched,
leaves with fewer than 10 visible Gaussians or whose root is absent from the view skipped, the near plane) on
small hand-made cases. The mask statistics, the
reference path alone, the mask votes and the core rescue have their own files (test_mask_statistics.py,
test_association_reference.py, test_mask_votes.py, test_rescue.py)."""

import pytest
import torch

from association_scenes import cluttered_scene, hand_scene
from oig_nerfstudio.model import association as A
from oig_nerfstudio.model import association_reference as R
from oig_nerfstudio.model import mask_statistics as MS


@pytest.mark.parametrize("overlap", ["iou", "coverage", "visible_coverage"])
def test_fast_path_matches_reference(trained_pipeline, overlap):
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    inputs = A.build_inputs(model, dm, progress=False)
    inputs.overlap = overlap
    ref = R.associate_reference(model.backend, inputs, progress=False)
    fast = A.associate_fast(model.backend, inputs, views_per_group=7, batch_pixels=1 << 14, keep_renders=True,
                            progress=False)
    assert ref.leaf_index.numel() > 20
    assert fast.num_pairs_rendered == ref.num_pairs_rendered  # the same pairs skipped (< 10 visible Gaussians)
    assert torch.equal(fast.leaf_index, ref.leaf_index)
    assert torch.equal(fast.view_index, ref.view_index)
    assert torch.equal(fast.mask_index, ref.mask_index)
    torch.testing.assert_close(fast.score, ref.score, atol=1e-4, rtol=0)
    # the record of every rendered pair, matched or not, agrees too
    assert torch.equal(fast.pair_leaf, ref.pair_leaf) and torch.equal(fast.pair_view, ref.pair_view)
    assert torch.equal(fast.pair_silhouette, ref.pair_silhouette)
    torch.testing.assert_close(fast.pair_best_score, ref.pair_best_score, atol=1e-4, rtol=0)
    assert fast.pair_leaf.numel() == fast.num_pairs_rendered
    # every crop equals the leaf-only full-image render, and nothing of the leaf lies outside the crop
    checked = 0
    for leaf, view, x0, y0, alpha, feat in fast.renders[:: max(1, len(fast.renders) // 40)]:
        full_a, full_f = R.render_leaf_reference(model.backend, inputs, leaf, view)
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
    from oig_nerfstudio.synthetic.ground_truth import mask_instances, pipeline_gaussian_labels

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
        silhouette_threshold=0.8, score_threshold=0.2)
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


def test_coverage_overlap_lets_a_fragment_match_its_object():
    """A leaf of 10 silhouette pixels lying wholly inside a mask of 100: IoU 0.1 (under the threshold
    0.2, no match), coverage 1 (a match with score 1 - L1); a leaf half inside scores 0.5 x (1 - L1)."""
    base = dict(mask_areas=torch.tensor([[100, 6]]), mask_features=torch.tensor([[[0.5, 0.5], [0.0, 0.0]]]))
    views = torch.tensor([0, 0])
    inter = torch.tensor([[10.0, 0.0], [5.0, 0.0]])
    sil = torch.tensor([10, 10])
    feat = torch.tensor([[0.5, 0.5], [0.55, 0.5]])  # L1 distance 0 and 0.05
    best, score = A.score_pairs(_inputs(**base), views, inter, sil, feat)
    assert best.tolist() == [-1, -1]
    torch.testing.assert_close(score, torch.tensor([0.1, 5 / 105 * 0.95]))
    best, score = A.score_pairs(_inputs(overlap="coverage", **base), views, inter, sil, feat)
    assert best.tolist() == [0, 0]
    torch.testing.assert_close(score, torch.tensor([1.0, 0.5 * 0.95]))
    with pytest.raises(ValueError, match="overlap"):
        A.score_pairs(_inputs(overlap="dice", **base), views, inter, sil, feat)


def test_leaf_outcomes_say_why_a_leaf_is_unbound():
    """Six leaves, one per outcome: empty, never rendered, rendered without silhouette, silhouettes but no
    score above the threshold, matched in 1 view (< min_views 2), matched in 2 views."""
    res = A.AssociationResult(
        leaf_index=torch.tensor([4, 5, 5]), view_index=torch.tensor([0, 0, 1]), mask_index=torch.tensor([0, 0, 1]),
        score=torch.tensor([0.5, 0.6, 0.7]), seconds=0.0,
        pair_leaf=torch.tensor([2, 3, 3, 4, 5, 5]), pair_view=torch.tensor([0, 0, 1, 0, 0, 1]),
        pair_silhouette=torch.tensor([0, 5, 6, 9, 9, 9]), pair_best_score=torch.tensor([-1, 0.1, 0.15, 0.5, 0.6, 0.7]))
    sizes = torch.tensor([0, 12, 12, 12, 12, 12])
    assert A.leaf_outcomes(res, sizes, min_views=2) == [
        "empty", "never_visible", "no_silhouette", "below_threshold", "few_views", "bound"]
    assert A.leaf_outcomes(res, sizes, min_views=1)[4] == "bound"
    with pytest.raises(ValueError, match="rendered-pair"):
        A.leaf_outcomes(A.AssociationResult(res.leaf_index, res.view_index, res.mask_index, res.score, 0.0), sizes, 2)


@pytest.mark.parametrize("path", ["reference", "fast"])
def test_both_paths_record_every_rendered_pair(path):
    """The hand-made scene: leaves 1 and 2 rendered (leaf 0 skipped), each matched with silhouette > 0."""
    inputs = hand_scene()
    run = R.associate_reference if path == "reference" else A.associate_fast
    res = run("torch", inputs, progress=False)
    assert res.pair_leaf.tolist() == [1, 2] and res.pair_view.tolist() == [0, 0]
    assert bool((res.pair_silhouette > 0).all())
    torch.testing.assert_close(res.pair_best_score, torch.ones(2))


# ----------------------------------------------------------------------------------------------
# the reference's rules on small hand-made cases
# ----------------------------------------------------------------------------------------------
def _inputs(**kw):
    """AssociationInputs for scoring tests (no rendering): one 4x4 view, two masks, C = 2."""
    base = dict(
        means=torch.zeros(1, 3), quats=torch.zeros(1, 4), scales=torch.zeros(1, 3), opacities=torch.zeros(1),
        leaf_ids=torch.zeros(1, dtype=torch.long), leaf_features=torch.zeros(1, 2), viewmats=torch.zeros(1, 4, 4),
        Ks=torch.zeros(1, 3, 3), sizes=torch.tensor([[4, 4]]), mask_maps=torch.zeros(1, 4, 4, dtype=torch.long),
        mask_areas=torch.tensor([[10, 6]]), mask_features=torch.tensor([[[0.5, 0.5], [0.0, 0.0]]]), num_leaves=1,
        silhouette_threshold=0.8, score_threshold=0.2)
    base.update(kw)
    return A.AssociationInputs(**base)


def test_defaults_follow_the_reference():
    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModelConfig

    cfg = OpenInsGaussianModelConfig()
    assert cfg.silhouette_threshold == 0.8 and cfg.association_downscale == 1
    assert cfg.association_min_visible == 10 and cfg.association_mask_variance == 0.006
    assert cfg.association_leaf_feature == "continuous" and cfg.association_mask_feature == "final"
    assert cfg.association_unpremultiply is False and cfg.association_threshold == 0.2
    assert cfg.association_root_gate is True  # the reference's bClusterOccur gate (its rule: test_root_gate_*)
    assert cfg.near_plane == 0.2 and cfg.instance_pixelless_ids == "count"
    assert MS.LARGE_MASK_RATIO == 0.8


def test_silhouette_threshold_and_premultiplied_leaf_feature():
    """Silhouette: alpha > 0.8, so a pixel at 0.85 is in and one at 0.75 out. The leaf's feature is the
    premultiplied render summed over the silhouette and divided by its pixel count (no division by alpha).

    One row of 4 pixels, C = 1, every Gaussian with feature 0.5 except the third pixel's (1.0):
        alpha     0.85   0.9    0.75   0.0
        render    0.425  0.45   0.75   0.0      (premultiplied: alpha x feature)
        mask id   0      0      0      1
    silhouette = pixels 0, 1 (2 pixels); intersection with mask 0 = 2, with mask 1 = 0;
    leaf feature = (0.425 + 0.45) / 2 = 0.4375; un-premultiplied (the option) = 0.875 / 1.75 = 0.5.
    """
    alpha = torch.tensor([[[0.85, 0.9, 0.75, 0.0]]])
    feat = torch.tensor([[[[0.425], [0.45], [0.75], [0.0]]]])
    ids = torch.tensor([[[0, 0, 0, 1]]])
    valid = torch.ones_like(ids, dtype=torch.bool)
    inter, sil, leaf = A.pair_stats(alpha, feat, ids, valid, 0.8, 2)
    assert sil.tolist() == [2] and inter.tolist() == [[2.0, 0.0]]
    assert float(leaf[0, 0]) == pytest.approx(0.4375)
    _, _, leaf_u = A.pair_stats(alpha, feat, ids, valid, 0.8, 2, unpremultiply=True)
    assert float(leaf_u[0, 0]) == pytest.approx(0.5)
    # at the old threshold 0.5 the 0.75 pixel was in
    _, sil_old, _ = A.pair_stats(alpha, feat, ids, valid, 0.5, 2)
    assert sil_old.tolist() == [3]


def test_dropped_masks_are_never_matched():
    """A perfect match with a dropped (high-variance) mask does not count; the next best mask may.

    Masks: 0 (10 px, P = [0.5, 0.5]), 1 (6 px, P = [0.4, 0.5]).
    pair 0: silhouette 10 px = mask 0, feature [0.5, 0.5]: S_0 = 1 x (1 - 0) = 1, S_1 = 0 (no overlap).
    pair 1: silhouette 16 px covering both masks, feature [0.45, 0.5] (L1 distance 0.05 to both):
            S_0 = 10/16 x 0.95 = 0.59375, S_1 = 6/16 x 0.95 = 0.35625.
    """
    inputs = _inputs(mask_features=torch.tensor([[[0.5, 0.5], [0.4, 0.5]]]))
    views = torch.tensor([0, 0])
    inter = torch.tensor([[10.0, 0.0], [10.0, 6.0]])
    sil = torch.tensor([10, 16])
    feat = torch.tensor([[0.5, 0.5], [0.45, 0.5]])
    best, score = A.score_pairs(inputs, views, inter, sil, feat)
    assert best.tolist() == [0, 0]
    torch.testing.assert_close(score, torch.tensor([1.0, 0.59375]))
    inputs.mask_keep = torch.tensor([[False, True]])  # mask 0 dropped by the variance filter
    best, score = A.score_pairs(inputs, views, inter, sil, feat)
    assert best.tolist() == [-1, 1]
    torch.testing.assert_close(score, torch.tensor([0.0, 0.35625]))


@pytest.mark.parametrize("path", ["reference", "fast"])
def test_leaves_with_fewer_than_10_visible_gaussians_are_skipped(path):
    """Leaf 0 has 9 visible Gaussians (of 10): skipped although its mask fits it exactly; leaves 1 and 2
    have 10 visible (leaf 2 of 11): matched to their masks with score 1. With min_visible 9 leaf 0 matches."""
    def run(inputs):
        if path == "reference":
            return R.associate_reference("torch", inputs, progress=False)
        return A.associate_fast("torch", inputs, progress=False)

    res = run(hand_scene())
    assert res.leaf_index.tolist() == [1, 2] and res.mask_index.tolist() == [1, 2]
    torch.testing.assert_close(res.score, torch.ones(2))
    assert res.num_pairs_rendered == 2
    res = run(hand_scene(min_visible=9))
    assert res.leaf_index.tolist() == [0, 1, 2] and res.mask_index.tolist() == [0, 1, 2]


@pytest.mark.parametrize("path", ["reference", "fast"])
def test_root_gate_skips_the_leaves_of_a_root_absent_from_the_view(path):
    """The reference's ``bClusterOccur``: a leaf whose root is absent from a view (the adaptive k2's per-view test)
    is neither rendered nor matched there. In the hand-made scene (min_visible 9: all three leaves match) leaves
    1 and 2 belong to root 1, absent from the view: only leaf 0 is rendered and matched; without the gate, all."""
    run = R.associate_reference if path == "reference" else A.associate_fast
    inputs = hand_scene(min_visible=9)
    inputs.leaf_roots = torch.tensor([0, 1, 1])
    inputs.root_occurs = torch.tensor([[True, False]])
    res = run("torch", inputs, progress=False)
    assert res.leaf_index.tolist() == [0] and res.pair_leaf.tolist() == [0] and res.num_pairs_rendered == 1
    inputs.root_occurs = None
    assert run("torch", inputs, progress=False).leaf_index.tolist() == [0, 1, 2]


def test_root_gate_removes_only_the_closed_pairs_in_both_paths():
    """On the cluttered scene (6 leaves in 3 roots, 3 views) with a random gate, both paths give the ungated
    association with the closed (leaf, view) pairs taken out, nothing else changed."""
    inputs = cluttered_scene("iou")
    free = R.associate_reference("torch", inputs, progress=False)
    inputs.leaf_roots = torch.tensor([0, 1, 2, 0, 1, 2])
    inputs.root_occurs = torch.tensor([[True, False, True], [False, True, True], [True, True, False]])
    open_pair = inputs.root_occurs[free.view_index, inputs.leaf_roots[free.leaf_index]]
    assert 0 < int(open_pair.sum()) < open_pair.numel()
    for res in (R.associate_reference("torch", inputs, progress=False), A.associate_fast("torch", inputs, progress=False)):
        assert res.leaf_index.tolist() == free.leaf_index[open_pair].tolist()
        assert res.view_index.tolist() == free.view_index[open_pair].tolist()
        assert res.mask_index.tolist() == free.mask_index[open_pair].tolist()
        torch.testing.assert_close(res.score, free.score[open_pair])


def test_root_gate_reads_the_models_root_occurrence():
    """build_inputs' gate: the model's roots per view and each leaf's root; none when association_root_gate is off,
    when the model has no per-view roots (adaptive k2 off or by the earlier rule), or when their shape does not fit
    the binding's views and roots."""
    from types import SimpleNamespace

    book = SimpleNamespace(num_roots=2, leaf_to_coarse=torch.tensor([0, 0, 1]))
    occurs = torch.tensor([[True, False], [True, True], [False, True]])
    model = SimpleNamespace(codebook=book, root_occurs=occurs, device=torch.device("cpu"),
                            config=SimpleNamespace(association_root_gate=True))
    roots, got = A.root_gate(model, 3)
    assert roots.tolist() == [0, 0, 1] and torch.equal(got, occurs)
    assert A.root_gate(model, 4) == (None, None)  # another number of views
    model.config.association_root_gate = False
    assert A.root_gate(model, 3) == (None, None)
    model.config.association_root_gate, model.root_occurs = True, None
    assert A.root_gate(model, 3) == (None, None)


@pytest.mark.parametrize("path", ["reference", "fast"])
def test_near_plane_culls_in_both_paths(path):
    """Visibility and the leaf renders use the inputs' near plane (the model's 0.2 source units x the dataparser
    scale): the hand-made leaves lie at depth 2, so a near plane at 2.1 leaves no visible Gaussian and nothing is
    rendered, one at 1.9 changes nothing."""
    run = R.associate_reference if path == "reference" else A.associate_fast
    inputs = hand_scene()
    assert inputs.near_plane == 0.2
    inputs.near_plane = 1.9
    assert run("torch", inputs, progress=False).leaf_index.tolist() == [1, 2]
    inputs.near_plane = 2.1
    res = run("torch", inputs, progress=False)
    assert res.leaf_index.numel() == 0 and res.num_pairs_rendered == 0


def _occluded_scene() -> A.AssociationInputs:
    """A 32 x 32 view from the origin along +z and two leaves of 10 stacked Gaussians each, features 0:
    leaf 0 at depth 2 (opaque, the object), leaf 1 smaller at depth 3, straight behind it (hidden). One
    mask, the object's: leaf 0's silhouette. Rendered alone, leaf 1's silhouette lies inside the mask."""
    means = torch.cat([torch.tensor([0.0, 0.0, 2.0]).repeat(10, 1), torch.tensor([0.0, 0.0, 3.0]).repeat(10, 1)])
    scales = torch.cat([torch.full((10, 3), 0.1), torch.full((10, 3), 0.05)])
    N = means.shape[0]
    K = torch.tensor([[[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]])
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=scales,
        opacities=torch.full((N,), 0.9), leaf_ids=torch.tensor([0] * 10 + [1] * 10), leaf_features=torch.zeros(N, 2),
        viewmats=torch.eye(4)[None], Ks=K, sizes=torch.tensor([[32, 32]]),
        mask_maps=torch.full((1, 32, 32), -1, dtype=torch.long), mask_areas=torch.zeros(1, 1, dtype=torch.long),
        mask_features=torch.zeros(1, 1, 2), num_leaves=2, silhouette_threshold=0.8, score_threshold=0.2)
    front, _ = R.render_leaf_reference("torch", inputs, 0, 0)
    behind, _ = R.render_leaf_reference("torch", inputs, 1, 0)
    inputs.mask_maps[0][front > 0.8] = 0
    inputs.mask_areas = torch.bincount(inputs.mask_maps[0][inputs.mask_maps[0] >= 0], minlength=1)[None]
    assert int((behind > 0.8).sum()) > 0 and bool((inputs.mask_maps[0][behind > 0.8] == 0).all())
    return inputs


@pytest.mark.parametrize("path", ["reference", "fast"])
def test_visible_coverage_does_not_bind_a_hidden_leaf(path):
    """coverage binds the hidden leaf 1 to the object's mask (its alone-render lies inside it); visible_coverage
    counts only the pixels where the leaf is visible in the full scene, so leaf 1 (none) stays unmatched and
    the visible leaf 0 still matches with score 1."""
    def run(overlap):
        inputs = _occluded_scene()
        inputs.overlap = overlap
        if path == "reference":
            return R.associate_reference("torch", inputs, progress=False)
        return A.associate_fast("torch", inputs, progress=False)

    res = run("coverage")
    assert res.leaf_index.tolist() == [0, 1] and res.mask_index.tolist() == [0, 0]
    torch.testing.assert_close(res.score, torch.ones(2))
    res = run("visible_coverage")
    assert res.leaf_index.tolist() == [0] and res.mask_index.tolist() == [0]
    torch.testing.assert_close(res.score, torch.ones(1))
    assert res.pair_leaf.tolist() == [0, 1] and float(res.pair_best_score[1]) <= 0  # rendered, nothing visible
    assert res.overlap == "visible_coverage"


@pytest.mark.parametrize("overlap", ["iou", "coverage", "visible_coverage"])
def test_fast_path_matches_reference_on_a_cluttered_random_scene(overlap):
    """On the cluttered random scene both paths give the same matches and scores."""
    inputs = cluttered_scene(overlap)
    ref = R.associate_reference("torch", inputs, progress=False)
    fast = A.associate_fast("torch", inputs, views_per_group=2, batch_pixels=1 << 11, progress=False)
    assert ref.leaf_index.numel() >= 5
    assert torch.equal(fast.leaf_index, ref.leaf_index) and torch.equal(fast.view_index, ref.view_index)
    assert torch.equal(fast.mask_index, ref.mask_index)
    torch.testing.assert_close(fast.score, ref.score, atol=1e-4, rtol=0)
    assert torch.equal(fast.pair_silhouette, ref.pair_silhouette)
    torch.testing.assert_close(fast.pair_best_score, ref.pair_best_score, atol=1e-4, rtol=0)


def test_scene_depth_and_visible_pixels():
    """The full scene's expected depth is the front leaf's where it is opaque; the hidden leaf's pixels are
    not visible, the front leaf's are, and a 5% tolerance keeps a leaf just behind the surface visible."""
    inputs = _occluded_scene()
    depth = A.scene_depth("torch", inputs, 0)
    assert abs(float(depth[16, 16]) - 2.0) < 0.05
    colors = torch.cat([inputs.leaf_features, A.camera_depths(inputs, 0)[:, None]], 1)
    for leaf, seen in ((0, True), (1, False)):
        alpha, render = R.render_leaf_reference("torch", inputs, leaf, 0, colors=colors)
        vis = A.visible_pixels(alpha, render[..., 2], depth, 0.05)
        assert bool(vis[16, 16]) is seen
    one = torch.ones(1)
    assert bool(A.visible_pixels(one, one * 2.08, one * 2.0, 0.05))
    assert not bool(A.visible_pixels(one, one * 2.12, one * 2.0, 0.05))


def test_visible_coverage_needs_the_visible_area():
    base = dict(mask_areas=torch.tensor([[10]]), mask_features=torch.zeros(1, 1, 2))
    with pytest.raises(ValueError, match="visible_area"):
        A.score_pairs(_inputs(overlap="visible_coverage", **base), torch.tensor([0]), torch.tensor([[5.0]]),
                      torch.tensor([10]), torch.zeros(1, 2))


def test_build_inputs_reads_the_continuous_features_and_their_final_render(trained_pipeline):
    """Leaves are rendered with the continuous features (normalize(f) + 1) / 2, not the codebook centres; P^j
    and the variance filter come from the end-of-training render of the same features."""
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    inputs = A.build_inputs(model, dm, progress=False)
    cont = model.rendered_instance_features().detach()
    torch.testing.assert_close(inputs.leaf_features, cont)
    assert not torch.allclose(inputs.leaf_features, model.codebook.leaf_centers[model.codebook.leaf_ids])
    assert inputs.mask_maps.shape[1:] == tuple(dm.train_mask_maps[0].shape)  # full resolution
    v = 3
    cam = dm.train_dataset.cameras[v : v + 1].to(model.device)
    was = model.training
    model.eval()
    try:
        f = model.render(cam, {"p": cont}, rgb=False)["p"]
    finally:
        model.train(was)
    M = inputs.mask_areas.shape[1]
    means, var, counts = MS.mask_feature_statistics(f, inputs.mask_maps[v], M)
    torch.testing.assert_close(inputs.mask_features[v], means)
    assert torch.equal(inputs.mask_areas[v], counts)
    assert torch.equal(inputs.mask_keep[v], MS.keep_masks(var, counts, 0.006))
    assert inputs.min_visible == 10 and inputs.silhouette_threshold == 0.8
