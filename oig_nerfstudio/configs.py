"""Method registration: ``openinsgaussian`` (LeRF-OVS setting), ``openinsgaussian-scannet``,
``openinsgaussian-lift`` (the training-free lifting path, beyond the reference) and
``openinsgaussian-fast`` (a shorter schedule, beyond the reference).

All are nerfstudio ``MethodSpecification`` objects found through the entry-point group
``nerfstudio.method_configs`` (see pyproject.toml). The ScanNet config is derived from the LeRF
one (:func:`scannet_config`), as are the lifting one (:func:`lift_config`) and the fast one
(:func:`fast_config`), not written twice.
Importing this module is cheap: the model, the datamanager and their heavy dependencies (gsplat,
SAM, open_clip) load only when a run starts.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Optional, Type

import torch
from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecayScheduler
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig as _NerfstudioExponentialDecayConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from oig_nerfstudio.data.datamanager import OIGDataManagerConfig
from oig_nerfstudio.data.dataparser import OIGDataParserConfig
from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModelConfig
from oig_nerfstudio.pipeline import OIGPipelineConfig
from oig_nerfstudio.trainer import OIGTrainerConfig


@dataclass
class ExponentialDecaySchedulerConfig(_NerfstudioExponentialDecayConfig):
    """nerfstudio's exponential decay, with learning rates kept as Python floats.

    nerfstudio's version computes them with numpy, so checkpoints hold numpy scalars, which
    ``torch.load`` refuses by default since torch 2.6 (``weights_only``): ns-eval and ns-viewer
    could then not load the checkpoint.
    """

    _target: Type = field(default_factory=lambda: FloatExponentialDecayScheduler)


class FloatExponentialDecayScheduler(ExponentialDecayScheduler):
    """ExponentialDecayScheduler (same warm-up and log-linear decay) returning Python floats."""

    def get_scheduler(self, optimizer, lr_init):
        from torch.optim import lr_scheduler

        c = self.config
        lr_final = c.lr_final if c.lr_final is not None else lr_init

        def func(step: int) -> float:
            if step < c.warmup_steps:
                if c.ramp == "cosine":
                    lr = c.lr_pre_warmup + (lr_init - c.lr_pre_warmup) * math.sin(0.5 * math.pi * min(max(step / c.warmup_steps, 0.0), 1.0))
                else:
                    lr = c.lr_pre_warmup + (lr_init - c.lr_pre_warmup) * step / c.warmup_steps
            else:
                t = min(max((step - c.warmup_steps) / (c.max_steps - c.warmup_steps), 0.0), 1.0)
                lr = math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)
            return float(lr / lr_init)

        return lr_scheduler.LambdaLR(optimizer, lr_lambda=func)


def fused_adam(params, fused: Optional[bool] = None, **kwargs) -> torch.optim.Adam:
    """``torch.optim.Adam``, fused (one kernel per step for the whole group) when every parameter is a CUDA
    float tensor and ``fused`` is not False; the same update rule as the default implementation."""
    params = list(params)
    tensors = [p for g in params for p in (g["params"] if isinstance(g, dict) else [g])]
    if fused is None:
        fused = bool(tensors) and all(t.is_cuda and t.is_floating_point() for t in tensors)
    return torch.optim.Adam(params, fused=bool(fused) or None, **kwargs)


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """Adam as nerfstudio's AdamOptimizerConfig, fused on CUDA (one kernel per optimiser step instead of a few)."""

    _target: Type = field(default_factory=lambda: fused_adam)
    fused: Optional[bool] = None
    """Fused Adam kernel: None uses it where every parameter is on CUDA, True forces it, False never."""


def _optimizers(schedule_steps: int) -> dict:
    """splatfacto's optimisers plus one for the instance features (Adam, fused on CUDA)."""
    return {
        "means": {
            "optimizer": FusedAdamOptimizerConfig(lr=1.6e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=schedule_steps),
        },
        "features_dc": {"optimizer": FusedAdamOptimizerConfig(lr=0.0025, eps=1e-15), "scheduler": None},
        "features_rest": {"optimizer": FusedAdamOptimizerConfig(lr=0.0025 / 20, eps=1e-15), "scheduler": None},
        "opacities": {"optimizer": FusedAdamOptimizerConfig(lr=0.05, eps=1e-15), "scheduler": None},
        "scales": {"optimizer": FusedAdamOptimizerConfig(lr=0.005, eps=1e-15), "scheduler": None},
        "quats": {"optimizer": FusedAdamOptimizerConfig(lr=0.001, eps=1e-15), "scheduler": None},
        "ins_feat": {"optimizer": FusedAdamOptimizerConfig(lr=0.001, eps=1e-15), "scheduler": None},
        "camera_opt": {
            "optimizer": FusedAdamOptimizerConfig(lr=1e-4, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=5e-7, max_steps=schedule_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
        "bilateral_grid": {
            "optimizer": FusedAdamOptimizerConfig(lr=2e-3, eps=1e-15),
            "scheduler": ExponentialDecaySchedulerConfig(
                lr_final=1e-4, max_steps=schedule_steps, warmup_steps=1000, lr_pre_warmup=0
            ),
        },
    }


def lerf_config() -> TrainerConfig:
    """The LeRF-OVS setting: densification on (stopped at 15k, the official code's), 70k steps (30k/40k/50k/70k);
    per-scene settings through ``--pipeline.model.scene-preset`` (figurines, teatime, ramen, waldo_kitchen)."""
    model = OpenInsGaussianModelConfig()
    return OIGTrainerConfig(  # checks --data and the weights before ns-train writes a run folder
        method_name="openinsgaussian",
        steps_per_eval_image=500,
        steps_per_eval_batch=0,
        steps_per_save=5000,
        steps_per_eval_all_images=100000,
        max_num_iterations=model.fine_end_step,
        mixed_precision=False,
        pipeline=OIGPipelineConfig(
            datamanager=OIGDataManagerConfig(dataparser=OIGDataParserConfig(), cache_images_type="uint8"),
            model=model,
        ),
        optimizers=_optimizers(model.rgb_end_step),
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
        # trains where it is run: the CUDA GPU if there is one, else the CPU (reference rasterizer)
        machine=MachineConfig(device_type="cuda" if torch.cuda.is_available() else "cpu"),
    )


def scannet_config(base: TrainerConfig) -> TrainerConfig:
    """The ScanNet protocol, derived from ``base``: Gaussian i stays initial point i.

    Coordinates frozen; no densification, culling, opacity reset or reordering; images at half
    resolution; 90k steps with stages at 30k/50k/70k; leaves seen in 2 views are kept; all SAM
    levels merged (the official scripts pass level 0 on ScanNet); k2 = 5.
    """
    cfg = copy.deepcopy(base)
    cfg.method_name = "openinsgaussian-scannet"
    m = cfg.pipeline.model
    m.freeze_coordinates = True
    m.densify = False
    m.rgb_end_step, m.instance_end_step, m.coarse_end_step, m.fine_end_step = 30000, 50000, 70000, 90000
    m.position_weight = 1.0
    m.fine_clusters = 5
    m.min_views = 2
    cfg.max_num_iterations = m.fine_end_step
    dm = cfg.pipeline.datamanager
    dm.camera_res_scale_factor = 0.5
    dm.mask_level = "all"
    return cfg


def lift_config(base: TrainerConfig) -> TrainerConfig:
    """The training-free lifting path (beyond the reference), derived from ``base``: the RGB stage, then the
    SAM masks lifted onto its Gaussians by their blending weights, instances from masks that agree across
    views, and language by attention over each instance's masks (``model.mode = "lift"``,
    :mod:`oig_nerfstudio.model.lifting`); no gradient step after the RGB stage. With
    ``--pipeline.model.pretrained-gaussians`` (a 3DGS .ply or a splatfacto checkpoint) the run is one step
    that trains nothing, then the lifting."""
    cfg = copy.deepcopy(base)
    cfg.method_name = "openinsgaussian-lift"
    cfg.pipeline.model.mode = "lift"
    cfg.max_num_iterations = cfg.pipeline.model.rgb_end_step
    return cfg


FAST_SCHEDULE = {
    # the four stages' lengths: 7k RGB steps (3DGS's early evaluation point), the three instance stages at a
    # fifth of the reference's 10k / 10k / 20k
    "rgb_end_step": 7000,
    "instance_end_step": 9000,
    "coarse_end_step": 11000,
    "fine_end_step": 15000,
    # densification (reference: to 15k of 30k): to 4k, so that one opacity reset (every 3k) is followed by
    # 1k steps of densification and the last 3k steps only refine
    "stop_split_at": 4000,
    "resolution_schedule": 1000,  # full resolution from step 2k (splatfacto: 3k per halving, full from 6k)
    "sh_degree_interval": 500,  # degree 3 from step 1.5k (splatfacto: 3k)
    # the instance and codebook stages' intervals at a fifth of the reference's
    "contrast_rank_switch_step": 1000,
    "coarse_update_every": 40,
    "fine_update_every": 10,
    "fine_root_every": 60,  # 64 roots x 60 steps fit the 4k fine steps, as 64 x 300 fit the reference's 20k
}
"""The model settings of ``openinsgaussian-fast`` (:func:`fast_config`); every other setting is the LeRF one's."""

FAST_INSTANCE_LR = 0.005
"""The instance features' learning rate in ``openinsgaussian-fast``: the reference's 0.001 times five, for a fifth of
its steps."""

FAST_MASK_EVERY = 2
"""``openinsgaussian-fast`` gives masks to every second training view only (``datamanager.mask_every``): SAM, not the
training, bounds a short schedule's time to answer, and half the views keep it beside the 7k-step RGB stage."""


def fast_config(base: TrainerConfig) -> TrainerConfig:
    """A shorter schedule (beyond the reference), derived from ``base``: 15k steps instead of 70k, the same stages in
    the same order (:data:`FAST_SCHEDULE`), the means' learning-rate decay over the shorter RGB stage, a larger
    learning rate for the instance features (:data:`FAST_INSTANCE_LR`) and masks on every second training view
    (:data:`FAST_MASK_EVERY`). The standard ``ns-eval`` keys keep their rules; docs/benchmarks.md holds its time
    and its quality beside the default schedule's."""
    cfg = copy.deepcopy(base)
    cfg.method_name = "openinsgaussian-fast"
    m = cfg.pipeline.model
    for name, value in FAST_SCHEDULE.items():
        setattr(m, name, value)
    cfg.max_num_iterations = m.fine_end_step
    cfg.steps_per_save = 2500
    cfg.optimizers = _optimizers(m.rgb_end_step)
    cfg.optimizers["ins_feat"]["optimizer"].lr = FAST_INSTANCE_LR
    cfg.pipeline.datamanager.mask_every = FAST_MASK_EVERY
    return cfg


openinsgaussian = MethodSpecification(
    config=lerf_config(),
    description="OpenInsGaussian (ICCV 2025): open-vocabulary instance segmentation of 3D Gaussians (LeRF-OVS setting)",
)

openinsgaussian_scannet = MethodSpecification(
    config=scannet_config(lerf_config()),
    description="OpenInsGaussian, ScanNet protocol: frozen initial points, no densification, half-resolution images",
)

openinsgaussian_lift = MethodSpecification(
    config=lift_config(lerf_config()),
    description="OpenInsGaussian's language on a training-free lifting of the masks onto the RGB Gaussians (no codebook)",
)

openinsgaussian_fast = MethodSpecification(
    config=fast_config(lerf_config()),
    description="OpenInsGaussian on a 15k-step schedule (beyond the reference's 70k), masks on every second view",
)
