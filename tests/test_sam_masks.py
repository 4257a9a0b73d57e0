"""Tests of oig_nerfstudio.preprocess.sam_masks: the level generator against SAM's stock generator.

A tiny SAM (random weights, 256 px input, 2 encoder blocks) makes these fast. Its decoder output is
replaced by a bump around each point prompt (radius per output slot, so slot 0/1/2 give small /
medium / large masks) plus the random decoder's logits as texture, so masks are object-like, vary
per slot, and have holes and islands for the small-region step. The stock
``SamAutomaticMaskGenerator`` run on the same model is the reference: its output is LangSplat's
``default`` level, and restricted to one decoder slot it is LangSplat's level of that slot.
"""

from __future__ import annotations


import numpy as np
import pytest
import torch

from oig_nerfstudio.preprocess.mask_nms import mask_nms_reference
from oig_nerfstudio.preprocess.sam_masks import (
    LevelMasks,
    SamMaskConfig,
    SamMaskGenerator,
    build_sam,
    compact_id_map,
    level_key,
    masks_to_id_map,
    masks_to_id_map_reference,
)
from oig_nerfstudio.preprocess.sam_masks import _clean_mask, _clean_mask_reference
from oig_nerfstudio.preprocess.weights import WeightsNotFoundError
from oig_test_helpers import random_sam


def tiny_bump_sam(seed: int = 0, radii=(4.0, 9.0, 18.0)):
    """A small random-weight SAM whose masks are noisy discs around the point prompts."""
    sam = random_sam(dim=32, grid=16, encoder_depth=2, seed=seed)
    prompt, decoder = sam.prompt_encoder, sam.mask_decoder
    prompt_forward, decoder_forward = prompt.forward, decoder.forward
    state = {}

    def prompt_with_memory(points, boxes, masks):
        state["coords"] = points[0].clone()  # [B, 1, 2] in model input pixels
        return prompt_forward(points, boxes, masks)

    def bump_decoder(**kwargs):
        low, iou = decoder_forward(**kwargs)
        _, _, h, w = low.shape
        centre = state["coords"][:, 0, :].float() / (sam.image_encoder.img_size / h)
        yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        d2 = (xx[None] - centre[:, 0, None, None]) ** 2 + (yy[None] - centre[:, 1, None, None]) ** 2
        r = torch.tensor(radii)[None, :, None, None]
        low = 30 * (1 - d2[:, None] / r**2) + 6 * low / (low.std() + 1e-6)
        return low, 0.8 + 0.3 * torch.tanh(5 * iou)

    prompt.forward = prompt_with_memory
    decoder.forward = bump_decoder
    return sam


def make_image(h: int = 90, w: int = 120, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((h, w, 3)) * 255).astype(np.uint8)


TINY = dict(points_per_side=8, pred_iou_thresh=0.7, stability_score_thresh=0.85, crop_n_layers=1, min_mask_region_area=30)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # (see conftest)


@pytest.fixture(scope="module")
def sam():
    return tiny_bump_sam()


@pytest.fixture(scope="module")
def levels(sam):
    return SamMaskGenerator(sam, SamMaskConfig(**TINY)).generate(make_image())


def _stock(sam, slot=None):
    from segment_anything import SamAutomaticMaskGenerator

    gen = SamAutomaticMaskGenerator(sam, **TINY)
    if slot is not None:  # LangSplat's level of one slot: the stock pipeline fed that slot only
        predict = gen.predictor.predict_torch

        def one_slot(*args, **kwargs):
            masks, iou, low = predict(*args, **kwargs)
            return masks[:, slot : slot + 1], iou[:, slot : slot + 1], low[:, slot : slot + 1]

        gen.predictor.predict_torch = one_slot
    try:
        return gen.generate(make_image())
    except IndexError:  # the stock generator's crash when nothing survives
        return []


def _assert_same(ours: LevelMasks, stock) -> None:
    assert len(ours) == len(stock)
    for i, ann in enumerate(stock):
        assert np.array_equal(ours.masks[i].cpu().numpy(), ann["segmentation"]), f"mask {i} differs"
        assert ours.predicted_iou[i].item() == ann["predicted_iou"]
        assert ours.stability_score[i].item() == ann["stability_score"]
        x0, y0, x1, y1 = ours.boxes[i].tolist()
        assert [x0, y0, x1 - x0, y1 - y0] == ann["bbox"]
        assert ours.point_coords[i].tolist() == ann["point_coords"][0]


def test_default_level_is_the_stock_generator(sam, levels):
    stock = _stock(sam)
    assert len(stock) > 20
    _assert_same(levels["default"], stock)


def test_slot_levels_are_the_stock_generator_on_one_slot(sam, levels):
    sizes = {}
    for slot, key in enumerate(("s", "m", "l")):
        _assert_same(levels[key], _stock(sam, slot))
        sizes[key] = len(levels[key])
    assert sizes["s"] > 5 and sizes["l"] > 5  # the test model's "m" slot happens to keep nothing
    # Slots are what split the levels: the small slot's masks are smaller than the large slot's.
    assert levels["s"].masks.sum((1, 2)).float().median() < levels["l"].masks.sum((1, 2)).float().median()


def test_requested_level_only_and_small_region_step(sam, levels):
    gen = SamMaskGenerator(sam, SamMaskConfig(**TINY))
    only = gen.generate(make_image(), levels=("whole",))
    assert set(only) == {"l"}
    assert torch.equal(only["l"].masks, levels["l"].masks)
    plain = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "min_mask_region_area": 0})).generate(make_image(), ("l",))
    changed = any(not torch.equal(a, b) for a, b in zip(plain["l"].masks, levels["l"].masks))
    assert changed or len(plain["l"]) != len(levels["l"])  # holes / islands were cleaned


def test_masks_for_level_applies_langsplat_nms(sam, levels):
    gen = SamMaskGenerator(sam, SamMaskConfig(**TINY))
    raw = levels["l"]
    keep = mask_nms_reference(raw.masks, raw.scores, 0.8, 0.7, 0.5).sort().values
    final = gen.masks_for_level(make_image(), "whole")
    assert torch.equal(final.masks, raw.masks[keep])
    assert 0 < len(final) < len(raw)


def test_nothing_survives_gives_zero_masks(sam):
    cfg = SamMaskConfig(**{**TINY, "pred_iou_thresh": 1.5, "crop_n_layers": 0})
    gen = SamMaskGenerator(sam, cfg)
    out = gen.generate(make_image())
    for key in ("default", "s", "m", "l"):
        assert len(out[key]) == 0 and out[key].masks.shape == (0, 90, 120)
    final = gen.masks_for_level(make_image(), "all")
    assert len(final) == 0
    id_map = masks_to_id_map(final.masks)
    assert id_map.shape == (90, 120) and bool((id_map == -1).all())


def test_id_map_matches_reference_and_smaller_wins():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(0, 12))
        masks = torch.from_numpy(rng.random((n, 17, 23)) < rng.uniform(0.05, 0.6, (n, 1, 1)))
        for order in ("area_desc", "given"):
            fast = masks_to_id_map(masks, order, chunk_pixels=50)
            assert torch.equal(fast, masks_to_id_map_reference(masks, order))
    big = torch.zeros(2, 8, 8, dtype=torch.bool)
    big[1] = True
    big[0, 2:4, 2:4] = True  # the small mask comes first but is painted last
    id_map = masks_to_id_map(big)
    assert id_map[2, 2] == 0 and id_map[0, 0] == 1
    assert masks_to_id_map(big, "given")[2, 2] == 1  # LangSplat's literal order: later index wins


def test_compact_id_map():
    m = torch.tensor([[-1, 0, 2], [2, 4, -1]], dtype=torch.int32)
    new, kept = compact_id_map(m, 5)
    assert kept.tolist() == [0, 2, 4]
    assert new.tolist() == [[-1, 0, 1], [1, 2, -1]]
    with pytest.raises(ValueError, match="only 3 masks"):
        compact_id_map(m, 3)


def test_level_names():
    assert [level_key(x) for x in ("whole", "part", "subpart", "all")] == ["l", "m", "s", "default"]
    with pytest.raises(ValueError, match="unknown mask level"):
        level_key("big")


def test_build_sam_random_and_missing_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setenv("OIG_WEIGHTS_DIR", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(WeightsNotFoundError, match="sam_vit_b_01ec64.pth"):
        build_sam("vit_b")  # random weights are never a silent fallback
    with pytest.raises(ValueError, match="random_weights"):
        build_sam("vit_b", checkpoint=tmp_path / "x.pth", random_weights=True)
    a = build_sam("vit_b", random_weights=True)
    b = build_sam("vit_b", random_weights=True)
    assert not any(p.requires_grad for p in a.parameters())
    pa, pb = next(a.mask_decoder.parameters()), next(b.mask_decoder.parameters())
    assert torch.equal(pa, pb)  # seeded: the same random model every time (cache keys rely on it)


def test_bbox_small_region_cleaning_equals_the_whole_image_reference():
    """The bounding-box small-region step against SAM's own remove_small_regions on the whole image:
    random masks, boxes touching the borders, boxes spanning the image, tiny boxes, empty masks,
    and images smaller than the area threshold (which fall back to the whole image)."""
    from segment_anything.utils.amg import remove_small_regions

    rng = np.random.default_rng(0)
    in_box = 0
    for trial in range(1500):
        h, w = int(rng.integers(3, 50)), int(rng.integers(3, 50))
        area = int(rng.integers(1, 40))
        mask = np.zeros((h, w), dtype=bool)
        kind = trial % 5
        if kind == 0:
            mask = rng.random((h, w)) < rng.uniform(0.05, 0.95)
        elif kind < 4:
            y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
            y1, x1 = int(rng.integers(y0, h + 1)), int(rng.integers(x0, w + 1))
            if kind == 3:
                x0, x1 = 0, w  # the box spans the image: the outside is two strips
            mask[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < rng.uniform(0.3, 0.99)
        stock, _ = remove_small_regions(mask, area, "holes")
        stock, _ = remove_small_regions(stock, area, "islands")
        fast, fast_changed = _clean_mask(mask, area)
        ref, ref_changed = _clean_mask_reference(mask, area)
        assert np.array_equal(fast, ref) and fast_changed == ref_changed, f"trial {trial}"
        assert np.array_equal(fast, stock), f"trial {trial}"
        in_box += int(mask.any() and min(h, w) >= area)
    assert in_box > 400  # a third of the trials went through the bounding-box path


def test_bfloat16_encoder_gives_float32_features_close_to_float32(sam):
    image = make_image()
    ref = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "encoder_precision": "float32"}))
    bf = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "encoder_precision": "bfloat16"}))
    auto = SamMaskGenerator(sam, SamMaskConfig(**TINY))
    assert (ref.encoder_precision, bf.encoder_precision, auto.encoder_precision) == ("float32", "bfloat16", "float32")
    feats = {}
    for name, gen in (("ref", ref), ("bf", bf)):
        set_image = gen.predictor.set_image

        def spy(*args, _set=set_image, _name=name, _gen=gen, **kwargs):
            out = _set(*args, **kwargs)
            feats.setdefault(_name, _gen.predictor.features)
            return out

        gen.predictor.set_image = spy
        levels = gen.generate(image, ("l",))
        assert len(levels["l"]) > 0
    assert feats["bf"].dtype == torch.float32
    rel = (feats["bf"] - feats["ref"]).norm() / feats["ref"].norm()
    assert 0 < rel < 0.05, rel


def test_bfloat16_decoder_runs_under_autocast_and_gives_nearly_the_same_masks(sam, monkeypatch):
    """The decoder option wires autocast around the mask decoder only: the image encoder and the
    positional encodings stay float32 (identical inputs), the decoder's logits move by bfloat16 rounding, and
    the masks that come out are nearly the float32 ones (tiny bump SAM, so the figures are synthetic)."""
    image = make_image()
    inner = sam.mask_decoder.forward
    seen = {}

    def spy(**kwargs):
        inputs = torch.cat([kwargs[k].flatten() for k in ("image_embeddings", "image_pe", "sparse_prompt_embeddings")])
        assert inputs.dtype == torch.float32
        seen.setdefault(current, []).append((torch.is_autocast_enabled("cpu"), inputs))
        low, iou = inner(**kwargs)
        logits.setdefault(current, []).append(low.float().clone())
        return low, iou

    logits = {}
    monkeypatch.setattr(sam.mask_decoder, "forward", spy)
    masks = {}
    for current, precision in (("float32", "float32"), ("bfloat16", "bfloat16")):
        gen = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "encoder_precision": "float32", "decoder_precision": precision}))
        assert gen.decoder_precision == precision
        masks[current] = gen.generate(image, ("l",))["l"].masks
    assert all(not on for on, _ in seen["float32"]) and all(on for on, _ in seen["bfloat16"])
    assert len(seen["float32"]) == len(seen["bfloat16"])
    for (_, f32), (_, b16) in zip(seen["float32"], seen["bfloat16"]):
        assert torch.equal(f32, b16)  # the same features and encodings reach both decoders
    rel = max((b - a).norm() / a.norm() for a, b in zip(logits["float32"], logits["bfloat16"]))
    assert 0 < rel < 0.05, rel
    a, b = masks["float32"], masks["bfloat16"]
    assert len(a) > 0 and abs(len(a) - len(b)) <= max(1, len(a) // 10), (len(a), len(b))
    inter = (b[:, None] & a[None]).flatten(2).sum(-1).float()
    union = (b[:, None] | a[None]).flatten(2).sum(-1).float()
    best = (inter / union).max(dim=1).values
    assert best.median() > 0.95, best
    auto = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "decoder_precision": "auto"}))
    assert auto.decoder_precision == "float32"  # auto is bfloat16 on CUDA only
    with pytest.raises(ValueError, match="unknown SAM decoder precision"):
        SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "decoder_precision": "half"}))


def test_points_per_batch_default_depends_on_the_device(sam):
    """Unset, the decoder batch is 256 prompts on CUDA and SAM's 64 elsewhere; a set value is kept and a
    value below 1 is refused."""
    from oig_nerfstudio.preprocess.sam_masks import default_points_per_batch

    assert SamMaskConfig().points_per_batch is None
    assert default_points_per_batch("cuda:0") == 256 and default_points_per_batch(torch.device("cpu")) == 64
    assert SamMaskGenerator(sam, SamMaskConfig(**TINY)).points_per_batch == default_points_per_batch(sam.device)
    assert SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "points_per_batch": 7})).points_per_batch == 7
    with pytest.raises(ValueError, match="points_per_batch must be >= 1"):
        SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "points_per_batch": 0}))


def test_out_of_memory_on_a_batch_retries_in_halves(sam, monkeypatch):
    """CUDA out of memory is simulated on the CPU: the decoder raises torch's out-of-memory error on
    any batch of more than 16 prompts. The generator warns, goes on at 32 then 16 prompts per batch,
    keeps 16 for the next image, and gives exactly what points_per_batch=16 gives; a decoder that
    fails on one prompt raises an error that says what to do."""
    import oig_nerfstudio.preprocess.sam_masks as sm

    image = make_image()
    expected = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "points_per_batch": 16})).generate(image, ("l",))["l"]
    inner = sm.decode_point_prompts
    limit = {"n": 16}
    sizes = []

    def small_card(decoder, **kwargs):
        n = kwargs["sparse_prompt_embeddings"].shape[0]
        sizes.append(n)
        if n > limit["n"]:
            raise torch.cuda.OutOfMemoryError(f"CUDA out of memory (simulated, {n} prompts)")
        return inner(decoder, **kwargs)

    monkeypatch.setattr(sm, "decode_point_prompts", small_card)
    gen = SamMaskGenerator(sam, SamMaskConfig(**{**TINY, "points_per_batch": 64}))
    with pytest.warns(RuntimeWarning) as record:
        got = gen.generate(image, ("l",))["l"]
    said = [str(w.message) for w in record]
    assert len(said) == 2 and "on 64 point prompts at once; going on with 32" in said[0]
    assert "on 32 point prompts at once; going on with 16 (set points_per_batch" in said[1]
    assert {w.filename for w in record} == {__file__}  # the warning points at the call of generate
    assert sizes[:3] == [64, 32, 16] and gen.points_per_batch == 16 and gen.config.points_per_batch == 64
    assert len(expected) > 0 and torch.equal(got.masks, expected.masks)
    assert torch.equal(got.predicted_iou, expected.predicted_iou)
    sizes.clear()
    gen.generate(image, ("l",))
    assert set(sizes) == {16}  # the next image starts at the size that fitted
    limit["n"] = 0
    with pytest.raises(torch.cuda.OutOfMemoryError, match="single point prompt.*sam_model_type"):
        with pytest.warns(RuntimeWarning):
            gen.generate(image, ("l",))


def test_random_weights_leave_the_training_random_streams_alone(monkeypatch):
    """Random-weight models are seeded on the CPU stream alone, which is restored afterwards: building them in a
    thread beside training (background_mode thread) neither reseeds the GPU's generators (densification draws
    there) nor moves the CPU stream."""
    from oig_nerfstudio.preprocess.clip_features import load_clip

    def no_gpu_reseed(seed):
        raise AssertionError(f"a model build reseeded the GPU generators with {seed}")

    monkeypatch.setattr(torch.cuda, "manual_seed_all", no_gpu_reseed)
    before = torch.random.get_rng_state()
    build_sam("vit_b", random_weights=True)
    load_clip("convnext_tiny", device="cpu", random_weights=True)
    assert torch.equal(torch.random.get_rng_state(), before)
