"""The pipeline: nerfstudio's VanillaPipeline, plus the open-vocabulary metrics in ``ns-eval``.

``ns-eval --load-config .../config.yml`` reports, next to nerfstudio's RGB metrics (PSNR, SSIM,
LPIPS where its weights exist), the LeRF-OVS metrics ``lerf_ovs_miou``, ``lerf_ovs_macc@0.25``,
``lerf_ovs_macc@0.5`` with the per-frame, per-query IoUs (``per_query``), and, where per-point
ground truth exists and Gaussian i is initial point i, the ScanNet point-level ``scannet*_miou`` /
``scannet*_macc``. ``--render-output-path`` also saves predicted and ground-truth masks side by side.
Problems with the labels (malformed files, frames without a camera, categories without a text
embedding) are printed and listed under ``open_vocab_problems``; the rest still evaluates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Type

from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.eval.open_vocab import OpenVocabEvalConfig


@dataclass
class OIGPipelineConfig(VanillaPipelineConfig):
    """VanillaPipeline whose eval also reports the open-vocabulary metrics."""

    _target: Type = field(default_factory=lambda: OIGPipeline)
    open_vocab_eval: OpenVocabEvalConfig = field(default_factory=OpenVocabEvalConfig)
    """LeRF-OVS and ScanNet metrics reported by ns-eval."""


class OIGPipeline(VanillaPipeline):
    """VanillaPipeline whose eval also reports the open-vocabulary metrics (see module docstring)."""

    config: OIGPipelineConfig

    def __init__(self, config: OIGPipelineConfig, *args, **kwargs):
        super().__init__(config, *args, **kwargs)
        self.model.set_datamanager(self.datamanager)  # masks, embeddings, data folder (viewer, queries, eval)

    def get_average_eval_image_metrics(self, step: Optional[int] = None, output_path: Optional[Path] = None,
                                       get_std: bool = False):
        metrics = {}
        if self.datamanager.eval_dataset is not None and len(self.datamanager.eval_dataset) > 0:
            metrics.update(super().get_average_eval_image_metrics(step, output_path, get_std))
        else:
            CONSOLE.log("[yellow]No eval images in this split: RGB metrics skipped (use a larger scene or eval-mode)")
        metrics.update(self.open_vocab_metrics(output_path))
        return metrics

    def open_vocab_metrics(self, output_path: Optional[Path] = None) -> dict:
        """LeRF-OVS and ScanNet metrics (whichever this scene has ground truth for)."""
        from oig_nerfstudio.eval.open_vocab import evaluate_lerf_ovs, evaluate_scannet

        cfg = self.config.open_vocab_eval
        metrics, problems = {}, []
        if cfg.lerf_ovs:
            res = evaluate_lerf_ovs(self, cfg, output_path)
            metrics.update(res.metrics)
            problems += res.problems
        if cfg.scannet:
            res = evaluate_scannet(self, cfg)
            metrics.update(res.metrics)
            problems += res.problems
        for p in problems:
            CONSOLE.log(f"[yellow]{p}")
        if problems:
            metrics["open_vocab_problems"] = problems
        return metrics
