"""Tests of oig_nerfstudio.eval.lerf_gt_images: the release's mask images (gt/<frame>/<category>.jpg, pixel > 10)
against the label polygons they were drawn from, on synthetic frames, and their use by load_lerf_labels."""

import json

import numpy as np
import pytest
from PIL import Image

from oig_nerfstudio.eval.lerf_gt_images import GT_IMAGE_THRESHOLD, read_gt_image
from oig_nerfstudio.eval.lerf_ovs import load_lerf_labels, rasterize_polygons

H, W = 150, 200


def _polygons(rng, count=3):
    out = []
    for _ in range(count):
        c = rng.uniform([30, 30], [W - 30, H - 30])
        n = int(rng.integers(3, 9))
        angle = np.sort(rng.uniform(0, 2 * np.pi, n))
        radius = rng.uniform(8, 40) * rng.uniform(0.5, 1.0, n)
        out.append(np.stack([c[0] + radius * np.cos(angle), c[1] + radius * np.sin(angle)], 1))
    return out


def _jpeg(mask, path, quality):
    Image.fromarray(mask.astype(np.uint8) * 255).save(path, format="JPEG", quality=quality)


@pytest.mark.parametrize("seed", range(5))
def test_a_mask_image_of_the_polygons_gives_their_pixels(tmp_path, seed):
    """The release's images are LangSplat's ``vis_mask_save`` of the polygons' mask (0 / 255, ``cv2.imwrite``'s
    JPEG at its default quality 95): there the ringing stays under the threshold, and the image's pixels > 10
    are the polygons' (PIL's JPEG at 95 too)."""
    import cv2

    polygons = _polygons(np.random.default_rng(seed))
    mask = rasterize_polygons(polygons, H, W)
    cv2.imwrite(str(tmp_path / "m.jpg"), mask.astype(np.uint8) * 255)
    assert np.array_equal(read_gt_image(tmp_path / "m.jpg"), mask)
    _jpeg(mask, tmp_path / "p.jpg", 95)
    assert np.array_equal(read_gt_image(tmp_path / "p.jpg"), mask)


def test_stronger_compression_differs_only_in_the_blocks_an_edge_crosses(tmp_path):
    """At quality 75 the ringing crosses 10 here and there, but only inside the 8 x 8 JPEG blocks that hold
    both mask and background pixels (a uniform block survives compression): the threshold keeps the rest."""
    mask = rasterize_polygons(_polygons(np.random.default_rng(7), count=4), H, W)
    _jpeg(mask, tmp_path / "m.jpg", 75)
    got = read_gt_image(tmp_path / "m.jpg")
    raw = np.asarray(Image.open(tmp_path / "m.jpg"))
    assert (got != mask).any() and (raw > 0).sum() > mask.sum()  # the case is not trivial
    pad = np.pad(mask, ((0, -H % 8), (0, -W % 8)), mode="edge")
    blocks = pad.reshape(pad.shape[0] // 8, 8, pad.shape[1] // 8, 8)
    mixed = (blocks.any(axis=(1, 3)) & ~blocks.all(axis=(1, 3)))
    mixed = np.repeat(np.repeat(mixed, 8, 0), 8, 1)[:H, :W]
    assert not ((got != mask) & ~mixed).any()


def test_threshold_is_strictly_greater_than_10_and_colour_images_are_made_grey(tmp_path):
    values = np.array([[0, 10, 11, 255]], dtype=np.uint8)
    Image.fromarray(values).save(tmp_path / "g.png")
    assert read_gt_image(tmp_path / "g.png").tolist() == [[False, False, True, True]]
    assert GT_IMAGE_THRESHOLD == 10
    rgb = np.zeros((2, 2, 3), dtype=np.uint8)
    rgb[0, 0] = 255
    Image.fromarray(rgb).save(tmp_path / "c.jpg", quality=100)
    assert read_gt_image(tmp_path / "c.jpg")[0, 0] and not read_gt_image(tmp_path / "c.jpg")[1, 1]


def _label(folder, stem, objects):
    folder.mkdir(parents=True, exist_ok=True)
    info = {"height": H, "width": W, "name": f"{stem}.jpg"}
    (folder / f"{stem}.json").write_text(json.dumps({"info": info, "objects": objects}))


def test_labels_take_the_mask_images_where_a_frame_has_them(tmp_path):
    rng = np.random.default_rng(3)
    cup, plate = _polygons(rng, 1)[0], _polygons(rng, 1)[0]
    objects = [{"category": "cup", "segmentation": cup.tolist()}, {"category": "plate", "segmentation": plate.tolist()}]
    _label(tmp_path, "frame_00001", objects)
    _label(tmp_path, "frame_00002", objects)
    gt = tmp_path / "gt" / "frame_00001"
    gt.mkdir(parents=True)
    image_cup = np.zeros((H, W), dtype=bool)
    image_cup[10:40, 20:60] = True  # deliberately not the polygon: which source was read is visible
    _jpeg(image_cup, gt / "cup.jpg", 95)
    _jpeg(rasterize_polygons([plate], H, W), gt / "plate.jpg", 95)
    _jpeg(rasterize_polygons([cup], H, W), gt / "spoon.jpg", 95)  # a category the polygons lack

    auto = load_lerf_labels(tmp_path)
    f1, f2 = auto.frames
    assert (f1.mask_source, f2.mask_source) == ("images", "polygons")
    assert sorted(f1.masks) == ["cup", "plate", "spoon"] and np.array_equal(f1.masks["cup"], image_cup)
    assert np.array_equal(f1.masks["plate"], rasterize_polygons([plate], H, W))
    assert np.array_equal(f2.masks["cup"], rasterize_polygons([cup], H, W))
    assert any("images without a polygon: spoon" in p for p in auto.problems)

    polygons = load_lerf_labels(tmp_path, gt_masks="polygons")
    assert [f.mask_source for f in polygons.frames] == ["polygons", "polygons"]
    assert sorted(polygons.frames[0].masks) == ["cup", "plate"]

    images = load_lerf_labels(tmp_path, gt_masks="images")
    assert [f.name for f in images.frames] == ["frame_00001.jpg"]
    assert any("frame_00002.json: no mask images" in p for p in images.problems)
    with pytest.raises(ValueError, match="gt_masks must be"):
        load_lerf_labels(tmp_path, gt_masks="jpeg")
