"""Wall time per step and peak GPU memory per training stage, saved as ``stage_stats.json``.

The figures are what the benchmarks read (see docs/benchmarks.md): per stage, the number of timed
steps, their total seconds, the first step alone (lazy loads, e.g. gsplat's CUDA build in the RGB
stage's first step), the mean of the later steps, the peak GPU memory and the Gaussian count; in the
stages that render over the frozen-geometry cache, the model adds the cache's figures (``frozen_cache_*``:
views held, GB, steps served from it and steps that built their view). Its notes hold
``startup_seconds``, one entry per process that trained the run (the first, then one per resume from a
checkpoint): the seconds from the process's start to its first training step. A run resumed across
processes is timed end to end as the sum of its processes' wall times; less the resumed processes' start-ups,
that is the time of the same run uninterrupted, up to the work a cut repeats.

CUDA is synchronised after a stage's first step, every :data:`STATS_WINDOW` steps and when a stage
ends, never at every step: a per-step wait would keep the host from queueing work ahead and slow
the very thing measured. A stage's figures are written as soon as it ends, so a run cut short (a
time limit, an interrupt) keeps the finished stages' figures.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import torch

STATS_WINDOW = 100
"""Steps timed together between two CUDA synchronisations."""


def process_age_seconds() -> Optional[float]:
    """Seconds since this process started, from the kernel's record of its start (Linux ``/proc``: its start in
    clock ticks after boot against the time since boot); psutil's record elsewhere, when installed; None where
    neither says."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": fields 3 onwards of proc(5)
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"))  # field 22: starttime
    except (OSError, ValueError, IndexError, AttributeError):
        pass
    try:
        import psutil
    except ImportError:
        return None
    return max(0.0, time.time() - psutil.Process().create_time())


def add_timed_steps(st: Dict[str, float], steps: int, seconds: float) -> None:
    """Adds timed steps to a stage's figures; ``ms_per_step`` is the mean of the steps after the first."""
    st["steps"] += steps
    st["seconds"] += seconds
    later = st["steps"] - 1
    st["ms_per_step"] = (1000.0 * st["seconds"] - st["first_step_ms"]) / later if later else st["first_step_ms"]


def write_stage_stats(run_dir: Optional[Path], stage_stats: Dict[str, Dict[str, float]], language_info: Dict,
                      notes: Optional[Dict] = None) -> None:
    """Writes ``stage_stats.json`` (the stages' figures, the language binding's summary and other notes,
    e.g. the wait for the background preprocessing) into the run directory; nothing without a run
    directory or figures."""
    if run_dir is None or not stage_stats:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    data = {"stages": stage_stats, "language": language_info}
    if notes:
        data["notes"] = notes
    (run_dir / "stage_stats.json").write_text(json.dumps(data, indent=1))


class StageStats:
    """The per-stage timer driven by the model's training callbacks.

    Args:
        enabled: record anything at all (``record_stage_stats``).
        sync: returns the wall clock once the device has finished its queued work; the model passes a
            function that synchronises CUDA (tests pass a counting stand-in).
    """

    def __init__(self, enabled: bool, sync: Callable[[], float],
                 process_age: Callable[[], Optional[float]] = process_age_seconds):
        self.enabled = enabled
        self.sync = sync
        self.process_age = process_age
        self.stages: Dict[str, Dict[str, float]] = {}
        self.notes: Dict[str, Any] = {}
        self.run_dir: Optional[Path] = None
        self._stage: Optional[str] = None
        self._start: Optional[float] = None
        self._first_pending = False
        self._window_steps = 0
        self._device: Optional[torch.device] = None

    @property
    def current_stage(self) -> Optional[str]:
        """The stage being timed (None before the first step or when not recording)."""
        return self._stage

    def begin_step(self, stage: str, device: torch.device, language_info: Dict) -> None:
        """Before a training step: at a stage change, close the finished stage (its figures go to disk)
        and start timing the new one."""
        if not self.enabled or stage == self._stage:
            return
        if self._stage is None:  # this process's first step (a resumed run's notes came with its checkpoint)
            age = self.process_age()
            if age is not None:
                self.notes["startup_seconds"] = list(self.notes.get("startup_seconds", [])) + [round(age, 2)]
        self.close_window()
        self._record_peak_memory()
        if self.stages:
            write_stage_stats(self.run_dir, self.stages, language_info, self.notes)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        self._stage = stage
        self._first_pending = True
        self._window_steps = 0
        self._start = self.sync()  # nothing queued before (start-up, a resume) is counted

    def end_step(self, device: torch.device, num_gaussians: int) -> None:
        """After a training step: time the stage's first step alone, later steps by windows."""
        if not self.enabled or self._start is None or self._stage is None:
            return
        st = self.stages.setdefault(self._stage, {"steps": 0, "seconds": 0.0, "peak_memory_gb": 0.0})
        if self._first_pending:
            now = self.sync()
            dt = now - self._start
            self._first_pending = False
            self._start = now
            # a stage resumed from a checkpoint keeps the figure of its real first step: this one is a later step
            st.setdefault("first_step_ms", 1000.0 * dt)
            add_timed_steps(st, 1, dt)
            self._device = device
            self._record_peak_memory()
        else:
            self._window_steps += 1
            if self._window_steps >= STATS_WINDOW:
                self.close_window()
        st["num_gaussians"] = int(num_gaussians)
        self._device = device

    def close_window(self) -> None:
        """Adds the steps since the last synchronisation to the current stage's figures."""
        if self._start is None or self._stage is None or not self._window_steps:
            return
        now = self.sync()
        add_timed_steps(self.stages[self._stage], self._window_steps, now - self._start)
        self._window_steps = 0
        self._start = now
        self._record_peak_memory()

    def _record_peak_memory(self) -> None:
        """The stage's peak GPU memory: the allocator's peak since the stage began (reset at its start), read
        when a window closes rather than at every step (reading the allocator's statistics costs a few tenths
        of a millisecond)."""
        device = self._device
        if device is None or device.type != "cuda" or self._stage not in self.stages:
            return
        st = self.stages[self._stage]
        st["peak_memory_gb"] = max(st.get("peak_memory_gb", 0.0), torch.cuda.max_memory_allocated(device) / 2**30)

    def write(self, language_info: Dict) -> None:
        """Closes the open window and writes every stage's figures (the end of training)."""
        if self.enabled:
            self.close_window()
        write_stage_stats(self.run_dir, self.stages, language_info, self.notes)


def device_clock(device: torch.device) -> Callable[[], float]:
    """A clock for :class:`StageStats` that first waits for the device's queued work (CUDA only)."""

    def now() -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter()

    return now
