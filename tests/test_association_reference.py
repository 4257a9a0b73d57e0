"""The association's per-leaf, per-view reference path (oig_nerfstudio.model.association_reference) on a
hand-made scene; the tests comparing it with the fast path are in test_association.py."""

import torch

from association_scenes import hand_scene
from oig_nerfstudio.model import association_reference as R


def test_visible_gaussians_is_radius_above_zero():
    inputs = hand_scene()
    visible = R.visible_gaussians("torch", inputs, 0)
    per_leaf = torch.bincount(inputs.leaf_ids[visible], minlength=3)
    assert per_leaf.tolist() == [9, 10, 10]
