"""The fast schedule (``openinsgaussian-fast``) against the default one (``openinsgaussian``), on the same scenes.

SYNTHETIC scenes with stand-in embeddings (one vector per class plus noise; ``--corrupt``: that share of the
mask embeddings replaced by a wrong class's vector): the figures say whether the shorter schedule recovers the
same known answer as the reference's, not how either does on real scenes.

For every scene (seed, object layout) both methods train from scratch with the same scene flags
(:func:`oig_nerfstudio.scripts.schedules.synthetic_scene_flags`: k1 64, k2 10, a white background, the
association without its root gate) and their own schedules (70k steps; :data:`oig_nerfstudio.configs.FAST_SCHEDULE`,
15k, with masks on every second view, :data:`~oig_nerfstudio.configs.FAST_MASK_EVERY`; ``--variant fast_every_view
"--pipeline.datamanager.mask-every 1"`` adds the fast schedule with masks on every view). Each is measured as ``ns-eval`` measures it (``lifting.metrics``): LeRF-OVS mIoU and mAcc@0.25 on the
reference and the ``*_whole`` keys, each mIoU also as a fraction of its own ceiling (its own Gaussians: every
query answered with exactly its object's ground-truth Gaussians, ``whole_objects.oracle_rows``), and the
training's wall seconds (every ns-train segment) and per-stage figures (``stage_stats.json``).

Runs resume: a training cut short (SIGTERM: a checkpoint is saved) goes on from its last checkpoint at the next
call, so the 70k schedule fits calls of a few minutes; finished runs (marked ``.trained``) and rows already in
``<out>/fast_preset.json`` are kept. ``--variant NAME ARGS`` adds a method run under NAME with extra ns-train
arguments (e.g. to try another fast schedule: ``--variant fast_lr2 "--optimizers.ins-feat.optimizer.lr 0.002"``
trains ``openinsgaussian-fast`` with them).

    python benchmarks/fast_preset.py --out /tmp/fast --views 100 --width 320 --height 240 --seeds 0 1 2

``--jobs N`` trains N scenes at once, each in its own process (``scene_jobs``): their training seconds then come
from a shared GPU and host.

``--rows FILE...`` takes rows measured by an earlier call on another machine (its ``fast_preset.json``, or a
scene's under ``jobs/``) as they are: their runs are not trained again. A file whose scene arguments (size, views,
corruption, eval setting) differ from this call's is refused. Every row names the commit (``COMMIT``, else
``git rev-parse``) and the card that measured it, so a table that joins calls says where each figure came from.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lifting import fraction, load, make_scene, metrics  # noqa: E402
from scene_jobs import SCENE_ARGUMENTS, add_scene_arguments, measure_in_parallel, resolve_device  # noqa: E402
from scene_jobs import print_table as print_rows  # noqa: E402
from whole_objects import TRAINED, oracle_rows  # noqa: E402

METHODS = {"default": ("openinsgaussian", []), "fast": ("openinsgaussian-fast", [])}
"""Row name -> (method, extra ns-train arguments) of the runs every scene gets."""


def train(a, method: str, extra: List[str], scene: Path, runs: Path) -> Path:
    """The run's config.yml; a finished run is reused, one cut short resumed from its last checkpoint.

    Each ns-train segment's wall seconds go to ``runs/segments.json``; a segment ended by SIGTERM (the call's
    deadline: ns-train saves a checkpoint, this process ends) counts until its last checkpoint was written."""
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_scene_flags

    done = sorted(runs.glob(f"**/{TRAINED}"))
    if done:
        return done[-1].parent / "config.yml"
    flags = synthetic_scene_flags(min_views=a.min_views)
    flags[flags.index("--steps-per-save") + 1] = str(a.save_every)
    args = [method, "--data", str(scene), "--output-dir", str(runs), "--experiment-name", "run", "--timestamp", "run",
            "--vis", "tensorboard", *flags, *extra]
    ckpts = sorted(runs.glob("**/nerfstudio_models/step-*.ckpt"))
    if ckpts:
        args += ["--load-dir", str(ckpts[-1].parent)]
    log = runs / "segments.json"
    segments = json.loads(log.read_text()) if log.exists() else []
    for s in segments:
        if "seconds" not in s:  # cut short: its work up to the checkpoint it saved
            s["seconds"], s["cut"] = (max(0.0, ckpts[-1].stat().st_mtime - s["started"]) if ckpts else 0.0), True
    segments.append({"started": time.time(), "resumed": bool(ckpts)})
    runs.mkdir(parents=True, exist_ok=True)
    log.write_text(json.dumps(segments))
    config = run_ns_train(args, runs, log=runs.parent / f"train_{runs.name}.log")
    segments[-1]["seconds"] = time.time() - segments[-1]["started"]
    log.write_text(json.dumps(segments))
    (config.parent / TRAINED).touch()
    return config


def stage_figures(config: Path) -> Dict:
    stats = json.loads((config.parent / "stage_stats.json").read_text())
    return {"stages": stats.get("stages", {}), "notes": stats.get("notes", {})}


def provenance() -> Dict[str, str]:
    """The commit (``COMMIT``, else ``git rev-parse --short HEAD``, else "unknown") and the card of this call."""
    commit = os.environ.get("COMMIT", "")
    if not commit:
        try:
            commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                    cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit = ""
    import torch

    card = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    return {"commit": commit or "unknown", "card": card}


def imported_rows(paths: List[Path], a) -> List[Dict]:
    """The rows of earlier calls' ``fast_preset.json`` files, each checked to come from this call's scenes.

    Raises:
        SystemExit: a file that is missing, is not such a json, or was measured with other scene arguments."""
    rows: List[Dict] = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
            found, args = data["results"], data.get("args", {})
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"--rows {path}: not a fast_preset.json of an earlier call ({err})") from err
        differ = [n for n in SCENE_ARGUMENTS if n != "device" and n in args and args[n] != str(getattr(a, n))]
        if differ:
            raise SystemExit(f"--rows {path}: measured with other scene arguments than this call "
                             f"({', '.join(f'{n} {args[n]} here {getattr(a, n)}' for n in differ)}); "
                             f"pass the same arguments or leave the file out")
        rows += [r for r in found if r.get("corrupt") == a.corrupt]
    return rows


def measure_scene(a, layout: str, seed: int, variants: Dict[str, tuple], keep) -> None:
    """Train and measure every run of one scene; ``keep(row)`` saves each row as soon as it is measured."""
    from oig_nerfstudio.synthetic.ground_truth import instance_names, pipeline_gaussian_labels

    base = a.out / f"{layout}_s{seed}"
    scene = make_scene(a, base / "scene", layout, seed, a.corrupt)
    eval_kw = {"lerf_min_gaussians": a.min_gaussians}
    for name, (method, extra) in variants.items():
        runs = base / name
        config = train(a, method, extra, scene, runs)
        segments = json.loads((runs / "segments.json").read_text())
        print(f"{layout} seed {seed}: trained run {name} ({sum(s['seconds'] for s in segments):.0f} s)", flush=True)
        pipe = load(config)
        m = metrics(pipe, eval_kw)
        ceiling = oracle_rows(pipe, pipeline_gaussian_labels(pipe, scene).cpu(), instance_names(scene), eval_kw)
        keep({"layout": layout, "seed": seed, "corrupt": a.corrupt, "run": name, "method": method,
              "extra": extra, **m, "ceiling_miou": ceiling["miou"],
              "miou_of_ceiling": fraction(m["miou"], ceiling["miou"]),
              "miou_whole_of_ceiling": fraction(m["miou_whole"], ceiling["miou"]),
              "train_seconds": sum(s["seconds"] for s in segments), "segments": segments,
              "num_gaussians": int(pipe.model.num_points), **stage_figures(config)})
        del pipe


FAST_COLUMNS = [("mIoU", "miou", "5.3f"), ("mAcc", "macc@0.25", "5.3f"), ("mIoU_w", "miou_whole", "6.3f"),
                ("mAcc_w", "macc@0.25_whole", "6.3f"), ("/ceil", "miou_of_ceiling", "5.3f"),
                ("train s", "train_seconds", "8.0f")]


def print_table(results: List[Dict]) -> None:
    runs = sorted({r["run"] for r in results})
    scenes = {(r["layout"], r["seed"]) for r in results}
    both = [s for s in scenes if all(any((r["layout"], r["seed"], r["run"]) == (*s, n) for r in results) for n in runs)]
    groups = [(name, [r for r in results if r["run"] == name and (r["layout"], r["seed"]) in both]) for name in runs]
    print_rows(results, "run", 10, FAST_COLUMNS, groups)
    print(f"(means over the {len(both)} scenes every run finished)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap, width=320, height=240, views=100)
    ap.add_argument("--save-every", type=int, default=2500, help="checkpoint interval (a cut-short run resumes there)")
    ap.add_argument("--runs", nargs="*", default=list(METHODS),
                    help=f"which of {', '.join(METHODS)} to train (none: only the --variant runs)")
    ap.add_argument("--variant", nargs=2, action="append", default=[], metavar=("NAME", "ARGS"),
                    help="also train openinsgaussian-fast with these extra ns-train arguments, under NAME")
    ap.add_argument("--rows", type=Path, nargs="+", default=[],
                    help="fast_preset.json files of earlier calls: their rows are kept and their runs not trained")
    a = resolve_device(ap.parse_args())
    unknown = [r for r in a.runs if r not in METHODS]
    if unknown:
        ap.error(f"unknown --runs {unknown}: use {', '.join(METHODS)}")
    variants = {r: METHODS[r] for r in a.runs}
    for name, argline in a.variant:
        if name in variants:
            ap.error(f"--variant {name}: that name is taken")
        variants[name] = ("openinsgaussian-fast", shlex.split(argline))
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "fast_preset.json"
    data = json.loads(path.read_text()) if path.exists() else {"results": []}
    meta = {"synthetic": True, "note": "stand-in embeddings, not CLIP features",
            "args": {k: str(v) for k, v in vars(a).items()}}
    results = data["results"]
    here = provenance()

    def key(r: Dict) -> tuple:
        return r["layout"], r["seed"], r["corrupt"], r["run"]

    def keep(row: Dict) -> None:
        results.append({**here, **row})  # a row from elsewhere keeps its own commit and card
        path.write_text(json.dumps({**data, "results": results, **meta}, indent=1))

    for row in imported_rows(a.rows, a):
        if row["layout"] in a.layouts and row["seed"] in a.seeds and key(row) not in {key(r) for r in results}:
            keep({"commit": "unknown", "card": "unknown", **row})

    def missing(layout: str, seed: int) -> Dict[str, tuple]:
        return {n: v for n, v in variants.items()
                if not any(key(r) == (layout, seed, a.corrupt, n) for r in results)}

    scenes = [(layout, seed) for layout in a.layouts for seed in a.seeds if missing(layout, seed)]
    if a.jobs > 1 and len(scenes) > 1:
        extra = ["--save-every", str(a.save_every), "--runs", *a.runs]
        if path.exists():  # the rows kept so far: a scene's process trains none of their runs again
            extra += ["--rows", str(path)]
        for name, argline in a.variant:
            extra += ["--variant", name, argline]
        for rows in measure_in_parallel(Path(__file__).resolve(), a, scenes, extra, "fast_preset.json"):
            for row in rows:
                if row["run"] in missing(row["layout"], row["seed"]):
                    keep(row)
    else:
        for layout, seed in scenes:
            measure_scene(a, layout, seed, missing(layout, seed), keep)
    print_table([r for r in results if r["corrupt"] == a.corrupt])
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
