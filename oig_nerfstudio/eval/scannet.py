"""The ScanNetV2 point-level protocol (docs/method.md, "Evaluation"), as pure functions.

What the protocol computes: every Gaussian (== initial point i of the scene's point cloud, since
the ScanNet configuration freezes coordinates and never densifies) is labelled with the best of a
list of class texts; against the per-point ground truth, mIoU and mAcc are averaged over the
classes present in the ground truth, for the paper's 19-, 15- and 10-class lists. For each list,
points whose ground-truth class is not in the list are ignored, and the prediction is the argmax
over that list's texts only (so a 10-class prediction is not the 19-class one restricted), as in
the reference evaluation (OpenGaussian ``scripts/eval_scannet.py``).

Ground-truth layout read by ``load_scannet_gt`` (one scene folder, or the .npy itself):

- ``points3D_labels.npy``: int [N], one label id per point of the initial point cloud, in its
  order; negative = unlabelled.
- beside it, one of
    - ``labels.json``: label id -> class name, as a JSON object ``{"1": "wall", "2": "floor", ...}``
      or a list of names indexed by id (e.g. ScanNet's NYU40 ids; ``NYU40_LABELS`` is that table);
    - ``instances.json``: ``[{"id": 3, "name": "chair", ...}, ...]``: the synthetic scenes' form,
      where the .npy holds instance ids and each instance names its class.

Class names are compared after ``normalize_class_name`` (lower case, letters and digits only), so
NYU40's ``"showercurtain"`` is the paper's ``"shower curtain"``. The text *queried* for a class is
another matter: the official evaluation (``scripts/eval_scannet.py``) queries NYU40's spellings
(``"showercurtain"``), the keys of its text-embedding table; ``query_texts`` gives them.

The official evaluation also ignores the points whose Gaussian is nearly transparent:
``sigmoid(opacity) < 0.1`` sets their ground truth to "unlabelled" (``ignore_low_opacity``).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Literal, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from oig_nerfstudio.eval.metrics import confusion_matrix, to_numpy

__all__ = [
    "SCANNET19",
    "SCANNET15",
    "SCANNET10",
    "SCANNET_CLASS_LISTS",
    "NYU40_LABELS",
    "normalize_class_name",
    "ScanNetGT",
    "check_point_count",
    "load_scannet_gt",
    "map_labels_to_list",
    "point_level_metrics",
    "evaluate_point_labels",
    "scannet_summary",
    "query_texts",
    "ignore_low_opacity",
    "is_nyu40_name",
]

# The paper's appendix ("For text-based queries, we utilize 19 ScanNet-defined categories"), in its order.
SCANNET19: Tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
    "bathtub",
)  # fmt: skip
SCANNET15: Tuple[str, ...] = (
    "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
    "counter", "desk", "curtain", "toilet", "sink",
)  # fmt: skip
SCANNET10: Tuple[str, ...] = (
    "wall", "floor", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "toilet",
)  # fmt: skip
SCANNET_CLASS_LISTS: Dict[str, Tuple[str, ...]] = {"19": SCANNET19, "15": SCANNET15, "10": SCANNET10}
"""The three lists of the paper's tables, keyed by their size."""

NYU40_LABELS: Dict[int, str] = {
    1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table", 8: "door",
    9: "window", 10: "bookshelf", 11: "picture", 12: "counter", 13: "blinds", 14: "desk",
    15: "shelves", 16: "curtain", 17: "dresser", 18: "pillow", 19: "mirror", 20: "floormat",
    21: "clothes", 22: "ceiling", 23: "books", 24: "refrigerator", 25: "television", 26: "paper",
    27: "towel", 28: "showercurtain", 29: "box", 30: "whiteboard", 31: "person", 32: "nightstand",
    33: "toilet", 34: "sink", 35: "lamp", 36: "bathtub", 37: "bag", 38: "otherstructure",
    39: "otherfurniture", 40: "otherprop",
}  # fmt: skip
"""ScanNet's NYU40 label ids (the ``label`` of ``*_vh_clean_2.labels.ply``; 0 = unlabelled), for
``load_scannet_gt(..., label_names=NYU40_LABELS)`` on a ``points3D_labels.npy`` of NYU40 ids."""

POINT_ORDER_HINT = (
    "the ScanNet protocol needs Gaussian i == initial point i: train with openinsgaussian-scannet, "
    "which freezes coordinates and disables densification"
)


def normalize_class_name(name: str) -> str:
    """``"Shower Curtain"``, ``"shower_curtain"``, ``"showercurtain"`` -> ``"showercurtain"``."""
    return re.sub(r"[^0-9a-z]", "", str(name).lower())


QuerySpelling = Literal["reference", "paper"]

_NYU40_BY_KEY: Dict[str, str] = {normalize_class_name(v): v for v in NYU40_LABELS.values()}


def is_nyu40_name(name: str) -> bool:
    """Whether a class name is one of ScanNet's NYU40 classes (compared after ``normalize_class_name``)."""
    return normalize_class_name(name) in _NYU40_BY_KEY


def query_texts(class_list: Sequence[str], spelling: QuerySpelling = "reference") -> List[str]:
    """The text queried for each class of a list.

    Args:
        class_list: class names (e.g. ``SCANNET19``).
        spelling: ``"reference"``: NYU40's spelling for NYU40 classes, as the official evaluation
            queries them (``"shower curtain"`` -> ``"showercurtain"``), other names unchanged;
            ``"paper"``: the names as given (the paper's ``"shower curtain"``).

    Returns:
        one text per class, in list order.
    """
    if spelling == "paper":
        return [str(c) for c in class_list]
    if spelling != "reference":
        raise ValueError(f"query_texts: spelling must be 'reference' or 'paper', got {spelling!r}")
    return [_NYU40_BY_KEY.get(normalize_class_name(c), str(c)) for c in class_list]


@dataclass
class ScanNetGT:
    """Per-point ground truth of one scene.

    Attributes:
        labels: int64 [N]: label id per initial point (negative = unlabelled).
        names: label id -> class name.
        source: the file read, for messages.
    """

    labels: np.ndarray
    names: Dict[int, str]
    source: Optional[Path] = None

    @property
    def num_points(self) -> int:
        """N."""
        return int(self.labels.shape[0])

    def names_per_point(self) -> np.ndarray:
        """str [N]: each point's class name, ``""`` where unlabelled or the id has no name."""
        ids, inverse = np.unique(self.labels, return_inverse=True)
        table = np.asarray([self.names.get(int(i), "") for i in ids], dtype=object)
        return table[inverse.reshape(-1)].astype(str)


def check_point_count(num_labels: int, num_gaussians: int, what: str = "ground-truth labels") -> None:
    """Raise unless there is exactly one ``what`` per Gaussian.

    Raises:
        ValueError: ``num_labels != num_gaussians``, with the reason the protocol needs equality.
    """
    if int(num_labels) != int(num_gaussians):
        raise ValueError(
            f"{num_labels} {what} but {num_gaussians} Gaussians; {POINT_ORDER_HINT}"
        )


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON (line {err.lineno} col {err.colno})") from err


def _names_from_labels_json(path: Path) -> Dict[int, str]:
    data = _read_json(path)
    if isinstance(data, list):
        return {i: str(n) for i, n in enumerate(data) if isinstance(n, str) and n}
    if isinstance(data, dict):
        out: Dict[int, str] = {}
        for key, value in data.items():
            try:
                label_id = int(key)
            except ValueError as err:
                raise ValueError(f"{path}: key {key!r} is not an integer label id") from err
            if not isinstance(value, str):
                raise ValueError(f"{path}: label {key} maps to {value!r}, expected a class name")
            out[label_id] = value
        return out
    raise ValueError(f"{path}: expected an object label id -> class name (or a list of names)")


def _names_from_instances_json(path: Path) -> Dict[int, str]:
    data = _read_json(path)
    if not isinstance(data, list):
        raise ValueError(f'{path}: expected a list of {{"id": int, "name": str, ...}}')
    out: Dict[int, str] = {}
    for k, item in enumerate(data):
        name = item.get("name", item.get("category")) if isinstance(item, dict) else None
        if not isinstance(item, dict) or not isinstance(item.get("id"), int) or not isinstance(name, str):
            raise ValueError(f'{path}: entry {k} is not {{"id": int, "name": str, ...}}: {item!r}')
        out[int(item["id"])] = name
    return out


def load_scannet_gt(
    path: Path,
    label_names: Optional[Mapping[int, str]] = None,
    num_gaussians: Optional[int] = None,
) -> ScanNetGT:
    """Read a scene's per-point ground truth (layout in the module docstring).

    Args:
        path: the scene folder holding ``points3D_labels.npy``, or that file.
        label_names: label id -> class name; overrides ``labels.json`` / ``instances.json``
            (e.g. ``NYU40_LABELS``).
        num_gaussians: if given, the number of Gaussians the labels must match one to one.

    Returns:
        A ``ScanNetGT``.

    Raises:
        FileNotFoundError: no labels, or no names for them.
        ValueError: malformed files, or a label count different from ``num_gaussians``.
    """
    path = Path(path)
    npy = path / "points3D_labels.npy" if path.is_dir() else path
    if not npy.is_file():
        raise FileNotFoundError(
            f"no ScanNet ground truth at {npy}: expected points3D_labels.npy (int label per initial "
            f"point) with labels.json (id -> class name) or instances.json beside it"
        )
    try:
        labels = np.load(npy, allow_pickle=False)
    except ValueError as err:
        raise ValueError(f"{npy}: not a plain numeric .npy array ({err})") from err
    if labels.ndim == 2 and labels.shape[1] == 1:
        labels = labels[:, 0]
    if labels.ndim != 1 or not (np.issubdtype(labels.dtype, np.integer) or labels.size == 0):
        raise ValueError(f"{npy}: expected int [N] labels, got {labels.dtype} {labels.shape}")
    labels = labels.astype(np.int64)

    if label_names is not None:
        names = {int(k): str(v) for k, v in label_names.items()}
    elif (npy.parent / "labels.json").is_file():
        names = _names_from_labels_json(npy.parent / "labels.json")
    elif (npy.parent / "instances.json").is_file():
        names = _names_from_instances_json(npy.parent / "instances.json")
    else:
        raise FileNotFoundError(
            f"{npy.parent}: found {npy.name} but neither labels.json (label id -> class name) nor "
            f"instances.json; write one, or pass label_names (NYU40_LABELS for NYU40 ids)"
        )
    if num_gaussians is not None:
        check_point_count(labels.shape[0], num_gaussians, what=f"labels in {npy.name}")
    return ScanNetGT(labels=labels, names=names, source=npy)


def ignore_low_opacity(gt: ScanNetGT, opacities: Any, threshold: float = 0.1) -> Tuple[ScanNetGT, int]:
    """Points whose Gaussian is nearly transparent become unlabelled, as in the official evaluation.

    ``scripts/eval_scannet.py``: ``ignored_pts = sigmoid(opacity) < 0.1``, whose ground truth is set
    to 0 (unlabelled): such points count in no class, neither as a hit nor as a false positive,
    and a class whose every point is ignored is not present.

    Args:
        gt: the ground truth, one label per Gaussian.
        opacities: [N] activated opacities (``sigmoid`` of the logits) of the Gaussians.
        threshold: points with opacity strictly below this are ignored; 0 ignores none.

    Returns:
        ``(ground truth with those labels set to -1, number of points newly ignored)``.
    """
    op = to_numpy(opacities).reshape(-1).astype(np.float64)
    check_point_count(gt.num_points, op.shape[0], what="ground-truth labels")
    low = op < float(threshold)
    labels = gt.labels.copy()
    newly = int(np.sum(low & (labels >= 0)))
    labels[low] = -1
    return ScanNetGT(labels=labels, names=dict(gt.names), source=gt.source), newly


def map_labels_to_list(
    gt_names_or_ids: Any,
    class_list: Sequence[str],
    label_names: Optional[Mapping[int, str]] = None,
) -> np.ndarray:
    """Per-point labels -> indices into a class list; anything else -> -1 (ignore).

    Args:
        gt_names_or_ids: [N] class names (str), or [N] integer label ids with ``label_names``.
        class_list: the C class names (e.g. ``SCANNET10``).
        label_names: label id -> class name, needed for ids; ids missing from it and negative ids
            map to -1.

    Returns:
        int64 [N] in ``[-1, C)``. Names are compared after ``normalize_class_name``.
    """
    values = to_numpy(gt_names_or_ids)
    if values.ndim != 1:
        raise ValueError(f"map_labels_to_list: need [N] labels, got shape {values.shape}")
    lookup = {normalize_class_name(c): i for i, c in enumerate(class_list)}
    if values.size == 0:
        return np.zeros(0, dtype=np.int64)
    uniques, inverse = np.unique(values, return_inverse=True)
    if np.issubdtype(values.dtype, np.integer):
        if label_names is None:
            raise ValueError("map_labels_to_list: integer label ids need label_names (id -> class name)")
        names = {int(k): v for k, v in label_names.items()}
        table = [lookup.get(normalize_class_name(names[int(u)]), -1) if int(u) in names else -1 for u in uniques]
    elif values.dtype.kind in "USO":
        table = [lookup.get(normalize_class_name(u), -1) if isinstance(u, str) else -1 for u in uniques]
    else:
        raise ValueError(f"map_labels_to_list: labels must be class names or integer ids, got {values.dtype}")
    return np.asarray(table, dtype=np.int64)[inverse.reshape(-1)]


def point_level_metrics(
    pred: Any, gt: Any, num_classes: int, ignore_index: int = -1
) -> Dict[str, Any]:
    """Per-class IoU and accuracy over the classes present in the ground truth.

    Exactly: points with ``gt == ignore_index`` are dropped, prediction included (so they are
    never false positives). Over the remaining points, for class c: TP_c = #(gt = c, pred = c),
    FN_c = #(gt = c, pred != c), FP_c = #(gt != c, pred = c); IoU_c = TP_c / (TP_c + FP_c + FN_c),
    Acc_c = TP_c / (TP_c + FN_c) (recall). A class is present when TP_c + FN_c > 0; mIoU and mAcc
    average over present classes only (a class predicted but absent from the ground truth counts
    only as false positives of the present ones). A negative prediction is "none of the classes":
    a miss, no false positive. This equals the reference's per-class loop after its
    ``pred[gt == 0] = 0``. Vectorised: one bincount of ``gt * (C + 1) + pred``.

    Args:
        pred: int64 [N] in ``[-1, C)`` (negative = no prediction).
        gt: int64 [N] in ``[0, C)`` or ``ignore_index``.
        num_classes: C.
        ignore_index: the ground-truth value of ignored points.

    Returns:
        dict with ``miou``, ``macc`` (floats, NaN if no class is present), ``oacc`` (overall
        point accuracy over non-ignored points, NaN if none), ``per_class_iou``,
        ``per_class_acc`` (float64 [C], NaN for absent classes), ``present`` (bool [C]),
        ``num_points`` (non-ignored points) and ``confusion`` (int64 [C, C + 1], last column =
        no prediction).
    """
    conf = confusion_matrix(pred, gt, num_classes, ignore_index=ignore_index)
    tp = np.diag(conf[:, :num_classes]).astype(np.float64)
    gt_count = conf.sum(axis=1).astype(np.float64)  # TP + FN
    pred_count = conf[:, :num_classes].sum(axis=0).astype(np.float64)  # TP + FP
    present = gt_count > 0
    union = gt_count + pred_count - tp
    per_class_iou = np.full(num_classes, np.nan)
    per_class_acc = np.full(num_classes, np.nan)
    per_class_iou[present] = tp[present] / union[present]
    per_class_acc[present] = tp[present] / gt_count[present]
    num_points = int(gt_count.sum())
    return {
        "miou": float(per_class_iou[present].mean()) if present.any() else float("nan"),
        "macc": float(per_class_acc[present].mean()) if present.any() else float("nan"),
        "oacc": float(tp.sum() / num_points) if num_points else float("nan"),
        "per_class_iou": per_class_iou,
        "per_class_acc": per_class_acc,
        "present": present,
        "num_points": num_points,
        "confusion": conf,
    }


PointPrediction = Union[Callable[[Tuple[str, ...]], Any], Any]


def _column_indices(score_texts: Sequence[str], class_list: Sequence[str]) -> np.ndarray:
    where = {normalize_class_name(t): i for i, t in enumerate(score_texts)}
    missing = [c for c in class_list if normalize_class_name(c) not in where]
    if missing:
        raise ValueError(f"evaluate_point_labels: the score columns (score_texts) lack {missing}")
    return np.asarray([where[normalize_class_name(c)] for c in class_list], dtype=np.int64)


TiedScores = Literal["first", "none"]


def _argmax(scores: np.ndarray, tied: TiedScores) -> np.ndarray:
    """Row-wise argmax; with ``tied="none"`` a row whose scores are all equal gets -1 (no prediction)."""
    idx = np.argmax(scores, axis=1).astype(np.int64)
    if tied == "none":
        idx[scores.max(axis=1) == scores.min(axis=1)] = -1
    return idx


def _predict_for_list(
    pred: PointPrediction,
    class_list: Tuple[str, ...],
    score_texts: Optional[Sequence[str]],
    tied: TiedScores = "first",
) -> np.ndarray:
    """-> int64 [N] indices into class_list, -1 = none of them."""
    if callable(pred):
        out = to_numpy(pred(class_list))
        if out.ndim == 2:
            if out.shape[1] != len(class_list):
                raise ValueError(
                    f"evaluate_point_labels: the callable returned scores {out.shape} for "
                    f"{len(class_list)} classes"
                )
            return _argmax(out, tied)
        if out.ndim == 1 and np.issubdtype(out.dtype, np.integer):
            if (out >= len(class_list)).any():
                raise ValueError(
                    f"evaluate_point_labels: the callable returned class indices up to {int(out.max())} "
                    f"for a list of {len(class_list)}"
                )
            return np.where(out < 0, -1, out).astype(np.int64)
        raise ValueError(
            f"evaluate_point_labels: the callable must return int [N] indices or [N, C] scores, "
            f"got {out.dtype} {out.shape}"
        )

    values = to_numpy(pred)
    if values.ndim == 2:
        texts = score_texts
        if texts is None:
            if values.shape[1] != len(SCANNET19):
                raise ValueError(
                    f"evaluate_point_labels: scores have {values.shape[1]} columns; pass score_texts "
                    f"naming them (the default is SCANNET19, 19 columns)"
                )
            texts = SCANNET19
        if len(texts) != values.shape[1]:
            raise ValueError(f"evaluate_point_labels: {len(texts)} score_texts for {values.shape[1]} score columns")
        return _argmax(values[:, _column_indices(texts, class_list)], tied)
    if values.ndim == 1 and values.dtype.kind in "USO":
        return map_labels_to_list(values, class_list)
    if values.ndim == 1 and np.issubdtype(values.dtype, np.integer):
        texts = SCANNET19 if score_texts is None else score_texts
        if values.size and values.max() >= len(texts):
            raise ValueError(
                f"evaluate_point_labels: predicted ids reach {int(values.max())} but there are "
                f"{len(texts)} texts (score_texts)"
            )
        return map_labels_to_list(values, class_list, label_names=dict(enumerate(texts)))
    raise ValueError(
        f"evaluate_point_labels: pred must be a callable, [N, T] scores, [N] names or [N] ids; got "
        f"{values.dtype} {values.shape}"
    )


def evaluate_point_labels(
    pred: PointPrediction,
    gt: Union[ScanNetGT, Any],
    class_lists: Optional[Mapping[str, Sequence[str]]] = None,
    *,
    score_texts: Optional[Sequence[str]] = None,
    gt_label_names: Optional[Mapping[int, str]] = None,
    tied: TiedScores = "first",
) -> Dict[str, Dict[str, Any]]:
    """The ScanNet numbers for each class list.

    Args:
        pred: the per-Gaussian prediction, one of
            - a callable ``f(class_list) -> int [N]`` indices into ``class_list`` (negative =
              none) or ``[N, len(class_list)]`` scores (argmax taken): the protocol, where each
              list gets its own argmax over its texts;
            - ``[N, T]`` scores (numpy or torch) whose columns are ``score_texts`` (default
              ``SCANNET19``): each list takes the argmax over its own columns (equivalent);
            - ``[N]`` class names, or ``[N]`` int ids into ``score_texts`` (default ``SCANNET19``):
              hard labels; for a list, a point predicted outside it counts as no prediction (a
              miss). This is not the protocol for the 15/10 lists (which re-take the argmax), so
              pass scores or a callable to compare with published numbers.
        gt: a ``ScanNetGT``, or [N] class names, or [N] label ids with ``gt_label_names``.
        class_lists: list key -> class names; default ``SCANNET_CLASS_LISTS`` (19, 15, 10).
        score_texts: the names of the score columns / prediction ids (see ``pred``).
        gt_label_names: label id -> class name for integer ``gt``.
        tied: for score predictions, a point whose scores over a list are all equal (its leaf
            bound no language, so every text scores -1): ``"first"`` labels it with the list's
            first text, as the reference's argmax does (comparable with published numbers);
            ``"none"`` makes it no prediction, a miss for its class that adds no false positive
            to the first class.

    Returns:
        list key -> ``{"miou", "macc", "oacc", "num_points", "present": [names], "per_class_iou":
        {name: IoU}, "per_class_acc": {name: Acc}}`` (present classes only, in list order; plain
        Python types, fractions in [0, 1]). Points whose ground-truth class is not in a list are
        ignored for that list.

    Raises:
        ValueError: the prediction and the ground truth disagree in length (``POINT_ORDER_HINT``),
            or malformed inputs.
    """
    if tied not in ("first", "none"):
        raise ValueError(f"evaluate_point_labels: tied must be 'first' or 'none', got {tied!r}")
    lists = SCANNET_CLASS_LISTS if class_lists is None else class_lists
    if isinstance(gt, ScanNetGT):
        gt_values, names = gt.labels, gt.names
    else:
        gt_values, names = to_numpy(gt), gt_label_names
    if gt_values.ndim != 1:
        raise ValueError(f"evaluate_point_labels: need [N] ground truth, got shape {gt_values.shape}")

    results: Dict[str, Dict[str, Any]] = {}
    for key, class_list in lists.items():
        class_tuple = tuple(class_list)
        gt_idx = map_labels_to_list(gt_values, class_tuple, label_names=names)
        pred_idx = _predict_for_list(pred, class_tuple, score_texts, tied)
        check_point_count(gt_idx.shape[0], pred_idx.shape[0], what="ground-truth points")
        m = point_level_metrics(pred_idx, gt_idx, len(class_tuple), ignore_index=-1)
        present = [c for c, p in zip(class_tuple, m["present"]) if p]
        results[str(key)] = {
            "miou": m["miou"],
            "macc": m["macc"],
            "oacc": m["oacc"],
            "num_points": m["num_points"],
            "present": present,
            "per_class_iou": {c: float(v) for c, v, p in zip(class_tuple, m["per_class_iou"], m["present"]) if p},
            "per_class_acc": {c: float(v) for c, v, p in zip(class_tuple, m["per_class_acc"], m["present"]) if p},
        }
    return results


def scannet_summary(results: Mapping[str, Mapping[str, Any]]) -> Dict[str, float]:
    """Flatten ``evaluate_point_labels`` output for ns-eval's metrics dict:
    ``{"scannet19_miou": ..., "scannet19_macc": ..., "scannet15_miou": ..., ...}``."""
    out: Dict[str, float] = {}
    for key, r in results.items():
        out[f"scannet{key}_miou"] = float(r["miou"])
        out[f"scannet{key}_macc"] = float(r["macc"])
    return out
