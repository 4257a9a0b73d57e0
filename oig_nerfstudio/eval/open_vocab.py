"""Open-vocabulary evaluation of a trained pipeline: LeRF-OVS (2D, per frame) and ScanNet (per point).

Called by ``ns-eval`` through :meth:`oig_nerfstudio.pipeline.OIGPipeline.get_average_eval_image_metrics`,
and by the ablation scripts. The protocol arithmetic is in :mod:`oig_nerfstudio.eval.lerf_ovs` and
:mod:`oig_nerfstudio.eval.scannet`; this module renders the selections.

``selector`` gives the baselines that a working pipeline must beat: ``random_leaf`` answers every
query with a random bound leaf (seeded), ``shuffled`` permutes the language embeddings among the
leaves before answering (the binding is broken, the segmentation intact).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional

import numpy as np
import torch

Selector = Literal["model", "random_leaf", "shuffled"]


@dataclass
class OpenVocabEvalConfig:
    """Settings of the open-vocabulary metrics reported by ns-eval."""

    lerf_ovs: bool = True
    """Report LeRF-OVS mIoU / mAcc when labels are found (label/ in the data folder, label/<scene> beside it)."""
    label_path: Optional[Path] = None
    """Folder of LeRF-OVS label JSONs (default: search the data folder and the release layout)."""
    silhouette_threshold: float = 0.7
    """A pixel is predicted when the selected Gaussians' accumulated alpha exceeds this (reference: 0.7)."""
    scannet: bool = True
    """Report ScanNet point-level mIoU / mAcc when per-point ground truth is found and Gaussian i = point i."""
    scannet_labels: Optional[Path] = None
    """Per-point labels (.npy, with labels.json or instances.json beside it); default: <data>/points3D_labels.npy."""
    scannet_class_lists: Literal["auto", "scannet", "scene"] = "auto"
    """Class lists: ScanNet's 19/15/10 lists, the scene's own class names (synthetic), or auto (scannet if its names are ScanNet classes)."""
    scannet_tied_scores: Literal["first", "none"] = "first"
    """A Gaussian whose leaf bound no language (all texts tie): the list's first text, as the reference's argmax (first), or no prediction (none)."""


@dataclass
class EvalOutcome:
    metrics: Dict[str, object] = field(default_factory=dict)
    problems: List[str] = field(default_factory=list)


def _camera_table(datamanager):
    """split -> (dataset, undistorted cameras) and image names per split."""
    splits = {}
    names = {}
    for split, ds, cached in (("train", datamanager.train_dataset, "cached_train"),
                              ("eval", datamanager.eval_dataset, "cached_eval")):
        if ds is None or len(ds) == 0:
            continue
        getattr(datamanager, cached)  # loads and undistorts: cameras then match the training frame
        splits[split] = ds
        names[split] = [str(p) for p in ds.image_filenames]
    return splits, names


def _selection_mask(model, session, text: str, selector: Selector, rng: np.random.Generator, cache: Dict):
    if text in cache:
        return cache[text]
    if selector == "model":
        sel = session.query(text).selected
    elif selector == "random_leaf":
        valid = torch.nonzero(model.leaf_valid).squeeze(1).cpu().numpy()
        leaf = int(rng.choice(valid))
        sel = model.codebook.leaf_ids.to(model.device) == leaf
    elif selector == "shuffled":
        sel = session.query(text).selected  # the session's model holds shuffled embeddings (see below)
    else:
        raise ValueError(f"unknown selector {selector!r}")
    cache[text] = sel
    return sel


@torch.no_grad()
def evaluate_lerf_ovs(pipeline, config: OpenVocabEvalConfig, output_path: Optional[Path] = None,
                      selector: Selector = "model", seed: int = 0) -> EvalOutcome:
    """LeRF-OVS mIoU and mAcc@0.25/0.5 of a pipeline's selections (see module docstring)."""
    from oig_nerfstudio.eval import lerf_ovs as L
    from oig_nerfstudio.query.session import QuerySession

    out = EvalOutcome()
    model, dm = pipeline.model, pipeline.datamanager
    data = Path(dm.config.dataparser.data)
    try:
        label_dir = L.find_label_dir(data, config.label_path)
    except FileNotFoundError as err:
        out.problems.append(str(err))
        return out
    if label_dir is None:
        out.problems.append(f"no LeRF-OVS labels found for {data} (label/ inside it, or label/{data.name} beside it): "
                            "LeRF-OVS metrics skipped; pass --label-path to point at them")
        return out
    labels = L.load_lerf_labels(label_dir)
    out.problems += labels.problems
    session = QuerySession.for_model(model)
    problem = session.ready()
    if problem:
        out.problems.append(f"LeRF-OVS metrics skipped: {problem}")
        return out
    saved = None
    if selector == "shuffled":
        g = torch.Generator().manual_seed(seed)
        valid = torch.nonzero(model.leaf_valid).squeeze(1).cpu()
        perm = valid[torch.randperm(valid.numel(), generator=g)]
        saved = model.leaf_embeddings.clone()
        model.leaf_embeddings = model.leaf_embeddings.clone()
        model.leaf_embeddings[valid.to(model.device)] = saved[perm.to(model.device)]
    try:
        splits, names = _camera_table(dm)
        frame_to_cam, problems = L.match_frames_to_cameras([f.name for f in labels.frames], names)
        out.problems += problems
        texts = set(session.encoder.texts) if session.encoder.table is not None else None
        usable, problems = L.check_categories(labels.categories(), texts)
        out.problems += problems
        usable = set(usable)
        rng = np.random.default_rng(seed)
        cache: Dict = {}
        ious: Dict = {}
        if output_path is not None:
            Path(output_path).mkdir(parents=True, exist_ok=True)
        was_training = model.training
        model.eval()
        for frame in labels.frames:
            if frame.name not in frame_to_cam:
                continue
            split, index = frame_to_cam[frame.name]
            ds = splits[split]
            camera = ds.cameras[index : index + 1].to(model.device)
            preds = {}
            H = W = None
            for category in frame.masks:
                if category not in usable:
                    continue
                sel = _selection_mask(model, session, category, selector, rng, cache)
                render = model.render(camera, rgb=output_path is not None, subset=sel,
                                      background=torch.zeros(3, device=model.device))
                alpha = render["accumulation"][..., 0]
                H, W = alpha.shape
                preds[category] = (alpha > config.silhouette_threshold).cpu().numpy()
                if output_path is not None:
                    gt = L.resize_mask(frame.masks[category], H, W)
                    img = L.side_by_side(preds[category], gt, render["rgb"].cpu().numpy())
                    safe = "".join(ch if ch.isalnum() else "_" for ch in category)
                    _save_png(Path(output_path) / f"lerf_ovs_{frame.stem}_{safe}.png", img)
            if preds:
                ious.update(L.frame_ious(frame, preds, H, W))
        model.train(was_training)
    finally:
        if saved is not None:
            model.leaf_embeddings = saved
    if not ious:
        out.problems.append("LeRF-OVS: no (frame, category) pair could be evaluated")
        return out
    summary = L.lerf_ovs_summary(ious)
    out.metrics.update(summary)
    return out


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path)


@torch.no_grad()
def evaluate_scannet(pipeline, config: OpenVocabEvalConfig) -> EvalOutcome:
    """ScanNet point-level mIoU / mAcc: every Gaussian labelled by the best class text."""
    from oig_nerfstudio.eval import scannet as S
    from oig_nerfstudio.query.session import QuerySession

    out = EvalOutcome()
    model, dm = pipeline.model, pipeline.datamanager
    data = Path(dm.config.dataparser.data)
    path = config.scannet_labels if config.scannet_labels is not None else data / "points3D_labels.npy"
    if not Path(path).exists():
        out.problems.append(f"no per-point labels at {path}: ScanNet point-level metrics skipped")
        return out
    try:
        gt = S.load_scannet_gt(Path(path), num_gaussians=model.num_points)
    except (ValueError, FileNotFoundError) as err:
        out.problems.append(f"ScanNet point-level metrics skipped: {err}")
        return out
    session = QuerySession.for_model(model)
    problem = session.ready()
    if problem:
        out.problems.append(f"ScanNet metrics skipped: {problem}")
        return out
    names = gt.names
    use_scannet = config.scannet_class_lists == "scannet" or (
        config.scannet_class_lists == "auto"
        and {S.normalize_class_name(n) for n in names.values()} <= {S.normalize_class_name(c) for c in S.SCANNET19}
    )
    if use_scannet:
        lists = {k: list(v) for k, v in S.SCANNET_CLASS_LISTS.items()}
    else:
        lists = {"scene": sorted(set(names.values()))}
    texts = sorted({t for lst in lists.values() for t in lst})
    scores = session.label_points(texts).cpu().numpy()
    results = S.evaluate_point_labels(
        scores, gt, class_lists=lists, score_texts=texts, tied=config.scannet_tied_scores
    )
    for key, r in results.items():
        out.metrics[f"scannet{key}_miou"] = float(r["miou"])
        out.metrics[f"scannet{key}_macc"] = float(r["macc"])
    return out
