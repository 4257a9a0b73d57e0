"""Per-image preprocessing sharded over several worker processes (one per GPU by default).

:func:`~oig_nerfstudio.preprocess.run.preprocess_images` hands its cache misses here when
``PreprocessConfig.num_workers`` resolves to more than one worker (:func:`plan_workers`) and at
least two images are to be computed. With one worker (the default on a CPU or a single GPU)
nothing here runs: the in-process loop is used, unchanged.

How it works (:func:`run_sharded`):

- W worker processes are started with ``torch.multiprocessing.get_context("spawn")`` (spawn, so CUDA
  works in the workers and nothing of the parent's state is forked). Worker r computes the to-do
  images r, r + W, r + 2W, ... (round-robin), on ``cuda:{r % torch.cuda.device_count()}`` when the
  device is CUDA, else on the CPU; the CPU threads are split between the workers (each runs torch
  on ``max(1, cpus // W)`` threads, cpus from the affinity mask).
- Spawned workers import the parent's main module again (not as ``__main__``): a script that calls
  this must keep its work under ``if __name__ == "__main__":`` (console scripts such as ns-train do).
- The images go to the workers as torch uint8 tensors (one flat tensor per worker), which torch's
  multiprocessing reductions share through shared memory (``/dev/shm``) instead of copying them
  through a pipe; a clear error is raised first when ``/dev/shm`` is too small for them.
- Each worker builds its own models (:func:`~oig_nerfstudio.preprocess.per_image.load_models`),
  computes each image with :func:`~oig_nerfstudio.preprocess.per_image.compute_entry` (the same
  function the in-process loop calls) and saves it to the shared
  :class:`~oig_nerfstudio.preprocess.feature_cache.FeatureCache` (atomic writes; workers write
  disjoint entries).
- Workers report each finished image (and, when they raise, the formatted traceback) to the parent,
  which shows the usual rich progress bar and watches the processes, so a worker that dies without
  a word (killed, out of memory) is noticed at once instead of hanging the run.
- At the end every computed entry is read back from the cache. If a worker failed or an image is
  missing, a ``RuntimeError`` names the failed workers (exit code, signal or error text) and says
  how many images are done and how many missing; the finished entries are kept, so running again
  computes only the missing ones.

Decisions:

- Sharding writes through the cache, so it needs a cache folder: an explicit ``num_workers > 1``
  without one raises ``ValueError``; the automatic choice (``num_workers=0`` with several GPUs)
  falls back to one in-process worker with a warning.
- Prebuilt ``models=`` cannot be sent to other processes: an explicit ``num_workers > 1`` with them
  raises ``ValueError``; with ``num_workers=0`` they are used in-process (one worker).

Test hook: the environment variable ``OIG_TEST_KILL_WORKER="RANK:N"`` makes worker RANK kill
itself with SIGKILL after saving N images (N = 0: before building its models);
``"RANK:N:raise"`` makes it raise a RuntimeError there instead. It exists for the tests of the
recovery path; nothing else sets it.

rich is imported inside functions: importing this module is cheap.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
import time
import traceback
import warnings
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.multiprocessing as mp

from oig_nerfstudio.preprocess.feature_cache import FeatureCache
from oig_nerfstudio.preprocess.per_image import (
    ImageFeatures,
    PreprocessConfig,
    compute_entry,
    features_from_entry,
    load_models,
    needs_sam,
    out_of_memory_error,
    progress_bar,
    resolve_device,
)

FAULT_ENV = "OIG_TEST_KILL_WORKER"
"""Test-only fault hook: ``RANK:N`` (SIGKILL) or ``RANK:N:raise`` after worker RANK saved N images,
or ``RANK:N:oom`` (CUDA out of memory, simulated) while it computes the image after those N."""

_MAX_ERROR_BYTES = 3000
"""Error texts are cut to this many bytes, so one message stays below PIPE_BUF (4096) and its
write to the pipe is atomic: a worker killed mid-message cannot leave half a message behind."""


# --------------------------------------------------------------------------------------------------
# how many workers


def resolve_num_workers(num_workers: int, device: torch.device) -> int:
    """The worker count ``num_workers`` means on ``device``: 0 = one per visible GPU when the device
    is CUDA, else 1; a positive count is taken as it is."""
    if int(num_workers) < 0:
        raise ValueError(f"num_workers must be >= 0 (0 = one per visible GPU), got {num_workers}")
    if int(num_workers) > 0:
        return int(num_workers)
    if device.type == "cuda":
        return max(1, torch.cuda.device_count())
    return 1


def plan_workers(
    config: PreprocessConfig,
    device: Optional[Union[str, torch.device]],
    num_todo: int,
    has_cache: bool,
    has_models: bool,
) -> int:
    """Worker processes to use for ``num_todo`` cache misses; 1 means the in-process loop.

    Raises ValueError when ``config.num_workers > 1`` was asked for explicitly but cannot be
    honoured (prebuilt models given, or no cache folder); the automatic choice (0) falls back to 1.
    """
    requested = int(config.num_workers)
    if requested < 0:
        raise ValueError(f"num_workers must be >= 0 (0 = one per visible GPU), got {requested}")
    if has_models:
        if requested > 1:
            raise ValueError(
                f"num_workers={requested} runs the preprocessing in worker processes, which build their own "
                "models: prebuilt models= cannot be sent to them. Pass models=None, or num_workers=1 to use them"
            )
        return 1
    if requested == 1:
        return 1
    workers = resolve_num_workers(requested, resolve_device(device, config))
    if workers > 1 and not has_cache:
        if requested > 1:
            raise ValueError(
                f"num_workers={requested} shards the images over worker processes that write into the feature "
                "cache: sharding needs a cache folder (cache_dir), or use num_workers=1"
            )
        warnings.warn(
            f"{workers} GPUs are visible but no cache folder was given: preprocessing runs in one process "
            "(sharding over GPUs needs a cache folder)",
            stacklevel=3,
        )
        return 1
    return max(1, min(workers, num_todo))


def _cpu_count() -> int:
    """CPUs this process may run on (the affinity mask where there is one, e.g. in a container)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


# --------------------------------------------------------------------------------------------------
# the worker side


@dataclass
class _Shard:
    """What one worker computes (pickled to the spawned process; tensors travel in shared memory)."""

    rank: int
    device: str
    threads: int
    config: PreprocessConfig
    settings: Dict[str, Any]
    cache_dir: str
    names: List[str]
    keys: List[str]
    pixels: torch.Tensor
    """Flat uint8: the shard's [H, W, 3] images one after another."""
    image_shapes: List[Tuple[int, ...]]
    masks: Optional[torch.Tensor]
    """Flat int32: the shard's given [H, W] mask maps one after another (None: SAM's masks)."""
    mask_shapes: List[Tuple[int, ...]]


def _pack(arrays: Sequence[np.ndarray], dtype: torch.dtype) -> torch.Tensor:
    """One flat tensor in shared memory holding the arrays one after another (one shared-memory
    file per worker, however many images: no file-descriptor limit to hit)."""
    flat = torch.empty(sum(int(a.size) for a in arrays), dtype=dtype)
    flat.share_memory_()
    offset = 0
    for a in arrays:
        flat[offset : offset + a.size] = torch.from_numpy(np.ascontiguousarray(a).reshape(-1))
        offset += a.size
    return flat


def _unpack(flat: torch.Tensor, shapes: Sequence[Tuple[int, ...]]) -> List[np.ndarray]:
    out, offset = [], 0
    for shape in shapes:
        n = int(np.prod(shape))
        out.append(flat[offset : offset + n].view(*shape).numpy())
        offset += n
    return out


def _fault_hook(rank: int) -> Callable[..., None]:
    """The test-only fault of :data:`FAULT_ENV` for worker ``rank``: call it with the number of
    images saved so far (``computing``: while computing the next one; only ``oom`` fires then)."""
    spec = os.environ.get(FAULT_ENV, "").strip()
    if not spec:
        return lambda saved, computing=False: None
    parts = spec.split(":")
    mode = parts[2] if len(parts) == 3 else "kill"
    if len(parts) not in (2, 3) or not parts[0].isdigit() or not parts[1].isdigit() or mode not in ("kill", "raise", "oom"):
        raise ValueError(f"{FAULT_ENV} must be RANK:N, RANK:N:kill, RANK:N:raise or RANK:N:oom, got {spec!r}")
    target, after = int(parts[0]), int(parts[1])

    def check(saved: int, computing: bool = False) -> None:
        if rank != target or saved != after or computing != (mode == "oom"):
            return
        if mode == "oom":
            raise torch.cuda.OutOfMemoryError(f"CUDA out of memory ({FAULT_ENV}: simulated in worker {rank})")
        if mode == "raise":
            raise RuntimeError(f"{FAULT_ENV}: worker {rank} raises after {saved} images (test hook)")
        os.kill(os.getpid(), signal.SIGKILL)

    return check


def _worker(shard: _Shard, conn: Any) -> None:
    """Entry point of one worker process: compute and cache the shard, reporting on ``conn``."""
    try:
        torch.set_num_threads(shard.threads)
        device = torch.device(shard.device)
        if device.type == "cuda":
            torch.cuda.set_device(device)
        fault = _fault_hook(shard.rank)
        fault(0)
        models = load_models(shard.config, device, sam=needs_sam(shard.config, shard.masks is not None))
        cache = FeatureCache(shard.cache_dir)
        images = _unpack(shard.pixels, shard.image_shapes)
        given = _unpack(shard.masks, shard.mask_shapes) if shard.masks is not None else [None] * len(images)
        start = time.perf_counter()
        for j, (name, key) in enumerate(zip(shard.names, shard.keys)):
            try:
                fault(j, computing=True)
                entry = compute_entry(images[j], shard.config, models, shard.settings, start, given[j])
            except torch.cuda.OutOfMemoryError as err:
                raise out_of_memory_error(name, shard.config, err, cached=True) from err
            cache.save(name, key, entry)
            conn.send(("done", shard.rank, name))
            fault(j + 1)
    except BaseException:  # noqa: BLE001 (KeyboardInterrupt too: the parent must hear why)
        text = traceback.format_exc().encode()[-_MAX_ERROR_BYTES:].decode(errors="replace")
        try:
            conn.send(("error", shard.rank, text))
        except Exception:
            pass
        _exit(conn, 1)
    _exit(conn, 0)


def _exit(conn: Any, code: int) -> None:
    """End a worker at once. Its entries are saved and fsynced and its messages sent; the
    interpreter's normal teardown of torch and the models would only add seconds per worker."""
    conn.close()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


# --------------------------------------------------------------------------------------------------
# the parent side


def _check_shared_memory(nbytes: int) -> None:
    """Fail early, with advice, when /dev/shm cannot hold the images (Docker's default is 64 MiB)."""
    if not os.path.isdir("/dev/shm"):
        return
    try:
        free = shutil.disk_usage("/dev/shm").free
    except OSError:
        return
    if nbytes > free:
        raise RuntimeError(
            f"sharded preprocessing shares the images with its workers through /dev/shm: it needs "
            f"{nbytes / 2**20:.0f} MiB there but only {free / 2**20:.0f} MiB is free. Enlarge it (Docker: "
            "--shm-size or --ipc=host), or preprocess in one process with num_workers=1"
        )


def _describe_exit(code: Optional[int]) -> str:
    if code is None:
        return "did not exit"
    if code < 0:
        try:
            return f"was killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def run_sharded(
    todo: Sequence[Tuple[np.ndarray, str, Optional[np.ndarray]]],
    names: Sequence[str],
    config: PreprocessConfig,
    settings: Dict[str, Any],
    cache: FeatureCache,
    device: Optional[Union[str, torch.device]],
    workers: int,
    progress: Union[bool, str] = True,
    given_masks: bool = False,
) -> List[ImageFeatures]:
    """Compute cache misses in ``workers`` spawned processes and return their features.

    Args:
        todo: per image to compute, ``(uint8 [H, W, 3] image, cache key, given int32 mask map or None)``
            as :func:`~oig_nerfstudio.preprocess.run.preprocess_images` prepares them.
        names: the images' names, same order.
        config: the settings.
        settings: the cache settings stored in each entry's meta.
        cache: the shared cache every worker saves into.
        device: the device asked for (CUDA: the workers use every visible GPU round-robin).
        workers: how many processes (> 1).
        progress: show the progress (a rich bar on a terminal, plain lines in a log; ``"log"``: the lines only).
        given_masks: whether the mask maps in ``todo`` are given (SAM is then not built).

    Returns:
        one :class:`~oig_nerfstudio.preprocess.per_image.ImageFeatures` per image (``from_cache=False``),
        read back from the cache.

    Raises:
        RuntimeError: a worker failed or an image is missing; the finished entries stay in the cache.
    """
    if len(todo) != len(names):
        raise ValueError(f"got {len(todo)} images but {len(names)} names")
    dev = resolve_device(device, config)
    num_gpus = torch.cuda.device_count() if dev.type == "cuda" else 0
    threads = max(1, _cpu_count() // workers)
    nbytes = sum(arr.nbytes + (0 if given is None else given.nbytes) for arr, _, given in todo)
    _check_shared_memory(nbytes)

    shards: List[_Shard] = []
    for rank in range(workers):
        picked = list(range(rank, len(todo), workers))  # round-robin
        images = [todo[j][0] for j in picked]
        masks = [todo[j][2] for j in picked] if given_masks else None
        shards.append(
            _Shard(
                rank=rank,
                device=f"cuda:{rank % num_gpus}" if num_gpus else str(dev),
                threads=threads,
                config=config,
                settings=settings,
                cache_dir=str(cache.cache_dir),
                names=[names[j] for j in picked],
                keys=[todo[j][1] for j in picked],
                pixels=_pack(images, torch.uint8),
                image_shapes=[tuple(a.shape) for a in images],
                masks=_pack(masks, torch.int32) if masks is not None else None,
                mask_shapes=[tuple(m.shape) for m in masks] if masks is not None else [],
            )
        )

    # Plain Process objects, not torch.multiprocessing.spawn(): spawn's join terminates every other
    # worker as soon as one fails, which would throw away the survivors' work; here they finish
    # their shards and only the dead worker's remaining images are left to a re-run.
    # One pipe per worker rather than one shared Queue: a shared queue's writers take a common lock,
    # and a worker killed while holding it would block every other worker's messages for good.
    ctx = mp.get_context("spawn")
    procs, readers = [], {}
    errors: Dict[int, str] = {}
    bar = progress_bar(progress)
    try:
        for shard in shards:
            reader, writer = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_worker, args=(shard, writer), name=f"oig-preprocess-{shard.rank}", daemon=True)
            proc.start()
            writer.close()  # the worker holds the only write end: its exit shows as end-of-file here
            procs.append(proc)
            readers[reader] = shard.rank
        if bar is not None:
            bar.start()
            task = bar.add_task(f"OpenInsGaussian preprocessing ({workers} workers)", total=len(todo))

        def handle(message: Tuple[Any, ...]) -> None:
            kind, rank, payload = message
            if kind == "done" and bar is not None:
                bar.advance(task)
            elif kind == "error":
                errors[rank] = payload

        while readers or any(p.exitcode is None for p in procs):
            # Wake on a message, on a worker's end (its sentinel) or after a second at the latest,
            # so a worker that dies without a message never leaves the parent waiting.
            watched = list(readers) + [p.sentinel for p in procs if p.exitcode is None]
            for ready in wait(watched, timeout=1.0):
                if ready not in readers:
                    continue
                try:
                    handle(ready.recv())
                except EOFError:  # the worker ended and everything it sent was read
                    ready.close()
                    del readers[ready]
            if not readers:
                for p in procs:  # every write end is closed: the workers are ending
                    p.join(timeout=1.0)
    finally:
        if bar is not None:
            bar.stop()
        for p in procs:
            if p.is_alive():  # the parent was interrupted: do not leave workers behind
                p.terminate()
        for p in procs:
            p.join(timeout=10.0)
            if p.is_alive():
                p.kill()
                p.join()
        for reader in readers:
            reader.close()

    results: List[Optional[ImageFeatures]] = []
    missing: List[str] = []
    for (arr, key, _), name in zip(todo, names):
        found = cache.lookup(name, key, need_local=config.compute_local, need_context=config.compute_context)
        if found.status == "hit":
            results.append(features_from_entry(name, found.entry, arr.shape[:2], from_cache=False))
        else:
            results.append(None)
            missing.append(name)
    failed = [f"worker {s.rank} ({s.device}) {_describe_exit(p.exitcode)}" for s, p in zip(shards, procs) if p.exitcode != 0]
    if failed or missing:
        who = "; ".join(failed) or "no worker failed"
        shown = ", ".join(repr(n) for n in missing[:5]) + (", ..." if len(missing) > 5 else "")
        message = (
            f"sharded preprocessing over {workers} workers failed: {who}. {len(todo) - len(missing)} of the "
            f"{len(todo)} images to compute are done and cached, {len(missing)} missing"
            + (f" ({shown})" if missing else "")
            + ". Finished entries are written atomically and kept: running again computes only the missing images."
        )
        for rank in sorted(errors):
            message += f"\n\nworker {rank} error:\n{errors[rank].rstrip()}"
        raise RuntimeError(message)
    return [r for r in results if r is not None]


__all__ = ["FAULT_ENV", "plan_workers", "resolve_num_workers", "run_sharded"]
