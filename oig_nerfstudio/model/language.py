"""Language binding: every leaf gets a language embedding, once, at the end of training.

Two steps of the paper, run by the pipeline at the schedule's last step (and by ``oig-ablate``):

1. the 3D-2D association (:func:`associate_leaves`; the fast path in :mod:`oig_nerfstudio.model.association`,
   the per-leaf reference in :mod:`oig_nerfstudio.model.association_reference`): each leaf, rendered alone in
   every training view, is matched to its best SAM mask by ``IoU x (1 - L1)``; then, if asked, the core rescue
   (:mod:`oig_nerfstudio.model.rescue`) and the per-Gaussian mask votes (:mod:`oig_nerfstudio.model.mask_votes`);
2. the aggregation (:mod:`oig_nerfstudio.model.aggregation`): the matched masks' fused CLIP
   embeddings are combined by attention over views (or by the plain mean, the ablation).

A lifted run (:mod:`oig_nerfstudio.model.lifting`) takes its matches from the lifting instead of step 1
(:func:`bind_lifted_language`). The results live on the model (``leaf_embeddings``, ``leaf_num_views``,
``leaf_valid``, ``language_info``, which records the binding's settings: :func:`binding_settings`) and in its
checkpoints. :data:`REFERENCE_BINDING` holds the official code's binding settings: ``ns-eval``'s standard keys
always come from a binding with them (:func:`non_reference_binding` says where a model's differs; a lifted run
keeps its own matches, with the reference's query rules). See docs/method.md, "Association" and "Aggregation".
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from typing import Dict, Optional

import torch
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.model.aggregation import aggregate_leaves
from oig_nerfstudio.model.association import AssociationInputs, AssociationResult, associate_fast, build_inputs
from oig_nerfstudio.model.association_reference import associate_reference
from oig_nerfstudio.model.lifting import mask_vote_inputs
from oig_nerfstudio.model.mask_votes import gaussian_mask_votes
from oig_nerfstudio.model.rescue import rescue_cores


LIFT_OVERLAP = "lift"
"""``language_info["association_overlap"]`` of a lifted run: its matches come from the lifting, whatever the
overlap setting (:func:`bind_lifted_language`)."""


REFERENCE_BINDING: Dict[str, object] = {
    "association_overlap": "iou",
    "association_rescue": False,
    "association_leaf_feature": "continuous",
    "association_mask_feature": "final",
    "association_unpremultiply": False,
    "association_mask_variance": 0.006,
    "association_threshold": 0.2,
    "silhouette_threshold": 0.8,
    "association_min_visible": 10,
    "association_downscale": 1,
    "aggregation": "attention",
    "attention_temperature": 1.0,
}
"""The official code's binding settings (model config fields; docs/fidelity.md rows 4.x): ``ns-eval``'s standard
keys come from a binding with these, whatever the model was trained with. Left out, as scene settings: ``min_views``
(the scene presets') and ``association_root_gate`` (the gate's 100 visible Gaussians per root assume the
reference's scenes of about a million Gaussians: the synthetic schedules turn it off)."""


def binding_settings(model) -> Dict[str, object]:
    """The settings of :data:`REFERENCE_BINDING` the model's current language was bound with: as recorded by
    :func:`bind_language`; for a binding recorded before they were, the config's values with the recorded
    overlap, rescue and aggregation."""
    info = getattr(model, "language_info", None) or {}
    if "binding" in info:
        return dict(info["binding"])
    cfg = model.config
    out = {k: getattr(cfg, k, v) for k, v in REFERENCE_BINDING.items()}
    out["association_overlap"] = str(info.get("association_overlap", "iou"))
    out["association_rescue"] = info.get("association_rescue") is not None
    out["aggregation"] = str(info.get("aggregation", getattr(cfg, "aggregation", "attention")))
    return out


LIFT_BINDING_KEYS = ("aggregation", "attention_temperature")
"""The :data:`REFERENCE_BINDING` settings a lifted run's binding uses: its matches come from the lifting, the
association's settings do not apply."""


def non_reference_binding(model) -> Dict[str, object]:
    """The settings where the model's current binding differs from :data:`REFERENCE_BINDING` ({} when it is the
    reference's, or when no language is bound); for a lifted run, only its aggregation's (:data:`LIFT_BINDING_KEYS`)."""
    if getattr(model, "leaf_embeddings", None) is None:
        return {}
    settings = binding_settings(model)
    keys = LIFT_BINDING_KEYS if language_overlap(model) == LIFT_OVERLAP else tuple(REFERENCE_BINDING)
    return {k: settings[k] for k in keys if k in settings and settings[k] != REFERENCE_BINDING[k]}


class LanguageBindingError(RuntimeError):
    """The binding cannot run (no codebook) or would produce unusable embeddings."""


def associate_leaves(model, datamanager, fast: bool = True, inputs: Optional[AssociationInputs] = None) -> AssociationResult:
    """Associate every leaf of a trained model with its best mask in every training view."""
    inputs = inputs if inputs is not None else build_inputs(model, datamanager)
    if fast:
        return associate_fast(model.backend, inputs, batch_pixels=model.config.association_batch_pixels)
    return associate_reference(model.backend, inputs)


@torch.no_grad()
def bind_language(model, datamanager, aggregation: Optional[str] = None, fast: bool = True,
                  association: Optional[AssociationResult] = None, inputs: Optional[AssociationInputs] = None,
                  mask_votes: Optional[bool] = None, purpose: Optional[str] = None) -> Dict:
    """Associate leaves with masks in every training view, then aggregate their embeddings.

    Args:
        model: a trained :class:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModel`.
        datamanager: the openinsgaussian datamanager (masks and per-mask embeddings).
        aggregation: 'attention' or 'mean' (default: the model config's).
        fast: use the batched association path (False: the per-leaf, per-view reference).
        association: a precomputed association to reuse (the segmentation is fixed: ablations over
            the aggregation or the feature fusion associate once).
        inputs: the association's inputs, when already built (the mask votes read them).
        mask_votes: record the per-Gaussian mask votes (``model.gaussian_mask_votes``, read by the
            mask-consistent selection); default: the model config's ``mask_votes``.
        purpose: what this binding is for, said in its log line (e.g. an evaluation's rebinding, which is not
            the model's own language).

    Returns:
        a summary (leaves, matched views, timings), also stored as ``model.language_info``.
    """
    if getattr(model, "lift_matches", None) is not None:
        return bind_lifted_language(model, datamanager, aggregation=aggregation, mask_votes=mask_votes, purpose=purpose)
    if model.codebook is None:
        raise LanguageBindingError("no codebook yet: train through the coarse/fine stages before binding language")
    if not model.codebook.has_fine:
        model.fit_fine_codebook(model.step)
    assoc = association
    votes = model.config.mask_votes if mask_votes is None else mask_votes
    rescue = bool(model.config.association_rescue)
    rescued = None
    was_training = model.training
    model.eval()
    try:
        if inputs is None and (assoc is None or votes or rescue):
            inputs = build_inputs(model, datamanager)
        if assoc is None:
            assoc = associate_leaves(model, datamanager, fast=fast, inputs=inputs)
        if rescue:
            overlap = str(getattr(assoc, "overlap", inputs.overlap))
            assoc, rescued = rescue_cores(model.backend, replace(inputs, overlap=overlap), assoc, model.config.min_views)
        model.gaussian_mask_votes = (
            gaussian_mask_votes(model.backend, inputs, assoc, radius=int(model.config.mask_vote_radius)) if votes else None
        )
    finally:
        model.train(was_training)
    method = aggregation or model.config.aggregation
    return _aggregate(model, datamanager, assoc, method, {
        "association_seconds": float(assoc.seconds),
        "association_path": "fast" if fast else "reference",
        "association_overlap": str(getattr(assoc, "overlap", "iou")),
        "mask_votes": bool(votes),
        "association_rescue": rescued,
        "binding": _recorded_binding(model.config, method, assoc),
    }, purpose)


@torch.no_grad()
def bind_lifted_language(model, datamanager, aggregation: Optional[str] = None,
                         mask_votes: Optional[bool] = None, purpose: Optional[str] = None) -> Dict:
    """The language of a lifted run (:mod:`oig_nerfstudio.model.lifting`): every leaf's matched masks come
    from the lifting (``model.lift_matches``, one mask per view: the part's mask there), aggregated as the
    codebook path's; the per-Gaussian mask votes likewise read those matches. Returns the summary."""
    t0 = time.perf_counter()
    matches = model.lift_matches.to(model.device).long()
    assoc = AssociationResult(matches[:, 0], matches[:, 1], matches[:, 2],
                              torch.ones(matches.shape[0], device=model.device), 0.0, overlap=LIFT_OVERLAP)
    votes = model.config.mask_votes if mask_votes is None else mask_votes
    was_training = model.training
    model.eval()
    try:
        model.gaussian_mask_votes = None
        if votes:
            inputs = mask_vote_inputs(model, datamanager)
            model.gaussian_mask_votes = gaussian_mask_votes(model.backend, inputs, assoc,
                                                            radius=int(model.config.mask_vote_radius))
    finally:
        model.train(was_training)
    method = aggregation or model.config.aggregation
    info = _aggregate(model, datamanager, assoc, method, {
        "association_seconds": 0.0, "association_path": LIFT_OVERLAP, "association_overlap": LIFT_OVERLAP,
        "mask_votes": bool(votes), "association_rescue": None,
        "binding": {"aggregation": str(method), "attention_temperature": float(model.config.attention_temperature)},
    }, purpose)
    info["binding_seconds"] = time.perf_counter() - t0
    info["lift"] = dict(getattr(model, "lift_info", {}))
    return info


def _aggregate(model, datamanager, assoc: AssociationResult, method: str, extra: Dict,
               purpose: Optional[str] = None) -> Dict:
    """Aggregate the matched masks' embeddings per leaf and store the binding on the model; the summary."""
    feats = datamanager.mask_embeddings(assoc.view_index, assoc.mask_index).to(model.device).float()
    if feats.numel() and not bool(torch.isfinite(feats).all()):
        raise LanguageBindingError(
            "the matched masks' language embeddings contain NaN or infinite values: check the scene's language "
            "features (the datamanager names the file when it reads them) and recompute them"
        )
    res = aggregate_leaves(
        feats,
        assoc.leaf_index.to(model.device),
        model.codebook.num_leaves,
        method=method,
        temperature=model.config.attention_temperature,
        min_views=model.config.min_views,
    )
    if not bool(torch.isfinite(res.embeddings[res.valid]).all()):
        raise LanguageBindingError("the aggregation produced a NaN leaf embedding: refusing to store it")
    model.leaf_embeddings = res.embeddings.float()
    model.leaf_num_views = res.num_views
    model.leaf_valid = res.valid
    model.query_state = None
    model.language_info = {
        "aggregation": method,
        "num_leaves": int(model.codebook.num_leaves),
        "num_bound_leaves": int(res.valid.sum()),
        "num_matches": int(assoc.leaf_index.numel()),
        **extra,
    }
    source = "lifting" if extra.get("association_path") == LIFT_OVERLAP else f"association {assoc.seconds:.2f} s"
    what = f"{method}, {purpose}" if purpose else method
    CONSOLE.log(
        f"Language bound ({what}): {model.language_info['num_bound_leaves']} of {model.codebook.num_leaves} leaves "
        f"seen in >= {model.config.min_views} views, {assoc.leaf_index.numel()} leaf-mask matches ({source})"
    )
    warn_if_nothing_bound(model.config, int(assoc.leaf_index.numel()), int(res.valid.sum()),
                          lifted=extra.get("association_path") == LIFT_OVERLAP)
    return model.language_info


def _recorded_binding(cfg, method: str, assoc: AssociationResult) -> Dict[str, object]:
    """The :data:`REFERENCE_BINDING` settings a binding used (plain Python values, for the checkpoint)."""
    out = {}
    for key, ref in REFERENCE_BINDING.items():
        value = getattr(cfg, key, ref)
        out[key] = type(ref)(value) if isinstance(ref, (bool, int, float, str)) else value
    out["aggregation"] = str(method)
    out["association_overlap"] = str(getattr(assoc, "overlap", out["association_overlap"]))
    return out


def language_overlap(model) -> str:
    """The association overlap ("iou" or "coverage") the model's current language was bound with; a binding
    recorded before the option existed used the IoU."""
    return str(getattr(model, "language_info", {}).get("association_overlap", "iou"))


def warn_if_nothing_bound(cfg, num_matches: int, num_bound: int, lifted: bool = False) -> None:
    """A warning, saying what to change, when no leaf got a language embedding (queries then find nothing)."""
    if num_matches == 0 and lifted:
        warnings.warn(
            f"the lifting linked no mask across views (no part seen in >= lift_min_views={cfg.lift_min_views} views), "
            "so no leaf has language and text queries will find nothing: check that the masks cover the objects "
            "(the mask source and level), or lower --pipeline.model.lift-link-share",
            RuntimeWarning,
            stacklevel=3,
        )
    elif num_matches == 0:
        warnings.warn(
            f"no leaf matched any mask in any training view (score IoU x (1 - L1 feature distance) under "
            f"association_threshold={cfg.association_threshold}), so no leaf has language and text queries will "
            "find nothing. The instance features are probably under-trained: a shortened schedule needs a larger "
            "instance-feature learning rate (--optimizers.ins-feat.optimizer.lr 0.02, as oig-demo uses) or a "
            "longer instance stage (--pipeline.model.instance-end-step)",
            RuntimeWarning,
            stacklevel=3,
        )
    elif num_bound == 0:
        warnings.warn(
            f"{num_matches} leaf-mask matches, but no leaf was matched in >= min_views={cfg.min_views} views, so no "
            "leaf has language and text queries will find nothing: lower --pipeline.model.min-views for a scene "
            "with few views",
            RuntimeWarning,
            stacklevel=3,
        )
