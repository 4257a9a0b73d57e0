"""Do the floor and the walls get language? ScanNet point-level protocol per class, reference vs coverage binding.

SYNTHETIC scenes with stand-in embeddings (one vector per class plus noise): the figures say whether
the binding recovers a known answer, not how it does on real scenes. By default the synthetic scenes
have a floor and no walls, so the floor is the large background class measured here; with
``--walls`` they also have walls (``oig-synthetic --walls``: one instance "wall" on the floor's
edges, seen from inside), a second large background class and a ScanNet class of its own, measured
next to the floor.

Each seed's scene (``oig-synthetic`` in the COLMAP layout, the default 4 objects on a floor, with
``--walls`` also walls) is trained once with ``ns-train openinsgaussian-scannet`` (the ScanNet
protocol: frozen initial points, Gaussian i = point i; the compressed schedule of
``oig_nerfstudio.scripts.schedules``, min-views 2, full resolution; the tests' settings); a trained run
found under ``--out`` is reused. Then the point-level evaluation (``evaluate_scannet``: every Gaussian
labelled by the best class text of its leaf) runs with the language bound by each association
overlap: ``iou`` (the reference's, what ns-eval's ``scannet*`` keys report) and ``coverage``
(``--pipeline.model.association-overlap coverage``, what the ``*_whole`` LeRF-OVS keys use), rebinding
the same checkpoint. Printed and written to ``<out>/scannet_floor.json`` (``<out>/scannet_floor_walls.json``
with ``--walls``): per seed and overlap, the scene mIoU / mAcc, each class's IoU (the floor's first,
then the wall's), the share of the floor's Gaussians whose leaf is bound and, with walls, the same
share of the wall's Gaussians. Scenes and runs with walls live in their own folders
(``scene_s<seed>_walls``, ``runs_s<seed>_walls``), beside those without.

    python benchmarks/scannet_floor.py --out /tmp/scannet_floor --seeds 0 1 2
    python benchmarks/scannet_floor.py --out /tmp/scannet_floor --seeds 0 1 2 --walls
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def train(scene: Path, runs: Path) -> Path:
    """The scene's trained run (config.yml), trained now unless found."""
    from oig_nerfstudio.scripts.schedules import synthetic_args

    found = sorted(runs.glob("**/config.yml"))
    if found and any((found[-1].parent / "nerfstudio_models").glob("*.ckpt")):
        return found[-1]
    args = synthetic_args(scene, runs, method="openinsgaussian-scannet", min_views=2) + [
        "--pipeline.datamanager.camera-res-scale-factor", "1.0"]
    t0 = time.perf_counter()
    ns_train = Path(sys.executable).with_name("ns-train")  # the environment running this script
    proc = subprocess.run([str(ns_train) if ns_train.exists() else "ns-train", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"ns-train failed on {scene}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    print(f"  trained {scene.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return sorted(runs.glob("**/config.yml"))[-1]


def measure(config: Path) -> dict:
    import numpy as np
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.eval import scannet as S
    from oig_nerfstudio.eval.open_vocab import evaluate_scannet, language_bound_with

    _, pipe, _, _ = eval_setup(config, test_mode="test")
    model = pipe.model
    data = Path(pipe.datamanager.config.dataparser.data)
    gt = S.load_scannet_gt(data / "points3D_labels.npy", num_gaussians=model.num_points)
    floor_id = next(k for k, v in gt.names.items() if v == "floor")
    floor = torch.from_numpy(np.asarray(gt.labels) == floor_id)
    wall_id = next((k for k, v in gt.names.items() if v == "wall"), None)  # scenes made with --walls
    wall = None if wall_id is None else torch.from_numpy(np.asarray(gt.labels) == wall_id)
    out = {}
    for overlap in ("iou", "coverage"):
        with language_bound_with(pipe, overlap):
            res = evaluate_scannet(pipe, pipe.config.open_vocab_eval)
            detail = _per_class(pipe)
            leaf_ids = model.codebook.leaf_ids.cpu()
            bound = model.leaf_valid.cpu()[leaf_ids]
            out[overlap] = {
                "miou": res.metrics.get("scannetscene_miou"),
                "macc": res.metrics.get("scannetscene_macc"),
                "per_class_iou": detail,
                "floor_gaussians_in_bound_leaves": float(bound[floor].float().mean()),
                "wall_gaussians_in_bound_leaves": None if wall is None else float(bound[wall].float().mean()),
                "bound_leaves": int(model.leaf_valid.sum()),
                "leaves": int(model.leaf_valid.numel()),
                "problems": res.problems,
            }
    return out


def _per_class(pipe) -> dict:
    """Per-class IoU of the scene list, as ``evaluate_scannet`` computes it (the same session and labels)."""
    import numpy as np

    from oig_nerfstudio.eval import scannet as S
    from oig_nerfstudio.eval.open_vocab import _session

    cfg = pipe.config.open_vocab_eval
    data = Path(pipe.datamanager.config.dataparser.data)
    gt = S.load_scannet_gt(data / "points3D_labels.npy", num_gaussians=pipe.model.num_points)
    if cfg.scannet_min_opacity > 0:
        import torch

        opacity = torch.sigmoid(pipe.model.gauss_params["opacities"].detach()).reshape(-1).cpu().numpy()
        gt, _ = S.ignore_low_opacity(gt, opacity, cfg.scannet_min_opacity)
    session = _session(pipe, cfg)
    texts = sorted(set(gt.names.values()))
    scores = session.label_points(texts).cpu().numpy()
    r = S.evaluate_point_labels(scores, gt, class_lists={"scene": texts}, score_texts=texts,
                                tied=cfg.scannet_tied_scores)["scene"]
    per = r["per_class_iou"]
    order = {"floor": 0, "wall": 1}
    return ({k: float(per[k]) for k in sorted(per, key=lambda n: (order.get(n, 2), n))}
            | {"_num_points": int(np.asarray(r["num_points"]))})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the scenes, the runs and scannet_floor.json (_walls.json with --walls)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="scene seeds")
    ap.add_argument("--walls", action="store_true",
                    help="scenes with walls (oig-synthetic --walls), in their own _walls folders; also reports the wall")
    a = ap.parse_args()
    suffix = "_walls" if a.walls else ""
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    results = {}
    for seed in a.seeds:
        scene = a.out / f"scene_s{seed}{suffix}"
        if not (scene / "points3D_labels.npy").exists():
            make_synthetic_scene(SyntheticSceneConfig(output=scene, layout="colmap", image_format="jpg", seed=seed,
                                                      walls=a.walls, progress=False, overwrite=True))
        config = train(scene, a.out / f"runs_s{seed}{suffix}")
        results[seed] = measure(config)
        for overlap, r in results[seed].items():
            classes = ", ".join(f"{k} {v:.3f}" for k, v in r["per_class_iou"].items() if not k.startswith("_"))
            wall = r["wall_gaussians_in_bound_leaves"]
            wall = "" if wall is None else f", wall Gaussians in bound leaves {wall:.3f}"
            print(f"seed {seed} {overlap:8}: scene mIoU {r['miou']:.3f} mAcc {r['macc']:.3f} | floor Gaussians in bound "
                  f"leaves {r['floor_gaussians_in_bound_leaves']:.3f}{wall}, bound {r['bound_leaves']} of {r['leaves']} "
                  f"| {classes}", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / f"scannet_floor{suffix}.json").write_text(
        json.dumps({"synthetic": True, "walls": a.walls, "results": results}, indent=1))


if __name__ == "__main__":
    main()
