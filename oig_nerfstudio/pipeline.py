"""The pipeline: nerfstudio's VanillaPipeline, plus LeRF-OVS evaluation in ``ns-eval``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig


@dataclass
class OIGPipelineConfig(VanillaPipelineConfig):
    """VanillaPipeline whose eval also reports the open-vocabulary metrics."""

    _target: Type = field(default_factory=lambda: OIGPipeline)


class OIGPipeline(VanillaPipeline):
    """VanillaPipeline whose eval also reports the open-vocabulary metrics."""

    def __init__(self, config: OIGPipelineConfig, *args, **kwargs):
        super().__init__(config, *args, **kwargs)
        self.model.set_datamanager(self.datamanager)  # masks, embeddings, data folder (viewer, queries, eval)
