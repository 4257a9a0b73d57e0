"""The settings of a synthetic scene (``oig-synthetic``), light on purpose (the standard library only).

:class:`SyntheticSceneConfig` is what ``oig-synthetic`` parses and checks before torch is imported;
:func:`oig_nerfstudio.synthetic.scene.make_synthetic_scene` generates the scene it describes (see
:mod:`oig_nerfstudio.synthetic.scene` for the layout it writes).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Literal, Optional, Tuple

SHAPES: Tuple[str, ...] = (
    "sphere",
    "box",
    "cylinder",
    "cone",
    "ellipsoid",
    "capsule",
    "pyramid",
    "hexagonal_prism",
)
"""Analytically ray-traceable shapes; a scene uses each at most once."""

MAX_OBJECTS = len(SHAPES)
"""The most objects a scene holds (one per shape)."""


@dataclass
class SyntheticSceneConfig:
    """Generate a synthetic scene with known ground truth (stand-in embeddings, not CLIP features)."""

    output: Path
    """Folder to write the scene into (created; must be empty unless --overwrite)."""
    num_objects: int = 4
    """Number of objects K (1-8), each a different shape and class."""
    object_scale: float = 1.0
    """Size factor of every object, positions kept (0.5 with 8 objects: a layout of many small objects)."""
    walls: bool = False
    """Add walls on the floor's edges (one instance "wall", id K+1; seen from inside only, never hiding the objects)."""
    num_views: int = 24
    """Number of camera views on a ring/hemisphere band around the objects."""
    width: int = 96
    """Image width in pixels (realistic benchmark: 1920)."""
    height: int = 72
    """Image height in pixels (realistic benchmark: 1080)."""
    num_points: int = 3000
    """Size of the seed point cloud sampled on visible surfaces (realistic: 1e5-1e6)."""
    seed: int = 0
    """Random seed: fixes shapes, layout, cameras, points and embeddings."""
    embedding_dim: int = 64
    """Dimension D of the stand-in embeddings (the real CLIP ConvNeXt-B dimension is 640)."""
    embedding_noise: float = 0.3
    """Expected norm of the Gaussian noise added to a mask's unit class vector (per-component std = noise / sqrt(D))."""
    corrupt_fraction: float = 0.0
    """Share of all (view, mask) rows whose embedding is a wrong class's vector (listed in corrupted.json)."""
    context_mix: float = 0.35
    """Share of the view's other classes blended into the stand-in context features (_context.npy)."""
    label_every: int = 4
    """Write LeRF-OVS polygon labels for every n-th frame (frames 0, n, 2n, ...)."""
    min_label_area: int = 10
    """Connected pieces of an object mask smaller than this many pixels get no label polygon."""
    labels_output: Optional[Path] = None
    """Write the labels to <labels_output>/<output's name>/, with gt/<frame>/<category>.jpg mask images (the LeRF-OVS release's layout), not to label/."""
    layout: Literal["nerfstudio", "colmap"] = "nerfstudio"
    """Camera file layout: nerfstudio transforms.json, or COLMAP text model in sparse/0."""
    image_format: Literal["png", "jpg"] = "png"
    """Image file format (jpg is written at quality 95)."""
    device: str = "cpu"
    """Torch device for ray casting: "cpu" or "cuda" (or "cuda:N")."""
    cpu_threads: int = 1
    """Torch CPU threads while generating on CPU (1: fastest for tiny scenes and shared machines; 0: torch default)."""
    scene_name: str = "synthetic"
    """Scene name recorded in scene.json."""
    overwrite: bool = False
    """Replace the generator's files if the output folder is not empty."""
    progress: bool = True
    """Show a progress bar over views."""

    def __post_init__(self) -> None:
        self.output = Path(self.output)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError, saying what to change, on parameters that cannot make a scene."""
        problems = []
        if not 1 <= self.num_objects <= MAX_OBJECTS:
            problems.append(
                f"num_objects={self.num_objects}: choose 1 to {MAX_OBJECTS} (each object has its own shape)."
            )
        for name in ("num_views", "width", "height", "num_points", "label_every"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name}={getattr(self, name)}: must be a positive integer.")
        if self.width < 8 or self.height < 8:
            problems.append(f"image size {self.width}x{self.height}: use at least 8x8 pixels.")
        if not (0.05 <= self.object_scale <= 1.5):
            problems.append(f"object_scale={self.object_scale}: choose 0.05 to 1.5 (objects must not overlap).")
        if self.embedding_dim < 2:
            problems.append(f"embedding_dim={self.embedding_dim}: use at least 2 (64 for tests, 640 like CLIP).")
        if not (self.embedding_noise >= 0 and math.isfinite(self.embedding_noise)):
            problems.append(f"embedding_noise={self.embedding_noise}: must be a finite number >= 0.")
        if not 0.0 <= self.corrupt_fraction <= 1.0:
            problems.append(f"corrupt_fraction={self.corrupt_fraction}: must lie in [0, 1].")
        if not 0.0 <= self.context_mix < 1.0:
            problems.append(f"context_mix={self.context_mix}: must lie in [0, 1).")
        if self.cpu_threads < 0:
            problems.append(f"cpu_threads={self.cpu_threads}: use 0 (torch default) or a positive count.")
        if self.min_label_area < 1:
            problems.append(f"min_label_area={self.min_label_area}: must be >= 1 pixel.")
        if self.layout not in ("nerfstudio", "colmap"):
            problems.append(f"layout={self.layout!r}: choose 'nerfstudio' or 'colmap'.")
        if self.image_format not in ("png", "jpg"):
            problems.append(f"image_format={self.image_format!r}: choose 'png' or 'jpg'.")
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            problems.append(f"device={self.device!r}: choose 'cpu' or 'cuda'.")
        if problems:
            raise ValueError("Invalid synthetic scene config:\n  " + "\n  ".join(problems))

    def to_json(self) -> Dict[str, Any]:
        """The config as JSON-serialisable dict (paths as strings)."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}


__all__ = ["MAX_OBJECTS", "SHAPES", "SyntheticSceneConfig"]
