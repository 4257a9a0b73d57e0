"""The synthetic-scene benchmarks' shared parts (``lifting.py``, ``fast_preset.py``): their scene arguments, the
device choice, and scenes measured several at a time.

``--jobs N`` runs each (layout, seed) still to measure through the same script in its own process, N at a time,
with ``--out <out>/jobs/<layout>_s<seed>``: for a GPU that one small scene leaves idle. A process keeps its trained
runs in its folder, so a later call goes on from them; its rows are collected from its json as it ends and say
``jobs`` N, since their seconds then come from a shared GPU and host. SIGTERM goes on to every process group
(each ns-train saves a checkpoint), and the call ends once they have.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

SCENE_ARGUMENTS = ("corrupt", "width", "height", "views", "points", "min_views", "min_gaussians", "device")
"""The attributes :func:`add_scene_arguments` sets, passed on to every scene's process."""


def add_scene_arguments(ap: argparse.ArgumentParser, width: int, height: int, views: int) -> None:
    """The arguments of these benchmarks' synthetic scenes, their model's ``min_views`` and the eval's setting."""
    from whole_objects import LAYOUTS

    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--layouts", nargs="+", default=["small", "ring"], choices=sorted(LAYOUTS))
    ap.add_argument("--corrupt", type=float, default=0.25, help="share of the mask embeddings given a wrong class")
    ap.add_argument("--width", type=int, default=width)
    ap.add_argument("--height", type=int, default=height)
    ap.add_argument("--views", type=int, default=views)
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--min-views", type=int, default=3)
    ap.add_argument("--min-gaussians", type=int, default=10,
                    help="the eval's lerf_min_gaussians (reference 100, sized for real scenes of 1e5-1e6 Gaussians)")
    ap.add_argument("--device", default="auto", help="where the synthetic scene is ray-cast (auto: CUDA if present)")
    ap.add_argument("--jobs", type=int, default=1, help="scenes measured at once, each in its own process")


def resolve_device(a: argparse.Namespace) -> argparse.Namespace:
    """``--device auto``: CUDA where there is one, else the CPU."""
    if a.device == "auto":
        import torch

        a.device = "cuda" if torch.cuda.is_available() else "cpu"
    return a


def scene_command(script: Path, a, layout: str, seed: int, extra: Sequence[str]) -> Tuple[List[str], Path]:
    """``script`` for one scene with this call's scene settings and ``extra`` arguments, and its folder."""
    out = a.out / "jobs" / f"{layout}_s{seed}"
    cmd = [sys.executable, str(script), "--out", str(out), "--layouts", layout, "--seeds", str(seed)]
    for name in SCENE_ARGUMENTS:
        cmd += ["--" + name.replace("_", "-"), str(getattr(a, name))]
    return cmd + list(extra), out


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


def measure_in_parallel(script: Path, a, todo: Sequence[Tuple[str, int]], extra: Sequence[str],
                        json_name: str) -> Iterator[List[Dict]]:
    """Every (layout, seed) of ``todo`` by ``script`` in its own process group, ``a.jobs`` at a time; yields each
    scene's rows (from ``<folder>/<json_name>``) as its process ends, also the rows a failed or stopped one
    finished (it is reported; the next call measures the rest)."""
    pending, running = list(todo), []

    def stop(signum, frame):
        for *_, proc in running:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        end = time.time() + 120
        # a process counts until it is reaped and its group (its ns-train) is empty
        while time.time() < end and any(proc.poll() is None or _alive(proc.pid) for *_, proc in running):
            time.sleep(0.5)
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    while pending or running:
        while pending and len(running) < a.jobs:
            layout, seed = pending.pop(0)
            cmd, out = scene_command(script, a, layout, seed, extra)
            out.mkdir(parents=True, exist_ok=True)
            log = open(out / "log.txt", "a")
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            running.append((layout, seed, out, log, proc))
            print(f"{layout} seed {seed}: started in its own process ({out}/log.txt)", flush=True)
        time.sleep(1.0)
        for item in list(running):
            layout, seed, out, log, proc = item
            if proc.poll() is None:
                continue
            running.remove(item)
            log.close()
            rows_file = out / json_name
            rows = json.loads(rows_file.read_text())["results"] if rows_file.exists() else []
            rows = [r for r in rows if r["layout"] == layout and r["seed"] == seed and r["corrupt"] == a.corrupt]
            if proc.returncode != 0:
                print(f"{layout} seed {seed}: its process ended with {proc.returncode} ({len(rows)} rows); see "
                      f"{out}/log.txt", flush=True)
            else:
                print(f"{layout} seed {seed}: measured ({len(rows)} rows)", flush=True)
            if rows:
                yield [{**r, "jobs": a.jobs} for r in rows]


Column = Tuple[str, Optional[str], str]
"""A table column: its header, the row key it shows (None: blank), and its format (width, precision)."""


def print_table(results: List[Dict], name_key: str, name_width: int, columns: Sequence[Column],
                groups: Sequence[Tuple[str, List[Dict]]], mean_blank: Sequence[str] = ()) -> None:
    """One line per row (layout, seed, ``row[name_key]`` in ``name_width`` characters, then ``columns``), sorted,
    then one line of means per group (name, its rows; an empty group is left out); the keys in ``mean_blank`` are
    left blank in the means."""

    def cells(values: Dict, blank: Sequence[str] = ()) -> str:
        out = []
        for header, key, fmt in columns:
            w = fmt.split(".")[0]
            if key is None or key in blank:
                out.append(f"{'':{w}}")
            else:
                out.append(f"{values[key] or 0:{fmt}}")
        return " ".join(out)

    head = f"{'layout':6} {'seed':>4} {name_key:{name_width}} " + " ".join(
        f"{h:>{fmt.split('.')[0]}}" for h, _, fmt in columns)
    print(head)
    print("-" * len(head))
    for r in sorted(results, key=lambda r: (r["layout"], r["seed"], r[name_key])):
        print(f"{r['layout']:6} {r['seed']:>4} {r[name_key]:{name_width}} {cells(r)}")
    for name, rs in groups:
        if not rs:
            continue
        mean = {k: statistics.mean(float(r[k] or 0) for r in rs) for _, k, _ in columns
                if k is not None and k not in mean_blank}
        print(f"{'mean':6} {len(rs):>4} {name:{name_width}} {cells(mean, mean_blank)}")
