"""Whole objects, not fragments: the reference selection against the whole-object options, per object.

SYNTHETIC scenes with stand-in embeddings (one vector per class plus noise): the figures say whether a
selection recovers a known answer, not how it does on real scenes.

Each scene (seed, object layout) is generated and trained ONCE with the default cluster counts (k1 64,
k2 10; a compressed schedule from ``oig_nerfstudio.scripts.schedules``); a trained run found under
``--out`` (marked ``.trained`` once its ``ns-train`` finished) is reused, and one cut short is trained
again. A corrupted variant (``--corrupt 0.25``) is the same scene with a quarter of its
mask embeddings replaced by a wrong class's vector: its images and masks are identical, so it reuses
the clean scene's checkpoint and only the language binding changes. The association of a checkpoint
is computed once per overlap and kept beside its config (``association_iou.pt``,
``association_coverage.pt``, ``association_visible_coverage.pt``). The variants: ``reference`` (IoU
association, the reference query rule), ``coverage`` (``association_overlap`` coverage), ``expand``
(``QueryConfig.language_expansion`` 0.9), ``whole`` (both, what ``ns-eval`` reports under the ``*_whole``
keys), ``whole_visible`` (the visible_coverage overlap, a silhouette pixel counting only where the leaf is
visible in the full scene, plus the expansion), ``whole_consistent`` (whole, then the mask-consistent
selection: ``QueryConfig.mask_consistency`` 0.3, votes at the centre pixel), ``whole_consistent_r1``
(the same with 0.5 and votes within 1 pixel, ``mask_vote_radius`` 1), ``whole_visible_consistent``
(whole_visible, then the mask-consistent selection at 0.3), ``whole_consistent_rescue`` (whole_consistent
bound with ``association_rescue``: a leaf under the threshold in every view is associated again by its core,
:func:`oig_nerfstudio.model.rescue.rescue_cores`), each bound with attention (and mean where it matters:
the reference and whole rows, every row of a corrupted scene). ``--variants`` measures only some of
them; rows already in the json are kept and not measured again. Then each selection is measured:

- LeRF-OVS mIoU and mAcc@0.25 of the objects' queries (the synthetic scene's label/ polygons, the eval's
  reference per-view filters, as ``ns-eval`` computes them, except ``--min-gaussians``: the reference
  renders nothing for a selection of fewer than 100 visible Gaussians, sized for real scenes, which
  would blank every small synthetic object whatever the selection); an ``oracle`` row answers each
  query with exactly its object's ground-truth Gaussians, the ceiling at this resolution;
- per object, the share of its Gaussians (ground truth: the nearest seed point's label) in bound leaves
  and in the query's selection, and the selection's purity; the median over objects;
- per leaf, why it has no language (:func:`oig_nerfstudio.model.association.leaf_outcomes`), and the
  floor's bound share.

    python benchmarks/whole_objects.py --out /tmp/wo --seeds 0 1 2 --layouts ring small --corrupt 0 0.25

``--layouts``: ``ring`` is the default scene (4 objects), ``small`` eight objects at half size
(``object_scale`` 0.5). Writes ``<out>/whole_objects.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import time
from pathlib import Path
from typing import Dict, List

LAYOUTS = {"ring": dict(num_objects=4, object_scale=1.0), "small": dict(num_objects=8, object_scale=0.5)}
TRAINED = ".trained"
"""Written beside a run's config.yml once its ns-train finished: only such runs are reused."""
ORACLE = "oracle"
"""The ceiling row: each query answered with exactly its object's ground-truth Gaussians."""
VARIANTS = {
    # name: (association overlap, query expansion by language cosine, (mask consistency, vote radius))
    "reference": ("iou", None, None),
    "coverage": ("coverage", None, None),
    "expand": ("iou", 0.9, None),
    "whole": ("coverage", 0.9, None),
    "whole_visible": ("visible_coverage", 0.9, None),
    "whole_consistent": ("coverage", 0.9, (0.3, 0)),
    "whole_consistent_r1": ("coverage", 0.9, (0.5, 1)),
    "whole_visible_consistent": ("visible_coverage", 0.9, (0.3, 0)),
    "whole_consistent_rescue": ("coverage", 0.9, (0.3, 0)),
}
RESCUE = ("whole_consistent_rescue",)
"""Variants bound with ``association_rescue`` (a leaf under the threshold in every view associated again by its core)."""
BOTH_AGGREGATIONS = ("reference", "whole", "whole_visible", "whole_consistent", "whole_consistent_r1",
                     "whole_visible_consistent", "whole_consistent_rescue")
"""Variants bound with mean aggregation too (and the only ones measured on a corrupted scene)."""


def scene_folder(out: Path, layout: str, seed: int, corrupt: float) -> Path:
    return out / f"{layout}_s{seed}" / ("scene" if corrupt == 0 else f"scene_c{int(round(corrupt * 100))}")


def make_scene(a, layout: str, seed: int, corrupt: float) -> Path:
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    folder = scene_folder(a.out, layout, seed, corrupt)
    if (folder / "scene.json").exists():
        return folder
    return make_synthetic_scene(SyntheticSceneConfig(
        output=folder, width=a.width, height=a.height, num_views=a.views, num_points=a.points, seed=seed,
        corrupt_fraction=corrupt, overwrite=True, progress=False, **LAYOUTS[layout]))


def trained_config(a, layout: str, seed: int) -> Path:
    """The run's config.yml, training the clean scene first when no finished run is found."""
    from oig_nerfstudio.scripts.schedules import run_ns_train, synthetic_args

    runs = a.out / f"{layout}_s{seed}" / "runs"
    done = sorted(runs.glob(f"**/{TRAINED}"))
    if done:
        return done[-1].parent / "config.yml"
    if runs.exists():  # a run cut short (an interrupt saves a checkpoint mid-schedule): train it again
        shutil.rmtree(runs)
    scene = make_scene(a, layout, seed, 0.0)
    args = synthetic_args(scene, runs, min_views=a.min_views, roots=64, fine=a.fine, rgb=a.rgb)
    args[args.index("--pipeline.model.fine-clusters") + 1] = "10"  # the default k2
    config = run_ns_train(args, runs, log=runs.parent / "train.log")
    (config.parent / TRAINED).touch()
    return config


def load_pipeline(config: Path, data: Path):
    """The trained pipeline, its datamanager reading ``data`` (the same scene, other embeddings)."""
    import yaml
    from nerfstudio.utils.eval_utils import eval_setup

    cfg = yaml.load(config.read_text(), Loader=yaml.Loader)
    if Path(cfg.pipeline.datamanager.data or cfg.pipeline.datamanager.dataparser.data) != data:
        cfg.pipeline.datamanager.data = data
        cfg.pipeline.datamanager.dataparser.data = data
        config = config.parent / f"config_{data.name}.yml"
        config.write_text(yaml.dump(cfg))
    _, pipe, _, _ = eval_setup(config, test_mode="test")
    return pipe


def cached_association(model, inputs, overlap: str, cache: Path):
    """The association of a checkpoint with one overlap, computed once: it depends on the geometry, the
    instance features and the masks, which the corrupted variant shares, not on the embeddings."""
    import dataclasses

    import torch

    from oig_nerfstudio.model import association as A

    if cache.exists():
        return A.AssociationResult(**torch.load(cache))
    inputs.overlap = overlap
    res = A.associate_fast(model.backend, inputs, progress=False)
    torch.save(dataclasses.asdict(res), cache)
    return res


def per_category(metrics: Dict) -> Dict[str, float]:
    """Mean IoU per category over its labelled frames."""
    got: Dict[str, List[float]] = {}
    for q in metrics.get("per_query", []):
        got.setdefault(q["category"], []).append(q["iou"])
    return {k: statistics.mean(v) for k, v in sorted(got.items())}


def oracle_rows(pipe, labels, names, eval_kw: Dict) -> Dict:
    """LeRF-OVS numbers when each query selects exactly its object's ground-truth Gaussians."""
    from oig_nerfstudio.eval import open_vocab as OV

    by_name = {n: i for i, n in names.items()}
    original = OV._selection_mask

    def oracle(model, session, text, selector, rng, cache):
        return (labels == by_name[text]).to(model.device)

    OV._selection_mask = oracle
    try:
        ev = OV.evaluate_lerf_ovs(pipe, OV.OpenVocabEvalConfig(**eval_kw))
    finally:
        OV._selection_mask = original
    return {"miou": ev.metrics.get("lerf_ovs_miou"), "macc@0.25": ev.metrics.get("lerf_ovs_macc@0.25"),
            "iou_per_category": per_category(ev.metrics)}


def measure(pipe, scene: Path, min_views: int, cache_dir: Path, corrupt: float, eval_kw: Dict,
            variants: List[str], oracle: bool = True) -> List[Dict]:
    import torch

    from oig_nerfstudio.eval.open_vocab import OpenVocabEvalConfig, evaluate_lerf_ovs
    from oig_nerfstudio.model import association as A
    from oig_nerfstudio.model.language import bind_language
    from oig_nerfstudio.query.field import QueryConfig
    from oig_nerfstudio.query.session import QuerySession
    from oig_nerfstudio.synthetic.ground_truth import instance_names, object_names, pipeline_gaussian_labels

    model, dm = pipe.model, pipe.datamanager
    model.config.min_views = min_views
    labels = pipeline_gaussian_labels(pipe, scene).cpu()
    names = instance_names(scene)
    object_texts = set(object_names(scene).values())  # not the floor, not the walls
    book = model.codebook
    leaf_ids = book.leaf_ids.cpu()
    L = int(book.num_leaves)
    sizes = torch.bincount(leaf_ids, minlength=L)
    inputs = None
    assoc = {}
    for overlap in sorted({VARIANTS[v][0] for v in variants}):
        cache = cache_dir / f"association_{overlap}.pt"
        if inputs is None and not cache.exists():
            inputs = A.build_inputs(model, dm, progress=False)
        assoc[overlap] = cached_association(model, inputs, overlap, cache)
    leaf_major = torch.zeros(L, int(labels.max()) + 1)
    leaf_major.index_put_((leaf_ids, labels), torch.ones(labels.numel()), accumulate=True)
    leaf_instance = leaf_major.argmax(1)
    rows = []
    if corrupt == 0 and oracle:
        rows.append({"variant": ORACLE, "aggregation": "-", **oracle_rows(pipe, labels, names, eval_kw)})
    for variant in variants:
        overlap, expansion, votes = VARIANTS[variant]
        consistency, vote_radius = votes if votes else (None, 0)
        if corrupt > 0 and variant not in BOTH_AGGREGATIONS:
            continue
        outcomes = A.leaf_outcomes(assoc[overlap], sizes, min_views)
        reasons: Dict[str, int] = {}
        for o, n in zip(outcomes, sizes.tolist()):
            if n:
                reasons[o] = reasons.get(o, 0) + 1
        res = assoc[overlap]
        best_per_leaf = torch.full((L,), -1.0).scatter_reduce(0, res.pair_leaf.cpu(), res.pair_best_score.cpu(),
                                                              reduce="amax", include_self=True)
        unbound_scores = [float(best_per_leaf[i]) for i, o in enumerate(outcomes) if o in ("below_threshold",)]
        floor_reasons: Dict[str, int] = {}
        for i, o in enumerate(outcomes):
            if sizes[i] and int(leaf_instance[i]) == 0:
                floor_reasons[o] = floor_reasons.get(o, 0) + 1
        for aggregation in (("attention", "mean") if corrupt > 0 or variant in BOTH_AGGREGATIONS
                            else ("attention",)):
            model.config.mask_vote_radius = vote_radius
            model.config.association_rescue = variant in RESCUE
            if consistency is not None and inputs is None:
                inputs = A.build_inputs(model, dm, progress=False)  # the mask votes read them
            bind_language(model, dm, aggregation=aggregation, association=assoc[overlap], inputs=inputs,
                          mask_votes=consistency is not None)
            valid = model.leaf_valid.cpu()
            bound_g = valid[leaf_ids]
            qcfg = QueryConfig(language_expansion=expansion, mask_consistency=consistency)
            session = QuerySession.for_model(model, data_dir=scene)
            session.config = qcfg
            per_object = {}
            for inst, name in names.items():
                obj = labels == inst
                answer = session.query(name)
                sel = answer.selected.cpu()
                per_object[name] = {
                    "best_cosine": float(answer.best_score),
                    "gaussians": int(obj.sum()),
                    "bound_share": float((obj & bound_g).sum() / obj.sum().clamp_min(1)),
                    "selection_share": float((obj & sel).sum() / obj.sum().clamp_min(1)),
                    "purity": float((obj & sel).sum() / sel.sum().clamp_min(1)),
                }
            objects = [v for k, v in per_object.items() if k in object_texts]
            ev = evaluate_lerf_ovs(pipe, OpenVocabEvalConfig(query=qcfg, **eval_kw))
            rows.append({
                "variant": variant, "overlap": overlap, "language_expansion": expansion, "aggregation": aggregation,
                "mask_consistency": consistency, "mask_vote_radius": vote_radius if consistency is not None else None,
                "association_rescue": model.language_info.get("association_rescue"),
                "miou": ev.metrics.get("lerf_ovs_miou"), "macc@0.25": ev.metrics.get("lerf_ovs_macc@0.25"),
                "num_queries": ev.metrics.get("lerf_ovs_num_queries"), "problems": ev.problems,
                "iou_per_category": per_category(ev.metrics),
                "median_selection_share": statistics.median(o["selection_share"] for o in objects),
                "min_selection_share": min(o["selection_share"] for o in objects),
                "median_purity": statistics.median(o["purity"] for o in objects),
                "median_bound_share": statistics.median(o["bound_share"] for o in objects),
                "mean_best_cosine": statistics.mean(o["best_cosine"] for o in objects),
                "floor_bound_share": per_object.get("floor", {}).get("bound_share"),
                "floor_selection_share": per_object.get("floor", {}).get("selection_share"),
                "below_threshold_best_score_median": statistics.median(unbound_scores) if unbound_scores else None,
                "num_leaves": int((sizes > 0).sum()), "num_bound_leaves": int(valid[sizes > 0].sum()),
                "unbound_reasons": reasons, "floor_leaf_outcomes": floor_reasons, "per_object": per_object,
            })
    return rows


def print_table(results: List[Dict]) -> None:
    head = (f"{'layout':6} {'seed':>4} {'corr':>4} {'variant':13} {'aggr':9} {'mIoU':>5} {'mAcc':>5} {'share':>5} "
            f"{'min':>5} {'pur':>5} {'bound':>9} {'floor':>5}  unbound reasons")
    print(head)
    print("-" * len(head))
    order = {v: i for i, v in enumerate([ORACLE, *VARIANTS])}
    for r in sorted(results, key=lambda r: (r["layout"], r["seed"], r["corrupt"], order.get(r["variant"], 99))):
        if r["variant"] == ORACLE:
            print(f"{r['layout']:6} {r['seed']:>4} {r['corrupt']:>4.2f} {r['variant']:13} {'GT Gaussians':9} "
                  f"{r['miou'] or 0:5.3f} {r['macc@0.25'] or 0:5.3f}")
            continue
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(r["unbound_reasons"].items()) if k != "bound")
        print(f"{r['layout']:6} {r['seed']:>4} {r['corrupt']:>4.2f} {r['variant']:13} {r['aggregation']:9} "
              f"{r['miou'] or 0:5.3f} {r['macc@0.25'] or 0:5.3f} {r['median_selection_share']:5.3f} "
              f"{r['min_selection_share']:5.3f} {r['median_purity']:5.3f} "
              f"{r['num_bound_leaves']:>4}/{r['num_leaves']:<4} {r['floor_bound_share'] or 0:5.3f}  {reasons}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--layouts", nargs="+", default=["ring", "small"], choices=sorted(LAYOUTS))
    ap.add_argument("--corrupt", type=float, nargs="+", default=[0.0, 0.25])
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--views", type=int, default=32)
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--fine", type=int, default=128, help="fine-stage steps (2 per root with k1 64)")
    ap.add_argument("--rgb", type=int, default=200, help="RGB-stage steps (longer: sharper geometry, a higher ceiling)")
    ap.add_argument("--min-views", type=int, default=3)
    ap.add_argument("--min-gaussians", type=int, default=10,
                    help="the eval's lerf_min_gaussians (reference 100, sized for real scenes of 1e5-1e6 Gaussians; "
                         "a synthetic object here has 50-500)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                    help="the variants to measure (rows already in the json are kept)")
    ap.add_argument("--train-only", action="store_true", help="train the missing runs, measure nothing")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "whole_objects.json"
    results = json.loads(path.read_text())["results"] if path.exists() else []
    done = {(r["layout"], r["seed"], r["corrupt"], r["variant"]) for r in results}
    for layout in a.layouts:
        for seed in a.seeds:
            t = time.perf_counter()
            config = trained_config(a, layout, seed)
            print(f"{layout} seed {seed}: trained run {config} ({time.perf_counter() - t:.0f} s)", flush=True)
            if a.train_only:
                continue
            for corrupt in a.corrupt:
                todo = [v for v in a.variants if (layout, seed, corrupt, v) not in done]
                oracle = (layout, seed, corrupt, ORACLE) not in done
                if not todo and not (oracle and corrupt == 0):
                    continue
                scene = make_scene(a, layout, seed, corrupt)
                pipe = load_pipeline(config, scene)
                eval_kw = {"lerf_min_gaussians": a.min_gaussians}
                for row in measure(pipe, scene, a.min_views, config.parent, corrupt, eval_kw, todo, oracle):
                    results.append({"layout": layout, "seed": seed, "corrupt": corrupt, **row})
                path.write_text(json.dumps({"synthetic": True, "note": "stand-in embeddings, not CLIP features",
                                            "args": {k: str(v) for k, v in vars(a).items()}, "results": results},
                                           indent=1))
    print_table(results)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
