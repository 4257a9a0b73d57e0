"""The training-free lifting path (``--pipeline.model.mode lift``, ``ns-train openinsgaussian-lift``).

Beyond the reference (docs/method.md "Lifting"; docs/fidelity.md). From trained Gaussians (the RGB stage,
a splatfacto checkpoint or a 3DGS PLY), with no gradient step after the RGB stage:

1. mask lifting: every Gaussian's blending weight inside every mask of every training view, and its votes
   (:mod:`oig_nerfstudio.model.lift_weights`);
2. instances: masks that hold the same Gaussians across views become parts, parts inside one another's
   masks objects, every Gaussian goes to the part its centre votes for most
   (:mod:`oig_nerfstudio.model.lift_grouping`);
3. the two-level hierarchy as a :class:`~oig_nerfstudio.model.codebook.TwoLevelCodebook` (objects = roots,
   parts = leaves; the Gaussians no part claims form one more root with one leaf that gets no language),
   so that queries, the viewer, ``oig-export`` and ``ns-eval`` read a lifted run as a codebook run
   (:func:`lifted_codebook`); every Gaussian's instance feature becomes its leaf's code, a point near its
   root's code, so that the reference query rule's neighbour leaves (centres closer than 0.9) are the
   other parts of the same object;
4. the language binding aggregates, for every leaf, its matched masks (one per view: the part's mask
   there) by attention (:func:`oig_nerfstudio.model.language.bind_language`, which reads
   ``model.lift_matches``).

:func:`lift_instances` runs steps 1-3 on a model and its datamanager.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Dict, Tuple

import torch
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.association import AssociationInputs, downscale_mask_map
from oig_nerfstudio.model.codebook import TwoLevelCodebook
from oig_nerfstudio.model.kmeans import KMeansResult, SegmentedKMeansResult
from oig_nerfstudio.model.lift_grouping import LiftGroups, group_masks
from oig_nerfstudio.model.lift_weights import lift_votes

ROOT_CODE_SCALE = 3.0
"""Root codes are this times a standard normal vector: two roots' codes lie ~10 apart in 6-D, never within 0.9."""
PART_CODE_RADIUS = 0.3
"""A leaf's code lies this far from its root's: the parts of one object are within 0.6 of each other."""


class LiftingError(RuntimeError):
    """The lifting cannot run (no masks); the message says what to do."""


@torch.no_grad()
def build_lift_inputs(model, datamanager, downscale: int = 1) -> AssociationInputs:
    """The Gaussians, the training cameras and their mask maps at 1/``downscale`` of the training resolution,
    in the association's container (its leaf fields unused: one leaf, zero features)."""
    maps_full = datamanager.train_mask_maps
    if not maps_full:
        raise LiftingError("lifting needs masks: train with a mask source (--pipeline.datamanager.mask-source sam, "
                           "langsplat or gt), not 'none'")
    device = model.device
    d = max(1, int(downscale))
    cams = datamanager.train_dataset.cameras.to(device)
    cams = type(cams)(camera_to_worlds=cams.camera_to_worlds, fx=cams.fx / d, fy=cams.fy / d, cx=cams.cx / d,
                      cy=cams.cy / d, width=cams.width // d, height=cams.height // d, camera_type=cams.camera_type)
    sizes = torch.stack([cams.width[:, 0], cams.height[:, 0]], -1).long()
    V = sizes.shape[0]
    W, H = int(sizes[:, 0].max()), int(sizes[:, 1].max())
    mask_maps = torch.full((V, H, W), -1, dtype=torch.long, device=device)
    for v in range(V):
        m = downscale_mask_map(maps_full[v].to(device), d, int(sizes[v, 1]), int(sizes[v, 0]))
        mask_maps[v, : m.shape[0], : m.shape[1]] = m
    M = max(1, int(mask_maps.max()) + 1)
    areas = torch.stack([torch.bincount(mask_maps[v][mask_maps[v] >= 0], minlength=M)[:M] for v in range(V)])
    p = model.gauss_params
    N = p["means"].shape[0]
    cfg = model.config
    return AssociationInputs(
        means=p["means"].detach(), quats=p["quats"].detach(), scales=torch.exp(p["scales"].detach()),
        opacities=torch.sigmoid(p["opacities"].detach()).squeeze(-1),
        leaf_ids=torch.zeros(N, dtype=torch.long, device=device), leaf_features=torch.zeros(N, 1, device=device),
        viewmats=rendering.get_viewmat(cams.camera_to_worlds), Ks=cams.get_intrinsics_matrices().to(device),
        sizes=sizes, mask_maps=mask_maps, mask_areas=areas, mask_features=torch.zeros(V, M, 1, device=device),
        num_leaves=1, silhouette_threshold=float(cfg.silhouette_threshold),
        score_threshold=float(cfg.association_threshold), rasterize_mode=cfg.rasterize_mode,
        visibility_tolerance=float(cfg.association_visibility_tolerance),
    )


def lifted_codebook(groups: LiftGroups, positions: Tensor, feature_dim: int, pos_weight: float,
                    seed: int = 0) -> Tuple[TwoLevelCodebook, Tensor, Tensor]:
    """The lifting's hierarchy as a codebook: objects are the roots, their parts the leaves (slots in part
    order), and one more root with one leaf for the unassigned Gaussians, if any.

    Args:
        groups: from :func:`~oig_nerfstudio.model.lift_grouping.group_masks`.
        positions: the Gaussian centres in the coarse codebook's units (the root centres' position part). [N, 3]
        feature_dim: C, the instance-feature dimension.
        pos_weight: the position weight recorded with the roots.
        seed: seed of the root and leaf codes.

    Returns:
        the codebook, every Gaussian's instance feature (its leaf's code) [N, C] and the codebook leaf of every
        part [P] (the unassigned leaf, if any, is the last one and no part's).
    """
    device = positions.device
    P = groups.num_parts
    obj = groups.object_of_part.to(device)
    O = groups.num_objects
    part = groups.part_of_gaussian.to(device)
    unassigned = part < 0
    extra = int(bool(unassigned.any()))
    roots = O + extra
    if roots == 0:
        raise LiftingError("no Gaussians to lift")
    # slot of every part inside its object, in part order
    slot = torch.zeros(P, dtype=torch.long, device=device)
    for o in range(O):
        members = torch.nonzero(obj == o).flatten()
        slot[members] = torch.arange(members.numel(), device=device)
    k2 = max(1, int(slot.max()) + 1 if P else 1)
    gen = torch.Generator().manual_seed(int(seed))
    root_code = torch.zeros(roots, feature_dim)
    root_code[:O] = ROOT_CODE_SCALE * torch.randn(O, feature_dim, generator=gen)
    offset = torch.nn.functional.normalize(torch.randn(P, feature_dim, generator=gen), dim=-1) * PART_CODE_RADIUS
    fine_centers = torch.zeros(roots, k2, feature_dim)
    fine_valid = torch.zeros(roots, k2, dtype=torch.bool)
    fine_centers[obj.cpu(), slot.cpu()] = root_code[obj.cpu()] + offset
    fine_valid[obj.cpu(), slot.cpu()] = True
    if extra:
        fine_valid[O, 0] = True  # the unassigned leaf, code 0
    coarse_ids = torch.where(unassigned, torch.full_like(part, O), obj[part.clamp_min(0)])
    fine_ids = torch.where(unassigned, torch.zeros_like(part), slot[part.clamp_min(0)])
    counts = torch.bincount(coarse_ids, minlength=roots).clamp_min(1).float()
    mean_xyz = torch.zeros(roots, 3, device=device).index_add_(0, coarse_ids, positions.float()) / counts[:, None]
    coarse_centers = torch.cat([root_code.to(device), pos_weight * mean_xyz], 1)
    book = TwoLevelCodebook.from_coarse(KMeansResult(coarse_centers, coarse_ids, torch.zeros(())), feature_dim,
                                        pos_weight, feature_space="raw")
    book = book.with_fine(SegmentedKMeansResult(fine_centers.to(device), fine_ids, fine_valid.to(device)))
    codes = book.leaf_features().clone()
    # the codebook numbers leaves in (root, slot) order: find each part's
    k = book.fine_centers.shape[1]
    leaf_of_slot = torch.full((roots * k,), -1, dtype=torch.long, device=device)
    leaf_of_slot[book.leaf_to_coarse * k + book.leaf_to_fine] = torch.arange(book.num_leaves, device=device)
    leaf_of_part = leaf_of_slot[obj * k + slot] if P else torch.zeros(0, dtype=torch.long, device=device)
    return book, codes, leaf_of_part


@torch.no_grad()
def lift_instances(model, datamanager, reference: bool = False) -> Dict:
    """Lift the training masks onto the model's Gaussians and set its codebook, instance features and
    ``lift_matches`` (module docstring, steps 1-3). Returns a summary (also ``model.lift_info``).

    ``reference=True`` computes the grouping with every step's slow reference (the votes still come from
    the fast weights; tests only)."""
    cfg = model.config
    t0 = time.perf_counter()
    was_training = model.training
    model.eval()
    try:
        inputs = build_lift_inputs(model, datamanager, cfg.lift_downscale)
        votes = lift_votes(model.backend, inputs, cfg.lift_min_weight, cfg.lift_member_share,
                           max_elements=int(cfg.lift_batch_elements))
        groups = group_masks(votes, cfg.lift_link_share, cfg.lift_object_containment, cfg.lift_object_min_share,
                             cfg.lift_min_views, cfg.lift_assign_share, reference=reference,
                             max_elements=int(cfg.lift_batch_elements))
        book, codes, leaf_of_part = lifted_codebook(groups, model.source_positions(), cfg.instance_feature_dim,
                                                    cfg.position_weight, seed=cfg.codebook_seed)
    finally:
        model.train(was_training)
    rendering.maybe_cuda_sync(model.device)
    model.codebook = book
    model.gauss_params["ins_feat"].data = codes.to(model.gauss_params["ins_feat"])
    m = groups.matches
    model.lift_matches = torch.stack([leaf_of_part[m[:, 0]], m[:, 1], m[:, 2]], 1) if m.numel() else m
    model.leaf_embeddings = model.leaf_valid = model.leaf_num_views = model.gaussian_mask_votes = None
    model.query_state = None
    unassigned = int((groups.part_of_gaussian < 0).sum())
    info = {
        "lift_seconds": time.perf_counter() - t0,
        "lift_weights_seconds": float(votes.seconds),
        "lift_grouping_seconds": float(groups.seconds),
        "num_masks": votes.num_masks,
        "num_votes": int(votes.gaussian.numel()),
        "num_links": groups.num_links,
        "num_object_links": groups.num_object_links,
        "num_parts": groups.num_parts,
        "num_objects": groups.num_objects,
        "num_unassigned": unassigned,
        "num_matches": int(m.shape[0]),
        "grouping_path": "reference" if reference else "fast",
    }
    model.lift_info = info
    CONSOLE.log(
        f"Lifted {votes.num_masks} masks onto {model.num_points} Gaussians: {groups.num_parts} parts in "
        f"{groups.num_objects} objects, {unassigned} Gaussians unassigned, in {info['lift_seconds']:.2f} s"
    )
    return info


def mask_vote_inputs(model, datamanager) -> AssociationInputs:
    """The association container of the lifted model's leaves, for the per-Gaussian mask votes
    (:func:`oig_nerfstudio.model.mask_votes.gaussian_mask_votes`) at binding."""
    inputs = build_lift_inputs(model, datamanager, model.config.lift_downscale)
    book = model.codebook
    return dataclasses.replace(inputs, leaf_ids=book.leaf_ids.to(model.device), num_leaves=int(book.num_leaves))
