"""Tests of oig_nerfstudio.eval.scannet (and the confusion matrix of eval.metrics)."""

import json

import numpy as np
import pytest

from oig_nerfstudio.eval.metrics import confusion_matrix
from oig_nerfstudio.eval.scannet import (
    NYU40_LABELS,
    SCANNET10,
    SCANNET15,
    SCANNET19,
    ScanNetGT,
    evaluate_point_labels,
    ignore_low_opacity,
    is_nyu40_name,
    load_scannet_gt,
    map_labels_to_list,
    point_level_metrics,
    query_texts,
    scannet_summary,
)


def reference_point_metrics(pred, gt, num_classes, ignore_index=-1):
    """Slow, obviously-correct reference: the per-class loop of OpenGaussian's eval_scannet.py
    (``pred[gt == ignore] = ignore``, then masks per class), over present classes."""
    pred = pred.copy()
    pred[gt == ignore_index] = ignore_index
    ious, accs = [], []
    for c in range(num_classes):
        total = np.sum(gt == c)
        if total == 0:
            continue
        inter = np.sum((gt == c) & (pred == c))
        union = np.sum((gt == c) | (pred == c))
        ious.append(inter / union)
        accs.append(inter / total)
    return float(np.mean(ious)), float(np.mean(accs))


def test_class_lists_match_the_paper():
    assert SCANNET19 == (
        "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf",
        "picture", "counter", "desk", "curtain", "refrigerator", "shower curtain", "toilet", "sink",
        "bathtub",
    )  # fmt: skip
    assert len(SCANNET15) == 15 and len(SCANNET10) == 10
    # Both smaller lists are ordered subsets of the 19-class list.
    assert [c for c in SCANNET19 if c in SCANNET15] == list(SCANNET15)
    assert [c for c in SCANNET19 if c in SCANNET10] == list(SCANNET10)
    assert set(SCANNET19) - set(SCANNET15) == {"picture", "refrigerator", "shower curtain", "bathtub"}


def test_point_level_metrics_by_hand():
    # C = 3; class 2 never occurs in the ground truth; the last two points are ignored.
    gt = np.array([0, 0, 0, 1, 1, 1, -1, -1])
    pred = np.array([0, 0, 1, 1, 2, 0, 0, 2])
    # class 0: TP = 2 (points 0, 1), FN = 1 (point 2 -> 1), FP = 1 (point 5, gt 1 -> 0);
    #          the ignored point 6 predicted 0 is NOT a false positive.
    #          IoU = 2 / (2 + 1 + 1) = 0.5, Acc = 2 / 3.
    # class 1: TP = 1 (point 3), FN = 2 (points 4, 5), FP = 1 (point 2): IoU = 1 / 4, Acc = 1 / 3.
    # class 2: absent from the ground truth -> excluded from both means.
    # mIoU = (0.5 + 0.25) / 2 = 0.375; mAcc = (2/3 + 1/3) / 2 = 0.5; oAcc = 3 / 6 = 0.5.
    m = point_level_metrics(pred, gt, num_classes=3)
    assert m["miou"] == pytest.approx(0.375)
    assert m["macc"] == pytest.approx(0.5)
    assert m["oacc"] == pytest.approx(0.5)
    np.testing.assert_allclose(m["per_class_iou"][:2], [0.5, 0.25])
    np.testing.assert_allclose(m["per_class_acc"][:2], [2 / 3, 1 / 3])
    assert np.isnan(m["per_class_iou"][2]) and np.isnan(m["per_class_acc"][2])
    np.testing.assert_array_equal(m["present"], [True, True, False])
    assert m["num_points"] == 6
    np.testing.assert_array_equal(m["confusion"], [[2, 1, 0, 0], [1, 1, 1, 0], [0, 0, 0, 0]])
    assert (m["miou"], m["macc"]) == pytest.approx(reference_point_metrics(pred, gt, 3))


def test_no_prediction_is_a_miss_not_a_false_positive():
    # gt [0, 0], pred [0, none]: class 0 TP = 1, FN = 1, FP = 0 -> IoU 1/2, Acc 1/2.
    m = point_level_metrics(np.array([0, -1]), np.array([0, 0]), num_classes=2)
    assert (m["miou"], m["macc"]) == (0.5, 0.5)
    assert m["confusion"][0, 2] == 1


def test_point_level_metrics_match_reference_loop():
    rng = np.random.default_rng(0)
    for num_classes in (1, 4, 19):
        gt = rng.integers(-1, num_classes, size=3000)
        if num_classes > 2:
            gt[gt == num_classes - 1] = -1  # the last class is absent from the ground truth
        pred = np.where(rng.random(3000) < 0.6, gt, rng.integers(0, num_classes, size=3000))
        pred[gt == -1] = rng.integers(0, num_classes, size=int((gt == -1).sum()))
        m = point_level_metrics(pred, gt, num_classes)
        assert (m["miou"], m["macc"]) == pytest.approx(reference_point_metrics(pred, gt, num_classes))


def test_metrics_input_errors():
    with pytest.raises(ValueError, match="outside"):
        point_level_metrics(np.array([0]), np.array([5]), 3)
    with pytest.raises(ValueError, match="num_classes"):
        point_level_metrics(np.array([3]), np.array([0]), 3)
    with pytest.raises(ValueError, match="one length"):
        confusion_matrix(np.array([0, 1]), np.array([0]), 2)
    nothing = point_level_metrics(np.array([0]), np.array([-1]), 3)
    assert np.isnan(nothing["miou"]) and not nothing["present"].any()


def test_map_labels_to_list():
    names = np.array(["wall", "Shower Curtain", "showercurtain", "otherprop", "", "toilet"])
    np.testing.assert_array_equal(map_labels_to_list(names, SCANNET19), [0, 15, 15, -1, -1, 16])
    np.testing.assert_array_equal(map_labels_to_list(names, SCANNET10), [0, -1, -1, -1, -1, 9])
    ids = np.array([1, 28, 40, 0, -1, 33])  # NYU40: wall, showercurtain, otherprop, unlabelled, -, toilet
    np.testing.assert_array_equal(map_labels_to_list(ids, SCANNET19, NYU40_LABELS), [0, 15, -1, -1, -1, 16])
    with pytest.raises(ValueError, match="label_names"):
        map_labels_to_list(ids, SCANNET19)


def test_load_scannet_gt_forms(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    np.save(a / "points3D_labels.npy", np.array([1, 2, 0, 5], dtype=np.int32))
    (a / "labels.json").write_text(json.dumps({"1": "wall", "2": "floor", "5": "chair"}))
    gt = load_scannet_gt(a)
    assert gt.labels.dtype == np.int64 and gt.num_points == 4
    assert gt.names_per_point().tolist() == ["wall", "floor", "", "chair"]

    b = tmp_path / "b"
    b.mkdir()
    np.save(b / "points3D_labels.npy", np.array([0, 1, 1, -1], dtype=np.int64))
    (b / "labels.json").write_text(json.dumps(["wall", "sofa"]))  # list form: index = id
    assert load_scannet_gt(b / "points3D_labels.npy").names_per_point().tolist() == ["wall", "sofa", "sofa", ""]

    c = tmp_path / "c"  # synthetic scenes: instance ids + instances.json
    c.mkdir()
    np.save(c / "points3D_labels.npy", np.array([3, 3, 7, -1], dtype=np.int64))
    (c / "instances.json").write_text(json.dumps([{"id": 3, "name": "chair", "color": [1, 0, 0]},
                                                  {"id": 7, "name": "table"}]))
    assert load_scannet_gt(c).names_per_point().tolist() == ["chair", "chair", "table", ""]

    d = tmp_path / "d"
    d.mkdir()
    np.save(d / "points3D_labels.npy", np.array([1, 33]))
    with pytest.raises(FileNotFoundError, match="labels.json"):
        load_scannet_gt(d)
    assert load_scannet_gt(d, label_names=NYU40_LABELS).names_per_point().tolist() == ["wall", "toilet"]
    with pytest.raises(FileNotFoundError, match="points3D_labels.npy"):
        load_scannet_gt(tmp_path / "missing")
    with pytest.raises(ValueError, match="Gaussian i == initial point i.*openinsgaussian-scannet"):
        load_scannet_gt(a, num_gaussians=5)
    (d / "labels.json").write_text("{oops")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_scannet_gt(d)


def test_evaluate_point_labels_lists_and_prediction_forms():
    # 6 points. GT: wall, wall, picture, floor, otherprop (ignored everywhere), toilet.
    gt = ScanNetGT(labels=np.array([0, 0, 1, 2, 3, 4]), names={0: "wall", 1: "picture", 2: "floor",
                                                                3: "otherprop", 4: "toilet"})
    scores = np.zeros((6, 19))
    col = {c: i for i, c in enumerate(SCANNET19)}
    scores[0, col["wall"]] = 1.0
    scores[1, col["picture"]] = 1.0  # best overall: picture; second: wall
    scores[1, col["wall"]] = 0.5
    scores[2, col["picture"]] = 1.0
    scores[3, col["floor"]] = 1.0
    scores[4, col["floor"]] = 1.0  # ignored point: no false positive for floor
    scores[5, col["toilet"]] = 1.0
    r = evaluate_point_labels(scores, gt)
    # 19 classes: present wall, picture, floor, toilet (4 classes, 5 points).
    #   wall: TP 1 (point 0), FN 1 (point 1 -> picture), FP 0 -> IoU 1/2, Acc 1/2
    #   picture: TP 1 (point 2), FP 1 (point 1) -> IoU 1/2, Acc 1
    #   floor, toilet: perfect -> 1, 1.   mIoU = (0.5 + 0.5 + 1 + 1) / 4 = 0.75; mAcc = 3.5 / 4
    assert r["19"]["present"] == ["wall", "floor", "picture", "toilet"]
    assert r["19"]["miou"] == pytest.approx(0.75) and r["19"]["macc"] == pytest.approx(0.875)
    assert r["19"]["per_class_iou"]["wall"] == pytest.approx(0.5)
    # 15 classes: no picture -> point 2 ignored, point 1 re-argmaxed to wall: all perfect.
    assert r["15"]["present"] == ["wall", "floor", "toilet"]
    assert r["15"]["miou"] == 1.0 and r["15"]["macc"] == 1.0 and r["15"]["num_points"] == 4
    assert r["10"]["miou"] == 1.0

    # The callable form and a torch tensor give the same numbers.
    def by_list(class_list):
        return scores[:, [col[c] for c in class_list]]

    assert evaluate_point_labels(by_list, gt) == r
    torch = pytest.importorskip("torch")
    assert evaluate_point_labels(torch.from_numpy(scores), gt) == r

    # Hard names: for the 15-class list the 'picture' prediction is a miss, not a re-argmax.
    names = np.array(["wall", "picture", "picture", "floor", "floor", "toilet"])
    hard = evaluate_point_labels(names, gt.names_per_point())
    assert hard["19"] == r["19"]
    # 15: wall TP 1, FN 1 (no prediction), FP 0 -> IoU 1/2, Acc 1/2; floor, toilet 1 -> mIoU 2.5 / 3
    assert hard["15"]["miou"] == pytest.approx(2.5 / 3)
    ids = np.array([col[n] for n in names])
    assert evaluate_point_labels(ids, gt) == hard

    summary = scannet_summary(r)
    assert summary["scannet19_miou"] == pytest.approx(0.75) and summary["scannet10_macc"] == 1.0
    json.dumps(r)

    with pytest.raises(ValueError, match="Gaussian i == initial point i"):
        evaluate_point_labels(scores[:5], gt)
    with pytest.raises(ValueError, match="score_texts"):
        evaluate_point_labels(scores[:, :10], gt)


def test_tied_scores_first_text_or_no_prediction():
    """A Gaussian whose leaf bound no language scores -1 for every text: the reference's argmax
    labels it with the list's first text (a false positive there); tied="none" makes it a miss."""
    # 4 points. GT: wall, floor, floor, chair. Points 1 and 2 (floor) are unbound: all texts -1.
    gt = np.array(["wall", "floor", "floor", "chair"])
    texts = ("wall", "floor", "chair")
    scores = np.array([[0.9, 0.1, 0.2], [-1.0, -1.0, -1.0], [-1.0, -1.0, -1.0], [0.1, 0.2, 0.8]])
    lists = {"three": texts}
    first = evaluate_point_labels(scores, gt, lists, score_texts=texts)["three"]
    # first: wall TP 1, FP 2 -> IoU 1/3; floor IoU 0; chair 1.   mIoU = (1/3 + 0 + 1) / 3
    assert first["per_class_iou"] == pytest.approx({"wall": 1 / 3, "floor": 0.0, "chair": 1.0})
    assert first["miou"] == pytest.approx(4 / 9) and first["macc"] == pytest.approx(2 / 3)
    none = evaluate_point_labels(scores, gt, lists, score_texts=texts, tied="none")["three"]
    # none: the floor points are misses only: wall IoU 1, floor 0, chair 1.
    assert none["per_class_iou"] == pytest.approx({"wall": 1.0, "floor": 0.0, "chair": 1.0})
    assert none["miou"] == pytest.approx(2 / 3) and none["macc"] == pytest.approx(2 / 3)
    # The callable form follows the same rule; a tie that is not total is still an argmax.
    assert evaluate_point_labels(lambda cl: scores, gt, lists, tied="none")["three"] == none
    partial = scores.copy()
    partial[1] = [0.5, 0.5, 0.1]  # wall and floor tie, chair lower: argmax picks wall either way
    assert evaluate_point_labels(partial, gt, lists, score_texts=texts, tied="none")["three"]["per_class_iou"][
        "wall"
    ] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="tied must be"):
        evaluate_point_labels(scores, gt, lists, score_texts=texts, tied="skip")
    with pytest.raises(ValueError, match="tied must be"):
        evaluate_point_labels(gt, gt, lists, tied="skip")  # checked for every prediction form


def test_query_texts_are_the_reference_spellings():
    # the official eval_scannet.py queries NYU40's names (nyu40_dict), its table's keys
    assert query_texts(SCANNET19)[15] == "showercurtain"
    assert query_texts(SCANNET19) == [NYU40_LABELS[i] for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36)]
    assert query_texts(SCANNET19, "paper") == list(SCANNET19)
    assert query_texts(["Shower Curtain", "purple egg"]) == ["showercurtain", "purple egg"]
    assert is_nyu40_name("shower curtain") and not is_nyu40_name("purple egg")
    with pytest.raises(ValueError, match="spelling"):
        query_texts(SCANNET19, "nyu")


def test_low_opacity_points_are_ignored():
    # NYU40 ids: 1 wall, 5 chair, 6 sofa. Point 4 (a sofa predicted chair) has opacity 0.05.
    gt = ScanNetGT(labels=np.array([1, 1, 5, 5, 6]), names=dict(NYU40_LABELS))
    pred = np.array(["wall", "chair", "chair", "chair", "chair"])
    opacity = np.array([0.9, 0.1, 0.9, 0.9, 0.05])  # 0.1 is not below 0.1: point 1 stays
    lists = {"t": ("wall", "chair", "sofa")}
    kept = evaluate_point_labels(pred, gt, lists)["t"]
    # all points: wall TP 1, FN 1: 1/2; chair TP 2, FP 2 (points 1, 4): 2/4; sofa TP 0: 0
    assert kept["miou"] == pytest.approx((0.5 + 0.5 + 0.0) / 3) and kept["macc"] == pytest.approx((0.5 + 1 + 0) / 3)
    ignored, count = ignore_low_opacity(gt, opacity, 0.1)
    assert count == 1 and ignored.labels.tolist() == [1, 1, 5, 5, -1] and gt.labels[4] == 6
    r = evaluate_point_labels(pred, ignored, lists)["t"]
    # point 4 is neither a sofa miss nor a chair false positive; sofa is no longer present:
    # wall 1/2, chair 2/3; mIoU over the two present classes
    assert r["present"] == ["wall", "chair"]
    assert r["miou"] == pytest.approx((0.5 + 2 / 3) / 2) and r["macc"] == pytest.approx((0.5 + 1.0) / 2)
    assert ignore_low_opacity(gt, opacity, 0.0)[1] == 0
    with pytest.raises(ValueError, match="Gaussians"):
        ignore_low_opacity(gt, opacity[:4])
