"""Ground truth of synthetic scenes (``oig-synthetic``) brought to a trained model's Gaussians.

Only for synthetic scenes, whose per-point instance labels are known: each Gaussian takes the label
of the nearest seed point (in the dataparser's frame), which is exact when densification is off
(Gaussian i is point i) and a close proxy otherwise. Numbers computed here describe synthetic
data; they are not results on real scenes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch
from torch import Tensor

from oig_nerfstudio.data.datamanager import resize_label_map
from oig_nerfstudio.data.dataparser import read_ply_points
from oig_nerfstudio.data.gt_masks import MASK_BACKGROUND, read_gt_masks


@dataclass
class ClusterQuality:
    """Purity: share of each cluster's Gaussians from its majority instance (pooled over clusters).
    Coverage: share of each instance's Gaussians in its largest cluster (mean over instances)."""

    num_clusters: int
    purity: float
    coverage: float
    per_instance_coverage: Dict[int, float]


def gaussian_labels(means: Tensor, data_dir: Path, transform: Tensor, scale: float, chunk: int = 4096) -> Tensor:
    """Instance label of every Gaussian: the label of its nearest seed point. [N] int64

    Labels are the scene's instance ids (0 floor, 1..K objects, K + 1 wall in a scene with walls,
    whose seed points cover the walls too), so wall Gaussians get the wall's id.

    Args:
        means: Gaussian centres in the dataparser frame. [N, 3]
        data_dir: the synthetic scene (points3D.ply, points3D_labels.npy).
        transform, scale: the dataparser transform [3, 4] and scale.
    """
    xyz, _ = read_ply_points(Path(data_dir) / "points3D.ply")
    labels = torch.from_numpy(np.load(Path(data_dir) / "points3D_labels.npy")).long()
    pts = torch.from_numpy(xyz)
    pts = (torch.cat([pts, torch.ones_like(pts[:, :1])], 1) @ transform[:3, :4].T.float()) * float(scale)
    pts = pts.to(means.device)
    nearest = torch.cat([torch.cdist(means[i : i + chunk].float(), pts).argmin(1) for i in range(0, means.shape[0], chunk)])
    return labels.to(means.device)[nearest]


def pipeline_gaussian_labels(pipeline, data_dir: Path) -> Tensor:
    """:func:`gaussian_labels` of a trained pipeline's Gaussians, in its dataparser frame. [N] int64"""
    outs = pipeline.datamanager.train_dataparser_outputs
    return gaussian_labels(pipeline.model.means.detach(), data_dir, outs.dataparser_transform, outs.dataparser_scale)


def cluster_quality(cluster_ids: Tensor, labels: Tensor) -> ClusterQuality:
    """Purity and coverage of a clustering against instance labels (see :class:`ClusterQuality`)."""
    cluster_ids, labels = cluster_ids.long().cpu(), labels.long().cpu()
    L, K = int(cluster_ids.max()) + 1, int(labels.max()) + 1
    conf = torch.zeros(L, K)
    conf.index_put_((cluster_ids, labels), torch.ones(cluster_ids.shape[0]), accumulate=True)
    size = conf.sum(1)
    used = size > 0
    purity = float(conf.max(1).values[used].sum() / size[used].sum())
    inst = conf.sum(0)
    present = torch.nonzero(inst > 0).squeeze(1)
    cov = {int(k): float(conf[:, k].max() / inst[k]) for k in present}
    return ClusterQuality(int(used.sum()), purity, float(np.mean(list(cov.values()))), cov)


def selection_majority(labels: Tensor, selected: Tensor) -> tuple:
    """(majority instance, its share) among the selected Gaussians; (-1, 0.0) for an empty selection.

    Args:
        labels: instance label of every Gaussian (:func:`gaussian_labels`). [N]
        selected: the query's selection. [N] bool
    """
    got = labels[selected.to(labels.device)]
    if got.numel() == 0:
        return -1, 0.0
    counts = torch.bincount(got)
    best = int(counts.argmax())
    return best, float(counts[best]) / got.numel()


SURFACE_SHAPES = ("plane", "walls")
"""instances.json shapes of the room's surfaces (the floor, the walls): instances, but not objects."""


def instance_names(data_dir: Path) -> Dict[int, str]:
    """Instance id -> query text of a synthetic scene (instances.json), the floor and the walls included."""
    return {int(i["id"]): str(i["name"]) for i in json.loads((Path(data_dir) / "instances.json").read_text())}


def object_names(data_dir: Path) -> Dict[int, str]:
    """Instance id -> query text of the objects only: every instance but the room's surfaces (the floor, the
    walls, any instance whose shape is in :data:`SURFACE_SHAPES`), which have no LeRF-OVS label either."""
    return {int(i["id"]): str(i["name"]) for i in json.loads((Path(data_dir) / "instances.json").read_text())
            if i.get("shape") not in SURFACE_SHAPES}


def mask_instances(data_dir: Path, image_names: List[str], mask_maps: List[Tensor]) -> List[Tensor]:
    """For every view, the GT instance of each mask id (its majority instance). List of [M_v] int64."""
    gt = read_gt_masks(Path(data_dir) / "gt_masks.npz")

    out = []
    for name, m in zip(image_names, mask_maps):
        g = torch.from_numpy(gt[Path(name).stem].astype(np.int64))
        g[g == MASK_BACKGROUND] = -1
        m = m.long()
        if g.shape != m.shape:
            g = resize_label_map(g, tuple(m.shape)).long()
        M = int(m.max()) + 1 if m.numel() and int(m.max()) >= 0 else 0
        res = torch.full((M,), -1, dtype=torch.long)
        ok = (m >= 0) & (g >= 0)
        if M and bool(ok.any()):
            K = int(g.max()) + 1
            conf = torch.bincount(m[ok] * K + g[ok], minlength=M * K).reshape(M, K)
            has = conf.sum(1) > 0
            res[has] = conf.argmax(1)[has]
        out.append(res)
    return out
