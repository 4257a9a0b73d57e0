"""The LeRF-OVS evaluation protocol (docs/method.md, "Evaluation"), as pure functions.

What the protocol computes: for every annotated frame and every category annotated in it, the
Gaussians selected by that category's text are rendered from the frame's camera, the silhouette
is binarised (reference: alpha > 0.7, ``SILHOUETTE_THRESHOLD``), and compared with the ground-truth
mask (all polygons of the category in that frame, united) by IoU; a missing prediction scores 0.
mIoU is the mean IoU over all (frame, category) pairs, mAcc@t the share of pairs with IoU > t
(strictly greater), for t = 0.25 and 0.5.

Which Gaussians are rendered (the official code's ``gaussian_renderer/__init__.py``, called by
``render_lerf_by_text.py`` with ``better_vis`` and ``post_process``): of the Gaussians of the
selected leaves, those visible in the view (the rasterizer gives them a positive radius: in front
of the near plane and with a screen footprint overlapping the image; no occlusion test) whose three
scales are all below 0.1 in the scene's original units; no prediction if fewer than 100 remain;
then a k-nearest-neighbour outlier removal (``knn_inliers``); no prediction if fewer than 10
remain. ``reference_selection`` applies these rules to per-Gaussian tensors.

This module reads the labels, maps labelled frames to cameras, and does the arithmetic; rendering
is the caller's. Nothing here raises on malformed labels: problems come back as messages naming
the file (``LabelSet.problems``, the second value of ``match_frames_to_cameras`` and
``check_categories``) for the caller to log, and everything else still loads and evaluates.

Typical use::

    label_dir = find_label_dir(data_dir, label_path)
    labels = load_lerf_labels(label_dir)
    cameras, problems = match_frames_to_cameras(
        [f.name for f in labels.frames], {"train": train_names, "eval": eval_names})
    usable, more = check_categories(labels.categories(), text_table_keys)
    ious = {}
    for frame in labels.frames:
        if frame.name in cameras:
            preds = {c: render_silhouette(cameras[frame.name], c) > SILHOUETTE_THRESHOLD
                     for c in frame.masks if c in usable}
            ious.update(frame_ious(frame, preds, render_height, render_width))
    summary = lerf_ovs_summary(ious)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Dict, List, Literal, Mapping, Optional, Sequence, Set, Tuple

import numpy as np
import torch
from torch import Tensor

from oig_nerfstudio.eval.lerf_gt_images import frame_gt_images
from oig_nerfstudio.eval.metrics import binary_iou, to_numpy

__all__ = [
    "SILHOUETTE_THRESHOLD",
    "LabelledFrame",
    "LabelSet",
    "find_label_dir",
    "rasterize_polygons",
    "load_lerf_labels",
    "resize_mask",
    "match_frames_to_cameras",
    "binary_iou",
    "frame_ious",
    "lerf_ovs_summary",
    "check_categories",
    "side_by_side",
    "SelectionRule",
    "knn_inliers",
    "reference_selection",
]

SILHOUETTE_THRESHOLD = 0.7
"""Rendered silhouettes (accumulated alpha of the selected Gaussians) above this are the
prediction, as in the reference evaluation."""


# --------------------------------------------------------------------------------------------
# Finding and reading the labels
# --------------------------------------------------------------------------------------------


def _has_json(folder: Path) -> bool:
    return folder.is_dir() and any(folder.glob("*.json"))


def find_label_dir(data_dir: Path, label_path: Optional[Path] = None) -> Optional[Path]:
    """Locate the LeRF-OVS label folder of a scene.

    Search order:

    1. ``label_path``, when given. It must exist (else ``FileNotFoundError``). If it holds JSON
       files it is the answer; if instead it is the release's label root (holding one folder per
       scene), ``label_path / data_dir.name`` is used when that holds JSON files. Otherwise
       ``FileNotFoundError``: an explicit option that finds nothing is a mistake to report.
    2. ``data_dir / "label"`` if it holds JSON files (our synthetic scenes write labels there).
    3. ``data_dir.parent / "label" / data_dir.name`` if it holds JSON files (the release layout:
       ``label/<scene>/frame_XXXXX.json`` beside the scene folders).
    4. ``None``: the scene has no labels (the caller skips the LeRF-OVS metrics).

    Args:
        data_dir: the scene folder (the dataparser's ``data``).
        label_path: an explicit label folder from the command line, or None.

    Returns:
        The folder holding the ``*.json`` label files, or None.
    """
    data_dir = Path(data_dir)
    if label_path is not None:
        label_path = Path(label_path)
        if not label_path.exists():
            raise FileNotFoundError(
                f"LeRF-OVS label path {label_path} does not exist; pass the folder holding the "
                f"frame_XXXXX.json files (or the release's label/ folder holding <scene>/)"
            )
        if _has_json(label_path):
            return label_path
        if _has_json(label_path / data_dir.name):
            return label_path / data_dir.name
        raise FileNotFoundError(
            f"LeRF-OVS label path {label_path} holds no *.json label files, nor does "
            f"{label_path / data_dir.name}; pass the folder holding the frame_XXXXX.json files"
        )
    for candidate in (data_dir / "label", data_dir.parent / "label" / data_dir.name):
        if _has_json(candidate):
            return candidate
    return None


@dataclass
class LabelledFrame:
    """The ground truth of one annotated frame.

    Attributes:
        name: the image name from ``info.name`` (fallback: the JSON file's stem), e.g.
            ``"frame_00041.jpg"``; this is what ``match_frames_to_cameras`` matches on.
        stem: ``name`` without directories and extension, e.g. ``"frame_00041"``.
        label_file: the JSON file's name, e.g. ``"frame_00041.json"`` (for messages).
        height: H, the original image height the polygons refer to.
        width: W, the original image width.
        masks: category -> bool [H, W], the union of all polygons of that category in this
            frame, or its mask image (``mask_source``). Never empty: categories without pixels are
            reported and left out.
        mask_source: "polygons" or "images" (the release's ``gt/<frame>/<category>.jpg``).
    """

    name: str
    stem: str
    label_file: str
    height: int
    width: int
    masks: Dict[str, np.ndarray] = field(default_factory=dict)
    mask_source: str = "polygons"


@dataclass
class LabelSet:
    """All labelled frames of a scene, plus what was wrong with the rest.

    Attributes:
        frames: the frames that loaded, sorted by label file name.
        problems: one message per skipped file, object, polygon or category, each naming the file.
        label_dir: the folder read.
    """

    frames: List[LabelledFrame]
    problems: List[str]
    label_dir: Optional[Path] = None

    def categories(self) -> Dict[str, List[str]]:
        """Category -> names of the frames annotating it (in frame order): the text queries."""
        out: Dict[str, List[str]] = {}
        for frame in self.frames:
            for category in frame.masks:
                out.setdefault(category, []).append(frame.name)
        return out

    @property
    def num_queries(self) -> int:
        """The number of (frame, category) pairs, i.e. of IoUs the protocol averages."""
        return sum(len(frame.masks) for frame in self.frames)


def _round_points(points: np.ndarray, rounding: str) -> np.ndarray:
    if rounding == "truncate":
        return points.astype(np.int32)  # C cast: towards zero, as np.asarray(..., dtype=np.int32)
    if rounding == "nearest":
        return np.rint(points).astype(np.int32)
    raise ValueError(f"rounding must be 'truncate' or 'nearest', got {rounding!r}")


def rasterize_polygons(
    polygons: Sequence[Any],
    height: int,
    width: int,
    rounding: Literal["truncate", "nearest"] = "truncate",
) -> np.ndarray:
    """Fill polygons given in pixel coordinates and return their union.

    Each polygon is filled on its own with ``cv2.fillPoly`` and the results are OR-ed, so
    overlapping polygons unite (one ``fillPoly`` call over several contours would instead punch
    holes where they overlap).

    Rounding: cv2 fills integer vertices. ``"truncate"`` (default) converts coordinates to int32
    towards zero, exactly what the reference evaluation (LangSplat / OpenGaussian
    ``polygon_to_mask``: ``np.asarray(points, dtype=np.int32)``) does, so our ground truth is pixel
    for pixel the one behind the published numbers; label coordinates are non-negative, so this is
    ``floor``, i.e. the index of the pixel (covering [i, i+1)) that contains the vertex.
    ``"nearest"`` rounds half to even (``np.rint``) instead. Vertices outside the image are
    clipped by cv2. Validating the input (at least 3 points, numeric) is the caller's job:
    ``load_lerf_labels`` reports and skips bad polygons.

    Args:
        polygons: P polygons, each [K, 2] (x, y) points (a list of pairs or an array), K >= 3.
        height: H.
        width: W.
        rounding: how float vertices become pixel indices, see above.

    Returns:
        bool [H, W]: True inside at least one polygon (edges included).

    Example:
        >>> rasterize_polygons([[[0, 0], [1, 0], [1, 1], [0, 1]]], 4, 4).sum()  # 2 x 2 pixels
        4
    """
    import cv2  # lazy: keep the method registration light

    mask = np.zeros((int(height), int(width)), dtype=np.uint8)
    union = np.zeros((int(height), int(width)), dtype=bool)
    for polygon in polygons:
        points = np.asarray(polygon, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 3:
            raise ValueError(
                f"rasterize_polygons: a polygon must be [K, 2] points with K >= 3, got shape {points.shape}"
            )
        mask[:] = 0
        cv2.fillPoly(mask, [_round_points(points, rounding).reshape(-1, 1, 2)], 1)
        union |= mask.astype(bool)
    return union


def resize_mask(mask: Any, height: int, width: int) -> np.ndarray:
    """Resize a binary mask with nearest-neighbour sampling (pixel centres aligned).

    Output pixel (i, j) takes input pixel (floor((i + 0.5) * H_in / height), floor((j + 0.5) *
    W_in / width)), the same rule as torch's ``nearest-exact``: an integer upscale repeats each
    pixel, an integer downscale keeps one pixel per block. Use it to bring ground truth (at the
    original image size) to the render resolution.

    Args:
        mask: bool [H_in, W_in].
        height: output height.
        width: output width.

    Returns:
        bool [height, width].
    """
    mask_np = to_numpy(mask).astype(bool, copy=False)
    if mask_np.ndim != 2:
        raise ValueError(f"resize_mask: need a [H, W] mask, got shape {mask_np.shape}")
    in_h, in_w = mask_np.shape
    if (in_h, in_w) == (height, width):
        return mask_np.copy()
    if height < 1 or width < 1 or in_h < 1 or in_w < 1:
        raise ValueError(f"resize_mask: cannot resize {mask_np.shape} to {(height, width)}")
    rows = np.minimum(((np.arange(height) + 0.5) * in_h / height).astype(np.int64), in_h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * in_w / width).astype(np.int64), in_w - 1)
    return mask_np[rows[:, None], cols[None, :]]


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive_int(value: Any) -> Optional[int]:
    if _is_number(value) and float(value).is_integer() and value > 0:
        return int(value)
    return None


def _is_point(value: Any) -> bool:
    return isinstance(value, (list, tuple)) and len(value) == 2


def _split_polygons(segmentation: Any) -> Optional[List[Any]]:
    """``[[x, y], ...]`` (one polygon, the release's form) or ``[[[x, y], ...], ...]`` (several)
    -> a list of polygons; None if it is neither shape."""
    if not isinstance(segmentation, list) or not segmentation:
        return None
    if all(_is_point(p) for p in segmentation) and all(not isinstance(p[0], (list, tuple)) for p in segmentation):
        return [segmentation]
    if all(isinstance(poly, list) for poly in segmentation) and all(
        all(_is_point(p) for p in poly) for poly in segmentation
    ):
        return list(segmentation)
    return None


def _load_one_frame(
    path: Path, rounding: str, problems: List[str]
) -> Optional[LabelledFrame]:
    where = path.name
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        problems.append(f"{where}: not valid JSON (line {err.lineno} col {err.colno}): skipped")
        return None
    except UnicodeDecodeError:
        problems.append(f"{where}: not valid JSON (not UTF-8 text): skipped")
        return None
    except OSError as err:
        problems.append(f"{where}: cannot be read ({err.strerror or err}): skipped")
        return None

    if not isinstance(data, dict):
        problems.append(f"{where}: expected a JSON object with 'info' and 'objects', got a {type(data).__name__}: skipped")
        return None
    missing = [key for key in ("info", "objects") if key not in data]
    if missing:
        keys = " and ".join(repr(k) for k in missing)
        problems.append(f"{where}: missing key {keys} (a LeRF-OVS label needs 'info' and 'objects'): skipped")
        return None
    info, objects = data["info"], data["objects"]
    if not isinstance(info, dict):
        problems.append(f"{where}: 'info' is not an object: skipped")
        return None
    height, width = _positive_int(info.get("height")), _positive_int(info.get("width"))
    if height is None or width is None:
        problems.append(
            f"{where}: info.height and info.width must be positive integers, got "
            f"{info.get('height')!r} x {info.get('width')!r}: skipped"
        )
        return None
    if not isinstance(objects, list):
        problems.append(f"{where}: 'objects' is not a list: skipped")
        return None

    name = info.get("name")
    if not isinstance(name, str) or not name.strip():
        name = path.stem
    name = name.strip()
    stem = PurePosixPath(name.replace("\\", "/")).stem

    polygons_by_category: Dict[str, List[np.ndarray]] = {}
    for k, obj in enumerate(objects):
        if not isinstance(obj, dict):
            problems.append(f"{where}: object {k} is not a JSON object: skipped")
            continue
        category = obj.get("category")
        if not isinstance(category, str) or not category.strip():
            problems.append(f"{where}: object {k} has an empty or missing category ({category!r}): skipped")
            continue
        category = category.strip()
        polygons = _split_polygons(obj.get("segmentation"))
        if polygons is None:
            problems.append(
                f"{where}: object {k} ({category!r}) has no segmentation polygon of [x, y] points "
                f"(got {type(obj.get('segmentation')).__name__}): skipped"
            )
            continue
        for polygon in polygons:
            if not all(_is_number(x) and _is_number(y) for x, y in polygon):
                problems.append(
                    f"{where}: object {k} ({category!r}) has a polygon with non-numeric coordinates: skipped"
                )
                continue
            if len(polygon) < 3:
                problems.append(
                    f"{where}: object {k} ({category!r}) has a polygon with {len(polygon)} points; "
                    f"a polygon needs at least 3: skipped"
                )
                continue
            polygons_by_category.setdefault(category, []).append(np.asarray(polygon, dtype=np.float64))

    masks: Dict[str, np.ndarray] = {}
    for category, polygons in polygons_by_category.items():
        mask = rasterize_polygons(polygons, height, width, rounding=rounding)
        if not mask.any():
            problems.append(
                f"{where}: category {category!r} covers no pixel of the {width}x{height} image "
                f"(polygons outside it or of zero area): skipped"
            )
            continue
        masks[category] = mask
    if not masks:
        problems.append(f"{where}: no usable annotated category: frame skipped")
        return None
    return LabelledFrame(name=name, stem=stem, label_file=path.name, height=height, width=width, masks=masks)


def load_lerf_labels(
    label_dir: Path, rounding: Literal["truncate", "nearest"] = "truncate",
    gt_masks: Literal["auto", "images", "polygons"] = "auto",
) -> LabelSet:
    """Read every ``*.json`` label file of a folder (sorted by name).

    A file is a labelme-like object ``{"info": {"height": H, "width": W, "name": "frame_00041.jpg"},
    "objects": [{"category": str, "bbox": [x1, y1, x2, y2], "segmentation": [[x, y], ...]}, ...]}``
    with polygons in pixel coordinates of the original H x W image; ``segmentation`` may also be a
    list of such polygons. ``bbox`` is not used. Image copies (``frame_XXXXX.jpg``) beside the
    JSONs are ignored.

    Malformed input never stops the rest: each of these is one message in ``problems`` naming the
    file (and the object index, 0-based, and category where relevant), and the offending part is
    skipped: a file that is not valid JSON; missing ``info``/``objects``; non-positive or missing
    height/width; an object without a category; a polygon with fewer than 3 points or with
    non-numeric coordinates; a category whose polygons cover no pixel; a frame left with no
    category at all; two files naming the same image.

    Args:
        label_dir: the folder (see ``find_label_dir``).
        rounding: passed to ``rasterize_polygons`` (default: the reference's truncation).
        gt_masks: where a frame has the release's mask images (``label_dir/gt/<frame>/<category>.jpg``,
            :mod:`~oig_nerfstudio.eval.lerf_gt_images`), ``auto`` and ``images`` take its ground truth from
            them, as the official evaluation does; ``images`` skips the frames without; ``polygons`` never.

    Returns:
        A ``LabelSet``. It raises only if ``label_dir`` is not a folder.
    """
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise FileNotFoundError(f"LeRF-OVS label folder {label_dir} does not exist or is not a folder")
    if gt_masks not in ("auto", "images", "polygons"):
        raise ValueError(f"gt_masks must be 'auto', 'images' or 'polygons', got {gt_masks!r}")
    problems: List[str] = []
    frames: List[LabelledFrame] = []
    seen: Dict[str, str] = {}
    for path in sorted(label_dir.glob("*.json")):
        frame = _load_one_frame(path, rounding, problems)
        if frame is None:
            continue
        images = None
        if gt_masks != "polygons":
            images = frame_gt_images(label_dir, frame.stem, path.name, list(frame.masks), problems)
        if images is not None:
            frame.masks, frame.mask_source = images, "images"
        elif gt_masks == "images":
            problems.append(f"{path.name}: no mask images in gt/{frame.stem}/ (lerf-gt-masks images): skipped")
            continue
        key = frame.stem.lower()
        if key in seen:
            problems.append(
                f"{path.name}: labels image {frame.name!r}, already labelled by {seen[key]}: skipped"
            )
            continue
        seen[key] = path.name
        frames.append(frame)
    if not frames and not problems:
        problems.append(f"{label_dir}: no *.json label files")
    return LabelSet(frames=frames, problems=problems, label_dir=label_dir)


# --------------------------------------------------------------------------------------------
# Frames -> cameras
# --------------------------------------------------------------------------------------------


def _norm_path(name: str) -> str:
    return str(name).replace("\\", "/").strip()


def _stem_key(name: str) -> str:
    return PurePosixPath(_norm_path(name)).stem.lower()


def _join_or(words: Sequence[str]) -> str:
    words = list(words)
    if len(words) <= 1:
        return "".join(words)
    return ", ".join(words[:-1]) + " or " + words[-1]


def match_frames_to_cameras(
    frame_names: Sequence[str],
    image_names_by_split: Mapping[str, Sequence[str]],
) -> Tuple[Dict[str, Tuple[str, int]], List[str]]:
    """Map each labelled frame to a camera by image name, whatever split holds it.

    Matching is on the file stem, case-insensitively, ignoring directories and extension:
    ``"frame_00041.jpg"`` matches ``"images/frame_00041.JPG"`` and ``"images_2/frame_00041.png"``.
    The same image name appearing in several splits (nerfstudio's ``eval_mode="all"`` puts every
    image in both) is one image: the first split in ``image_names_by_split``'s order wins, so
    pass the preferred split first. Two *different* image names with the frame's stem (within a
    split or across splits) are ambiguous.

    Args:
        frame_names: F labelled frame names (``LabelledFrame.name`` or the label file names).
        image_names_by_split: split name -> the image file names of that split's cameras, in
            camera order (e.g. ``{"train": [...], "eval": [...]}`` from the dataparser outputs).

    Returns:
        ``(cameras, problems)``: ``cameras`` maps each matched frame name to ``(split, camera
        index within that split)``; ``problems`` has one message per unmatched or ambiguous frame,
        e.g. ``"label frame_00099.json: no camera with image name frame_00099 in the train or
        eval split: skipped"``.
    """
    index: Dict[str, List[Tuple[str, int, str]]] = {}
    for split, names in image_names_by_split.items():
        for i, image_name in enumerate(names):
            index.setdefault(_stem_key(image_name), []).append((split, i, _norm_path(image_name)))
    splits = _join_or(list(image_names_by_split))
    split_word = "splits" if len(image_names_by_split) > 2 else "split"

    cameras: Dict[str, Tuple[str, int]] = {}
    problems: List[str] = []
    for frame_name in frame_names:
        stem = PurePosixPath(_norm_path(frame_name)).stem
        candidates = index.get(stem.lower(), [])
        if not candidates:
            problems.append(
                f"label {frame_name}: no camera with image name {stem} in the {splits} {split_word}: skipped"
            )
            continue
        distinct = sorted({c[2] for c in candidates})
        within_split: Dict[str, int] = {}
        for split, _, _ in candidates:
            within_split[split] = within_split.get(split, 0) + 1
        if len(distinct) > 1 or any(n > 1 for n in within_split.values()):
            listed = ", ".join(f"{c[0]}[{c[1]}] {c[2]}" for c in candidates)
            problems.append(
                f"label {frame_name}: ambiguous, several cameras have image stem {stem} ({listed}): skipped"
            )
            continue
        split, i, _ = candidates[0]
        cameras[frame_name] = (split, i)
    return cameras, problems


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def frame_ious(
    frame: LabelledFrame,
    predictions: Mapping[str, Optional[Any]],
    height: Optional[int] = None,
    width: Optional[int] = None,
) -> Dict[Tuple[str, str], float]:
    """IoU of every category of one frame, at the render resolution.

    Args:
        frame: the ground truth.
        predictions: category -> bool [height, width] predicted mask (the binarised silhouette),
            or None. A category of the frame missing here, or None, is a missing prediction and
            scores 0 (categories not in the frame are ignored).
        height, width: the render resolution; default the label's own. The ground truth is
            resized to it with ``resize_mask`` (nearest).

    Returns:
        ``{(frame.name, category): IoU}`` for every category of the frame.
    """
    height = frame.height if height is None else int(height)
    width = frame.width if width is None else int(width)
    out: Dict[Tuple[str, str], float] = {}
    for category, gt in frame.masks.items():
        gt_r = resize_mask(gt, height, width)
        pred = predictions.get(category)
        if pred is None:
            out[(frame.name, category)] = binary_iou(np.zeros_like(gt_r), gt_r)
            continue
        pred_np = to_numpy(pred).astype(bool, copy=False)
        if pred_np.shape != (height, width):
            raise ValueError(
                f"frame_ious: prediction for {category!r} in {frame.name} has shape "
                f"{pred_np.shape}, expected the render resolution {(height, width)}"
            )
        out[(frame.name, category)] = binary_iou(pred_np, gt_r)
    return out


def lerf_ovs_summary(
    ious: Mapping[Tuple[str, str], float], thresholds: Sequence[float] = (0.25, 0.5)
) -> Dict[str, Any]:
    """The LeRF-OVS numbers from per-pair IoUs.

    Args:
        ious: (frame name, category) -> IoU in [0, 1], one entry per query; a missing prediction
            must already be in here as 0 (``frame_ious`` does that).
        thresholds: the accuracy thresholds t; mAcc@t = share of pairs with IoU > t (strictly
            greater, as in the reference), reported under ``f"lerf_ovs_macc@{t:g}"``.

    Returns:
        ``{"lerf_ovs_miou": mean IoU, "lerf_ovs_macc@0.25": ..., "lerf_ovs_macc@0.5": ...,
        "lerf_ovs_num_queries": number of pairs, "per_query": [{"frame", "category", "iou"}, ...]}``
        (fractions in [0, 1], not percent; per_query sorted by frame then category; all values
        plain Python types, ready for ``json.dump``).

    Raises:
        ValueError: no pairs (nothing was evaluated: the labels did not load or match), or an IoU
            outside [0, 1] / NaN.
    """
    if not ious:
        raise ValueError(
            "lerf_ovs_summary: no (frame, category) pairs to evaluate; check the label problems "
            "reported by load_lerf_labels / match_frames_to_cameras"
        )
    keys = sorted(ious)
    values = np.asarray([float(ious[k]) for k in keys], dtype=np.float64)
    if not np.all((values >= 0.0) & (values <= 1.0)):
        bad = [k for k, v in zip(keys, values) if not (0.0 <= v <= 1.0)]
        raise ValueError(f"lerf_ovs_summary: IoUs outside [0, 1] or NaN for {bad[:5]}")
    summary: Dict[str, Any] = {"lerf_ovs_miou": float(values.mean())}
    for t in thresholds:
        summary[f"lerf_ovs_macc@{float(t):g}"] = float(np.mean(values > float(t)))
    summary["lerf_ovs_num_queries"] = int(values.size)
    summary["per_query"] = [
        {"frame": str(frame), "category": str(category), "iou": float(v)}
        for (frame, category), v in zip(keys, values)
    ]
    return summary


def check_categories(
    categories: Mapping[str, Sequence[str]], available_texts: Optional[Set[str]]
) -> Tuple[List[str], List[str]]:
    """Check that every category has a text embedding in a precomputed text table.

    Args:
        categories: category -> names of the frames using it (``LabelSet.categories()``).
        available_texts: the texts of the precomputed table (the official release's format: a JSON object
            text -> embedding), or None when texts are encoded on the fly (everything is usable).
            Matching is exact (the table's keys are the query strings).

    Returns:
        ``(usable, problems)``: the categories that can be queried (in the input order), and one
        message per category without an embedding, naming it and the frames using it; its
        queries are left out and everything else still runs.
    """
    if available_texts is None:
        return list(categories), []
    usable: List[str] = []
    problems: List[str] = []
    for category, frames in categories.items():
        if category in available_texts:
            usable.append(category)
            continue
        frames = list(frames)
        near = [t for t in available_texts if t.strip().lower() == category.strip().lower()]
        hint = f" (the table has {near[0]!r}: the match is exact)" if near else ""
        problems.append(
            f"category {category!r} has no embedding in the precomputed text table{hint}; its "
            f"{len(frames)} quer{'y' if len(frames) == 1 else 'ies'} (frame{'s' if len(frames) != 1 else ''} "
            f"{', '.join(frames)}) are skipped: add the text to the table or encode texts with CLIP"
        )
    return usable, problems


# --------------------------------------------------------------------------------------------
# Pictures for --render-output-path
# --------------------------------------------------------------------------------------------

_PRED_COLOR = np.array([255, 64, 64], dtype=np.float64)
_GT_COLOR = np.array([64, 255, 64], dtype=np.float64)


def _panel(mask: np.ndarray, color: np.ndarray, rgb: Optional[np.ndarray]) -> np.ndarray:
    if rgb is None:
        panel = np.zeros(mask.shape + (3,), dtype=np.float64)
        panel[mask] = 255.0
        return panel
    panel = rgb * 0.5  # dimmed photograph, mask tinted on top
    panel[mask] = rgb[mask] * 0.4 + color * 0.6
    return panel


def side_by_side(
    pred: Any, gt: Any, rgb: Optional[Any] = None, separator: int = 2
) -> np.ndarray:
    """Prediction | ground truth, for ``--render-output-path``.

    Without ``rgb`` each mask is white on black; with it, the photograph is dimmed and the mask
    tinted (prediction red, ground truth green). A white vertical line separates the panels.

    Args:
        pred: bool [H, W], the predicted mask.
        gt: bool [H, W], the ground truth at the same resolution.
        rgb: optional [H, W, 3] image underlay, uint8 in [0, 255] or float in [0, 1].
        separator: width in pixels of the separating line.

    Returns:
        uint8 [H, 2 W + separator, 3] (RGB order; convert to BGR for ``cv2.imwrite``).
    """
    pred_np = to_numpy(pred).astype(bool, copy=False)
    gt_np = to_numpy(gt).astype(bool, copy=False)
    if pred_np.ndim != 2 or pred_np.shape != gt_np.shape:
        raise ValueError(
            f"side_by_side: need pred and gt of one [H, W] shape, got {pred_np.shape} and {gt_np.shape}"
        )
    under = None
    if rgb is not None:
        under = to_numpy(rgb)
        if under.shape != pred_np.shape + (3,):
            raise ValueError(f"side_by_side: rgb must be {pred_np.shape + (3,)}, got {under.shape}")
        under = under.astype(np.float64) * (255.0 if np.issubdtype(under.dtype, np.floating) else 1.0)
    height = pred_np.shape[0]
    line = np.full((height, int(separator), 3), 255.0)
    image = np.concatenate([_panel(pred_np, _PRED_COLOR, under), line, _panel(gt_np, _GT_COLOR, under)], axis=1)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Selected Gaussians -> the Gaussians rendered for the prediction
# --------------------------------------------------------------------------------------------


@dataclass
class SelectionRule:
    """The reference's filters between a query's selected Gaussians and the rendered prediction."""

    max_scale: Optional[float] = 0.1
    """Keep Gaussians whose three scales are all below this, in the units of the scales passed (original units); None: no filter."""
    min_count: int = 100
    """No prediction when fewer Gaussians remain after the visibility and scale filters."""
    outlier_removal: bool = True
    """Apply ``knn_inliers`` to what remains."""
    min_after_outliers: int = 10
    """No prediction when fewer remain after the outlier removal."""


def _knn_squared_distances(points: Tensor, k: int, max_elements: int = 1 << 24) -> Tensor:
    """Squared distances of every point to its k nearest points of the same set, itself included
    (distance 0), ascending. Exact (no matrix-product shortcut), in chunks of queries. [n, k]"""
    n = points.shape[0]
    pts = points.float()
    rows = max(1, max_elements // max(n, 1))
    out = []
    for start in range(0, n, rows):
        d = torch.cdist(pts[start : start + rows], pts, compute_mode="donot_use_mm_for_euclid_dist")
        out.append(torch.topk(d, k, dim=1, largest=False).values.square())
    return torch.cat(out, dim=0)


def knn_inliers(points: Tensor) -> Tensor:
    """The reference's kNN outlier removal (``pytorch3d.ops.knn_points`` on the points themselves).

    With n points, K = floor(sqrt(n)) and d_ij the squared distance of point i to its j-th nearest
    point of the set, itself included (d_i1 = 0): point i is kept when its mean
    ``mean_j d_ij`` is below ``mean(d) + std(d)``, the mean and the (unbiased) standard deviation
    of all n * K values. The rule compares squared distances with statistics of squared distances,
    so it does not depend on the units (nor on a rotation or translation of the points).

    Args:
        points: [n, 3] Gaussian centres, n >= 1.

    Returns:
        bool [n].
    """
    n = int(points.shape[0])
    if n == 0:
        return torch.zeros(0, dtype=torch.bool, device=points.device)
    k = math.isqrt(n)
    d = _knn_squared_distances(points, k)
    threshold = d.mean() + d.std() if d.numel() > 1 else d.mean()
    return d.mean(dim=1) < threshold


def reference_selection(
    selected: Tensor,
    visible: Tensor,
    scales: Tensor,
    means: Tensor,
    rule: Optional[SelectionRule] = None,
) -> Optional[Tensor]:
    """The Gaussians the reference renders for one query in one view, or None (no prediction).

    Steps (``gaussian_renderer/__init__.py`` with ``better_vis`` and ``post_process``):
    ``selected & visible & all(scales < max_scale)``; None if fewer than ``min_count``;
    ``knn_inliers`` of those; None if fewer than ``min_after_outliers``.

    Args:
        selected: bool [N], the Gaussians of the query's leaves.
        visible: bool [N], the Gaussians the rasterizer draws in this view (positive radius).
        scales: [N, 3] activated scales, in the units ``rule.max_scale`` refers to.
        means: [N, 3] centres (any units: the outlier rule is scale-free).
        rule: the thresholds (default ``SelectionRule()``, the reference's).

    Returns:
        bool [N] or None.
    """
    r = rule if rule is not None else SelectionRule()
    keep = selected.bool() & visible.bool().to(selected.device)
    if r.max_scale is not None:
        keep &= (scales.to(selected.device) < float(r.max_scale)).all(dim=-1)
    if int(keep.sum()) < int(r.min_count):
        return None
    if r.outlier_removal:
        idx = torch.nonzero(keep).squeeze(1)
        inlier = knn_inliers(means.to(selected.device)[idx])
        keep = torch.zeros_like(keep)
        keep[idx[inlier]] = True
    if int(keep.sum()) < int(r.min_after_outliers):
        return None
    return keep
