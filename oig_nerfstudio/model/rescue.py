"""The core rescue (beyond the reference; ``association_rescue``, docs/method.md).

A leaf that holds an object and a larger patch of floor Gaussians that took the object's features scores
under the association threshold in every view, and the object gets no language. :func:`rescue_cores`
associates such a leaf again by its core: its Gaussians inside its best masks
(:func:`~oig_nerfstudio.model.mask_votes.gaussian_mask_votes`), the rest set apart.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Dict, Tuple

import torch
from torch import Tensor

from oig_nerfstudio.model.association import (
    AssociationInputs,
    AssociationResult,
    associate_fast,
    leaf_outcomes,
    sort_by_leaf_view,
)
from oig_nerfstudio.model.mask_votes import gaussian_mask_votes

RESCUE_SHARE = 0.5
"""A below-threshold leaf's core: its Gaussians inside its best masks in at least this share of the views
that see them (:func:`rescue_cores`)."""


def _gaussian_subset(inputs: AssociationInputs, keep: Tensor, leaf_ids: Tensor, **changes) -> AssociationInputs:
    """The inputs restricted to the Gaussians ``keep`` [N] bool, with ``leaf_ids`` [N] (then restricted)."""
    return replace(inputs, means=inputs.means[keep], quats=inputs.quats[keep], scales=inputs.scales[keep],
                   opacities=inputs.opacities[keep], leaf_ids=leaf_ids[keep], leaf_features=inputs.leaf_features[keep],
                   **changes)


@torch.no_grad()
def rescue_cores(backend: str, inputs: AssociationInputs, res: AssociationResult, min_views: int,
                 share: float = RESCUE_SHARE) -> Tuple[AssociationResult, Dict[str, int]]:
    """Give a leaf that scores under the threshold in every view its core's matches.

    A leaf that holds an object and a larger patch of floor Gaussians that took the object's features in
    training renders as a silhouette far larger than the object's mask, with a diluted mean feature, and
    scores under the threshold against that mask in every view: the object gets no language at all. For
    every leaf whose outcome is ``below_threshold`` (:func:`leaf_outcomes`):

    1. its best mask in each view where it is rendered, without the threshold (a positive score);
    2. its core: its Gaussians whose centres lie in those masks in at least ``share`` of at least two views
       that see them (:func:`gaussian_mask_votes` against those masks, so hidden centres do not vote);
    3. the rest of the leaf set apart, the cores associated again with the threshold;
    4. a core's matches become its leaf's, added to ``res``.

    A rescued leaf still selects all its Gaussians; its mask votes (against the core's masks) let the
    mask-consistent selection leave the rest out. Returns the association with the added matches (sorted,
    ``pair_*`` as in ``res``) and counts: the leaves tried, and those given matches.
    """
    if inputs.overlap == "visible_coverage":
        raise ValueError("the core rescue works with the iou and coverage overlaps, not visible_coverage (its scene "
                         "depth would be the subset's): turn off association_rescue or change association_overlap")
    dev = inputs.means.device
    L = int(inputs.num_leaves)
    sizes = torch.bincount(inputs.leaf_ids.to(dev), minlength=L)[:L]
    tried = [i for i, o in enumerate(leaf_outcomes(res, sizes, min_views)) if o == "below_threshold"]
    info = {"leaves_tried": len(tried), "leaves_rescued": 0}
    if not tried:
        return res, info
    ids = torch.tensor(tried, device=dev)
    mine = torch.isin(inputs.leaf_ids, ids)
    best = associate_fast(backend, _gaussian_subset(inputs, mine, inputs.leaf_ids, score_threshold=0.0),
                          progress=False)
    votes = gaussian_mask_votes(backend, inputs, best, progress=False)
    seen, inside = votes[:, 0], votes[:, 1]
    core = mine & (seen >= 2) & (inside.float() >= share * seen.float())
    split = inputs.leaf_ids.clone()
    rest = mine & ~core
    split[rest] = L + torch.searchsorted(ids, inputs.leaf_ids[rest])  # each leaf's rest: a leaf of its own
    again = associate_fast(backend, _gaussian_subset(inputs, mine, split, num_leaves=L + len(tried)),
                           progress=False)
    take = again.leaf_index < L
    info["leaves_rescued"] = int(torch.unique(again.leaf_index[take]).numel())
    merged = replace(
        res,
        leaf_index=torch.cat([res.leaf_index, again.leaf_index[take].to(res.leaf_index.device)]),
        view_index=torch.cat([res.view_index, again.view_index[take].to(res.view_index.device)]),
        mask_index=torch.cat([res.mask_index, again.mask_index[take].to(res.mask_index.device)]),
        score=torch.cat([res.score, again.score[take].to(res.score.device)]),
    )
    return sort_by_leaf_view(merged), info
