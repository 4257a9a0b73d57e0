"""Preprocessing overlapped with the RGB stage.

Masks and language features are first needed at the instance stage, and preprocessing needs only
the images. So, when training starts, :class:`BackgroundPreprocess` runs
:func:`~oig_nerfstudio.preprocess.run.preprocess_images` in a spawned process (its own CUDA
context on the same GPU, its own Python interpreter: no lock shared with the training loop) that
writes every image into the feature cache. At the instance stage's first step the datamanager
waits for it (:meth:`BackgroundPreprocess.wait`, which says how long it waited) and reads the cache,
which then holds every image.

If the process fails, the error (its traceback) is raised at that wait, after the images it
finished are cached; the sequential path then recomputes only the rest.
"""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from pathlib import Path
from typing import Any, List, Optional, Sequence, Union

import numpy as np
import torch

from oig_nerfstudio.preprocess.per_image import PreprocessConfig
from oig_nerfstudio.preprocess.run import preprocess_images

GPU_MEMORY_NEEDED_GB = 12.0
"""Free GPU memory wanted before SAM ViT-H + CLIP start beside training (their peak with the CUDA
defaults is about 8 GB; the rest is room for the RGB stage's growth through densification)."""


def _child(conn, images: List[np.ndarray], names: List[str], config: PreprocessConfig, cache_dir: str,
           device: str, masks: Optional[List[np.ndarray]], threads: int) -> None:
    """The background process: compute every image into the cache, then report."""
    try:
        if threads > 0:
            torch.set_num_threads(threads)
        preprocess_images(images, names, config, cache_dir=cache_dir, device=device, progress="log", masks=masks)
        conn.send(("ok", len(images)))
    except BaseException:  # everything, so the parent always hears why
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


class BackgroundPreprocessError(RuntimeError):
    """The background preprocessing failed; the message holds its traceback."""


class BackgroundPreprocess:
    """``preprocess_images`` running in a spawned process; :meth:`wait` joins it.

    Use :meth:`start`; the images and given masks travel to the child once, pickled.
    """

    def __init__(self, process, conn, started: float, num_images: int):
        self.process = process
        self.conn = conn
        self.started = started
        self.num_images = num_images
        self.waited_seconds: Optional[float] = None

    @classmethod
    def start(cls, images: Sequence[np.ndarray], names: Sequence[str], config: PreprocessConfig,
              cache_dir: Union[str, Path], device: Union[str, torch.device],
              masks: Optional[Sequence[np.ndarray]] = None, threads: int = 0) -> "BackgroundPreprocess":
        """Spawn the process. ``threads``: torch CPU threads in the child (0: torch's default)."""
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_child,
            args=(child, list(images), list(names), config, str(cache_dir), str(device),
                  None if masks is None else list(masks), int(threads)),
            name="oig-background-preprocess",
            daemon=True,
        )
        proc.start()
        child.close()
        return cls(proc, parent, time.perf_counter(), len(images))

    def done(self) -> bool:
        """Whether the process has finished (successfully or not)."""
        return not self.process.is_alive()

    def wait(self, timeout: Optional[float] = None) -> float:
        """Block until the process ends; returns the seconds waited.

        Raises:
            BackgroundPreprocessError: the process failed (its traceback), died without a word (its exit
                code: e.g. killed for memory), or ``timeout`` passed.
        """
        t0 = time.perf_counter()
        message: Any = None
        if self.conn.poll(timeout):
            try:
                message = self.conn.recv()
            except EOFError:
                message = None
        self.process.join(timeout=None if message is not None else 5.0)
        self.waited_seconds = time.perf_counter() - t0
        if message is None:
            if self.process.is_alive():
                self.process.terminate()
                raise BackgroundPreprocessError(f"background preprocessing did not finish within {timeout} s")
            raise BackgroundPreprocessError(
                f"background preprocessing died with exit code {self.process.exitcode} (killed, or out of memory?)"
            )
        status, payload = message
        if status != "ok":
            raise BackgroundPreprocessError(f"background preprocessing failed:\n{payload}")
        return self.waited_seconds


def gpu_has_room(device: torch.device, needed_gb: float = GPU_MEMORY_NEEDED_GB) -> bool:
    """Whether the CUDA device has ``needed_gb`` free for SAM + CLIP beside training (always True on a CPU)."""
    device = torch.device(device)
    if device.type != "cuda":
        return True
    free, _ = torch.cuda.mem_get_info(device)
    return free / 2**30 >= needed_gb
