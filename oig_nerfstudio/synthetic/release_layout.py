"""A synthetic scene's LeRF-OVS labels in the release's layout, beside the scene folders.

The LeRF-OVS release (LangSplat's re-annotation, as OpenGaussian and OpenInsGaussian ship it) keeps the
labels of all scenes in one folder, apart from the scenes::

    <root>/figurines/images/, sparse/0/, language_features/
    <labels>/figurines/frame_00041.json            polygons (info{height, width, name}, objects[{category, segmentation}])
    <labels>/figurines/gt/frame_00041/<category>.jpg   one mask image per category, 0 / 255 grey

The release's mask images are a by-product of LangSplat's evaluation (``eval/evaluate_iou_loc.py``
``eval_gt_lerfdata``): each category's polygons filled (``polygon_to_mask``, united by ``stack_mask``) and
written by ``vis_mask_save`` as a 0 / 255 JPEG with ``cv2.imwrite`` (its default quality, 95).
``oig-synthetic --labels-output <labels>`` writes a synthetic scene's labels so (the scene folder's name is the
scene's name there), the mask images made the same way from the JSONs' polygons
(:func:`oig_nerfstudio.eval.lerf_ovs.rasterize_polygons`, the same fill rule): they read back (pixel > 10) as
the polygons' pixels, which ``tests/test_release_layout.py`` checks.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from oig_nerfstudio.eval.lerf_ovs import rasterize_polygons

GT_JPEG_QUALITY = 95
"""JPEG quality of the mask images: cv2.imwrite's default, as LangSplat wrote them (the ringing stays under 10)."""


def _polygons(segmentation):
    if segmentation and isinstance(segmentation[0][0], (int, float)):
        return [segmentation]
    return list(segmentation)


def write_gt_images(label_file: Path, folder: Path, quality: int = GT_JPEG_QUALITY) -> int:
    """One frame's mask images ``folder/<category>.jpg`` from its label JSON; returns how many were written."""
    import cv2

    data = json.loads(Path(label_file).read_text())
    height, width = int(data["info"]["height"]), int(data["info"]["width"])
    by_category = {}
    for obj in data["objects"]:
        by_category.setdefault(obj["category"], []).extend(_polygons(obj["segmentation"]))
    folder.mkdir(parents=True, exist_ok=True)
    for category, polygons in by_category.items():
        mask = rasterize_polygons(polygons, height, width)
        cv2.imwrite(str(folder / f"{category}.jpg"), mask.astype(np.uint8) * 255, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return len(by_category)


def move_labels_to_release_layout(scene: Path, labels_root: Path, gt_images: bool = True) -> Path:
    """Move ``scene/label/*.json`` to ``labels_root/<scene name>/`` and draw their mask images into ``gt/``.

    Returns the scene's label folder. An existing one is replaced (it holds only what this writes).
    """
    scene, labels_root = Path(scene), Path(labels_root)
    source = scene / "label"
    files = sorted(source.glob("*.json"))
    if not files:
        raise FileNotFoundError(f"{source} holds no label JSONs to move")
    target = labels_root / scene.name
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    for path in files:
        shutil.move(str(path), target / path.name)
        if gt_images:
            write_gt_images(target / path.name, target / "gt" / path.stem)
    shutil.rmtree(source)
    return target
