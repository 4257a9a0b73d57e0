"""Tests of oig_nerfstudio.eval.lerf_ovs (and the binary IoU of eval.metrics)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from oig_nerfstudio.eval.lerf_ovs import (
    LabelledFrame,
    SelectionRule,
    binary_iou,
    check_categories,
    find_label_dir,
    frame_ious,
    lerf_ovs_summary,
    load_lerf_labels,
    match_frames_to_cameras,
    rasterize_polygons,
    resize_mask,
    side_by_side,
    knn_inliers,
    reference_selection,
)


def square(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def write_label(folder: Path, stem: str, objects, height=8, width=8, name=None):
    folder.mkdir(parents=True, exist_ok=True)
    data = {"info": {"height": height, "width": width, "name": name or f"{stem}.jpg"}, "objects": objects}
    (folder / f"{stem}.json").write_text(json.dumps(data))


def obj(category, polygon):
    xs, ys = [p[0] for p in polygon], [p[1] for p in polygon]
    return {"category": category, "bbox": [min(xs), min(ys), max(xs), max(ys)], "segmentation": polygon}


# ------------------------------------------------------------------------------ IoU and summary


def test_binary_iou_by_hand():
    # 4x4: pred = the top two rows (8 px), gt = the left two columns (8 px).
    # intersection = top-left 2x2 = 4 px; union = 8 + 8 - 4 = 12 px; IoU = 4 / 12 = 1/3.
    pred = np.zeros((4, 4), bool)
    pred[:2, :] = True
    gt = np.zeros((4, 4), bool)
    gt[:, :2] = True
    assert binary_iou(pred, gt) == pytest.approx(1 / 3)
    # One pixel of a 4-pixel GT square, nothing else: 1 / 4.
    gt2 = np.zeros((4, 4), bool)
    gt2[1:3, 1:3] = True
    one = np.zeros((4, 4), bool)
    one[1, 1] = True
    assert binary_iou(one, gt2) == pytest.approx(0.25)
    assert binary_iou(gt2, gt2) == 1.0
    # Protocol: a missing prediction (all False) against a non-empty GT scores 0.
    assert binary_iou(np.zeros((4, 4), bool), gt2) == 0.0
    # Convention: empty vs empty agree perfectly.
    assert binary_iou(np.zeros((4, 4), bool), np.zeros((4, 4), bool)) == 1.0
    with pytest.raises(ValueError, match="resize"):
        binary_iou(np.zeros((4, 4), bool), np.zeros((2, 2), bool))


def test_summary_by_hand_from_masks():
    # Two 4x4 frames; the IoUs come from real masks, then the summary from the IoUs.
    gt_a = np.zeros((4, 4), bool)
    gt_a[:, :2] = True  # 8 px
    gt_b = np.zeros((4, 4), bool)
    gt_b[1:3, 1:3] = True  # 4 px
    f1 = LabelledFrame("frame_00001.jpg", "frame_00001", "frame_00001.json", 4, 4, {"cup": gt_a, "bowl": gt_b})
    f2 = LabelledFrame("frame_00002.jpg", "frame_00002", "frame_00002.json", 4, 4, {"cup": gt_a, "egg": gt_b})
    top = np.zeros((4, 4), bool)
    top[:2, :] = True  # vs gt_a: 4 / 12 = 1/3
    one = np.zeros((4, 4), bool)
    one[1, 1] = True  # vs gt_b: 1 / 4 = 0.25 exactly (tests strictness of > 0.25)
    left_col = np.zeros((4, 4), bool)
    left_col[:, 0] = True  # vs gt_a: 4 / 8 = 0.5 exactly (tests strictness of > 0.5)
    ious = {}
    ious.update(frame_ious(f1, {"cup": top, "bowl": one}))
    ious.update(frame_ious(f2, {"cup": left_col}))  # "egg" has no prediction -> 0
    assert ious[("frame_00002.jpg", "egg")] == 0.0
    s = lerf_ovs_summary(ious)
    # mIoU = (1/3 + 1/4 + 1/2 + 0) / 4 = (13/12) / 4 = 13/48
    assert s["lerf_ovs_miou"] == pytest.approx(13 / 48)
    # IoU > 0.25: only 1/3 and 1/2 (0.25 itself is not > 0.25) -> 2/4
    assert s["lerf_ovs_macc@0.25"] == pytest.approx(0.5)
    # IoU > 0.5: none (0.5 itself is not > 0.5) -> 0
    assert s["lerf_ovs_macc@0.5"] == 0.0
    assert s["lerf_ovs_num_queries"] == 4
    assert {"frame": "frame_00002.jpg", "category": "egg", "iou": 0.0} in s["per_query"]
    json.dumps(s)  # JSON-ready
    with pytest.raises(ValueError, match="no \\(frame, category\\) pairs"):
        lerf_ovs_summary({})


def test_frame_ious_resizes_gt_to_render_resolution():
    gt = np.zeros((8, 8), bool)
    gt[:4, :4] = True
    frame = LabelledFrame("f.jpg", "f", "f.json", 8, 8, {"cup": gt})
    pred = np.zeros((4, 4), bool)
    pred[:2, :2] = True
    assert frame_ious(frame, {"cup": pred}, 4, 4) == {("f.jpg", "cup"): 1.0}
    with pytest.raises(ValueError, match="render resolution"):
        frame_ious(frame, {"cup": pred})  # default resolution is the label's 8x8


# ------------------------------------------------------------------------------ rasterisation


def test_rasterize_square_triangle_union():
    # cv2 fills integer vertices inclusively: the square [0, 3] x [0, 3] is 4 x 4 = 16 pixels.
    sq = rasterize_polygons([square(0, 0, 3, 3)], 8, 8)
    assert sq.dtype == bool and sq.shape == (8, 8)
    assert sq.sum() == 16 and sq[:4, :4].all()
    # Triangle (0,0) (4,0) (0,4): pixels with x + y <= 4 -> 5 + 4 + 3 + 2 + 1 = 15.
    tri = rasterize_polygons([[[0, 0], [4, 0], [0, 4]]], 8, 8)
    ys, xs = np.nonzero(tri)
    assert tri.sum() == 15 and (xs + ys <= 4).all()
    # Two overlapping squares: 16 + 16 - 4 (overlap [2, 3] x [2, 3]) = 28.
    assert rasterize_polygons([square(0, 0, 3, 3), square(2, 2, 5, 5)], 8, 8).sum() == 28
    # A square inside another stays filled (one fillPoly call over both would punch a hole).
    assert rasterize_polygons([square(0, 0, 7, 7), square(2, 2, 5, 5)], 12, 12).sum() == 64
    # Rounding: truncation (the reference) vs nearest.
    frac = [square(0.9, 0.9, 3.9, 3.9)]
    assert rasterize_polygons(frac, 8, 8)[0, 0] and rasterize_polygons(frac, 8, 8).sum() == 16
    nearest = rasterize_polygons(frac, 8, 8, rounding="nearest")
    assert not nearest[0, 0] and nearest[1:5, 1:5].all() and nearest.sum() == 16
    # Vertices outside the image are clipped.
    assert rasterize_polygons([square(-5, -5, 1, 1)], 4, 4).sum() == 4


def test_resize_mask_nearest():
    small = np.array([[True, False], [False, True]])
    big = resize_mask(small, 4, 4)
    np.testing.assert_array_equal(big, np.kron(small, np.ones((2, 2), bool)))
    np.testing.assert_array_equal(resize_mask(big, 2, 2), small)
    assert resize_mask(small, 3, 5).shape == (3, 5)


# ------------------------------------------------------------------------------ label loading


def test_load_labels_unites_polygons_of_a_category(tmp_path):
    write_label(
        tmp_path,
        "frame_00001",
        [obj("cup", square(0, 0, 1, 1)), obj("bowl", square(4, 4, 6, 6)), obj("cup", square(6, 0, 7, 1))],
        height=8,
        width=10,
    )
    (tmp_path / "frame_00001.jpg").write_bytes(b"not read")  # release copies beside the JSONs
    labels = load_lerf_labels(tmp_path)
    assert labels.problems == []
    (frame,) = labels.frames
    assert (frame.name, frame.stem, frame.label_file) == ("frame_00001.jpg", "frame_00001", "frame_00001.json")
    assert (frame.height, frame.width) == (8, 10)
    assert set(frame.masks) == {"cup", "bowl"}
    assert frame.masks["cup"].shape == (8, 10)
    assert frame.masks["cup"].sum() == 4 + 4 and frame.masks["bowl"].sum() == 9
    assert labels.categories() == {"cup": ["frame_00001.jpg"], "bowl": ["frame_00001.jpg"]}
    assert labels.num_queries == 2


def test_load_labels_name_falls_back_to_stem_and_multi_polygon(tmp_path):
    (tmp_path / "frame_00007.json").write_text(
        json.dumps({"info": {"height": 4, "width": 4}, "objects": [
            {"category": "cup", "segmentation": [square(0, 0, 1, 1), square(2, 2, 3, 3)]}]})
    )
    labels = load_lerf_labels(tmp_path)
    assert labels.problems == []
    assert labels.frames[0].name == "frame_00007" and labels.frames[0].masks["cup"].sum() == 8


def test_malformed_inputs_are_reported_and_the_rest_loads(tmp_path):
    good = [obj("cup", square(0, 0, 3, 3))]
    write_label(tmp_path, "frame_00001", good)
    (tmp_path / "frame_00002.json").write_text('{"info": {"height": 8,\n "width": 8,, }')
    (tmp_path / "frame_00003.json").write_text(json.dumps({"info": {"height": 8, "width": 8}}))
    write_label(
        tmp_path,
        "frame_00004",
        [obj("cup", square(0, 0, 3, 3)), obj("spoon", square(4, 4, 5, 5)), obj("plate", square(0, 4, 2, 6)),
         {"category": "teapot", "segmentation": [[1, 1], [5, 5]]}],
    )
    write_label(tmp_path, "frame_00005", [{"category": "cup", "segmentation": [[0, 0], ["a", 1], [2, 2]]}])
    write_label(tmp_path, "frame_00006", [{"category": "", "segmentation": square(0, 0, 3, 3)},
                                          obj("bowl", square(20, 20, 30, 30)), obj("cup", square(1, 1, 2, 2))])
    labels = load_lerf_labels(tmp_path)
    problems = labels.problems

    def one(needle):
        hits = [p for p in problems if needle in p]
        assert len(hits) == 1, (needle, problems)
        return hits[0]

    assert one("frame_00002.json").startswith("frame_00002.json: not valid JSON (line 2 col 13)")
    assert one("frame_00002.json").endswith(": skipped")
    assert "missing key 'objects'" in one("frame_00003.json")
    assert one("frame_00004.json") == (
        "frame_00004.json: object 3 ('teapot') has a polygon with 2 points; a polygon needs at least 3: skipped"
    )
    assert "non-numeric coordinates" in one("frame_00005.json: object 0 ('cup')")
    assert "frame_00005.json: no usable annotated category" in " ".join(problems)
    assert "empty or missing category" in one("frame_00006.json: object 0")
    assert "'bowl' covers no pixel" in one("frame_00006.json: category")
    # The well-formed frames and objects still load.
    by_stem = {f.stem: f for f in labels.frames}
    assert set(by_stem) == {"frame_00001", "frame_00004", "frame_00006"}
    assert set(by_stem["frame_00004"].masks) == {"cup", "spoon", "plate"}
    assert set(by_stem["frame_00006"].masks) == {"cup"}
    with pytest.raises(FileNotFoundError):
        load_lerf_labels(tmp_path / "nope")


def test_bad_info_and_duplicate_frames(tmp_path):
    write_label(tmp_path, "a", [obj("cup", square(0, 0, 1, 1))], height=0)
    write_label(tmp_path, "b", [obj("cup", square(0, 0, 1, 1))], name="frame_00009.jpg")
    write_label(tmp_path, "c", [obj("cup", square(0, 0, 1, 1))], name="images/FRAME_00009.JPG")
    labels = load_lerf_labels(tmp_path)
    assert any(p.startswith("a.json: info.height and info.width must be positive") for p in labels.problems)
    assert any(p.startswith("c.json: labels image") and "b.json" in p for p in labels.problems)
    assert [f.label_file for f in labels.frames] == ["b.json"]


# ------------------------------------------------------------------------------ finding labels


def test_find_label_dir_search_order(tmp_path):
    scene = tmp_path / "teatime"
    scene.mkdir()
    assert find_label_dir(scene) is None
    release = tmp_path / "label" / "teatime"
    write_label(release, "frame_00001", [])
    assert find_label_dir(scene) == release  # 3. release layout
    inside = scene / "label"
    write_label(inside, "frame_00001", [])
    assert find_label_dir(scene) == inside  # 2. data_dir/label wins over the release layout
    assert find_label_dir(scene, release) == release  # 1. explicit option wins
    assert find_label_dir(scene, tmp_path / "label") == release  # explicit label root -> <scene>
    with pytest.raises(FileNotFoundError, match="does not exist"):
        find_label_dir(scene, tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no"):
        find_label_dir(scene, tmp_path / "empty")


# ------------------------------------------------------------------------------ frames -> cameras


def test_match_frames_to_cameras():
    splits = {
        "train": ["images/frame_00001.JPG", "images/frame_00002.jpg", "images/frame_00005.jpg"],
        "eval": ["images_2/frame_00041.png", "images/frame_00005.jpg", "a/frame_00077.jpg", "b/frame_00077.png"],
    }
    frames = ["frame_00001.jpg", "FRAME_00002", "frame_00041.jpg", "frame_00099.json", "frame_00005.jpg",
              "frame_00077.jpg"]
    cameras, problems = match_frames_to_cameras(frames, splits)
    assert cameras == {
        "frame_00001.jpg": ("train", 0),  # extension case
        "FRAME_00002": ("train", 1),  # name case, no extension
        "frame_00041.jpg": ("eval", 0),  # other split, other directory and extension
        "frame_00005.jpg": ("train", 2),  # same image in both splits: the first split wins
    }
    assert problems[0] == (
        "label frame_00099.json: no camera with image name frame_00099 in the train or eval split: skipped"
    )
    assert problems[1].startswith("label frame_00077.jpg: ambiguous") and "a/frame_00077.jpg" in problems[1]
    assert len(problems) == 2


# ------------------------------------------------------------------------------ text table


def test_check_categories():
    categories = {"cup": ["frame_00001.jpg"], "Teapot": ["frame_00001.jpg", "frame_00004.jpg"]}
    usable, problems = check_categories(categories, {"cup", "teapot"})
    assert usable == ["cup"]
    (msg,) = problems
    assert "'Teapot'" in msg and "frame_00001.jpg, frame_00004.jpg" in msg and "2 queries" in msg
    assert "'teapot'" in msg  # near-miss hint
    assert check_categories(categories, None) == (["cup", "Teapot"], [])


# ------------------------------------------------------------------------------ pictures


def test_side_by_side_shapes():
    pred = np.zeros((6, 5), bool)
    pred[1:3, 1:3] = True
    gt = np.zeros((6, 5), bool)
    gt[2:5, 2:4] = True
    img = side_by_side(pred, gt)
    assert img.dtype == np.uint8 and img.shape == (6, 2 * 5 + 2, 3)
    assert (img[1, 1] == 255).all() and (img[0, 0] == 0).all()  # prediction panel
    assert (img[:, 5:7] == 255).all()  # separator
    assert (img[2, 7 + 2] == 255).all()  # ground-truth panel
    rgb = np.full((6, 5, 3), 0.4, np.float64)
    under = side_by_side(pred, gt, rgb, separator=1)
    assert under.shape == (6, 11, 3) and under.dtype == np.uint8
    assert under[1, 1, 0] > under[1, 1, 1]  # prediction tinted red
    assert (side_by_side(pred, gt, np.full((6, 5, 3), 102, np.uint8), separator=1) == under).all()
    with pytest.raises(ValueError):
        side_by_side(pred, gt[:4])


# ------------------------------------------------------------------------------ selected Gaussians -> rendered


def on_x_axis(xs):
    return torch.tensor([[float(x), 0.0, 0.0] for x in xs])


def test_knn_inliers_by_hand():
    # n = 9 points on a line, K = floor(sqrt(9)) = 3 nearest, the point itself included (d = 0);
    # squared distances to them:
    #   x=2: [0, 16, 16] mean 10.667 | the three 6s: [0, 0, 0] | 7s and 8s: [0, 0, 1] mean 0.333
    #   x=13: [0, 25, 25] mean 16.667
    # all 27 values: sum 86, mean 3.185, sum of squares 1766, unbiased std sqrt((1766 - 86^2/27) / 26)
    # = 7.575: threshold 10.760. Kept: mean below it: all but x=13; x=2 stays by 0.09 (with the
    # biased std, 7.434, or with the std of the per-point means, or with the self-distance left out,
    # x=2 would go as well: this case pins the reference's exact statistics).
    pts = on_x_axis([2, 6, 6, 6, 7, 7, 8, 8, 13])
    expected = [True] * 8 + [False]
    assert knn_inliers(pts).tolist() == expected
    # squared distances against their own statistics: no units, no frame
    assert knn_inliers(pts * 1000.0 + torch.tensor([5.0, -3.0, 2.0])).tolist() == expected


def grid_scene():
    """A 10 x 10 grid (spacing 1) of small selected Gaussians, one oversized Gaussian at its centre,
    an outlier cluster of 5 far away, 2 selected but invisible, 3 visible but not selected."""
    grid = [[x, y, 0.0] for x in range(10) for y in range(10)]
    outliers = [[100.0 + i, 100.0, 0.0] for i in range(5)]
    big = [[4.5, 4.5, 0.0]]
    hidden = [[3.5, 3.5, 0.0], [5.5, 5.5, 0.0]]
    others = [[4.5, 5.5, 0.0], [5.5, 4.5, 0.0], [50.0, 50.0, 0.0]]
    means = torch.tensor(grid + outliers + big + hidden + others)
    n = means.shape[0]
    scales = torch.full((n, 3), 0.05)
    scales[105, 1] = 0.2  # one axis over 0.1 is enough to drop it
    selected = torch.ones(n, dtype=torch.bool)
    selected[108:] = False
    visible = torch.ones(n, dtype=torch.bool)
    visible[106:108] = False
    return selected, visible, scales, means


def test_reference_selection_drops_oversized_invisible_and_outlier_cluster():
    selected, visible, scales, means = grid_scene()
    keep = reference_selection(selected, visible, scales, means)
    # After visibility and scale: the 100 grid points + the 5 outliers (105 >= 100), K = 10.
    # Grid points: mean squared distance to their 10 nearest (self included) at most 3.9 (a corner:
    # 0, 1, 1, 2, 4, 4, 5, 5, 8, 9). Outliers: 5 of their 10 nearest are grid points about
    # 2 * 91^2 = 16562 away: mean over 8000. All 1050 values: mean about 400, std about 2560, so
    # the threshold is about 3000: the grid stays, the outlier cluster goes.
    assert keep is not None
    expected = torch.zeros_like(selected)
    expected[:100] = True
    assert keep.tolist() == expected.tolist()


def test_reference_selection_count_thresholds():
    selected, visible, scales, means = grid_scene()
    selected[100:105] = False  # no outlier cluster
    visible[0] = False  # 99 grid points + the oversized one
    no_knn = SelectionRule(outlier_removal=False)
    assert reference_selection(selected, visible, scales, means, no_knn) is None  # 99 < 100 after the scale filter
    assert reference_selection(selected, visible, scales, means) is None
    scales[105] = 0.05  # now the centre one is small: 100 remain
    keep = reference_selection(selected, visible, scales, means, no_knn)
    assert keep is not None and int(keep.sum()) == 100 and bool(keep[105])
    # without the scale filter the oversized one counts as well
    assert int(reference_selection(selected, visible, torch.full_like(scales, 5.0), means,
                                   SelectionRule(max_scale=None, outlier_removal=False)).sum()) == 100
    # The threshold is relative: the full 10 x 10 grid alone (K = 10) has per-point means 1.6
    # (64 inner points), 2.4 (24 edge points), 2.5 (8 next to a corner) and 3.9 (4 corners); all
    # 1000 values have mean (64 * 1.6 + 24 * 2.4 + 8 * 2.5 + 4 * 3.9) / 100 = 1.956 and std 1.474:
    # threshold 3.430, so the 4 corners go (with the outlier cluster above they stayed).
    grid = torch.ones_like(selected)
    grid[100:] = False
    keep = reference_selection(grid, torch.ones_like(grid), scales, means)
    corners = [0, 9, 90, 99]
    assert int(keep.sum()) == 96 and not keep[corners].any()
    # fewer than min_after_outliers after the outlier removal: no prediction. On the line of
    # test_knn_inliers_by_hand, 8 of 9 stay.
    line = on_x_axis([2, 6, 6, 6, 7, 7, 8, 8, 13])
    ones, small = torch.ones(9, dtype=torch.bool), torch.full((9, 3), 0.01)
    assert int(reference_selection(ones, ones, small, line, SelectionRule(min_count=9, min_after_outliers=8)).sum()) == 8
    assert reference_selection(ones, ones, small, line, SelectionRule(min_count=9, min_after_outliers=9)) is None
    # without the outlier removal all 9 are rendered; the final count check still applies (9 < 10)
    assert int(reference_selection(ones, ones, small, line,
                                   SelectionRule(min_count=9, outlier_removal=False, min_after_outliers=9)).sum()) == 9
    assert reference_selection(ones, ones, small, line, SelectionRule(min_count=9, outlier_removal=False)) is None
