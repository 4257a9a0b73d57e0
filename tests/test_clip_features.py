"""Tests of oig_nerfstudio.preprocess.clip_features with a random-weight open_clip convnext_base_w."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from oig_nerfstudio.preprocess.clip_features import (
    ClipModel,
    ContextFeaturesUnsupported,
    context_features,
    context_features_reference,
    crop_bucket,
    dense_tower,
    fuse_features,
    image_to_tensor,
    load_clip,
    local_features,
    local_features_reference,
    mask_box,
    mask_boxes,
    mask_crop_square,
    mask_crops,
    square_pad_geometry,
)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # (see conftest)


@pytest.fixture(scope="module")
def clip() -> ClipModel:
    return load_clip("convnext_base_w", device="cpu", random_weights=True)


def _image(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    img[h // 4 : h // 2, w // 3 : w // 2] = [220, 30, 40]
    return img


def test_model_facts(clip):
    assert clip.input_size == (256, 256)  # convnext_base_w's own size, not 224
    assert clip.embed_dim == 640
    assert clip.mean == pytest.approx((0.48145466, 0.4578275, 0.40821073))
    assert dense_tower(clip).stride == 32


def test_whole_image_mask_pools_to_the_global_embedding(clip):
    img = _image(64, 96)  # a multiple of the stride: no padding, the trunk sees the same tensor
    x = image_to_tensor(img, clip)
    with torch.no_grad():
        expected = F.normalize(clip.model.encode_image(x), dim=-1)
    from_map = context_features(img, torch.zeros(64, 96, dtype=torch.int32), clip)
    from_masks = context_features(img, torch.ones(1, 64, 96, dtype=torch.bool), clip)
    torch.testing.assert_close(from_map, expected, atol=2e-5, rtol=0)
    torch.testing.assert_close(from_masks, expected, atol=2e-5, rtol=0)


def test_context_matches_reference_with_padding_and_vanishing_masks(clip):
    h, w = 70, 100  # padded to 96 x 128: feature map 3 x 4
    img = _image(h, w, seed=1)
    mask_map = -torch.ones(h, w, dtype=torch.int32)
    mask_map[:40, :60] = 0
    mask_map[40:, 30:] = 1
    mask_map[5:9, 70:75] = 2  # covers no cell centre: area-weighted fallback
    mask_map[60:62, 90:92] = 3  # likewise, inside the padded border cells
    # id 4 owns no pixel at all: the whole-image feature
    ours = context_features(img, mask_map, clip, num_masks=5)
    ref = context_features_reference(img, mask_map.numpy(), clip)
    assert ours.shape == (5, 640) and ours.dtype == torch.float32
    assert torch.isfinite(ours).all()
    torch.testing.assert_close(ours[:4], ref[:4], atol=2e-5, rtol=0)
    torch.testing.assert_close(ours.norm(dim=1), torch.ones(5), atol=1e-5, rtol=0)
    # Bool masks (which may overlap) give the same features as the map they partition.
    bool_masks = torch.stack([mask_map == i for i in range(4)])
    torch.testing.assert_close(context_features(img, bool_masks, clip), ours[:4], atol=2e-5, rtol=0)


def test_crop_geometry_by_hand():
    mask = torch.zeros(20, 30, dtype=torch.bool)
    mask[2:6, 10:20] = True  # 4 rows x 10 columns
    mask[3, 10] = False
    assert mask_box(mask) == (10, 2, 20, 6)
    assert square_pad_geometry(4, 10) == (10, 3, 0)  # wide: centred vertically
    assert square_pad_geometry(10, 4) == (10, 0, 3)  # tall: centred horizontally
    image = torch.full((3, 20, 30), 200, dtype=torch.uint8)
    crop = mask_crop_square(image, mask, 10)  # side 10: the resize is the identity
    assert crop.shape == (3, 10, 10)
    inside = torch.zeros(10, 10, dtype=torch.bool)
    inside[3:7, :] = True
    inside[4, 0] = False  # the pixel outside the mask is zeroed
    torch.testing.assert_close(crop[0], inside.float() * 200 / 255)
    assert mask_crop_square(image, mask, (32, 16)).shape == (3, 32, 16)
    with pytest.raises(ValueError, match="empty mask"):
        mask_box(torch.zeros(5, 5, dtype=torch.bool))


@pytest.mark.parametrize("batched_crops", [False, True], ids=["per-mask", "batched"])
def test_local_features_match_reference(clip, batched_crops):
    img = _image(48, 64, seed=2)
    masks = torch.zeros(3, 48, 64, dtype=torch.bool)
    masks[0, 5:30, 10:20] = True
    masks[1, 20:48, :] = True
    masks[2, 7, 7] = True  # one pixel
    ours = local_features(img, masks, clip, batch_size=2, batched_crops=batched_crops)
    ref = local_features_reference(img, masks.numpy(), clip)
    assert ours.shape == (3, 640) and ours.dtype == torch.float32
    torch.testing.assert_close(ours, ref, atol=2e-5, rtol=0)
    torch.testing.assert_close(ours.norm(dim=1), torch.ones(3), atol=1e-5, rtol=0)
    assert local_features(img, masks[:0], clip).shape == (0, 640)


@pytest.mark.slow
def test_out_of_memory_on_a_crop_batch_retries_in_halves(clip, monkeypatch):
    """CUDA out of memory is simulated on the CPU: the image encoder raises torch's out-of-memory
    error on more than 2 crops at once. local_features warns, goes on at 4 then 2 crops per batch,
    keeps the cap for the next call, and gives what batch_size=2 gives; an encoder that fails on one
    crop raises an error that says what to do."""
    img = _image(48, 64, seed=3)
    masks = torch.zeros(9, 48, 64, dtype=torch.bool)
    for i in range(9):
        masks[i, 2 * i : 2 * i + 20, 3 * i : 3 * i + 30] = True
    expected = local_features(img, masks, clip, batch_size=2)
    inner = clip.model.encode_image
    limit = {"n": 2}
    sizes = []

    def small_card(images, *args, **kwargs):
        sizes.append(images.shape[0])
        if images.shape[0] > limit["n"]:
            raise torch.cuda.OutOfMemoryError(f"CUDA out of memory (simulated, {images.shape[0]} crops)")
        return inner(images, *args, **kwargs)

    monkeypatch.setattr(clip.model, "encode_image", small_card)
    monkeypatch.setattr(clip, "max_crop_batch", None)
    with pytest.warns(RuntimeWarning) as record:
        got = local_features(img, masks, clip, batch_size=8)
    said = [str(w.message) for w in record]
    assert len(said) == 2 and "on 8 crops at once; going on with 4" in said[0], said
    assert "on 4 crops at once; going on with 2" in said[1]
    assert {w.filename for w in record} == {__file__}  # the warning points at the call of local_features
    assert sizes == [8, 4, 2, 2, 2, 2, 1]
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)
    assert clip.max_crop_batch == 2
    sizes.clear()
    local_features(img, masks, clip, batch_size=8)
    assert sizes == [2, 2, 2, 2, 1]  # the next call starts at the size that fitted
    limit["n"] = 0
    with pytest.raises(torch.cuda.OutOfMemoryError, match="single crop.*clip_model"):
        with pytest.warns(RuntimeWarning):
            local_features(img, masks, clip, batch_size=8)


def test_crop_bucket():
    assert [crop_bucket(n, 64) for n in (1, 2, 3, 5, 33, 64)] == [1, 2, 4, 8, 64, 64]
    assert crop_bucket(20, 48) == 32 and crop_bucket(40, 48) == 48  # a batch size that is not a power of two
    with pytest.raises(ValueError, match="count >= 1"):
        crop_bucket(0, 64)


@pytest.mark.slow
def test_padded_crop_batches_give_the_same_features(clip, monkeypatch):
    """Padding each batch with blank crops to crop_bucket's size (the default on CUDA) changes only the
    shapes the encoder sees: 7 masks in batches of 4 go in as 4 + (3 and one blank), and the features
    equal the unpadded ones."""
    img = _image(48, 64, seed=4)
    masks = torch.zeros(7, 48, 64, dtype=torch.bool)
    for i in range(7):
        masks[i, 3 * i : 3 * i + 18, 4 * i : 4 * i + 25] = True
    plain = local_features(img, masks, clip, batch_size=4, pad_batches=False)
    inner, sizes = clip.model.encode_image, []

    def counting(images, *args, **kwargs):
        sizes.append(images.shape[0])
        return inner(images, *args, **kwargs)

    monkeypatch.setattr(clip.model, "encode_image", counting)
    padded = local_features(img, masks, clip, batch_size=4, pad_batches=True)
    assert sizes == [4, 4]
    torch.testing.assert_close(padded, plain, atol=1e-5, rtol=0)
    sizes.clear()
    local_features(img, masks, clip, batch_size=4)  # on the CPU the default is not to pad
    assert sizes == [4, 3]


def test_fuse_features():
    g = torch.Generator().manual_seed(0)
    local = F.normalize(torch.randn(4, 8, generator=g), dim=-1)
    context = F.normalize(torch.randn(4, 8, generator=g), dim=-1)
    torch.testing.assert_close(fuse_features(local, context, 0.0), local)
    torch.testing.assert_close(fuse_features(local, context, 1.0), context)
    torch.testing.assert_close(fuse_features(None, context, 1.0), context)  # the cheap mode
    mixed = fuse_features(local, context, 0.2)
    torch.testing.assert_close(mixed, F.normalize(0.2 * context + 0.8 * local, dim=-1))
    torch.testing.assert_close(mixed.norm(dim=1), torch.ones(4))
    with pytest.raises(ValueError, match="compute_local=True"):
        fuse_features(None, context, 0.2)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        fuse_features(local, context, 1.5)


def test_towers_without_dense_map_get_a_clear_error():
    class ViTLike(nn.Module):
        def __init__(self):
            super().__init__()
            self.visual = nn.Linear(3, 4)

    fake = ClipModel(ViTLike(), "ViT-B-16", "random", (224, 224), (0.5,) * 3, (0.5,) * 3, 4)
    with pytest.raises(ContextFeaturesUnsupported, match="alpha 0"):
        context_features(np.zeros((32, 32, 3), np.uint8), torch.zeros(32, 32, dtype=torch.int32), fake)


def test_bad_inputs(clip):
    img = _image(32, 32)
    with pytest.raises(ValueError, match="one resolution"):
        local_features(img, torch.ones(1, 16, 16, dtype=torch.bool), clip)
    with pytest.raises(ValueError, match="uint8"):
        local_features(img.astype(np.float32), torch.ones(1, 32, 32, dtype=torch.bool), clip)
    with pytest.raises(ValueError, match="ids must lie"):
        context_features(img, torch.full((32, 32), 3, dtype=torch.int32), clip, num_masks=2)


def test_batched_boxes_equal_the_per_mask_search():
    g = torch.Generator().manual_seed(3)
    masks = torch.rand(40, 23, 31, generator=g) < torch.rand(40, 1, 1, generator=g) * 0.02
    masks[0] = True  # the whole image
    masks[1] = False
    masks[1, 22, 30] = True  # the last pixel only
    masks[2] = False
    masks[2, 0, 0] = True  # the first pixel only
    masks[3] = False
    masks[3, :, 17] = True  # one full column
    masks[masks.flatten(1).sum(1) == 0, 11, 5] = True  # no mask empty
    boxes = mask_boxes(masks)
    assert boxes.dtype == torch.int64 and boxes.device.type == "cpu"
    assert [tuple(b) for b in boxes.tolist()] == [mask_box(m) for m in masks]
    assert tuple(boxes[3].tolist()) == (17, 0, 18, 23)
    assert mask_boxes(masks[:0]).shape == (0, 4)
    masks[7] = False
    with pytest.raises(ValueError, match="mask 7 .* no pixel"):
        mask_boxes(masks)


@pytest.mark.parametrize("size", [16, (20, 12), 256])
def test_batched_crops_equal_the_per_mask_crops(size):
    g = torch.Generator().manual_seed(5)
    h, w = 57, 83
    image = (torch.rand(3, h, w, generator=g) * 255).to(torch.uint8)
    masks = torch.zeros(24, h, w, dtype=torch.bool)
    for i in range(24):  # random boxes (wide, tall, at the borders), holes inside
        y0, x0 = int(torch.randint(0, h, (1,), generator=g)), int(torch.randint(0, w, (1,), generator=g))
        y1, x1 = int(torch.randint(y0 + 1, h + 1, (1,), generator=g)), int(torch.randint(x0 + 1, w + 1, (1,), generator=g))
        masks[i, y0:y1, x0:x1] = torch.rand(y1 - y0, x1 - x0, generator=g) < 0.7
        masks[i, y0, x0] = True
    masks[0] = False
    masks[0, 3, 4] = True  # one pixel
    masks[1] = True  # the whole image
    masks[2] = False
    masks[2, :, 80:83] = True  # a tall strip at the right border
    ours = mask_crops(image, masks, mask_boxes(masks), size)
    ref = torch.stack([mask_crop_square(image, m, size) for m in masks])
    assert ours.shape == ref.shape and ours.dtype == torch.float32
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=0)
    assert mask_crops(image, masks[:0], mask_boxes(masks[:0]), size).shape[0] == 0


@pytest.mark.slow
def test_bfloat16_encoder_gives_float32_features_close_to_float32(clip):
    """CLIP under bfloat16 autocast (the CUDA default): float32, unit-norm outputs close to the
    float32 reference's, and differing from them (so the autocast really ran)."""
    from oig_nerfstudio.preprocess.precision import resolve_precision

    assert clip.precision == "float32" == resolve_precision("auto", "cpu")
    assert resolve_precision("auto", "cuda") == "bfloat16"
    bf = dataclasses.replace(clip, precision="bfloat16")  # the same weights
    img = _image(64, 96, seed=4)
    masks = torch.zeros(3, 64, 96, dtype=torch.bool)
    masks[0, 5:40, 10:50] = True
    masks[1, 30:64, :] = True
    masks[2, 3:9, 70:90] = True
    mask_map = -torch.ones(64, 96, dtype=torch.int32)
    for i in range(3):
        mask_map[masks[i]] = i
    # One crop only: bfloat16 convolutions are slow on CPUs without bfloat16 units (~15x float32).
    for fn, arg in ((local_features, masks[1:2]), (context_features, mask_map)):
        ref, low = fn(img, arg, clip), fn(img, arg, bf)
        n = arg.shape[0] if arg.dim() == 3 else 3
        assert low.dtype == torch.float32 and low.shape == ref.shape == (n, 640)
        torch.testing.assert_close(low.norm(dim=1), torch.ones(n), atol=1e-5, rtol=0)
        cos = (low * ref).sum(1)
        assert (cos > 0.999).all() and (cos < 1 - 1e-7).any(), (fn.__name__, cos)  # 0.99998 when written
    with pytest.raises(ValueError, match="unknown CLIP precision"):
        load_clip("convnext_base_w", device="cpu", random_weights=True, precision="half")


def test_local_features_encode_without_cudnn_autotuning_and_restore_it(clip, monkeypatch):
    """ns-train turns cuDNN autotuning on; each image's last crop batch has a new size, so the
    crops are encoded with it off, and the setting is given back afterwards."""
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", True)
    seen = []
    encode = clip.model.encode_image
    monkeypatch.setattr(clip.model, "encode_image", lambda x: (seen.append(torch.backends.cudnn.benchmark), encode(x))[1])
    masks = torch.zeros(1, 32, 32, dtype=torch.bool)
    masks[0, 4:20, 6:12] = True
    local_features(_image(32, 32), masks, clip)
    assert seen == [False] and torch.backends.cudnn.benchmark is True
