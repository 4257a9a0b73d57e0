"""Stage 2: the two-level codebook that discretises the instance features (docs/method.md, "Codebook").

The paper's appendix "Two-Level Codebook Feature Discretization", as the official code does it
(``scene/kmeans_quantize.py`` ``Quantize_kMeans`` and ``train.py``, docs/fidelity.md rows 6.x):

- the features clustered are the raw per-Gaussian instance features ``f`` (not normalised; the
  render shows ``(normalize(f) + 1) / 2``);
- coarse level: k-means over ``[f, pos_weight * xyz]`` (6 + 3 dimensions), ``xyz`` in the source
  (COLMAP) units (:func:`to_source_frame` undoes nerfstudio's dataparser), ``k1 = 64`` roots,
  started from random Gaussians, 5 Lloyd iterations, an empty cluster's centre becomes the origin
  (:func:`fit_coarse`);
- fine level: inside each root, k-means over ``f`` alone, at most ``k2 = 10`` leaves per root, one
  root at a time (:func:`init_fine_random` for the start, :func:`fit_fine_root` for one root;
  :func:`fit_fine` fits every root at once);
- the quantised features replace ``f`` through a straight-through estimator (:func:`quantize`);
  the loss compares the render of the quantised features with a pseudo ground truth, each SAM
  mask filled with its mean feature in a render of the continuous features, high-variance masks
  and unmasked pixels 0 (:func:`pseudo_gt_table`, :func:`pseudo_gt_from_table`), summed over the
  channels and averaged over the pixels where the render's alpha exceeds 0.7
  (:func:`masked_pixel_loss`: L1 at the coarse level, L2 at the fine level).

:class:`TwoLevelCodebook` holds the result (roots, leaves, per-Gaussian ids) and round-trips
through ``state_dict()`` / ``from_state_dict()`` so the model can keep it in a checkpoint.

Example::

    book = fit_two_level_codebook(raw_feat, xyz_source, k1=64, k2=10, pos_weight=0.5)
    feat_q = quantize(raw_feat, book.leaf_features())   # fine stage: [N, 6], straight-through
    table = pseudo_gt_table(continuous_render, mask_map, num_masks)
    pseudo, _ = pseudo_gt_from_table(table, mask_map)
    loss = masked_pixel_loss(render_of_feat_q, pseudo, alpha > 0.7, "l1")
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Dict, Literal, Optional, Tuple, Union

import torch
from torch import Tensor

from oig_nerfstudio.model.instance_features import half_normalized_reference
from oig_nerfstudio.model.instance_losses import mask_stats
from oig_nerfstudio.model.mask_statistics import MASK_VARIANCE, keep_masks, mask_feature_statistics
from oig_nerfstudio.model.kmeans import (
    EmptyRule,
    InitMethod,
    KMeansResult,
    SegmentedKMeansResult,
    kmeans,
    segmented_kmeans,
)

FeatureSpace = Literal["raw", "rendered"]
"""Which per-Gaussian features a codebook clusters: the raw ``f`` (official code) or ``(normalize(f) + 1) / 2``."""
_SPACE_CODES = {"raw": 0, "rendered": 1}

_COARSE_KEYS = ("coarse_centers", "coarse_ids")
_FINE_KEYS = ("fine_centers", "fine_ids", "fine_valid", "leaf_ids", "leaf_centers", "leaf_to_coarse", "leaf_to_fine")


@dataclass
class TwoLevelCodebook:
    """The coarse (root) and fine (leaf) codebooks and every Gaussian's place in them.

    The fine fields are ``None`` until :meth:`with_fine` adds the fine level (during the coarse
    stage only the roots exist). Leaves are the non-empty (root, fine slot) pairs, numbered
    ``0..L-1`` in (root, slot) order.
    """

    coarse_centers: Tensor
    """Root centres in the joint space ``[f, pos_weight * xyz]``. [k1, C + 3]"""
    coarse_ids: Tensor
    """Root of every Gaussian. [N] int64"""
    feature_dim: int
    """C, the instance-feature dimension (6)."""
    pos_weight: float = 1.0
    """The weight the coordinates were multiplied by in the coarse clustering."""
    feature_space: str = "raw"
    """The features' space: "raw" (the instance features as stored) or "rendered" ((normalize(f) + 1) / 2)."""
    fine_centers: Optional[Tensor] = None
    """Fine centres of every root; invalid slots are 0. [k1, k2, C]"""
    fine_ids: Optional[Tensor] = None
    """Local fine slot (0..k2-1) of every Gaussian inside its root. [N] int64"""
    fine_valid: Optional[Tensor] = None
    """Which fine slots of each root hold a centre. [k1, k2] bool"""
    leaf_ids: Optional[Tensor] = None
    """Compact global leaf of every Gaussian. [N] int64 in 0..L-1"""
    leaf_centers: Optional[Tensor] = None
    """Centre of every leaf (its fine centre). [L, C]"""
    leaf_to_coarse: Optional[Tensor] = None
    """Root of every leaf. [L] int64"""
    leaf_to_fine: Optional[Tensor] = None
    """Fine slot of every leaf inside its root. [L] int64"""

    # ---- construction -------------------------------------------------------------------------
    @classmethod
    def from_coarse(cls, coarse: KMeansResult, feature_dim: int, pos_weight: float = 1.0,
                    feature_space: FeatureSpace = "raw") -> "TwoLevelCodebook":
        """A codebook with the coarse level only, from :func:`fit_coarse`'s result."""
        if coarse.centers.dim() != 2 or coarse.centers.shape[1] != feature_dim + 3:
            raise ValueError(
                f"coarse centres must be [k1, C + 3] = [k1, {feature_dim + 3}], got {tuple(coarse.centers.shape)}"
            )
        if feature_space not in _SPACE_CODES:
            raise ValueError(f"feature_space must be 'raw' or 'rendered', got {feature_space!r}")
        return cls(coarse.centers, coarse.labels.long(), int(feature_dim), float(pos_weight), feature_space)

    def with_fine(self, fine: SegmentedKMeansResult) -> "TwoLevelCodebook":
        """This codebook with the fine level of :func:`fit_fine` (run on the same roots) added."""
        centers, fine_ids, valid = fine.centers, fine.labels.long(), fine.valid
        if centers.dim() != 3 or centers.shape[0] != self.num_roots or centers.shape[2] != self.feature_dim:
            raise ValueError(
                f"fine centres must be [k1, k2, C] = [{self.num_roots}, k2, {self.feature_dim}], "
                f"got {tuple(centers.shape)}"
            )
        if fine_ids.shape != self.coarse_ids.shape:
            raise ValueError(f"fine ids must be [N] = [{self.num_points}], got {tuple(fine_ids.shape)}")
        k2 = centers.shape[1]
        pair = self.coarse_ids * k2 + fine_ids  # global (root, slot) index
        used, leaf_ids = torch.unique(pair, sorted=True, return_inverse=True)
        leaf_to_coarse, leaf_to_fine = used // k2, used % k2
        return replace(
            self,
            fine_centers=centers,
            fine_ids=fine_ids,
            fine_valid=valid,
            leaf_ids=leaf_ids,
            leaf_centers=centers[leaf_to_coarse, leaf_to_fine],
            leaf_to_coarse=leaf_to_coarse,
            leaf_to_fine=leaf_to_fine,
        )

    def with_root_refit(self, root: int, centers: Tensor, local_labels: Tensor, members: Tensor) -> "TwoLevelCodebook":
        """This codebook with one root's fine level replaced (the official code's one-root reassignment).

        Args:
            root: the root refitted.
            centers: its new fine centres, slots 0..k_r-1 (the other slots become 0 and invalid). [k_r, C]
            local_labels: the slot of each member. [n_r] int64
            members: the members' Gaussian indices. [n_r] int64
        """
        if not self.has_fine:
            raise RuntimeError("with_root_refit needs a fine level: start it with with_fine(init_fine_random(...))")
        k2 = self.fine_centers.shape[1]
        k_r = centers.shape[0]
        if centers.dim() != 2 or centers.shape[1] != self.feature_dim or not 1 <= k_r <= k2:
            raise ValueError(f"centers must be [k_r, {self.feature_dim}] with 1 <= k_r <= {k2}, got {tuple(centers.shape)}")
        fine_centers = self.fine_centers.clone()
        fine_centers[root] = 0.0
        fine_centers[root, :k_r] = centers.to(fine_centers)
        fine_valid = self.fine_valid.clone()
        fine_valid[root] = torch.arange(k2, device=fine_valid.device) < k_r
        fine_ids = self.fine_ids.clone()
        fine_ids[members.to(fine_ids.device)] = local_labels.to(fine_ids)
        return self.with_fine(SegmentedKMeansResult(fine_centers, fine_ids, fine_valid))

    # ---- sizes --------------------------------------------------------------------------------
    @property
    def num_points(self) -> int:
        """N, the number of Gaussians."""
        return self.coarse_ids.shape[0]

    @property
    def num_roots(self) -> int:
        """k1, the number of coarse centres."""
        return self.coarse_centers.shape[0]

    @property
    def has_fine(self) -> bool:
        """Whether the fine level has been fitted."""
        return self.leaf_ids is not None

    @property
    def num_leaves(self) -> int:
        """L, the number of non-empty leaves (0 before the fine level)."""
        return 0 if self.leaf_centers is None else self.leaf_centers.shape[0]

    # ---- quantised features -------------------------------------------------------------------
    def coarse_features(self) -> Tensor:
        """Feature part of every Gaussian's root centre, what the coarse stage quantises to. [N, C]"""
        return self.coarse_centers[self.coarse_ids, : self.feature_dim]

    def leaf_features(self) -> Tensor:
        """Every Gaussian's leaf centre, what the fine stage quantises to. [N, C]"""
        if not self.has_fine:
            raise RuntimeError("the fine level is not fitted yet: call with_fine(fit_fine(...)) first")
        return self.leaf_centers[self.leaf_ids]

    def rendered_leaf_features(self) -> Tensor:
        """Every Gaussian's leaf centre as the renderer shows it, ``(normalize(c) + 1) / 2`` for a raw-space
        codebook (the centre itself for a rendered-space one). [N, C]"""
        c = self.leaf_features()
        return half_normalized_reference(c) if self.feature_space == "raw" else c

    # ---- persistence --------------------------------------------------------------------------
    def state_dict(self) -> Dict[str, Tensor]:
        """Tensors only (sizes vary with the scene); the fine keys appear once the fine level exists."""
        out: Dict[str, Tensor] = {
            "coarse_centers": self.coarse_centers,
            "coarse_ids": self.coarse_ids,
            "feature_dim": torch.tensor(self.feature_dim, dtype=torch.long),
            "pos_weight": torch.tensor(self.pos_weight, dtype=torch.float64),
            "feature_space": torch.tensor(_SPACE_CODES[self.feature_space], dtype=torch.long),
        }
        if self.has_fine:
            for key in _FINE_KEYS:
                out[key] = getattr(self, key)
        return out

    @classmethod
    def from_state_dict(cls, state: Dict[str, Tensor]) -> "TwoLevelCodebook":
        """Rebuild a codebook from :meth:`state_dict`'s output (e.g. read from a checkpoint)."""
        missing = [k for k in (*_COARSE_KEYS, "feature_dim", "pos_weight") if k not in state]
        if missing:
            raise KeyError(f"codebook state is missing {missing}; was it written by TwoLevelCodebook.state_dict()?")
        fine_present = [k for k in _FINE_KEYS if k in state]
        if fine_present and len(fine_present) != len(_FINE_KEYS):
            raise KeyError(
                f"codebook state has only part of the fine level: missing {sorted(set(_FINE_KEYS) - set(fine_present))}"
            )
        fine = {k: state[k] for k in fine_present}
        names = {v: k for k, v in _SPACE_CODES.items()}
        book = cls(
            coarse_centers=state["coarse_centers"],
            coarse_ids=state["coarse_ids"].long(),
            feature_dim=int(state["feature_dim"]),
            pos_weight=float(state["pos_weight"]),
            # codebooks saved before the raw space existed clustered the rendered features
            feature_space=names[int(state["feature_space"])] if "feature_space" in state else "rendered",
            **fine,
        )
        book._validate()
        return book

    def _validate(self) -> None:
        c, n = self.feature_dim, self.num_points
        if self.coarse_centers.dim() != 2 or self.coarse_centers.shape[1] != c + 3:
            raise ValueError(f"coarse_centers must be [k1, {c + 3}], got {tuple(self.coarse_centers.shape)}")
        if self.has_fine:
            shapes = {
                "fine_ids": (n,),
                "leaf_ids": (n,),
                "leaf_centers": (self.num_leaves, c),
                "leaf_to_coarse": (self.num_leaves,),
                "leaf_to_fine": (self.num_leaves,),
            }
            for key, shape in shapes.items():
                if tuple(getattr(self, key).shape) != shape:
                    raise ValueError(f"{key} must have shape {shape}, got {tuple(getattr(self, key).shape)}")
            if self.fine_centers.shape[0] != self.num_roots or self.fine_valid.shape != self.fine_centers.shape[:2]:
                raise ValueError("fine_centers / fine_valid do not match the number of roots")

    def to(self, device: Union[str, torch.device]) -> "TwoLevelCodebook":
        """A copy with every tensor on ``device``."""
        moved = {f.name: getattr(self, f.name) for f in fields(self)}
        moved = {k: (v.to(device) if isinstance(v, Tensor) else v) for k, v in moved.items()}
        return TwoLevelCodebook(**moved)


def to_source_frame(xyz: Tensor, transform: Optional[Tensor] = None, scale: float = 1.0) -> Tensor:
    """Gaussian centres back in the data's own frame and units: nerfstudio's dataparser undone.

    The dataparser maps x to ``x' = scale * (R x + t)`` (its ``dataparser_transform`` [3, 4] and
    ``dataparser_scale``); this returns ``x = R^T (x' / scale - t)``. The official code clusters
    the centres in the COLMAP units of the trained 3DGS scene, which this gives back (up to the
    rotation about the origin nerfstudio's COLMAP reader applies, which changes no distance).

    Args:
        xyz: centres in the dataparser frame. [N, 3]
        transform: the dataparser transform (None: the identity). [3, 4] or [4, 4]
        scale: the dataparser scale.

    Returns:
        The centres in the source frame. [N, 3]
    """
    if float(scale) <= 0:
        raise ValueError(f"the dataparser scale must be positive, got {scale}")
    x = xyz.detach().double() / float(scale)
    if transform is not None:
        T = torch.as_tensor(transform).to(device=x.device, dtype=torch.float64)[:3, :4]
        x = (x - T[:, 3]) @ T[:, :3]  # R^T (x - t), row vectors
    return x.to(xyz.dtype if xyz.is_floating_point() else torch.float32)


def coarse_points(feat: Tensor, xyz: Tensor, pos_weight: float = 1.0) -> Tensor:
    """The coarse level's points ``[f, pos_weight * xyz]``.

    Args:
        feat: instance feature of every Gaussian. [N, C]
        xyz: Gaussian centres, used as given (the model passes them in the source units, :func:`to_source_frame`). [N, 3]
        pos_weight: weight of the coordinates.

    Returns:
        The joint points, detached. [N, C + 3]
    """
    if feat.dim() != 2:
        raise ValueError(f"feat must be [N, C], got shape {tuple(feat.shape)}")
    if xyz.shape != (feat.shape[0], 3):
        raise ValueError(f"xyz must be [N, 3] = [{feat.shape[0]}, 3], got {tuple(xyz.shape)}")
    return torch.cat([feat.detach(), pos_weight * xyz.detach().to(feat.dtype)], dim=-1)


def fit_coarse(
    feat: Tensor,
    xyz: Tensor,
    k1: int = 64,
    pos_weight: float = 1.0,
    iters: int = 5,
    seed: int = 0,
    init: InitMethod = "random",
    init_centers: Optional[Tensor] = None,
    empty: EmptyRule = "zero",
) -> KMeansResult:
    """Coarse level: k-means over ``[f, pos_weight * xyz]`` (paper: k1 = 64).

    The defaults are the official code's ``cluster_assign(mode="root")``: random Gaussians as the
    first centres, 5 Lloyd iterations, an empty cluster's centre at the origin, then a final
    assignment.

    Args:
        feat: instance feature of every Gaussian (raw, for the official code's space). [N, C]
        xyz: Gaussian centres, used as given (see the module docstring). [N, 3]
        k1: number of roots (clamped to N).
        pos_weight: weight of the coordinates (release: 0.5 on LeRF, 0.1 on teatime, 1.0 on ScanNet).
        iters: Lloyd iterations (fewer when a fixed point is reached first: the same result).
        seed: seed of the initialisation.
        init: ``"random"`` (random Gaussians, the release) or ``"kmeans++"``.
        init_centers: warm start, e.g. the previous roots when re-assigning periodically. [k1, C + 3]
        empty: ``"zero"`` (release) or ``"farthest"`` (see :mod:`~oig_nerfstudio.model.kmeans`).

    Returns:
        :class:`KMeansResult` with centres in the joint space [k1, C + 3] and roots [N].

    Example::

        coarse = fit_coarse(feat, xyz, k1=64, pos_weight=0.5)
        book = TwoLevelCodebook.from_coarse(coarse, feature_dim=feat.shape[1], pos_weight=0.5)
    """
    points = coarse_points(feat, xyz, pos_weight)
    return kmeans(points, k1, iters=iters, seed=seed, init=init, init_centers=init_centers, empty=empty)


def fit_fine(
    feat: Tensor,
    coarse_ids: Tensor,
    k2_per_root: Union[int, Tensor] = 10,
    k2: Optional[int] = None,
    num_roots: Optional[int] = None,
    iters: int = 5,
    seed: int = 0,
    init: InitMethod = "random",
    init_centers: Optional[Tensor] = None,
    empty: EmptyRule = "zero",
) -> SegmentedKMeansResult:
    """Fine level: k-means over ``f`` alone inside every root, all roots at once (paper: k2 = 10).

    The official code fits one root at a time (:func:`init_fine_random`, :func:`fit_fine_root`);
    this fits them all in one call (the package's earlier schedule, and the fallback when training
    ends before the fine stage).

    Each root r gets ``min(k2_per_root[r], k2, members of r)`` leaves, at least 1 (a root
    without members gets none).

    Args:
        feat: instance feature of every Gaussian. [N, C]
        coarse_ids: root of every Gaussian, in ``[0, k1)``. [N] int64
        k2_per_root: leaves wanted per root: one int for all, or one per root (e.g. from
            :func:`adaptive_k2_per_root`). int or [k1] int64
        k2: the cap and slot count; defaults to ``k2_per_root`` (int) or its maximum (tensor).
        num_roots: k1; defaults to ``len(k2_per_root)`` (tensor) or ``coarse_ids.max() + 1``.
        iters: Lloyd iterations.
        seed: seed of the initialisation.
        init: ``"random"`` or ``"kmeans++"`` (inside each root).
        init_centers: warm start, e.g. the previous fine centres. [k1, k2, C]
        empty: ``"zero"`` or ``"farthest"``.

    Returns:
        :class:`SegmentedKMeansResult` ``(centers [k1, k2, C], labels [N] local slot,
        valid [k1, k2])``, to be passed to :meth:`TwoLevelCodebook.with_fine`.

    Example::

        fine = fit_fine(feat, book.coarse_ids, k2_per_root=10, num_roots=book.num_roots)
        book = book.with_fine(fine)
    """
    if feat.dim() != 2:
        raise ValueError(f"feat must be [N, C], got shape {tuple(feat.shape)}")
    if coarse_ids.shape != (feat.shape[0],):
        raise ValueError(f"coarse_ids must be [N] = [{feat.shape[0]}], got {tuple(coarse_ids.shape)}")
    if coarse_ids.numel() == 0:
        raise ValueError("fit_fine needs at least one Gaussian, got N = 0")
    if isinstance(k2_per_root, Tensor):
        per_root = k2_per_root.to(device=feat.device).long()
        if per_root.dim() != 1:
            raise ValueError(f"k2_per_root must be an int or [k1], got shape {tuple(per_root.shape)}")
        if num_roots is not None and num_roots != per_root.shape[0]:
            raise ValueError(f"num_roots = {num_roots} but k2_per_root has {per_root.shape[0]} entries")
        kmax = int(per_root.max()) if k2 is None else int(k2)
    else:
        kmax = int(k2_per_root) if k2 is None else int(k2)
        if num_roots is None:
            num_roots = int(coarse_ids.max()) + 1
        per_root = torch.full((int(num_roots),), int(k2_per_root), dtype=torch.long, device=feat.device)
    if kmax < 1:
        raise ValueError(f"k2 must be >= 1, got {kmax}")
    per_root = per_root.clamp(1, kmax)  # cap at k2; segmented_kmeans caps at the members
    return segmented_kmeans(
        feat.detach(), coarse_ids, per_root, kmax, iters=iters, seed=seed, init=init, init_centers=init_centers,
        empty=empty,
    )


def init_fine_random(
    feat: Tensor,
    coarse_ids: Tensor,
    k2_per_root: Union[int, Tensor],
    k2: int,
    num_roots: int,
    seed: int = 0,
) -> SegmentedKMeansResult:
    """The fine level's start, as the official code's first fine ``cluster_assign``: slot j of root r
    holds the feature of random Gaussian ``perm[r * k2 + j]`` (any Gaussian of the scene, ``perm`` a
    random permutation of all of them; cycled when there are fewer than k1 x k2).

    The official code then leaves every Gaussian on a dummy leaf until its root's first
    reassignment; here every Gaussian starts on the nearest of its own root's first ``k2_r`` slots
    (no iteration), so every Gaussian always has a leaf.

    Args:
        feat: instance feature of every Gaussian. [N, C]
        coarse_ids: root of every Gaussian. [N] int64
        k2_per_root: slots per root (each clamped to 1..k2 and to the root's members). int or [k1]
        k2: the slot count.
        num_roots: k1.
        seed: seed of the permutation.

    Returns:
        :class:`SegmentedKMeansResult` for :meth:`TwoLevelCodebook.with_fine`.
    """
    n = feat.shape[0]
    if n == 0:
        raise ValueError("init_fine_random needs at least one Gaussian, got N = 0")
    k2, num_roots = int(k2), int(num_roots)
    gen = torch.Generator(device=feat.device)
    gen.manual_seed(int(seed))
    perm = torch.randperm(n, generator=gen, device=feat.device)
    slots = torch.arange(num_roots * k2, device=feat.device) % n
    centers = feat.detach()[perm[slots]].reshape(num_roots, k2, -1)
    return fit_fine(feat, coarse_ids, k2_per_root, k2=k2, num_roots=num_roots, iters=0, init_centers=centers)


def fit_fine_root(
    book: TwoLevelCodebook,
    feat: Tensor,
    root: int,
    iters: int = 5,
    empty: EmptyRule = "zero",
) -> TwoLevelCodebook:
    """One root's fine level reassigned, as the official code's ``cluster_assign(mode="leaf")``: k-means
    over the raw features of the root's Gaussians, warm-started from the root's current slots (its
    ``k2_r`` valid ones), ``iters`` Lloyd iterations, empty slots to the origin, a final assignment.

    Args:
        book: a codebook with a fine level (e.g. from :func:`init_fine_random`).
        feat: instance feature of every Gaussian, in the codebook's space. [N, C]
        root: the root to reassign.
        iters: Lloyd iterations (release: 5).
        empty: ``"zero"`` (release) or ``"farthest"``.

    Returns:
        The codebook with that root's centres and its members' leaves replaced (the others unchanged).
    """
    if not book.has_fine:
        raise RuntimeError("fit_fine_root needs a fine level: start it with book.with_fine(init_fine_random(...))")
    members = (book.coarse_ids.to(feat.device) == int(root)).nonzero().squeeze(1)
    k_r = int(book.fine_valid[int(root)].sum())
    if members.numel() == 0 or k_r == 0:
        return book
    init = book.fine_centers[int(root), :k_r].to(feat)
    res = kmeans(feat.detach()[members], k_r, iters=iters, init_centers=init, empty=empty)
    return book.with_root_refit(int(root), res.centers, res.labels, members)


def fit_two_level_codebook(
    feat: Tensor,
    xyz: Tensor,
    k1: int = 64,
    k2: int = 10,
    pos_weight: float = 1.0,
    k2_per_root: Optional[Tensor] = None,
    iters: int = 5,
    seed: int = 0,
    init: InitMethod = "random",
    empty: EmptyRule = "zero",
    feature_space: FeatureSpace = "raw",
) -> TwoLevelCodebook:
    """Both levels in one call: :func:`fit_coarse` then :func:`fit_fine`.

    Args:
        feat: instance feature of every Gaussian. [N, C]
        xyz: Gaussian centres, used as given. [N, 3]
        k1: number of roots.
        k2: leaves per root (the cap when ``k2_per_root`` is given).
        pos_weight: weight of the coordinates at the coarse level.
        k2_per_root: adaptive leaves per root; note its length must match the fitted k1
            (``min(k1, N)``). [k1] int64
        iters: Lloyd iterations at each level.
        seed: seed of both initialisations (the fine level uses ``seed + 1``).
        init: ``"random"`` or ``"kmeans++"``.
        empty: ``"zero"`` or ``"farthest"``.
        feature_space: what ``feat`` is, recorded in the codebook.

    Returns:
        The :class:`TwoLevelCodebook` with both levels.

    Example::

        book = fit_two_level_codebook(feat, xyz, k1=64, k2=10)
        book.leaf_ids.shape, book.leaf_centers.shape      # [N], [L, 6]
    """
    coarse = fit_coarse(feat, xyz, k1=k1, pos_weight=pos_weight, iters=iters, seed=seed, init=init, empty=empty)
    book = TwoLevelCodebook.from_coarse(coarse, feature_dim=feat.shape[1], pos_weight=pos_weight,
                                        feature_space=feature_space)
    fine = fit_fine(
        feat,
        book.coarse_ids,
        k2_per_root=k2 if k2_per_root is None else k2_per_root,
        k2=k2,
        num_roots=book.num_roots,
        iters=iters,
        seed=seed + 1,
        init=init,
        empty=empty,
    )
    return book.with_fine(fine)


def quantize(feat: Tensor, centers_per_point: Tensor) -> Tensor:
    """Straight-through quantisation: forward gives the centres, backward passes the gradient to ``feat``.

    ``feat + (c - feat).detach()``: its value is ``c``, its gradient w.r.t. ``feat`` is the
    identity ("the gradients of the quantized features are copied to the instance features").

    Args:
        feat: instance feature of every Gaussian. [N, C]
        centers_per_point: the codebook centre of every Gaussian, e.g.
            :meth:`TwoLevelCodebook.leaf_features`. [N, C]

    Returns:
        The quantised features. [N, C]

    Example::

        feat_q = quantize(feat, book.coarse_features())
    """
    if feat.shape != centers_per_point.shape:
        raise ValueError(
            f"feat {tuple(feat.shape)} and centers_per_point {tuple(centers_per_point.shape)} differ in shape"
        )
    return feat + (centers_per_point.to(feat.dtype) - feat).detach()


def pseudo_gt_feature_map(feat_map: Tensor, mask_map: Tensor) -> Tuple[Tensor, Tensor]:
    """Pseudo ground truth ``M^p`` from one render: every masked pixel filled with its mask's mean feature,
    no variance filter (the earlier variant, ``pseudo_gt_source = "frozen"``; the reference's is
    :func:`pseudo_gt_table`).

    Args:
        feat_map: the stage-1 render of the instance features. [H, W, C]
        mask_map: mask id per pixel, ``-1`` = no mask. [H, W] int64

    Returns:
        ``(pseudo, valid)``: the filled map, detached, 0 outside masks [H, W, C], and
        ``mask_map >= 0`` [H, W] bool.

    Example::

        pseudo, valid = pseudo_gt_feature_map(render_of_feat, mask_map)
    """
    with torch.no_grad():
        stats = mask_stats(feat_map.detach(), mask_map, pixelless_ids="skip")  # the slots' means only
        valid = mask_map >= 0
        # the unmasked pixels' slot holds 0
        pseudo = stats.slot_means.index_select(0, stats.slot).reshape(feat_map.shape)
    return pseudo, valid


def pseudo_gt_l1_loss(pred_map: Tensor, pseudo_map: Tensor, valid: Tensor) -> Tensor:
    """``L_p = ||M^p - M^c||_1`` as the mean absolute error over valid pixels and channels (the earlier variant,
    ``pseudo_gt_pixels = "masks"``; the reference's is :func:`masked_pixel_loss`).

    Args:
        pred_map: render of the quantised features ``M^c``. [H, W, C]
        pseudo_map: pseudo ground truth ``M^p`` from :func:`pseudo_gt_feature_map`. [H, W, C]
        valid: pixels to supervise. [H, W] bool

    Returns:
        The loss, a 0-d tensor; a differentiable 0 when no pixel is valid.
    """
    if pred_map.dim() != 3 or pred_map.shape != pseudo_map.shape:
        raise ValueError(
            f"pred_map and pseudo_map must both be [H, W, C], got {tuple(pred_map.shape)} and {tuple(pseudo_map.shape)}"
        )
    if valid.shape != pred_map.shape[:2]:
        raise ValueError(f"valid must be [H, W] = {tuple(pred_map.shape[:2])}, got {tuple(valid.shape)}")
    weight = valid.to(pred_map.dtype).unsqueeze(-1)
    abs_err = (pred_map - pseudo_map.detach()).abs() * weight
    denom = weight.sum().clamp_min(1.0) * pred_map.shape[-1]
    return abs_err.sum() / denom


def pseudo_gt_table(feat_map: Tensor, mask_map: Tensor, num_masks: int,
                    max_variance: float = MASK_VARIANCE) -> Tuple[Tensor, Tensor]:
    """One view's pseudo ground truth as a table: the mean feature of every mask, as the official code's
    ``construct_pseudo_ins_feat`` builds it (``filter=True``).

    The means are over the mask's pixels of ``feat_map`` (a render of the continuous features); a
    mask whose features vary more than ``max_variance`` (per-channel variance over its pixels,
    averaged over the channels) is dropped, unless it has more than 0.8 x the pixels of the view's
    largest mask (:func:`~oig_nerfstudio.model.mask_statistics.keep_masks`); dropped masks get feature 0.

    Args:
        feat_map: render of the continuous instance features. [H, W, C]
        mask_map: mask id per pixel, -1 none. [H, W] int64
        num_masks: M, ids run 0..M-1.
        max_variance: the variance filter (``inf``: keep every mask with pixels).

    Returns:
        ``(table [M, C], keep [M] bool)``: dropped masks' rows are 0.
    """
    if feat_map.dim() != 3 or mask_map.shape != feat_map.shape[:2]:
        raise ValueError(f"feat_map must be [H, W, C] and mask_map [H, W], got {tuple(feat_map.shape)} and "
                         f"{tuple(mask_map.shape)}")
    with torch.no_grad():
        means, var, counts = mask_feature_statistics(feat_map.detach().float(), mask_map.long(), int(num_masks))
        keep = keep_masks(var, counts, max_variance)
        return means * keep.unsqueeze(1).to(means.dtype), keep


def pseudo_gt_from_table(table: Tensor, mask_map: Tensor, check: bool = True) -> Tuple[Tensor, Tensor]:
    """The pseudo-ground-truth image of one view from its table: each pixel the row of its mask, 0 where
    no mask (the official code's ``pesudo_ins_feat``).

    Args:
        table: from :func:`pseudo_gt_table`. [M, C]
        mask_map: mask id per pixel, -1 none. [H, W] int64
        check: check that every mask id has a row (reads the largest id back from the device: callers that
            use the same table and map again check once).

    Returns:
        ``(pseudo [H, W, C], in_mask [H, W] bool)``.
    """
    ids = mask_map.long()
    if check and ids.numel() and int(ids.max()) >= table.shape[0]:
        raise ValueError(f"mask id {int(ids.max())} has no row in a pseudo-GT table of {table.shape[0]} masks: "
                         "the table was built from other mask maps; rebuild it")
    inside = ids >= 0
    rows = table.new_zeros(1, table.shape[1]) if table.shape[0] == 0 else table
    pseudo = rows[ids.clamp_min(0)] * inside.unsqueeze(-1).to(table.dtype)
    return pseudo, inside


def masked_pixel_loss(pred_map: Tensor, target_map: Tensor, keep: Tensor, form: Literal["l1", "l2"] = "l1") -> Tensor:
    """The official code's ``l1_loss`` / ``l2_loss`` with a mask: the absolute (or squared) difference
    summed over the channels and the kept pixels, divided by the number of kept pixels (at least 1).

    Args:
        pred_map: render of the quantised features. [H, W, C]
        target_map: the pseudo ground truth. [H, W, C]
        keep: pixels supervised (the reference: rendered alpha > 0.7). [H, W] bool
        form: ``"l1"`` (coarse level) or ``"l2"`` (fine level).

    Returns:
        The loss, a 0-d tensor; a differentiable 0 when no pixel is kept.
    """
    if pred_map.dim() != 3 or pred_map.shape != target_map.shape:
        raise ValueError(f"pred_map and target_map must both be [H, W, C], got {tuple(pred_map.shape)} and "
                         f"{tuple(target_map.shape)}")
    if keep.shape != pred_map.shape[:2]:
        raise ValueError(f"keep must be [H, W] = {tuple(pred_map.shape[:2])}, got {tuple(keep.shape)}")
    if form not in ("l1", "l2"):
        raise ValueError(f"form must be 'l1' or 'l2', got {form!r}")
    diff = pred_map - target_map.detach()
    err = diff.abs() if form == "l1" else diff.square()
    weight = keep.to(pred_map.dtype).unsqueeze(-1)
    return (err * weight).sum() / weight.sum().clamp_min(1.0)


def count_masks_per_root(coarse_ids: Tensor, point_mask_ids: Tensor, num_roots: int) -> Tensor:
    """Number of distinct masks each root overlaps, maximum over views (for an adaptive k2).

    Args:
        coarse_ids: root of every Gaussian, in ``[0, num_roots)``. [N] int64
        point_mask_ids: for each of V views, the mask id under each Gaussian's projected centre,
            ``-1`` where none (outside the image or no mask). [V, N] int64
        num_roots: k1.

    Returns:
        Distinct masks per root in the view where it overlaps most. [num_roots] int64

    Example::

        k2_per_root = adaptive_k2_per_root(count_masks_per_root(book.coarse_ids, ids_at_centres, 64), k2=10)
    """
    if coarse_ids.dim() != 1:
        raise ValueError(f"coarse_ids must be [N], got shape {tuple(coarse_ids.shape)}")
    if point_mask_ids.dim() != 2 or point_mask_ids.shape[1] != coarse_ids.shape[0]:
        raise ValueError(
            f"point_mask_ids must be [V, N] with N = {coarse_ids.shape[0]}, got {tuple(point_mask_ids.shape)}"
        )
    num_roots = int(num_roots)
    if num_roots < 1:
        raise ValueError(f"num_roots must be >= 1, got {num_roots}")
    device = coarse_ids.device
    num_views = point_mask_ids.shape[0]
    mask_ids = point_mask_ids.to(device).long()
    keep = mask_ids >= 0
    if num_views == 0 or not bool(keep.any()):
        return torch.zeros(num_roots, dtype=torch.long, device=device)
    view = torch.arange(num_views, device=device).unsqueeze(1).expand_as(mask_ids)
    root = coarse_ids.long().unsqueeze(0).expand_as(mask_ids)
    num_masks = int(mask_ids.max()) + 1
    key = (view[keep] * num_roots + root[keep]) * num_masks + mask_ids[keep]  # one key per (view, root, mask)
    distinct = torch.unique(key)
    per_view_root = torch.bincount(distinct // num_masks, minlength=num_views * num_roots)
    return per_view_root.reshape(num_views, num_roots).amax(dim=0)


def adaptive_k2_per_root(masks_per_root: Tensor, k2: int = 10) -> Tensor:
    """Leaves per root adapted to the masks it overlaps: ``clamp(masks, 1, k2)``.

    Args:
        masks_per_root: e.g. from :func:`count_masks_per_root`. [k1] int64
        k2: the cap.

    Returns:
        Leaves per root, each in ``1..k2``. [k1] int64
    """
    if int(k2) < 1:
        raise ValueError(f"k2 must be >= 1, got {k2}")
    return masks_per_root.long().clamp(1, int(k2))
