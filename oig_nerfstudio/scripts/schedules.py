"""Short training schedules for small synthetic scenes (demo, tests, CPU runs).

The paper's schedule is 70k steps (30k RGB, 10k instance, 10k coarse, 20k fine); a tiny synthetic
scene on a CPU needs a few hundred. These are ``ns-train openinsgaussian`` arguments: the same
stages in the same order, compressed, with larger learning rates for the instance features so that
they converge in a few hundred steps, fewer clusters for a scene of a handful of objects, and the
association at full resolution.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import List, Optional, Sequence


def short_schedule(rgb: int = 200, instance: int = 200, coarse: int = 60, fine: int = 80, every: int = 40,
                   roots: int = 16) -> List[str]:
    """``ns-train`` arguments for a compressed schedule of the given stage lengths.

    The instance stage gets 200 steps: with 120, a leaf of floor Gaussians next to an object kept
    that object's instance features on the tiny test scene on some CPUs (float rounding differs
    between hosts), so the object's query pulled that floor leaf in through the neighbour expansion.

    The codebook follows the reference's schedule with its intervals compressed: the coarse level
    is reassigned every ``every`` steps; the fine stage works on one of the ``roots`` roots at a
    time for ``fine // roots`` steps each (the reference: 300 of 20k steps for 64 roots), so that
    every root is visited, reassigning the current root's leaves at each of its steps. L_c's late
    rank weights switch on half-way through the instance stage, as the reference's do (5k of its 10k
    instance steps).
    """
    e1, e2, e3, e4 = rgb, rgb + instance, rgb + instance + coarse, rgb + instance + coarse + fine
    return [
        "--max-num-iterations", str(e4),
        "--pipeline.model.rgb-end-step", str(e1),
        "--pipeline.model.instance-end-step", str(e2),
        "--pipeline.model.coarse-end-step", str(e3),
        "--pipeline.model.fine-end-step", str(e4),
        "--pipeline.model.warmup-length", str(max(10, rgb // 4)),
        "--pipeline.model.refine-every", str(max(10, rgb // 4)),
        "--pipeline.model.stop-split-at", str(max(20, (3 * rgb) // 4)),
        "--pipeline.model.resolution-schedule", str(max(10, rgb // 4)),
        "--pipeline.model.sh-degree-interval", str(max(10, rgb // 4)),
        "--pipeline.model.contrast-rank-switch-step", str(instance // 2),
        "--pipeline.model.coarse-update-every", str(every),
        "--pipeline.model.fine-update-every", "1",
        "--pipeline.model.fine-root-every", str(max(1, fine // max(1, roots))),
        "--optimizers.ins-feat.optimizer.lr", "0.02",
        "--optimizers.means.scheduler.max-steps", str(e1),
    ]


def synthetic_args(data: Path, output: Path, method: str = "openinsgaussian", min_views: int = 3,
                   roots: int = 16, **schedule) -> List[str]:
    """Arguments of a short ``ns-train <method>`` run on a synthetic scene.

    ``min_views``: leaves matched in fewer views get no language embedding. The paper's LeRF value
    is 5 for scenes of 100-200 views; the demo's scene has 24. In its 64x48 version, with 2, two
    leaves of floor Gaussians under the orange capsule, each matched to the capsule's mask in 2 of
    the 24 views, were bound to the capsule's language and its query returned 268 Gaussians, 225 of
    them floor; with 3 it returns the capsule's own leaf (42 of its 48 Gaussians, plus about 40
    floor ones beneath). The demo now renders 96x72, where the query is 96% capsule (see ``oig-demo``).

    The association's root gate is off: a root occurs in a view (the reference's adaptive k2 test) only
    with at least 100 visible small Gaussians, a count made for scenes of about a million Gaussians; the
    synthetic scenes' 2000 in 16 roots leave most roots absent from every view, and with the gate on the
    tiny scene bound 2 leaves (two objects' queries answered with another object) instead of 5.
    """
    return [method, "--data", str(data), "--output-dir", str(output), "--vis", "tensorboard",
            *synthetic_flags(min_views=min_views, roots=roots, **schedule)]


def synthetic_flags(min_views: int = 3, roots: int = 16, **schedule) -> List[str]:
    """The flags of :func:`synthetic_args` without the method, data and output (e.g. for ``oig-reproduce ... --``)."""
    return [*synthetic_scene_flags(min_views, roots, fine_clusters=3), *short_schedule(roots=roots, **schedule)]


def synthetic_scene_flags(min_views: int = 3, roots: int = 64, fine_clusters: int = 10) -> List[str]:
    """The flags a synthetic scene needs whatever the schedule (:func:`synthetic_args`' docstring says why):
    a white background, the cluster counts, ``min_views``, the association at full resolution and without its
    root gate, no evaluation images and no checkpoints unless asked."""
    return [
        "--steps-per-eval-image", "100000",
        "--steps-per-save", "100000",
        "--pipeline.model.background-color", "white",
        "--pipeline.model.coarse-clusters", str(roots),
        "--pipeline.model.fine-clusters", str(fine_clusters),
        "--pipeline.model.min-views", str(min_views),
        "--pipeline.model.association-downscale", "1",
        "--pipeline.model.association-root-gate", "False",
    ]


def run_ns_train(args: Sequence[str], output: Path, log: Optional[Path] = None) -> Path:
    """Run ``ns-train`` (the one beside this Python) with ``args`` and return the new run's config.yml.

    ``output`` is the ``--output-dir`` in ``args``. On failure the end of the run's output goes to
    stderr and the process exits naming the exit code (and ``log``, where the whole output is kept).
    """
    binary = Path(sys.executable).parent / "ns-train"
    proc = subprocess.run([str(binary if binary.exists() else "ns-train"), *args], capture_output=True, text=True)
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(proc.stdout + "\n" + proc.stderr)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-6000:])
        where = f"; log in {log}" if log is not None else ""
        raise SystemExit(f"ns-train failed (exit {proc.returncode}) for {output}{where}")
    configs = sorted(Path(output).glob("**/config.yml"), key=lambda p: p.stat().st_mtime)
    if not configs:
        raise SystemExit(f"ns-train finished but wrote no config.yml under {output}")
    return configs[-1]


if __name__ == "__main__":  # the compressed schedule's flags, e.g. for `oig-reproduce ... -- $(python -m ...)`
    print(" ".join(synthetic_flags()))
