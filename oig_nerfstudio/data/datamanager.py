"""The datamanager: full training images plus, per image, SAM masks and one language embedding per mask.

For every training image it supplies (docs/method.md, "Preprocessing"):

- ``ins_mask``: the mask map at the training resolution (int16 ids, -1 where no mask), in the
  batch dict next to ``image``;
- one fused language embedding per mask, F = alpha * F_context + (1 - alpha) * F_local
  (renormalised), looked up by :meth:`OIGDataManager.mask_embeddings` when language is bound.
  The local and context features are kept separately so that re-binding with another alpha
  (the ablations) needs no preprocessing.

Mask sources (``mask_source``):

- ``sam``: SAM automatic masks at LangSplat's levels + CLIP local / context features, computed
  once per scene before training and cached (:mod:`oig_nerfstudio.preprocess.run`);
- ``langsplat``: an existing ``language_features/`` folder in the LangSplat layout (features used as
  given; ``fusion_alpha`` does not apply);
- ``gt``: ground-truth instance masks of a synthetic scene (``gt_masks.npz``, read by
  :mod:`oig_nerfstudio.data.gt_masks`), with CLIP features computed on them as for SAM masks;
- ``auto``: ``langsplat`` when the data folder has ``language_features/``, else ``sam``;
- ``none``: no masks at all, for RGB-only training (3DGS); the instance stages then stop with an error.

Masks are computed on, or brought to, the images exactly as nerfstudio caches them: undistorted
(nearest-neighbour remap of the id maps with the same camera model) and resized to the training
resolution.

A SIGINT or SIGTERM while the masks are computed in this process, or while it waits for the
background process, raises :class:`PreprocessingInterrupted`, which says how many images the
feature cache kept (the trainer and the pipeline turn it into one line and the exit status).
"""

from __future__ import annotations

import copy
import os
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional, Sequence, Tuple, Type, Union

import numpy as np
import torch
from torch import Tensor

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.data.dataparser import OIGDataParserConfig
from oig_nerfstudio.data.gt_masks import MASK_BACKGROUND, read_gt_masks
from oig_nerfstudio.data.langsplat_io import read_langsplat
from oig_nerfstudio.preprocess.clip_features import fuse_features
from oig_nerfstudio.preprocess.per_image import PreprocessConfig, needs_sam
from oig_nerfstudio.preprocess.background import (
    GPU_MEMORY_NEEDED_GB,
    BackgroundMode,
    BackgroundPreprocess,
    BackgroundPreprocessError,
    gpu_has_room,
)
from oig_nerfstudio.preprocess.feature_cache import FeatureCache
from oig_nerfstudio.preprocess.run import preprocess_images
from oig_nerfstudio.preprocess.weights import NS_TRAIN_FLAGS, WeightsNotFoundError, check_weights

MaskSource = Literal["auto", "sam", "langsplat", "gt", "none"]
MaskLevel = Literal["whole", "part", "subpart", "all"]


def resolve_mask_source(source: str, data: Path, language_features_dir: Path) -> str:
    """The mask source a run uses: ``auto`` is ``langsplat`` when ``<data>/<language_features_dir>`` exists, else ``sam``."""
    if source == "auto":
        return "langsplat" if (Path(data) / language_features_dir).is_dir() else "sam"
    return source


class PreprocessingInterrupted(BaseException):
    """SIGINT or SIGTERM arrived while the masks and features were computed (or awaited).

    A ``BaseException`` like ``KeyboardInterrupt``, so no ``except Exception`` on the way swallows it.
    ``done`` of ``total`` images are in the feature cache ``cache_dir``.
    """

    def __init__(self, signum: int, cache_dir: Optional[Path] = None, done: int = 0, total: int = 0):
        super().__init__(signum)
        self.signum, self.cache_dir, self.done, self.total = int(signum), cache_dir, int(done), int(total)

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, as shells report it (SIGINT 130, SIGTERM 143)."""
        return 128 + self.signum

    def message(self, resume: Optional[str] = None) -> str:
        """One line: what the cache kept and how to go on (``resume``: the command that does, if not the same one)."""
        name = signal.Signals(self.signum).name
        kept = (f"{self.done} of {self.total} images are done and kept in the feature cache {self.cache_dir}"
                if self.cache_dir is not None else "nothing was cached")
        how = resume or "run the same command again to go on"
        return f"{name} during preprocessing: {kept}; {how} (cached images are not computed again)"


@contextmanager
def interruptible(signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """Inside the block, ``signals`` raise :class:`PreprocessingInterrupted` (in the main thread; elsewhere,
    and on Windows, nothing changes); the handlers from before come back afterwards."""
    if threading.current_thread() is not threading.main_thread() or os.name == "nt":
        yield
        return

    def handler(signum, _frame):
        raise PreprocessingInterrupted(signum)

    before = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)


@dataclass
class OIGDataManagerConfig(FullImageDatamanagerConfig):
    """Full images with SAM masks and fused CLIP embeddings per mask."""

    _target: Type = field(default_factory=lambda: OIGDataManager)
    dataparser: OIGDataParserConfig = field(default_factory=OIGDataParserConfig)
    """Scene reader (nerfstudio, instant-ngp or COLMAP layouts)."""
    cache_images: Literal["cpu", "gpu"] = "gpu"
    """Keep cached images on the training device ('gpu', also right on a CPU-only machine) or in host memory ('cpu')."""
    mask_source: MaskSource = "auto"
    """Where masks and embeddings come from: sam, langsplat (language_features/), gt (synthetic), auto; none = RGB only."""
    mask_level: MaskLevel = "whole"
    """SAM / LangSplat level: whole (l, the paper's level 3), part (m), subpart (s), all (levels merged)."""
    fusion_alpha: float = 0.2
    """alpha in F = alpha * F_context + (1 - alpha) * F_local (0: local only, 1: context only)."""
    language_features_dir: Path = Path("language_features")
    """LangSplat-layout folder, relative to the data folder."""
    cache_dir: Optional[Path] = None
    """Where per-image preprocessing results are cached (default: <data>/oig_cache)."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """SAM and CLIP preprocessing settings (models, checkpoints, levels, resolution)."""
    overlap_preprocessing: bool = True
    """Compute SAM + CLIP preprocessing in the background while the RGB stage trains (sources sam, gt)."""
    background_mode: BackgroundMode = "process"
    """Where the overlapped preprocessing runs: a spawned process (the GPU alternates between its context and the training's) or a thread of the training process on its own CUDA stream (one context; stage peak memory then includes the preprocessing's)."""
    view_order_seed: int = 0
    """Seed of the training views' order (a permutation per pass over the images, fixed by the step)."""
    mask_every: int = 1
    """Masks for every n-th training view only (1: all, the reference); the rest train RGB only, SAM runs n times less."""


class OIGDataManager(FullImageDatamanager[InputDataset]):
    """FullImageDatamanager that adds per-image masks and per-mask embeddings (see module docstring)."""

    config: OIGDataManagerConfig

    def __init__(self, config: OIGDataManagerConfig, device: Union[torch.device, str] = "cpu",
                 test_mode: Literal["test", "val", "inference"] = "val", world_size: int = 1,
                 local_rank: int = 0, **kwargs):
        if not 0.0 <= config.fusion_alpha <= 1.0:
            raise ValueError(f"fusion_alpha must be in [0, 1], got {config.fusion_alpha}")
        if int(config.mask_every) != config.mask_every or config.mask_every < 1:
            raise ValueError(f"mask_every must be a whole number >= 1 (1: masks on every training view), got "
                             f"{config.mask_every}")
        super().__init__(config, device=device, test_mode=test_mode, world_size=world_size,
                         local_rank=local_rank, **kwargs)
        self._original_cameras = copy.deepcopy(self.train_dataset.cameras)
        self._masks_ready = False
        self._train_mask_maps: List[Tensor] = []
        self.mask_source: Optional[str] = None
        self._background: Optional[BackgroundPreprocess] = None
        self.preprocess_wait_seconds: Optional[float] = None
        self.masked_steps_from: Optional[int] = None  # the pipeline sets it: the first step past the RGB stage
        if test_mode == "val" and not self._can_overlap():
            self.prepare_masks()  # everything is ready before the first step (else: on first use, or overlapped)

    @property
    def train_mask_maps(self) -> List[Tensor]:
        """Mask id map [H, W] int16 per training image (-1 = no mask), at the training resolution."""
        self.prepare_masks()
        return self._train_mask_maps

    @train_mask_maps.setter
    def train_mask_maps(self, maps: List[Tensor]) -> None:
        self._train_mask_maps = maps

    def masked_views(self) -> List[int]:
        """The training views that get masks: every ``mask_every``-th one in file order, from the first (all of
        them with ``mask_every`` 1). The others keep an empty mask map and no embeddings."""
        return list(range(0, len(self.train_dataset), int(self.config.mask_every)))

    def _resolve_source(self) -> str:
        return resolve_mask_source(self.config.mask_source, Path(self.config.dataparser.data),
                                   self.config.language_features_dir)

    def _can_overlap(self) -> bool:
        return bool(self.config.overlap_preprocessing) and self._resolve_source() in ("sam", "gt")

    def start_background_preprocessing(self) -> bool:
        """Start the SAM + CLIP preprocessing in the background (``background_mode``), to overlap the RGB stage (the
        pipeline calls this when training starts); :meth:`prepare_masks` waits for it. Falls back to
        preprocessing now, with a log line, when the GPU has too little free memory for both. Returns
        whether the background preprocessing was started."""
        if self._masks_ready or self._background is not None or not self._can_overlap():
            return False
        if not gpu_has_room(self.device):
            CONSOLE.log(f"Preprocessing before training, not beside it: less than {GPU_MEMORY_NEEDED_GB:.0f} GB of "
                        "GPU memory free for SAM + CLIP next to the RGB stage")
            self.prepare_masks()
            return False
        source = self._resolve_source()
        data = Path(self.config.dataparser.data)
        names = [Path(p).stem for p in self.train_dataset.image_filenames]
        images, names, cfg, cache_dir, given = self._preprocess_inputs(data, names, self.cached_train, source)
        # missing weights stop the run now, not at the instance stage
        check_weights(cfg, sam=needs_sam(cfg, given is not None), flags=NS_TRAIN_FLAGS)
        threads = max(1, (os.cpu_count() or 2) // 2) if torch.device(self.device).type != "cuda" else 0
        mode = self.config.background_mode
        self._background = BackgroundPreprocess.start(images, names, cfg, cache_dir, self.device, given, threads, mode)
        CONSOLE.log(f"Preprocessing {len(images)} images in the background ({mode}) while the RGB stage trains"
                    + self._subset_note())
        return True

    # ------------------------------------------------------------------------------------------
    def prepare_masks(self) -> None:
        """Compute (or load from cache) masks and embeddings for every training image; idempotent."""
        if self._masks_ready:
            return
        if self._background is not None:
            background, self._background = self._background, None
            try:
                with self._interrupt_names_the_cache():
                    if not background.done():
                        CONSOLE.log(f"Waiting for the background preprocessing of {background.num_images} images")
                    self.preprocess_wait_seconds = background.wait()
                CONSOLE.log(f"Background preprocessing done ({background.num_images} images); waited "
                            f"{self.preprocess_wait_seconds:.1f} s for it")
            except BackgroundPreprocessError as err:
                CONSOLE.log(f"[yellow]{err}\n[yellow]Preprocessing the missing images here instead")
        cached = self.cached_train  # loads and undistorts the images, updating the cameras
        data = Path(self.config.dataparser.data)
        source = self._resolve_source()
        if self.config.mask_source == "auto":
            CONSOLE.log(f"Mask source: {source} (auto: {'found' if source == 'langsplat' else 'no'} "
                        f"{self.config.language_features_dir}/ in {data})")
        self.mask_source = source
        names = [Path(p).stem for p in self.train_dataset.image_filenames]
        sizes = [(int(c["image"].shape[0]), int(c["image"].shape[1])) for c in cached]
        if source == "none":
            self.train_mask_maps, self.train_local_features, self.train_context_features = [], None, None
            self._set_fused([])
            CONSOLE.log("Mask source: none (RGB-only training; the instance stages need masks)")
            self._masks_ready = True
            return
        if source == "langsplat":
            maps, local, context, fused = self._load_langsplat(data, names, sizes)
        elif source in ("sam", "gt"):
            maps, local, context = self._run_preprocessing(data, names, sizes, cached, source)
            fused = None
        else:
            raise ValueError(f"unknown mask_source {source!r}: use auto, sam, langsplat, gt or none")
        self.train_mask_maps = maps
        self.train_local_features = local
        self.train_context_features = context
        if fused is None:
            self.set_fusion_alpha(self.config.fusion_alpha)
        else:
            self._set_fused(fused)
        for c, m in zip(cached, maps):
            c["ins_mask"] = m
        self.mask_generation = getattr(self, "mask_generation", 0) + 1  # what the model keeps per view is stale
        keep = set(self.masked_views())
        n_masks = [int(f.shape[0]) for v, f in enumerate(self.train_mask_features) if v in keep]
        empty = sum(1 for n in n_masks if n == 0)
        CONSOLE.log(
            f"Masks ready for {len(n_masks)} training images ({source}, level {self.config.mask_level}): "
            f"{sum(n_masks)} masks, {np.mean(n_masks) if n_masks else 0:.1f} per image"
            + (f"; {empty} image(s) without any mask (they add no instance loss)" if empty else "")
            + self._subset_note()
        )
        self._masks_ready = True

    def set_fusion_alpha(self, alpha: float) -> None:
        """Re-fuse the cached local and context features with another alpha (no preprocessing)."""
        if self.train_context_features is None:
            if self.train_local_features is not None and alpha == 0.0:
                self.fusion_alpha = 0.0
                self._set_fused([f.float() for f in self.train_local_features])
                return
            raise ValueError(
                f"alpha {alpha} needs context features, which mask source {self.mask_source!r} with these settings "
                "does not provide (LangSplat features come fused; compute_context=False gives local features only)"
            )
        fused = []
        for loc, ctx in zip(self.train_local_features, self.train_context_features):
            if ctx.shape[0] == 0:
                fused.append(ctx.float())
            elif loc is None:
                if alpha != 1.0:
                    raise ValueError("local (crop) features were not computed: only alpha = 1 is available")
                fused.append(torch.nn.functional.normalize(ctx.float(), dim=-1))
            else:
                fused.append(fuse_features(loc.float(), ctx.float(), alpha))
        self.fusion_alpha = float(alpha)
        self._set_fused(fused)

    def _set_fused(self, fused: List[Tensor]) -> None:
        self.train_mask_features = [f.to(torch.float16) for f in fused]
        dims = {int(f.shape[1]) for f in fused if f.shape[0] > 0}
        if len(dims) > 1:
            raise ValueError(f"mask embeddings of different dimensions across images: {sorted(dims)}")
        self.embedding_dim = dims.pop() if dims else 0
        counts = torch.tensor([f.shape[0] for f in fused], dtype=torch.long)
        self._feature_offsets = torch.cumsum(counts, 0) - counts
        self._feature_table = (
            torch.cat([f for f in self.train_mask_features if f.shape[0] > 0])
            if self.embedding_dim
            else torch.zeros(0, 0, dtype=torch.float16)
        )

    def mask_embeddings(self, view_index: Tensor, mask_index: Tensor) -> Tensor:
        """Fused embedding of mask ``mask_index[k]`` of training view ``view_index[k]``. [M, D]"""
        self.prepare_masks()
        rows = self._feature_offsets[view_index.cpu()] + mask_index.cpu()
        return self._feature_table[rows].float()

    # ------------------------------------------------------------------------------------------
    def train_view_at(self, step: int) -> int:
        """The training image of a step: a fresh permutation of the images per pass, seeded by the pass's
        number, so the order depends on the step alone and a resumed run sees the same views. From
        ``masked_steps_from`` on (the stages after RGB) with ``mask_every`` > 1, the passes go over the views
        with masks only, counted from that step."""
        step = int(step)
        every, first, n = int(self.config.mask_every), 0, len(self.train_dataset)
        if every > 1 and self.masked_steps_from is not None and step >= self.masked_steps_from:
            first, n = int(self.masked_steps_from), len(range(0, n, every))  # the views masked_views() lists
        else:
            every = 1
        epoch, k = divmod(step - first, n)
        order = getattr(self, "_view_order", None)
        if order is None or order[0] != (first, epoch, n):  # a new pass: its permutation, as view indices
            gen = torch.Generator().manual_seed(int(self.config.view_order_seed) + epoch)
            perm = torch.randperm(n, generator=gen).tolist()
            order = self._view_order = ((first, epoch, n), [i * every for i in perm])
        return order[1][k]

    def next_train(self, step: int) -> Tuple[Cameras, Dict]:
        """One training image (with its ``ins_mask``) and its camera, as nerfstudio's, in step order.

        Each view's camera is moved to the device once and handed out again at later steps (the model never
        modifies it); so are the mask maps, next to the images that ``cache_images`` keeps there."""
        image_idx = self.train_view_at(step)
        cached = self.cached_train[image_idx]
        device = torch.device(self.device)
        for key in ("image", "ins_mask"):
            t = cached.get(key)
            on_device = t is not None and t.device.type == device.type and device.index in (None, t.device.index)
            if t is not None and not on_device and self.config.cache_images == "gpu":
                cached[key] = t.to(device)
        data = cached.copy()  # a copy: the trainer's dict never reaches the cache
        data["image"] = data["image"].to(self.device)
        if "ins_mask" in data:
            data["ins_mask"] = data["ins_mask"].to(self.device)
            # the model keeps what it derives from a view's masks (their layout) until the masks are set again
            data["ins_mask_generation"] = getattr(self, "mask_generation", 0)
        cameras = getattr(self, "_device_cameras", None)
        if cameras is None:
            cameras = self._device_cameras = {}
        camera = cameras.get(image_idx)
        if camera is None:
            camera = self.train_cameras[image_idx : image_idx + 1].to(self.device)
            if camera.metadata is None:
                camera.metadata = {}
            camera.metadata["cam_idx"] = image_idx
            cameras[image_idx] = camera
        return camera, data

    # ------------------------------------------------------------------------------------------
    # sources
    # ------------------------------------------------------------------------------------------
    def _load_langsplat(self, data: Path, names: List[str], sizes: List[Tuple[int, int]]):
        """LangSplat layout; when ``<stem>_local.npy`` and ``<stem>_context.npy`` lie beside ``_f.npy``
        (this project's extension of the layout: the two features before fusion, row-aligned with
        ``_f``), they are used instead and fused with ``fusion_alpha``."""
        folder = data / self.config.language_features_dir
        level = self.config.mask_level
        split = all((folder / f"{n}_local.npy").exists() and (folder / f"{n}_context.npy").exists() for n in names)
        maps, feats, local, context = [], [], [], []
        keep = set(self.masked_views())
        for i, (name, size) in enumerate(zip(names, sizes)):
            if i not in keep:  # a view without masks (mask_every > 1): filled in below, its files not read
                maps.append(torch.full(size, -1, dtype=torch.int16))
                for out in (local, context) if split else (feats,):
                    out.append(None)
                continue
            m, f = read_langsplat(folder, name, level, numbering="reference")  # the official code's mask ids
            f = torch.as_tensor(f).float()
            maps.append(self._to_training_frame(np.asarray(m), i, size))
            if split:
                local.append(torch.as_tensor(read_langsplat(folder, name, level, "local", "reference")[1]).float())
                context.append(torch.as_tensor(read_langsplat(folder, name, level, "context", "reference")[1]).float())
            else:
                feats.append(f)
        for out in (local, context) if split else (feats,):  # the skipped views: no rows, the kept views' width
            width = next(f.shape[1] for f in out if f is not None)
            out[:] = [torch.zeros(0, width) if f is None else f for f in out]
        if split:
            CONSOLE.log(f"LangSplat layout with separate local / context features: fused with alpha {self.config.fusion_alpha}")
            return maps, local, context, None
        if self.config.fusion_alpha != 0.2:
            CONSOLE.log("[yellow]fusion_alpha is ignored for LangSplat features: they come fused")
        return maps, None, None, feats

    def _subset_note(self) -> str:
        """A log line's tail naming the views without masks (``mask_every`` > 1), else empty."""
        n, k = len(self.train_dataset), int(self.config.mask_every)
        if k == 1:
            return ""
        kept = len(self.masked_views())
        return f" (mask_every {k}: {kept} of {n} training views get masks, the other {n - kept} train RGB only)"

    def _preprocess_inputs(self, data: Path, names, cached, source: str):
        """What preprocess_images takes, for the views that get masks (:meth:`masked_views`): uint8 images, their
        names, the config at our mask level, the cache folder, and the given masks (ground truth, for source 'gt')."""
        views = self.masked_views()
        names = [names[v] for v in views]
        cached = [cached[v] for v in views]
        cfg = copy.deepcopy(self.config.preprocess)
        cfg.level = self.config.mask_level
        given_masks = None
        if source == "gt":
            given_masks = [self._gt_mask(data, name) for name in names]
        images = [c["image"].cpu().numpy() for c in cached]
        if images and images[0].dtype != np.uint8:
            images = [np.clip(im * 255.0 + 0.5, 0, 255).astype(np.uint8) for im in images]
        cache_dir = self.config.cache_dir if self.config.cache_dir is not None else data / "oig_cache"
        return images, names, cfg, cache_dir, given_masks

    @contextmanager
    def _interrupt_names_the_cache(self) -> Iterator[None]:
        """:func:`interruptible`, the interrupt filled in with how many training images the cache holds."""
        try:
            with interruptible():
                yield
        except PreprocessingInterrupted as stop:
            data = Path(self.config.dataparser.data)
            cache_dir = Path(self.config.cache_dir if self.config.cache_dir is not None else data / "oig_cache")
            names = [Path(p).stem for p in self.train_dataset.image_filenames]
            cache = FeatureCache(cache_dir) if cache_dir.is_dir() else None
            done = sum(1 for n in names if cache is not None and cache.path_for(n).exists())
            raise PreprocessingInterrupted(stop.signum, cache_dir, done, len(names)) from None

    def _run_preprocessing(self, data: Path, names, sizes, cached, source: str):
        images, kept_names, cfg, cache_dir, given_masks = self._preprocess_inputs(data, names, cached, source)
        try:
            with self._interrupt_names_the_cache():
                results = preprocess_images(images, kept_names, cfg, cache_dir=cache_dir, device=self.device,
                                            masks=given_masks)
        except WeightsNotFoundError:
            check_weights(cfg, sam=needs_sam(cfg, given_masks is not None), flags=NS_TRAIN_FLAGS)  # the flags' names
            raise
        by_view = dict(zip(self.masked_views(), results))
        maps, local, context = [], [], []
        for v, size in enumerate(sizes):
            r = by_view.get(v)
            if r is None:  # a view without masks (mask_every > 1): an empty map, no embeddings
                maps.append(torch.full(size, -1, dtype=torch.int16))
                local.append(_no_rows(results, "local"))
                context.append(_no_rows(results, "context"))
                continue
            maps.append(resize_label_map(torch.as_tensor(np.asarray(r.mask_map)), size))
            local.append(None if r.local is None else torch.as_tensor(r.local))
            context.append(None if r.context is None else torch.as_tensor(r.context))
        if any(c is None for c in context):
            context = None  # local-only features (compute_context=False): alpha must be 0
        return maps, local, context

    def _gt_mask(self, data: Path, name: str) -> np.ndarray:
        """Ground-truth instance map of a synthetic scene (255 = background -> -1), distorted frame."""
        if not hasattr(self, "_gt_cache"):
            path = data / "gt_masks.npz"
            if not path.exists():
                raise FileNotFoundError(f"mask_source 'gt' needs {path} (written by oig-synthetic)")
            self._gt_cache = read_gt_masks(path)
        if name not in self._gt_cache:
            raise KeyError(f"{data / 'gt_masks.npz'} has no mask for image {name}")
        m = self._gt_cache[name].astype(np.int32)
        m[m == MASK_BACKGROUND] = -1
        return m

    def _to_training_frame(self, mask_map: np.ndarray, index: int, size: Tuple[int, int]) -> Tensor:
        """An id map made on the original (distorted) image -> undistorted, training-resolution map."""
        cam = self._original_cameras[index]
        m = mask_map.astype(np.int32)
        dist = cam.distortion_params
        if dist is not None and bool(torch.any(dist != 0)):
            m = _undistort_label_map(m, cam, self.train_dataset.cameras[index])
        return resize_label_map(torch.from_numpy(m), size)


def _no_rows(results, kind: str) -> Optional[Tensor]:
    """An empty [0, D] feature table matching the results' ``kind`` ('local' or 'context') features, or None
    when they have none."""
    for r in results:
        f = getattr(r, kind)
        if f is not None:
            f = torch.as_tensor(f)
            return f.new_zeros((0, *f.shape[1:]))
    return None


def resize_label_map(mask_map: Tensor, size: Tuple[int, int]) -> Tensor:
    """Nearest resize of an id map to (H, W), pixel centres aligned. int16 [H, W] (ids < 32768)"""
    H, W = size
    m = mask_map.long()
    if tuple(m.shape) != (H, W):
        h, w = m.shape
        ys = ((torch.arange(H) + 0.5) * h / H).floor().long().clamp(0, h - 1)
        xs = ((torch.arange(W) + 0.5) * w / W).floor().long().clamp(0, w - 1)
        m = m[ys][:, xs]
    if m.numel() and int(m.max()) > 32767:
        raise ValueError("more than 32767 masks in one image: the mask maps are stored as int16")
    return m.to(torch.int16)


def _undistort_label_map(mask_map: np.ndarray, original: Cameras, undistorted: Cameras) -> np.ndarray:
    """Remap an id map from the distorted camera to nerfstudio's undistorted one (nearest)."""
    import cv2

    h, w = mask_map.shape
    sx, sy = w / float(original.width), h / float(original.height)
    K = original.get_intrinsics_matrices().numpy().astype(np.float64)
    K[0] *= sx
    K[1] *= sy
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    newK = undistorted.get_intrinsics_matrices().numpy().astype(np.float64)
    W2, H2 = int(undistorted.width), int(undistorted.height)
    newK[0] *= sx
    newK[1] *= sy
    newK[0, 2] -= 0.5
    newK[1, 2] -= 0.5
    d = original.distortion_params.numpy()
    dist = np.array([d[0], d[1], d[4], d[5], d[2], d[3], 0, 0], dtype=np.float64)
    size = (max(1, int(round(W2 * sx))), max(1, int(round(H2 * sy))))
    map1, map2 = cv2.initUndistortRectifyMap(K, dist, None, newK, size, cv2.CV_32FC1)
    out = cv2.remap(mask_map.astype(np.float32), map1, map2, interpolation=cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    return out.astype(np.int32)
