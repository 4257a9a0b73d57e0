"""Tests of oig_nerfstudio.model.adaptive_k2: the reference's per-root mask count (``train.py``
``construct_pseudo_ins_feat(mode="leaf")``), worked out by hand from its rules."""

import pytest
import torch

from oig_nerfstudio.model.adaptive_k2 import MAX_MASKS, masks_in_root, reference_k2_per_root


def test_masks_in_root_by_hand():
    """A 2x4 view, C = 1, the root rendered alone:

        mask map      0     0     1     1          alpha   0.95 0.95 0.95 0.5
                      2     2     2     3                  0.95 0.5  0.5  0.95
        render        0.4   0.4   0.9   -                  (silhouette: alpha > 0.9, 5 pixels)
                      0.2   -     -     0.1
        table (pseudo features) 0.45, 0.1, 0.6, 0; mask 3 dropped by the variance filter.

    Cover |B_j ∩ S| / |B_j|: mask 0 1.0, mask 1 0.5, mask 2 1/3 (> 0.2; its IoU 1/7 would not be), mask 3 (dropped).
    Root mean over B_j ∩ S: 0.4, 0.9, 0.2. Mask 0: L1 0.05 kept; mask 1: L1 0.8 < 0.9 but L2 0.8 >= 0.5: not;
    mask 2: 0.4 / 0.4 kept. Count 2."""
    mask = torch.tensor([[0, 0, 1, 1], [2, 2, 2, 3]])
    alpha = torch.tensor([[0.95, 0.95, 0.95, 0.5], [0.95, 0.5, 0.5, 0.95]])
    render = torch.tensor([[0.4, 0.4, 0.9, 0.3], [0.2, 0.1, 0.1, 0.1]]).unsqueeze(-1)
    table = torch.tensor([[0.45], [0.1], [0.6], [0.0]])
    keep = torch.tensor([True, True, True, False])
    assert masks_in_root(alpha, render, mask, table, keep) == 2
    # the dropped mask 3 (fully covered, its feature matching) would count if kept
    table3 = table.clone()
    table3[3] = 0.1
    assert masks_in_root(alpha, render, mask, table3, torch.ones(4, dtype=torch.bool)) == 3
    # below the silhouette threshold nothing is covered
    assert masks_in_root(alpha * 0.9, render, mask, table, keep) == 0


def test_more_than_ten_masks_count_as_ten():
    mask = torch.arange(12).reshape(1, 12)
    alpha = torch.ones(1, 12)
    render = torch.full((1, 12, 1), 0.5)
    table = torch.full((12, 1), 0.5)
    assert masks_in_root(alpha, render, mask, table, torch.ones(12, dtype=torch.bool)) == MAX_MASKS == 10
    assert masks_in_root(alpha[:, :7], render[:, :7], mask[:, :7], table[:7], torch.ones(7, dtype=torch.bool)) == 7


def test_leaf_slots_are_count_plus_one_capped_at_k2():
    """iClusterSubNum starts at 1 (a root never seen keeps 1), then min(count + 1, k2)."""
    assert reference_k2_per_root(torch.tensor([1, 2, 9, 10]), k2=10).tolist() == [2, 3, 10, 10]
    assert reference_k2_per_root(torch.tensor([1, 4]), k2=5).tolist() == [2, 5]
    with pytest.raises(ValueError, match="k2"):
        reference_k2_per_root(torch.tensor([1]), k2=0)


def _root_scene():
    """SYNTHETIC: a model of five roots of small Gaussians (blobs in front of three 64x48 cameras) plus faint
    large Gaussians the rule never renders (scales above 0.5); root 3 is outside the third camera's image, and
    root 4 has fewer than 100 Gaussians, so it is never rendered. Each rendered root gets three masks per view:
    its silhouette (alpha > 0.9 alone) split into a left and a right half, and the ring around it (alpha in
    0.3-0.9: covered by no silhouette, so never counted). The pseudo-GT tables are each mask's mean feature in
    the full render, except the right half's of root 1 (moved 0.6 in one channel: L1 0.6 passes, L2 0.6 fails)
    and of root 2 (0.16 in every channel: L2 0.39 passes, L1 0.96 fails); root 3's left half is then widened by
    a background box, so that the root covers under 0.2 of it (its table stays the half's). So the counts are
    2 / 1 / 1 / 1 / 1, and roots 0-3 occur wherever they are rendered."""
    from nerfstudio.cameras.cameras import Cameras
    from nerfstudio.data.scene_box import SceneBox

    from oig_nerfstudio.model import openinsgaussian as O
    from oig_nerfstudio.model.codebook import TwoLevelCodebook, pseudo_gt_table

    gen = torch.Generator().manual_seed(0)
    centres = torch.tensor([[-0.45, 0.0, 0.0], [0.0, 0.25, 0.1], [0.4, -0.2, -0.1], [-1.0, 0.35, 0.0], [0.1, -0.4, 0.0]])
    sizes = [220, 160, 180, 200, 60]
    means = torch.cat([c + 0.07 * torch.randn(n, 3, generator=gen) for c, n in zip(centres, sizes)]
                      + [torch.rand(30, 3, generator=gen) - 0.5])
    roots = torch.cat([torch.full((n,), r) for r, n in enumerate(sizes)] + [torch.arange(30) % 5])
    N = means.shape[0]
    cfg = O.OpenInsGaussianModelConfig(rasterizer_backend="torch", num_downscales=0)
    model = cfg.setup(scene_box=SceneBox(aabb=torch.tensor([[-2.0, -1, -1], [2, 1, 1]])), num_train_data=3,
                      seed_points=(means, torch.zeros(N, 3, dtype=torch.uint8)), metadata={})
    p = model.gauss_params
    with torch.no_grad():
        p["means"].copy_(means)
        p["scales"].copy_(torch.log(torch.cat([torch.full((N - 30, 3), 0.03), torch.full((30, 3), 0.7)])))
        p["quats"].copy_(torch.tensor([1.0, 0, 0, 0]).expand(N, 4))
        p["opacities"].copy_(torch.cat([torch.full((N - 30, 1), 2.5), torch.full((30, 1), -3.0)]))
        base = torch.randn(5, model.ins_feat.shape[1], generator=gen)
        model.ins_feat.copy_(base[roots] + 0.05 * torch.randn(N, base.shape[1], generator=gen))
    model.codebook = TwoLevelCodebook(torch.zeros(5, 9), roots, feature_dim=base.shape[1])
    c2w = torch.eye(4)[:3].repeat(3, 1, 1)
    c2w[:, 2, 3] = 2.0
    c2w[:, 0, 3] = torch.tensor([0.0, -0.15, 0.6])
    cams = Cameras(camera_to_worlds=c2w, fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    feat = model.rendered_instance_features().detach()
    C = feat.shape[1]
    shift = {1: torch.eye(C)[0] * 0.6, 2: torch.full((C,), 0.16)}
    maps, tables, keeps = [], [], []
    xs = torch.arange(64)[None].expand(48, 64)
    for v in range(3):
        cam = cams[v : v + 1]
        full = model.render(cam, {"f": feat}, rgb=False)["f"].detach()
        m = torch.full((48, 64), -1)
        right = {}
        for r in range(5):
            alpha = model.render(cam, {"f": feat}, rgb=False, subset=(roots == r) & (torch.arange(N) < N - 30))[
                "accumulation"][..., 0]
            sil = alpha > 0.9
            if not bool(sil.any()):
                continue
            mid = xs[sil].float().median()
            k = int(m.max()) + 1
            m = torch.where(sil & (xs < mid), torch.full_like(m, k), m)
            m = torch.where(sil & (xs >= mid), torch.full_like(m, k + 1), m)
            m = torch.where((alpha > 0.3) & ~sil & (m < 0), torch.full_like(m, k + 2), m)
            right[k + 1] = r
        table, _ = pseudo_gt_table(full, m, int(m.max()) + 1)
        for j, r in right.items():
            if r in shift:
                table[j] = table[j] + shift[r]
            if r == 3:  # root 3's left half (mask j - 1) gets a background box: covered under 0.2, its table kept
                box = (m < 0) & (torch.arange(48)[:, None] >= 40) & (xs >= 30)
                assert int(box.sum()) > 5 * int((m == j - 1).sum())
                m = torch.where(box, torch.full_like(m, j - 1), m)
        maps.append(m)
        tables.append(table)
        keeps.append(torch.ones(table.shape[0], dtype=torch.bool))
    return model, cams, maps, tables, keeps


def test_fast_root_mask_counts_equal_the_per_root_reference():
    from oig_nerfstudio.model.adaptive_k2 import root_mask_counts, root_mask_counts_fast

    model, cams, maps, tables, keeps = _root_scene()
    counts, occurs = root_mask_counts(model, cams, maps, tables, keeps)
    # the scene exercises the rule (see _root_scene): the rings, the shifted halves and root 3's widened half
    # never count, root 3 is absent from the third view, root 4 (60 Gaussians) is never rendered and keeps 1
    assert counts.tolist() == [2, 1, 1, 1, 1]
    assert occurs[:2, 3].all() and not occurs[2, 3] and not occurs[:, 4].any() and occurs[:, :3].all()
    for kw in ({}, {"views_per_group": 2, "batch_pixels": 1}):  # one call per crop, views in two groups
        fast_counts, fast_occurs = root_mask_counts_fast(model, cams, maps, tables, keeps, **kw)
        assert torch.equal(fast_counts, counts) and torch.equal(fast_occurs, occurs)


def test_fast_root_mask_counts_skip_a_view_without_masks_and_still_equal_the_reference():
    """A view whose masks are gone (as ``mask_every`` leaves a view: an empty map, no table rows) counts nothing
    and is not rendered by the fast path; both rules give the same counts and occurrences."""
    from oig_nerfstudio.model.adaptive_k2 import root_mask_counts, root_mask_counts_fast

    model, cams, maps, tables, keeps = _root_scene()
    maps, tables, keeps = list(maps), list(tables), list(keeps)
    maps[1] = torch.full_like(maps[1], -1)
    tables[1], keeps[1] = tables[1][:0], keeps[1][:0]
    counts, occurs = root_mask_counts(model, cams, maps, tables, keeps)
    assert not bool(occurs[1].any()) and bool(occurs[0].any())
    seen = []
    fast_counts, fast_occurs = root_mask_counts_fast(model, cams, maps, tables, keeps, views_per_group=1,
                                                     progress=seen.append)
    assert torch.equal(fast_counts, counts) and torch.equal(fast_occurs, occurs)
    assert len(seen) == len(maps)  # the progress still counts every view


def test_fast_root_mask_counts_refuse_mask_maps_at_another_resolution():
    from oig_nerfstudio.model.adaptive_k2 import root_mask_counts_fast

    model, cams, maps, tables, keeps = _root_scene()
    with pytest.raises(ValueError, match="training resolution"):
        root_mask_counts_fast(model, cams, [m[::2, ::2] for m in maps], tables, keeps)


def test_root_counts_use_the_models_near_plane():
    """Both rules' projections cull at the model's near plane (0.2 source units x the dataparser scale): with it
    beyond every Gaussian no root is rendered in any view, so every count stays 1 and no root occurs."""
    from oig_nerfstudio.model.adaptive_k2 import root_mask_counts, root_mask_counts_fast

    model, cams, maps, tables, keeps = _root_scene()
    model.config.near_plane = 1e3
    for fn in (root_mask_counts, root_mask_counts_fast):
        counts, occurs = fn(model, cams, maps, tables, keeps)
        assert counts.tolist() == [1] * 5 and not bool(occurs.any())
