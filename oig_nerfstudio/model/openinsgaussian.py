"""The OpenInsGaussian model: splatfacto's Gaussians plus a 6-D instance feature per Gaussian.

What lives where (paper / METHOD.md section -> code):

- 3DGS RGB training (stage 0): :class:`OpenInsGaussianModel` as splatfacto, on gsplat or on the
  CPU reference rasterizer (:mod:`~oig_nerfstudio.model.rendering`);
- instance features and their losses L_s, L_c (§2): ``ins_feat`` in ``gauss_params``,
  :mod:`~oig_nerfstudio.model.instance_losses`;
- two-level codebook, straight-through quantisation and L_p (§3):
  :mod:`~oig_nerfstudio.model.codebook`, :mod:`~oig_nerfstudio.model.kmeans`;
- 3D-2D association (§4): :mod:`~oig_nerfstudio.model.association`;
- attention aggregation (§5): :mod:`~oig_nerfstudio.model.aggregation`;
- the stage schedule driving them (§3): :mod:`~oig_nerfstudio.model.schedule`, wired here as
  nerfstudio training callbacks.

The rendered instance feature of a Gaussian is ``(normalize(f) + 1) / 2`` (in [0, 1]^6, as
OpenGaussian renders it); it is alpha-blended in the same rasterization pass as colour.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type, Union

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

from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.rendering import RasterizerBackend
from oig_nerfstudio.model.schedule import Stage, StageSchedule
from oig_nerfstudio.model.torch_rasterizer import spherical_harmonics

EXTRA_STATE_VERSION = 1


@dataclass
class OpenInsGaussianModelConfig(SplatfactoModelConfig):
    """OpenInsGaussian: splatfacto plus instance features, a two-level codebook and language binding."""

    _target: Type = field(default_factory=lambda: OpenInsGaussianModel)
    rasterizer_backend: RasterizerBackend = "auto"
    """Rasterizer: 'gsplat' (CUDA kernels), 'torch' (pure-PyTorch reference, any device), 'auto' (gsplat on CUDA)."""
    instance_feature_dim: int = 6
    """Dimension of the per-Gaussian class-agnostic instance feature (the paper uses 6)."""
    stop_split_at: int = 10000
    """Stop densification (split, duplicate, prune, opacity reset) at this step (paper: after 10k steps)."""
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
    smooth_loss_weight: float = 0.1
    """Weight of the intra-mask smoothing loss L_s (stage 1)."""
    smooth_loss_form: Literal["mean_l2", "mean_squared"] = "mean_l2"
    """L_s as the reference's mean L2 distance to the mask mean, or the paper's squared distance per masked pixel."""
    contrast_loss_weight: float = 1.0
    """Weight of the inter-mask contrastive loss L_c (stage 1)."""
    contrast_loss_form: Literal["inverse_square_plus_one", "inverse_square"] = "inverse_square_plus_one"
    """L_c pair term: the reference's bounded 1/(d^2+1) (default, the published numbers' form) or the paper's guarded 1/d^2."""
    pseudo_gt_loss_weight: float = 1.0
    """Weight of the pseudo-ground-truth L1 loss L_p (codebook stages)."""
    coarse_clusters: int = 64
    """k1, the number of coarse (root) clusters."""
    fine_clusters: int = 10
    """k2, the most fine (leaf) clusters per root."""
    adaptive_fine_clusters: bool = True
    """Give each root as many leaves as the masks it overlaps in a view (capped at k2), as the reference does."""
    position_weight: float = 0.5
    """Weight of the Gaussian centres against the instance features in the coarse k-means (LeRF 0.5)."""
    kmeans_iters: int = 10
    """Lloyd iterations per k-means fit."""
    codebook_update_every: int = 2000
    """Refit the current codebook level every this many steps during its stage."""
    codebook_seed: int = 0
    """Seed of the k-means initialisations (clustering is deterministic for a seed)."""
    association_threshold: float = 0.2
    """A leaf is matched to its best mask in a view only if IoU x (1 - L1 feature distance) exceeds this."""
    silhouette_threshold: float = 0.5
    """Alpha above which a pixel belongs to a leaf's rendered silhouette (the binarisation of §4)."""
    association_downscale: int = 2
    """Render silhouettes and compare masks at 1/this of the training resolution."""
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
    record_stage_stats: bool = True
    """Record wall time per step and peak GPU memory per stage (synchronises CUDA every 100 steps); saved as stage_stats.json."""


def get_viewmat(camera_to_world: Tensor) -> Tensor:
    """nerfstudio camera-to-world [C, 3, 4] (OpenGL axes) -> world-to-camera [C, 4, 4] (OpenCV axes)."""
    R = camera_to_world[:, :3, :3] * torch.tensor([[[1.0, -1.0, -1.0]]], device=camera_to_world.device)
    T = camera_to_world[:, :3, 3:4]
    R_inv = R.transpose(1, 2)
    viewmat = torch.zeros(R.shape[0], 4, 4, device=R.device, dtype=R.dtype)
    viewmat[:, 3, 3] = 1.0
    viewmat[:, :3, :3] = R_inv
    viewmat[:, :3, 3:4] = -torch.bmm(R_inv, T)
    return viewmat


def _drop_minor_masks(point_mask_ids: Tensor, roots: Tensor, num_roots: int, min_share: float) -> Tensor:
    """Ignore (view, root, mask) overlaps holding less than ``min_share`` of the root's projected
    centres in that view (boundary and occluded Gaussians), so that a root counts the masks it
    really covers. point_mask_ids [V, N] (-1 none), roots [N] -> [V, N]."""
    V, N = point_mask_ids.shape
    ids = point_mask_ids.long()
    ok = ids >= 0
    if not bool(ok.any()):
        return ids
    M = int(ids.max()) + 1
    view = torch.arange(V, device=ids.device)[:, None].expand(V, N)
    vr = view * num_roots + roots[None].expand(V, N)
    key = vr * M + ids.clamp_min(0)
    triple = torch.bincount(key[ok], minlength=V * num_roots * M)
    total = torch.bincount(vr[ok], minlength=V * num_roots)
    share = triple[key].float() / total[vr].clamp_min(1).float()
    keep = ok & (share >= min_share) & (triple[key] >= 3)
    return torch.where(keep, ids, torch.full_like(ids, -1))


def _lpips_weights_available() -> bool:
    """Whether torchvision's AlexNet weights (needed by LPIPS) are already on disk."""
    try:
        from torchvision.models import AlexNet_Weights

        name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
        return (Path(torch.hub.get_dir()) / "checkpoints" / name).exists()
    except Exception:
        return False


STATS_WINDOW = 100
"""Steps timed together between two CUDA synchronisations by the stage statistics (``record_stage_stats``)."""


def _add_timed_steps(st: Dict[str, float], steps: int, seconds: float) -> None:
    """Adds timed steps to a stage's figures; ``ms_per_step`` is the mean of the steps after the first."""
    st["steps"] += steps
    st["seconds"] += seconds
    later = st["steps"] - 1
    st["ms_per_step"] = (1000.0 * st["seconds"] - st["first_step_ms"]) / later if later else st["first_step_ms"]


def write_stage_stats(run_dir: Optional[Path], stage_stats: Dict[str, Dict[str, float]], language_info: Dict) -> None:
    """Writes ``stage_stats.json`` (per stage: steps, seconds, first step, ms per step, peak memory, Gaussians;
    and the language binding's summary) into the run directory; nothing without a run directory or figures."""
    if run_dir is None or not stage_stats:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "stage_stats.json").write_text(json.dumps({"stages": stage_stats, "language": language_info}, indent=1))


class OpenInsGaussianModel(SplatfactoModel):
    """Splatfacto-derived model carrying per-Gaussian instance features (see module docstring)."""

    config: OpenInsGaussianModelConfig

    # ------------------------------------------------------------------------------------------
    # construction
    # ------------------------------------------------------------------------------------------
    def populate_modules(self) -> None:
        cfg = self.config
        if cfg.instance_feature_dim < 2:
            raise ValueError("instance_feature_dim must be at least 2")
        schedule = StageSchedule(cfg.rgb_end_step, cfg.instance_end_step, cfg.coarse_end_step, cfg.fine_end_step)
        self.schedule = schedule.skip_rgb() if cfg.pretrained_gaussians is not None else schedule

        params = self._initial_gaussians()
        n = params["means"].shape[0]
        params["ins_feat"] = torch.randn(n, cfg.instance_feature_dim)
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
        self.leaf_embeddings: Optional[Tensor] = None  # [L, D] language embedding per leaf
        self.leaf_num_views: Optional[Tensor] = None  # [L]
        self.leaf_valid: Optional[Tensor] = None  # [L] bool
        self.language_info: Dict = {}
        self._last_fit_step: Dict[str, int] = {}
        self.query_state = None  # set by oig_nerfstudio.query when a text query is active
        self._final_step: Optional[int] = None
        from oig_nerfstudio.query.viewer import QueryControls

        self.query_controls = QueryControls(self)  # viewer text box, threshold, status (no parameters)
        self.stage_stats: Dict[str, Dict[str, float]] = {}
        self._step_start: Optional[float] = None
        self._stats_stage: Optional[str] = None
        self._stats_first_pending = False
        self._stats_window_steps = 0
        self._run_dir: Optional[Path] = None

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
        from oig_nerfstudio.model.gaussian_io import GAUSSIAN_KEYS, load_gaussians, transform_gaussians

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
    def datamanager(self):
        """The datamanager that supplies masks and embeddings (set by the pipeline; not a submodule)."""
        return self.__dict__.get("_datamanager_ref")

    def set_datamanager(self, dm) -> None:
        """Attach the datamanager without registering it as a submodule (it must stay out of the state_dict)."""
        self.__dict__["_datamanager_ref"] = dm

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
        """Rendered instance features replaced by their codebook centres (straight-through). [N, C]"""
        from oig_nerfstudio.model.codebook import quantize

        g = self.rendered_instance_features(feat)
        if self.codebook is None:
            return g
        if self.codebook.has_fine:
            centers = self.codebook.leaf_centers[self.codebook.leaf_ids]
        else:
            centers = self.codebook.coarse_features()[self.codebook.coarse_ids]
        return quantize(g, centers.to(g))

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

        Returns:
            dict with ``rgb`` [H, W, 3] (if asked), ``depth`` [H, W, 1], ``accumulation`` [H, W, 1],
            each channel, and ``info`` (the rasterizer's meta, for densification).
        """
        channels = dict(channels or {})
        if self.training:
            c2w = self.camera_optimizer.apply_to_camera(camera)
        else:
            c2w = camera.camera_to_worlds
        scale_fac = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale_fac)
        viewmat = get_viewmat(c2w)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        camera.rescale_output_resolution(scale_fac)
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
            scales=torch.exp(scales),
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
            elif stage == "instance":
                out = self.render(camera, {"instance_feature": self.rendered_instance_features()}, background=background)
            else:
                channels = {"instance_feature": self.quantized_instance_features()}
                if self.pgt_features is not None:
                    channels["pseudo_gt_feature"] = self.pgt_features.to(self.device)
                out = self.render(camera, channels, background=background)
            out.pop("info", None)
        else:
            out = self._get_eval_outputs(camera, stage, background)
        out["background"] = background
        return out  # type: ignore[return-value]

    def _get_eval_outputs(self, camera: Cameras, stage: Stage, background: Tensor) -> Dict[str, Tensor]:
        """Everything the viewer and ns-eval show: RGB, depth, instance features and, once computed,
        cluster colours and the active text query's relevancy (see :mod:`oig_nerfstudio.query`)."""
        from oig_nerfstudio.model import eval_outputs as viewer_outputs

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
        from oig_nerfstudio.model import codebook as cb
        from oig_nerfstudio.model import instance_losses as il

        feat = outputs["instance_feature"]
        mask = self._batch_mask(batch, feat.shape[:2])
        if mask is None:
            raise KeyError(
                "the batch has no 'ins_mask': the instance stages need the openinsgaussian datamanager, which supplies "
                "SAM masks per training image"
            )
        zero = feat.sum() * 0.0  # keeps a graph even for a view without masks
        if stage == "instance":
            ls, lc = il.instance_stage_losses(
                feat, mask, smooth_form=self.config.smooth_loss_form, contrast_form=self.config.contrast_loss_form
            )
            return {
                "smooth_loss": self.config.smooth_loss_weight * ls + zero,
                "contrast_loss": self.config.contrast_loss_weight * lc + zero,
            }
        pgt = outputs.get("pseudo_gt_feature")
        if pgt is None:
            raise RuntimeError("codebook stage without pseudo-ground-truth features: the coarse stage did not start")
        pseudo, valid = cb.pseudo_gt_feature_map(pgt.detach(), mask)
        lp = cb.pseudo_gt_l1_loss(feat, pseudo, valid)
        return {"pseudo_gt_loss": self.config.pseudo_gt_loss_weight * lp + zero}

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
        attrs = training_callback_attributes
        if attrs.trainer is not None:
            self._final_step = attrs.trainer._start_step + attrs.trainer.config.max_num_iterations - 1
            if self._final_step + 1 < self.schedule.total_steps:
                CONSOLE.log(
                    f"[yellow]Training stops at step {self._final_step + 1}, before the schedule's end "
                    f"({self.schedule.total_steps}): stages after that are cut short"
                )
            self._run_dir = Path(attrs.trainer.base_dir)
        if attrs.pipeline is not None:
            self.set_datamanager(attrs.pipeline.datamanager)
        return [
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], self.step_cb, args=[attrs.optimizers]),
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], self.stage_cb),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.step_post_backward),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.stats_cb),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.final_step_cb),
        ]

    def step_cb(self, optimizers: Optimizers, step: int) -> None:
        self.step = step
        self.optimizers = optimizers.optimizers
        if self.config.record_stage_stats:
            stage = self.stage_at(step)
            if stage != self._stats_stage:
                # a stage is complete: its last window is timed and its figures are on disk even if the run is
                # cut short later; CUDA is synchronised here, after the stage's first step and every
                # STATS_WINDOW steps, not at every step (a per-step wait keeps the host from queueing ahead)
                self._close_stats_window()
                if self.stage_stats:
                    write_stage_stats(self._run_dir, self.stage_stats, self.language_info)
                if self.device.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(self.device)
                self._stats_stage = stage
                self._stats_first_pending = True
                self._stats_window_steps = 0
                self._step_start = self._stats_sync_now()  # nothing queued before (start-up, a resume) is counted

    def _stats_sync_now(self) -> float:
        """The wall clock once the GPU has finished the work queued so far (no wait on the CPU)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _close_stats_window(self) -> None:
        """Adds the steps since the last synchronisation to the current stage's timed steps."""
        if self._step_start is None or self._stats_stage is None or not self._stats_window_steps:
            return
        now = self._stats_sync_now()
        _add_timed_steps(self.stage_stats[self._stats_stage], self._stats_window_steps, now - self._step_start)
        self._stats_window_steps = 0
        self._step_start = now

    def stats_cb(self, step: int) -> None:
        """Accumulates wall time (forward, backward, optimiser, callbacks) and peak memory per stage.

        ``first_step_ms`` is the stage's first step (lazy loads, e.g. gsplat's CUDA extension in the RGB stage's
        first step, or a one-off wait), timed alone; ``ms_per_step`` is the mean of the steps after it, timed in
        windows of STATS_WINDOW steps (and the stage's last, shorter window) from one synchronisation to the next,
        so the trainer's work between steps counts too, as in nerfstudio's console times; ``steps`` and
        ``seconds`` cover the timed steps, the first included."""
        if not self.config.record_stage_stats or self._step_start is None:
            return
        st = self.stage_stats.setdefault(self._stats_stage, {"steps": 0, "seconds": 0.0, "peak_memory_gb": 0.0})
        if self._stats_first_pending:
            now = self._stats_sync_now()
            dt = now - self._step_start
            self._stats_first_pending = False
            self._step_start = now
            # a stage resumed from a checkpoint keeps the figure of its real first step: this one is a later step
            st.setdefault("first_step_ms", 1000.0 * dt)
            _add_timed_steps(st, 1, dt)
        else:
            self._stats_window_steps += 1
            if self._stats_window_steps >= STATS_WINDOW:
                self._close_stats_window()
        if self.device.type == "cuda":  # the allocator's host-side counter: no synchronisation
            st["peak_memory_gb"] = max(st["peak_memory_gb"], torch.cuda.max_memory_allocated(self.device) / 2**30)
        st["num_gaussians"] = int(self.num_points)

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

    def stage_cb(self, step: int) -> None:
        """Starts each stage's one-shot work and refits the codebook periodically (METHOD.md §3)."""
        stage = self.stage_at(step)
        if stage in ("coarse", "fine", "done") and self.pgt_features is None:
            # the pseudo ground truth: the stage-1 instance features, frozen
            self.pgt_features = self.rendered_instance_features().detach().clone()
        if stage == "coarse":
            if self._needs_fit("coarse", step):
                self.fit_coarse_codebook(step)
        elif stage in ("fine", "done"):
            if self.codebook is None:
                self.fit_coarse_codebook(step)
            if stage == "fine" and self._needs_fit("fine", step):
                self.fit_fine_codebook(step)
            elif not self.codebook.has_fine:
                self.fit_fine_codebook(step)

    def _needs_fit(self, level: str, step: int) -> bool:
        start = self.schedule.start_of("coarse" if level == "coarse" else "fine")
        have = self.codebook is not None and (level == "coarse" or self.codebook.has_fine)
        if not have:
            return True
        last = self._last_fit_step.get(level)
        every = max(1, self.config.codebook_update_every)
        return (step - start) % every == 0 and last != step

    def final_step_cb(self, step: int) -> None:
        """At the last training step, bind language to the leaves (association + aggregation)."""
        if self._final_step is None or step != self._final_step:
            return
        if self.config.record_stage_stats:  # the last stage's last window, without the binding's time
            self._close_stats_window()
        if self.codebook is None:
            CONSOLE.log("[yellow]Training ended before the codebook stage: no instances, no language binding")
        elif self.datamanager is None:
            CONSOLE.log("[yellow]No datamanager to bind language from")
        else:
            self.bind_language(self.datamanager)
        # the stage timings are written however far the schedule got
        write_stage_stats(self._run_dir, self.stage_stats, self.language_info)

    # ------------------------------------------------------------------------------------------
    # codebook (stage 2)
    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def fit_coarse_codebook(self, step: int) -> None:
        """k-means over [feature, position_weight * xyz] (k1 roots); warm-started when refitting."""
        from oig_nerfstudio.model.codebook import TwoLevelCodebook, fit_coarse

        g = self.rendered_instance_features().detach()
        init = None
        if self.codebook is not None and self.codebook.coarse_centers.shape[0] == self.config.coarse_clusters:
            init = self.codebook.coarse_centers.to(g)
        res = fit_coarse(
            g,
            self.means.detach(),
            k1=self.config.coarse_clusters,
            pos_weight=self.config.position_weight,
            iters=self.config.kmeans_iters,
            seed=self.config.codebook_seed,
            init_centers=init,
        )
        self.codebook = TwoLevelCodebook.from_coarse(res, self.config.instance_feature_dim, self.config.position_weight)
        self._last_fit_step["coarse"] = step
        self.leaf_embeddings = None

    @torch.no_grad()
    def fit_fine_codebook(self, step: int) -> None:
        """k-means on the features inside each root (k2 leaves per root, adaptive if enabled)."""
        from oig_nerfstudio.model.codebook import fit_fine

        assert self.codebook is not None
        g = self.rendered_instance_features().detach()
        k_per_root = self._fine_k_per_root()
        init = None
        if self.codebook.has_fine and self.codebook.fine_centers.shape[1] == self.config.fine_clusters:
            init = self.codebook.fine_centers.to(g)
        res = fit_fine(
            g,
            self.codebook.coarse_ids,
            k2_per_root=k_per_root,
            k2=self.config.fine_clusters,
            num_roots=self.codebook.num_roots,
            iters=self.config.kmeans_iters,
            seed=self.config.codebook_seed,
            init_centers=init,
        )
        self.codebook = self.codebook.with_fine(res)
        self._last_fit_step["fine"] = step
        self.leaf_embeddings = None

    @torch.no_grad()
    def _fine_k_per_root(self):
        """k2 per root: the number of masks a root overlaps in a view (max over a few views), capped at k2."""
        from oig_nerfstudio.model.codebook import adaptive_k2_per_root, count_masks_per_root

        k2 = self.config.fine_clusters
        dm = self.datamanager
        if not self.config.adaptive_fine_clusters or dm is None or not hasattr(dm, "train_mask_maps"):
            return k2
        cams = dm.train_dataset.cameras
        n_views = len(dm.train_mask_maps)
        views = torch.linspace(0, n_views - 1, steps=min(n_views, 16)).round().long().unique()
        ids = []
        for v in views.tolist():
            cam = cams[v : v + 1].to(self.device)
            ids.append(self._mask_ids_at_centres(cam, dm.train_mask_maps[v].to(self.device)))
        point_mask_ids = torch.stack(ids)  # [V, N]
        point_mask_ids = _drop_minor_masks(point_mask_ids, self.codebook.coarse_ids.to(self.device),
                                           self.codebook.num_roots, min_share=0.1)
        counts = count_masks_per_root(self.codebook.coarse_ids, point_mask_ids, self.codebook.num_roots)
        return adaptive_k2_per_root(counts, k2)

    def _mask_ids_at_centres(self, camera: Cameras, mask_map: Tensor) -> Tensor:
        """Mask id under each Gaussian centre's projection in one view (-1 outside / no mask). [N]"""
        viewmat = get_viewmat(camera.camera_to_worlds)
        K = camera.get_intrinsics_matrices().to(self.device)[0]
        H, W = mask_map.shape
        sx, sy = W / float(camera.width.item()), H / float(camera.height.item())
        pc = self.means.detach() @ viewmat[0, :3, :3].T + viewmat[0, :3, 3]
        z = pc[:, 2]
        u = ((K[0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K[0, 2]) * sx).floor().long()
        v = ((K[1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K[1, 2]) * sy).floor().long()
        ok = (z > 0.01) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        out = torch.full_like(u, -1)
        out[ok] = mask_map.long()[v[ok], u[ok]]
        return out

    # ------------------------------------------------------------------------------------------
    # association + aggregation (after stage 2)
    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def bind_language(self, datamanager, aggregation: Optional[str] = None, fast: bool = True) -> Dict:
        """Associate leaves with masks in every training view, then aggregate their embeddings.

        Args:
            datamanager: the openinsgaussian datamanager (masks and per-mask embeddings).
            aggregation: 'attention' or 'mean' (default: the config's).
            fast: use the batched association path (False: the per-leaf, per-view reference).

        Returns:
            a summary (leaves, matched views, timings) also stored as ``self.language_info``.
        """
        from oig_nerfstudio.model.aggregation import aggregate_leaves
        from oig_nerfstudio.model.association import associate_leaves

        if self.codebook is None:
            raise RuntimeError("no codebook yet: train through the coarse/fine stages before binding language")
        if not self.codebook.has_fine:
            self.fit_fine_codebook(self.step)
        was_training = self.training
        self.eval()
        try:
            assoc = associate_leaves(self, datamanager, fast=fast)
        finally:
            self.train(was_training)
        feats = datamanager.mask_embeddings(assoc.view_index, assoc.mask_index).to(self.device)
        method = aggregation or self.config.aggregation
        res = aggregate_leaves(
            feats.float(),
            assoc.leaf_index.to(self.device),
            self.codebook.num_leaves,
            method=method,
            temperature=self.config.attention_temperature,
            min_views=self.config.min_views,
        )
        self.leaf_embeddings = res.embeddings.float()
        self.leaf_num_views = res.num_views
        self.leaf_valid = res.valid
        self.language_info = {
            "aggregation": method,
            "num_leaves": int(self.codebook.num_leaves),
            "num_bound_leaves": int(res.valid.sum()),
            "num_matches": int(assoc.leaf_index.numel()),
            "association_seconds": float(assoc.seconds),
            "association_path": "fast" if fast else "reference",
        }
        CONSOLE.log(
            f"Language bound ({method}): {self.language_info['num_bound_leaves']} of {self.codebook.num_leaves} leaves "
            f"seen in >= {self.config.min_views} views, {assoc.leaf_index.numel()} leaf-mask matches, "
            f"association {assoc.seconds:.2f} s"
        )
        self._warn_if_nothing_bound(int(assoc.leaf_index.numel()), int(res.valid.sum()))
        return self.language_info

    def _warn_if_nothing_bound(self, num_matches: int, num_bound: int) -> None:
        """A warning, saying what to change, when no leaf got a language embedding (queries then find nothing)."""
        cfg = self.config
        if num_matches == 0:
            warnings.warn(
                f"no leaf matched any mask in any training view (score IoU x (1 - L1 feature distance) under "
                f"association_threshold={cfg.association_threshold}), so no leaf has language and text queries will "
                "find nothing. The instance features are probably under-trained: a shortened schedule needs a larger "
                "instance-feature learning rate (--optimizers.ins-feat.optimizer.lr 0.02, as oig-demo uses) or a "
                "longer instance stage (--pipeline.model.instance-end-step)",
                RuntimeWarning,
                stacklevel=2,
            )
        elif num_bound == 0:
            warnings.warn(
                f"{num_matches} leaf-mask matches, but no leaf was matched in >= min_views={cfg.min_views} views, so no "
                "leaf has language and text queries will find nothing: lower --pipeline.model.min-views for a scene "
                "with few views",
                RuntimeWarning,
                stacklevel=2,
            )

    # ------------------------------------------------------------------------------------------
    # checkpoints
    # ------------------------------------------------------------------------------------------
    def get_extra_state(self) -> Dict:
        state: Dict = {"version": EXTRA_STATE_VERSION}
        if self.codebook is not None:
            state["codebook"] = {k: v.detach().cpu() for k, v in self.codebook.state_dict().items()}
        for name in ("pgt_features", "leaf_embeddings", "leaf_num_views", "leaf_valid"):
            value = getattr(self, name)
            if value is not None:
                state[name] = value.detach().cpu()
        state["language_info"] = dict(self.language_info)
        state["last_fit_step"] = dict(self._last_fit_step)
        if self.config.record_stage_stats:  # a checkpoint holds every step timed so far
            self._close_stats_window()
        state["stage_stats"] = {k: dict(v) for k, v in self.stage_stats.items()}
        return state

    def set_extra_state(self, state: Dict) -> None:
        from oig_nerfstudio.model.codebook import TwoLevelCodebook

        if not isinstance(state, dict) or state.get("version") != EXTRA_STATE_VERSION:
            raise ValueError("checkpoint extra state of an unknown version: was it written by another oig-nerfstudio?")
        device = self.device
        self.codebook = None
        if "codebook" in state:
            self.codebook = TwoLevelCodebook.from_state_dict(state["codebook"]).to(device)
        for name in ("pgt_features", "leaf_embeddings", "leaf_num_views", "leaf_valid"):
            value = state.get(name)
            setattr(self, name, None if value is None else value.to(device))
        self.language_info = dict(state.get("language_info", {}))
        self._last_fit_step = dict(state.get("last_fit_step", {}))
        self.stage_stats = {k: dict(v) for k, v in state.get("stage_stats", {}).items()}

    def load_state_dict(self, dict, **kwargs):  # type: ignore[override]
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
