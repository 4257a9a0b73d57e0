"""Read (and write) LangSplat's preprocessed language features (docs/method.md, "Preprocessing").

Layout, in a ``language_features/`` folder, per image stem:

- ``<stem>_s.npy``: [4, H, W] integer-valued array (LangSplat itself saves float32), one row per
  level in the order ``default, s, m, l``; -1 = no mask; every other value is a *global* row of
  ``_f.npy`` (the rows of level k follow those of the levels before it);
- ``<stem>_f.npy``: [total masks, D] float (float16 from LangSplat).

OpenGaussian and the official OpenInsGaussian release consume this layout, so scenes already
preprocessed that way can be used without running SAM/CLIP again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Literal, Tuple, Union

import numpy as np

from oig_nerfstudio.preprocess.sam_masks import LANGSPLAT_LEVELS, level_key

PathLike = Union[str, Path]


def langsplat_paths(folder: PathLike, stem: str, feature_suffix: str = "f") -> Tuple[Path, Path]:
    """(``<stem>_s.npy``, ``<stem>_<feature_suffix>.npy``) inside ``folder``."""
    folder = Path(folder)
    return folder / f"{stem}_s.npy", folder / f"{stem}_{feature_suffix}.npy"


Numbering = Literal["dense", "reference"]


def read_langsplat(
    folder: PathLike, stem: str, level: str = "whole", feature_suffix: str = "f", numbering: Numbering = "dense"
) -> Tuple[np.ndarray, np.ndarray]:
    """One level of one image from LangSplat's layout, with ids re-numbered from 0.

    Args:
        folder: the ``language_features`` folder.
        stem: image file name without extension (``frame_00001`` for ``frame_00001.jpg``).
        level: ``whole``/``part``/``subpart``/``all`` or LangSplat's ``l``/``m``/``s``/``default``.
        feature_suffix: which row-aligned feature file to read: ``f`` (LangSplat's) or, in this
            project's extension of the layout, ``local`` / ``context`` (the two features before fusion).
        numbering: ``"dense"``: the ids the level's pixels use, numbered 0..n-1 in the order of their
            global rows; ``"reference"``: the official code's (``get_SAM_mask_and_feat``, and the feature
            rows ``[start_id, end_id)`` of its language binding): the global id minus the previous level's
            largest id in the image plus 1 (0 for LangSplat's first level, ``default``), so the level's ids
            that own no pixel (a SAM mask painted over by smaller ones) keep their place and their row; n
            is the largest such id + 1. Rows of ids without pixels are never matched: a non-finite one is
            read as 0.

    Returns:
        (mask map [H, W] int32 with ids 0..n-1 and -1 = none, features [n, D] float32). Row i of
        the features belongs to id i; ids keep the order of their global rows. A level without
        masks gives an all -1 map and a [0, D] array.

    Raises:
        FileNotFoundError: a file is missing.
        ValueError: shapes that do not fit the layout, non-integer or out-of-range ids, NaN or
            infinite features in the rows the level uses (the message names the file and the row).
    """
    if numbering not in ("dense", "reference"):
        raise ValueError(f"numbering must be 'dense' or 'reference' (the official code's ids), got {numbering!r}")
    row_index = LANGSPLAT_LEVELS.index(level_key(level))
    seg_path, feat_path = langsplat_paths(folder, stem, feature_suffix)
    for path in (seg_path, feat_path):
        if not path.is_file():
            raise FileNotFoundError(
                f"LangSplat feature file {path} is missing: expected {stem}_s.npy ([4, H, W] mask ids) and "
                f"{stem}_f.npy ([masks, D] features) in {Path(folder)} (LangSplat's preprocess.py output)"
            )
    try:
        seg = np.load(seg_path, allow_pickle=False)
        feats = np.load(feat_path, allow_pickle=False)
    except Exception as err:
        raise ValueError(f"cannot read LangSplat files of {stem!r} in {folder}: {err}") from err
    if seg.ndim != 3 or seg.shape[0] != len(LANGSPLAT_LEVELS):
        raise ValueError(f"{seg_path.name} must be [4, H, W] (levels default, s, m, l), got shape {seg.shape}")
    if feats.ndim != 2:
        raise ValueError(f"{feat_path.name} must be [masks, D], got shape {feats.shape}")
    row = seg[row_index]
    if not np.issubdtype(row.dtype, np.integer):
        if not np.all(np.isfinite(row)) or not np.all(row == np.round(row)):
            raise ValueError(f"{seg_path.name} holds non-integer mask ids")
    ids = row.astype(np.int64)
    total = feats.shape[0]
    if ids.size and (ids.min() < -1 or ids.max() >= total):
        raise ValueError(
            f"{seg_path.name} level {level!r} has ids {ids.min()}..{ids.max()} but {feat_path.name} has only "
            f"{total} rows (valid ids: -1..{total - 1}); the two files do not belong together"
        )
    used = np.unique(ids[ids >= 0])
    bad = used[~np.isfinite(feats[used]).all(axis=1)] if used.size else used
    if bad.size:
        raise ValueError(
            f"{feat_path} row {int(bad[0])} holds NaN or infinite values ({bad.size} such row(s) used by level "
            f"{level!r}, rows {', '.join(map(str, bad[:5].tolist()))}{' ...' if bad.size > 5 else ''}): the features are "
            "damaged: regenerate them (LangSplat's preprocess.py), or train with --pipeline.datamanager.mask-source sam "
            "to compute masks and features here instead"
        )
    if numbering == "reference":
        previous = seg[row_index - 1] if row_index > 0 else None
        start = int(np.max(previous)) + 1 if previous is not None and previous.size else 0
        local = np.where(ids - start >= 0, ids - start, -1).astype(np.int32)  # the reference's clamp_min(-1)
        n = int(local.max()) + 1 if local.size else 0
        rows = feats[start : start + max(n, 0)].astype(np.float32)
        rows[~np.isfinite(rows).all(axis=1)] = 0.0  # only rows of ids without pixels can be left here
        return local, rows
    remap = np.full(total + 1, -1, dtype=np.int32)
    remap[used] = np.arange(used.size, dtype=np.int32)
    mask_map = np.where(ids >= 0, remap[np.maximum(ids, 0)], -1).astype(np.int32)
    return mask_map, feats[used].astype(np.float32)


def write_langsplat(
    folder: PathLike, stem: str, levels: Dict[str, Tuple[np.ndarray, np.ndarray]]
) -> Tuple[Path, Path]:
    """Write LangSplat's layout (for tests and export tools).

    Args:
        folder: destination ``language_features`` folder (created).
        stem: image stem.
        levels: level name or key -> (mask map [H, W] int with local ids 0..n-1 / -1, features [n, D]).
            Levels not given get an all -1 row.

    Returns:
        the two written paths. ``_s.npy`` is int32, ``_f.npy`` float16 (LangSplat's precision).
    """
    by_key = {level_key(k): v for k, v in levels.items()}
    if not by_key:
        raise ValueError("give at least one level to write")
    shapes = {np.asarray(m).shape for m, _ in by_key.values()}
    dims = {np.asarray(f).shape[1] for _, f in by_key.values() if np.asarray(f).ndim == 2}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"all level maps must be [H, W] of one size, got {sorted(shapes)}")
    if len(dims) != 1:
        raise ValueError(f"all level features must be [n, D] with one D, got widths {sorted(dims)}")
    (h, w), d = next(iter(shapes)), next(iter(dims))
    seg = np.full((len(LANGSPLAT_LEVELS), h, w), -1, dtype=np.int32)
    chunks, offset = [], 0
    for row, key in enumerate(LANGSPLAT_LEVELS):
        if key not in by_key:
            continue
        mask_map, feats = (np.asarray(a) for a in by_key[key])
        n = feats.shape[0]
        if mask_map.size and (mask_map.min() < -1 or mask_map.max() >= n):
            raise ValueError(f"level {key!r}: map ids {mask_map.min()}..{mask_map.max()} do not fit {n} features")
        seg[row] = np.where(mask_map >= 0, mask_map + offset, -1)
        chunks.append(feats.reshape(n, d))
        offset += n
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    seg_path, feat_path = langsplat_paths(folder, stem)
    np.save(seg_path, seg)
    np.save(feat_path, np.concatenate(chunks).astype(np.float16) if chunks else np.zeros((0, d), np.float16))
    return seg_path, feat_path


__all__ = ["langsplat_paths", "read_langsplat", "write_langsplat"]
