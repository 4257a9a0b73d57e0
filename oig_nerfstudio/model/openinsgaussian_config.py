"""The OpenInsGaussian model's settings and the official scripts' per-scene presets.

:class:`OpenInsGaussianSettings` holds every field of the model's config, each with the one-line docstring
that becomes its ``--help``. :class:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModelConfig`
derives from it and adds only the model class it builds, so that this module imports no model code.
:data:`SCENE_PRESETS` and :func:`apply_scene_preset` are the per-scene settings of the official scripts
(docs/fidelity.md rows 8.x).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Literal, Optional

from nerfstudio.models.splatfacto import SplatfactoModelConfig

from oig_nerfstudio.model.rendering import RasterizerBackend


@dataclass
class OpenInsGaussianSettings(SplatfactoModelConfig):
    """Every setting of the OpenInsGaussian model (the fields of
    :class:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModelConfig`, which adds the model class)."""
    rasterizer_backend: RasterizerBackend = "auto"
    """Rasterizer: 'gsplat' (CUDA kernels), 'torch' (pure-PyTorch reference, any device), 'auto' (gsplat on CUDA)."""
    instance_feature_dim: int = 6
    """Dimension of the per-Gaussian class-agnostic instance feature (the paper uses 6)."""
    background_color: Literal["random", "black", "white"] = "black"
    """Background of the RGB renders: black as the official code trains (white_background off); splatfacto's is random."""
    stop_split_at: int = 15000
    """Stop densification (split, duplicate, prune, opacity reset) at this step (official code: 15000; the paper says 10k)."""
    densify: bool = True
    """Densify and prune during the RGB stage; False keeps Gaussian i = initial point i (ScanNet protocol)."""
    freeze_coordinates: bool = False
    """Never optimise the Gaussian centres (ScanNet protocol: coordinates stay the initial points)."""
    rgb_end_step: int = 30000
    """End of the RGB (3DGS) stage; the instance-feature stage starts here."""
    instance_end_step: int = 40000
    """End of the instance-feature stage; the coarse codebook stage starts here."""
    coarse_end_step: int = 50000
    """End of the coarse codebook stage; the fine codebook stage starts here."""
    fine_end_step: int = 70000
    """End of the fine codebook stage; association and aggregation run at the last training step."""
    pretrained_gaussians: Optional[Path] = None
    """Start from these Gaussians (3DGS .ply in the data's world frame, or a splatfacto .ckpt) and skip the RGB stage."""
    official_run: Optional[Path] = None
    """Start from an OpenGaussian / OpenInsGaussian output folder (Gaussians, instance features, codebook): no stage trains, language is bound."""
    smooth_loss_weight: float = 0.1
    """Weight of the intra-mask smoothing loss L_s (stage 1)."""
    smooth_loss_form: Literal["mean_l2", "mean_squared"] = "mean_l2"
    """L_s as the reference's mean L2 distance to the mask mean, or the paper's squared distance per masked pixel."""
    contrast_loss_weight: float = 1.0
    """Weight of the inter-mask contrastive loss L_c (stage 1)."""
    contrast_loss_form: Literal["inverse_square_plus_one", "inverse_square"] = "inverse_square_plus_one"
    """L_c pair term: the reference's bounded 1/(d^2+1) (default, the published numbers' form) or the paper's guarded 1/d^2."""
    contrast_loss_normalization: Literal["pairs", "paper"] = "pairs"
    """L_c divided by m(m-1), its ordered pairs (reference), or by the paper's m(m+1), for m masks in the view."""
    contrast_rank_weights: bool = True
    """Weight each L_c pair by its kernel's rank in its mask's row, 0.1 (farthest) to 1 (closest), as the reference does."""
    contrast_rank_switch_step: int = 5000
    """Steps after the instance stage's start from which L_c rank weights under 0.9 drop to 0.1 (reference: 5000); < 0: never."""
    instance_mean_alpha_threshold: Optional[float] = 0.7
    """Mask means (L_s's target, L_c's input) average only mask pixels with rendered alpha above this (reference); None: all."""
    instance_pixelless_ids: Literal["count", "skip"] = "count"
    """L_s / L_c masks: every id from 0 to the view's largest, those owning no pixel with mean 0 (reference), or only ids owning a pixel."""
    pseudo_gt_loss_weight: float = 1.0
    """Weight of the pseudo-ground-truth loss L_p (codebook stages)."""
    coarse_clusters: int = 64
    """k1, the number of coarse (root) clusters."""
    fine_clusters: int = 10
    """k2, the most fine (leaf) clusters per root."""
    adaptive_fine_clusters: bool = True
    """Give each root leaf slots from the masks it covers (adaptive-k2-rule), capped at k2, as the reference does."""
    adaptive_k2_rule: Literal["reference", "centres"] = "reference"
    """Adaptive k2: each root rendered alone vs the pseudo-GT masks, min(count + 1, k2) (reference), or masks under its centres."""
    position_weight: float = 0.5
    """Weight of the Gaussian centres against the instance features in the coarse k-means (LeRF 0.5, teatime 0.1, ScanNet 1)."""
    codebook_feature_space: Literal["raw", "rendered"] = "raw"
    """Features the codebook clusters and quantises: the raw instance features (reference) or (normalize(f) + 1) / 2."""
    codebook_position_units: Literal["source", "scene"] = "source"
    """Coarse k-means coordinates in the data's own (COLMAP) units, the dataparser undone (reference), or nerfstudio's scene."""
    kmeans_iters: int = 5
    """Lloyd iterations per k-means (re)assignment (reference: 5)."""
    kmeans_init: Literal["random", "kmeans++"] = "random"
    """First centres of the coarse k-means: random Gaussians (reference) or k-means++."""
    kmeans_empty_cluster: Literal["zero", "farthest"] = "zero"
    """A cluster left empty gets its centre at the origin (reference) or is re-seeded at the farthest point."""
    coarse_update_every: int = 200
    """Reassign the coarse k-means every this many steps from the coarse stage's start (reference: 200)."""
    fine_update_every: int = 50
    """Reassign the current root's leaves every this many steps from the fine stage's start (reference: 50)."""
    fine_root_every: int = 300
    """The fine stage works on one root at a time, the next every this many steps (reference: 300); <= 0: all roots at once."""
    codebook_update_every: Optional[int] = None
    """If set, reassign both codebook levels every this many steps instead of coarse-update-every / fine-update-every."""
    codebook_seed: int = 0
    """Seed of the k-means initialisations (clustering is deterministic for a seed)."""
    pseudo_gt_source: Literal["render", "frozen"] = "render"
    """Pseudo GT: per-view mask means of the continuous render rebuilt at each codebook stage's start (reference), or of frozen stage-1 features."""
    pseudo_gt_variance: float = 0.006
    """Pseudo-GT masks whose rendered feature varies more are set to 0 (unless over 0.8 of the view's largest mask); inf: keep all."""
    pseudo_gt_pixels: Literal["alpha", "masks"] = "alpha"
    """Coarse L_p over pixels of rendered alpha > 0.7, channel-summed L1 (reference), or over SAM-mask pixels, mean L1 (earlier code)."""
    pseudo_gt_alpha_threshold: float = 0.7
    """Alpha above which a pixel is supervised by L_p (reference: 0.7)."""
    fine_loss: Literal["root_l2", "all_l1"] = "root_l2"
    """Fine L_p: the current root's Gaussians rendered alone, L2 (reference), or all Gaussians with the coarse L1."""
    fine_root_min_alpha: float = 0.8
    """The fine loss skips a view where the current root's alpha never exceeds this (reference: 0.8)."""
    scale_augmentation: float = 0.5
    """Probability that a codebook-stage training render multiplies every scale by one U(0, 1) factor (reference: 0.5); 0: off."""
    coarse_ins_feat_lr_scale: float = 0.1
    """Multiplies the instance features' learning rate during the coarse stage (reference: 0.0001 = 0.1 x 0.001); 1: no drop."""
    instance_feature_init: Literal["uniform", "normal"] = "uniform"
    """Initial instance features: uniform in [0, 1) (reference) or standard normal (earlier code)."""
    scene_preset: Literal["none", "figurines", "teatime", "ramen", "waldo_kitchen", "scannet"] = "none"
    """Per-scene settings of the official scripts (SCENE_PRESETS), applied when the model is built; they override those fields."""
    association_threshold: float = 0.2
    """A leaf is matched to its best mask in a view only if IoU x (1 - L1 feature distance) exceeds this."""
    silhouette_threshold: float = 0.8
    """Alpha above which a pixel belongs to a leaf's rendered silhouette (the association's binarisation; reference 0.8)."""
    association_downscale: int = 1
    """Render silhouettes and compare masks at 1/this of the training resolution (reference: full resolution, 1)."""
    association_min_visible: int = 10
    """Skip a (leaf, view) pair when fewer of the leaf's Gaussians are visible there (projected radius > 0; reference 10)."""
    association_leaf_feature: Literal["continuous", "codebook"] = "continuous"
    """Per-Gaussian feature a leaf is rendered with: the continuous instance feature (reference) or its leaf's codebook centre."""
    association_unpremultiply: bool = False
    """Divide a leaf's summed rendered feature over its silhouette by its summed alpha, not by the pixel count (reference: no)."""
    association_mask_feature: Literal["final", "pseudo_gt"] = "final"
    """Mask feature P^j from the end-of-training render of the continuous features (reference) or of the stage-1 pseudo-GT ones."""
    association_mask_variance: float = 0.006
    """Drop masks whose P^j render varies more (channel-mean variance over the mask) unless over 0.8 of the view's largest; inf: keep all."""
    association_overlap: Literal["iou", "coverage", "visible_coverage"] = "iou"
    """Overlap term of the association score: IoU with the mask (reference), the share of the leaf's silhouette inside it (whole objects), or that share over the silhouette pixels where the leaf is visible in the full scene."""
    association_visibility_tolerance: float = 0.05
    """visible_coverage: a silhouette pixel counts as visible when the leaf's depth is at most this fraction behind the full scene's depth there."""
    mask_votes: bool = True
    """At binding, also record per Gaussian how often its centre lies in its leaf's matched masks (the mask-consistent selection; one scene render per view)."""
    mask_vote_radius: int = 0
    """Mask votes: a centre counts as inside its leaf's mask when a pixel within this many pixels (association resolution) belongs to it."""
    association_rescue: bool = False
    """Beyond the reference: a leaf under the association threshold in every view is associated again by its core (its Gaussians inside its best masks); pair with the mask-consistent selection."""
    association_root_gate: bool = True
    """Skip a leaf in a view where its root is absent (the adaptive k2's per-view test at the fine stage's start: the reference's bClusterOccur)."""
    association_batch_pixels: int = 1 << 25
    """Pixels rendered per batch of (leaf, view) crops in the association fast path (memory bound)."""
    aggregation: Literal["attention", "mean"] = "attention"
    """Bind language by attention over views (the paper) or by the plain mean (OpenGaussian, the ablation)."""
    attention_temperature: float = 1.0
    """Softmax temperature of the attention aggregation (official code: 1)."""
    min_views: int = 5
    """Leaves matched in fewer views are left out of queries (reference: 5 on LeRF, 2 on ScanNet)."""
    query_neighbours: bool = True
    """Also select leaves among the top-10 of a query whose codebook centres are close to the best one (reference)."""
    text_embeddings: Optional[Path] = None
    """JSON table (text -> embedding) for queries; default: <data>/text_embeddings.json if present, else the CLIP text tower."""
    near_plane: float = 0.2
    """Gaussians nearer the camera than this (source units, x the dataparser scale in scene units) are not drawn: training renders, association, adaptive k2 (reference rasterizer: 0.2)."""
    frozen_geometry_cache_gb: float = 4.0
    """Memory (GB) for each training view's cached projection and tile sort in the stages that render over it (0: none)."""
    fine_root_over_cache: bool = False
    """Fine stage: True renders the current root over the cached views of all Gaussians, the others at zero opacity (the same image; holds the cache through the stage); False: project the root's Gaussians alone at every step."""
    record_stage_stats: bool = True
    """Record wall time per step and peak GPU memory per stage (synchronises CUDA every 100 steps); saved as stage_stats.json."""
    mode: Literal["codebook", "lift"] = "codebook"
    """codebook: the paper's instance, coarse and fine stages after RGB; lift: training-free lifting of the masks onto the RGB Gaussians instead (beyond the reference)."""
    lift_downscale: int = 1
    """Lifting: blending weights and mask maps at 1/this of the training resolution."""
    lift_min_weight: float = 0.02
    """Lifting: a Gaussian is visible in a view when its blending weight summed over the view's pixels is at least this."""
    lift_member_share: float = 0.5
    """Lifting: a Gaussian belongs to a mask (for linking masks across views) when the mask holds at least this share of its weight in the view."""
    lift_link_share: float = 0.5
    """Lifting: two masks of different views are one part when each holds at least this share of the other's lifted weight (among its Gaussians visible there)."""
    lift_object_containment: float = 0.8
    """Lifting: parts join one object when a mask of one lies at least this much inside a mask of the other (share of its lifted weight)."""
    lift_object_min_share: float = 0.15
    """Lifting: a containment joins two parts only if the containing mask also holds at least this share of its own weight in the contained one."""
    lift_min_views: int = 2
    """Lifting: a part needs masks in at least this many views."""
    lift_assign_share: float = 0.3
    """Lifting: a Gaussian joins the part holding the largest share of its centre votes (its weight in the mask under its centre, per view) when that share reaches this; else it stays unassigned."""
    lift_batch_elements: int = 1 << 27
    """Lifting: weight-table and mask-graph entries computed at once (memory bound)."""


_LERF_PRESET = {"coarse_clusters": 64, "fine_clusters": 10, "position_weight": 0.5, "smooth_loss_weight": 0.1,
                "min_views": 5}


SCENE_PRESETS: Dict[str, Dict[str, object]] = {
    "none": {},
    "figurines": dict(_LERF_PRESET),
    "waldo_kitchen": dict(_LERF_PRESET),
    "ramen": {**_LERF_PRESET, "smooth_loss_weight": 0.01},
    "teatime": {**_LERF_PRESET, "coarse_clusters": 32, "position_weight": 0.1},
    "scannet": {"coarse_clusters": 64, "fine_clusters": 5, "position_weight": 1.0, "smooth_loss_weight": 0.1,
                "min_views": 2},
}


"""Model settings per scene, from the official scripts (``scripts/train_lerf.sh``, ``train_scannet.sh``, the
occurrence thresholds of ``render_lerf_by_text.py`` / ``eval_scannet.py``); docs/fidelity.md rows 8.x. The rest of
each scene's protocol (schedule, SAM level, resolution, frozen points on ScanNet) is the method's
(``openinsgaussian`` / ``openinsgaussian-scannet``)."""


def apply_scene_preset(cfg: OpenInsGaussianSettings) -> Dict[str, object]:
    """Set the fields of ``cfg.scene_preset`` (:data:`SCENE_PRESETS`) on ``cfg``; returns what was set."""
    name = cfg.scene_preset
    if name not in SCENE_PRESETS:
        raise ValueError(f"unknown scene_preset {name!r}: use one of {', '.join(SCENE_PRESETS)}")
    values = SCENE_PRESETS[name]
    for key, value in values.items():
        setattr(cfg, key, value)
    return dict(values)
