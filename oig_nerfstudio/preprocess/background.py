"""Preprocessing overlapped with the RGB stage.

Masks and language features are first needed at the instance stage, and preprocessing needs only
the images. So, when training starts, :class:`BackgroundPreprocess` runs
:func:`~oig_nerfstudio.preprocess.run.preprocess_images` beside the training, writing every image into
the feature cache, in one of two ways (``mode``):

- ``"process"`` (the default): a spawned process, with its own CUDA context on the same GPU and its own
  Python interpreter (no lock shared with the training loop). The GPU runs one context at a time, so the
  two take turns on it, each in time slices.
- ``"thread"``: a thread of the training process, on its own CUDA stream. One context: the GPU can run the
  two's kernels side by side, but the thread's Python shares the training loop's interpreter lock, and the
  process's allocator statistics (the stages' ``peak_memory_gb``) include the preprocessing's memory. The
  models' builds seed only the CPU random stream and restore it, so the training's GPU random stream (which
  densification draws from) is not touched. When the process exits with the thread still running (an
  interrupt), the thread starts no further image and the exit waits for the one in progress
  (:meth:`BackgroundPreprocess.stop`): the images finished are cached.

At the instance stage's first step the datamanager waits for it (:meth:`BackgroundPreprocess.wait`, which
says how long it waited) and reads the cache, which then holds every image.

If the process fails, the error (its traceback) is raised at that wait, after the images it
finished are cached; the sequential path then recomputes only the rest.

A spawned process reads its arguments only after it has imported the parent's main module (``ns-train``'s, with
all of nerfstudio), and the parent's ``Process.start`` blocks until they are read. So the images and masks (a
gigabyte at 1080p) do not travel as the process's arguments: a helper thread sends them through a pipe of their
own, and the training starts without waiting for the child's imports.

A process whose training process is killed outright (SIGKILL, the out-of-memory killer: no exit handler ends the
child) notices within :data:`PARENT_POLL_SECONDS`, starts no further image and ends; what it finished stays cached.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing as mp
import os
import threading
import time
import traceback
from pathlib import Path
from typing import Any, List, Literal, Optional, Sequence, Union

import numpy as np
import torch

from oig_nerfstudio.preprocess.per_image import PreprocessConfig
from oig_nerfstudio.preprocess.run import preprocess_images

STOP_TIMEOUT_SECONDS = 300.0
"""The longest a stopped background thread is waited for (its image in progress, or its models' build)."""

PARENT_POLL_SECONDS = 1.0
"""How often a background process checks that the training process that started it is still there."""

GPU_MEMORY_NEEDED_GB = 12.0
"""Free GPU memory wanted before SAM ViT-H + CLIP start beside training (their peak with the CUDA
defaults is about 8 GB; the rest is room for the RGB stage's growth through densification)."""


def _child(conn, images: List[np.ndarray], names: List[str], config: PreprocessConfig, cache_dir: str,
           device: str, masks: Optional[List[np.ndarray]], threads: int, stop: Optional[threading.Event] = None) -> None:
    """The background process (or thread): compute every image into the cache, then report."""
    try:
        if threads > 0:
            torch.set_num_threads(threads)
        preprocess_images(images, names, config, cache_dir=cache_dir, device=device, progress="log", masks=masks,
                          stop=stop)
        conn.send(("ok", len(images)))
    except BaseException:  # everything, so the parent always hears why
        _report_error(conn, traceback.format_exc())
    finally:
        conn.close()


def _report_error(conn, message: str) -> None:
    """Send an error to the waiting side and close the pipe, unless it is closed already (the report was sent) or
    the waiting side is gone (an orphaned process: :func:`_watch_parent`), where nobody is left to hear it."""
    if not conn.closed:
        with contextlib.suppress(OSError):
            conn.send(("error", message))
        conn.close()


BackgroundMode = Literal["process", "thread"]
"""Where the overlapped preprocessing runs (module docstring)."""


def _watch_parent(parent_pid: int, stop: threading.Event, poll: float = PARENT_POLL_SECONDS) -> None:
    """A background process's watcher thread: once the training process that started it is gone (killed, out of
    memory: no exit handler ran to end the child), set ``stop``, so the child starts no further image and ends. The
    images it finished stay cached for the resumed run. Ends by itself once ``stop`` is set."""
    while not stop.wait(poll):
        if os.getppid() != parent_pid:  # reparented: to init, or to a subreaper
            stop.set()


def _process_child(conn, payload, names: List[str], config: PreprocessConfig, cache_dir: str, device: str,
                   threads: int, parent_pid: Optional[int] = None) -> None:
    """The background process: receive the images and masks from the parent's sender thread, then :func:`_child`,
    ending early (:func:`_watch_parent`) if the parent ``parent_pid`` goes away."""
    stop = threading.Event()
    if parent_pid is not None:
        threading.Thread(target=_watch_parent, args=(parent_pid, stop), name="oig-watch-parent", daemon=True).start()
    try:
        try:
            images, masks = payload.recv()
            payload.close()
        except BaseException:  # the parent went away before sending everything
            _report_error(conn, "the images never arrived from the training process:\n" + traceback.format_exc())
            return
        _child(conn, images, names, config, cache_dir, device, masks, threads, stop)
    finally:
        stop.set()  # ends the watcher


def _send_payload(payload, images: List[np.ndarray], masks: Optional[List[np.ndarray]]) -> None:
    """The parent's sender thread: the images and masks to the child (the send blocks until the child reads them,
    after its imports). A child that died first leaves a broken pipe, ignored here: the wait reports the death."""
    try:
        payload.send((images, masks))
    except OSError:  # BrokenPipeError, ConnectionResetError
        pass
    finally:
        payload.close()


def _thread_child(conn, images: List[np.ndarray], names: List[str], config: PreprocessConfig, cache_dir: str,
                  device: str, masks: Optional[List[np.ndarray]], stop: threading.Event) -> None:
    """The background thread: :func:`_child` on a CUDA stream of its own (the current stream is per thread), so
    its kernels need not wait behind the training's; its cached GPU memory is handed back at the end."""
    try:
        dev = torch.device(device)
        on_cuda = dev.type == "cuda"
        with contextlib.ExitStack() as scope:
            if on_cuda:
                scope.enter_context(torch.cuda.device(dev))
                scope.enter_context(torch.cuda.stream(torch.cuda.Stream(dev)))
            try:
                _child(conn, images, names, config, cache_dir, device, masks, 0, stop)  # CPU threads are process-wide
            finally:
                if on_cuda:
                    torch.cuda.empty_cache()  # also after a failure or a stop
    except BaseException:  # before _child could report (it closes the pipe when it has): the waiting side hears why
        _report_error(conn, traceback.format_exc())


class BackgroundPreprocessError(RuntimeError):
    """The background preprocessing failed; the message holds its traceback."""


class BackgroundPreprocess:
    """``preprocess_images`` running in a spawned process or a thread (module docstring); :meth:`wait` joins it.

    Use :meth:`start`; in a process, the images and given masks travel to the child once, pickled, through a pipe
    of their own (module docstring).
    """

    def __init__(self, process, conn, started: float, num_images: int, stop: Optional[threading.Event] = None,
                 sender: Optional[threading.Thread] = None):
        self.process = process
        self.conn = conn
        self.started = started
        self.num_images = num_images
        self.waited_seconds: Optional[float] = None
        self._stop = stop
        self._sender = sender
        if stop is not None:  # a thread still running when the interpreter exits would abort it (C++ terminate)
            atexit.register(self.stop)
        if sender is not None:  # so would the sender thread, still blocked in its send
            atexit.register(self._end_sender)

    def _end_sender(self, timeout: float = 30.0) -> None:
        """At the interpreter's exit, a process that has not read its images yet (still importing) is ended, which
        breaks the sender's pipe, and the sender thread is joined: no thread is left in a send when the
        interpreter finalises (that aborts it). The daemon process would be ended at exit anyway."""
        if self._sender is not None and self._sender.is_alive():
            if self.process.is_alive():
                self.process.terminate()
            self._sender.join(timeout)

    def stop(self, timeout: float = STOP_TIMEOUT_SECONDS) -> None:
        """A thread: ask it to start no further image and wait for it (the image in progress, or the models'
        build, ends first; at most ``timeout`` s). A process is left to end with its parent (it is a daemon)."""
        if self._stop is None:
            return
        self._stop.set()
        if self.process.is_alive():
            self.process.join(timeout)
        atexit.unregister(self.stop)

    @classmethod
    def start(cls, images: Sequence[np.ndarray], names: Sequence[str], config: PreprocessConfig,
              cache_dir: Union[str, Path], device: Union[str, torch.device],
              masks: Optional[Sequence[np.ndarray]] = None, threads: int = 0,
              mode: BackgroundMode = "process") -> "BackgroundPreprocess":
        """Start the process or thread. ``threads``: torch CPU threads in a child process (0: torch's default; a
        thread keeps the process's)."""
        if mode not in ("process", "thread"):
            raise ValueError(f"background mode must be 'process' or 'thread', got {mode!r}")
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        if mode == "thread":
            stop = threading.Event()
            worker = threading.Thread(
                target=_thread_child,
                args=(child, list(images), list(names), config, str(cache_dir), str(device),
                      None if masks is None else list(masks), stop),
                name="oig-background-preprocess",
                daemon=True,
            )
            worker.start()  # the thread closes its end of the pipe when it ends
            return cls(worker, parent, time.perf_counter(), len(images), stop)
        payload_in, payload_out = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_process_child,
            args=(child, payload_in, list(names), config, str(cache_dir), str(device), int(threads), os.getpid()),
            name="oig-background-preprocess",
            daemon=True,
        )
        proc.start()  # small arguments: returns once the child is launched, not when it has imported
        child.close()
        payload_in.close()
        sender = threading.Thread(target=_send_payload,
                                  args=(payload_out, list(images), None if masks is None else list(masks)),
                                  name="oig-background-send", daemon=True)
        sender.start()
        return cls(proc, parent, time.perf_counter(), len(images), sender=sender)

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
        if self._stop is not None and not self.process.is_alive():
            atexit.unregister(self.stop)  # nothing left to stop at exit
        if message is None:
            if self.process.is_alive():
                if isinstance(self.process, threading.Thread):  # a thread cannot be stopped: it ends with the process
                    raise BackgroundPreprocessError(f"background preprocessing did not finish within {timeout} s "
                                                    "(its thread goes on until it ends or the process exits)")
                self.process.terminate()
                raise BackgroundPreprocessError(f"background preprocessing did not finish within {timeout} s")
            raise BackgroundPreprocessError(
                f"background preprocessing died with exit code {getattr(self.process, 'exitcode', None)} (killed, or "
                "out of memory?)"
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
