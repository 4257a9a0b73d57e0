"""Ground-truth instance masks of a scene (``gt_masks.npz``), as the ``gt`` mask source reads them.

The file holds ``masks`` uint8 [V, H, W] (instance id per pixel, :data:`MASK_BACKGROUND` where no
surface is hit) and ``names`` [V] (the image file names). The synthetic scene generator
(:mod:`oig_nerfstudio.synthetic.scene`) writes it; the datamanager (``mask_source="gt"``) and the
synthetic ground truth (:mod:`oig_nerfstudio.synthetic.ground_truth`) read it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np

MASK_BACKGROUND = 255
"""Value of ``gt_masks.npz`` pixels where no surface is hit."""


def read_gt_masks(path: Path) -> Dict[str, np.ndarray]:
    """``gt_masks.npz`` as image stem -> uint8 [H, W] instance map (``MASK_BACKGROUND`` = no surface).

    The stacked array is decompressed once: indexing ``np.load(...)["masks"]`` per frame would decompress
    the whole [V, H, W] array again for every frame, which dominates for many large views.
    """
    with np.load(path, allow_pickle=False) as z:
        masks, names = z["masks"], z["names"]
    if masks.ndim != 3 or len(names) != len(masks):
        raise ValueError(f"{path}: expected masks [V, H, W] and V names, got {masks.shape} and {len(names)} names; "
                         "regenerate the scene with oig-synthetic")
    return {Path(str(n)).stem: masks[i] for i, n in enumerate(names)}


__all__ = ["MASK_BACKGROUND", "read_gt_masks"]
