"""Tests of oig_nerfstudio.preprocess.sam_decoder: the point-prompt decoder against SAM's stock decoder.

Random weights (the decoder's architecture, not its training, is what is compared); the image
embeddings are random too.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oig_nerfstudio.preprocess.sam_decoder import decode_point_prompts
from oig_nerfstudio.preprocess.sam_masks import SamMaskConfig, SamMaskGenerator
from oig_test_helpers import random_sam

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # (see conftest)


def _inputs(sam, num_prompts: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    dim = sam.prompt_encoder.embed_dim
    h, w = sam.prompt_encoder.image_embedding_size
    emb = torch.randn(1, dim, h, w, generator=g)
    size = sam.prompt_encoder.input_image_size[0]
    points = torch.rand(num_prompts, 1, 2, generator=g) * size
    labels = torch.ones(num_prompts, 1, dtype=torch.int)
    sparse, dense = sam.prompt_encoder(points=(points, labels), boxes=None, masks=None)
    return emb, sam.prompt_encoder.get_dense_pe(), sparse, dense


def _stock(sam, emb, pe, sparse, dense):
    """SAM's own decoder call, with the prompt encoder's dense output as it is (one row per prompt)."""
    return sam.mask_decoder(
        image_embeddings=emb, image_pe=pe, sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense,
        multimask_output=True,
    )


@pytest.mark.parametrize("num_prompts", [1, 7])
def test_equals_the_stock_decoder(num_prompts):
    sam = random_sam()
    emb, pe, sparse, dense = _inputs(sam, num_prompts)
    with torch.no_grad():
        ref_low, ref_iou = _stock(sam, emb, pe, sparse, dense)
        low, iou = decode_point_prompts(sam.mask_decoder, emb, pe, sparse, dense[:1])
    assert low.shape == ref_low.shape == (num_prompts, 3, 64, 64) and iou.shape == ref_iou.shape == (num_prompts, 3)
    torch.testing.assert_close(low, ref_low, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(iou, ref_iou, rtol=1e-5, atol=1e-5)
    assert ref_low.std() > 0
    if num_prompts > 1:  # the prompts' outputs differ, so a broadcast slip would show
        assert (ref_low[0] - ref_low[-1]).abs().max() > 1e-3


def test_equals_the_stock_decoder_at_sam_size():
    """SAM's own decoder sizes (256 channels, 8 heads, a 64 x 64 image grid; the same for vit_b/l/h)."""
    sam = random_sam(dim=256, grid=64)
    emb, pe, sparse, dense = _inputs(sam, 3)
    with torch.no_grad():
        ref = _stock(sam, emb, pe, sparse, dense)
        out = decode_point_prompts(sam.mask_decoder, emb, pe, sparse, dense[:1])
    assert out[0].shape == (3, 3, 256, 256)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_a_replaced_forward_is_called_as_it_is():
    sam = random_sam()
    emb, pe, sparse, dense = _inputs(sam, 4)
    calls = []

    def marked(**kwargs):
        calls.append(kwargs["dense_prompt_embeddings"].shape)
        return torch.zeros(4, 3, 64, 64), torch.ones(4, 3)

    sam.mask_decoder.forward = marked
    low, iou = decode_point_prompts(sam.mask_decoder, emb, pe, sparse, dense[:1])
    assert calls == [dense.shape] and torch.equal(low, torch.zeros(4, 3, 64, 64)) and torch.equal(iou, torch.ones(4, 3))


def test_rejects_a_batch_of_images():
    sam = random_sam()
    emb, pe, sparse, dense = _inputs(sam, 2)
    with pytest.raises(ValueError, match="one image"):
        decode_point_prompts(sam.mask_decoder, emb.expand(2, -1, -1, -1), pe, sparse, dense[:1])


def test_the_generator_gives_the_same_candidates_through_either_decoder_path(monkeypatch):
    """The generator's wiring (one dense row, slot order, autocast): its masks with the shared path
    equal those with the stock decoder call (filters off so random weights keep masks)."""
    import oig_nerfstudio.preprocess.sam_masks as sam_masks

    sam = random_sam()
    image = (np.random.default_rng(0).random((60, 80, 3)) * 255).astype(np.uint8)
    config = SamMaskConfig(points_per_side=4, pred_iou_thresh=0.0, stability_score_thresh=0.0, crop_n_layers=0,
                           min_mask_region_area=0, box_nms_thresh=1.0)
    shared = SamMaskGenerator(sam, config).generate(image, ("default",))["default"]

    def stock(decoder, image_embeddings, image_pe, sparse_prompt_embeddings, dense_prompt_embedding):
        n = sparse_prompt_embeddings.shape[0]
        return decoder(image_embeddings=image_embeddings, image_pe=image_pe, sparse_prompt_embeddings=sparse_prompt_embeddings,
                       dense_prompt_embeddings=dense_prompt_embedding.expand(n, -1, -1, -1), multimask_output=True)

    monkeypatch.setattr(sam_masks, "decode_point_prompts", stock)
    ref = SamMaskGenerator(sam, config).generate(image, ("default",))["default"]
    assert len(ref) > 0 and len(shared) == len(ref)
    assert torch.equal(shared.masks, ref.masks)
    torch.testing.assert_close(shared.predicted_iou, ref.predicted_iou)


def test_equals_the_stock_decoder_under_bfloat16_autocast():
    """The generator's bfloat16 decoder option wraps this function in autocast: same ops, same rounding."""
    sam = random_sam()
    emb, pe, sparse, dense = _inputs(sam, 5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        ref = _stock(sam, emb, pe, sparse, dense)
        out = decode_point_prompts(sam.mask_decoder, emb, pe, sparse, dense[:1])
    assert out[0].dtype == ref[0].dtype == torch.bfloat16
    for a, b in zip(out, ref):
        torch.testing.assert_close(a.float(), b.float(), rtol=2e-2, atol=2e-2)
