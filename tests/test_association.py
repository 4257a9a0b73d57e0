"""3D-2D association: the batched fast path against the per-leaf, per-view reference, and against
ground truth, on a trained SYNTHETIC scene (stand-in embeddings; masks are the GT instance masks); the
official code's rules (silhouette alpha > 0.8, premultiplied leaf feature, mask variance filter, leaves
with fewer than 10 visible Gaussians skipped) on small hand-made cases."""

import math

import pytest
import torch

from oig_nerfstudio.model import association as A


@pytest.mark.parametrize("overlap", ["iou", "coverage", "visible_coverage"])
def test_fast_path_matches_reference(trained_pipeline, overlap):
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    inputs = A.build_inputs(model, dm, progress=False)
    inputs.overlap = overlap
    ref = A.associate_reference(model.backend, inputs, progress=False)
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
    inputs = _hand_scene()
    run = A.associate_reference if path == "reference" else A.associate_fast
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
    assert A.LARGE_MASK_RATIO == 0.8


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
    inter, sil, leaf = A._pair_stats(alpha, feat, ids, valid, 0.8, 2)
    assert sil.tolist() == [2] and inter.tolist() == [[2.0, 0.0]]
    assert float(leaf[0, 0]) == pytest.approx(0.4375)
    _, _, leaf_u = A._pair_stats(alpha, feat, ids, valid, 0.8, 2, unpremultiply=True)
    assert float(leaf_u[0, 0]) == pytest.approx(0.5)
    # at the old threshold 0.5 the 0.75 pixel was in
    _, sil_old, _ = A._pair_stats(alpha, feat, ids, valid, 0.5, 2)
    assert sil_old.tolist() == [3]


def test_mask_variance_is_the_channel_mean_and_filters_masks():
    """The reference's mask variance: per channel over the mask's pixels (population), then the MEAN over
    channels; masks above 0.006 are dropped unless larger than 0.8 x the view's largest mask.

    C = 2, a 1 x 12 row:
        mask 0, 2 px: ch0 {0.0, 0.2}, ch1 {0.5, 0.5}: variances 0.01 and 0 -> mean 0.005 <= 0.006: kept
                      (the SUM over channels, 0.01, would have dropped it)
        mask 1, 2 px: ch0 {0.0, 0.2}, ch1 {0.0, 0.2}: 0.01 and 0.01 -> 0.01 > 0.006: dropped
        mask 2, 8 px: ch0 four 0.0 and four 0.4 (variance 0.04), ch1 0.3 -> 0.02 > 0.006, but 8 px is the
                      largest mask (8 > 0.8 x 8 = 6.4): kept
        mask 3, no pixel: never kept
    """
    ch0 = [0.0, 0.2, 0.0, 0.2] + [0.0] * 4 + [0.4] * 4
    ch1 = [0.5, 0.5, 0.0, 0.2] + [0.3] * 8
    feat = torch.tensor([ch0, ch1]).T.reshape(1, 12, 2)
    mask = torch.tensor([[0, 0, 1, 1] + [2] * 8])
    means, var, counts = A.mask_feature_statistics(feat, mask, 4)
    torch.testing.assert_close(means, torch.tensor([[0.1, 0.5], [0.1, 0.1], [0.2, 0.3], [0.0, 0.0]]))
    torch.testing.assert_close(var, torch.tensor([0.005, 0.01, 0.02, 0.0]))
    assert counts.tolist() == [2, 2, 8, 0]
    assert A.keep_masks(var, counts).tolist() == [True, False, True, False]
    # mask 2 is no longer large when a 11-pixel mask exists (8 < 0.8 x 11 = 8.8): dropped too
    assert A.keep_masks(var, torch.tensor([2, 2, 8, 11])).tolist() == [True, False, False, True]
    assert A.keep_masks(var, counts, max_variance=float("inf")).tolist() == [True, True, True, False]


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


def _hand_scene(min_visible: int = A.MIN_VISIBLE) -> A.AssociationInputs:
    """A 32 x 32 view from the origin along +z (OpenCV axes) and three leaves of stacked Gaussians:

    - leaf 0: 10 Gaussians at (-0.25, -0.25, 2), one of them moved behind the camera: 9 visible;
    - leaf 1: 10 Gaussians at (0.25, -0.25, 2): 10 visible;
    - leaf 2: 11 Gaussians at (0, 0.3, 2), one of them behind the camera: 10 visible.

    Each leaf's mask is its own silhouette (alpha > 0.8 of the leaf rendered alone) and features are 0,
    so a leaf that is not skipped matches its mask with IoU 1 and score exactly 1.
    """
    centres = {0: (-0.25, -0.25, 2.0), 1: (0.25, -0.25, 2.0), 2: (0.0, 0.3, 2.0)}
    sizes = {0: 10, 1: 10, 2: 11}
    means, leaf_ids = [], []
    for leaf, n in sizes.items():
        pts = torch.tensor(centres[leaf]).repeat(n, 1)
        if leaf in (0, 2):
            pts[0] = torch.tensor([0.0, 0.0, -2.0])  # behind the camera: radius 0
        means.append(pts)
        leaf_ids += [leaf] * n
    means = torch.cat(means)
    N = means.shape[0]
    K = torch.tensor([[[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]])
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=torch.full((N, 3), 0.05),
        opacities=torch.full((N,), 0.9), leaf_ids=torch.tensor(leaf_ids), leaf_features=torch.zeros(N, 2),
        viewmats=torch.eye(4)[None], Ks=K, sizes=torch.tensor([[32, 32]]),
        mask_maps=torch.full((1, 32, 32), -1, dtype=torch.long), mask_areas=torch.zeros(1, 3, dtype=torch.long),
        mask_features=torch.zeros(1, 3, 2), num_leaves=3, silhouette_threshold=0.8, score_threshold=0.2,
        min_visible=min_visible)
    for leaf in range(3):
        alpha, _ = A.render_leaf_reference("torch", inputs, leaf, 0)
        assert int((inputs.mask_maps[0][alpha > 0.8] >= 0).sum()) == 0  # silhouettes do not overlap
        inputs.mask_maps[0][alpha > 0.8] = leaf
    inputs.mask_areas = torch.bincount(inputs.mask_maps[0][inputs.mask_maps[0] >= 0], minlength=3)[None]
    assert bool((inputs.mask_areas > 0).all())
    return inputs


@pytest.mark.parametrize("path", ["reference", "fast"])
def test_leaves_with_fewer_than_10_visible_gaussians_are_skipped(path):
    """Leaf 0 has 9 visible Gaussians (of 10): skipped although its mask fits it exactly; leaves 1 and 2
    have 10 visible (leaf 2 of 11): matched to their masks with score 1. With min_visible 9 leaf 0 matches."""
    def run(inputs):
        if path == "reference":
            return A.associate_reference("torch", inputs, progress=False)
        return A.associate_fast("torch", inputs, progress=False)

    res = run(_hand_scene())
    assert res.leaf_index.tolist() == [1, 2] and res.mask_index.tolist() == [1, 2]
    torch.testing.assert_close(res.score, torch.ones(2))
    assert res.num_pairs_rendered == 2
    res = run(_hand_scene(min_visible=9))
    assert res.leaf_index.tolist() == [0, 1, 2] and res.mask_index.tolist() == [0, 1, 2]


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
    front, _ = A.render_leaf_reference("torch", inputs, 0, 0)
    behind, _ = A.render_leaf_reference("torch", inputs, 1, 0)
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
            return A.associate_reference("torch", inputs, progress=False)
        return A.associate_fast("torch", inputs, progress=False)

    res = run("coverage")
    assert res.leaf_index.tolist() == [0, 1] and res.mask_index.tolist() == [0, 0]
    torch.testing.assert_close(res.score, torch.ones(2))
    res = run("visible_coverage")
    assert res.leaf_index.tolist() == [0] and res.mask_index.tolist() == [0]
    torch.testing.assert_close(res.score, torch.ones(1))
    assert res.pair_leaf.tolist() == [0, 1] and float(res.pair_best_score[1]) <= 0  # rendered, nothing visible
    assert res.overlap == "visible_coverage"


def _cluttered_scene(overlap: str) -> A.AssociationInputs:
    """Random Gaussians in 6 leaves at depths 1.5-4 (so leaves occlude each other), 3 views of 32 x 24 and
    masks from the full scene's most opaque leaf per pixel."""
    g = torch.Generator().manual_seed(0)
    N, L, V, W, H = 120, 6, 3, 32, 24
    leaf_ids = torch.arange(N) % L
    leaf_colour = torch.rand(L, 2, generator=g) * 0.2
    centres = torch.rand(L, 3, generator=g) * torch.tensor([1.2, 1.0, 2.5]) + torch.tensor([-0.6, -0.5, 1.5])
    means = centres[leaf_ids] + 0.15 * torch.randn(N, 3, generator=g)
    viewmats = torch.eye(4).repeat(V, 1, 1)
    viewmats[:, 0, 3] = torch.tensor([0.0, 0.15, -0.15])
    K = torch.tensor([[27.0, 0.0, 16.0], [0.0, 27.0, 12.0], [0.0, 0.0, 1.0]]).repeat(V, 1, 1)
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1),
        scales=0.03 + 0.05 * torch.rand(N, 3, generator=g), opacities=0.5 + 0.5 * torch.rand(N, generator=g),
        leaf_ids=leaf_ids, leaf_features=leaf_colour[leaf_ids],
        viewmats=viewmats, Ks=K, sizes=torch.tensor([[W, H]] * V),
        mask_maps=torch.full((V, H, W), -1, dtype=torch.long), mask_areas=torch.zeros(V, L, dtype=torch.long),
        mask_features=torch.zeros(V, L, 2), num_leaves=L, silhouette_threshold=0.8, score_threshold=0.2,
        min_visible=5, overlap=overlap)
    for v in range(V):  # mask j: the pixels where leaf j is the nearest leaf with alpha > 0.5 (alone)
        best = torch.full((H, W), float("inf"))
        colors = torch.cat([inputs.leaf_features, A.camera_depths(inputs, v)[:, None]], 1)
        for leaf in range(L):
            alpha, render = A.render_leaf_reference("torch", inputs, leaf, v, colors=colors)
            depth = render[..., 2] / alpha.clamp_min(1e-12)
            take = (alpha > 0.5) & (depth < best)
            best = torch.where(take, depth, best)
            inputs.mask_maps[v][take] = leaf
        inputs.mask_areas[v] = torch.bincount(inputs.mask_maps[v][inputs.mask_maps[v] >= 0], minlength=L)
        inputs.mask_features[v] = leaf_colour
    return inputs


@pytest.mark.parametrize("overlap", ["iou", "coverage", "visible_coverage"])
def test_fast_path_matches_reference_on_a_cluttered_random_scene(overlap):
    """On the cluttered random scene both paths give the same matches and scores."""
    inputs = _cluttered_scene(overlap)
    ref = A.associate_reference("torch", inputs, progress=False)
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
        alpha, render = A.render_leaf_reference("torch", inputs, leaf, 0, colors=colors)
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


def test_visible_gaussians_is_radius_above_zero():
    inputs = _hand_scene()
    visible = A.visible_gaussians("torch", inputs, 0)
    per_leaf = torch.bincount(inputs.leaf_ids[visible], minlength=3)
    assert per_leaf.tolist() == [9, 10, 10]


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
    means, var, counts = A.mask_feature_statistics(f, inputs.mask_maps[v], M)
    torch.testing.assert_close(inputs.mask_features[v], means)
    assert torch.equal(inputs.mask_areas[v], counts)
    assert torch.equal(inputs.mask_keep[v], A.keep_masks(var, counts, 0.006))
    assert inputs.min_visible == 10 and inputs.silhouette_threshold == 0.8


@pytest.mark.parametrize("radius", [0, 1])
def test_mask_votes_match_their_reference_on_a_cluttered_random_scene(radius):
    """The per-Gaussian mask votes (vectorised per view) equal the one-Gaussian-at-a-time reference."""
    inputs = _cluttered_scene("coverage")
    res = A.associate_fast("torch", inputs, progress=False)
    fast = A.gaussian_mask_votes("torch", inputs, res, radius=radius, progress=False)
    ref = A.gaussian_mask_votes_reference("torch", inputs, res, radius=radius)
    assert fast.shape == (inputs.means.shape[0], 2) and fast.dtype == torch.int32
    assert int(fast[:, 0].sum()) > 50 and 0 < int(fast[:, 1].sum()) < int(fast[:, 0].sum())
    assert torch.equal(fast, ref)
    assert bool((fast[:, 1] <= fast[:, 0]).all())


def test_mask_votes_flag_a_gaussian_outside_its_leafs_mask():
    """Leaf 0 is an object (10 stacked Gaussians) plus one Gaussian of the floor beside it; the one mask is the
    object's silhouette. Leaf 0 matches it; the object's Gaussians are visible and inside it, the floor one is
    visible and outside, and the hidden leaf 1 (matched by coverage) is behind the object: seen nowhere. The
    mask-consistent selection of leaf 0 keeps the object's Gaussians only."""
    from oig_nerfstudio.query.field import mask_consistent

    means = torch.cat([torch.tensor([0.0, 0.0, 2.0]).repeat(10, 1), torch.tensor([[0.35, 0.3, 2.0]]),
                       torch.tensor([0.0, 0.0, 3.0]).repeat(10, 1)])
    scales = torch.cat([torch.full((10, 3), 0.1), torch.full((1, 3), 0.02), torch.full((10, 3), 0.05)])
    N = means.shape[0]
    leaf_ids = torch.tensor([0] * 11 + [1] * 10)
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=scales,
        opacities=torch.full((N,), 0.9), leaf_ids=leaf_ids, leaf_features=torch.zeros(N, 2),
        viewmats=torch.eye(4)[None], Ks=torch.tensor([[[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]]),
        sizes=torch.tensor([[32, 32]]), mask_maps=torch.full((1, 32, 32), -1, dtype=torch.long),
        mask_areas=torch.zeros(1, 1, dtype=torch.long), mask_features=torch.zeros(1, 1, 2), num_leaves=2,
        silhouette_threshold=0.8, score_threshold=0.2, min_visible=5, overlap="coverage")
    obj = torch.zeros(N, dtype=torch.bool)
    obj[:10] = True
    alpha, _ = A.render_leaf_reference("torch", inputs, 0, 0, subset=obj)
    inputs.mask_maps[0][alpha > 0.8] = 0
    inputs.mask_areas = torch.bincount(inputs.mask_maps[0][inputs.mask_maps[0] >= 0], minlength=1)[None]
    res = A.associate_reference("torch", inputs, progress=False)
    assert res.leaf_index.tolist() == [0, 1] and res.mask_index.tolist() == [0, 0]
    votes = A.gaussian_mask_votes("torch", inputs, res, progress=False)
    assert votes[:10].tolist() == [[1, 1]] * 10
    assert votes[10].tolist() == [1, 0]
    assert votes[11:].tolist() == [[0, 0]] * 10
    assert torch.equal(votes, A.gaussian_mask_votes_reference("torch", inputs, res))
    leaf0 = leaf_ids == 0
    kept = mask_consistent(leaf0, votes, 0.5, min_views=1)
    assert torch.equal(kept, obj)
    assert torch.equal(mask_consistent(leaf0, votes, 0.5, min_views=2), leaf0)  # seen once: too little evidence
    assert torch.equal(mask_consistent(leaf0, votes, None), leaf0)
    assert torch.equal(mask_consistent(leaf0, None, 0.5), leaf0)
    with pytest.raises(ValueError, match="rebind"):
        mask_consistent(leaf0, votes[:5], 0.5)


def _bled_leaf_inputs():
    """SYNTHETIC: leaf 0 is an object (10 stacked Gaussians at the centre) plus a ring of 24 floor Gaussians
    around it at the same depth, which took the object's features; three views a little apart; each view's one
    mask is the object's silhouette alone. The ring makes the leaf's silhouette several times the mask, so
    its coverage stays under the threshold in every view."""
    angles = torch.arange(24) * (2 * math.pi / 24)
    ring = torch.stack([0.4 * torch.cos(angles), 0.4 * torch.sin(angles), torch.full((24,), 2.0)], 1)
    means = torch.cat([torch.tensor([0.0, 0.0, 2.0]).repeat(10, 1), ring])
    scales = torch.cat([torch.full((10, 3), 0.08), torch.full((24, 3), 0.08)])
    N = means.shape[0]
    viewmats = torch.eye(4).repeat(3, 1, 1)
    viewmats[:, 0, 3] = torch.tensor([0.0, 0.05, -0.05])
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(N, 1), scales=scales,
        opacities=torch.full((N,), 0.9), leaf_ids=torch.zeros(N, dtype=torch.long), leaf_features=torch.zeros(N, 2),
        viewmats=viewmats, Ks=torch.tensor([[32.0, 0.0, 16.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]]).repeat(3, 1, 1),
        sizes=torch.tensor([[32, 32]] * 3), mask_maps=torch.full((3, 32, 32), -1, dtype=torch.long),
        mask_areas=torch.zeros(3, 1, dtype=torch.long), mask_features=torch.zeros(3, 1, 2), num_leaves=1,
        silhouette_threshold=0.8, score_threshold=0.2, min_visible=5, overlap="coverage")
    obj = torch.arange(N) < 10
    for v in range(3):
        alpha, _ = A.render_leaf_reference("torch", inputs, 0, v, subset=obj)
        inputs.mask_maps[v][alpha > 0.8] = 0
    inputs.mask_areas = (inputs.mask_maps == 0).flatten(1).sum(1, keepdim=True)
    return inputs, obj


def test_core_rescue_binds_a_leaf_that_floor_gaussians_keep_under_the_threshold():
    """The bled leaf is matched nowhere (below the threshold in all three views); its core, the Gaussians inside
    its best mask in at least half of the views that see them, is the object, which matches the mask in every
    view: the leaf gets those matches, and its mask votes then leave the ring out of a mask-consistent
    selection. With a share above 1 no core exists and nothing is added."""
    from oig_nerfstudio.query.field import mask_consistent

    inputs, obj = _bled_leaf_inputs()
    base = A.associate_reference("torch", inputs, progress=False)
    assert base.leaf_index.numel() == 0
    assert A.leaf_outcomes(base, torch.tensor([34]), 2) == ["below_threshold"]
    assert float(base.pair_best_score.max()) < 0.2
    got, info = A.rescue_cores("torch", inputs, base, min_views=2)
    assert info == {"leaves_tried": 1, "leaves_rescued": 1}
    assert got.leaf_index.tolist() == [0, 0, 0] and got.view_index.tolist() == [0, 1, 2]
    assert got.mask_index.tolist() == [0, 0, 0] and bool((got.score > 0.8).all())
    assert A.leaf_outcomes(got, torch.tensor([34]), 2) == ["bound"]
    votes = A.gaussian_mask_votes("torch", inputs, got, progress=False)
    assert torch.equal(mask_consistent(torch.ones(34, dtype=torch.bool), votes, 0.3), obj)
    none, info = A.rescue_cores("torch", inputs, base, min_views=2, share=1.01)
    assert none.leaf_index.numel() == 0 and info == {"leaves_tried": 1, "leaves_rescued": 0}
    inputs.overlap = "visible_coverage"
    with pytest.raises(ValueError, match="visible_coverage"):
        A.rescue_cores("torch", inputs, base, min_views=2)
