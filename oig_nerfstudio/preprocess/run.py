"""Preprocessing of a scene's training images: the entry point the datamanager calls (docs/method.md, "Preprocessing").

:func:`preprocess_images` takes the training images (as nerfstudio caches them: [H, W, 3] uint8
numpy or torch, undistorted) and a stable name per image, and returns one
:class:`~oig_nerfstudio.preprocess.per_image.ImageFeatures` per image. Each image is computed by
:func:`~oig_nerfstudio.preprocess.per_image.compute_entry` and stored in the
:class:`~oig_nerfstudio.preprocess.feature_cache.FeatureCache`.

Images already in the cache with the same pixels and settings are not recomputed, and the models
are built only if some image misses the cache. Processes sharing a cache folder (two trainings on one
data folder) split the work: each entry is computed under a lock file by one process, and the
others wait for it (:meth:`~oig_nerfstudio.preprocess.feature_cache.FeatureCache.try_lock`); a
dead process's entries are taken over.

With several GPUs (``PreprocessConfig.num_workers``, default one worker per visible GPU) the cache
misses are computed by worker processes, one per GPU, all saving into the same cache
(:mod:`oig_nerfstudio.preprocess.sharded`); with one worker (CPU, one GPU), in this process.
"""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path
from typing import Any, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from oig_nerfstudio.preprocess.feature_cache import CacheEntry, CacheWarning, FeatureCache, image_digest, make_key
from oig_nerfstudio.preprocess.per_image import (
    ImageFeatures,
    PreprocessConfig,
    PreprocessModels,
    cache_settings,
    check_models_match,
    compute_entry,
    features_from_entry,
    load_models,
    needs_sam,
    out_of_memory_error,
    progress_bar,
    resolve_device,
    to_mask_map,
    to_uint8_rgb,
)
from oig_nerfstudio.preprocess.sharded import plan_workers, run_sharded

LOCK_POLL_SECONDS = 0.25
"""How often a process waiting for another process's entries looks for them."""
WAIT_TIMEOUT_SECONDS = 1800.0
"""How long to wait for another process's entries without any of them appearing before computing them here."""


class PreprocessingStopped(RuntimeError):
    """``preprocess_images`` ended early because its ``stop`` event was set."""


def preprocess_images(
    images: Sequence[Any],
    names: Sequence[str],
    config: PreprocessConfig,
    cache_dir: Optional[Union[str, Path]],
    device: Optional[Union[str, torch.device]] = None,
    models: Optional[PreprocessModels] = None,
    progress: Union[bool, str] = True,
    masks: Optional[Sequence[Any]] = None,
    wait_timeout: float = WAIT_TIMEOUT_SECONDS,
    stop: Optional[threading.Event] = None,
) -> List[ImageFeatures]:
    """Mask maps and local + context features of every image, using the cache.

    Args:
        images: [H, W, 3] uint8 RGB images (numpy or torch; [H, W, 4] and float in [0, 1] accepted).
        names: one stable, unique name per image (e.g. the image file name): the cache entry's name.
        config: the settings.
        cache_dir: cache folder (e.g. ``<data>/oig_cache``); None disables caching (and sharding).
        device: device of the models (overrides ``config.device``); ignored when ``models`` is given.
            With several workers on CUDA, every visible GPU is used (``CUDA_VISIBLE_DEVICES`` limits them).
        models: prebuilt models; None builds them, only if some image misses the cache. Prebuilt
            models run in this process: ``config.num_workers=0`` then means one worker, and an
            explicit ``num_workers > 1`` is a ValueError.
        progress: show the progress (images done, images/s): a rich bar on a terminal, plain lines in a log;
            ``"log"``: the plain lines only (off a terminal), for a background process.
        masks: optional given mask maps instead of SAM's, one [H, W] int array per image (-1 = none,
            same frame and resolution as its image), e.g. ground-truth instances. SAM is then neither
            built nor run; ids are renumbered 0..n-1 in increasing order, ids without pixels dropped.
        wait_timeout: seconds to wait for entries another process is computing (it holds their
            locks) without any of them appearing; then this process computes them itself. A dead
            process's locks are taken over at once.
        stop: an optional ``threading.Event``: once set, no further image is started in this process and
            :class:`PreprocessingStopped` is raised (the images finished by then are cached); a background
            thread's way to end early.

    Returns:
        one :class:`ImageFeatures` per image, in order (tensors on the CPU; the mask map at
        preprocessing resolution, :meth:`ImageFeatures.mask_map_at` resizes it).

    Raises:
        RuntimeError: with several workers, when a worker died or failed; the entries finished by
            then are kept, so calling again computes only the missing images.
    """
    images = list(images)
    names = list(names)
    if len(images) != len(names):
        raise ValueError(f"got {len(images)} images but {len(names)} names: give one name per image")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:5]
        raise ValueError(f"image names must be unique (they name cache entries); repeated: {dup}")
    if masks is not None and len(masks) != len(images):
        raise ValueError(f"got {len(images)} images but {len(masks)} given mask maps: give one per image")
    if models is not None and models.sam is not None:
        model_device = models.sam.device
    elif models is not None and models.clip is not None:
        model_device = models.clip.device
    else:
        model_device = resolve_device(device, config)
    settings = cache_settings(config, model_device)
    settings["mask_source"] = "sam" if masks is None else "given"
    cache = FeatureCache(cache_dir) if cache_dir is not None else None

    prepared: List[Tuple[np.ndarray, str, Optional[np.ndarray]]] = []
    results: List[Optional[ImageFeatures]] = [None] * len(images)
    todo: List[int] = []
    unusable: List[str] = []
    for i, (image, name) in enumerate(zip(images, names)):
        arr = to_uint8_rgb(image)
        given = None if masks is None else to_mask_map(masks[i], arr.shape[:2])
        digest = image_digest(arr) if given is None else image_digest(arr) + image_digest(given)
        key = make_key(digest, settings)
        prepared.append((arr, key, given))
        if cache is None:
            todo.append(i)
            continue
        found = cache.lookup(name, key, need_local=config.compute_local, need_context=config.compute_context)
        if found.status == "hit":
            results[i] = features_from_entry(name, found.entry, arr.shape[:2], from_cache=True)
        else:
            todo.append(i)
            if found.status in ("stale", "corrupt"):
                unusable.append(f"{name}: {found.reason}")
    if unusable:
        shown = "; ".join(unusable[:5]) + (f"; ... ({len(unusable) - 5} more)" if len(unusable) > 5 else "")
        warnings.warn(f"{len(unusable)} feature cache entries are recomputed: {shown}", CacheWarning, stacklevel=2)

    remaining, forced = todo, set()
    while remaining:
        waiting, models = _compute(remaining, forced, prepared, names, results, config, settings, cache, device,
                                   models, progress, masks is not None, stop)
        if not waiting:
            break
        remaining, forced = _wait_for_others(waiting, prepared, names, results, config, cache, wait_timeout, progress,
                                             stop)
    return [r for r in results if r is not None]


def _compute(
    todo: List[int],
    forced: set,
    prepared: List[Tuple[np.ndarray, str, Optional[np.ndarray]]],
    names: List[str],
    results: List[Optional[ImageFeatures]],
    config: PreprocessConfig,
    settings: dict,
    cache: Optional[FeatureCache],
    device: Optional[Union[str, torch.device]],
    models: Optional[PreprocessModels],
    progress: Union[bool, str],
    given_masks: bool,
    stop: Optional[threading.Event] = None,
) -> Tuple[List[int], Optional[PreprocessModels]]:
    """Compute the images ``todo`` whose entries this process can lock, filling ``results``.

    Returns:
        the images another live process is computing (their locks are held elsewhere), and the
        models (built here if some image was computed in this process).
    """
    workers = plan_workers(config, device, len(todo), has_cache=cache is not None, has_models=models is not None)
    if workers > 1:
        assert cache is not None  # plan_workers never shards without a cache folder
        locks, waiting, mine = {}, [], []
        try:
            for i in todo:
                lock = cache.try_lock(names[i], take_over=i in forced)
                if lock is None:
                    waiting.append(i)
                    continue
                locks[i] = lock
                if not _from_cache(i, prepared, names, results, config, cache):  # finished meanwhile?
                    mine.append(i)
            if mine:
                computed = run_sharded(
                    [prepared[i] for i in mine], [names[i] for i in mine], config, settings, cache, device, workers,
                    progress=progress, given_masks=given_masks,
                )
                for i, feats in zip(mine, computed):
                    results[i] = feats
        finally:
            for lock in locks.values():
                cache.release(lock)
        return waiting, models

    waiting = []
    checked = False
    bar = progress_bar(progress)
    start = time.perf_counter()
    if bar is not None:
        bar.start()
        task = bar.add_task("OpenInsGaussian preprocessing", total=len(todo))
    try:
        for i in todo:
            if stop is not None and stop.is_set():
                raise PreprocessingStopped(f"preprocessing stopped before {names[i]}")
            arr, key, given = prepared[i]
            lock = None
            if cache is not None:
                lock = cache.try_lock(names[i], take_over=i in forced)
                if lock is None:  # another process computes it: collect it afterwards
                    waiting.append(i)
                    continue
            try:
                if lock is not None and _from_cache(i, prepared, names, results, config, cache):
                    pass  # another process finished it between the lookup and the lock
                else:
                    if models is None:  # built only once some image is really computed here
                        models = load_models(config, device, sam=needs_sam(config, given_masks))
                    if not checked:
                        check_models_match(config, models, need_sam=needs_sam(config, given_masks))
                        checked = True
                    try:
                        entry = compute_entry(arr, config, models, settings, start, given)
                    except torch.cuda.OutOfMemoryError as err:
                        raise out_of_memory_error(names[i], config, err, cached=cache is not None) from err
                    if cache is not None:
                        cache.save(names[i], key, entry)
                    # Same float16 rounding as a cache hit, so a first run and a re-run agree exactly.
                    stored = CacheEntry(
                        mask_map=entry.mask_map,
                        local=None if entry.local is None else entry.local.astype(np.float16).astype(np.float32),
                        context=None if entry.context is None else entry.context.astype(np.float16).astype(np.float32),
                        scores=entry.scores,
                    )
                    results[i] = features_from_entry(names[i], stored, arr.shape[:2], from_cache=False)
            finally:
                if lock is not None:
                    cache.release(lock)
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
    return waiting, models


def _from_cache(i: int, prepared, names, results, config: PreprocessConfig, cache: FeatureCache) -> bool:
    """Fill ``results[i]`` from the cache if its entry is there and usable."""
    arr, key, _ = prepared[i]
    found = cache.lookup(names[i], key, need_local=config.compute_local, need_context=config.compute_context)
    if found.status != "hit":
        return False
    results[i] = features_from_entry(names[i], found.entry, arr.shape[:2], from_cache=True)
    return True


def _wait_for_others(
    waiting: List[int],
    prepared,
    names: List[str],
    results: List[Optional[ImageFeatures]],
    config: PreprocessConfig,
    cache: FeatureCache,
    wait_timeout: float,
    progress: Union[bool, str],
    stop: Optional[threading.Event] = None,
) -> Tuple[List[int], set]:
    """Wait for the entries other processes are computing, filling ``results`` as they appear (until ``stop`` is
    set: :class:`PreprocessingStopped`).

    Returns:
        the images still to compute here, because their holder let go without a usable entry (it
        failed, died or hung: its lock was released or went stale), and, of those, the ones whose
        holder made no progress for ``wait_timeout`` seconds (their locks are taken over).
    """
    pending = list(waiting)
    again: List[int] = []
    holders = {str((cache.holder(names[i]) or {}).get("pid", "?")) for i in pending}
    bar = progress_bar(progress)
    if bar is not None:
        bar.start()
        task = bar.add_task(f"Waiting for entries another process computes (pid {', '.join(sorted(holders))})",
                            total=len(pending))
    last_progress = time.monotonic()
    try:
        while pending:
            still = []
            for i in pending:
                if _from_cache(i, prepared, names, results, config, cache):
                    last_progress = time.monotonic()
                    if bar is not None:
                        bar.advance(task)
                elif cache.holder(names[i]) is None:
                    again.append(i)  # nobody computes it any more: this process does
                else:
                    still.append(i)
            pending = still
            if pending and time.monotonic() - last_progress > wait_timeout:
                warnings.warn(
                    f"{len(pending)} feature cache entries locked by another process made no progress for "
                    f"{wait_timeout:.0f} s (e.g. {cache.lock_path(names[pending[0]])}): computing them here",
                    CacheWarning, stacklevel=3,
                )
                return again + pending, set(pending)
            if pending and stop is not None and stop.is_set():
                raise PreprocessingStopped(f"preprocessing stopped while waiting for {names[pending[0]]}")
            if pending:
                time.sleep(LOCK_POLL_SECONDS)
    finally:
        if bar is not None:
            bar.stop()
    return again, set()


__all__ = ["preprocess_images"]
