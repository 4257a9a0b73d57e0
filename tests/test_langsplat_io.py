"""Tests of oig_nerfstudio.data.langsplat_io (LangSplat's language_features layout)."""

from __future__ import annotations

import numpy as np
import pytest

from oig_nerfstudio.data.langsplat_io import langsplat_paths, read_langsplat, write_langsplat


def _level(n: int, seed: int, h: int = 6, w: int = 7, d: int = 4):
    rng = np.random.default_rng(seed)
    mask_map = rng.integers(-1, n, (h, w)).astype(np.int32) if n else -np.ones((h, w), np.int32)
    if n:
        mask_map.flat[:n] = np.arange(n)  # every id present
    return mask_map, rng.normal(size=(n, d)).astype(np.float32)


def test_roundtrip_every_level(tmp_path):
    levels = {"all": _level(5, 0), "subpart": _level(3, 1), "part": _level(0, 2), "whole": _level(2, 3)}
    seg_path, feat_path = write_langsplat(tmp_path, "frame_00001", levels)
    seg, feats = np.load(seg_path), np.load(feat_path)
    assert seg.shape == (4, 6, 7) and feats.shape == (10, 4) and feats.dtype == np.float16
    assert seg[3].max() == 9 and seg[1][seg[1] >= 0].min() == 5  # ids are global rows
    for name, (mask_map, f) in levels.items():
        got_map, got_f = read_langsplat(tmp_path, "frame_00001", name)
        assert got_map.dtype == np.int32 and got_f.dtype == np.float32
        np.testing.assert_array_equal(got_map, mask_map)
        np.testing.assert_allclose(got_f, f, atol=2e-3)
    empty_map, empty_f = read_langsplat(tmp_path, "frame_00001", "m")  # LangSplat key works too
    assert (empty_map == -1).all() and empty_f.shape == (0, 4)


def test_reads_langsplat_float_maps_and_renumbers(tmp_path):
    seg = -np.ones((4, 3, 3), dtype=np.float32)  # LangSplat saves its maps as float32
    seg[3] = [[7, 7, -1], [9, -1, -1], [9, 9, 7]]  # level l uses global rows 7 and 9 only
    feats = np.arange(10 * 2, dtype=np.float16).reshape(10, 2)
    s, f = langsplat_paths(tmp_path, "img")
    np.save(s, seg)
    np.save(f, feats)
    mask_map, rows = read_langsplat(tmp_path, "img", "whole")
    assert mask_map.tolist() == [[0, 0, -1], [1, -1, -1], [1, 1, 0]]
    np.testing.assert_array_equal(rows, feats[[7, 9]].astype(np.float32))


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="frame_1_s.npy"):
        read_langsplat(tmp_path, "frame_1", "whole")
    s, f = langsplat_paths(tmp_path, "x")
    np.save(s, np.zeros((3, 4, 4), np.int32))
    np.save(f, np.zeros((2, 5), np.float16))
    with pytest.raises(ValueError, match=r"\[4, H, W\]"):
        read_langsplat(tmp_path, "x", "whole")
    np.save(s, np.full((4, 4, 4), 2, np.int32))
    with pytest.raises(ValueError, match="only 2 rows"):
        read_langsplat(tmp_path, "x", "whole")
    np.save(s, np.full((4, 4, 4), 0.5, np.float32))
    with pytest.raises(ValueError, match="non-integer"):
        read_langsplat(tmp_path, "x", "whole")
    np.save(s, np.zeros((4, 4, 4), np.int32))
    np.save(f, np.zeros(5, np.float16))
    with pytest.raises(ValueError, match=r"\[masks, D\]"):
        read_langsplat(tmp_path, "x", "whole")
    with pytest.raises(ValueError, match="unknown mask level"):
        read_langsplat(tmp_path, "x", "huge")


def test_non_finite_features_name_the_file_and_row(tmp_path):
    mask_map = np.array([[0, 1], [1, -1]])
    feats = np.ones((2, 4), np.float32)
    s, f = write_langsplat(tmp_path, "img", {"l": (mask_map, feats)})
    bad = np.load(f)
    bad[1, 2] = np.nan
    np.save(f, bad)
    with pytest.raises(ValueError, match=r"img_f\.npy row 1 holds NaN or infinite"):
        read_langsplat(tmp_path, "img", "whole")
    bad[1, 2] = np.inf
    np.save(f, bad)
    with pytest.raises(ValueError, match="row 1"):
        read_langsplat(tmp_path, "img", "whole")
    # a damaged row the level does not use is not read, so it is not refused
    np.save(s, np.where(np.load(s) == 1, -1, np.load(s)))
    _, rows = read_langsplat(tmp_path, "img", "whole")
    assert rows.shape == (1, 4) and np.isfinite(rows).all()


def test_reference_numbering_keeps_the_ids_without_pixels(tmp_path):
    """The official code's ids (``get_SAM_mask_and_feat``; its binding reads the feature rows
    ``[prev max + 1, level max + 1)``): a level's global ids minus the previous level's largest id in the image
    plus 1. Level m uses local ids 0..3 of its 5 rows (row 4, its last, owns no pixel); level l's 4 masks use
    ids 0, 2, 3 (id 1 owns no pixel). Globally m is rows 0..4, l rows 5..8; m's largest pixel id is 3, so the
    reference's l ids start at row 4: m's pixel-less row 4 becomes l's id 0, l's rows 5..8 its ids 1..4."""
    part = np.array([[0, 1, 2], [3, 3, -1]])
    whole = np.array([[0, 0, 2], [3, -1, 3]])
    f_part = np.arange(5 * 2, dtype=np.float32).reshape(5, 2)
    f_whole = 100 + np.arange(4 * 2, dtype=np.float32).reshape(4, 2)
    write_langsplat(tmp_path, "img", {"part": (part, f_part), "whole": (whole, f_whole)})
    dense, dense_f = read_langsplat(tmp_path, "img", "whole")
    assert dense.tolist() == [[0, 0, 1], [2, -1, 2]] and dense_f.tolist() == f_whole[[0, 2, 3]].tolist()
    ref, ref_f = read_langsplat(tmp_path, "img", "whole", numbering="reference")
    assert ref.tolist() == [[1, 1, 3], [4, -1, 4]]
    np.testing.assert_array_equal(ref_f, np.concatenate([f_part[4:], f_whole]))  # row i belongs to id i
    # the first level of the layout (default) starts at row 0; a level whose previous level is empty too
    ref_part, rows = read_langsplat(tmp_path, "img", "part", numbering="reference")
    assert ref_part.tolist() == [[0, 1, 2], [3, 3, -1]] and rows.shape == (4, 2)  # ids 0..3 (row 4: no pixel)
    with pytest.raises(ValueError, match="numbering"):
        read_langsplat(tmp_path, "img", "whole", numbering="global")
    # a non-finite row of an id without pixels is never used: read as 0; one of an id with pixels is refused
    seg_path, feat_path = langsplat_paths(tmp_path, "img")
    feats = np.load(feat_path)
    feats[4] = np.nan
    np.save(feat_path, feats)
    _, rows = read_langsplat(tmp_path, "img", "whole", numbering="reference")
    assert rows[0].tolist() == [0.0, 0.0] and np.isfinite(rows).all()
    feats[6] = np.inf  # l's id 1 in the dense numbering: owns no pixel either
    feats[5] = np.inf  # l's first mask, with pixels
    np.save(feat_path, feats)
    with pytest.raises(ValueError, match="row 5"):
        read_langsplat(tmp_path, "img", "whole", numbering="reference")
