"""``oig-demo``: the whole pipeline on a small SYNTHETIC scene, end to end, in a few minutes on a CPU.

1. ``oig-synthetic`` makes a scene: 4 objects on a floor, 24 posed views, a seed point cloud,
   ground-truth masks, LeRF-OVS-format labels and LangSplat-layout stand-in embeddings (one vector
   per class with noise; they are not CLIP features, so the numbers say nothing about real data),
   at 96x72 by default (at 64x48 a floor Gaussian next to a 48-Gaussian object blends into enough of
   the object's few mask pixels to take its instance feature, so that object's leaf can be half floor);
2. ``ns-train openinsgaussian`` trains RGB, instance features, the two-level codebook, then binds
   language by attention (a compressed schedule, see :mod:`oig_nerfstudio.scripts.schedules`); with
   ``--lift``, the RGB stage only, then the training-free lifting (:mod:`oig_nerfstudio.model.lifting`)
   and the same binding;
3. every object's name is asked as a text query; the selection is drawn to ``<output>/queries/``;
4. ``ns-eval`` reports the LeRF-OVS metrics (mIoU, mAcc@0.25) on the labelled frames.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from oig_nerfstudio.cli_args import CommandError, parse, require_writable_folder


@dataclass
class DemoCommand:
    """Run the OpenInsGaussian demo on a generated synthetic scene."""

    output: Path = Path("demo_data")
    """Folder for the scene, the training run, the query images and the metrics."""
    width: int = 96
    """Image width of the synthetic views (at 64, edge blending mixes floor into small objects' leaves)."""
    height: int = 72
    """Image height of the synthetic views."""
    views: int = 24
    """Number of synthetic views."""
    seed: int = 0
    """Scene seed."""
    lift: bool = False
    """Train on the lifting path (the RGB stage, then the training-free lifting, no codebook stages) instead of the codebook's."""


def _bin(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def validate(cmd: DemoCommand) -> None:
    """Check the arguments and the output folder before anything heavy is imported (raises :class:`CommandError`)."""
    if cmd.width < 8 or cmd.height < 8:
        raise CommandError(f"--width {cmd.width} --height {cmd.height}: the synthetic views need at least 8x8 pixels")
    if cmd.views < 4:
        raise CommandError(f"--views {cmd.views}: give at least 4 views (the language binding needs each object "
                           "in 3 training views besides the eval views; 24 by default)")
    require_writable_folder(cmd.output, "--output")


def run(cmd: DemoCommand) -> dict:
    validate(cmd)
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_args

    t_all = time.perf_counter()
    out = cmd.output.resolve()
    print(f"[1/4] synthetic scene -> {out / 'scene'}", flush=True)
    scene = make_synthetic_scene(SyntheticSceneConfig(output=out / "scene", width=cmd.width, height=cmd.height,
                                                      num_views=cmd.views, seed=cmd.seed, overwrite=True))
    t = time.perf_counter()
    runs = out / "runs"
    args = synthetic_args(scene, runs)
    if cmd.lift:
        print("[2/4] ns-train openinsgaussian --pipeline.model.mode lift (RGB -> lifting -> language binding)",
              flush=True)
        args += ["--pipeline.model.mode", "lift"]
    else:
        print("[2/4] ns-train openinsgaussian (RGB -> instance features -> codebook -> language binding)", flush=True)
    config = run_ns_train(args, runs)
    print(f"      trained in {time.perf_counter() - t:.0f} s: {config}", flush=True)
    if cmd.lift:
        stats = json.loads((config.parent / "stage_stats.json").read_text())
        print(f"      lifting and language binding: {stats['notes']['lift_seconds']:.1f} s after the RGB stage")

    print("[3/4] text queries", flush=True)
    answers = _queries(config, scene, out / "queries")
    print("[4/4] ns-eval (LeRF-OVS metrics on the labelled frames)", flush=True)
    metrics_path = out / "eval.json"
    proc = subprocess.run([_bin("ns-eval"), "--load-config", str(config), "--output-path", str(metrics_path)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-6000:])
        raise SystemExit(f"ns-eval failed (exit {proc.returncode})")
    results = json.loads(metrics_path.read_text())["results"]
    keys = ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_macc@0.5", "lerf_ovs_num_queries", "psnr")
    print("      " + ", ".join(f"{k} = {results[k]:.3f}" for k in keys if k in results))
    print(f"done in {time.perf_counter() - t_all:.0f} s (synthetic scene, stand-in embeddings). "
          f"View it: ns-viewer --load-config {config}")
    return {"config": str(config), "answers": answers, "metrics": {k: results.get(k) for k in keys}}


def _queries(config: Path, scene: Path, folder: Path) -> list:
    import numpy as np
    import torch
    from nerfstudio.utils.eval_utils import eval_setup
    from PIL import Image

    from oig_nerfstudio.synthetic.ground_truth import object_names, pipeline_gaussian_labels, selection_majority
    from oig_nerfstudio.query.session import QuerySession

    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    model, dm = pipeline.model, pipeline.datamanager
    labels = pipeline_gaussian_labels(pipeline, scene)
    session = QuerySession.for_pipeline(pipeline)
    dm.cached_train
    cam = dm.train_dataset.cameras[0:1].to(model.device)
    folder.mkdir(parents=True, exist_ok=True)
    answers = []
    for inst, name in object_names(scene).items():  # not the floor or walls: surfaces, not in the LeRF-OVS labels
        res = session.set_query(name)
        majority, _ = selection_majority(labels, res.selected)
        with torch.no_grad():
            img = model.get_outputs_for_camera(cam)["selection_overlay"].clamp(0, 1).cpu().numpy()
        path = folder / f"{name.replace(' ', '_')}.png"
        Image.fromarray((img * 255 + 0.5).astype(np.uint8)).save(path)
        ok = "correct" if majority == inst else f"WRONG (selected mostly instance {majority})"
        print(f"      {name!r:22} score {res.best_score:.3f}  {int(res.selected.sum()):5d} Gaussians  {ok}  -> {path.name}")
        answers.append({"text": name, "score": res.best_score, "correct": majority == inst})
    session.clear()
    return answers


def main() -> None:
    run(parse(DemoCommand))


if __name__ == "__main__":
    main()
