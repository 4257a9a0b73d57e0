"""Where a training step's time goes, per stage: torch.profiler windows inside a real ``ns-train`` run.

    python benchmarks/profile_stages.py --out DIR --windows 200 500 650 850 --steps 20 -- \
        openinsgaussian --data SCENE ... (the ns-train arguments)

The run is nerfstudio's own training entry point, in this process. At each window start step S the
script times S .. S+steps-1 without the profiler (CUDA synchronised at both ends: the true wall time
per step), then profiles the next ``steps`` steps with ``torch.profiler`` (CPU and CUDA activity). The
parts of a step are labelled with ``record_function``: ``data`` (the datamanager's next batch),
``forward`` (the model's render), ``metrics``, ``loss``, ``backward``, ``optimizer`` (zero_grad and the
optimiser steps), ``scheduler``, ``callback:<name>`` (every training callback, the model's and the
pipeline's), ``writer`` (nerfstudio's event writer) and ``eval`` (the trainer's per-step eval check).

Per window, ``DIR/profile_<stage>_<S>.json`` holds: the wall ms per step (unprofiled and profiled),
the GPU's busy share (the union of kernel intervals over the profiled wall time), the CPU and GPU ms
per step of each label, the host-device synchronisations (``cudaStreamSynchronize`` and friends, and
``aten::_local_scalar_dense`` = ``.item()``/``bool(tensor)``) per step with the label that caused
them, kernel launches per step, the top kernels and CPU operators, and the window's first visits per step
(steps whose view the stage had not seen yet: they build the view's cached geometry and mask layout, so
a window with any does not time the steady state). ``DIR/profile_summary.md`` is
one table over all windows. ``--trace`` also writes each profiled window as a Chrome trace
(``trace_<stage>_<S>.json.gz``).
"""

from __future__ import annotations

import argparse
import functools
import gzip
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import torch
from torch.autograd import DeviceType
from torch.profiler import ProfilerActivity, profile, record_function

SYNC_EVENTS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize")
SCALAR_EVENTS = ("aten::_local_scalar_dense", "aten::item", "aten::nonzero", "aten::is_nonzero")
LABEL_PREFIXES = ("data", "forward", "metrics", "loss", "backward", "optimizer", "scheduler", "callback:", "writer",
                  "eval")


def _is_label(name: str) -> bool:
    return name in LABEL_PREFIXES or name.startswith("callback:")


def _sync() -> float:
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter()


def _union_length(intervals: List[tuple]) -> float:
    total, end = 0.0, None
    start = None
    for a, b in sorted(intervals):
        if end is None or a > end:
            if end is not None:
                total += end - start
            start, end = a, b
        else:
            end = max(end, b)
    if end is not None:
        total += end - start
    return total


def _label_of(evt) -> str:
    """The nearest labelled ancestor of a CPU event ('other' when none)."""
    p = evt
    while p is not None:
        if _is_label(p.name):
            return p.name
        p = p.cpu_parent
    return "other"


def summarize(prof, steps: int, wall_profiled_ms: float) -> Dict:
    events = prof.events()
    # device activity: kernels, copies and fills (not the GPU-side ranges of record_function labels)
    kernels = [e for e in events if e.device_type == DeviceType.CUDA and not getattr(e, "is_user_annotation", False)
               and not _is_label(e.name) and "#" not in e.name]
    busy_us = _union_length([(e.time_range.start, e.time_range.end) for e in kernels])
    labels: Dict[str, Dict[str, float]] = {}
    for e in events:
        if e.device_type == DeviceType.CPU and _is_label(e.name):
            d = labels.setdefault(e.name, {"cpu_ms": 0.0, "gpu_ms": 0.0, "calls": 0})
            d["cpu_ms"] += e.cpu_time_total / 1000.0 / steps
            d["gpu_ms"] += e.device_time_total / 1000.0 / steps
            d["calls"] += 1.0 / steps
    syncs: Dict[str, Dict[str, float]] = {}
    launches = 0
    for e in events:
        if e.device_type != DeviceType.CPU:
            continue
        if e.name in ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC"):
            launches += 1
        if e.name in SYNC_EVENTS or e.name in SCALAR_EVENTS:
            key = f"{e.name} <- {_label_of(e)}"
            d = syncs.setdefault(key, {"per_step": 0.0, "ms_per_step": 0.0})
            d["per_step"] += 1.0 / steps
            d["ms_per_step"] += e.cpu_time_total / 1000.0 / steps
    by_kernel: Dict[str, float] = {}
    for e in kernels:
        by_kernel[e.name] = by_kernel.get(e.name, 0.0) + (e.time_range.end - e.time_range.start) / 1000.0 / steps
    top_kernels = sorted(by_kernel.items(), key=lambda kv: -kv[1])[:20]
    cpu_ops = [a for a in prof.key_averages() if a.device_type == DeviceType.CPU and not _is_label(a.key)]
    top_cpu = sorted(((a.key, a.self_cpu_time_total / 1000.0 / steps, a.count / steps) for a in cpu_ops),
                     key=lambda t: -t[1])[:25]
    return {
        "wall_ms_per_step_profiled": wall_profiled_ms,
        "gpu_busy_ms_per_step": busy_us / 1000.0 / steps,
        "gpu_busy_share": busy_us / 1000.0 / steps / wall_profiled_ms if wall_profiled_ms else None,
        "kernel_ms_per_step": sum(by_kernel.values()),
        "kernel_launches_per_step": launches / steps,
        "labels": {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in sorted(labels.items())},
        "syncs": {k: {kk: round(vv, 4) for kk, vv in v.items()} for k, v in sorted(syncs.items(), key=lambda kv: -kv[1]["per_step"])},
        "top_kernels_ms_per_step": [[k, round(v, 4)] for k, v in top_kernels],
        "top_cpu_ops_self_ms_per_step": [[k, round(ms, 4), round(n, 2)] for k, ms, n in top_cpu],
    }


def _labelled(name: str, fn):
    @functools.wraps(fn)
    def inner(*args, **kwargs):
        with record_function(name):
            return fn(*args, **kwargs)

    return inner


class Windows:
    """The timing and profiling windows, driven from the trainer's train_iteration."""

    def __init__(self, starts: List[int], steps: int, out: Path, trace: bool):
        self.plan = sorted(starts)
        self.steps = steps
        self.out = out
        self.trace = trace
        self.state: Optional[str] = None  # None, "timing", "profiling"
        self.start: Optional[int] = None
        self.t0 = 0.0
        self.timed_ms = 0.0
        self.prof = None
        self.rows: List[Dict] = []
        self.builds_at_start: Optional[tuple] = None

    @staticmethod
    def builds(model) -> tuple:
        """(frozen-geometry cache builds, mask layouts kept) so far: their growth over a window is its first visits."""
        cache = getattr(model, "frozen_cache", None)
        return (cache.misses if cache is not None else 0, len(getattr(model, "_mask_layouts", {}) or {}))

    def before(self, trainer, step: int) -> None:
        if self.state is None and self.plan and step >= self.plan[0]:
            self.plan.pop(0)
            self.builds_at_start = self.builds(trainer.pipeline.model)
            self.state, self.start, self.t0 = "timing", step, _sync()
        elif self.state == "timing" and step == self.start + self.steps:
            self.timed_ms = (_sync() - self.t0) * 1000.0 / self.steps
            self.prof = profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA], record_shapes=False)
            self.prof.__enter__()
            self.state, self.t0 = "profiling", _sync()
        elif self.state == "profiling" and step == self.start + 2 * self.steps:
            wall = (_sync() - self.t0) * 1000.0 / self.steps
            self.prof.__exit__(None, None, None)
            model = trainer.pipeline.model
            stage = model.stage_at(self.start) if hasattr(model, "stage_at") else "rgb"
            # a step that visits its view for the first time in the stage builds the view's cached geometry (or,
            # without the cache, its mask layout): a window with such steps does not time the steady state
            (c0, l0), (c1, l1) = self.builds_at_start, self.builds(model)
            row = {"stage": stage, "start_step": self.start, "steps": self.steps, "wall_ms_per_step": self.timed_ms,
                   "gaussians": int(model.num_points),
                   "geometry_builds_per_step": (c1 - c0) / (2 * self.steps) if c1 >= c0 else None,
                   "new_mask_layouts_per_step": (l1 - l0) / (2 * self.steps),
                   **summarize(self.prof, self.steps, wall)}
            name = f"{stage}_{self.start}"
            (self.out / f"profile_{name}.json").write_text(json.dumps(row, indent=1))
            if self.trace:
                raw = self.out / f"trace_{name}.json"
                self.prof.export_chrome_trace(str(raw))
                with open(raw, "rb") as f, gzip.open(str(raw) + ".gz", "wb") as g:
                    shutil.copyfileobj(f, g)
                raw.unlink()
            self.rows.append(row)
            self.write_summary()
            print(f"[profile] {name}: {self.timed_ms:.2f} ms/step ({wall:.2f} profiled), GPU busy "
                  f"{row['gpu_busy_ms_per_step']:.2f} ms, {row['kernel_launches_per_step']:.0f} launches/step", flush=True)
            self.state, self.prof = None, None
            if self.plan and step >= self.plan[0]:
                self.before(trainer, step)

    def write_summary(self) -> None:
        lines = ["| stage | step | Gaussians | wall ms/step | GPU busy ms | busy share | launches | syncs/step | "
                 "first visits/step | largest parts (CPU ms / GPU ms per step) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.rows:
            parts = sorted(r["labels"].items(), key=lambda kv: -kv[1]["cpu_ms"])[:6]
            ptxt = ", ".join(f"{k} {v['cpu_ms']:.2f}/{v['gpu_ms']:.2f}" for k, v in parts)
            nsync = sum(v["per_step"] for k, v in r["syncs"].items() if k.split(" <- ")[0] in SYNC_EVENTS)
            lines.append(f"| {r['stage']} | {r['start_step']} | {r['gaussians']} | {r['wall_ms_per_step']:.2f} | "
                         f"{r['gpu_busy_ms_per_step']:.2f} | {r['gpu_busy_share']:.2f} | "
                         f"{r['kernel_launches_per_step']:.0f} | {nsync:.1f} | {first_visits(r)} | {ptxt} |")
        (self.out / "profile_summary.md").write_text("\n".join(lines) + "\n")


def first_visits(row: Dict) -> str:
    """A window's first visits per step: its geometry builds, or its new mask layouts where nothing was cached."""
    builds, layouts = row.get("geometry_builds_per_step"), row.get("new_mask_layouts_per_step", 0.0)
    value = max(builds or 0.0, layouts or 0.0)
    return f"{value:.2f}"


def install(windows: Windows) -> None:
    """Labels nerfstudio's training step and routes it through the windows."""
    from nerfstudio.engine import callbacks as ns_callbacks
    from nerfstudio.engine import trainer as ns_trainer
    from nerfstudio.utils import writer as ns_writer

    Trainer = ns_trainer.Trainer
    original_iteration = Trainer.train_iteration
    original_eval = Trainer.eval_iteration

    def train_iteration(self, step: int):
        if not getattr(self, "_oig_labelled", False):
            self._oig_labelled = True
            p = self.pipeline
            p.datamanager.next_train = _labelled("data", p.datamanager.next_train)
            model = p.model
            model.get_outputs = _labelled("forward", model.get_outputs)
            model.get_metrics_dict = _labelled("metrics", model.get_metrics_dict)
            model.get_loss_dict = _labelled("loss", model.get_loss_dict)
            opt = self.optimizers
            opt.zero_grad_some = _labelled("optimizer", opt.zero_grad_some)
            opt.optimizer_scaler_step_some = _labelled("optimizer", opt.optimizer_scaler_step_some)
            opt.scheduler_step_all = _labelled("scheduler", opt.scheduler_step_all)
            scaler = self.grad_scaler
            original_scale = scaler.scale

            def scale(loss):
                scaled = original_scale(loss)
                original_backward = scaled.backward

                def backward(*a, **k):
                    with record_function("backward"):
                        return original_backward(*a, **k)

                scaled.backward = backward
                return scaled

            scaler.scale = scale
        windows.before(self, step)
        return original_iteration(self, step)

    Trainer.train_iteration = train_iteration
    Trainer.eval_iteration = lambda self, step: _labelled("eval", functools.partial(original_eval, self))(step)

    original_run = ns_callbacks.TrainingCallback.run_callback_at_location

    def run_callback_at_location(self, step, location):
        name = getattr(self.func, "__qualname__", getattr(self.func, "__name__", "callback"))
        with record_function(f"callback:{name}"):
            return original_run(self, step, location)

    ns_callbacks.TrainingCallback.run_callback_at_location = run_callback_at_location
    for fname in ("put_scalar", "put_dict", "put_time", "write_out_storage"):
        setattr(ns_writer, fname, _labelled("writer", getattr(ns_writer, fname)))


def main(argv: Optional[List[str]] = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("usage: profile_stages.py --out DIR --windows S1 S2 ... [--steps N] [--trace] -- NS_TRAIN_ARGS...")
    cut = argv.index("--")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--windows", type=int, nargs="+", required=True,
                        help="first step of each window (a window ends 2 x --steps later, before the training's end)")
    parser.add_argument("--steps", type=int, default=20, help="steps timed, then as many profiled, per window")
    parser.add_argument("--trace", action="store_true", help="also write Chrome traces")
    args = parser.parse_args(argv[:cut])
    args.out.mkdir(parents=True, exist_ok=True)
    install(Windows(args.windows, args.steps, args.out, args.trace))
    from nerfstudio.scripts.train import entrypoint

    sys.argv = ["ns-train", *argv[cut + 1:]]
    entrypoint()


if __name__ == "__main__":
    main()
