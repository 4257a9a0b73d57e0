"""The LeRF-OVS release's ground-truth mask images, read as the official evaluation reads them.

Beside the label JSONs, the release's label folder may hold one grey-level image per annotated frame
and category::

    label/<scene>/frame_00041.json           polygons (read by :mod:`oig_nerfstudio.eval.lerf_ovs`)
    label/<scene>/gt/frame_00041/<category>.jpg

OpenGaussian's ``scripts/compute_lerf_iou.py`` (which OpenInsGaussian's ``evaluate_lerf.sh`` runs) scores
against these images: ``load_image_as_binary`` keeps the pixels whose value exceeds 10, and the categories
of a frame are the image names of its folder. The images come from LangSplat's evaluation
(``eval/evaluate_iou_loc.py``: the polygons filled as :func:`~oig_nerfstudio.eval.lerf_ovs.rasterize_polygons`
fills them, saved by ``cv2.imwrite`` as 0 / 255 JPEG at quality 95). The threshold absorbs JPEG's ringing:
such an image comes back with values a little above 0 near the mask's edges and a little below 255 inside
them; at quality 95 the pixels above 10 are exactly the polygons' (``tests/test_lerf_gt_images.py``).
``--pipeline.open-vocab-eval.lerf-gt-masks`` chooses: ``auto`` (the images where a frame has them, else its
polygons), ``images`` (only frames with images) or ``polygons``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

GT_IMAGE_THRESHOLD = 10
"""A mask image's pixel belongs to the category when its grey value exceeds this (the reference's threshold)."""
GT_FOLDER = "gt"
"""The folder of mask images inside a scene's label folder."""
GT_SUFFIXES = (".jpg",)
"""The mask images' extensions the reference lists (``f.endswith('.jpg')``)."""


def gt_image_folder(label_dir: Path, stem: str) -> Optional[Path]:
    """``label_dir/gt/<stem>`` when it holds mask images, else None."""
    folder = Path(label_dir) / GT_FOLDER / stem
    if folder.is_dir() and any(p.suffix.lower() in GT_SUFFIXES for p in folder.iterdir()):
        return folder
    return None


def read_gt_image(path: Path, threshold: int = GT_IMAGE_THRESHOLD) -> np.ndarray:
    """One mask image as the reference reads it: grey value > ``threshold``. Colour images are made grey first
    (PIL's ``convert("L")``, as the reference does for its PNG predictions). bool [H, W]"""
    from PIL import Image

    with Image.open(path) as image:
        grey = image if image.mode in ("L", "I", "F", "1") else image.convert("L")
        values = np.asarray(grey)
    if values.ndim != 2:
        raise ValueError(f"{path}: a mask image must be one channel, got shape {values.shape}")
    return values > threshold


def read_gt_images(folder: Path, where: str, problems: List[str]) -> Dict[str, np.ndarray]:
    """The masks of one frame's image folder, category (the image's name without extension) -> bool [H, W].

    Unreadable images and images with no pixel above the threshold are reported in ``problems`` (naming
    ``where`` and the file) and left out.
    """
    masks: Dict[str, np.ndarray] = {}
    for path in sorted(Path(folder).iterdir()):
        if path.suffix.lower() not in GT_SUFFIXES:
            continue
        try:
            mask = read_gt_image(path)
        except (OSError, ValueError) as err:
            problems.append(f"{where}: mask image {path.name} cannot be read ({err}): skipped")
            continue
        if not mask.any():
            problems.append(f"{where}: mask image {path.name} has no pixel above {GT_IMAGE_THRESHOLD}: skipped")
            continue
        masks[path.stem.strip()] = mask
    return masks


def frame_gt_images(label_dir: Path, stem: str, label_file: str, categories: List[str],
                    problems: List[str]) -> Optional[Dict[str, np.ndarray]]:
    """A frame's ground truth from its mask images (None when it has none), with a message when their
    categories differ from the polygons' (``categories``): the images' are used, as the reference does."""
    folder = gt_image_folder(label_dir, stem)
    if folder is None:
        return None
    where = f"{GT_FOLDER}/{stem}"
    masks = read_gt_images(folder, where, problems)
    only_images = sorted(set(masks) - set(categories))
    only_polygons = sorted(set(categories) - set(masks))
    if only_images or only_polygons:
        parts = ([f"images without a polygon: {', '.join(only_images)}"] if only_images else [])
        parts += [f"polygons of {label_file} without an image: {', '.join(only_polygons)}"] if only_polygons else []
        problems.append(f"{where}: {'; '.join(parts)}; the images' categories are evaluated (as the reference does)")
    return masks or None


__all__ = ["GT_IMAGE_THRESHOLD", "frame_gt_images", "gt_image_folder", "read_gt_image", "read_gt_images"]
