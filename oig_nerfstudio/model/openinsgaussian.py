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
  :mod:`~oig_nerfstudio.model.association`, its per-leaf reference in
  :mod:`~oig_nerfstudio.model.association_reference`, the mask votes in :mod:`~oig_nerfstudio.model.mask_votes`,
  the core rescue in :mod:`~oig_nerfstudio.model.rescue`, attention aggregation in
  :mod:`~oig_nerfstudio.model.aggregation`), run by the pipeline at the schedule's end;
- the codebook stages' per-step work (pseudo ground truth, reassignments, the learning-rate drop) and their
  training render and L_p (quantised features, scale augmentation, the current root alone):
  :mod:`~oig_nerfstudio.model.codebook_stages`, mixed into the model;
- the model's settings (every config field) and the per-scene presets:
  :mod:`~oig_nerfstudio.model.openinsgaussian_config`; :class:`OpenInsGaussianModelConfig` here adds the model
  class;
- what a checkpoint holds besides the Gaussians, and the NaN checks when one is loaded:
  :mod:`~oig_nerfstudio.model.checkpoint_state`, mixed into the model;
- the stage schedule: :mod:`~oig_nerfstudio.model.schedule`; the per-stage timings:
  :mod:`~oig_nerfstudio.model.stage_stats`;
- the training-free lifting path (``mode = "lift"``, beyond the reference: the RGB stage, then the masks
  lifted onto the Gaussians instead of stages 1-2): :mod:`~oig_nerfstudio.model.lifting`.

The rendered instance feature of a Gaussian is ``(normalize(f) + 1) / 2`` (in [0, 1]^6, as
OpenGaussian renders it); it is alpha-blended in the same rasterization pass as colour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type, Union

import torch
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.scene_box import OrientedBox
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.engine.optimizers import Optimizers
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, num_sh_bases, random_quat_tensor
from nerfstudio.utils.colors import get_color
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.model import eval_outputs as viewer_outputs
from oig_nerfstudio.model import instance_losses as il
from oig_nerfstudio.model import rendering
from oig_nerfstudio.model.checkpoint_state import CheckpointState
from oig_nerfstudio.model.codebook_stages import CodebookStages
from oig_nerfstudio.model.frozen_geometry import FrozenGeometryCache, build_view_geometry, render_cached
from oig_nerfstudio.model.gaussian_io import GAUSSIAN_KEYS, load_gaussians, transform_gaussians
from oig_nerfstudio.model.instance_features import half_normalized
from oig_nerfstudio.model.openinsgaussian_config import OpenInsGaussianSettings, apply_scene_preset
from oig_nerfstudio.model.rendering import camera_intrinsics, get_viewmat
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
STAGE_TITLES_LIFT = {"done": "lifting (masks onto the Gaussians, instances, language binding; no training)"}
"""The stage-change log line's names in the lifting mode."""


@dataclass
class OpenInsGaussianModelConfig(OpenInsGaussianSettings):
    """OpenInsGaussian: splatfacto plus instance features, a two-level codebook and language binding."""

    _target: Type = field(default_factory=lambda: OpenInsGaussianModel)


def _lpips_weights_available() -> bool:
    """Whether torchvision's AlexNet weights (needed by LPIPS) are already on disk."""
    try:
        from torchvision.models import AlexNet_Weights

        name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
        return (Path(torch.hub.get_dir()) / "checkpoints" / name).exists()
    except Exception:
        return False


class OpenInsGaussianModel(CheckpointState, CodebookStages, SplatfactoModel):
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
        if cfg.mode not in ("codebook", "lift"):
            raise ValueError(f"mode must be 'codebook' or 'lift', got {cfg.mode!r}")
        if cfg.mode == "lift":  # the RGB stage, then the lifting at its last step: no codebook stages
            r = cfg.rgb_end_step
            schedule = StageSchedule(r, r, r, r)
        else:
            schedule = StageSchedule(cfg.rgb_end_step, cfg.instance_end_step, cfg.coarse_end_step, cfg.fine_end_step)
        self.schedule = schedule.skip_rgb() if cfg.pretrained_gaussians is not None else schedule
        if getattr(cfg, "official_run", None) is not None:  # every stage ran in the official code (model/official_run.py)
            if cfg.mode == "lift":
                raise ValueError("--pipeline.model.official-run loads an official run's instance features and codebook, "
                                 "--pipeline.model.mode lift replaces them by a lifting: use one or the other (to lift "
                                 "the official Gaussians, pass their point cloud as --pipeline.model.pretrained-gaussians)")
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
        self.gaussian_mask_votes: Optional[Tensor] = None  # [N, 2] int32 (mask_votes.MASK_VOTE_COLUMNS)
        self.lift_matches: Optional[Tensor] = None  # [K, 3] (leaf, view, mask) of a lifted run (model/lifting.py)
        self.lift_info: Dict = {}
        self.language_info: Dict = {}
        self._last_fit_step: Dict[str, int] = {}
        self.query_state = None  # set by oig_nerfstudio.query when a text query is active
        self.query_controls = QueryControls(self)  # viewer text box, threshold, status (no parameters)
        self.stats = StageStats(cfg.record_stage_stats, self._clock)
        self.frozen_cache = FrozenGeometryCache(int(cfg.frozen_geometry_cache_gb * 2**30))
        self._logged_stage: Optional[str] = None
        # per-step work kept off the host-device path: each training view's camera matrices per resolution and
        # mask layout, the constant background and zero, and how often the trainer logs metrics (None: every step)
        self._view_cache: Dict[Tuple[int, int], Tuple[Tensor, Tensor, int, int]] = {}
        self._constants: Dict[Tuple[str, str], Tensor] = {}
        self._mask_layouts: Dict[Tuple[int, str], Tuple[Tuple, Optional[Tensor], il.MaskLayout]] = {}
        self.metrics_every: Optional[int] = None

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
        return half_normalized(f)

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
        """A camera's world-to-camera matrix [1, 4, 4], intrinsics [1, 3, 3] and size at the stage's resolution.

        The camera is never modified. A training view with fixed poses (no camera optimiser) is computed once
        per resolution and kept (``_view_cache``): the host-device copies and size reads of building it would
        otherwise stall every step."""
        scale_fac = self._get_downscale_factor()
        key = None
        if self.training and self.config.camera_optimizer.mode == "off" and camera.metadata and "cam_idx" in camera.metadata:
            key = (int(camera.metadata["cam_idx"]), scale_fac)
            hit = self._view_cache.get(key)
            if hit is not None:
                return hit
        c2w = self.camera_optimizer.apply_to_camera(camera) if self.training else camera.camera_to_worlds
        viewmat = get_viewmat(c2w.to(self.device))
        K, W, H = camera_intrinsics(camera, 1.0 / scale_fac)
        view = (viewmat, K.to(self.device), W, H)
        if key is not None:
            self._view_cache[key] = view
        return view

    def _uses_frozen_geometry(self, camera: Cameras) -> bool:
        """Whether a training render can reuse the view's cached geometry: a stage that renders over it
        (:meth:`stage_uses_frozen_geometry`; a stage that never does renders uncached, so its own pseudo ground
        truth does not fill the cache again), fixed cameras, a known view index."""
        return (
            self.training
            and self.stage_uses_frozen_geometry(self.stage)
            and self.config.frozen_geometry_cache_gb > 0
            and self.config.camera_optimizer.mode == "off"
            and self.crop_box is None
            and camera.metadata is not None
            and "cam_idx" in camera.metadata
        )

    def stage_uses_frozen_geometry(self, stage: Stage) -> bool:
        """Whether a training stage's renders can use the frozen-geometry cache: the instance and coarse stages,
        and the fine stage where it renders all Gaussians (``fine_root_every <= 0`` or another ``fine_loss``) or
        renders its root over the cached views (``fine_root_over_cache``, an option: the root's members at their
        opacity and the other Gaussians at zero)."""
        if stage in ("instance", "coarse"):
            return True
        if stage == "fine":
            one_root = self.config.fine_loss == "root_l2" and int(self.config.fine_root_every) > 0
            return not one_root or bool(self.config.fine_root_over_cache)
        return False

    def render_frozen(self, camera: Cameras, channels: Dict[str, Tensor],
                      weights: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """Render per-Gaussian channels over the view's cached projection and tile sort (the same values as
        :meth:`render` with ``rgb=False``; see :mod:`~oig_nerfstudio.model.frozen_geometry`). ``weights`` [N]
        scale the opacities: a subset's 0/1 membership renders the subset alone (:meth:`render` with ``subset``)."""
        view = int(camera.metadata["cam_idx"])
        p = self.gauss_params
        key = (self.num_points, p["means"].data_ptr(), str(self.device))

        def build():
            viewmat, K, W, H = self._view(camera)
            return build_view_geometry(
                self.backend, p["means"].detach(), p["quats"].detach(), torch.exp(p["scales"].detach()),
                torch.sigmoid(p["opacities"].detach()).squeeze(-1), viewmat, K, W, H, self.config.rasterize_mode,
                near_plane=self.scene_near_plane(),
            )

        geom = self.frozen_cache.get(view, key, build)
        names = list(channels)
        render, alpha = render_cached(self.backend, geom, rendering.join_channels([channels[k] for k in names]),
                                      weights)
        self.last_size = (geom.height, geom.width)
        return {"accumulation": alpha, **rendering.split_channels(render, names, [channels[k].shape[-1] for k in names])}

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
            subset: optional bool [N], or ascending unique indices: render only these Gaussians.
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
            # ascending indices (what a mask selects, in the same order): one host sync for a mask, none for indices
            idx = sel.nonzero().squeeze(1) if sel.dtype == torch.bool else sel
            means, scales, quats, opac = (t.index_select(0, idx) for t in (means, scales, quats, opac))
            if rgb:  # the colour's coefficients only where colour is rendered
                fdc, frest = fdc.index_select(0, idx), frest.index_select(0, idx)
            channels = {k: v.index_select(0, idx) for k, v in channels.items()}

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
            colors = rendering.join_channels(pieces)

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
            near_plane=self.scene_near_plane(),
            far_plane=1e10,
            render_mode=render_mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=self.config.use_absgrad and train_geometry,
            rasterize_mode=self.config.rasterize_mode,
        )
        # squeezed as a view (its backward copies nothing; a select's would)
        image, alpha = render.squeeze(0), alpha.squeeze(0)
        out: Dict[str, Tensor] = {"accumulation": alpha, "info": info, **rendering.split_channels(image, names, sizes)}
        if depth:
            d = image[..., -1:]
            out["depth"] = torch.where(alpha > 0, d, d.detach().max())
        if "rgb" in out:
            bg = background if background is not None else self.background_color.to(self.device)
            out["rgb"] = torch.clamp(out["rgb"] + (1 - alpha) * bg, 0.0, 1.0)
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
            return self._rgb_loss_dict(outputs, batch)
        if stage == "done":  # past the schedule (an official run's only step): no gradient reaches any parameter
            return {"no_training": torch.zeros((), device=self.device, requires_grad=True)}
        feat = outputs["instance_feature"]
        mask = self._batch_mask(batch, feat.shape[:2])
        if mask is None:
            raise KeyError(
                "the batch has no 'ins_mask': the instance stages need the openinsgaussian datamanager, which supplies "
                "SAM masks per training image"
            )
        if stage == "instance":  # (the losses keep a graph of their own for a view without masks)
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
                contrast_normalization=cfg.contrast_loss_normalization, pixelless_ids=cfg.instance_pixelless_ids,
                layout=self._mask_layout(batch, mask),
            )
            return {"smooth_loss": cfg.smooth_loss_weight * ls, "contrast_loss": cfg.contrast_loss_weight * lc}
        zero = feat.sum() * 0.0  # keeps a graph even for a view without masks
        return self._codebook_loss(stage, feat, mask, outputs, batch, zero)

    def _mask_layout(self, batch: Dict, mask: Tensor) -> Optional[il.MaskLayout]:
        """The slots of a training view's mask map (:func:`~oig_nerfstudio.model.instance_losses.mask_layout`),
        made once per view and kept while the datamanager's masks stay the same (its ``ins_mask_generation``;
        without one, while it hands out the same tensor); None outside training."""
        view, source = batch.get("image_idx"), batch.get("ins_mask")
        if not self.training or view is None or source is None:
            return None
        generation = batch.get("ins_mask_generation")
        # the tensor itself stays referenced beside its id, so the id cannot be reused by another tensor meanwhile
        token = ("generation", int(generation)) if generation is not None else ("tensor", id(source))
        key = (int(view), self.config.instance_pixelless_ids)
        hit = self._mask_layouts.get(key)
        if (hit is None or hit[0] != token or hit[2].shape != tuple(mask.shape)
                or hit[2].counts_all.device != mask.device):
            hit = self._mask_layouts[key] = (token, source if generation is None else None,
                                             il.mask_layout(mask, self.config.instance_pixelless_ids))
        return hit[2]

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        """Training metrics (logged as plain numbers): PSNR in the RGB stage, the Gaussian count always. During
        training the PSNR is computed only at the steps the trainer logs (``metrics_every``, its steps-per-log)."""
        if "rgb" not in outputs:  # the instance and codebook stages render no colour
            return {"gaussian_count": self.num_points}
        if self.training and self.metrics_every and self.step % self.metrics_every != 0:
            return {"gaussian_count": self.num_points}
        return super().get_metrics_dict({**outputs, "rgb": outputs["rgb"].detach()}, batch)

    def _constant(self, name: str, make) -> Tensor:
        """A constant tensor made once per device (read-only: never modify it)."""
        key = (name, str(self.device))
        value = self._constants.get(key)
        if value is None:
            value = self._constants[key] = make().to(self.device)
        return value

    def _get_background_color(self) -> Tensor:
        """splatfacto's background; the constant ones are made once rather than at every step."""
        if self.config.background_color in ("white", "black"):
            return self._constant(f"background_{self.config.background_color}", lambda: super(
                OpenInsGaussianModel, self)._get_background_color())
        return super()._get_background_color()

    def _rgb_loss_dict(self, outputs, batch) -> Dict[str, Tensor]:
        """splatfacto's RGB loss, (1 - lambda) L1 + lambda (1 - SSIM), the same numbers without its per-step
        host-to-device copy (its zero ``scale_reg`` is a tensor made on the host at every step)."""
        cfg = self.config
        gt_img = self.composite_with_background(self.get_gt_img(batch["image"]), outputs["background"])
        pred_img = outputs["rgb"]
        if "mask" in batch:  # as splatfacto: masked parts of both images set to black
            mask = self._downscale_if_required(batch["mask"]).to(self.device)
            gt_img, pred_img = gt_img * mask, pred_img * mask
        l1 = torch.abs(gt_img - pred_img).mean()
        simloss = 1 - self.ssim(gt_img.permute(2, 0, 1)[None, ...], pred_img.permute(2, 0, 1)[None, ...])
        if cfg.use_scale_regularization and self.step % 10 == 0:
            scale_exp = torch.exp(self.scales)
            ratio = scale_exp.amax(dim=-1) / scale_exp.amin(dim=-1)
            scale_reg = 0.1 * (torch.clamp_min(ratio, cfg.max_gauss_ratio) - cfg.max_gauss_ratio).mean()
        else:
            scale_reg = self._constant("zero", lambda: torch.tensor(0.0))
        loss_dict = {"main_loss": (1 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * simloss, "scale_reg": scale_reg}
        if self.training:
            self.camera_optimizer.get_loss_dict(loss_dict)
            if cfg.use_bilateral_grid:
                from nerfstudio.model_components.lib_bilagrid import total_variation_loss

                loss_dict["tv_loss"] = 10 * total_variation_loss(self.bil_grids.grids)
        return loss_dict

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
            logging = getattr(attrs.trainer.config, "logging", None)
            self.metrics_every = max(1, int(getattr(logging, "steps_per_log", 1)))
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
            self.record_frozen_cache_figures()  # the stage that ends
            if self._logged_stage is not None or step > 0:
                titles = {**STAGE_TITLES, **STAGE_TITLES_LIFT} if self.config.mode == "lift" else STAGE_TITLES
                CONSOLE.log(f"Step {step}: {titles.get(stage, stage)} starts")
            self._logged_stage = stage
            if not self.stage_uses_frozen_geometry(stage):
                self.frozen_cache.clear()  # nothing renders over it any more: its memory goes back to the stage
        self.stats.begin_step(stage, self.device, self.language_info)

    def record_frozen_cache_figures(self) -> None:
        """Adds the frozen-geometry cache's figures for the stage timed now to its ``stage_stats`` entry (views
        held, GB, renders served from the cache and renders that built their view, counted since this process
        entered the stage: a resumed stage counts from the resume), then restarts the counts."""
        cache, stage = self.frozen_cache, self.stats.stages.get(self.stats.current_stage or "")
        if stage is not None and cache.budget_bytes > 0 and (cache.hits or cache.misses):
            stage.update({f"frozen_cache_{k}": v for k, v in cache.summary().items()})
        cache.hits = cache.misses = 0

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


    def update_to_step(self, step: int) -> None:
        self.step = step
