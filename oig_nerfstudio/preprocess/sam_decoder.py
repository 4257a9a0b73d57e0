"""SAM's mask decoder for a batch of point prompts on one image, its first layer's image side computed once.

Stock ``MaskDecoder.predict_masks`` repeats the image embedding and its positional encoding once per
prompt (``repeat_interleave``) before the two-way transformer. For point prompts without a mask
input, the dense prompt embedding is the same for every prompt too, so the first transformer layer
sees the same image tokens for all of them: its three image-side projections (the keys and values
of the token-to-image attention, the queries of the image-to-token attention) are computed once
here and broadcast. From the first layer's update of the image tokens on, each prompt has its own.

:func:`decode_point_prompts` runs the decoder's own modules in the stock order; only the batch
dimension of the image-side tensors differs (1 instead of the prompt count), which torch's
broadcasting handles. It returns what ``mask_decoder(..., multimask_output=True)`` returns;
``tests/test_sam_decoder.py`` checks it against the stock decoder, in float32 and under bfloat16
autocast. A decoder of another class (a subclass with its own forward), or one whose forward was
replaced or hooked, is called as it is, with the dense embedding repeated. The saving is in the
transformer (the output upscaling is unchanged); ``benchmarks/bench.py sam_decoder`` times both,
on the CPU or a GPU (docs/benchmarks.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Tuple

import torch
from torch import Tensor

if TYPE_CHECKING:  # segment_anything is imported lazily
    from segment_anything.modeling.mask_decoder import MaskDecoder


def decode_point_prompts(
    decoder: "MaskDecoder",
    image_embeddings: Tensor,
    image_pe: Tensor,
    sparse_prompt_embeddings: Tensor,
    dense_prompt_embedding: Tensor,
) -> Tuple[Tensor, Tensor]:
    """Multimask output of SAM's mask decoder for B point prompts on one image.

    Args:
        decoder: ``sam.mask_decoder``.
        image_embeddings: [1, C, h, w] the image encoder's output for the one image.
        image_pe: [1, C, h, w] the dense positional encoding (``prompt_encoder.get_dense_pe()``).
        sparse_prompt_embeddings: [B, T, C] the prompt encoder's point embeddings.
        dense_prompt_embedding: [1, C, h, w] the dense prompt embedding shared by all prompts (with
            points only, ``masks=None``, the prompt encoder's dense output is one row repeated).

    Returns:
        low-resolution mask logits [B, 3, 4h, 4w] and predicted IoUs [B, 3] of the three multimask
        output slots, as ``decoder(..., multimask_output=True)`` returns them.
    """
    for name, t in (("image_embeddings", image_embeddings), ("image_pe", image_pe), ("dense_prompt_embedding", dense_prompt_embedding)):
        if t.dim() != 4 or t.shape[0] != 1:
            raise ValueError(f"{name} must be [1, C, h, w] (one image, shared by every prompt); got {tuple(t.shape)}")
    num_prompts = sparse_prompt_embeddings.shape[0]
    if not _is_stock_decoder(decoder):  # a subclass or a wrapped forward keeps its own semantics
        return decoder(
            image_embeddings=image_embeddings,
            image_pe=image_pe,
            sparse_prompt_embeddings=sparse_prompt_embeddings,
            dense_prompt_embeddings=dense_prompt_embedding.expand(num_prompts, -1, -1, -1),
            multimask_output=True,
        )
    output_tokens = torch.cat([decoder.iou_token.weight, decoder.mask_tokens.weight], dim=0)
    output_tokens = output_tokens.unsqueeze(0).expand(num_prompts, -1, -1)
    tokens = torch.cat((output_tokens, sparse_prompt_embeddings), dim=1)

    src = image_embeddings + dense_prompt_embedding  # [1, C, h, w]: the same for every prompt
    _, c, h, w = src.shape
    # The transformer flattens the image to [1, hw, C] tokens; the first layer's image-side
    # projections run once on them, its image-to-token update makes them [B, hw, C].
    hs, keys = decoder.transformer(src, image_pe, tokens)
    keys = keys.expand(num_prompts, -1, -1)  # (already [B, hw, C] unless the transformer had no layers)
    iou_token_out = hs[:, 0, :]
    mask_tokens_out = hs[:, 1 : 1 + decoder.num_mask_tokens, :]

    upscaled = decoder.output_upscaling(keys.transpose(1, 2).reshape(num_prompts, c, h, w))
    hyper_in = torch.stack(
        [decoder.output_hypernetworks_mlps[i](mask_tokens_out[:, i, :]) for i in range(decoder.num_mask_tokens)], dim=1
    )
    _, c_up, h_up, w_up = upscaled.shape
    masks = (hyper_in @ upscaled.view(num_prompts, c_up, h_up * w_up)).view(num_prompts, -1, h_up, w_up)
    iou_pred = decoder.iou_prediction_head(iou_token_out)
    return masks[:, 1:, :, :], iou_pred[:, 1:]  # slot 0 is the single-mask output


def _is_stock_decoder(decoder: "MaskDecoder") -> bool:
    """Whether ``decoder`` is segment-anything's own ``MaskDecoder``, its forward not replaced."""
    from segment_anything.modeling.mask_decoder import MaskDecoder

    return type(decoder) is MaskDecoder and "forward" not in vars(decoder) and not decoder._forward_hooks \
        and not decoder._forward_pre_hooks
