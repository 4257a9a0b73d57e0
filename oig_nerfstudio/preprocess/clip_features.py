"""Per-mask CLIP language features: local, context-aware and fused (paper Sec. "Context-Aware
Feature Extraction"; docs/method.md, "Preprocessing").

- :func:`local_features` (F_local, LangSplat's crop): zero the pixels outside the mask, crop to the
  mask's box, zero-pad to a centred square, resize to the CLIP model's *own* input size (256 for
  ``convnext_base_w``), normalise with the model's mean/std, encode with the full image encoder,
  L2-normalise. The geometry is the pure function :func:`mask_crop_square` (one mask);
  :func:`mask_crops` builds a whole batch's crops at once (the CUDA path) and is tested against it.
- :func:`context_features` (F_context, the paper's contribution): the image trunk runs once on the
  whole image at preprocessing resolution (aspect kept, zero-padded -- i.e. padded with the mean
  colour -- to a multiple of the trunk's stride), giving the map F_img [D', H', W']; the mask map is
  resized to H' x W' (nearest, sampling each cell's centre pixel), each mask's cells are averaged
  (masked average pooling, Eq. F_mask), and the pooled vector goes through the rest of CLIP's head
  (the trunk's head norm, then the projection: V_proj) into the joint space, L2-normalised.
  A mask that covers no cell centre falls back to area-weighted pooling: every cell weighted by the
  mask's pixel count inside it (its fractional coverage), so every non-empty mask gets a feature
  from exactly the cells it touches. A mask with no pixel at all gets the whole-image feature.
  Nothing is ever NaN.
- :func:`fuse_features` (F_fuse = alpha F_context + (1 - alpha) F_local), renormalised.

Context features need a convolutional trunk with average pooling (open_clip's timm ConvNeXt
towers, which is why the paper picks ConvNeXt); for other towers :func:`context_features` raises
:class:`ContextFeaturesUnsupported` saying to use local features only (alpha = 0).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from oig_nerfstudio.preprocess.gpu_memory import cuda_said, halve_batch
from oig_nerfstudio.preprocess.precision import autocast, resolve_precision
from oig_nerfstudio.preprocess.weights import resolve_clip_weights

ImageLike = Union[np.ndarray, Tensor]


class ContextFeaturesUnsupported(ValueError):
    """The CLIP image tower has no dense feature map that masked pooling can use."""


@dataclass
class ClipModel:
    """An open_clip model with the preprocessing facts the features need."""

    model: nn.Module
    """The open_clip CLIP model (eval mode, frozen)."""
    model_name: str
    """open_clip model name."""
    pretrained: str
    """Pretrained tag, checkpoint file name, or 'random'."""
    input_size: Tuple[int, int]
    """(H, W) the image encoder expects (open_clip's preprocess config; 256 x 256 for convnext_base_w)."""
    mean: Tuple[float, float, float]
    """Per-channel normalisation mean (RGB, images in [0, 1])."""
    std: Tuple[float, float, float]
    """Per-channel normalisation std."""
    embed_dim: int
    """D, the joint embedding size (640 for convnext_base_w)."""
    precision: str = "float32"
    """Resolved image-encoder precision: float32, or bfloat16 (autocast; outputs cast back to float32)."""
    max_crop_batch: Optional[int] = None
    """Cap on crops encoded at once, set when a batch ran out of GPU memory (None: no cap yet)."""

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def autocast(self):
        """The context the image encoder runs in (bfloat16 autocast, or nothing for float32)."""
        return autocast(self.precision, self.device)

    def normalize(self, images: Tensor) -> Tensor:
        """[B, 3, H, W] float in [0, 1] -> normalised with the model's mean/std (same device/dtype)."""
        mean = torch.tensor(self.mean, dtype=images.dtype, device=images.device)[None, :, None, None]
        std = torch.tensor(self.std, dtype=images.dtype, device=images.device)[None, :, None, None]
        return (images - mean) / std


def load_clip(
    model_name: str = "convnext_base_w",
    pretrained: str = "laion2b_s13b_b82k_augreg",
    device: Union[str, torch.device] = "cpu",
    random_weights: bool = False,
    checkpoint: Optional[Path] = None,
    precision: str = "float32",
) -> ClipModel:
    """Build an open_clip model, frozen, in eval mode, on ``device``.

    Args:
        model_name: any open_clip model name (context features need a ConvNeXt-like tower).
        pretrained: open_clip pretrained tag; its weights come from open_clip's usual cache
            (see :mod:`oig_nerfstudio.preprocess.weights`: one clear error within seconds when missing).
        device: where the model goes.
        random_weights: random weights (seeded: the same every time) instead of pretrained ones.
            For tests and benchmarks only; must be asked for explicitly.
        checkpoint: a local open_clip checkpoint file to load instead of the tag's weights.
        precision: image-encoder precision, auto / float32 / bfloat16 (auto: bfloat16 autocast on
            CUDA); the weights stay float32.

    Returns:
        a :class:`ClipModel`.
    """
    import open_clip

    resolved = resolve_precision(precision, device, "CLIP")

    if random_weights and checkpoint is not None:
        raise ValueError("random_weights=True builds CLIP without weights: pass checkpoint=None")
    if random_weights:
        if model_name not in open_clip.list_models():
            raise ValueError(f"open_clip has no model {model_name!r} (see open_clip.list_models())")
        with torch.random.fork_rng(devices=[]):
            torch.random.default_generator.manual_seed(0)  # the CPU stream only (restored): not the GPU's
            model = open_clip.create_model(model_name, pretrained=None)
        tag = "random"
    else:
        src = resolve_clip_weights(model_name, pretrained, checkpoint)
        cfg = src.tag_cfg
        preprocess = {k: cfg[k] for k in ("mean", "std", "interpolation", "resize_mode") if k in cfg}
        model = open_clip.create_model(
            model_name,
            pretrained=str(src.path),
            force_quick_gelu=bool(cfg.get("quick_gelu", False)),
            force_preprocess_cfg=preprocess or None,
        )
        tag = pretrained if checkpoint is None else Path(checkpoint).name
    model = model.to(device).eval()
    model.requires_grad_(False)
    pp = open_clip.get_model_preprocess_cfg(model)
    size = pp.get("size", 224)
    size = (int(size), int(size)) if isinstance(size, (int, float)) else (int(size[0]), int(size[1]))
    embed_dim = int(open_clip.get_model_config(model_name)["embed_dim"])
    return ClipModel(
        model=model,
        model_name=model_name,
        pretrained=tag,
        input_size=size,
        mean=tuple(float(v) for v in pp["mean"]),
        std=tuple(float(v) for v in pp["std"]),
        embed_dim=embed_dim,
        precision=resolved,
    )


def _image_chw(image: ImageLike, device: torch.device) -> Tensor:
    """[H, W, 3] uint8 (numpy/torch) -> [3, H, W] uint8 tensor on device."""
    if isinstance(image, np.ndarray):
        image = torch.from_numpy(np.ascontiguousarray(image))
    if not isinstance(image, Tensor):
        raise TypeError(f"image must be a numpy array or torch tensor, got {type(image).__name__}")
    if image.dim() != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] RGB, got shape {tuple(image.shape)}")
    if image.dtype != torch.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    return image.to(device).permute(2, 0, 1)


def image_to_tensor(image: ImageLike, clip: ClipModel) -> Tensor:
    """The whole image as the trunk sees it for context features (no resize, no padding).

    Args:
        image: [H, W, 3] uint8 RGB.
        clip: the model (for device, mean and std).

    Returns:
        [1, 3, H, W] float32, normalised, on the model's device.
    """
    x = _image_chw(image, clip.device).float()[None] / 255.0
    return clip.normalize(x)


# --------------------------------------------------------------------------------------------------
# Local features (LangSplat's crop)


def mask_box(mask: Tensor) -> Tuple[int, int, int, int]:
    """Tight box of a mask as (x0, y0, x1, y1) with exclusive ends (every mask pixel is inside).

    (LangSplat crops ``[y:y+h, x:x+w]`` from SAM's XYWH box, whose w/h are max - min, one pixel
    short; here the crop holds the whole mask.)

    Args:
        mask: [H, W] bool, not empty.
    """
    ys = torch.nonzero(mask.any(dim=1)).flatten()
    xs = torch.nonzero(mask.any(dim=0)).flatten()
    if ys.numel() == 0:
        raise ValueError("cannot crop an empty mask: it has no pixel")
    return int(xs[0]), int(ys[0]), int(xs[-1]) + 1, int(ys[-1]) + 1


def mask_boxes(masks: Tensor) -> Tensor:
    """Tight boxes of many masks at once, as :func:`mask_box` gives them one by one.

    One pass over the masks on their device and a single transfer to the CPU, instead of two
    nonzero searches (and GPU waits) per mask.

    Args:
        masks: [N, H, W] bool, none empty.

    Returns:
        [N, 4] int64 (x0, y0, x1, y1) on the CPU, exclusive ends.
    """
    n, h, w = masks.shape
    if n == 0:
        return torch.zeros((0, 4), dtype=torch.int64)
    rows = masks.any(dim=2)  # [N, H]
    cols = masks.any(dim=1)  # [N, W]
    # argmax of a bool row gives its first True; on the flipped row, the distance of the last from the end.
    y0 = rows.byte().argmax(dim=1)
    y1 = h - rows.flip(1).byte().argmax(dim=1)
    x0 = cols.byte().argmax(dim=1)
    x1 = w - cols.flip(1).byte().argmax(dim=1)
    boxes = torch.stack([x0, y0, x1, y1, rows.any(dim=1).long()], dim=1).cpu()
    empty = torch.nonzero(boxes[:, 4] == 0).flatten()
    if empty.numel():
        raise ValueError(f"cannot crop an empty mask: mask {int(empty[0])} (of {n}) has no pixel")
    return boxes[:, :4]


def square_pad_geometry(height: int, width: int) -> Tuple[int, int, int]:
    """LangSplat's ``pad_img``: (side, top, left) placing an height x width crop in a centred square."""
    side = max(height, width)
    if height > width:
        return side, 0, (height - width) // 2
    return side, (width - height) // 2, 0


def mask_crop_square(
    image: Tensor, mask: Tensor, size: Union[int, Tuple[int, int]], box: Optional[Tuple[int, int, int, int]] = None
) -> Tensor:
    """One mask's LangSplat crop, resized to the CLIP input size.

    Pixels outside the mask are zeroed, the mask's box is cut out, zero-padded to a centred square
    (:func:`square_pad_geometry`) and resized bilinearly (no antialiasing, like LangSplat's
    ``cv2.resize``) to ``size``.

    Args:
        image: [3, H, W] uint8 (or float) image.
        mask: [H, W] bool, not empty.
        size: output side, or (height, width).
        box: the mask's (x0, y0, x1, y1) if known (:func:`mask_boxes`), else found here.

    Returns:
        [3, size_h, size_w] float32 in [0, 1] (for uint8 input), on the image's device.
    """
    x0, y0, x1, y1 = mask_box(mask) if box is None else (int(v) for v in box)
    crop = image[:, y0:y1, x0:x1].float() * mask[y0:y1, x0:x1].to(image.device)
    h, w = y1 - y0, x1 - x0
    side, top, left = square_pad_geometry(h, w)
    square = F.pad(crop, (left, side - w - left, top, side - h - top))
    out_size = (size, size) if isinstance(size, int) else tuple(size)
    resized = F.interpolate(square[None], size=out_size, mode="bilinear", align_corners=False, antialias=False)[0]
    return resized / 255.0 if image.dtype == torch.uint8 else resized


def _bilinear_taps(side: Tensor, out: int) -> Tuple[Tensor, Tensor, Tensor]:
    """Source taps of ``F.interpolate(mode="bilinear", align_corners=False, antialias=False)`` along
    one axis, per mask: resizing ``side`` pixels to ``out``.

    Args:
        side: [N] input lengths (int64).
        out: output length.

    Returns:
        (i0 [N, out], i1 [N, out], w1 [N, out]): the two input indices and the weight of i1.
    """
    scale = side.float()[:, None] / out
    src = ((torch.arange(out, device=side.device, dtype=torch.float32)[None] + 0.5) * scale - 0.5).clamp_min(0.0)
    i0 = src.long()  # floor, src >= 0
    i1 = torch.minimum(i0 + 1, side[:, None] - 1)
    return i0, i1, src - i0.float()


def mask_crops(image: Tensor, masks: Tensor, boxes: Tensor, size: Union[int, Tuple[int, int]]) -> Tensor:
    """The LangSplat crops of many masks at once: :func:`mask_crop_square` for each, without a
    Python loop over the masks.

    Every output pixel's four bilinear taps (:func:`_bilinear_taps`) are mapped from the padded
    square back into the image through the mask's box; a tap in the padding, or on a pixel outside
    the mask, reads 0, exactly as the zeroed, padded square that :func:`mask_crop_square` resizes.

    Args:
        image: [3, H, W] uint8 (or float) image.
        masks: [N, H, W] bool, none empty, on the image's device.
        boxes: [N, 4] (x0, y0, x1, y1) of the masks (:func:`mask_boxes`).
        size: output side, or (height, width).

    Returns:
        [N, 3, size_h, size_w] float32 (in [0, 1] for uint8 input), on the image's device.
    """
    out_h, out_w = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    n, height, width = masks.shape
    device = image.device
    if n == 0:
        return torch.zeros((0, 3, out_h, out_w), dtype=torch.float32, device=device)
    b = boxes.to(device=device, dtype=torch.int64)
    x0, y0 = b[:, 0], b[:, 1]
    h, w = b[:, 3] - y0, b[:, 2] - x0
    side = torch.maximum(h, w)
    top = torch.where(h > w, torch.zeros_like(h), (w - h) // 2)  # square_pad_geometry
    left = torch.where(h > w, (h - w) // 2, torch.zeros_like(w))

    def to_image(i: Tensor, offset: Tensor, length: Tensor, start: Tensor, limit: int) -> Tuple[Tensor, Tensor]:
        c = i - offset[:, None]  # square -> crop coordinate
        inside = (c >= 0) & (c < length[:, None])
        return (c + start[:, None]).clamp(0, limit - 1), inside

    ya, yb, wy = _bilinear_taps(side, out_h)
    xa, xb, wx = _bilinear_taps(side, out_w)
    rows = [to_image(i, top, h, y0, height) for i in (ya, yb)]
    cols = [to_image(i, left, w, x0, width) for i in (xa, xb)]
    pixels = image.reshape(image.shape[0], -1).float()  # [3, H W]
    flat_masks = masks.reshape(n, -1)

    def tap(r: Tuple[Tensor, Tensor], c: Tuple[Tensor, Tensor]) -> Tensor:
        index = (r[0][:, :, None] * width + c[0][:, None, :]).reshape(n, -1)  # [N, out_h out_w]
        keep = flat_masks.gather(1, index) & (r[1][:, :, None] & c[1][:, None, :]).reshape(n, -1)
        return (pixels[:, index] * keep).reshape(-1, n, out_h, out_w)  # [3, N, out_h, out_w]

    wy, wx = wy[None, :, :, None], wx[None, :, None, :]
    top_row = (1 - wx) * tap(rows[0], cols[0]) + wx * tap(rows[0], cols[1])
    bottom_row = (1 - wx) * tap(rows[1], cols[0]) + wx * tap(rows[1], cols[1])
    crops = ((1 - wy) * top_row + wy * bottom_row).permute(1, 0, 2, 3).contiguous()
    return crops / 255.0 if image.dtype == torch.uint8 else crops


def _check_masks(masks: Tensor, height: int, width: int) -> Tensor:
    if not isinstance(masks, Tensor) or masks.dim() != 3:
        raise ValueError(f"masks must be a [N, H, W] bool tensor, got {getattr(masks, 'shape', type(masks))}")
    if tuple(masks.shape[1:]) != (height, width):
        raise ValueError(f"masks are {tuple(masks.shape[1:])} but the image is {(height, width)}: give both at one resolution")
    return masks if masks.dtype == torch.bool else masks != 0


def crop_batches(
    image: Tensor, masks: Tensor, size: Union[int, Tuple[int, int]], batch_size: int, batched: bool
) -> Iterator[Tuple[int, Tensor]]:
    """The crops :func:`local_features` encodes, batch by batch: (first mask index, [B, 3, h, w]).

    Boxes come from one pass over all masks (:func:`mask_boxes`); each batch is built at once
    (:func:`mask_crops`) when ``batched``, else mask by mask (:func:`mask_crop_square`).

    Args:
        image: [3, H, W] uint8 image; masks: [N, H, W] bool on its device, none empty.
        size: the crops' (height, width) or side; batch_size: masks per batch.
        batched: build a batch's crops at once (cheap on a GPU) or one by one (cheaper on a CPU).
    """
    n = masks.shape[0]
    boxes = mask_boxes(masks)
    for start in range(0, n, batch_size):
        end = min(n, start + batch_size)
        yield start, _crops(image, masks, boxes, start, end, size, batched)


def _crops(
    image: Tensor, masks: Tensor, boxes: Tensor, start: int, end: int, size: Union[int, Tuple[int, int]], batched: bool
) -> Tensor:
    """Crops of masks[start:end] (boxes from :func:`mask_boxes`): [end - start, 3, h, w]."""
    if batched:
        return mask_crops(image, masks[start:end], boxes[start:end], size)
    box_list = boxes[start:end].tolist()
    return torch.stack([mask_crop_square(image, masks[i], size, box_list[i - start]) for i in range(start, end)])


@contextlib.contextmanager
def _without_cudnn_autotuning():
    """cuDNN's per-shape autotuning off for a while (ns-train switches it on globally): the last
    crop batch of every image has another size, and each new size would be autotuned again."""
    previous = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = False
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = previous


def crop_bucket(count: int, limit: int) -> int:
    """The batch size a batch of ``count`` crops is padded to: the next power of two, at most ``limit``.

    The number of masks changes from image to image, so unpadded batches give the encoder a new shape
    almost every image, and each new shape is thought to cost cuDNN new plans for all of the
    encoder's convolutions: a batch of a new shape takes far longer than one of a shape already met
    (docs/benchmarks.md). Padded to these buckets, a process meets at most log2(limit) + 2 shapes
    and wastes under half of each last batch.
    """
    if count < 1 or limit < 1:
        raise ValueError(f"crop_bucket needs count >= 1 and limit >= 1, got {count}, {limit}")
    return min(1 << (count - 1).bit_length(), max(limit, count))


@torch.no_grad()
def local_features(
    image: ImageLike,
    masks: Tensor,
    clip: ClipModel,
    batch_size: int = 64,
    batched_crops: Optional[bool] = None,
    pad_batches: Optional[bool] = None,
) -> Tensor:
    """F_local: each mask's LangSplat crop through the full CLIP image encoder.

    Args:
        image: [H, W, 3] uint8 RGB.
        masks: [N, H, W] bool masks, none empty.
        clip: the CLIP model (its own input size, mean and std are used).
        batch_size: crops encoded at once.
        batched_crops: build each batch's crops at once (:func:`mask_crops`, gathers: cheap on a
            GPU) instead of mask by mask (:func:`mask_crop_square`, cheaper on a CPU); None: on CUDA.
            Both give the same crops to float rounding.
        pad_batches: pad each batch with blank crops to :func:`crop_bucket`'s size, so that the encoder
            sees few distinct shapes (each new one costs cuDNN its plans); None: on CUDA. The
            features are the same to float rounding (the encoder treats crops independently).

    Returns:
        [N, D] float32 L2-normalised, on the model's device.

    The crops are those of :func:`crop_batches` (the boxes of all masks found in one pass, so
    nothing waits on the GPU per mask); the encoder runs in ``clip.precision`` (crops are built in
    float32), with cuDNN's autotuning off (:func:`_without_cudnn_autotuning`). A batch that runs
    out of GPU memory is encoded again in halves, and ``clip.max_crop_batch`` keeps the smaller
    size for later images (a warning says so).
    """
    device = clip.device
    img = _image_chw(image, device)
    masks = _check_masks(masks, img.shape[1], img.shape[2]).to(device)
    n = masks.shape[0]
    batched = device.type == "cuda" if batched_crops is None else bool(batched_crops)
    pad = device.type == "cuda" if pad_batches is None else bool(pad_batches)
    out = torch.zeros((n, clip.embed_dim), dtype=torch.float32, device=device)
    if n == 0:
        return out
    boxes = mask_boxes(masks)
    start = 0
    with _without_cudnn_autotuning():
        while start < n:
            size = batch_size if clip.max_crop_batch is None else min(batch_size, clip.max_crop_batch)
            end = min(n, start + size)
            emb, out_of_memory = None, ""
            try:
                crops = clip.normalize(_crops(img, masks, boxes, start, end, clip.input_size, batched))
                bucket = crop_bucket(end - start, size) if pad else end - start
                if bucket > end - start:  # blank crops: the encoder sees one of few shapes
                    crops = torch.cat([crops, crops.new_zeros((bucket - (end - start), *crops.shape[1:]))])
                with clip.autocast():
                    emb = clip.model.encode_image(crops)[: end - start]
            except torch.cuda.OutOfMemoryError as err:  # (handled below, once the failed batch is freed)
                out_of_memory = cuda_said(err)
                crops = None
            if emb is None:  # capped for the model's life: the features change by float rounding at most
                clip.max_crop_batch = halve_batch(
                    end - start, "CLIP's image encoder", "crop", "clip_batch_size",
                    "free GPU memory (other processes) or use a smaller open_clip model (clip_model)", out_of_memory,
                    stacklevel=3,  # the caller of local_features (past its no_grad wrapper)
                )
                continue  # the same masks again, in smaller batches
            out[start:end] = F.normalize(emb.float(), dim=-1)
            start = end
    return out


def local_features_reference(image: np.ndarray, masks: np.ndarray, clip: ClipModel) -> Tensor:
    """Reference of :func:`local_features`: LangSplat's NumPy crop (``get_seg_img`` + ``pad_img``)
    with the full box, then the same resize, one crop at a time.

    Args:
        image: [H, W, 3] uint8; masks: [N, H, W] bool.

    Returns:
        [N, D] float32 on the model's device.
    """
    feats = []
    for mask in masks:
        img = image.copy()
        img[~mask] = 0
        ys, xs = np.nonzero(mask)
        seg = img[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]
        h, w, _ = seg.shape
        side = max(h, w)
        pad = np.zeros((side, side, 3), dtype=np.uint8)
        if h > w:
            pad[:, (h - w) // 2 : (h - w) // 2 + w] = seg
        else:
            pad[(w - h) // 2 : (w - h) // 2 + h, :] = seg
        x = torch.from_numpy(pad).permute(2, 0, 1).float()[None].to(clip.device)
        x = F.interpolate(x, size=clip.input_size, mode="bilinear", align_corners=False, antialias=False) / 255.0
        with torch.no_grad():
            feats.append(F.normalize(clip.model.encode_image(clip.normalize(x)).float(), dim=-1)[0])
    if not feats:
        return torch.zeros((0, clip.embed_dim), device=clip.device)
    return torch.stack(feats)


# --------------------------------------------------------------------------------------------------
# Context features (masked average pooling of the dense trunk features)


@dataclass
class DenseTower:
    """The pieces of a CLIP image tower that context features use."""

    trunk: nn.Module
    """timm trunk: ``forward_features`` gives [B, D', H', W']."""
    head: nn.Module
    """open_clip's projection head after the trunk's own (pool + norm) head."""
    stride: int
    """Input pixels per feature-map cell."""


def dense_tower(clip: ClipModel) -> DenseTower:
    """The trunk/head split of a convolutional open_clip tower, or a clear error.

    Raises:
        ContextFeaturesUnsupported: for towers without a dense, average-pooled feature map
            (ViTs, ModifiedResNet's attention pooling, timm towers with attention pooling).
    """
    visual = clip.model.visual
    advice = (
        f"context features need a convolutional CLIP (a ConvNeXt tower such as open_clip's "
        f"convnext_base_w); open_clip model {clip.model_name!r} has a {type(visual).__name__} image tower "
        f"without an average-pooled dense feature map. Use --alpha 0 (local features only) with this model, "
        f"with context features switched off (compute_context=False)."
    )
    trunk = getattr(visual, "trunk", None)
    head = getattr(visual, "head", None)
    if trunk is None or head is None or not hasattr(trunk, "forward_features") or not hasattr(trunk, "forward_head"):
        raise ContextFeaturesUnsupported(advice)
    if any(name == "pool" for name, _ in head.named_children()):  # attention pooling in open_clip's head
        raise ContextFeaturesUnsupported(advice)
    pools = [m for m in trunk.modules() if type(m).__name__ == "SelectAdaptivePool2d"]
    if not pools or any(getattr(p, "pool_type", "") != "avg" for p in pools):
        raise ContextFeaturesUnsupported(advice)
    info = getattr(trunk, "feature_info", None)
    stride = 32
    if info:
        last = info[-1]
        stride = int(last["reduction"] if isinstance(last, dict) else getattr(last, "reduction", 32))
    return DenseTower(trunk=trunk, head=head, stride=stride)


def _pool_to_embedding(tower: DenseTower, pooled: Tensor) -> Tensor:
    """V_proj: pooled trunk features [N, D'] -> joint-space embeddings [N, D] (not normalised)."""
    x = tower.trunk.forward_head(pooled[:, :, None, None], pre_logits=True)
    return tower.head(x)


def _cell_index(height: int, width: int, fh: int, fw: int, device: torch.device) -> Tensor:
    """[H * W] feature-map cell of every pixel of a (padded) H x W image."""
    ys = torch.arange(height, device=device) * fh // height
    xs = torch.arange(width, device=device) * fw // width
    return (ys[:, None] * fw + xs[None, :]).reshape(-1)


@torch.no_grad()
def context_features(
    image: ImageLike,
    masks: Tensor,
    clip: ClipModel,
    num_masks: Optional[int] = None,
) -> Tensor:
    """F_context: masked average pooling of the trunk's feature map of the whole image.

    Args:
        image: [H, W, 3] uint8 RGB at preprocessing resolution.
        masks: either the mask map [H, W] int (-1 = none, ids 0..N-1; the paper's M_t) or
            [N, H, W] bool masks (may overlap).
        clip: a CLIP model with a convolutional tower (:func:`dense_tower`).
        num_masks: N for a mask map (default: its largest id + 1).

    Returns:
        [N, D] float32 L2-normalised, on the model's device.
    """
    tower = dense_tower(clip)
    device = clip.device
    x = image_to_tensor(image, clip)
    _, _, h, w = x.shape
    s = tower.stride
    hp, wp = -(-h // s) * s, -(-w // s) * s
    x = F.pad(x, (0, wp - w, 0, hp - h))  # zeros = the mean colour after normalisation
    with clip.autocast():  # the trunk in clip.precision; pooling and the head in float32
        fmap = tower.trunk.forward_features(x)
    if fmap.dim() != 4:
        raise ContextFeaturesUnsupported(f"the trunk of {clip.model_name!r} gave features of shape {tuple(fmap.shape)}, not [B, C, H, W]")
    _, channels, fh, fw = fmap.shape
    cells = fmap[0].reshape(channels, fh * fw).T.float()  # [h' w', D']
    cell_of_pixel = _cell_index(hp, wp, fh, fw, device)

    if masks.dim() == 2:
        if tuple(masks.shape) != (h, w):
            raise ValueError(f"mask map is {tuple(masks.shape)} but the image is {(h, w)}")
        mask_map = masks.to(device).long()
        n = int(mask_map.max()) + 1 if num_masks is None else int(num_masks)
        if int(mask_map.max()) >= n or int(mask_map.min()) < -1:
            raise ValueError(f"mask map ids must lie in -1..{n - 1}, got {int(mask_map.min())}..{int(mask_map.max())}")
        padded = F.pad(mask_map, (0, wp - w, 0, hp - h), value=-1)
        small = F.interpolate(padded[None, None].float(), size=(fh, fw), mode="nearest-exact")[0, 0].long().reshape(-1)
        weights = torch.zeros((n, fh * fw), dtype=torch.float32, device=device)
        hit = small >= 0
        weights[small[hit], torch.nonzero(hit).flatten()] = 1.0
        flat = padded.reshape(-1)
        inside = flat >= 0
        coverage = torch.bincount(flat[inside] * (fh * fw) + cell_of_pixel[inside], minlength=n * fh * fw)
        coverage = coverage[: n * fh * fw].reshape(n, fh * fw).float()
    else:
        bool_masks = _check_masks(masks, h, w).to(device)
        n = bool_masks.shape[0]
        weights = torch.zeros((n, fh * fw), dtype=torch.float32, device=device)
        coverage = torch.zeros((n, fh * fw), dtype=torch.float32, device=device)
        for start in range(0, n, 16):
            part = F.pad(bool_masks[start : start + 16].float(), (0, wp - w, 0, hp - h))
            small = F.interpolate(part[:, None], size=(fh, fw), mode="nearest-exact")[:, 0]
            weights[start : start + part.shape[0]] = small.reshape(part.shape[0], -1)
            for k in range(part.shape[0]):
                pix = part[k].reshape(-1) > 0
                coverage[start + k] = torch.bincount(cell_of_pixel[pix], minlength=fh * fw).float()

    if n == 0:
        return torch.zeros((0, clip.embed_dim), dtype=torch.float32, device=device)
    vanished = weights.sum(1) == 0
    weights[vanished] = coverage[vanished]  # area-weighted pooling for masks missing every cell centre
    empty = weights.sum(1) == 0
    weights[empty] = 1.0  # a mask without a single pixel: the whole-image feature
    pooled = (weights @ cells) / weights.sum(1, keepdim=True)
    return F.normalize(_pool_to_embedding(tower, pooled).float(), dim=-1)


def context_features_reference(image: np.ndarray, mask_map: np.ndarray, clip: ClipModel) -> Tensor:
    """Reference of :func:`context_features` for a mask map: per-mask Python loops over the cells.

    Args:
        image: [H, W, 3] uint8; mask_map: [H, W] int (-1 none).

    Returns:
        [N, D] float32 on the model's device, N = mask_map.max() + 1.
    """
    tower = dense_tower(clip)
    x = image_to_tensor(image, clip)
    _, _, h, w = x.shape
    s = tower.stride
    hp, wp = -(-h // s) * s, -(-w // s) * s
    with torch.no_grad():
        fmap = tower.trunk.forward_features(F.pad(x, (0, wp - w, 0, hp - h)))[0].float()
    _, fh, fw = fmap.shape
    padded = np.full((hp, wp), -1, dtype=np.int64)
    padded[:h, :w] = mask_map
    feats = []
    for i in range(int(mask_map.max()) + 1):
        total, weight = torch.zeros(fmap.shape[0], device=fmap.device), 0.0
        for cy in range(fh):
            for cx in range(fw):
                # nearest-exact: the pixel at floor((cell + 0.5) * scale)
                py, px = int((cy + 0.5) * hp / fh), int((cx + 0.5) * wp / fw)
                if padded[py, px] == i:
                    total += fmap[:, cy, cx]
                    weight += 1.0
        if weight == 0:
            for cy in range(fh):
                for cx in range(fw):
                    cell = padded[cy * hp // fh : (cy + 1) * hp // fh, cx * wp // fw : (cx + 1) * wp // fw]
                    c = float((cell == i).sum())
                    total += c * fmap[:, cy, cx]
                    weight += c
        if weight == 0:
            total, weight = fmap.sum((1, 2)), float(fh * fw)
        feats.append(total / weight)
    if not feats:
        return torch.zeros((0, clip.embed_dim), device=clip.device)
    with torch.no_grad():
        return F.normalize(_pool_to_embedding(tower, torch.stack(feats)).float(), dim=-1)


# --------------------------------------------------------------------------------------------------


def fuse_features(local: Optional[Tensor], context: Optional[Tensor], alpha: float) -> Tensor:
    """F_fuse = alpha * F_context + (1 - alpha) * F_local, L2-renormalised.

    The paper does not say whether the fused vector is renormalised; it is here, since everything
    downstream compares features by cosine. alpha = 0 returns the local features, alpha = 1 the
    context features (the cheap mode, which needs no local features at all).

    Args:
        local: [N, D] F_local (may be None when alpha == 1).
        context: [N, D] F_context (may be None when alpha == 0).
        alpha: weight of the context features, in [0, 1].

    Returns:
        [N, D] float32, unit norm (a zero vector only if the two inputs cancel exactly).
    """
    alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    if alpha == 1.0:
        if context is None:
            raise ValueError("alpha = 1 uses context features only, but none were computed (compute_context=False)")
        return F.normalize(context.float(), dim=-1)
    if alpha == 0.0:
        if local is None:
            raise ValueError("alpha = 0 uses local features only, but none were computed (compute_local=False)")
        return F.normalize(local.float(), dim=-1)
    if local is None or context is None:
        missing = "local" if local is None else "context"
        raise ValueError(
            f"alpha = {alpha} fuses local and context features, but no {missing} features were computed: "
            f"preprocess with compute_{missing}=True (the cache then keeps both)"
        )
    if local.shape != context.shape:
        raise ValueError(f"local {tuple(local.shape)} and context {tuple(context.shape)} features differ in shape")
    return F.normalize(alpha * context.float() + (1.0 - alpha) * local.float(), dim=-1)


__all__ = [
    "ClipModel",
    "ContextFeaturesUnsupported",
    "DenseTower",
    "context_features",
    "context_features_reference",
    "crop_batches",
    "dense_tower",
    "fuse_features",
    "image_to_tensor",
    "load_clip",
    "local_features",
    "local_features_reference",
    "mask_box",
    "mask_boxes",
    "mask_crops",
    "mask_crop_square",
    "square_pad_geometry",
]
