"""The training schedule of OpenInsGaussian (docs/method.md, "RGB stage" to "Codebook"): which stage a step belongs to.

Stages, in order: ``rgb`` (3DGS photometric training), ``instance`` (6-D instance features with
the intra-mask smoothing and inter-mask contrastive losses, geometry and colour frozen),
``coarse`` (coarse codebook + pseudo-ground-truth loss), ``fine`` (fine codebook + the same loss),
then ``done`` (association and aggregation have run; nothing trains).

Boundaries are absolute training steps, like the reference scripts' ``--start_ins_feat_iter``
etc. Starting from pretrained Gaussians skips the RGB stage: every boundary moves earlier by
``rgb_end`` so that training begins with the instance stage at step 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Stage = Literal["rgb", "instance", "coarse", "fine", "done"]
STAGES = ("rgb", "instance", "coarse", "fine", "done")


@dataclass(frozen=True)
class StageSchedule:
    """Stage boundaries as absolute steps: [0, rgb_end) rgb, [rgb_end, instance_end) instance, ..."""

    rgb_end: int
    instance_end: int
    coarse_end: int
    fine_end: int

    def __post_init__(self) -> None:
        b = (0, self.rgb_end, self.instance_end, self.coarse_end, self.fine_end)
        if any(x > y for x, y in zip(b, b[1:])):
            raise ValueError(
                "stage boundaries must be non-decreasing: rgb_end <= instance_end <= coarse_end <= fine_end, "
                f"got {b[1:]}"
            )

    def skip_rgb(self) -> "StageSchedule":
        """The same schedule with the RGB stage removed (pretrained Gaussians)."""
        s = self.rgb_end
        return StageSchedule(0, self.instance_end - s, self.coarse_end - s, self.fine_end - s)

    def stage_at(self, step: int) -> Stage:
        """The stage that training step ``step`` belongs to."""
        if step < self.rgb_end:
            return "rgb"
        if step < self.instance_end:
            return "instance"
        if step < self.coarse_end:
            return "coarse"
        if step < self.fine_end:
            return "fine"
        return "done"

    def start_of(self, stage: Stage) -> int:
        """First step of a stage."""
        return {
            "rgb": 0,
            "instance": self.rgb_end,
            "coarse": self.instance_end,
            "fine": self.coarse_end,
            "done": self.fine_end,
        }[stage]

    @property
    def total_steps(self) -> int:
        """Number of training steps the whole schedule needs."""
        return self.fine_end
