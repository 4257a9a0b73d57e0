"""Tests of oig_nerfstudio.synthetic.release_layout: a synthetic scene's labels in the LeRF-OVS release's layout,
whose mask images give the polygons' pixels (the official evaluation reads the images, pixel > 10)."""

import numpy as np

from oig_nerfstudio.eval.lerf_ovs import find_label_dir, load_lerf_labels
from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene


def test_release_layout_mask_images_give_the_polygons_pixels(tmp_path):
    labels = tmp_path / "label"
    scene = make_synthetic_scene(SyntheticSceneConfig(output=tmp_path / "figurines", width=64, height=48, num_views=8,
                                                      num_points=300, label_every=2, labels_output=labels,
                                                      progress=False))
    assert not (scene / "label").exists()
    assert find_label_dir(scene) == labels / "figurines"  # found beside the scene, as the release lays it out
    frames = sorted(p.stem for p in (labels / "figurines").glob("*.json"))
    assert frames == ["frame_00000", "frame_00002", "frame_00004", "frame_00006"]
    assert all(any((labels / "figurines" / "gt" / f).glob("*.jpg")) for f in frames)
    images = load_lerf_labels(labels / "figurines", gt_masks="images")
    polygons = load_lerf_labels(labels / "figurines", gt_masks="polygons")
    assert not images.problems and len(images.frames) == len(polygons.frames) == 4
    for a, b in zip(images.frames, polygons.frames):
        assert (a.mask_source, b.mask_source) == ("images", "polygons")
        assert sorted(a.masks) == sorted(b.masks) and a.masks
        for category in a.masks:
            assert np.array_equal(a.masks[category], b.masks[category]), (a.name, category)
