"""Tests of oig_nerfstudio.data.gt_masks: reading a scene's ground-truth instance masks (gt_masks.npz)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from oig_nerfstudio.data.gt_masks import MASK_BACKGROUND, read_gt_masks


@pytest.fixture
def gt_file(tmp_path) -> Path:
    """A small gt_masks.npz as oig-synthetic writes it: uint8 [V, H, W] masks and V image file names."""
    masks = np.random.default_rng(0).integers(0, 4, (3, 6, 8)).astype(np.uint8)
    masks[:, 0, 0] = MASK_BACKGROUND
    names = np.array([f"frame_{i:05d}.png" for i in range(3)])
    path = tmp_path / "scene" / "gt_masks.npz"
    path.parent.mkdir()
    np.savez_compressed(path, masks=masks, names=names)
    return path


def test_read_gt_masks_decompresses_once(gt_file, tmp_path, monkeypatch):
    """read_gt_masks maps every image stem to its frame and reads the stacked array once (not once per frame,
    which made the association benchmark spend minutes in zlib at many views); a malformed file is an error."""
    z = np.load(gt_file)
    masks, names = z["masks"], z["names"]
    reads = []
    getitem = np.lib.npyio.NpzFile.__getitem__
    monkeypatch.setattr(np.lib.npyio.NpzFile, "__getitem__", lambda self, key: reads.append(key) or getitem(self, key))
    gt = read_gt_masks(gt_file)
    assert reads.count("masks") == 1 and len(masks) > 1
    assert list(gt) == [Path(str(n)).stem for n in names]
    for i, n in enumerate(names):
        np.testing.assert_array_equal(gt[Path(str(n)).stem], masks[i])
    assert int(gt["frame_00000"][0, 0]) == MASK_BACKGROUND
    bad = tmp_path / "gt_masks.npz"
    np.savez_compressed(bad, masks=masks[0], names=names[:1])
    with pytest.raises(ValueError, match="regenerate the scene"):
        read_gt_masks(bad)
