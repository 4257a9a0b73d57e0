"""Tests of oig_nerfstudio.model.codebook_stages (the codebook stages' rules, mixed into the model), each worked
out by hand from the official code (docs/fidelity.md rows 6.x), on a small model built without data.

Step numbering: nerfstudio's steps start at 0, the reference's iterations at 1, and its stage boundaries are
the same numbers as ours (stage 2.1 runs iterations 40001..50000, our steps 40000..49999): the reference's
iteration i is our step i - 1.
"""

from types import SimpleNamespace

import pytest
import torch

from oig_nerfstudio.model.codebook import TwoLevelCodebook, to_source_frame
from oig_nerfstudio.model.kmeans import SegmentedKMeansResult
from oig_test_helpers import camera, make_model


def tiny_book(model, k1=2, k2=2):
    """A raw-space codebook with a fine level: Gaussian i in root i % k1, slot (i // k1) % k2."""
    n = model.num_points
    coarse = torch.arange(n) % k1
    book = TwoLevelCodebook(torch.zeros(k1, 9), coarse, feature_dim=6)
    centers = torch.rand(k1, k2, 6, generator=torch.Generator().manual_seed(1))
    fine = SegmentedKMeansResult(centers, (torch.arange(n) // k1) % k2, torch.ones(k1, k2, dtype=torch.bool))
    return book.with_fine(fine)


# ---- the reassignment schedule (6a, 6c) ------------------------------------------------------------------


def test_reassignment_steps_by_hand():
    """Coarse: the reference reassigns at iteration 40001 (the stage's first) and when i % 200 == 1 (40201...), not
    at 40002: our steps 40000, 40200 yes, 40001 no. Fine: i % 50 == 1 from 50001: steps 50000, 50050 yes, 50049 no.
    A compressed schedule counts from its own stage start (coarse at 460, every 20: 460, 480 yes, 470 no)."""
    m = make_model()
    m.codebook = tiny_book(m)
    assert m._needs_fit("coarse", 40000) and not m._needs_fit("coarse", 40001) and m._needs_fit("coarse", 40200)
    assert not m._needs_fit("coarse", 40199)
    assert m._needs_fit("fine", 50000) and m._needs_fit("fine", 50050) and not m._needs_fit("fine", 50049)
    m._last_fit_step["coarse"] = 40200  # already done at this step
    assert not m._needs_fit("coarse", 40200)
    short = make_model(rgb_end_step=200, instance_end_step=460, coarse_end_step=520, fine_end_step=600,
                       coarse_update_every=20)
    short.codebook = tiny_book(short)
    assert short._needs_fit("coarse", 460) and short._needs_fit("coarse", 480) and not short._needs_fit("coarse", 470)
    both = make_model(codebook_update_every=7)
    assert both.update_interval("coarse") == both.update_interval("fine") == 7
    assert m.update_interval("coarse") == 200 and m.update_interval("fine") == 50


def test_active_root_by_hand():
    """root_id += 1 at iteration i when (i - 50000) % 300 == 0: iterations 50001..50299 root 0, 50300.. root 1;
    step s is iteration s + 1, so step 50298 root 0, 50299 root 1, 50000 + 650 (iteration 50651) root 2;
    after root 63 (k1 = 64) it wraps to 0 at iteration 50000 + 64 x 300 (step 69199)."""
    m = make_model()
    assert m.fine_root_at(50000) == 0 and m.fine_root_at(50298) == 0 and m.fine_root_at(50299) == 1
    assert m.fine_root_at(50000 + 650) == 2
    assert m.fine_root_at(50000 + 64 * 300 - 2) == 63 and m.fine_root_at(50000 + 64 * 300 - 1) == 0
    assert make_model(fine_root_every=0).fine_root_at(50650) is None  # all roots at once (earlier code)


def test_stage_cb_builds_the_pseudo_gt_at_each_stage_start_and_starts_the_fine_level(monkeypatch):
    m = make_model(rgb_end_step=0, instance_end_step=10, coarse_end_step=20, fine_end_step=40, coarse_clusters=4,
                   fine_clusters=2, coarse_update_every=5, fine_update_every=2, fine_root_every=5)
    built, fine_fits = [], []

    def fake_build(views, stage):
        built.append(stage)
        m.pseudo_gt_stage = stage

    monkeypatch.setattr(m, "build_pseudo_gt", fake_build)
    monkeypatch.setattr(m, "fine_slots_per_root", lambda fine_k=None, views=None: 2)
    original_fit_fine = m.fit_fine_codebook
    monkeypatch.setattr(m, "fit_fine_codebook", lambda step, k=None, root=None: (fine_fits.append((step, root)),
                                                                                   original_fit_fine(step, k, root)))
    for step in range(10, 30):
        m.step = step
        m.stage_cb(step, views=lambda: None)
    assert built == ["coarse", "fine"]  # at steps 10 and 20 only
    assert m.codebook.has_fine and m.codebook.feature_space == "raw"
    # the fine stage from 20: root (step + 1 - 20) // 5, reassigned when (step - 20) % 2 == 0
    assert fine_fits == [(20, 0), (22, 0), (24, 1), (26, 1), (28, 1)]
    assert m._last_fit_step["coarse"] == 15


# ---- learning rate (6i) ------------------------------------------------------------------------------------


def test_ins_feat_learning_rate_drops_only_in_the_coarse_stage():
    """Reference: 0.0001 for start_root < i <= start_leaf (iterations 40001..50000 = steps 40000..49999), else
    0.001; a scheduler on ins_feat owns the rate (nothing changed)."""
    m = make_model()
    param = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.Adam([param], lr=0.001)
    optimizers = SimpleNamespace(optimizers={"ins_feat": opt}, schedulers={})
    lrs = {}
    for step in (39999, 40000, 49999, 50000, 60000):
        m._set_ins_feat_lr(optimizers, step)
        lrs[step] = opt.param_groups[0]["lr"]
    assert lrs == pytest.approx({39999: 0.001, 40000: 0.0001, 49999: 0.0001, 50000: 0.001, 60000: 0.001})
    # the base survives a checkpoint (it is in the param group)
    reloaded = torch.optim.Adam([param], lr=0.001)
    m._set_ins_feat_lr(optimizers, 45000)
    reloaded.load_state_dict(opt.state_dict())
    m._set_ins_feat_lr(SimpleNamespace(optimizers={"ins_feat": reloaded}, schedulers={}), 45001)
    assert reloaded.param_groups[0]["lr"] == pytest.approx(0.0001)
    scheduled = SimpleNamespace(optimizers={"ins_feat": torch.optim.Adam([param], lr=0.001)}, schedulers={"ins_feat": 1})
    m._set_ins_feat_lr(scheduled, 45000)
    assert scheduled.optimizers["ins_feat"].param_groups[0]["lr"] == 0.001
    flat = make_model(coarse_ins_feat_lr_scale=1.0)
    assert flat.ins_feat_lr_scale(45000) == 1.0


# ---- the losses (6e, 6f) -----------------------------------------------------------------------------------


def _loss_inputs(alpha):
    """2x2 view, C = 2: masks [[0, 1], [1, 2]], table rows (0, 0), (1, 0.5), (0.5, 1); prediction 0.5 everywhere."""
    feat = torch.full((2, 2, 2), 0.5, requires_grad=True)
    outputs = {"instance_feature": feat, "accumulation": torch.tensor(alpha).unsqueeze(-1)}
    batch = {"ins_mask": torch.tensor([[0, 1], [1, 2]]), "image_idx": 0}
    return feat, outputs, batch


def test_coarse_loss_is_the_masked_mean_over_alpha_above_07():
    """alpha [[0.9, 0.8], [0.6, 0.75]]: pixel (1, 0) out. Channel-summed |0.5 - pseudo|: (0, 0) -> 1.0,
    (1, 0.5) -> 0.5, (0.5, 1) -> 0.5; / 3 pixels = 2 / 3. The earlier variant (SAM-mask pixels, mean over the
    values): (1.0 + 0.5 + 0.5 + 0.5) / (4 x 2) = 0.3125."""
    m = make_model()
    m.step = 45000
    m.pseudo_gt_tables = [torch.tensor([[0.0, 0.0], [1.0, 0.5], [0.5, 1.0]])]
    feat, outputs, batch = _loss_inputs([[0.9, 0.8], [0.6, 0.75]])
    loss = m.get_loss_dict(outputs, batch)["pseudo_gt_loss"]
    assert loss.item() == pytest.approx(2.0 / 3.0)
    loss.backward()
    assert torch.all(feat.grad[1, 0] == 0)
    m.config.pseudo_gt_pixels = "masks"
    assert m.get_loss_dict(outputs, batch)["pseudo_gt_loss"].item() == pytest.approx(0.3125)


def test_fine_loss_is_l2_over_the_root_and_skips_an_unseen_root():
    """The same inputs in the fine stage: L2 (0.5 + 0.25 + 0.25) / 3 = 1 / 3 when the root's alpha exceeds 0.8
    somewhere; at most 0.75: no gradient at all (the reference skips the backward)."""
    m = make_model()
    m.step = 55000
    m.codebook = tiny_book(m)
    m.pseudo_gt_tables = [torch.tensor([[0.0, 0.0], [1.0, 0.5], [0.5, 1.0]])]
    feat, outputs, batch = _loss_inputs([[0.9, 0.8], [0.6, 0.75]])
    assert m.get_loss_dict(outputs, batch)["pseudo_gt_loss"].item() == pytest.approx(1.0 / 3.0)
    feat, outputs, batch = _loss_inputs([[0.75, 0.72], [0.6, 0.75]])
    skipped = m.get_loss_dict(outputs, batch)["pseudo_gt_loss"]
    assert skipped.item() == 0.0 and skipped.requires_grad
    skipped.backward()
    assert feat.grad is None
    m.config.fine_loss = "all_l1"
    feat, outputs, batch = _loss_inputs([[0.9, 0.8], [0.6, 0.75]])
    assert m.get_loss_dict(outputs, batch)["pseudo_gt_loss"].item() == pytest.approx(2.0 / 3.0)


def test_a_fine_step_whose_view_lacks_the_root_skips_without_reading_the_alpha_back(monkeypatch):
    """A view the adaptive k2 found without the current root renders nothing (``rendered_nothing``): its fine loss
    is the gradient-free zero of a root that never reaches alpha 0.8, with no read of the alpha (a host sync on a
    GPU) and no pseudo ground truth made; the same empty render without the mark takes the alpha path to the
    same zero."""
    m = make_model(num_downscales=0)
    m.train()
    m.step = 50000 + 650  # root 2 of 3
    m.codebook = tiny_book(m, k1=3)
    m.root_occurs = torch.tensor([[True, True, False], [True, True, True]])
    out = m._codebook_stage_render(camera(), "fine")
    assert out["rendered_nothing"] is True
    batch = {"ins_mask": torch.zeros(16, 16, dtype=torch.long), "image_idx": 0}
    made = []
    monkeypatch.setattr(m, "_pseudo_gt_map", lambda *a: made.append(1) or torch.zeros(16, 16, 6))

    class NoRead(torch.Tensor):
        def __float__(self):
            raise AssertionError("the alpha was read back")

    outputs = {**out, "accumulation": out["accumulation"].as_subclass(NoRead)}
    loss = m.get_loss_dict(outputs, batch)["pseudo_gt_loss"]
    assert float(loss) == 0.0 and loss.requires_grad and not made
    unmarked = {k: v for k, v in out.items() if k != "rendered_nothing"}
    again = m.get_loss_dict(unmarked, batch)["pseudo_gt_loss"]
    assert float(again) == 0.0 and again.requires_grad and not made


def test_codebook_render_uses_the_current_root_and_the_scale_factor(monkeypatch):
    m = make_model()
    m.step = 50000 + 650  # root 2 of 3
    m.codebook = tiny_book(m, k1=3)
    seen = {}

    def spy(cam, channels, rgb=True, subset=None, scale_factor=1.0, **kw):
        seen.update(subset=subset, scale_factor=scale_factor, channels=channels)
        return {"accumulation": torch.zeros(16, 16, 1), **{k: torch.zeros(16, 16, 6) for k in channels}}

    monkeypatch.setattr(m, "render", spy)
    monkeypatch.setattr(m, "scale_augmentation_factor", lambda: 0.25)
    m._codebook_stage_render(camera(), "fine")
    assert torch.equal(seen["subset"], (m.codebook.coarse_ids == 2).nonzero().squeeze(1)) and seen["scale_factor"] == 0.25
    assert list(seen["channels"]) == ["instance_feature"]
    # a root the adaptive k2 found absent from this view: an empty render, no rasterization
    seen.clear()
    m.root_occurs = torch.tensor([[True, True, False], [True, True, True]])
    out = m._codebook_stage_render(camera(), "fine")
    assert not seen and float(out["accumulation"].max()) == 0.0 and out["instance_feature"].shape == (16, 16, 6)
    m._codebook_stage_render(camera(), "coarse")
    assert seen["subset"] is None and seen["scale_factor"] == 0.25


def test_the_fine_stage_renders_its_root_over_the_cached_views_as_it_renders_the_root_alone(monkeypatch):
    """``fine_root_over_cache`` (an option): the current root over the view's cached geometry, the other Gaussians
    at zero opacity, gives the image, alpha and instance-feature gradient of the root projected alone (False, the
    default), and the view's geometry is cached; a scale-augmented step still projects the root alone."""
    got = []
    for over_cache in (True, False):
        m = make_model(num_downscales=0, fine_root_over_cache=over_cache)
        m.train()
        m.step = 50000 + 650  # root 2 of 3
        m.codebook = tiny_book(m, k1=3)
        monkeypatch.setattr(m, "scale_augmentation_factor", lambda: 1.0)
        out = m._codebook_stage_render(camera(), "fine")
        w = torch.linspace(0.5, 1.5, out["instance_feature"].numel()).reshape(out["instance_feature"].shape)
        (out["instance_feature"] * w).sum().backward()
        got.append((out["instance_feature"].detach(), out["accumulation"].detach(), m.ins_feat.grad.clone(),
                    len(m.frozen_cache.views)))
    (img_a, alpha_a, grad_a, views_a), (img_b, alpha_b, grad_b, views_b) = got
    assert (views_a, views_b) == (1, 0) and float(alpha_b.max()) > 0.1
    torch.testing.assert_close(img_a, img_b, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(alpha_a, alpha_b, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(grad_a, grad_b, atol=1e-6, rtol=1e-5)
    members = m.codebook.coarse_ids == 2
    assert float(grad_b[members].abs().sum()) > 0 and float(grad_a[~members].abs().sum()) == 0.0
    seen = {}
    monkeypatch.setattr(m, "render", lambda cam, channels, rgb=True, subset=None, scale_factor=1.0, **kw: seen.update(
        subset=subset, scale_factor=scale_factor) or {"accumulation": torch.zeros(16, 16, 1)})
    m.config.fine_root_over_cache = True
    monkeypatch.setattr(m, "scale_augmentation_factor", lambda: 0.25)
    m._codebook_stage_render(camera(), "fine")
    assert seen["scale_factor"] == 0.25 and torch.equal(seen["subset"], members.nonzero().squeeze(1))


def test_scale_augmentation_probability_and_factor():
    torch.manual_seed(0)
    off = make_model(scale_augmentation=0.0)
    assert {off.scale_augmentation_factor() for _ in range(50)} == {1.0}
    always = make_model(scale_augmentation=1.0)
    draws = [always.scale_augmentation_factor() for _ in range(2000)]
    assert max(draws) < 1.0 and abs(sum(draws) / len(draws) - 0.5) < 0.03  # U(0, 1)
    half = make_model()
    draws = [half.scale_augmentation_factor() for _ in range(4000)]
    assert abs(sum(d == 1.0 for d in draws) / len(draws) - 0.5) < 0.03


# ---- features and coordinates (6b, 6i) ---------------------------------------------------------------------


def test_instance_features_start_uniform_and_the_codebook_quantises_raw_features():
    m = make_model()
    f = m.ins_feat.detach()
    assert float(f.min()) >= 0.0 and float(f.max()) < 1.0
    assert float(make_model(instance_feature_init="normal").ins_feat.detach().min()) < 0.0
    m.codebook = tiny_book(m)
    q = m.quantized_instance_features()
    centers = m.codebook.leaf_features()
    torch.testing.assert_close(q, (torch.nn.functional.normalize(centers, dim=-1) + 1) / 2)
    q.sum().backward()
    assert m.ins_feat.grad is not None and bool((m.ins_feat.grad != 0).any())
    torch.testing.assert_close(m.codebook_features(), m.ins_feat.detach())


def test_coarse_positions_are_in_source_units():
    T = torch.tensor([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3]])
    m = make_model(metadata={"dataparser_transform": T, "dataparser_scale": 2.0})
    torch.testing.assert_close(m.source_positions(), to_source_frame(m.means.detach(), T, 2.0))
    assert m.source_scale() == 2.0
    scene = make_model(metadata={"dataparser_transform": T, "dataparser_scale": 2.0}, codebook_position_units="scene")
    torch.testing.assert_close(scene.source_positions(), scene.means.detach())


def test_tables_built_from_the_views_masks_are_not_checked_again_in_training(monkeypatch):
    """build_pseudo_gt makes each view's table from that view's own mask map, so the training steps after it read
    the table without checking it against the map (a host sync per view); a table set from elsewhere is checked at
    its first use, and one that does not fit the map is refused."""
    from oig_nerfstudio.model import codebook_stages as CS

    m = make_model(num_downscales=0)
    m.train()
    m.step = m.schedule.start_of("coarse")
    mask_map = torch.tensor([[0, 1], [1, -1]]).repeat(8, 8)  # 16 x 16, the helper camera's size
    m.build_pseudo_gt(lambda: (camera(), [mask_map]), "coarse")
    checks = []
    real = CS.pseudo_gt_from_table
    monkeypatch.setattr(CS, "pseudo_gt_from_table", lambda t, mm, check=True: checks.append(check) or real(t, mm, check))
    outputs, batch = {"accumulation": torch.ones(16, 16, 1)}, {"image_idx": 0}
    m._pseudo_gt_map(outputs, batch, mask_map)
    assert checks == [False]
    m.pseudo_gt_tables = [torch.zeros(1, 6)]  # from elsewhere, and too short for mask id 1
    with pytest.raises(ValueError, match="has no row"):
        m._pseudo_gt_map(outputs, batch, mask_map)
    assert checks == [False, True]
