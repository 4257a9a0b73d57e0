"""Tests of oig_nerfstudio.model.openinsgaussian on a small model built without data: the render's scale
factor, and the RGB stage's rules from the official code (docs/fidelity.md rows 7.x). The codebook stages'
rules are in test_codebook_stages.py, the per-scene presets in test_openinsgaussian_config.py."""

import torch

from oig_test_helpers import camera, make_model


def test_render_scale_factor_shrinks_every_gaussian():
    """scale_factor 0.5 renders what log-scales lowered by log 2 render."""
    m = make_model()
    feat = {"f": torch.ones(m.num_points, 1)}
    with torch.no_grad():
        half = m.render(camera(), feat, rgb=False, scale_factor=0.5)["accumulation"]
        full = m.render(camera(), feat, rgb=False)["accumulation"]
        m.gauss_params["scales"] -= torch.log(torch.tensor(2.0))
        smaller = m.render(camera(), feat, rgb=False)["accumulation"]
    torch.testing.assert_close(half, smaller)
    assert not torch.allclose(half, full)


# ---- RGB stage (7) -----------------------------------------------------------------------------------------


def test_densification_stops_at_15000():
    m = make_model()
    assert m.config.stop_split_at == 15000 and m.strategy.refine_stop_iter == 15000


def test_rgb_background_is_black_as_the_reference():
    m = make_model()
    assert m.config.background_color == "black"
    torch.testing.assert_close(m._get_background_color(), torch.zeros(3))
    assert make_model(background_color="random").config.background_color == "random"


# ---- the training step's host work (what is computed once, what only at logged steps) ----------------------


def test_a_training_views_matrices_are_computed_once_and_equal_a_fresh_computation():
    m = make_model(num_downscales=0)
    m.train()
    cam = camera()
    first = m._view(cam)
    assert m._view(cam) is first  # kept
    m._view_cache.clear()
    again = m._view(cam)
    torch.testing.assert_close(again[0], first[0])
    torch.testing.assert_close(again[1], first[1])
    assert again[2:] == first[2:] == (16, 16)
    m.eval()
    assert m._view(cam) is not first  # eval cameras (viewer, ns-eval) are computed each time


def test_a_rescaled_training_view_leaves_the_camera_as_it_was():
    """The coarse-to-fine warm-up renders at 1/4 and 1/2: the camera the datamanager hands out again must keep
    its size (nerfstudio's rescale-and-restore would turn 15 pixels into 12)."""
    from nerfstudio.cameras.cameras import Cameras

    m = make_model(num_downscales=2, resolution_schedule=100)
    m.train()
    m.step = 0
    cam = Cameras(camera_to_worlds=torch.eye(4)[:3][None], fx=20.0, fy=20.0, cx=7.5, cy=7.5, width=15, height=15)
    cam.metadata = {"cam_idx": 1}
    _, K, W, H = m._view(cam)
    assert (W, H) == (3, 3) and float(K[0, 0, 0]) == 5.0
    assert int(cam.width.item()) == 15 and int(cam.height.item()) == 15 and float(cam.fx.item()) == 20.0
    m.step = 250
    assert m._view(cam)[2:] == (15, 15)


def test_rgb_loss_is_splatfactos_without_its_host_copy():
    from nerfstudio.models.splatfacto import SplatfactoModel

    for background in ("black", "white", "random"):
        m = make_model(background_color=background)
        m.train()
        out = m.get_outputs(camera())
        batch = {"image": torch.rand(16, 16, 3)}
        ours = m.get_loss_dict(out, batch)
        ref = SplatfactoModel.get_loss_dict(m, out, batch)
        assert ours.keys() == ref.keys()
        for k in ref:
            torch.testing.assert_close(ours[k], ref[k])


def test_training_psnr_is_computed_only_at_the_steps_the_trainer_logs():
    m = make_model()
    m.train()
    out = m.get_outputs(camera())
    batch = {"image": torch.rand(16, 16, 3)}
    assert "psnr" in m.get_metrics_dict(out, batch)  # no trainer: every step
    m.metrics_every = 10
    for step, logged in ((0, True), (7, False), (20, True)):
        m.step = step
        assert ("psnr" in m.get_metrics_dict(out, batch)) is logged
        assert m.get_metrics_dict(out, batch)["gaussian_count"] == m.num_points


def test_a_subset_given_as_indices_renders_as_the_same_subset_given_as_a_mask():
    m = make_model(num_downscales=0)
    sel = torch.zeros(m.num_points, dtype=torch.bool)
    sel[::3] = True
    feat = {"f": torch.rand(m.num_points, 2)}
    with torch.no_grad():
        by_mask = m.render(camera(), feat, subset=sel)
        by_index = m.render(camera(), feat, subset=sel.nonzero().squeeze(1))
    for key in ("rgb", "accumulation", "f"):
        torch.testing.assert_close(by_index[key], by_mask[key], rtol=0, atol=0)


def test_near_plane_is_0_2_source_units_in_every_render():
    """The reference rasterizer draws nothing nearer than 0.2 (its scene's, i.e. the source, units): here
    ``near_plane`` x the dataparser scale in scene units, for the renders and the frozen-geometry cache alike.
    Every Gaussian sits 0.15 scene units in front of the camera: culled at scale 1 (near plane 0.2), drawn at
    scale 0.5 (0.1 scene units) or with near_plane 0.1."""
    feat = {"f": torch.ones(40, 1)}
    for metadata, config, drawn in (({}, {}, False), ({"dataparser_scale": 0.5}, {}, True),
                                    ({}, {"near_plane": 0.1}, True)):
        m = make_model(metadata, **config)
        with torch.no_grad():
            m.gauss_params["means"][:] = torch.tensor([0.0, 0.0, 1.85]) + 0.01 * m.gauss_params["means"]
            m.gauss_params["scales"][:] = -6.0
        assert m.scene_near_plane() == (0.1 if drawn else 0.2)
        with torch.no_grad():
            alpha = m.render(camera(), feat, rgb=False)["accumulation"]
            frozen = m.render_frozen(camera(), feat)["accumulation"]
        assert bool((alpha.max() > 0.5) == drawn), (metadata, config)
        torch.testing.assert_close(frozen, alpha)


def test_a_training_views_mask_layout_is_made_once_and_remade_for_new_masks():
    m = make_model(num_downscales=0)
    m.train()
    masks = torch.randint(-1, 4, (16, 16), dtype=torch.int16)
    batch = {"image_idx": 1, "ins_mask": masks}
    first = m._mask_layout(batch, masks.long())
    assert m._mask_layout(batch, masks.long()) is first
    new = masks.clone()
    assert m._mask_layout({"image_idx": 1, "ins_mask": new}, new.long()) is not first
    # with the datamanager's generation, a fresh device copy of the same masks (images cached on the host) keeps it
    kept = m._mask_layout({"image_idx": 2, "ins_mask": masks.clone(), "ins_mask_generation": 1}, masks.long())
    assert m._mask_layout({"image_idx": 2, "ins_mask": masks.clone(), "ins_mask_generation": 1}, masks.long()) is kept
    assert m._mask_layout({"image_idx": 2, "ins_mask": masks.clone(), "ins_mask_generation": 2}, masks.long()) is not kept
    m.eval()
    assert m._mask_layout(batch, masks.long()) is None


def test_the_frozen_geometry_cache_is_released_where_no_stage_renders_over_it():
    """The default fine stage projects each root's Gaussians alone and empties the cache at its start (its memory
    goes back); one that renders its root over the cached views (``fine_root_over_cache``) keeps it, as a fine stage
    that renders every Gaussian does."""
    from types import SimpleNamespace

    no_optimisers = SimpleNamespace(optimizers={}, schedulers={})
    assert make_model().config.fine_root_over_cache is False
    for fine_root_every, over_cache, kept in ((1000, True, True), (1000, False, False), (0, False, True)):
        m = make_model(num_downscales=0, fine_root_every=fine_root_every, fine_root_over_cache=over_cache)
        m.train()
        m.step_cb(no_optimisers, m.schedule.start_of("instance"))
        with torch.no_grad():
            m.render_frozen(camera(), {"f": torch.rand(m.num_points, 3)})
        assert len(m.frozen_cache.views) == 1
        m.step_cb(no_optimisers, m.schedule.start_of("coarse"))
        assert len(m.frozen_cache.views) == 1 and m.stage_uses_frozen_geometry("coarse")
        m.step_cb(no_optimisers, m.schedule.start_of("fine"))
        assert (len(m.frozen_cache.views) == 1) == kept and m.stage_uses_frozen_geometry("fine") == kept
        # the fine stage's own renders (its pseudo ground truth, its training views) fill the cache only where kept
        assert m._uses_frozen_geometry(camera()) == kept
        m.build_pseudo_gt(lambda: (camera(), [torch.zeros(16, 16, dtype=torch.long)]), "fine")
        assert (len(m.frozen_cache.views) == 1) == kept and len(m.pseudo_gt_tables) == 1
        assert not m.stage_uses_frozen_geometry("rgb") and not m.stage_uses_frozen_geometry("done")


def test_each_stage_records_how_often_the_frozen_geometry_cache_served_its_steps():
    """``stage_stats`` of a stage that renders over the cache: the steps served from it, the steps that built their
    view, the views and GB held; the counts restart with every stage."""
    from types import SimpleNamespace

    no_optimisers = SimpleNamespace(optimizers={}, schedulers={})
    m = make_model(num_downscales=0)
    m.train()
    start = m.schedule.start_of("instance")
    m.step_cb(no_optimisers, start)
    for step in range(start, start + 3):  # one view: built once, then served twice
        with torch.no_grad():
            m.render_frozen(camera(), {"f": torch.rand(m.num_points, 3)})
        m.stats_cb(step)
    m.step_cb(no_optimisers, m.schedule.start_of("coarse"))
    figures = m.stats.stages["instance"]
    assert (figures["frozen_cache_hits"], figures["frozen_cache_misses"], figures["frozen_cache_views"]) == (2, 1, 1)
    assert 0 < figures["frozen_cache_gb"] < 1e-3
    assert (m.frozen_cache.hits, m.frozen_cache.misses) == (0, 0)
