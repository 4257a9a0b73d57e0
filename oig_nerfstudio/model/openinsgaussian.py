"""The OpenInsGaussian model: splatfacto's Gaussians plus a 6-D instance feature per Gaussian.

What lives where (the paper's stages -> code; docs/method.md has the equations):

- 3DGS RGB training (stage 0): :class:`OpenInsGaussianModel` as splatfacto, on gsplat or on the
  CPU reference rasterizer (:mod:`~oig_nerfstudio.model.rendering`);
- instance features and their losses L_s, L_c (stage 1): ``ins_feat`` in ``gauss_params``,
  :mod:`~oig_nerfstudio.model.instance_losses`;
- two-level codebook, straight-through quantisation and L_p (stage 2):
  :mod:`~oig_nerfstudio.model.codebook`, :mod:`~oig_nerfstudio.model.kmeans`,
  :mod:`~oig_nerfstudio.model.adaptive_k2`;
- language binding (stage 3): :mod:`~oig_nerfstudio.model.language` (3D-2D association in
  :mod:`~oig_nerfstudio.model.association`, attention aggregation in
  :mod:`~oig_nerfstudio.model.aggregation`), run by the pipeline at the schedule's end;
- the codebook stages' per-step work (pseudo ground truth, reassignments, the learning-rate drop):
  :mod:`~oig_nerfstudio.model.codebook_stages`;
- the stage schedule: :mod:`~oig_nerfstudio.model.schedule`; the per-stage timings:
  :mod:`~oig_nerfstudio.model.stage_stats`.

The rendered instance feature of a Gaussian is ``(normalize(f) + 1) / 2`` (in [0, 1]^6, as
OpenGaussian renders it); it is alpha-blended in the same rasterization pass as colour.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.scene_box import OrientedBox
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.models.splatfacto import (
    RGB2SH,
    SplatfactoModel,
    SplatfactoModelConfig,
    num_sh_bases,
    random_quat_tensor,
)
from nerfstudio.utils.colors import get_color
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.model import codebook as cb
from oig_nerfstudio.model import eval_outputs as viewer_outputs
from oig_nerfstudio.model import instance_losses as il
from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.codebook_stages import CodebookStages
from oig_nerfstudio.model.codebook import TwoLevelCodebook, quantize, to_source_frame
from oig_nerfstudio.model.frozen_geometry import FrozenGeometryCache, build_view_geometry, render_cached
from oig_nerfstudio.model.gaussian_io import GAUSSIAN_KEYS, load_gaussians, transform_gaussians
from oig_nerfstudio.model.rendering import RasterizerBackend, get_viewmat
from oig_nerfstudio.model.schedule import Stage, StageSchedule
from oig_nerfstudio.model.stage_stats import StageStats, device_clock
from oig_nerfstudio.model.torch_rasterizer import spherical_harmonics
from oig_nerfstudio.query.viewer import QueryControls

STAGE_TITLES = {
    "rgb": "RGB stage (3D Gaussian Splatting)",
    "instance": "instance-feature stage (L_s, L_c)",
    "coarse": "coarse codebook stage (k-means on features and positions, L_p)",
    "fine": "fine codebook stage (k-means inside each root, L_p)",
    "done": "schedule end (language binding)",
}
"""How the stage-change log line names each stage."""

EXTRA_STATE_VERSION = 1


@dataclass
class OpenInsGaussianModelConfig(SplatfactoModelConfig):
    """OpenInsGaussian: splatfacto plus instance features, a two-level codebook and language binding."""

    _target: Type = field(default_factory=lambda: OpenInsGaussianModel)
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
    frozen_geometry_cache_gb: float = 4.0
    """Memory (GB) for each training view's cached projection and tile sort in the stages with frozen geometry (0: none)."""
    record_stage_stats: bool = True
    """Record wall time per step and peak GPU memory per stage (synchronises CUDA every 100 steps); saved as stage_stats.json."""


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


def apply_scene_preset(cfg: "OpenInsGaussianModelConfig") -> Dict[str, object]:
    """Set the fields of ``cfg.scene_preset`` (:data:`SCENE_PRESETS`) on ``cfg``; returns what was set."""
    name = cfg.scene_preset
    if name not in SCENE_PRESETS:
        raise ValueError(f"unknown scene_preset {name!r}: use one of {', '.join(SCENE_PRESETS)}")
    values = SCENE_PRESETS[name]
    for key, value in values.items():
        setattr(cfg, key, value)
    return dict(values)


def _lpips_weights_available() -> bool:
    """Whether torchvision's AlexNet weights (needed by LPIPS) are already on disk."""
    try:
        from torchvision.models import AlexNet_Weights

        name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
        return (Path(torch.hub.get_dir()) / "checkpoints" / name).exists()
    except Exception:
        return False


class OpenInsGaussianModel(CodebookStages, SplatfactoModel):
    """Splatfacto-derived model carrying per-Gaussian instance features (see module docstring)."""

    config: OpenInsGaussianModelConfig

    # ------------------------------------------------------------------------------------------
    # construction
    # ------------------------------------------------------------------------------------------
    def populate_modules(self) -> None:
        cfg = self.config
        if cfg.scene_preset != "none":
            preset = apply_scene_preset(cfg)
            CONSOLE.log(f"Scene preset {cfg.scene_preset}: " + ", ".join(f"{k} = {v}" for k, v in preset.items()))
        if cfg.instance_feature_dim < 2:
            raise ValueError("instance_feature_dim must be at least 2")
        schedule = StageSchedule(cfg.rgb_end_step, cfg.instance_end_step, cfg.coarse_end_step, cfg.fine_end_step)
        self.schedule = schedule.skip_rgb() if cfg.pretrained_gaussians is not None else schedule
        if getattr(cfg, "official_run", None) is not None:  # every stage ran in the official code (model/official_run.py)
            self.schedule = StageSchedule(0, 0, 0, 0)

        params = self._initial_gaussians()
        n = params["means"].shape[0]
        if cfg.instance_feature_init == "uniform":  # the reference's torch.rand
            params["ins_feat"] = torch.rand(n, cfg.instance_feature_dim)
        elif cfg.instance_feature_init == "normal":
            params["ins_feat"] = torch.randn(n, cfg.instance_feature_dim)
        else:
            raise ValueError(f"instance_feature_init must be 'uniform' or 'normal', got {cfg.instance_feature_init!r}")
        self.gauss_params = torch.nn.ParameterDict({k: Parameter(v.float().contiguous()) for k, v in params.items()})

        self.camera_optimizer = cfg.camera_optimizer.setup(num_cameras=self.num_train_data, device="cpu")

        from pytorch_msssim import SSIM
        from torchmetrics.image import PeakSignalNoiseRatio

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = SSIM(data_range=1.0, size_average=True, channel=3)
        self.lpips = None
        if _lpips_weights_available():
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self.lpips = LearnedPerceptualImagePatchSimilarity(normalize=True)
        else:
            CONSOLE.log("LPIPS left out of the metrics: torchvision's AlexNet weights are not on this machine")
        self.step = 0
        self.crop_box: Optional[OrientedBox] = None
        if cfg.background_color == "random":
            self.background_color = torch.tensor([0.1490, 0.1647, 0.2157])
        else:
            self.background_color = get_color(cfg.background_color)
        if cfg.use_bilateral_grid:
            from nerfstudio.model_components.lib_bilagrid import BilateralGrid

            self.bil_grids = BilateralGrid(
                num=self.num_train_data, grid_X=cfg.grid_shape[0], grid_Y=cfg.grid_shape[1], grid_W=cfg.grid_shape[2]
            )

        from gsplat.strategy import DefaultStrategy

        self.strategy = DefaultStrategy(
            prune_opa=cfg.cull_alpha_thresh,
            grow_grad2d=cfg.densify_grad_thresh,
            grow_scale3d=cfg.densify_size_thresh,
            grow_scale2d=cfg.split_screen_size,
            prune_scale3d=cfg.cull_scale_thresh,
            prune_scale2d=cfg.cull_screen_size,
            refine_scale2d_stop_iter=cfg.stop_screen_size_at,
            refine_start_iter=cfg.warmup_length,
            refine_stop_iter=min(cfg.stop_split_at, self.schedule.rgb_end),
            reset_every=cfg.reset_alpha_every * cfg.refine_every,
            refine_every=cfg.refine_every,
            pause_refine_after_reset=self.num_train_data + cfg.refine_every,
            absgrad=cfg.use_absgrad,
            revised_opacity=False,
            verbose=False,
        )
        self.strategy_state = self.strategy.initialize_state(scene_scale=1.0)
        self._backend: Optional[str] = None
        self.optimizers: Dict = {}

        # Derived state kept in checkpoints through get_extra_state / set_extra_state.
        self.codebook = None  # TwoLevelCodebook once the coarse stage has run
        self.pgt_features: Optional[Tensor] = None  # [N, C] stage-1 features frozen at the coarse stage
        # the codebook stages' pseudo ground truth per training view (table [M, C], kept masks [M]) and the stage
        # it was built for; the fine stage's leaf slots per root and roots occurring per view (adaptive k2)
        self.pseudo_gt_tables: Optional[List[Tensor]] = None
        self.pseudo_gt_keep: Optional[List[Tensor]] = None
        self.pseudo_gt_stage: Optional[str] = None
        self.fine_slots: Optional[Tensor] = None  # [k1] int64
        self.root_occurs: Optional[Tensor] = None  # [V, k1] bool
        self.leaf_embeddings: Optional[Tensor] = None  # [L, D] language embedding per leaf
        self.leaf_num_views: Optional[Tensor] = None  # [L]
        self.leaf_valid: Optional[Tensor] = None  # [L] bool
        self.gaussian_mask_votes: Optional[Tensor] = None  # [N, 2] int32 (association.MASK_VOTE_COLUMNS)
        self.language_info: Dict = {}
        self._last_fit_step: Dict[str, int] = {}
        self.query_state = None  # set by oig_nerfstudio.query when a text query is active
        self.query_controls = QueryControls(self)  # viewer text box, threshold, status (no parameters)
        self.stats = StageStats(cfg.record_stage_stats, self._clock)
        self.frozen_cache = FrozenGeometryCache(int(cfg.frozen_geometry_cache_gb * 2**30))
        self._logged_stage: Optional[str] = None

    def _initial_gaussians(self) -> Dict[str, Tensor]:
        cfg = self.config
        dim_sh = num_sh_bases(cfg.sh_degree)
        if cfg.pretrained_gaussians is not None:
            return self._pretrained_gaussians(Path(cfg.pretrained_gaussians), dim_sh)
        if self.seed_points is not None and not cfg.random_init:
            means = self.seed_points[0].float()
            colors = self.seed_points[1]
        else:
            means = (torch.rand((cfg.num_random, 3)) - 0.5) * cfg.random_scale
            colors = None
        n = means.shape[0]
        if n < 4:
            raise ValueError(f"need at least 4 seed points to initialise Gaussians, got {n}")
        distances, _ = self.k_nearest_sklearn(means, 3)
        avg_dist = torch.from_numpy(distances).mean(dim=-1, keepdim=True).clamp_min(1e-7)
        shs = torch.zeros(n, dim_sh, 3)
        if colors is not None and colors.shape[0] > 0:
            rgb = colors.float() / 255.0
            if cfg.sh_degree > 0:
                shs[:, 0, :] = RGB2SH(rgb)
            else:
                shs[:, 0, :] = torch.logit(rgb, eps=1e-10)
        else:
            shs[:, 0, :] = torch.rand(n, 3)
        return {
            "means": means,
            "scales": torch.log(avg_dist.repeat(1, 3)),
            "quats": random_quat_tensor(n),
            "features_dc": shs[:, 0, :],
            "features_rest": shs[:, 1:, :],
            "opacities": torch.logit(0.1 * torch.ones(n, 1)),
        }

    def _pretrained_gaussians(self, path: Path, dim_sh: int) -> Dict[str, Tensor]:
        params = load_gaussians(path)
        if path.suffix.lower() == ".ply":
            meta = self.kwargs.get("metadata") or {}
            if "dataparser_transform" not in meta:
                raise ValueError(
                    "pretrained .ply Gaussians need the dataparser transform to be brought into the training frame; "
                    "use the openinsgaussian datamanager (oig dataparser)"
                )
            params = transform_gaussians(params, meta["dataparser_transform"], float(meta["dataparser_scale"]))
        k_have = params["features_rest"].shape[1] + 1
        rest = torch.zeros(params["means"].shape[0], dim_sh - 1, 3)
        m = min(k_have, dim_sh) - 1
        rest[:, :m] = params["features_rest"][:, :m]
        params["features_rest"] = rest
        CONSOLE.log(f"Loaded {params['means'].shape[0]} pretrained Gaussians from {path}: the RGB stage is skipped")
        return {k: params[k] for k in GAUSSIAN_KEYS}

    # ------------------------------------------------------------------------------------------
    # properties and small helpers
    # ------------------------------------------------------------------------------------------
    @property
    def ins_feat(self) -> Tensor:
        return self.gauss_params["ins_feat"]

    @property
    def backend(self) -> str:
        """The concrete rasterizer backend for the device the model is on."""
        if self._backend is None:
            self._backend = rendering.resolve_backend(self.config.rasterizer_backend, self.device)
            if self._backend == "torch" and self.config.use_absgrad:
                CONSOLE.log("Rasterizer: torch reference (absgrad computed by the reference's backward hooks)")
        return self._backend

    def stage_at(self, step: int) -> Stage:
        return self.schedule.stage_at(step)

    @property
    def stage(self) -> Stage:
        """Current stage: from the step while training, from what has been computed otherwise."""
        if self.training:
            return self.stage_at(self.step)
        if self.leaf_embeddings is not None:
            return "done"
        if self.codebook is not None:
            return "fine" if self.codebook.has_fine else "coarse"
        return self.stage_at(self.step)

    def rendered_instance_features(self, feat: Optional[Tensor] = None) -> Tensor:
        """Per-Gaussian rendered instance feature (normalize(f) + 1) / 2. [N, C]"""
        f = self.ins_feat if feat is None else feat
        return (F.normalize(f, dim=-1) + 1.0) / 2.0

    def quantized_instance_features(self, feat: Optional[Tensor] = None) -> Tensor:
        """Rendered instance features of every Gaussian's codebook centre, straight-through (gradients reach
        ``ins_feat``): its leaf's once the fine level exists, else its root's. For a raw-space codebook (the
        reference's ``_ins_feat_q = f - f.detach() + c``) the centre is normalised for the render. [N, C]"""
        f = self.ins_feat if feat is None else feat
        book = self.codebook
        if book is None:
            return self.rendered_instance_features(f)
        centers = book.leaf_features() if book.has_fine else book.coarse_features()
        if book.feature_space == "raw":
            return self.rendered_instance_features(quantize(f, centers.to(f)))
        g = self.rendered_instance_features(f)
        return quantize(g, centers.to(g))

    def codebook_features(self) -> Tensor:
        """The per-Gaussian features the codebook clusters (``codebook_feature_space``), detached. [N, C]"""
        if self.config.codebook_feature_space == "raw":
            return self.ins_feat.detach()
        return self.rendered_instance_features().detach()

    def source_positions(self) -> Tensor:
        """Gaussian centres for the coarse k-means: in the data's own units (the dataparser's transform and
        scale undone) for ``codebook_position_units = "source"``, else as trained. [N, 3]"""
        means = self.means.detach()
        if self.config.codebook_position_units == "scene":
            return means
        meta = self.kwargs.get("metadata") or {}
        return to_source_frame(means, meta.get("dataparser_transform"), float(meta.get("dataparser_scale", 1.0)))

    def source_scale(self) -> float:
        """The dataparser's scale (1 without one): scene units per source unit."""
        meta = self.kwargs.get("metadata") or {}
        return float(meta.get("dataparser_scale", 1.0))

    def _get_downscale_factor(self) -> int:
        # the coarse-to-fine resolution schedule only applies to the RGB stage
        if self.training and self.stage == "rgb":
            return 2 ** max(self.config.num_downscales - self.step // self.config.resolution_schedule, 0)
        return 1

    def _sh_degree(self) -> Optional[int]:
        if self.config.sh_degree == 0:
            return None
        if self.training and self.stage == "rgb":
            return min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        return self.config.sh_degree

    def _colors(self, means: Tensor, features_dc: Tensor, features_rest: Tensor, viewmat: Tensor) -> Tensor:
        """View-dependent RGB of every Gaussian for one camera, evaluated in torch. [N, 3]"""
        degree = self._sh_degree()
        if degree is None:
            return torch.sigmoid(features_dc)
        campos = torch.linalg.inv(viewmat)[0, :3, 3]
        coeffs = torch.cat([features_dc[:, None, :], features_rest], dim=1)
        return torch.clamp_min(spherical_harmonics(degree, means - campos, coeffs) + 0.5, 0.0)

    # ------------------------------------------------------------------------------------------
    # rendering
    # ------------------------------------------------------------------------------------------
    def _view(self, camera: Cameras) -> Tuple[Tensor, Tensor, int, int]:
        """A camera's world-to-camera matrix [1, 4, 4], intrinsics [1, 3, 3] and size at the stage's resolution."""
        c2w = self.camera_optimizer.apply_to_camera(camera) if self.training else camera.camera_to_worlds
        scale_fac = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale_fac)
        viewmat = get_viewmat(c2w)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        camera.rescale_output_resolution(scale_fac)
        return viewmat, K, W, H

    def _uses_frozen_geometry(self, camera: Cameras) -> bool:
        """Whether a training render can reuse the view's cached geometry: a stage with frozen Gaussians and
        fixed cameras, a known view index."""
        return (
            self.training
            and self.stage in ("instance", "coarse", "fine")
            and self.config.frozen_geometry_cache_gb > 0
            and self.config.camera_optimizer.mode == "off"
            and self.crop_box is None
            and camera.metadata is not None
            and "cam_idx" in camera.metadata
        )

    def render_frozen(self, camera: Cameras, channels: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """Render per-Gaussian channels over the view's cached projection and tile sort (the same values as
        :meth:`render` with ``rgb=False``; see :mod:`~oig_nerfstudio.model.frozen_geometry`)."""
        view = int(camera.metadata["cam_idx"])
        p = self.gauss_params
        key = (self.num_points, p["means"].data_ptr(), str(self.device))

        def build():
            viewmat, K, W, H = self._view(camera)
            return build_view_geometry(
                self.backend, p["means"].detach(), p["quats"].detach(), torch.exp(p["scales"].detach()),
                torch.sigmoid(p["opacities"].detach()).squeeze(-1), viewmat, K, W, H, self.config.rasterize_mode,
            )

        geom = self.frozen_cache.get(view, key, build)
        names = list(channels)
        sizes = [channels[k].shape[-1] for k in names]
        render, alpha = render_cached(self.backend, geom, torch.cat([channels[k] for k in names], dim=-1))
        self.last_size = (geom.height, geom.width)
        out: Dict[str, Tensor] = {"accumulation": alpha}
        start = 0
        for name, size in zip(names, sizes):
            out[name] = render[..., start : start + size]
            start += size
        return out

    def render(
        self,
        camera: Cameras,
        channels: Optional[Dict[str, Tensor]] = None,
        rgb: bool = True,
        depth: bool = False,
        subset: Optional[Tensor] = None,
        train_geometry: bool = False,
        train_color: bool = False,
        background: Optional[Tensor] = None,
        scale_factor: float = 1.0,
    ) -> Dict[str, Tensor]:
        """Render RGB and any per-Gaussian channels in one rasterization pass.

        Args:
            camera: one camera.
            channels: name -> per-Gaussian values [N, d]; each comes back as ``name`` [H, W, d]
                (alpha-blended, no background).
            rgb: also render colour (SH evaluated per view).
            depth: also render the expected depth.
            subset: optional bool [N] or index tensor: render only these Gaussians.
            train_geometry: let gradients reach means/scales/quats/opacities.
            train_color: let gradients reach the SH coefficients.
            background: [3] background colour for RGB.
            scale_factor: every Gaussian's scales multiplied by this (the codebook stages' augmentation).

        Returns:
            dict with ``rgb`` [H, W, 3] (if asked), ``depth`` [H, W, 1], ``accumulation`` [H, W, 1],
            each channel, and ``info`` (the rasterizer's meta, for densification).
        """
        channels = dict(channels or {})
        viewmat, K, W, H = self._view(camera)
        self.last_size = (H, W)

        p = self.gauss_params
        sel = subset
        if self.crop_box is not None and not self.training:
            inside = self.crop_box.within(p["means"]).squeeze()
            sel = inside if sel is None else (self._as_mask(sel) & inside)
        means, scales, quats, opac = p["means"], p["scales"], p["quats"], p["opacities"]
        fdc, frest = p["features_dc"], p["features_rest"]
        if not train_geometry or self.config.freeze_coordinates:
            means = means.detach()
        if not train_geometry:
            scales, quats, opac = scales.detach(), quats.detach(), opac.detach()
        if not train_color:
            fdc, frest = fdc.detach(), frest.detach()
        if sel is not None:
            sel = self._as_mask(sel)
            means, scales, quats, opac, fdc, frest = (t[sel] for t in (means, scales, quats, opac, fdc, frest))
            channels = {k: v[sel] for k, v in channels.items()}

        names, pieces = [], []
        sh_degree = None
        if rgb and not channels and self._sh_degree() is not None:
            # plain RGB render: let the rasterizer evaluate SH (gsplat's fused kernel)
            colors = torch.cat([fdc[:, None, :], frest], dim=1)
            sh_degree = self._sh_degree()
            names, sizes = ["rgb"], [3]
        else:
            if rgb:
                names.append("rgb")
                pieces.append(self._colors(means, fdc, frest, viewmat))
            for k, v in channels.items():
                names.append(k)
                pieces.append(v)
            if not pieces:
                names, pieces = ["_alpha"], [torch.ones_like(means[:, :1])]
            sizes = [x.shape[-1] for x in pieces]
            colors = torch.cat(pieces, dim=-1)

        render_mode = "RGB+ED" if depth else "RGB"
        render, alpha, info = rendering.rasterization(
            self.backend,
            means=means,
            quats=quats,
            scales=torch.exp(scales) * scale_factor if scale_factor != 1.0 else torch.exp(scales),
            opacities=torch.sigmoid(opac).squeeze(-1),
            colors=colors,
            viewmats=viewmat,
            Ks=K,
            width=W,
            height=H,
            packed=False,
            near_plane=0.01,
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=self.config.use_absgrad and train_geometry,
            rasterize_mode=self.config.rasterize_mode,
        )
        out: Dict[str, Tensor] = {"accumulation": alpha[0], "info": info}
        start = 0
        for name, size in zip(names, sizes):
            out[name] = render[0, ..., start : start + size]
            start += size
        if depth:
            d = render[0, ..., -1:]
            out["depth"] = torch.where(alpha[0] > 0, d, d.detach().max())
        if "rgb" in out:
            bg = background if background is not None else self.background_color.to(self.device)
            out["rgb"] = torch.clamp(out["rgb"] + (1 - alpha[0]) * bg, 0.0, 1.0)
        out.pop("_alpha", None)
        return out

    def _as_mask(self, sel: Tensor) -> Tensor:
        if sel.dtype == torch.bool:
            return sel
        m = torch.zeros(self.num_points, dtype=torch.bool, device=sel.device)
        m[sel] = True
        return m

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[Tensor, List]]:
        """Render a camera; which channels depends on the training stage (or, in eval, on what exists)."""
        if not isinstance(camera, Cameras):
            raise TypeError(f"OpenInsGaussianModel renders Cameras, got {type(camera).__name__}")
        if self.training and camera.shape[0] != 1:
            raise ValueError("training renders one camera at a time")
        stage = self.stage
        background = self._get_background_color()
        if self.training:
            if stage == "rgb":
                out = self.render(camera, rgb=True, depth=self.config.output_depth_during_training,
                                  train_geometry=True, train_color=True, background=background)
                self.info = out.pop("info")
                if self.config.densify and self.info["means2d"].requires_grad:
                    self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step,
                                                    self.info)
            elif stage == "instance":  # geometry and colour are frozen: only the feature channels are rendered
                channels = {"instance_feature": self.rendered_instance_features()}
                if self._uses_frozen_geometry(camera):
                    out = self.render_frozen(camera, channels)
                else:
                    out = self.render(camera, channels, rgb=False)
            else:
                out = self._codebook_stage_render(camera, stage)
            out.pop("info", None)
        else:
            out = self._get_eval_outputs(camera, stage, background)
        out["background"] = background
        return out  # type: ignore[return-value]

    def _codebook_stage_render(self, camera: Cameras, stage: Stage) -> Dict[str, Tensor]:
        """The coarse and fine stages' training render (docs/fidelity.md 6.3, 6.4): the quantised features, the
        scales augmented (:meth:`scale_augmentation_factor`), and in the fine stage only the current root's
        Gaussians (none where the adaptive k2 found the root absent from the view: an empty render)."""
        cfg = self.config
        channels = {"instance_feature": self.quantized_instance_features()}
        if cfg.pseudo_gt_source == "frozen" and self.pgt_features is not None:
            channels["pseudo_gt_feature"] = self.pgt_features.to(self.device)
        factor = self.scale_augmentation_factor()
        subset = None
        root = self.fine_root_at(self.step) if stage == "fine" and cfg.fine_loss == "root_l2" else None
        if root is not None and self.codebook is not None:
            subset = self.codebook.coarse_ids.to(self.device) == root
            view = (camera.metadata or {}).get("cam_idx")
            absent = self.root_occurs is not None and view is not None and not bool(self.root_occurs[int(view), root])
            if absent or not bool(subset.any()):
                return self._empty_render(camera, channels)
        if subset is None and factor == 1.0 and self._uses_frozen_geometry(camera):
            return self.render_frozen(camera, channels)
        return self.render(camera, channels, rgb=False, subset=subset, scale_factor=factor)

    def _empty_render(self, camera: Cameras, channels: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """What a render of no Gaussian gives: zero alpha and channels at the camera's size."""
        _, _, W, H = self._view(camera)
        self.last_size = (H, W)
        out = {"accumulation": torch.zeros(H, W, 1, device=self.device)}
        for name, values in channels.items():
            out[name] = torch.zeros(H, W, values.shape[-1], device=self.device)
        return out

    def scale_augmentation_factor(self) -> float:
        """The codebook stages' scale augmentation (the reference renderer's ``rescale``): with probability
        ``scale_augmentation`` a factor drawn from U(0, 1) for every scale of this render, else 1."""
        p = float(self.config.scale_augmentation)
        if p <= 0.0 or float(torch.rand(())) >= p:
            return 1.0
        return float(torch.rand(()))

    def _get_eval_outputs(self, camera: Cameras, stage: Stage, background: Tensor) -> Dict[str, Tensor]:
        """Everything the viewer and ns-eval show: RGB, depth, instance features and, once computed,
        cluster colours and the active text query's relevancy (see :mod:`oig_nerfstudio.query`)."""
        channels = viewer_outputs.eval_channels(self)
        out = self.render(camera, channels, depth=True, background=background)
        out.pop("info", None)
        viewer_outputs.finish_eval_outputs(self, camera, out)
        return out

    # ------------------------------------------------------------------------------------------
    # losses and metrics
    # ------------------------------------------------------------------------------------------
    def _batch_mask(self, batch: Dict, shape: Tuple[int, int]) -> Optional[Tensor]:
        """The batch's mask map [H, W] int64 at the rendered resolution (-1 = no mask), or None."""
        m = batch.get("ins_mask")
        if m is None:
            return None
        m = m.to(self.device).long()
        if m.dim() == 3:
            m = m[..., 0]
        H, W = shape
        if m.shape != (H, W):
            d = self._get_downscale_factor()
            if d > 1:
                m = m[d // 2 :: d, d // 2 :: d][:H, :W]
            if m.shape != (H, W):
                raise ValueError(
                    f"mask map {tuple(m.shape)} does not match the render {H}x{W}: the datamanager must give masks at "
                    "the training image resolution"
                )
        return m

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        stage = self.stage if self.training else "rgb"
        if stage == "rgb":
            return super().get_loss_dict(outputs, batch, metrics_dict)
        if stage == "done":  # past the schedule (an official run's only step): no gradient reaches any parameter
            return {"no_training": torch.zeros((), device=self.device, requires_grad=True)}
        feat = outputs["instance_feature"]
        mask = self._batch_mask(batch, feat.shape[:2])
        if mask is None:
            raise KeyError(
                "the batch has no 'ins_mask': the instance stages need the openinsgaussian datamanager, which supplies "
                "SAM masks per training image"
            )
        zero = feat.sum() * 0.0  # keeps a graph even for a view without masks
        if stage == "instance":
            cfg = self.config
            valid = None
            if cfg.instance_mean_alpha_threshold is not None:
                valid = outputs["accumulation"][..., 0].detach() > cfg.instance_mean_alpha_threshold
            # the reference's rank-weight switch, counted from the instance stage's first step
            since = self.step - self.schedule.start_of("instance")
            late = cfg.contrast_rank_weights and 0 <= cfg.contrast_rank_switch_step <= since
            ls, lc = il.instance_stage_losses(
                feat, mask, smooth_form=cfg.smooth_loss_form, contrast_form=cfg.contrast_loss_form, valid=valid,
                rank_weighted=cfg.contrast_rank_weights, late_rank_weights=late,
                contrast_normalization=cfg.contrast_loss_normalization,
            )
            return {
                "smooth_loss": self.config.smooth_loss_weight * ls + zero,
                "contrast_loss": self.config.contrast_loss_weight * lc + zero,
            }
        return self._codebook_loss(stage, feat, mask, outputs, batch, zero)

    def _codebook_loss(self, stage: Stage, feat: Tensor, mask: Tensor, outputs: Dict, batch: Dict,
                       zero: Tensor) -> Dict[str, Tensor]:
        """L_p of the coarse and fine stages (docs/fidelity.md 6.3, 6.4): the render of the quantised features
        against the pseudo ground truth over the pixels of rendered alpha > 0.7, channel-summed L1 (coarse) or,
        for the current root rendered alone, L2 (fine); a view where that root never reaches alpha 0.8 gives
        no gradient at all (no optimiser step, as the reference skips the backward)."""
        cfg = self.config
        pseudo = self._pseudo_gt_map(outputs, batch, mask)
        alpha = outputs["accumulation"][..., 0].detach()
        if stage == "fine" and cfg.fine_loss == "root_l2" and self.fine_root_at(self.step) is not None:
            if not float(alpha.max()) > cfg.fine_root_min_alpha:
                return {"pseudo_gt_loss": torch.zeros((), device=feat.device, requires_grad=True)}
            lp = cb.masked_pixel_loss(feat, pseudo, alpha > cfg.pseudo_gt_alpha_threshold, "l2")
        elif cfg.pseudo_gt_pixels == "alpha":
            lp = cb.masked_pixel_loss(feat, pseudo, alpha > cfg.pseudo_gt_alpha_threshold, "l1")
        elif cfg.pseudo_gt_pixels == "masks":
            lp = cb.pseudo_gt_l1_loss(feat, pseudo, mask >= 0)
        else:
            raise ValueError(f"pseudo_gt_pixels must be 'alpha' or 'masks', got {cfg.pseudo_gt_pixels!r}")
        return {"pseudo_gt_loss": cfg.pseudo_gt_loss_weight * lp + zero}

    def _pseudo_gt_map(self, outputs: Dict, batch: Dict, mask: Tensor) -> Tensor:
        """The pseudo ground truth of the batch's view [H, W, C]: its table's rows filled into its masks
        (``pseudo_gt_source = "render"``), or the per-mask means of the frozen stage-1 features' render."""
        if self.config.pseudo_gt_source == "frozen":
            pgt = outputs.get("pseudo_gt_feature")
            if pgt is None:
                raise RuntimeError("codebook stage without pseudo-ground-truth features: the coarse stage did not start")
            return cb.pseudo_gt_feature_map(pgt.detach(), mask)[0]
        if self.pseudo_gt_tables is None:
            raise RuntimeError(
                "codebook stage without a pseudo ground truth: it is built at the stage's start by stage_cb, which the "
                "openinsgaussian pipeline's codebook callback calls with the training views"
            )
        view = batch.get("image_idx")
        if view is None:
            raise KeyError("the batch has no 'image_idx': the pseudo ground truth is per training view")
        return cb.pseudo_gt_from_table(self.pseudo_gt_tables[int(view)].to(mask.device), mask)[0]

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        """Training metrics (logged as plain numbers): PSNR in the RGB stage, the Gaussian count always."""
        if "rgb" not in outputs:  # the instance and codebook stages render no colour
            return {"gaussian_count": self.num_points}
        return super().get_metrics_dict({**outputs, "rgb": outputs["rgb"].detach()}, batch)

    def get_image_metrics_and_images(self, outputs, batch):
        gt_rgb = self.composite_with_background(self.get_gt_img(batch["image"]), outputs["background"])
        pred = outputs["rgb"]
        combined = torch.cat([gt_rgb, pred], dim=1)
        g = torch.moveaxis(gt_rgb, -1, 0)[None]
        p = torch.moveaxis(pred, -1, 0)[None]
        metrics = {"psnr": float(self.psnr(g, p).item()), "ssim": float(self.ssim(g, p))}
        if self.lpips is not None:
            metrics["lpips"] = float(self.lpips(g, p))
        return metrics, {"img": combined}

    # ------------------------------------------------------------------------------------------
    # parameters and optimisation
    # ------------------------------------------------------------------------------------------
    def get_gaussian_param_groups(self) -> Dict[str, List[Parameter]]:
        names = ["means", "scales", "quats", "features_dc", "features_rest", "opacities", "ins_feat"]
        return {name: [self.gauss_params[name]] for name in names}

    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        """The model's own per-step work: step bookkeeping and stage statistics, densification.

        The codebook refits and the language binding need the datamanager's masks and embeddings: the
        pipeline adds those callbacks (:meth:`oig_nerfstudio.pipeline.OIGPipeline.get_training_callbacks`)."""
        attrs = training_callback_attributes
        if attrs.trainer is not None:
            self.stats.run_dir = Path(attrs.trainer.base_dir)
        return [
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], self.step_cb, args=[attrs.optimizers]),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.step_post_backward),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.stats_cb),
        ]

    def step_cb(self, optimizers: Optimizers, step: int) -> None:
        """Before a step: the step and optimisers the model needs, a log line when a stage starts."""
        self.step = step
        self.optimizers = optimizers.optimizers
        self._set_ins_feat_lr(optimizers, step)
        stage = self.stage_at(step)
        if stage != self._logged_stage:
            if self._logged_stage is not None or step > 0:
                CONSOLE.log(f"Step {step}: {STAGE_TITLES.get(stage, stage)} starts")
            self._logged_stage = stage
        self.stats.begin_step(stage, self.device, self.language_info)

    def stats_cb(self, step: int) -> None:
        """After a step: its wall time (forward, backward, optimiser, callbacks) and peak memory by stage
        (:mod:`oig_nerfstudio.model.stage_stats`)."""
        self.stats.end_step(self.device, self.num_points)

    def _clock(self) -> float:
        return device_clock(self.device)()

    @property
    def stage_stats(self) -> Dict[str, Dict[str, float]]:
        """Per stage: steps, seconds, first step, ms per step, peak GPU memory, Gaussians."""
        return self.stats.stages

    def step_post_backward(self, step: int) -> None:
        if self.stage_at(step) != "rgb" or not self.config.densify or not self.info["means2d"].requires_grad:
            return
        self.strategy.step_post_backward(
            params=self.gauss_params,
            optimizers=self.optimizers,
            state=self.strategy_state,
            step=step,
            info=self.info,
            packed=False,
        )

    # ------------------------------------------------------------------------------------------
    # checkpoints
    # ------------------------------------------------------------------------------------------
    def get_extra_state(self) -> Dict:
        state: Dict = {"version": EXTRA_STATE_VERSION}
        if self.codebook is not None:
            state["codebook"] = {k: v.detach().cpu() for k, v in self.codebook.state_dict().items()}
        for name in ("pgt_features", "leaf_embeddings", "leaf_num_views", "leaf_valid", "gaussian_mask_votes"):
            value = getattr(self, name)
            if value is not None:
                state[name] = value.detach().cpu()
        state["language_info"] = dict(self.language_info)
        state["last_fit_step"] = dict(self._last_fit_step)
        if self.pseudo_gt_tables is not None:
            state["pseudo_gt"] = {"stage": self.pseudo_gt_stage, "tables": [t.detach().cpu() for t in self.pseudo_gt_tables],
                                  "keep": [k.detach().cpu() for k in self.pseudo_gt_keep]}
        if self.root_occurs is not None:
            state["root_occurs"] = self.root_occurs.detach().cpu()
        self.stats.close_window()  # a checkpoint holds every step timed so far
        state["stage_stats"] = {k: dict(v) for k, v in self.stats.stages.items()}
        state["stage_notes"] = dict(self.stats.notes)
        # what a resumed run needs to continue exactly as the uninterrupted one: the densification's
        # accumulators and the random generators (densification samples, random backgrounds)
        state["strategy_state"] = {k: v.detach().cpu() if isinstance(v, Tensor) else v
                                   for k, v in self.strategy_state.items()}
        np_name, np_keys, np_pos, np_gauss, np_cached = np.random.get_state()
        state["rng"] = {"torch": torch.get_rng_state(), "python": random.getstate(),  # plain types: weights_only loads
                        "numpy": [np_name, torch.from_numpy(np_keys.astype(np.int64)), int(np_pos), int(np_gauss),
                                  float(np_cached)]}
        if torch.cuda.is_available():
            state["rng"]["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def set_extra_state(self, state: Dict) -> None:
        if not isinstance(state, dict) or state.get("version") != EXTRA_STATE_VERSION:
            raise ValueError("checkpoint extra state of an unknown version: was it written by another oig-nerfstudio?")
        device = self.device
        self.codebook = None
        if "codebook" in state:
            self.codebook = TwoLevelCodebook.from_state_dict(state["codebook"]).to(device)
        for name in ("pgt_features", "leaf_embeddings", "leaf_num_views", "leaf_valid", "gaussian_mask_votes"):
            value = state.get(name)
            setattr(self, name, None if value is None else value.to(device))
        self.language_info = dict(state.get("language_info", {}))
        self._last_fit_step = dict(state.get("last_fit_step", {}))
        pgt = state.get("pseudo_gt")
        self.pseudo_gt_tables = None if pgt is None else [t.to(device) for t in pgt["tables"]]
        self.pseudo_gt_keep = None if pgt is None else [k.to(device) for k in pgt["keep"]]
        self.pseudo_gt_stage = None if pgt is None else pgt["stage"]
        occurs = state.get("root_occurs")
        self.root_occurs = None if occurs is None else occurs.to(device)
        self.stats.stages = {k: dict(v) for k, v in state.get("stage_stats", {}).items()}
        self.stats.notes = dict(state.get("stage_notes", {}))
        if "strategy_state" in state:
            self.strategy_state = {k: v.to(device) if isinstance(v, Tensor) else v
                                   for k, v in state["strategy_state"].items()}
        rng = state.get("rng")
        if rng is not None:
            torch.set_rng_state(rng["torch"])
            random.setstate(rng["python"])
            name, keys, pos, has_gauss, cached = rng["numpy"]
            np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
            if "cuda" in rng and torch.cuda.is_available() and len(rng["cuda"]) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(rng["cuda"])

    def load_state_dict(self, dict, **kwargs):  # type: ignore[override]
        # refuse NaN / infinite Gaussians and language state (a diverged training), naming the parameter
        extra = dict.get("_extra_state")
        extra = extra if hasattr(extra, "get") else {}
        named = [(k, v) for k, v in dict.items() if k.startswith("gauss_params.")]
        named += [(k, extra.get(k)) for k in ("pgt_features", "leaf_embeddings")]
        named += [(f"codebook.{k}", v) for k, v in (extra.get("codebook") or {}).items()]
        for key, value in named:
            if not isinstance(value, Tensor) or not torch.is_floating_point(value) or value.numel() == 0:
                continue
            bad = ~torch.isfinite(value.reshape(value.shape[0] if value.dim() else 1, -1)).all(dim=1)
            valid = extra.get("leaf_valid")
            if key == "leaf_embeddings" and isinstance(valid, Tensor) and valid.shape == bad.shape:
                bad &= valid.bool()  # unbound leaves hold no embedding to use
            if bool(bad.any()):
                raise ValueError(
                    f"the checkpoint's {key} holds NaN or infinite values (row {int(bad.nonzero()[0])}, "
                    f"{int(bad.sum())} of {bad.numel()} rows): the training diverged; load an earlier checkpoint "
                    "(move the later step-*.ckpt out of the run's nerfstudio_models/) or retrain"
                )
        # resize the per-Gaussian parameters to the checkpoint's number of Gaussians
        newp = dict["gauss_params.means"].shape[0]
        for name, param in self.gauss_params.items():
            shape = (newp,) + tuple(dict[f"gauss_params.{name}"].shape[1:]) if f"gauss_params.{name}" in dict else (
                (newp,) + param.shape[1:]
            )
            self.gauss_params[name] = Parameter(torch.zeros(shape, device=self.device))
        return torch.nn.Module.load_state_dict(self, dict, **kwargs)

    def update_to_step(self, step: int) -> None:
        self.step = step
