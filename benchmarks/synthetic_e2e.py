"""End-to-end run on a synthetic scene: generate, train (ns-train), then measure against ground truth.

SYNTHETIC data with stand-in embeddings (one vector per class plus noise): the figures say whether
the pipeline recovers a known answer, not how it does on real scenes.

    python benchmarks/synthetic_e2e.py --out /tmp/e2e [--width 64 --height 48 --views 24 ...]

Writes ``<out>/result.json``: wall time per phase, leaf purity / coverage, per-class query hits.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--objects", type=int, default=4)
    ap.add_argument("--device", default="cpu", help="device for the scene generation")
    ap.add_argument("--rgb", type=int, default=200)
    ap.add_argument("--instance", type=int, default=200)
    ap.add_argument("--coarse", type=int, default=60)
    ap.add_argument("--fine", type=int, default=80)
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more ns-train arguments")
    a = ap.parse_args()

    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_args

    a.out.mkdir(parents=True, exist_ok=True)
    result = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}}
    t = time.perf_counter()
    scene = make_synthetic_scene(SyntheticSceneConfig(
        output=a.out / "scene", width=a.width, height=a.height, num_views=a.views, num_points=a.points,
        num_objects=a.objects, device=a.device, overwrite=True, progress=False))
    result["generate_s"] = time.perf_counter() - t

    t = time.perf_counter()
    config = run_ns_train([*synthetic_args(scene, a.out / "runs", rgb=a.rgb, instance=a.instance, coarse=a.coarse,
                                           fine=a.fine), *a.extra], a.out / "runs", log=a.out / "train.log")
    result["train_s"] = time.perf_counter() - t

    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.synthetic.ground_truth import cluster_quality, instance_names, pipeline_gaussian_labels, selection_majority
    from oig_nerfstudio.query.session import QuerySession

    _, pipe, _, _ = eval_setup(config, test_mode="test")
    m = pipe.model
    labels = pipeline_gaussian_labels(pipe, scene)
    book = m.codebook
    result["num_gaussians"] = int(m.num_points)
    result["coarse"] = vars(cluster_quality(book.coarse_ids, labels))
    result["leaf"] = vars(cluster_quality(book.leaf_ids, labels))
    result["language"] = dict(m.language_info)
    session = QuerySession.for_model(m, data_dir=scene)
    hits = {}
    for inst, name in instance_names(scene).items():
        r = session.query(name)
        majority, _ = selection_majority(labels, r.selected)
        hits[name] = {"instance": inst, "majority_of_selection": majority, "score": r.best_score,
                      "selected": int(r.selected.sum())}
    result["queries"] = hits
    result["query_accuracy"] = sum(h["instance"] == h["majority_of_selection"] for h in hits.values()) / len(hits)
    result["config"] = str(config)
    (a.out / "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("generate_s", "train_s", "num_gaussians", "query_accuracy")}))
    print("leaf purity %.3f coverage %.3f" % (result["leaf"]["purity"], result["leaf"]["coverage"]))


if __name__ == "__main__":
    main()
