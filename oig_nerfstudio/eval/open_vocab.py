"""Open-vocabulary evaluation of a trained pipeline: LeRF-OVS (2D, per frame) and ScanNet (per point).

Called by ``ns-eval`` through :meth:`oig_nerfstudio.pipeline.OIGPipeline.get_average_eval_image_metrics`,
and by the ablation scripts. The protocol arithmetic is in :mod:`oig_nerfstudio.eval.lerf_ovs` and
:mod:`oig_nerfstudio.eval.scannet`; this module renders the selections.

The defaults follow the official code that produced the published numbers:

- LeRF-OVS: the query picks leaves as ``render_lerf_by_text.py`` does (``QueryConfig``, see
  :mod:`oig_nerfstudio.query.field`); in each view, the selected Gaussians are filtered as its
  renderer does (visible in the view, all scales below 0.1 in the scene's original units, at least
  100, kNN outliers removed, at least 10; :func:`oig_nerfstudio.eval.lerf_ovs.reference_selection`),
  rendered, and the alpha above 0.7 is the mask. ``lerf_selection="all"`` renders every selected
  Gaussian instead (the earlier rule).
- ScanNet: Gaussians with ``sigmoid(opacity) < 0.1`` are ignored in the ground truth; the class
  texts queried are the official table's keys (NYU40 spellings such as ``showercurtain``).

A text the text-embedding table lacks, or any other query problem, becomes a message in
``EvalOutcome.problems`` (``open_vocab_problems`` in ns-eval's output); what can still be evaluated
is.

Beyond the reference, ``whole_objects`` also reports the whole-object selection under the same keys
with ``_whole`` appended (``lerf_ovs_miou_whole``, ``lerf_ovs_macc@0.25_whole``, ...): language bound
with the coverage overlap (a fragment leaf inherits its object's language; rebound for the eval when
the model's binding used the IoU, then the model's own binding is restored) and queries expanded over
the leaves whose language is close to the best leaf's (``whole_query``); the ScanNet point labels
likewise (``scannetscene_miou_whole``, ...), through the same rebinding
(:func:`evaluate_whole_objects`). The standard keys stay the reference's. A lifted run
(:mod:`oig_nerfstudio.model.lifting`) keeps its matches, which come from the lifting whatever the overlap: its
standard keys are its matches under the reference's selection rules, re-aggregated with the reference's
aggregation when it was bound with another.

The standard keys always come from the reference's binding (:func:`evaluate_standard_keys`): when the model's
language was bound with other settings (``--pipeline.model.association-rescue True``, a coverage overlap, the
mean aggregation, ...; :data:`~oig_nerfstudio.model.language.REFERENCE_BINDING`), it is rebound with the
reference's for them, and the trained binding's own numbers are reported under the same keys with
``_trained`` appended (``lerf_ovs_miou_trained``, ``scannet19_miou_trained``, ...).

``selector`` gives the baselines that a working pipeline must beat: ``random_leaf`` answers every
query with a random bound leaf (seeded), ``shuffled`` permutes the language embeddings among the
leaves before answering (the binding is broken, the segmentation intact).
"""

from __future__ import annotations

import dataclasses
from contextlib import contextmanager
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional

import numpy as np
import torch
from torch import Tensor

from oig_nerfstudio.eval import lerf_ovs as L
from oig_nerfstudio.eval import scannet as S
from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.language import (
    LIFT_BINDING_KEYS,
    LIFT_OVERLAP,
    REFERENCE_BINDING,
    bind_language,
    binding_settings,
    language_overlap,
    non_reference_binding,
)
from oig_nerfstudio.query.field import QueryConfig, QueryError
from oig_nerfstudio.query.session import QuerySession

Selector = Literal["model", "random_leaf", "shuffled"]


@dataclass
class OpenVocabEvalConfig:
    """Settings of the open-vocabulary metrics reported by ns-eval (defaults: the official code's protocol)."""

    lerf_ovs: bool = True
    """Report LeRF-OVS mIoU / mAcc when labels are found (label/ in the data folder, label/<scene> beside it)."""
    label_path: Optional[Path] = None
    """Folder of LeRF-OVS label JSONs (default: search the data folder and the release layout)."""
    lerf_gt_masks: Literal["auto", "images", "polygons"] = "auto"
    """Ground truth: the release's mask images gt/<frame>/<category>.jpg, pixel > 10, where a frame has them (auto, the reference's), only those (images), or the JSON polygons."""
    silhouette_threshold: float = 0.7
    """A pixel is predicted when the rendered Gaussians' accumulated alpha exceeds this (reference: 0.7)."""
    text_embeddings: Optional[Path] = None
    """Text-embedding table (JSON text -> vector, e.g. the official assets/text_features_oig.json) for the queries; default: the model's encoder."""
    query: QueryConfig = field(default_factory=QueryConfig)
    """How a text query picks its leaves (default: the official render_lerf_by_text.py rule)."""
    lerf_selection: Literal["reference", "all"] = "reference"
    """Render the selected Gaussians filtered as the official renderer does (reference), or all of them (the earlier rule)."""
    lerf_max_scale: Optional[float] = 0.1
    """Reference filter: keep Gaussians whose three scales are all below this, in the scene's original (COLMAP) units."""
    lerf_min_gaussians: int = 100
    """Reference filter: no prediction when fewer visible, small selected Gaussians remain (reference: 100)."""
    lerf_outlier_removal: bool = True
    """Reference filter: drop kNN outliers (K = floor(sqrt(n)); mean squared kNN distance below mean + std)."""
    lerf_min_after_outliers: int = 10
    """Reference filter: no prediction when fewer Gaussians remain after the outlier removal (reference: 10)."""
    lerf_near_plane: float = 0.2
    """Visibility: a Gaussian is visible beyond this depth (original units; the reference rasterizer's near plane) with its footprint on the image."""
    whole_objects: bool = True
    """Also report the whole-object selection (beyond the reference) under the *_whole keys, e.g. lerf_ovs_miou_whole, scannetscene_miou_whole."""
    whole_overlap: Literal["iou", "coverage", "visible_coverage"] = "coverage"
    """Association overlap of the *_whole keys' binding (coverage: fragments inherit their object's language); rebound for the eval if the model's differs."""
    whole_query: QueryConfig = field(default_factory=lambda: QueryConfig.whole_objects())
    """How a *_whole query picks its leaves (default: the reference rule plus the language expansion)."""
    scannet: bool = True
    """Report ScanNet point-level mIoU / mAcc when per-point ground truth is found and Gaussian i = point i."""
    scannet_labels: Optional[Path] = None
    """Per-point labels (.npy, with labels.json or instances.json beside it); default: <data>/points3D_labels.npy."""
    scannet_class_lists: Literal["auto", "scannet", "scene"] = "auto"
    """Class lists: ScanNet's 19/15/10 lists, the scene's own class names (synthetic), or auto (scannet if the labels used are NYU40 classes)."""
    scannet_query_texts: Literal["reference", "paper"] = "reference"
    """Texts queried for ScanNet classes: NYU40 spellings as the official table's keys (showercurtain), or the paper's names (shower curtain)."""
    scannet_min_opacity: float = 0.1
    """Points whose Gaussian has sigmoid(opacity) below this are ignored in the ground truth (reference: 0.1; 0 ignores none)."""
    scannet_tied_scores: Literal["first", "none"] = "first"
    """A Gaussian whose leaf bound no language (all texts tie): the list's first text, as the reference's argmax (first), or no prediction (none)."""


def _setting(config: OpenVocabEvalConfig, name: str):
    """A config value; a config saved before the field existed falls back to the field's default."""
    if hasattr(config, name):
        return getattr(config, name)
    f = OpenVocabEvalConfig.__dataclass_fields__[name]
    return f.default_factory() if f.default_factory is not MISSING else f.default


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


def _session(pipeline, config: OpenVocabEvalConfig) -> QuerySession:
    """The query session of the eval: its text table (if set) and its leaf-selection rule. Raises QueryError."""
    session = QuerySession.for_pipeline(pipeline, table=_setting(config, "text_embeddings"))
    session.config = _setting(config, "query")
    return session


def dataparser_scale(datamanager) -> float:
    """Scene units per original (e.g. COLMAP) unit: the dataparser's scale (1 when it has none)."""
    outs = getattr(datamanager, "train_dataparser_outputs", None)
    if outs is None:
        return 1.0
    meta = getattr(outs, "metadata", None) or {}
    if "dataparser_scale" in meta:
        return float(meta["dataparser_scale"])
    return float(getattr(outs, "dataparser_scale", 1.0))


def visible_gaussians(model, camera, near_plane: float) -> Tensor:
    """Gaussians the rasterizer draws in a view (positive radius), all of them projected: in front of
    ``near_plane`` (scene units) and with a 3-sigma footprint overlapping the image. No occlusion test:
    this is the reference's ``radii > 0`` of the full render. bool [N]"""
    p = model.gauss_params
    viewmat = rendering.get_viewmat(camera.camera_to_worlds.to(model.device))
    K = camera.get_intrinsics_matrices().to(model.device)
    W, H = int(camera.width.item()), int(camera.height.item())
    proj = rendering.project(
        model.backend, p["means"].detach(), p["quats"].detach(), torch.exp(p["scales"].detach()),
        torch.sigmoid(p["opacities"].detach()).reshape(-1), viewmat, K, W, H,
        rasterize_mode=model.config.rasterize_mode, near_plane=float(near_plane),
    )
    radii = proj.radii[0]
    return radii > 0 if radii.dim() == 1 else (radii > 0).all(dim=-1)


def selection_rule(config: OpenVocabEvalConfig) -> L.SelectionRule:
    """The reference filters of a config (:class:`oig_nerfstudio.eval.lerf_ovs.SelectionRule`)."""
    return L.SelectionRule(
        max_scale=_setting(config, "lerf_max_scale"),
        min_count=int(_setting(config, "lerf_min_gaussians")),
        outlier_removal=bool(_setting(config, "lerf_outlier_removal")),
        min_after_outliers=int(_setting(config, "lerf_min_after_outliers")),
    )


def rendered_subset(model, camera, selected: Tensor, config: OpenVocabEvalConfig, scale: float,
                    visible: Optional[Tensor] = None) -> Optional[Tensor]:
    """The Gaussians rendered for a selection in one view: the reference's filters (``lerf_selection``
    ``"reference"``; scales compared in original units, ``exp(scales) / scale``; ``visible`` from
    :func:`visible_gaussians` when already computed for this view) or the whole selection
    (``"all"``). None: no prediction."""
    mode = _setting(config, "lerf_selection")
    if mode == "all":
        return selected
    if mode != "reference":
        raise ValueError(f"lerf_selection must be 'reference' or 'all', got {mode!r}")
    p = model.gauss_params
    if visible is None:
        visible = visible_gaussians(model, camera, _setting(config, "lerf_near_plane") * scale)
    scales = torch.exp(p["scales"].detach()) / scale
    return L.reference_selection(selected.to(model.device), visible, scales, p["means"].detach(), selection_rule(config))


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
                            "LeRF-OVS metrics skipped; put the label JSONs there, or name their folder in the run's "
                            "config.yml (label_path under open_vocab_eval, which ns-eval reads) or when training "
                            "(ns-train ... --pipeline.open-vocab-eval.label-path FOLDER)")
        return out
    labels = L.load_lerf_labels(label_dir, gt_masks=_setting(config, "lerf_gt_masks"))
    out.problems += labels.problems
    try:
        session = _session(pipeline, config)
    except QueryError as err:
        out.problems.append(f"LeRF-OVS metrics skipped: {err}")
        return out
    problem = session.ready()
    if problem:
        out.problems.append(f"LeRF-OVS metrics skipped: {problem}")
        return out
    scale = dataparser_scale(dm)
    saved = None
    if selector == "shuffled":
        g = torch.Generator().manual_seed(seed)
        valid = torch.nonzero(model.leaf_valid).squeeze(1).cpu()
        perm = valid[torch.randperm(valid.numel(), generator=g)]
        saved = model.leaf_embeddings.clone()
        model.leaf_embeddings = model.leaf_embeddings.clone()
        model.leaf_embeddings[valid.to(model.device)] = saved[perm.to(model.device)]
    was_training = model.training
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
        failed: Dict[str, str] = {}
        ious: Dict = {}
        if output_path is not None:
            Path(output_path).mkdir(parents=True, exist_ok=True)
        model.eval()
        for frame in labels.frames:
            if frame.name not in frame_to_cam:
                continue
            split, index = frame_to_cam[frame.name]
            ds = splits[split]
            camera = ds.cameras[index : index + 1].to(model.device)
            H, W = int(camera.height.item()), int(camera.width.item())
            visible = None
            if _setting(config, "lerf_selection") == "reference":
                visible = visible_gaussians(model, camera, _setting(config, "lerf_near_plane") * scale)
            preds: Dict[str, Optional[np.ndarray]] = {}
            for category in frame.masks:
                if category not in usable or category in failed:
                    continue
                try:
                    sel = _selection_mask(model, session, category, selector, rng, cache)
                except QueryError as err:
                    failed[category] = str(err)
                    out.problems.append(f"LeRF-OVS query {category!r} failed, its queries are left out: {err}")
                    continue
                subset = rendered_subset(model, camera, sel, config, scale, visible)
                rgb = None
                if subset is None:  # the reference renders nothing: a missing prediction (IoU 0)
                    preds[category] = None
                    mask = np.zeros((H, W), dtype=bool)
                else:
                    render = model.render(camera, rgb=output_path is not None, subset=subset,
                                          background=torch.zeros(3, device=model.device))
                    alpha = render["accumulation"][..., 0]
                    H, W = alpha.shape
                    mask = (alpha > config.silhouette_threshold).cpu().numpy()
                    preds[category] = mask
                    rgb = render["rgb"].cpu().numpy() if "rgb" in render else None
                if output_path is not None:
                    gt = L.resize_mask(frame.masks[category], H, W)
                    img = L.side_by_side(mask, gt, rgb)
                    safe = "".join(ch if ch.isalnum() else "_" for ch in category)
                    _save_png(Path(output_path) / f"lerf_ovs_{frame.stem}_{safe}.png", img)
            if preds:  # categories without a usable query are left out (their problem is reported)
                pairs = L.frame_ious(frame, preds, H, W)
                ious.update({k: v for k, v in pairs.items() if k[1] in preds})
    finally:
        model.train(was_training)
        if saved is not None:
            model.leaf_embeddings = saved
    if not ious:
        out.problems.append("LeRF-OVS: no (frame, category) pair could be evaluated")
        return out
    summary = L.lerf_ovs_summary(ious)
    out.metrics.update(summary)
    sources = sorted({f.mask_source for f in labels.frames if f.name in frame_to_cam})
    out.metrics["lerf_ovs_ground_truth"] = "+".join(sources)  # "images" (the release's mask images), "polygons"
    return out


WHOLE_SUFFIX = "_whole"
"""Appended to the LeRF-OVS keys of the whole-object selection."""

WHOLE_PURPOSE = ("the whole-object rebinding for the *_whole metrics; the model's own language is restored "
                 "after them")
"""What the whole-object rebinding's "Language bound" line says it is for."""


TRAINED_SUFFIX = "_trained"
"""Appended to the standard keys of the model's own binding when it is not the reference's."""


@contextmanager
def language_bound_with(pipeline, overlap: Optional[str] = None, settings: Optional[Dict[str, object]] = None,
                        mask_votes: Optional[bool] = None, purpose: Optional[str] = None) -> Iterator[None]:
    """The pipeline's model with language bound by the association ``overlap`` and the binding ``settings``
    (model config fields of :data:`~oig_nerfstudio.model.language.REFERENCE_BINDING`, e.g. all of it) inside the
    block: rebound when its binding used other values (the others as the model's config says; ``mask_votes``:
    record the votes, default the config's), its own binding restored afterwards. ``purpose``: what the
    rebinding's "Language bound" line says it is for."""
    model = pipeline.model
    wanted = dict(settings or {})
    if overlap is not None:
        wanted["association_overlap"] = overlap
    if language_overlap(model) == LIFT_OVERLAP:  # a lifted run's matches come from the lifting: only re-aggregated
        wanted = {k: v for k, v in wanted.items() if k in LIFT_BINDING_KEYS}
    if model.leaf_embeddings is None or model.codebook is None or not wanted:
        yield
        return
    current = binding_settings(model)
    if all(current.get(k) == v for k, v in wanted.items()):
        yield
        return
    saved = {k: getattr(model, k, None) for k in ("leaf_embeddings", "leaf_num_views", "leaf_valid",
                                              "gaussian_mask_votes", "query_state")}
    info = dict(model.language_info)
    before = {k: getattr(model.config, k) for k in wanted}
    for k, v in wanted.items():
        setattr(model.config, k, v)
    try:
        bind_language(model, pipeline.datamanager, aggregation=wanted.get("aggregation", info.get("aggregation")),
                      mask_votes=mask_votes,
                      purpose=purpose)
        yield
    finally:
        for k, v in before.items():
            setattr(model.config, k, v)
        for k, v in saved.items():
            setattr(model, k, v)
        model.language_info = info


def _standard_run(pipeline, config: OpenVocabEvalConfig, output_path: Optional[Path]) -> EvalOutcome:
    """The standard keys with the model's current binding: LeRF-OVS and ScanNet, as the config asks."""
    out = EvalOutcome()
    for run, evaluate in ((_setting(config, "lerf_ovs"), lambda: evaluate_lerf_ovs(pipeline, config, output_path)),
                          (_setting(config, "scannet"), lambda: evaluate_scannet(pipeline, config))):
        if run:
            res = evaluate()
            out.metrics.update(res.metrics)
            out.problems += res.problems
    return out


@torch.no_grad()
def evaluate_standard_keys(pipeline, config: OpenVocabEvalConfig, output_path: Optional[Path] = None) -> EvalOutcome:
    """``ns-eval``'s standard keys (``lerf_ovs_*``, ``scannet*``), always from the reference's binding: the model's
    own when it is the reference's, else a rebinding with :data:`~oig_nerfstudio.model.language.REFERENCE_BINDING`
    (the model's binding restored afterwards), the trained binding's numbers then under ``*_trained``
    (see module docstring)."""
    differs = non_reference_binding(pipeline.model)
    if not differs:
        return _standard_run(pipeline, config, output_path)
    named = ", ".join(f"{k} = {v}" for k, v in differs.items())
    out = EvalOutcome(problems=[f"the model's language was bound with {named}: the standard keys rebind it with the "
                                f"reference's settings; the trained binding's numbers are the *{TRAINED_SUFFIX} keys"])
    trained = _standard_run(pipeline, config, None)
    for k, v in trained.metrics.items():
        out.metrics[(k if k.startswith(("lerf_ovs", "scannet")) else f"lerf_ovs_{k}") + TRAINED_SUFFIX] = v
    out.problems += [f"trained binding: {p}" for p in trained.problems]
    try:
        with language_bound_with(pipeline, settings=REFERENCE_BINDING, mask_votes=False,
                                 purpose="the reference binding for the standard metrics (the model was bound with "
                                         "other settings; its own language is restored after them)"):
            res = _standard_run(pipeline, config, output_path)
    except (RuntimeError, ValueError, OSError) as err:  # LanguageBindingError, no masks, ...: a message, not a crash
        out.problems.append(f"standard keys skipped: the language could not be rebound with the reference's "
                            f"settings ({err})")
        return out
    out.metrics.update(res.metrics)
    out.problems += res.problems
    return out


@torch.no_grad()
def evaluate_lerf_ovs_whole(pipeline, config: OpenVocabEvalConfig, output_path: Optional[Path] = None) -> EvalOutcome:
    """LeRF-OVS numbers of the whole-object selection, under the ``_whole`` keys (see module docstring)."""
    whole = dataclasses.replace(config, query=_setting(config, "whole_query"))
    try:
        with language_bound_with(pipeline, _setting(config, "whole_overlap"), purpose=WHOLE_PURPOSE):
            res = evaluate_lerf_ovs(pipeline, whole, output_path)
    except (RuntimeError, ValueError, OSError) as err:  # LanguageBindingError, no masks, ...: a message, not a crash
        return EvalOutcome(problems=[f"whole-object selection skipped: the language could not be rebound ({err})"])
    out = EvalOutcome(problems=[f"whole-object selection: {p}" for p in res.problems])
    for k, v in res.metrics.items():
        out.metrics[(k if k.startswith("lerf_ovs") else f"lerf_ovs_{k}") + WHOLE_SUFFIX] = v
    return out



@torch.no_grad()
def evaluate_whole_objects(pipeline, config: OpenVocabEvalConfig, lerf: bool = True, scannet: bool = True) -> EvalOutcome:
    """The ``_whole`` keys of both protocols with one rebinding: LeRF-OVS (``whole_query``'s selection) and the
    ScanNet point labels (``scannet*_miou_whole``, ``scannet*_macc_whole``: every Gaussian labelled through
    its leaf's language bound with ``whole_overlap``), beyond the reference (see module docstring)."""
    whole = dataclasses.replace(config, query=_setting(config, "whole_query"))
    out = EvalOutcome()
    try:
        with language_bound_with(pipeline, _setting(config, "whole_overlap"), purpose=WHOLE_PURPOSE):
            for run, evaluate in ((lerf, lambda: evaluate_lerf_ovs(pipeline, whole)),
                                  (scannet, lambda: evaluate_scannet(pipeline, config))):
                if not run:
                    continue
                res = evaluate()
                out.problems += [f"whole-object selection: {p}" for p in res.problems]
                for k, v in res.metrics.items():
                    name = k if k.startswith(("lerf_ovs", "scannet")) else f"lerf_ovs_{k}"
                    out.metrics[name + WHOLE_SUFFIX] = v
    except (RuntimeError, ValueError, OSError) as err:  # LanguageBindingError, no masks, ...: a message, not a crash
        out.problems.append(f"whole-object selection skipped: the language could not be rebound ({err})")
    return out

def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path)


def _uses_scannet_lists(config: OpenVocabEvalConfig, gt: "S.ScanNetGT") -> bool:
    mode = config.scannet_class_lists
    if mode in ("scannet", "scene"):
        return mode == "scannet"
    used = {gt.names[int(i)] for i in np.unique(gt.labels) if int(i) in gt.names}
    return bool(used) and all(S.is_nyu40_name(n) for n in used)


def _missing_texts(texts: List[str], table: Optional[set]) -> List[str]:
    return [] if table is None else [t for t in texts if t not in table]


@torch.no_grad()
def evaluate_scannet(pipeline, config: OpenVocabEvalConfig) -> EvalOutcome:
    """ScanNet point-level mIoU / mAcc: every Gaussian labelled by the best class text (see module docstring)."""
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
    min_opacity = float(_setting(config, "scannet_min_opacity"))
    if min_opacity > 0:
        opacity = torch.sigmoid(model.gauss_params["opacities"].detach()).reshape(-1).cpu().numpy()
        gt, _ = S.ignore_low_opacity(gt, opacity, min_opacity)
    try:
        session = _session(pipeline, config)
    except QueryError as err:
        out.problems.append(f"ScanNet metrics skipped: {err}")
        return out
    problem = session.ready()
    if problem:
        out.problems.append(f"ScanNet metrics skipped: {problem}")
        return out
    spelling = _setting(config, "scannet_query_texts")
    if _uses_scannet_lists(config, gt):
        lists = {k: S.query_texts(v, spelling) for k, v in S.SCANNET_CLASS_LISTS.items()}
    else:
        lists = {"scene": sorted(set(gt.names.values()))}
    table = set(session.encoder.texts) if session.encoder.table is not None else None
    for key in list(lists):
        missing = _missing_texts(lists[key], table)
        if missing:
            hints = []
            for m in missing:
                near = [t for t in sorted(table) if S.normalize_class_name(t) == S.normalize_class_name(m)]
                hints.append(f"{m!r} (the table has {near[0]!r}: the match is exact)" if near else repr(m))
            other = (", or query NYU40's spellings, the official table's keys: --pipeline.open-vocab-eval."
                     "scannet-query-texts reference") if spelling == "paper" else ""
            out.problems.append(
                f"ScanNet {key}-class list skipped: no embedding for {', '.join(hints)} in the text-embedding "
                f"table; add the text to the table{other}"
            )
            del lists[key]
    if not lists:
        out.problems.append("ScanNet metrics skipped: no class list has a text embedding for every class")
        return out
    texts = sorted({t for lst in lists.values() for t in lst})
    try:
        scores = session.label_points(texts).cpu().numpy()
    except QueryError as err:
        out.problems.append(f"ScanNet metrics skipped: {err}")
        return out
    results = S.evaluate_point_labels(
        scores, gt, class_lists=lists, score_texts=texts, tied=config.scannet_tied_scores
    )
    for key, r in results.items():
        out.metrics[f"scannet{key}_miou"] = float(r["miou"])
        out.metrics[f"scannet{key}_macc"] = float(r["macc"])
    return out
