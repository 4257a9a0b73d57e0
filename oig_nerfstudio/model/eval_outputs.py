"""What the model renders outside training (viewer, ns-eval, renders): extra channels and their display.

Outputs, each an [H, W, k] image that nerfstudio's viewer lists in its output dropdown:

- ``rgb``, ``depth``, ``accumulation``: as splatfacto;
- ``instance_features``: the 6-D instance features projected to colour (a fixed PCA of the
  per-Gaussian features);
- ``coarse_clusters`` / ``fine_clusters``: each Gaussian coloured by its root / leaf cluster
  (once the codebook exists);
- ``relevancy``, ``selection_overlay``, ``selection``: the active text query's per-Gaussian
  relevancy, the selected object over the RGB render, and the selected object rendered alone
  (see :mod:`oig_nerfstudio.query`).
"""

from __future__ import annotations

from typing import Dict

import torch
from torch import Tensor

from oig_nerfstudio.query.field import relevancy_colormap


def cluster_palette(n: int, device, seed: int = 7) -> Tensor:
    """Distinct, deterministic colours for n clusters. [n, 3]"""
    g = torch.Generator().manual_seed(seed)
    hue = torch.rand(n, generator=g)
    sat = 0.55 + 0.45 * torch.rand(n, generator=g)
    val = 0.65 + 0.35 * torch.rand(n, generator=g)
    k = (torch.tensor([5.0, 3.0, 1.0])[None] + hue[:, None] * 6.0) % 6.0
    rgb = val[:, None] - val[:, None] * sat[:, None] * torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)
    return rgb.to(device)


def feature_projection(features: Tensor) -> Tensor:
    """A PCA projection of [N, C] features to 3 channels in [0, 1], fixed for these features. [N, 3]"""
    x = features - features.mean(0, keepdim=True)
    if x.shape[0] < 3:
        return torch.full((x.shape[0], 3), 0.5, device=x.device)
    # exact PCA from the C x C covariance (deterministic, unlike torch.pca_lowrank), signs fixed
    _, vecs = torch.linalg.eigh(x.T @ x)
    v = vecs.flip(-1)[:, :3]
    v = v * torch.sign(v[v.abs().argmax(0), torch.arange(v.shape[1])])
    y = x @ v
    lo, hi = y.quantile(0.01, dim=0), y.quantile(0.99, dim=0)
    y = (y - lo) / (hi - lo).clamp_min(1e-6)
    if y.shape[1] < 3:
        y = torch.cat([y, torch.full((y.shape[0], 3 - y.shape[1]), 0.5, device=y.device)], 1)
    return y.clamp(0, 1)


def _cached_projection(model) -> Tensor:
    """:func:`feature_projection` of the model's instance features, recomputed only when they change
    (the viewer asks for it every frame; in ns-viewer the features never change)."""
    param = model.gauss_params["ins_feat"]
    key = (param.data_ptr(), param._version, tuple(param.shape), str(param.device))
    cache = model.__dict__.get("_feature_projection_cache")
    if cache is None or cache[0] != key:
        cache = (key, feature_projection(model.rendered_instance_features()))
        model.__dict__["_feature_projection_cache"] = cache
    return cache[1]


def eval_channels(model) -> Dict[str, Tensor]:
    """Per-Gaussian channels rendered in the same pass as RGB for eval/viewer outputs."""
    channels: Dict[str, Tensor] = {}
    with torch.no_grad():
        channels["instance_features"] = _cached_projection(model)
        book = model.codebook
        if book is not None:
            coarse = book.coarse_ids.to(model.device)
            channels["coarse_clusters"] = cluster_palette(book.num_roots, model.device)[coarse]
            if book.has_fine:
                leaf = book.leaf_ids.to(model.device)
                channels["fine_clusters"] = cluster_palette(book.num_leaves, model.device, seed=11)[leaf]
        q = getattr(model, "query_state", None)
        if q is not None and q.relevancy is not None:
            channels["relevancy"] = q.relevancy.to(model.device)[:, None]
            channels["_selected"] = q.selected.to(model.device).float()[:, None]
    return channels


def finish_eval_outputs(model, camera, out: Dict[str, Tensor]) -> None:
    """Turn rendered channels into display images, and render the selection alone if a query is active."""
    q = getattr(model, "query_state", None)
    if "relevancy" in out:
        acc = out["accumulation"].clamp_min(1e-6)
        rel = (out.pop("relevancy") / acc).clamp(0, 1)
        out["relevancy"] = relevancy_colormap(rel[..., 0])
        sel = (out.pop("_selected") / acc)[..., 0] > 0.5
        overlay = out["rgb"].clone()
        red = torch.tensor([1.0, 0.15, 0.1], device=overlay.device)
        overlay[sel] = 0.45 * overlay[sel] + 0.55 * red
        out["selection_overlay"] = overlay
        if q is not None and bool(q.selected.any()):
            alone = model.render(camera, rgb=True, subset=q.selected.to(model.device),
                                 background=torch.ones(3, device=model.device))
            out["selection"] = alone["rgb"]
            out["selection_alpha"] = alone["accumulation"]
    for key in ("instance_features", "coarse_clusters", "fine_clusters"):
        if key in out:
            out[key] = out[key].clamp(0, 1)
