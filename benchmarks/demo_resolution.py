"""The demo's short schedule on SYNTHETIC scenes at several image sizes and scene seeds.

SYNTHETIC data with stand-in embeddings (one vector per class plus noise): the figures say how
reliably the pipeline recovers a known answer on the demo's scene family, not how it does on real
scenes. For every (size, seed): ``ns-train openinsgaussian`` with the demo's arguments
(:func:`oig_nerfstudio.scripts.schedules.synthetic_args`), then every object's name as a text
query, scored against the 3D ground truth (share: the selection's fraction of Gaussians from the
object; coverage: the object's fraction that is selected), and the LeRF-OVS metrics.

    python benchmarks/demo_resolution.py --out /tmp/res --sizes 64x48 96x72 --seeds 0 1 2 3 4

Prints and appends one JSON line per run to ``<out>/results.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def run_one(out: Path, width: int, height: int, seed: int, views: int, extra: list) -> dict:
    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene
    from oig_nerfstudio.synthetic.ground_truth import instance_names, pipeline_gaussian_labels, selection_majority
    from oig_nerfstudio.query.session import QuerySession
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_args

    folder = out / f"{width}x{height}_seed{seed}"
    scene = make_synthetic_scene(SyntheticSceneConfig(output=folder / "scene", width=width, height=height,
                                                      num_views=views, seed=seed, overwrite=True))
    t = time.perf_counter()
    config = run_ns_train([*synthetic_args(scene, folder / "runs"), *extra], folder / "runs")
    train_s = time.perf_counter() - t
    _, pipeline, _, _ = eval_setup(config, test_mode="test")
    model = pipeline.model
    labels = pipeline_gaussian_labels(pipeline, scene)
    session = QuerySession.for_pipeline(pipeline)
    queries = {}
    for inst, name in instance_names(scene).items():
        if inst == 0:
            continue  # the floor: not an object, not in the LeRF-OVS labels
        selected = session.query(name).selected.to(labels.device)
        hit = int((labels[selected] == inst).sum())
        queries[name] = {"correct": selection_majority(labels, selected)[0] == inst,  # as oig-demo judges
                         "share": round(hit / max(int(selected.sum()), 1), 3),
                         "coverage": round(hit / int((labels == inst).sum()), 3)}
    metrics = pipeline.open_vocab_metrics()
    return {
        "size": f"{width}x{height}", "seed": seed, "train_s": round(train_s, 1), "gaussians": model.num_points,
        "queries": queries, "correct": sum(q["correct"] for q in queries.values()),
        "min_share": min(q["share"] for q in queries.values()),
        **{k: round(float(v), 3) for k, v in metrics.items() if k in ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_macc@0.5")},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the scenes, runs and results.jsonl")
    ap.add_argument("--sizes", nargs="+", default=["64x48", "96x72"], help="image sizes, WIDTHxHEIGHT")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4], help="scene seeds")
    ap.add_argument("--views", type=int, default=24, help="views per scene (the demo's 24)")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more ns-train arguments")
    a = ap.parse_args()
    sizes = []
    for s in a.sizes:
        try:
            w, h = (int(x) for x in s.lower().split("x"))
        except ValueError:
            ap.error(f"--sizes takes WIDTHxHEIGHT, e.g. 96x72; got {s!r}")
        sizes.append((w, h))
    a.out.mkdir(parents=True, exist_ok=True)
    for w, h in sizes:
        for seed in a.seeds:
            row = run_one(a.out, w, h, seed, a.views, a.extra)
            print(json.dumps(row), flush=True)
            with open(a.out / "results.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
