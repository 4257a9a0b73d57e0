"""The training-free lifting path against the codebook path, on the same scenes and the same RGB Gaussians.

SYNTHETIC scenes with stand-in embeddings (one vector per class plus noise; ``--corrupt``: that share of the
mask embeddings replaced by a wrong class's vector): the figures say whether each path recovers a known
answer, not how it does on real scenes.

For every scene (seed, object layout) the RGB stage is trained ONCE, in one ``ns-train openinsgaussian`` run
with the default cluster counts (k1 64, k2 10) and a compressed schedule
(:mod:`oig_nerfstudio.scripts.schedules`). It saves a checkpoint at the RGB stage's end (``--steps-per-save`` =
the RGB steps; the first instance step trains only the instance features, so that checkpoint holds the RGB
stage's Gaussians, and ``same_gaussians`` checks them against the last checkpoint's) and goes on through the
codebook stages and the binding: (a) the codebook path. (b) The lifting path loads that RGB checkpoint (for a
run trained without it, the last one, whose Gaussians are the same: ``lifted_from_step`` None) and lifts
(``model.mode = "lift"``, :func:`oig_nerfstudio.model.lifting.lift_instances`, then
:func:`oig_nerfstudio.model.language.bind_language`), timed in process. Both are measured as ``ns-eval``
measures them:

- LeRF-OVS mIoU and mAcc@0.25 of the objects' queries, reference keys (the reference query rule) and ``*_whole``
  keys (the whole-object selection), with ``--min-gaussians`` for the reference's 100 (sized for real scenes);
- each as a fraction of the protocol's ceiling: every query answered with exactly its object's ground-truth
  Gaussians, rendered alone as the protocol renders a selection (``whole_objects.oracle_rows``, the "GT
  Gaussians (ceiling)" row); both paths share the Gaussians, so they share the ceiling;
- the time after the RGB stage: the lifting's wall seconds (lifting + binding, masks loaded), against the
  codebook path's instance + coarse + fine stage seconds and its binding (``stage_stats.json``), and an
  estimate of the codebook path at the default schedule (10k + 10k + 20k steps at the measured ms per step,
  plus the binding).

A trained run found under ``--out`` (marked ``.trained``) is reused; rows already in the json are kept.
``--jobs N`` measures N scenes at once, each in its own process (:mod:`scene_jobs`); their rows say ``jobs`` N,
since their seconds then come from a shared GPU and host: time the lifting alone with ``--timing-only``.

    python benchmarks/lifting.py --out /tmp/lift --seeds 0 1 2 --layouts small ring --corrupt 0.25
    python benchmarks/lifting.py --out /tmp/lift --jobs 3 --views 100 --width 320 --height 240 --rgb 800
    python benchmarks/lifting.py --out /tmp/lift_t --timing-only --views 200 --width 1000 --height 730

``--timing-only``: one scene, the RGB stage alone (``--rgb`` steps), then the lifting, timed (no codebook path,
no metrics). Writes ``<out>/lifting.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Dict, List

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scene_jobs import add_scene_arguments, measure_in_parallel, resolve_device  # noqa: E402
from scene_jobs import print_table as print_rows  # noqa: E402
from whole_objects import LAYOUTS, TRAINED, oracle_rows  # noqa: E402

DEFAULT_STEPS = {"instance": 10000, "coarse": 10000, "fine": 20000}
"""The default schedule's stage lengths (docs/method.md), for the codebook path's estimated time."""


def make_scene(a, folder: Path, layout: str, seed: int, corrupt: float) -> Path:
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    if (folder / "scene.json").exists():
        return folder
    return make_synthetic_scene(SyntheticSceneConfig(
        output=folder, width=a.width, height=a.height, num_views=a.views, num_points=a.points, seed=seed,
        corrupt_fraction=corrupt, overwrite=True, progress=False, device=a.device, **LAYOUTS[layout]))


def train(a, scene: Path, runs: Path, rgb_only: bool = False) -> Path:
    """The run's config.yml: the codebook path's ns-train (a checkpoint at the RGB stage's end), or the RGB
    stage alone; a finished run is reused, one cut short trained again."""
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_args

    done = sorted(runs.glob(f"**/{TRAINED}"))
    if done:
        return done[-1].parent / "config.yml"
    if runs.exists():
        shutil.rmtree(runs)
    args = synthetic_args(scene, runs, min_views=a.min_views, roots=64, fine=a.fine, rgb=a.rgb)
    args[args.index("--pipeline.model.fine-clusters") + 1] = "10"  # the default k2
    args[args.index("--steps-per-save") + 1] = str(a.rgb)  # the RGB stage's Gaussians, for the lifting
    args += ["--save-only-latest-checkpoint", "False"]
    if rgb_only:
        args[args.index("--max-num-iterations") + 1] = str(a.rgb)
    config = run_ns_train(args, runs, log=runs.parent / ("train_rgb.log" if rgb_only else "train.log"))
    (config.parent / TRAINED).touch()
    return config


def load(config: Path, step=None, lift: bool = False):
    """The pipeline of a run at a checkpoint step (default: the latest), in the lifting mode if asked."""
    from nerfstudio.utils.eval_utils import eval_setup

    def update(cfg):
        cfg.load_step = step
        if lift:
            cfg.pipeline.model.mode = "lift"
        return cfg

    _, pipe, _, _ = eval_setup(config, test_mode="test", update_config_callback=update)
    return pipe


def lift(pipe) -> Dict:
    """The lifting path's work after the RGB stage, timed (the masks loaded first, not counted)."""
    from oig_nerfstudio.model import rendering
    from oig_nerfstudio.model.language import bind_language
    from oig_nerfstudio.model.lifting import lift_instances

    model, dm = pipe.model, pipe.datamanager
    dm.prepare_masks()
    rendering.maybe_cuda_sync(model.device)
    t0 = time.perf_counter()
    info = dict(lift_instances(model, dm))
    language = bind_language(model, dm)
    rendering.maybe_cuda_sync(model.device)
    info["seconds"] = time.perf_counter() - t0
    info["binding_seconds"] = float(language["binding_seconds"])
    info["num_gaussians"] = int(model.num_points)
    info["num_bound_leaves"] = int(language["num_bound_leaves"])
    return info


def metrics(pipe, eval_kw: Dict) -> Dict:
    """LeRF-OVS mIoU / mAcc@0.25 on both key families, as ns-eval computes them."""
    from oig_nerfstudio.eval.open_vocab import OpenVocabEvalConfig, evaluate_lerf_ovs, evaluate_whole_objects

    cfg = OpenVocabEvalConfig(**eval_kw)
    ref = evaluate_lerf_ovs(pipe, cfg)
    whole = evaluate_whole_objects(pipe, cfg, lerf=True, scannet=False)
    m = {**ref.metrics, **whole.metrics}
    return {"miou": m.get("lerf_ovs_miou"), "macc@0.25": m.get("lerf_ovs_macc@0.25"),
            "miou_whole": m.get("lerf_ovs_miou_whole"), "macc@0.25_whole": m.get("lerf_ovs_macc@0.25_whole"),
            "num_queries": m.get("lerf_ovs_num_queries"), "problems": ref.problems + whole.problems}


def codebook_seconds(config: Path) -> Dict:
    """The codebook path's time after the RGB stage, from its stage_stats.json: measured, and at the default schedule."""
    stats = json.loads((config.parent / "stage_stats.json").read_text())
    stages, notes = stats["stages"], stats.get("notes", {})
    binding = float(notes.get("binding_seconds", stats.get("language", {}).get("association_seconds", 0.0)))
    measured = sum(float(stages[s]["seconds"]) for s in DEFAULT_STEPS if s in stages) + binding
    default = sum(float(stages[s]["ms_per_step"]) * n / 1000.0 for s, n in DEFAULT_STEPS.items() if s in stages)
    return {"seconds": measured, "binding_seconds": binding, "default_schedule_seconds": default + binding,
            "stages": {s: stages[s] for s in DEFAULT_STEPS if s in stages}}


def same_geometry(config: Path, rgb: int):
    """Whether the RGB stage's checkpoint (step ``rgb``) and the codebook path's last one hold the same Gaussians
    (geometry and colour; the codebook stages train the instance features only); None without the RGB one."""
    import torch

    folder = config.parent / "nerfstudio_models"
    first, last = folder / f"step-{rgb:09d}.ckpt", sorted(folder.glob("step-*.ckpt"))[-1]
    if not first.exists():
        return None
    a, b = (torch.load(p, map_location="cpu", weights_only=False)["pipeline"] for p in (first, last))
    keys = [k for k in a if "gauss_params" in k and "ins_feat" not in k]
    return all(torch.equal(a[k], b[k]) for k in keys)


def fraction(x, ceiling):
    return None if x is None or not ceiling else float(x) / float(ceiling)


def measure_scene(a, layout: str, seed: int) -> List[Dict]:
    from oig_nerfstudio.synthetic.ground_truth import instance_names, pipeline_gaussian_labels

    base = a.out / f"{layout}_s{seed}"
    scene = make_scene(a, base / "scene", layout, seed, a.corrupt)
    t = time.perf_counter()
    config = train(a, scene, base / "runs")
    print(f"{layout} seed {seed}: trained run {config} ({time.perf_counter() - t:.0f} s)", flush=True)
    eval_kw = {"lerf_min_gaussians": a.min_gaussians}
    codebook = load(config)
    cb_metrics = metrics(codebook, eval_kw)
    labels = pipeline_gaussian_labels(codebook, scene).cpu()
    ceiling = oracle_rows(codebook, labels, instance_names(scene), eval_kw)
    del codebook
    rgb_step = a.rgb if (config.parent / "nerfstudio_models" / f"step-{a.rgb:09d}.ckpt").exists() else None
    lifted = load(config, step=rgb_step, lift=True)
    timing = lift(lifted)
    same = same_geometry(config, a.rgb)
    lift_metrics = metrics(lifted, eval_kw)
    rows = []
    for path, m, seconds in (("codebook", cb_metrics, codebook_seconds(config)), ("lift", lift_metrics, timing)):
        rows.append({"layout": layout, "seed": seed, "corrupt": a.corrupt, "path": path, **m,
                     "ceiling_miou": ceiling["miou"], "ceiling_macc@0.25": ceiling["macc@0.25"],
                     "miou_of_ceiling": fraction(m["miou"], ceiling["miou"]),
                     "macc_of_ceiling": fraction(m["macc@0.25"], ceiling["macc@0.25"]),
                     "miou_whole_of_ceiling": fraction(m["miou_whole"], ceiling["miou"]),
                     "macc_whole_of_ceiling": fraction(m["macc@0.25_whole"], ceiling["macc@0.25"]),
                     "seconds_after_rgb": seconds["seconds"], "timing": seconds, "same_gaussians": same,
                     "lifted_from_step": rgb_step if path == "lift" else None})
    return rows


def timing_only(a) -> Dict:
    scene = make_scene(a, a.out / "timing" / "scene", a.layouts[0], a.seeds[0], a.corrupt)
    t = time.perf_counter()
    config = train(a, scene, a.out / "timing" / "runs", rgb_only=True)
    print(f"timing scene: RGB run {config} ({time.perf_counter() - t:.0f} s)", flush=True)
    pipe = load(config, lift=True)
    info = lift(pipe)
    import torch

    info["device"] = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    info.update(views=a.views, width=a.width, height=a.height)
    return info


LIFT_COLUMNS = [("mIoU", "miou", "5.3f"), ("mAcc", "macc@0.25", "5.3f"), ("mIoU_w", "miou_whole", "6.3f"),
                ("mAcc_w", "macc@0.25_whole", "6.3f"), ("ceil", "ceiling_miou", "5.3f"),
                ("/ceil", "miou_of_ceiling", "5.3f"), ("/ceil_w", "miou_whole_of_ceiling", "7.3f"),
                ("s after RGB", "seconds_after_rgb", "11.2f")]


def print_table(results: List[Dict]) -> None:
    groups = [(path, [r for r in results if r["path"] == path]) for path in ("codebook", "lift")]
    print_rows(results, "path", 9, LIFT_COLUMNS, groups, mean_blank=("ceiling_miou",))
    cb = [r for r in results if r["path"] == "codebook"]
    lf = [r for r in results if r["path"] == "lift"]
    if cb and lf:
        c = statistics.mean(r["seconds_after_rgb"] for r in cb)
        d = statistics.mean(r["timing"]["default_schedule_seconds"] for r in cb)
        s = statistics.mean(r["seconds_after_rgb"] for r in lf)
        print(f"after the RGB stage: lifting {s:.2f} s; codebook {c:.2f} s ({c / s:.1f}x) on the compressed schedule, "
              f"~{d:.0f} s ({d / s:.0f}x) estimated at the default one")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap, width=96, height=72, views=32)
    ap.add_argument("--rgb", type=int, default=200, help="RGB-stage steps (trained once per scene)")
    ap.add_argument("--fine", type=int, default=128, help="the codebook path's fine-stage steps (2 per root with k1 64)")
    ap.add_argument("--timing-only", action="store_true", help="one scene: the RGB stage, then the lifting, timed")
    a = resolve_device(ap.parse_args())
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "lifting.json"
    data = json.loads(path.read_text()) if path.exists() else {"results": []}
    meta = {"synthetic": True, "note": "stand-in embeddings, not CLIP features",
            "args": {k: str(v) for k, v in vars(a).items()}}
    if a.timing_only:
        info = timing_only(a)
        data["timing"] = info
        path.write_text(json.dumps({**data, **meta}, indent=1))
        print(json.dumps(info, indent=1))
        print(f"lifting after the RGB stage: {info['seconds']:.2f} s for {a.views} views at {a.width}x{a.height}, "
              f"{info['num_gaussians']} Gaussians ({info['device']}); wrote {path}")
        return
    results = data["results"]
    todo = [(layout, seed) for layout in a.layouts for seed in a.seeds
            if not any(r["layout"] == layout and r["seed"] == seed and r["corrupt"] == a.corrupt for r in results)]
    if a.jobs > 1 and len(todo) > 1:
        extra = ["--rgb", str(a.rgb), "--fine", str(a.fine)]
        for rows in measure_in_parallel(Path(__file__).resolve(), a, todo, extra, "lifting.json"):
            results += rows
            path.write_text(json.dumps({**data, "results": results, **meta}, indent=1))
    else:
        for layout, seed in todo:
            results += [{**r, "jobs": 1} for r in measure_scene(a, layout, seed)]
            path.write_text(json.dumps({**data, "results": results, **meta}, indent=1))
    print_table([r for r in results if r["corrupt"] == a.corrupt])
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
