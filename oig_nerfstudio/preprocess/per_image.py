"""Preprocessing of one image: SAM mask map + local and context CLIP features (docs/method.md, "Preprocessing").

This module holds the pieces that compute and describe one image; :mod:`oig_nerfstudio.preprocess.run`
loops them over a scene (in this process or sharded over GPUs, :mod:`oig_nerfstudio.preprocess.sharded`).
For one image, :func:`compute_entry`

1. downscales the image to at most ``max_height`` pixels high (LangSplat's rule; aspect kept),
2. runs the SAM level generator and LangSplat's mask NMS for the chosen level
   (:mod:`oig_nerfstudio.preprocess.sam_masks`),
3. paints the mask map M_t (smaller masks over larger ones) and drops masks left without a pixel,
4. computes F_local from each kept (full) SAM mask and F_context from M_t
   (:mod:`oig_nerfstudio.preprocess.clip_features`),
5. returns the :class:`~oig_nerfstudio.preprocess.feature_cache.CacheEntry` stored for it.

:class:`PreprocessConfig` holds the settings, :func:`cache_settings` the part of them that keys the
cache, :class:`ImageFeatures` the result the datamanager reads. The fusion weight alpha is applied
afterwards (:meth:`ImageFeatures.fused`), so it is not part of the cache key.

Heavy libraries (segment_anything, open_clip, cv2, rich) are imported inside functions: importing
this module is cheap.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from oig_nerfstudio.preprocess.clip_features import (
    ClipModel,
    context_features,
    dense_tower,
    fuse_features,
    load_clip,
    local_features,
)
from oig_nerfstudio.preprocess.feature_cache import CacheEntry
from oig_nerfstudio.preprocess.gpu_memory import cuda_said
from oig_nerfstudio.preprocess.precision import Precision, resolve_precision
from oig_nerfstudio.preprocess.sam_masks import (
    LEVEL_KEYS,
    MaskLevel,
    PaintOrder,
    SamMaskConfig,
    SamMaskGenerator,
    SamModelType,
    build_sam,
    compact_id_map,
    masks_to_id_map,
)
from oig_nerfstudio.preprocess.weights import SAM_CHECKPOINTS, check_weights, file_identity
from oig_nerfstudio.progress import LoopProgress

CODE_VERSION = "oig-preprocess-1"
"""Changes whenever the preprocessing computes something different; part of every cache key."""


@dataclass
class PreprocessConfig:
    """Settings of the per-image preprocessing (SAM masks + CLIP features)."""

    level: MaskLevel = "whole"
    """SAM mask level: whole (LangSplat l, the paper's level 3), part (m), subpart (s), all (every level merged, the official ScanNet setting)."""
    sam_model_type: SamModelType = "vit_h"
    """SAM backbone (LangSplat uses vit_h)."""
    sam_checkpoint: Optional[Path] = None
    """SAM checkpoint file; None looks up the official file in $OIG_WEIGHTS_DIR, then ~/.cache/oig_nerfstudio."""
    sam: SamMaskConfig = field(default_factory=SamMaskConfig)
    """SAM automatic mask generation and mask NMS parameters (LangSplat's defaults)."""
    paint_order: PaintOrder = "area_desc"
    """How overlapping masks are painted into the mask map: area_desc (smaller masks win) or given (generator order)."""
    max_height: int = 1080
    """Images taller than this are downscaled to this height first (aspect kept); masks come out at that resolution."""
    clip_model: str = "convnext_base_w"
    """open_clip model (context features need a ConvNeXt-like tower)."""
    clip_pretrained: str = "laion2b_s13b_b82k_augreg"
    """open_clip pretrained tag, fetched from open_clip's usual (Hugging Face hub) cache."""
    clip_checkpoint: Optional[Path] = None
    """Local open_clip checkpoint file to use instead of the pretrained tag."""
    clip_precision: Precision = "auto"
    """CLIP image encoder precision (crops and the context trunk): auto = bfloat16 autocast on CUDA and float32 elsewhere; float32 is the reference's."""
    clip_batch_size: int = 64
    """Mask crops encoded by CLIP at once (memory only; halved, with a warning, if the GPU runs out)."""
    compute_local: bool = True
    """Compute F_local (one CLIP pass per mask). False is the paper's cheap context-only mode (alpha = 1); the cache then has no local features and alpha < 1 needs a re-run."""
    compute_context: bool = True
    """Compute F_context (one trunk pass per image); needs a convolutional CLIP. False for local-only (alpha = 0) models."""
    random_weights: bool = False
    """Random SAM and CLIP weights (seeded) instead of pretrained ones: for tests and benchmarks only."""
    sam_with_given_masks: bool = False
    """With given masks (mask source gt): run SAM's mask generation anyway and drop its masks, so a benchmark pays preprocessing's full cost."""
    device: Optional[str] = None
    """Device of the models (cuda if available when None); preprocess_images' device argument overrides it."""
    num_workers: int = 0
    """Preprocessing worker processes: 0 = one per visible GPU (one in-process worker on CPU or a single GPU); >1 shards the images over that many processes (GPUs round-robin, or CPU threads split)."""


NOT_KEYED = ("clip_batch_size", "compute_local", "compute_context", "device", "num_workers", "sam_with_given_masks")
"""PreprocessConfig fields that are not part of the cache key: they do not change any cached value
(compute_local/compute_context decide which values exist; an entry lacking a needed one is recomputed)."""
NOT_KEYED_SAM = ("points_per_batch",)
"""SamMaskConfig fields that are not part of the cache key (memory only)."""


def cache_settings(config: PreprocessConfig, device: Optional[Union[str, torch.device]] = None) -> Dict[str, Any]:
    """Every setting that changes a cached result, for :func:`~oig_nerfstudio.preprocess.feature_cache.make_key`.

    Weights are identified by their official file name (SAM default), the open_clip tag, or
    ``name:size`` of an explicit checkpoint file; random weights by ``random``. The SAM encoder
    precision is keyed as resolved on ``device`` (None: cpu), so ``auto`` on CUDA and on the CPU
    give different keys.
    """
    if config.level not in LEVEL_KEYS:
        raise ValueError(f"unknown level {config.level!r}: use one of {list(LEVEL_KEYS)}")
    if config.random_weights:
        sam_weights = clip_weights = "random"
    else:
        if config.sam_model_type not in SAM_CHECKPOINTS:
            raise ValueError(f"unknown SAM model type {config.sam_model_type!r}: use one of {sorted(SAM_CHECKPOINTS)}")
        sam_weights = (
            file_identity(config.sam_checkpoint)
            if config.sam_checkpoint is not None
            else SAM_CHECKPOINTS[config.sam_model_type].filename
        )
        clip_weights = file_identity(config.clip_checkpoint) if config.clip_checkpoint is not None else config.clip_pretrained
    sam = {k: v for k, v in config.sam.as_dict().items() if k not in NOT_KEYED_SAM}
    sam["encoder_precision"] = resolve_precision(config.sam.encoder_precision, device or "cpu", "SAM encoder")
    sam["decoder_precision"] = resolve_precision(config.sam.decoder_precision, device or "cpu", "SAM decoder")
    return {
        "code_version": CODE_VERSION,
        "level": config.level,
        "sam_model_type": config.sam_model_type,
        "sam_weights": sam_weights,
        "sam": sam,
        "paint_order": config.paint_order,
        "max_height": int(config.max_height),
        "clip_model": config.clip_model,
        "clip_weights": clip_weights,
        "clip_precision": resolve_precision(config.clip_precision, device or "cpu", "CLIP"),
        "random_weights": bool(config.random_weights),
    }


# --------------------------------------------------------------------------------------------------


@dataclass
class ImageFeatures:
    """The preprocessing result of one image."""

    name: str
    """The image's stable name."""
    mask_map: torch.Tensor
    """[H, W] int32 mask map M_t at preprocessing resolution (see ``preprocess_size``), -1 = no mask, ids 0..N-1."""
    local: Optional[torch.Tensor]
    """[N, D] float32 unit-norm F_local, or None if not computed."""
    context: Optional[torch.Tensor]
    """[N, D] float32 unit-norm F_context, or None if not computed."""
    scores: torch.Tensor
    """[N] float32 mask scores (stability x predicted IoU)."""
    image_size: Tuple[int, int]
    """(H, W) of the image as given."""
    from_cache: bool = False
    """Whether this came from the cache."""

    @property
    def num_masks(self) -> int:
        return int(self.scores.shape[0])

    @property
    def preprocess_size(self) -> Tuple[int, int]:
        """(H, W) of the mask map."""
        return int(self.mask_map.shape[0]), int(self.mask_map.shape[1])

    def fused(self, alpha: float) -> torch.Tensor:
        """[N, D] F_fuse = alpha F_context + (1 - alpha) F_local, renormalised (:func:`fuse_features`)."""
        return fuse_features(self.local, self.context, alpha)

    def mask_map_at(self, height: int, width: int) -> torch.Tensor:
        """[height, width] int32 mask map resized by nearest neighbour (e.g. to the training resolution)."""
        if (height, width) == self.preprocess_size:
            return self.mask_map
        m = self.mask_map[None, None].float()
        return F.interpolate(m, size=(height, width), mode="nearest-exact")[0, 0].to(torch.int32)


@dataclass
class PreprocessModels:
    """The models preprocessing needs, built once (:func:`load_models`) and reusable."""

    sam: Optional[SamMaskGenerator]
    """SAM level generator."""
    clip: Optional[ClipModel]
    """CLIP model (None when neither local nor context features are computed)."""


def resolve_device(device: Optional[Union[str, torch.device]], config: PreprocessConfig) -> torch.device:
    """``device`` if given, else ``config.device``, else cuda when available, else cpu."""
    chosen = device if device is not None else config.device
    if chosen is None:
        chosen = "cuda" if torch.cuda.is_available() else "cpu"
    chosen = torch.device(chosen)
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {chosen} was asked for but CUDA is not available here; use device='cpu'")
    return chosen


def needs_sam(config: PreprocessConfig, given_masks: bool) -> bool:
    """Whether preprocessing builds SAM: without given masks, or with ``sam_with_given_masks``."""
    return not given_masks or bool(config.sam_with_given_masks)


def load_models(
    config: PreprocessConfig, device: Optional[Union[str, torch.device]] = None, sam: bool = True
) -> PreprocessModels:
    """Build SAM (unless ``sam=False``: given masks) and CLIP for a config, checking every weight file
    first (one error for all)."""
    dev = resolve_device(device, config)
    check_weights(config, sam=sam)
    generator = None
    if sam:
        model = build_sam(config.sam_model_type, config.sam_checkpoint, dev, random_weights=config.random_weights)
        generator = SamMaskGenerator(model, config.sam)
    clip = None
    if config.compute_local or config.compute_context:
        clip = load_clip(
            config.clip_model,
            config.clip_pretrained,
            dev,
            random_weights=config.random_weights,
            checkpoint=config.clip_checkpoint,
            precision=config.clip_precision,
        )
        if config.compute_context:
            dense_tower(clip)  # fail now, not after SAM ran, when the model has no dense map
    return PreprocessModels(sam=generator, clip=clip)


def to_uint8_rgb(image: Any) -> np.ndarray:
    """[H, W, 3] uint8 numpy from an image as nerfstudio caches it.

    Accepts numpy or torch, [H, W, 3] or [H, W, 4] (alpha dropped), uint8 or float in [0, 1].
    """
    if hasattr(image, "detach"):
        image = image.detach().cpu().numpy()
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"images must be [H, W, 3] (or [H, W, 4] RGBA) arrays, got shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if np.issubdtype(arr.dtype, np.floating):
        if arr.size and (np.nanmin(arr) < 0.0 or np.nanmax(arr) > 1.0):
            raise ValueError("float images must hold values in [0, 1]; give uint8 images otherwise")
        return np.ascontiguousarray(np.round(np.nan_to_num(arr) * 255.0).astype(np.uint8))
    raise ValueError(f"images must be uint8 or float in [0, 1], got dtype {arr.dtype}")


def downscale_image(image: np.ndarray, max_height: int) -> np.ndarray:
    """LangSplat's rule: an image taller than ``max_height`` is resized (bilinear) to that height,
    width ``floor(W * max_height / H)``; others are returned unchanged.

    Args:
        image: [H, W, 3] uint8.
        max_height: the height limit (1080).

    Returns:
        [H', W', 3] uint8.
    """
    import cv2

    if max_height < 1:
        raise ValueError(f"max_height must be >= 1, got {max_height}")
    h, w = image.shape[:2]
    if h <= max_height:
        return image
    new_w = max(1, (w * max_height) // h)
    return cv2.resize(image, (new_w, max_height), interpolation=cv2.INTER_LINEAR)


def check_models_match(config: PreprocessConfig, models: PreprocessModels, need_sam: bool = True) -> None:
    """Raise when prebuilt models were made for other settings than ``config`` (the cache key would lie)."""
    if need_sam:
        if models.sam is None:
            raise ValueError("these models have no SAM generator: build them with load_models(config)")
        if models.sam.config != config.sam:
            raise ValueError(
                "the SAM generator was built with other mask settings than config.sam: build the models with "
                "load_models(config), or SamMaskGenerator(sam, config.sam)"
            )
    if config.compute_local or config.compute_context:
        if models.clip is None:
            raise ValueError("local/context features need a CLIP model, but PreprocessModels.clip is None")
        if models.clip.model_name != config.clip_model:
            raise ValueError(f"the CLIP model is {models.clip.model_name!r} but config.clip_model is {config.clip_model!r}")
        wanted = resolve_precision(config.clip_precision, models.clip.device, "CLIP")
        if models.clip.precision != wanted:
            raise ValueError(
                f"the CLIP model runs in {models.clip.precision} but config.clip_precision gives {wanted} on "
                f"{models.clip.device}: build the models with load_models(config)"
            )
        if (models.clip.pretrained == "random") != bool(config.random_weights):
            raise ValueError(
                f"the CLIP model's weights are {models.clip.pretrained!r} but config.random_weights is "
                f"{config.random_weights}: build the models with load_models(config)"
            )


def to_mask_map(mask_map: Any, image_size: Tuple[int, int]) -> np.ndarray:
    """A given mask map as [H, W] int32 (-1 = none), checked against its image's size. A writable int32 numpy map
    is returned as it is, not copied (a copy of every view's map is a fresh allocation per view)."""
    if hasattr(mask_map, "detach"):
        mask_map = mask_map.detach().cpu().numpy()
    arr = np.asarray(mask_map)
    if arr.ndim != 2 or tuple(arr.shape) != tuple(image_size):
        raise ValueError(
            f"a given mask map must be [H, W] = {tuple(image_size)} like its image (same frame and resolution), "
            f"got shape {arr.shape}"
        )
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"a given mask map must hold integer ids (-1 = none), got dtype {arr.dtype}")
    if arr.size and arr.min() < -1:
        raise ValueError(f"mask ids must be >= -1 (-1 = no mask), got {arr.min()}")
    if arr.dtype == np.int32 and arr.flags.writeable:
        return arr
    return arr.astype(np.int32)


def compute_image_features(
    image: np.ndarray,
    config: PreprocessConfig,
    models: PreprocessModels,
    mask_map: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, Optional[np.ndarray], Optional[np.ndarray], np.ndarray]:
    """Masks and features of one image (no cache).

    Args:
        image: [H, W, 3] uint8 RGB, original resolution.
        config: the settings.
        models: built models (``models.sam`` is not used when ``mask_map`` is given).
        mask_map: [H, W] int given masks (-1 = none) instead of SAM's, e.g. ground truth; resized
            by nearest neighbour with the image, ids renumbered 0..n-1 in increasing order.

    Returns:
        (mask map [H', W'] int32, local [N, D] float32 or None, context [N, D] float32 or None,
        scores [N] float32), at preprocessing resolution [H', W']. Given masks score 1.
    """
    small = downscale_image(image, config.max_height)
    if mask_map is None:
        if models.sam is None:
            raise ValueError("preprocessing needs a SAM generator (PreprocessModels.sam is None)")
        level = models.sam.masks_for_level(small, config.level)
        id_map = masks_to_id_map(level.masks, config.paint_order)
        id_map, kept = compact_id_map(id_map, len(level))
        masks = level.masks[kept.to(level.masks.device)]
        scores = level.scores[kept.to(level.scores.device)]
    else:
        device = models.clip.device if models.clip is not None else torch.device("cpu")
        given = torch.from_numpy(to_mask_map(mask_map, image.shape[:2])).to(device)
        if tuple(given.shape) != small.shape[:2]:
            given = F.interpolate(given[None, None].float(), size=small.shape[:2], mode="nearest-exact")[0, 0].long()
        id_map, kept = compact_id_map(given, int(given.max()) + 1 if given.numel() else 0)
        n_given = int(kept.numel())
        masks = id_map[None] == torch.arange(n_given, device=device, dtype=id_map.dtype)[:, None, None]
        scores = torch.ones(n_given)
        if config.sam_with_given_masks:  # the benchmarks' full cost: SAM runs, its masks are dropped
            if models.sam is None:
                raise ValueError("sam_with_given_masks needs a SAM generator: build the models with load_models(config)")
            models.sam.masks_for_level(small, config.level)
    n = int(kept.numel())
    local = context = None
    if config.compute_local or config.compute_context:
        if models.clip is None:
            raise ValueError("local/context features need a CLIP model (PreprocessModels.clip is None)")
        d = models.clip.embed_dim
        if config.compute_local:
            local = local_features(small, masks, models.clip, config.clip_batch_size) if n else np.zeros((0, d))
        if config.compute_context:
            context = context_features(small, id_map, models.clip, num_masks=n) if n else np.zeros((0, d))

    def numpy(x: Any) -> Optional[np.ndarray]:
        if x is None:
            return None
        return (x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)).astype(np.float32)

    return id_map.cpu().numpy().astype(np.int32), numpy(local), numpy(context), numpy(scores)


def out_of_memory_error(name: str, config: PreprocessConfig, err: BaseException, cached: bool) -> BaseException:
    """The error preprocessing raises when an image runs the GPU out of memory beyond what the
    SAM decoder's and CLIP's own retries (smaller batches) could absorb: which image, what is kept,
    and the settings that use less memory."""
    said = cuda_said(err)
    kept = "the images finished before it are cached, so a re-run resumes here" if cached else "nothing is cached (no cache folder)"
    return torch.cuda.OutOfMemoryError(
        f"preprocessing image {name!r} ran out of GPU memory ({kept}). To use less GPU memory, free "
        f"the GPU of other processes or change these ns-train options, each prefixed with "
        f"--pipeline.datamanager.preprocess.: lower max-height (now {config.max_height}), pick a "
        f"smaller sam-model-type (now {config.sam_model_type}), or set bfloat16 for clip-precision, "
        f"sam.encoder-precision and sam.decoder-precision (now {config.clip_precision}, "
        f"{config.sam.encoder_precision}, {config.sam.decoder_precision}). CUDA said: {said}"
    )


def compute_entry(
    image: np.ndarray,
    config: PreprocessConfig,
    models: PreprocessModels,
    settings: Dict[str, Any],
    start: float,
    mask_map: Optional[np.ndarray] = None,
) -> CacheEntry:
    """Compute one image (:func:`compute_image_features`, no autograd) and build the
    :class:`CacheEntry` that is saved for it.

    The in-process loop of :func:`~oig_nerfstudio.preprocess.run.preprocess_images` and the sharded
    workers (:mod:`oig_nerfstudio.preprocess.sharded`) both call this, so their entries cannot drift.

    Args:
        image: [H, W, 3] uint8 RGB, original resolution.
        config: the settings.
        models: built models.
        settings: :func:`cache_settings` (plus ``mask_source``), stored in the entry's meta.
        start: ``time.perf_counter()`` at the start of the run; ``meta["elapsed_s"]`` is measured from it.
        mask_map: given [H, W] int32 masks, or None for SAM's.
    """
    with torch.no_grad():
        mask_map, local, context, scores = compute_image_features(image, config, models, mask_map)
    return CacheEntry(
        mask_map=mask_map,
        local=local,
        context=context,
        scores=scores,
        meta={
            "settings": settings,
            "image_size": list(image.shape[:2]),
            "preprocess_size": list(mask_map.shape),
            "elapsed_s": round(time.perf_counter() - start, 3),
        },
    )


def features_from_entry(name: str, entry: CacheEntry, image_size: Tuple[int, int], from_cache: bool) -> ImageFeatures:
    """The :class:`ImageFeatures` of a cache entry (features renormalised to unit length)."""

    def unit(x: Optional[np.ndarray]) -> Optional[torch.Tensor]:
        if x is None:
            return None
        # Features are stored as float16; renormalise so both paths return unit vectors.
        return F.normalize(torch.from_numpy(x.astype(np.float32)), dim=-1)

    return ImageFeatures(
        name=name,
        mask_map=torch.from_numpy(entry.mask_map.astype(np.int32)),
        local=unit(entry.local),
        context=unit(entry.context),
        scores=torch.from_numpy(entry.scores.astype(np.float32)),
        image_size=image_size,
        from_cache=from_cache,
    )


def progress_bar(mode: Union[bool, str] = True):
    """The progress display of a preprocessing run (images done, images/s), on nerfstudio's console when
    available: a rich bar on a terminal, plain lines in a log (:class:`oig_nerfstudio.progress.LoopProgress`).

    ``mode``: True (both), ``"log"`` (plain lines off a terminal only: a background process), False: None.
    """
    if not mode:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, ProgressColumn, TextColumn, TimeElapsedColumn
    from rich.text import Text

    class Speed(ProgressColumn):
        def render(self, task) -> Text:  # type: ignore[override]
            speed = task.finished_speed or task.speed
            return Text(f"{speed:.2f} images/s" if speed else "- images/s")

    return LoopProgress(
        TextColumn("[bold blue]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        Speed(),
        TimeElapsedColumn(),
        unit="images",
        bar_on_terminal=mode != "log",
    )


__all__ = [
    "CODE_VERSION",
    "ImageFeatures",
    "NOT_KEYED",
    "needs_sam",
    "NOT_KEYED_SAM",
    "PreprocessConfig",
    "PreprocessModels",
    "cache_settings",
    "check_models_match",
    "compute_entry",
    "compute_image_features",
    "downscale_image",
    "features_from_entry",
    "load_models",
    "out_of_memory_error",
    "progress_bar",
    "resolve_device",
    "to_mask_map",
    "to_uint8_rgb",
]
