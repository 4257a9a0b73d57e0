"""SAM automatic masks split into LangSplat's levels (docs/method.md, "Preprocessing").

LangSplat's modified ``SamAutomaticMaskGenerator`` keeps the mask decoder's three multimask output
slots apart: slot 0 / 1 / 2 give the levels ``s`` / ``m`` / ``l`` (sub-part / part / whole), and
``default`` is all three slots together, as the stock generator returns them. Each level then runs
the stock pipeline on its own: predicted-IoU filter, stability filter, crop-edge filter, box NMS
inside each crop, box NMS across crops (preferring smaller crops), small-region clean-up
(``min_mask_region_area``) with its own box NMS, and finally LangSplat's mask NMS
(:mod:`oig_nerfstudio.preprocess.mask_nms`).

:class:`SamMaskGenerator` computes exactly what that generator computes (same masks, scores and
order; ``tests/test_sam_masks.py`` checks it against the stock generator), but:

- masks stay torch tensors on the model's device; no RLE encoding, no per-mask Python loop except
  the OpenCV connected components of the small-region step;
- candidates failing the predicted-IoU filter are never upsampled; only the low-resolution logits
  of candidates that pass every per-mask filter are kept, and full-resolution masks are rebuilt
  (bit-identically) only for the masks that survive the box NMS steps;
- the small-region step runs only on those survivors, shared between levels, in a thread pool;
- the mask decoder's first layer runs its image side once for all prompts, not once per prompt
  (:mod:`oig_nerfstudio.preprocess.sam_decoder`);
- only the requested levels are computed (``level="whole"`` decodes slot 2 only);
- an image where nothing survives gives zero masks instead of the stock generator's IndexError.

Public pieces: :func:`build_sam`, :class:`SamMaskConfig`, :class:`SamMaskGenerator`,
:class:`LevelMasks`, :func:`level_key`, :func:`masks_to_id_map` (+ its reference
:func:`masks_to_id_map_reference`), :func:`compact_id_map`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, List, Literal, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from oig_nerfstudio.preprocess.gpu_memory import cuda_said, halve_batch
from oig_nerfstudio.preprocess.mask_nms import mask_nms, select_kept
from oig_nerfstudio.preprocess.precision import Precision, autocast, resolve_precision
from oig_nerfstudio.preprocess.sam_decoder import decode_point_prompts
from oig_nerfstudio.preprocess.weights import resolve_sam_checkpoint

if TYPE_CHECKING:  # segment_anything is imported lazily
    from segment_anything.modeling import Sam

SamModelType = Literal["vit_h", "vit_l", "vit_b"]
MaskLevel = Literal["whole", "part", "subpart", "all"]
"""User-facing level names: ``whole`` = LangSplat ``l`` (the paper's level 3), ``part`` = ``m``,
``subpart`` = ``s``, ``all`` = ``default`` (every slot merged; what the official scripts use on
ScanNet)."""

LEVEL_KEYS: Dict[str, str] = {"whole": "l", "part": "m", "subpart": "s", "all": "default"}
"""User-facing level name -> LangSplat's level key."""
LANGSPLAT_LEVELS: Tuple[str, ...] = ("default", "s", "m", "l")
"""LangSplat's level keys in the order of the rows of its ``_s.npy`` files."""
_LEVEL_SLOTS: Dict[str, Tuple[int, ...]] = {"default": (0, 1, 2), "s": (0,), "m": (1,), "l": (2,)}

PaintOrder = Literal["area_desc", "given"]


def level_key(level: str) -> str:
    """LangSplat level key (``default``/``s``/``m``/``l``) of a user level name or of a key itself."""
    if level in LEVEL_KEYS:
        return LEVEL_KEYS[level]
    if level in _LEVEL_SLOTS:
        return level
    raise ValueError(
        f"unknown mask level {level!r}: use one of {list(LEVEL_KEYS)} (or LangSplat's {list(LANGSPLAT_LEVELS)})"
    )


@dataclass
class SamMaskConfig:
    """SAM automatic mask generation and mask NMS settings (LangSplat's values by default)."""

    points_per_side: int = 32
    """Point prompts per side of the grid on the whole image (crop layer n: divided by the downscale factor**n)."""
    points_per_batch: Optional[int] = None
    """Point prompts decoded at once (speed and memory; results alike up to float rounding): None = 256 on CUDA (halved if it runs out of memory), SAM's 64 elsewhere."""
    encoder_precision: Precision = "auto"
    """SAM image encoder precision: auto = bfloat16 autocast on CUDA and float32 elsewhere; float32 is the reference's."""
    decoder_precision: Precision = "float32"
    """SAM mask decoder precision (5 x 32 x 32 prompts per image; positional encodings stay float32): float32 (the reference's), bfloat16 autocast, or auto (bfloat16 on CUDA)."""
    pred_iou_thresh: float = 0.7
    """Drop masks whose predicted IoU is not above this (0 disables)."""
    stability_score_thresh: float = 0.85
    """Drop masks whose stability score is below this (0 disables)."""
    stability_score_offset: float = 1.0
    """Logit offset of the two thresholds whose masks' IoU is the stability score."""
    box_nms_thresh: float = 0.7
    """Box IoU above which a mask is a duplicate of a better one inside one crop."""
    crop_n_layers: int = 1
    """Extra crop layers (layer i has (2**i)**2 crops); each crop costs one SAM encoder pass."""
    crop_nms_thresh: float = 0.7
    """Box IoU above which masks of different crops are duplicates (masks of smaller crops win)."""
    crop_overlap_ratio: float = 512 / 1500
    """Overlap of neighbouring crops, as a fraction of the image side (first crop layer)."""
    crop_n_points_downscale_factor: int = 1
    """Points per side in crop layer n are points_per_side / factor**n."""
    min_mask_region_area: int = 100
    """Fill holes and remove islands smaller than this many pixels (0 disables), on surviving masks only."""
    nms_iou_thresh: float = 0.8
    """Mask NMS: drop a mask whose mask IoU with a better one is above this."""
    nms_score_thresh: float = 0.7
    """Mask NMS: drop a mask whose score (stability x predicted IoU) is not above this."""
    nms_inner_thresh: float = 0.5
    """Mask NMS: containment threshold (LangSplat's inner_thr)."""

    def as_dict(self) -> Dict[str, Any]:
        """Every setting, for cache keys."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class LevelMasks:
    """The masks of one level of one image."""

    masks: Tensor
    """[N, H, W] bool, at the resolution of the image given to the generator."""
    predicted_iou: Tensor
    """[N] float32, the decoder's predicted IoU."""
    stability_score: Tensor
    """[N] float32."""
    boxes: Tensor
    """[N, 4] int64 XYXY boxes, inclusive max (SAM's convention)."""
    point_coords: Tensor
    """[N, 2] float64 (x, y) of the point prompt that produced each mask, in image pixels."""

    def __len__(self) -> int:
        return int(self.masks.shape[0])

    @property
    def scores(self) -> Tensor:
        """[N] float32 stability score x predicted IoU (LangSplat's mask NMS score)."""
        return self.stability_score.float() * self.predicted_iou.float()

    def select(self, index: Tensor) -> "LevelMasks":
        """The masks at ``index`` ([K] int64 or [N] bool), in that order."""
        index = index.to(self.masks.device)
        return LevelMasks(
            masks=self.masks[index],
            predicted_iou=self.predicted_iou[index.to(self.predicted_iou.device)],
            stability_score=self.stability_score[index.to(self.stability_score.device)],
            boxes=self.boxes[index.to(self.boxes.device)],
            point_coords=self.point_coords[index.to(self.point_coords.device)],
        )

    @staticmethod
    def empty(height: int, width: int, device: Union[str, torch.device] = "cpu") -> "LevelMasks":
        """No masks, for an image of ``height`` x ``width``."""
        return LevelMasks(
            masks=torch.zeros((0, height, width), dtype=torch.bool, device=device),
            predicted_iou=torch.zeros(0, dtype=torch.float32, device=device),
            stability_score=torch.zeros(0, dtype=torch.float32, device=device),
            boxes=torch.zeros((0, 4), dtype=torch.int64, device=device),
            point_coords=torch.zeros((0, 2), dtype=torch.float64, device=device),
        )


def build_sam(
    model_type: SamModelType = "vit_h",
    checkpoint: Optional[Path] = None,
    device: Union[str, torch.device] = "cpu",
    random_weights: bool = False,
) -> "Sam":
    """Build a SAM model, frozen, in eval mode, on ``device``.

    Args:
        model_type: ``vit_h`` (LangSplat's), ``vit_l`` or ``vit_b``.
        checkpoint: the checkpoint file; None looks the official file up where
            :func:`oig_nerfstudio.preprocess.weights.resolve_sam_checkpoint` documents (raising one clear
            error naming the file and its download URL when it is missing).
        device: where the model goes.
        random_weights: build with random weights (seeded, so the same every time) instead of a
            checkpoint. For tests and benchmarks only; must be asked for explicitly and excludes
            ``checkpoint``.

    Returns:
        a ``segment_anything.modeling.Sam``.
    """
    from segment_anything import sam_model_registry

    if model_type not in ("vit_h", "vit_l", "vit_b"):
        raise ValueError(f"unknown SAM model type {model_type!r}: use vit_h, vit_l or vit_b")
    if random_weights and checkpoint is not None:
        raise ValueError("random_weights=True builds SAM without a checkpoint: pass checkpoint=None")
    path = None if random_weights else resolve_sam_checkpoint(model_type, checkpoint)
    with torch.random.fork_rng(devices=[]):
        torch.random.default_generator.manual_seed(0)  # the CPU stream only (restored): not the GPU's
        sam = sam_model_registry[model_type](checkpoint=None)
    if path is not None:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            sam.load_state_dict(state)
        except Exception as err:  # a truncated download, or a checkpoint of another model type
            raise RuntimeError(
                f"could not load SAM {model_type} weights from {path}: {err}. Check that the file is the "
                f"complete official {model_type} checkpoint (delete it and download it again)."
            ) from err
    sam.to(device).eval()
    sam.requires_grad_(False)
    return sam


def _as_uint8_rgb(image: Union[np.ndarray, Tensor]) -> np.ndarray:
    if isinstance(image, Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array or torch tensor, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] RGB, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    return np.ascontiguousarray(image)


def _remove_small_regions(mask: np.ndarray, area_thresh: float, mode: str) -> Tuple[np.ndarray, bool]:
    """``segment_anything.utils.amg.remove_small_regions`` with a lookup table instead of np.isin.

    Same result as SAM's function (connected components with 8-connectivity; holes mode fills
    small background components, islands mode removes small foreground components, keeping the
    largest when all are small). This is the full-image reference of :func:`_clean_mask`.
    """
    import cv2

    correct_holes = mode == "holes"
    working = (correct_holes ^ mask).astype(np.uint8)
    n_labels, regions, stats, _ = cv2.connectedComponentsWithStats(working, 8)
    sizes = stats[:, -1][1:]
    small = np.nonzero(sizes < area_thresh)[0] + 1
    if small.size == 0:
        return mask, False
    fill = np.zeros(n_labels, dtype=bool)
    fill[0] = True
    fill[small] = True
    if not correct_holes:
        fill = ~fill
        if not fill.any():
            fill[int(np.argmax(sizes)) + 1] = True
    return fill[regions], True


def _clean_mask_reference(mask: np.ndarray, area: int) -> Tuple[np.ndarray, bool]:
    """SAM's small-region step (holes, then islands) on the whole image: the reference of :func:`_clean_mask`."""
    mask, changed_holes = _remove_small_regions(mask, area, "holes")
    mask, changed_islands = _remove_small_regions(mask, area, "islands")
    return mask, changed_holes or changed_islands


def _clean_mask(mask: np.ndarray, area: int) -> Tuple[np.ndarray, bool]:
    """SAM's small-region step computed on the mask's bounding box only: the same result as
    :func:`_clean_mask_reference` (tested), with about (image area / box area) times less work.

    Why it is exact: every foreground component lies inside the box, so the islands step sees the
    same components. For the holes step the box is padded by one background pixel on each side
    that does not touch the image border; the padding stands for the background outside the box.
    A background component of the box that reaches the padding is, in the image, part of a piece
    of the background outside the box, and each such piece has at least min(H, W) pixels (it
    holds a whole row or column of the image): such components are never small when
    min(H, W) >= area, so they are never filled. Every other background component of the box is
    the same component in the image. Tiny images (min(H, W) < area) and empty masks use the
    whole-image reference.
    """
    import cv2

    h, w = mask.shape
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0 or min(h, w) < area:
        return _clean_mask_reference(mask, area)
    cols = np.flatnonzero(mask.any(axis=0))
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    py0, px0 = int(y0 > 0), int(x0 > 0)
    bh, bw = y1 - y0, x1 - x0
    box = np.zeros((bh + py0 + int(y1 < h), bw + px0 + int(x1 < w)), dtype=bool)
    inner = (slice(py0, py0 + bh), slice(px0, px0 + bw))
    box[inner] = mask[y0:y1, x0:x1]

    # holes: small background components of the box that do not reach the padding
    n_labels, regions, stats, _ = cv2.connectedComponentsWithStats((~box).astype(np.uint8), 8)
    small = np.zeros(n_labels, dtype=bool)
    small[1:] = stats[1:, -1] < area
    padding = np.ones(box.shape, dtype=bool)
    padding[inner] = False
    small[np.unique(regions[padding])] = False
    changed_holes = bool(small.any())
    if changed_holes:
        box = box | small[regions]
    # islands: foreground components, all inside the box
    box, changed_islands = _remove_small_regions(box, area, "islands")
    if not (changed_holes or changed_islands):
        return mask, False
    out = np.zeros_like(mask)
    out[y0:y1, x0:x1] = box[inner]
    return out, True


def default_points_per_batch(device: Union[str, torch.device]) -> int:
    """Prompts per decoder batch when none is set: 256 on CUDA (larger batches are faster there, for somewhat
    more GPU memory; docs/benchmarks.md), SAM's 64 on the CPU (each prompt's three full-resolution masks are
    held at once, so a large batch needs gigabytes of host memory for a 1080p image)."""
    return 256 if torch.device(device).type == "cuda" else 64


class SamMaskGenerator:
    """LangSplat's level-splitting SAM automatic mask generator, batched on the model's device.

    Args:
        sam: a SAM model (:func:`build_sam`).
        config: generation and NMS settings.
        num_threads: threads of the small-region step (OpenCV releases the GIL); None: up to 8.

    ``config.encoder_precision`` and ``config.decoder_precision`` are resolved for the model's device
    when the generator is made (``encoder_precision`` / ``decoder_precision`` attributes); build a new
    generator after moving the model. If CUDA runs out of memory on a batch of prompts, the batch is
    decoded again in halves, with a ``RuntimeWarning``, and the ``points_per_batch`` attribute keeps
    the smaller size for later images; out of memory on a single prompt is raised.

    Example:
        >>> gen = SamMaskGenerator(build_sam("vit_b", random_weights=True))
        >>> levels = gen.generate(image)                   # {"default", "s", "m", "l"} -> LevelMasks
        >>> whole = gen.masks_for_level(image, "whole")    # level "l" after LangSplat's mask NMS
    """

    def __init__(self, sam: "Sam", config: Optional[SamMaskConfig] = None, num_threads: Optional[int] = None):
        from segment_anything import SamPredictor
        from segment_anything.utils.amg import build_all_layer_point_grids

        self.config = config or SamMaskConfig()
        c = self.config
        if c.points_per_side < 1 or (c.points_per_batch is not None and c.points_per_batch < 1):
            raise ValueError("points_per_side and points_per_batch must be >= 1")
        if c.crop_n_layers < 0:
            raise ValueError("crop_n_layers must be >= 0")
        self.model = sam
        self.predictor = SamPredictor(sam)
        self.point_grids = build_all_layer_point_grids(
            c.points_per_side, c.crop_n_layers, c.crop_n_points_downscale_factor
        )
        self.num_threads = num_threads or max(1, min(8, os.cpu_count() or 1))
        self.encoder_precision = resolve_precision(c.encoder_precision, sam.device, "SAM encoder")
        self.decoder_precision = resolve_precision(c.decoder_precision, sam.device, "SAM decoder")
        # halved for good if CUDA runs out of memory on a batch
        self.points_per_batch = c.points_per_batch or default_points_per_batch(sam.device)

    @property
    def device(self) -> torch.device:
        return self.model.device

    # ----------------------------------------------------------------------------------------------
    @torch.no_grad()
    def generate(
        self, image: Union[np.ndarray, Tensor], levels: Sequence[str] = LANGSPLAT_LEVELS
    ) -> Dict[str, LevelMasks]:
        """Masks of every requested level, before LangSplat's mask NMS.

        Args:
            image: [H, W, 3] uint8 RGB (numpy or torch).
            levels: level names or LangSplat keys (``default``, ``s``, ``m``, ``l``).

        Returns:
            LangSplat level key -> :class:`LevelMasks` (masks [N, H, W] on the model's device),
            in the stock generator's output order.
        """
        from segment_anything.utils.amg import generate_crop_boxes

        image = _as_uint8_rgb(image)
        keys = [level_key(lv) for lv in levels]
        keys = list(dict.fromkeys(keys))
        slots = sorted({s for k in keys for s in _LEVEL_SLOTS[k]})
        c = self.config
        orig_h, orig_w = image.shape[:2]
        crop_boxes, layer_idxs = generate_crop_boxes((orig_h, orig_w), c.crop_n_layers, c.crop_overlap_ratio)

        crops: List[Dict[str, Any]] = []
        per_level: Dict[str, List[Dict[str, Tensor]]] = {k: [] for k in keys}
        for crop_index, (crop_box, layer_idx) in enumerate(zip(crop_boxes, layer_idxs)):
            crop, cands = self._process_crop(image, crop_box, layer_idx, slots)
            crops.append(crop)
            kept_any = torch.zeros(cands["slot"].shape[0], dtype=torch.bool, device=self.device)
            for k in keys:
                sel = torch.isin(cands["slot"], torch.tensor(_LEVEL_SLOTS[k], device=self.device))
                idx = torch.nonzero(sel).flatten()
                idx = idx[self._box_nms(cands["boxes"][idx], cands["iou_preds"][idx], c.box_nms_thresh)]
                kept_any[idx] = True
                per_level[k].append({"cand": idx, "crop": torch.full_like(idx, crop_index)})
            # Keep the low-resolution logits of survivors only; candidates are re-indexed.
            remap = torch.cumsum(kept_any.long(), 0) - 1
            crop["lowres"] = cands["lowres"][kept_any]
            for k in keys:
                entry = per_level[k][-1]
                cand = entry.pop("cand")
                entry["local"] = remap[cand]
                entry["iou_preds"] = cands["iou_preds"][cand]
                entry["stability_score"] = cands["stability_score"][cand]
                entry["boxes"] = self._uncrop_boxes(cands["boxes"][cand], crop_box)
                entry["points"] = cands["points"][cand.cpu()] + torch.tensor(
                    [[crop_box[0], crop_box[1]]], dtype=torch.float64
                )

        full_masks: Dict[Tuple[int, int], Tensor] = {}
        cleaned: Dict[Tuple[int, int], Tuple[np.ndarray, bool]] = {}
        out: Dict[str, LevelMasks] = {}
        for k in keys:
            out[k] = self._finish_level(per_level[k], crops, crop_boxes, (orig_h, orig_w), full_masks, cleaned)
        return out

    @torch.no_grad()
    def masks_for_level(self, image: Union[np.ndarray, Tensor], level: str = "whole") -> LevelMasks:
        """One level's masks after LangSplat's mask NMS, in their generator order (as LangSplat's ``filter``).

        Args:
            image: [H, W, 3] uint8 RGB.
            level: ``whole`` / ``part`` / ``subpart`` / ``all`` (or a LangSplat key).

        Returns:
            :class:`LevelMasks` with masks [N, H, W] bool on the model's device.
        """
        key = level_key(level)
        masks = self.generate(image, levels=(key,))[key]
        return self.apply_mask_nms(masks)

    def apply_mask_nms(self, masks: LevelMasks) -> LevelMasks:
        """LangSplat's ``masks_update`` on one level: :func:`mask_nms`, kept masks in input order."""
        c = self.config
        if len(masks) == 0:
            return masks
        keep = mask_nms(masks.masks, masks.scores, c.nms_iou_thresh, c.nms_score_thresh, c.nms_inner_thresh)
        return masks.select(select_kept(keep, len(masks)))

    # ----------------------------------------------------------------------------------------------
    @staticmethod
    def _box_nms(boxes: Tensor, scores: Tensor, thresh: float) -> Tensor:
        from torchvision.ops.boxes import batched_nms

        if boxes.shape[0] == 0:
            return torch.zeros(0, dtype=torch.int64, device=boxes.device)
        return batched_nms(boxes.float(), scores, torch.zeros_like(boxes[:, 0]), iou_threshold=thresh)

    @staticmethod
    def _uncrop_boxes(boxes: Tensor, crop_box: List[int]) -> Tensor:
        x0, y0 = crop_box[0], crop_box[1]
        return boxes + torch.tensor([[x0, y0, x0, y0]], device=boxes.device)

    def _process_crop(
        self, image: np.ndarray, crop_box: List[int], layer_idx: int, slots: Sequence[int]
    ) -> Tuple[Dict[str, Any], Dict[str, Tensor]]:
        """Encode one crop and decode its point grid; keep candidates passing the per-mask filters.

        Returns the crop's geometry and its candidates in the stock order (point-major, then slot):
        ``lowres`` [K, 256, 256] logits, ``iou_preds`` [K], ``stability_score`` [K], ``boxes``
        [K, 4] in crop pixels, ``slot`` [K], ``points`` [K, 2] (crop pixels, CPU float64).
        """
        model = self.model
        device = self.device
        x0, y0, x1, y1 = crop_box
        orig_h, orig_w = image.shape[:2]
        cropped = image[y0:y1, x0:x1, :]
        crop_size = cropped.shape[:2]
        with autocast(self.encoder_precision, device):
            self.predictor.set_image(cropped)
        self.predictor.features = self.predictor.features.float()  # the decoder gets float32 features
        input_size, original_size = self.predictor.input_size, self.predictor.original_size
        points_for_image = self.point_grids[layer_idx] * np.array(crop_size)[None, ::-1]
        slot_ids = torch.tensor(list(slots), device=device)
        image_pe = model.prompt_encoder.get_dense_pe()

        parts: Dict[str, List[Tensor]] = {k: [] for k in ("lowres", "iou_preds", "stability_score", "boxes", "slot", "points")}
        start = 0
        while start < len(points_for_image):
            points = points_for_image[start : start + self.points_per_batch]
            batch, out_of_memory = None, ""
            try:
                batch = self._decode_batch(
                    points, crop_size, crop_box, (orig_w, orig_h), slot_ids, image_pe, input_size, original_size
                )
            except torch.cuda.OutOfMemoryError as err:  # (handled below, once the failed batch's tensors are freed)
                out_of_memory = cuda_said(err)
            if batch is None:  # halved for good: the results change by float rounding at most
                self.points_per_batch = halve_batch(
                    self.points_per_batch, "SAM's mask decoder", "point prompt", "points_per_batch",
                    "free GPU memory (other processes) or use a smaller SAM (sam_model_type)", out_of_memory,
                    stacklevel=4,  # the caller of generate (past generate and its no_grad wrapper)
                )
                continue  # the same points again, in smaller batches
            for k, v in batch.items():
                parts[k].extend(v)
            start += len(points)
        self.predictor.reset_image()

        lowres_shape = tuple(model.prompt_encoder.mask_input_size)
        empty = {
            "lowres": torch.zeros((0, *lowres_shape), device=device),
            "iou_preds": torch.zeros(0, device=device),
            "stability_score": torch.zeros(0, device=device),
            "boxes": torch.zeros((0, 4), dtype=torch.int64, device=device),
            "slot": torch.zeros(0, dtype=torch.int64, device=device),
            "points": torch.zeros((0, 2), dtype=torch.float64),
        }
        cands = {k: (torch.cat(v) if v else empty[k]) for k, v in parts.items()}
        crop = {"box": crop_box, "input_size": input_size, "original_size": original_size}
        return crop, cands

    def _decode_batch(
        self,
        points: np.ndarray,
        crop_size: Tuple[int, int],
        crop_box: List[int],
        image_wh: Tuple[int, int],
        slot_ids: Tensor,
        image_pe: Tensor,
        input_size: Tuple[int, ...],
        original_size: Tuple[int, ...],
    ) -> Dict[str, List[Tensor]]:
        """Decode one batch of point prompts of the current crop; its candidates passing the filters."""
        from segment_anything.utils.amg import (
            batched_mask_to_box,
            calculate_stability_score,
            is_box_near_crop_edge,
        )

        c = self.config
        model = self.model
        device = self.device
        threshold = model.mask_threshold
        orig_w, orig_h = image_wh
        parts: Dict[str, List[Tensor]] = {k: [] for k in ("lowres", "iou_preds", "stability_score", "boxes", "slot", "points")}
        transformed = self.predictor.transform.apply_coords(points, crop_size)
        in_points = torch.as_tensor(transformed, device=device)
        in_labels = torch.ones(in_points.shape[0], dtype=torch.int, device=device)
        # The positional encodings (random Fourier features of pixel coordinates) stay float32:
        # in bfloat16 a prompt's encoded position would be off by a few pixels.
        sparse, dense = model.prompt_encoder(points=(in_points[:, None, :], in_labels[:, None]), boxes=None, masks=None)
        with autocast(self.decoder_precision, device):
            # (the stock decoder's output; its first layer's image side once for all prompts)
            low_res, iou_preds = decode_point_prompts(
                model.mask_decoder,
                image_embeddings=self.predictor.features,
                image_pe=image_pe,
                sparse_prompt_embeddings=sparse,
                dense_prompt_embedding=dense[:1],  # points only: one row, repeated
            )
        low_res, iou_preds = low_res.float(), iou_preds.float()  # thresholds and scores in float32
        n_slots = low_res.shape[1]
        low_flat = low_res.flatten(0, 1)
        iou_flat = iou_preds.flatten(0, 1)
        slot_flat = torch.arange(n_slots, device=device).repeat(low_res.shape[0])
        point_flat = torch.as_tensor(points.repeat(n_slots, axis=0))
        select = torch.isin(slot_flat, slot_ids)
        if c.pred_iou_thresh > 0.0:
            select &= iou_flat > c.pred_iou_thresh
        idx = torch.nonzero(select).flatten()
        for chunk in torch.split(idx, 32):
            logits = model.postprocess_masks(low_flat[chunk][:, None], input_size, original_size)[:, 0]
            stability = calculate_stability_score(logits, threshold, c.stability_score_offset)
            keep = torch.ones_like(stability, dtype=torch.bool)
            if c.stability_score_thresh > 0.0:
                keep &= stability >= c.stability_score_thresh
            boxes = batched_mask_to_box(logits > threshold)
            keep &= ~is_box_near_crop_edge(boxes, crop_box, [0, 0, orig_w, orig_h])
            chunk = chunk[keep]
            parts["lowres"].append(low_flat[chunk])
            parts["iou_preds"].append(iou_flat[chunk])
            parts["stability_score"].append(stability[keep])
            parts["boxes"].append(boxes[keep])
            parts["slot"].append(slot_flat[chunk])
            parts["points"].append(point_flat[chunk.cpu()])
        return parts

    def _full_masks(
        self,
        wanted: List[Tuple[int, int]],
        crops: List[Dict[str, Any]],
        image_size: Tuple[int, int],
        cache: Dict[Tuple[int, int], Tensor],
    ) -> List[Tensor]:
        """Full-image bool masks of (crop, candidate) pairs, rebuilt from their low-res logits."""
        from segment_anything.utils.amg import uncrop_masks

        missing = [w for w in dict.fromkeys(wanted) if w not in cache]
        by_crop: Dict[int, List[int]] = {}
        for crop_index, local in missing:
            by_crop.setdefault(crop_index, []).append(local)
        for crop_index, locals_ in by_crop.items():
            crop = crops[crop_index]
            for start in range(0, len(locals_), 32):
                part = locals_[start : start + 32]
                low = crop["lowres"][torch.tensor(part, device=self.device)]
                logits = self.model.postprocess_masks(low[:, None], crop["input_size"], crop["original_size"])[:, 0]
                masks = uncrop_masks(logits > self.model.mask_threshold, crop["box"], *image_size)
                for local, mask in zip(part, masks):
                    cache[(crop_index, local)] = mask
        return [cache[w] for w in wanted]

    def _finish_level(
        self,
        per_crop: List[Dict[str, Tensor]],
        crops: List[Dict[str, Any]],
        crop_boxes: List[List[int]],
        image_size: Tuple[int, int],
        full_cache: Dict[Tuple[int, int], Tensor],
        clean_cache: Dict[Tuple[int, int], Tuple[np.ndarray, bool]],
    ) -> LevelMasks:
        from segment_anything.utils.amg import batched_mask_to_box
        from torchvision.ops.boxes import box_area

        c = self.config
        data = {k: torch.cat([p[k] for p in per_crop]) for k in per_crop[0]}
        n_crop_total = data["crop"].shape[0]
        if n_crop_total == 0:
            return LevelMasks.empty(*image_size, device=self.device)
        if len(crop_boxes) > 1:
            # Across crops: prefer masks from smaller crops (score 1 / crop area), as SAM does.
            crop_rows = torch.tensor([crop_boxes[int(i)] for i in data["crop"].tolist()])
            scores = (1 / box_area(crop_rows)).to(self.device)
            keep = self._box_nms(data["boxes"], scores, c.crop_nms_thresh)
            data = {k: (v[keep] if k != "points" else v[keep.cpu()]) for k, v in data.items()}
        ids = list(zip(data["crop"].tolist(), data["local"].tolist()))
        masks = torch.stack(self._full_masks(ids, crops, image_size, full_cache)) if ids else None
        boxes = data["boxes"]

        if c.min_mask_region_area > 0 and ids:
            todo = [w for w in dict.fromkeys(ids) if w not in clean_cache]
            if todo:
                arrays = list(torch.stack([full_cache[w] for w in todo]).cpu().numpy())  # one device copy
                area = c.min_mask_region_area
                if len(arrays) > 1 and self.num_threads > 1:
                    with ThreadPoolExecutor(self.num_threads) as pool:
                        results = list(pool.map(lambda m: _clean_mask(m, area), arrays))
                else:
                    results = [_clean_mask(m, area) for m in arrays]
                clean_cache.update(zip(todo, results))
            cleaned = [clean_cache[w] for w in ids]
            new_masks = torch.stack([torch.as_tensor(m) for m, _ in cleaned])
            unchanged = torch.as_tensor([float(not changed) for _, changed in cleaned])
            new_boxes = batched_mask_to_box(new_masks)
            keep = self._box_nms(new_boxes, unchanged, max(c.box_nms_thresh, c.crop_nms_thresh))
            changed = unchanged[keep] == 0.0
            kept_masks = masks[keep.to(self.device)]
            kept_boxes = boxes[keep.to(boxes.device)].clone()
            if bool(changed.any()):
                where = torch.nonzero(changed).flatten()
                kept_masks[where.to(self.device)] = new_masks[keep[where]].to(self.device)
                kept_boxes[where.to(boxes.device)] = new_boxes[keep[where]].to(boxes.device)
            data = {k: (v[keep.to(v.device)]) for k, v in data.items()}
            masks, boxes = kept_masks, kept_boxes

        return LevelMasks(
            masks=masks,
            predicted_iou=data["iou_preds"].float(),
            stability_score=data["stability_score"].float(),
            boxes=boxes,
            point_coords=data["points"],
        )


# --------------------------------------------------------------------------------------------------
def masks_to_id_map(masks: Tensor, order: PaintOrder = "area_desc", chunk_pixels: int = 1 << 20) -> Tensor:
    """Paint masks into one integer map (the paper's M_t).

    Pixel value = index of the mask that owns it, -1 where no mask is. Overlaps go to the mask
    painted last: with ``order="area_desc"`` masks are painted largest first, so the smallest mask
    covering a pixel owns it (equal areas: the later index wins); ``"given"`` paints in index order
    (LangSplat's own ``mask2segmap`` paints the NMS-kept masks in generator order).

    Args:
        masks: [N, H, W] bool.
        order: paint order, see above.
        chunk_pixels: pixels per chunk (memory bound: N x chunk int32).

    Returns:
        [H, W] int32 on ``masks.device``.
    """
    if masks.dim() != 3:
        raise ValueError(f"masks must be [N, H, W], got shape {tuple(masks.shape)}")
    n, h, w = masks.shape
    device = masks.device
    out = torch.full((h * w,), -1, dtype=torch.int32, device=device)
    if n == 0:
        return out.reshape(h, w)
    paint = _paint_order(masks, order)  # paint[r] = mask painted r-th
    rank = torch.empty(n, dtype=torch.int32, device=device)
    rank[paint] = torch.arange(n, dtype=torch.int32, device=device)
    flat = masks.flatten(1)
    step = max(1024, min(chunk_pixels, (1 << 28) // (4 * n)))
    for start in range(0, h * w, step):
        part = flat[:, start : start + step]
        ranks = torch.where(part, rank[:, None], torch.full_like(rank[:, None], -1)).max(dim=0).values
        covered = ranks >= 0
        out[start : start + step] = torch.where(covered, paint[ranks.clamp_min(0).long()].int(), out[start : start + step])
    return out.reshape(h, w)


def _paint_order(masks: Tensor, order: PaintOrder) -> Tensor:
    n = masks.shape[0]
    if order == "given":
        return torch.arange(n, device=masks.device)
    if order == "area_desc":
        area = masks.flatten(1).sum(1)
        return torch.sort(area, descending=True, stable=True).indices
    raise ValueError(f"unknown paint order {order!r}: use 'area_desc' or 'given'")


def masks_to_id_map_reference(masks: Tensor, order: PaintOrder = "area_desc") -> Tensor:
    """Reference of :func:`masks_to_id_map`: paints mask by mask in a Python loop, as LangSplat."""
    n, h, w = masks.shape
    out = -torch.ones((h, w), dtype=torch.int32)
    for i in _paint_order(masks.cpu(), order).tolist():
        out[masks[i].cpu()] = i
    return out


def compact_id_map(id_map: Tensor, n: int) -> Tuple[Tensor, Tensor]:
    """Drop ids that own no pixel and renumber the rest 0..n'-1 in their order.

    Args:
        id_map: [H, W] int map with values in -1..n-1.
        n: number of masks the map was painted from.

    Returns:
        (new map [H, W] int32 with -1 kept, kept ids [n'] int64 in increasing order).
    """
    flat = id_map.reshape(-1).long()
    valid = flat >= 0
    if valid.any() and int(flat.max()) >= n:
        raise ValueError(f"id map holds id {int(flat.max())} but only {n} masks were given")
    counts = torch.bincount(flat[valid], minlength=n)
    kept = torch.nonzero(counts > 0).flatten()
    remap = torch.full((n + 1,), -1, dtype=torch.int32, device=id_map.device)
    remap[kept] = torch.arange(kept.numel(), dtype=torch.int32, device=id_map.device)
    new = torch.where(valid, remap[flat.clamp_min(0)], torch.full_like(flat, -1, dtype=torch.int32))
    return new.reshape(id_map.shape).int(), kept


__all__ = [
    "LANGSPLAT_LEVELS",
    "LEVEL_KEYS",
    "LevelMasks",
    "MaskLevel",
    "SamMaskConfig",
    "SamMaskGenerator",
    "SamModelType",
    "build_sam",
    "compact_id_map",
    "level_key",
    "masks_to_id_map",
    "masks_to_id_map_reference",
]
