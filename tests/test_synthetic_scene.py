"""Tests of the synthetic scene generator (oig_nerfstudio.synthetic.scene).

Every scene here is synthetic: analytic shapes on a checker floor, ray-cast, with stand-in
embeddings (one random vector per class plus noise), not CLIP features. The checks tie the written
files together: images, GT masks, cameras, seed points, LeRF-OVS polygons and LangSplat-layout
features must describe the same scene, and nerfstudio's own dataparsers must read the cameras.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from oig_nerfstudio.synthetic.render import build_scene, opengl_to_opencv, render_views
from oig_nerfstudio.synthetic.scene import (
    STAND_IN_NOTE,
    SyntheticSceneConfig,
    load_scene_config,
    make_synthetic_scene,
    rotmat_to_qvec,
    scene_cameras,
)

CORRUPT = 0.1


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny tensors: one thread (see conftest)


def _make(tmp: Path, **kw) -> Path:
    return make_synthetic_scene(SyntheticSceneConfig(output=tmp, progress=False, **kw))


@pytest.fixture(scope="module")
def ns_scene(tmp_path_factory) -> Path:
    """The tiny default synthetic scene (nerfstudio layout) with 10 % corrupted embeddings."""
    return _make(tmp_path_factory.mktemp("ns"), corrupt_fraction=CORRUPT)


@pytest.fixture(scope="module")
def colmap_scene(tmp_path_factory) -> Path:
    """A tiny synthetic scene in the COLMAP layout with jpg images and 6 objects."""
    return _make(tmp_path_factory.mktemp("colmap"), layout="colmap", image_format="jpg", num_objects=6, seed=3)


def _read_transforms(folder: Path):
    """Parse transforms.json ourselves: (names, c2w OpenGL [V, 4, 4], K [3, 3], W, H)."""
    meta = json.loads((folder / "transforms.json").read_text())
    K = np.array([[meta["fl_x"], 0, meta["cx"]], [0, meta["fl_y"], meta["cy"]], [0, 0, 1]])
    names = [Path(f["file_path"]).name for f in meta["frames"]]
    c2w = np.array([f["transform_matrix"] for f in meta["frames"]], dtype=np.float64)
    return names, c2w, K, meta["w"], meta["h"]


def _read_ply(path: Path):
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    return np.stack([v["x"], v["y"], v["z"]], 1), np.stack([v["red"], v["green"], v["blue"]], 1), v.dtype


def test_files_shapes_and_dtypes(ns_scene):
    """Every output file of the synthetic scene exists with the documented shape and dtype."""
    cfg = load_scene_config(ns_scene)
    V, H, W, K = cfg.num_views, cfg.height, cfg.width, cfg.num_objects
    names = [f"frame_{i:05d}.png" for i in range(V)]
    assert sorted(p.name for p in (ns_scene / "images").iterdir()) == names
    img = cv2.imread(str(ns_scene / "images" / names[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8

    meta = json.loads((ns_scene / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and meta["ply_file_path"] == "points3D.ply"
    assert (meta["w"], meta["h"]) == (W, H) and all(meta[k] == 0 for k in ("k1", "k2", "p1", "p2"))
    assert [f["file_path"] for f in meta["frames"]] == [f"images/{n}" for n in names]
    assert not (ns_scene / "sparse").exists()

    xyz, rgb, dtype = _read_ply(ns_scene / "points3D.ply")
    assert (ns_scene / "points3D.ply").read_bytes()[:80].find(b"binary_little_endian") > 0
    assert [dtype[k].kind for k in ("x", "red")] == ["f", "u"] and dtype["red"].itemsize == 1
    labels = np.load(ns_scene / "points3D_labels.npy")
    assert xyz.shape == (cfg.num_points, 3) and labels.shape == (cfg.num_points,) and labels.dtype == np.int32
    assert set(np.unique(labels)) == set(range(K + 1))  # floor and every object have points

    inst = json.loads((ns_scene / "instances.json").read_text())
    assert [i["id"] for i in inst] == list(range(K + 1)) and inst[0]["name"] == "floor"
    assert len({i["shape"] for i in inst[1:]}) == K and len({i["name"] for i in inst}) == K + 1
    assert all(len(i["color"]) == 3 for i in inst)

    gt = np.load(ns_scene / "gt_masks.npz")
    assert gt["masks"].shape == (V, H, W) and gt["masks"].dtype == np.uint8
    assert set(np.unique(gt["masks"])) <= set(range(K + 1)) | {255}
    assert list(gt["names"]) == names

    labelled = sorted(p.name for p in (ns_scene / "label").iterdir())
    assert labelled == [f"frame_{i:05d}.json" for i in range(0, V, cfg.label_every)]

    for stem in ("frame_00000", f"frame_{V - 1:05d}"):
        s = np.load(ns_scene / "language_features" / f"{stem}_s.npy")
        f = np.load(ns_scene / "language_features" / f"{stem}_f.npy")
        assert s.shape == (4, H, W) and s.dtype == np.int16
        assert f.ndim == 2 and f.shape[1] == cfg.embedding_dim and f.dtype == np.float32

    text = json.loads((ns_scene / "text_embeddings.json").read_text())
    assert list(text) == [i["name"] for i in inst]
    assert np.allclose(np.linalg.norm(np.array(list(text.values())), axis=1), 1, atol=1e-5)

    scene = json.loads((ns_scene / "scene.json").read_text())
    assert scene["synthetic"] is True and scene["note"] == STAND_IN_NOTE and "not CLIP" in scene["note"]
    assert scene["config"]["num_views"] == V


def test_objects_distinct_non_overlapping_and_visible(ns_scene):
    """Synthetic objects have distinct shapes, do not overlap and are visible in (nearly) every view."""
    for k in range(1, 9):
        scene = build_scene(k, seed=k)
        assert len({o.shape for o in scene.objects}) == k
        for i, a in enumerate(scene.objects):
            for b in scene.objects[:i]:
                assert math.dist(a.center, b.center) > a.footprint + b.footprint
    masks = np.load(ns_scene / "gt_masks.npz")["masks"]
    cfg = load_scene_config(ns_scene)
    area = np.stack([(masks == k).reshape(len(masks), -1).sum(1) for k in range(1, cfg.num_objects + 1)])
    assert ((area >= 20).mean(1) >= 0.9).all(), area


def test_object_scale_shrinks_objects_in_place(tmp_path):
    """object_scale 0.5: every object keeps its centre and yaw with half its dimensions, the masks shrink,
    and every object is still visible; scale 1 is the default scene."""
    from oig_nerfstudio.synthetic.scene import scale_objects

    base = build_scene(8, seed=2)
    small = scale_objects(base, 0.5)
    assert scale_objects(base, 1.0) is base
    for a, b in zip(base.objects, small.objects):
        assert a.center == b.center and a.yaw == b.yaw and a.name == b.name
        assert b.dims == pytest.approx(tuple(0.5 * x for x in a.dims))
    assert small.layout_radius < base.layout_radius
    big = np.load(_make(tmp_path / "big", num_objects=8, seed=2, num_views=4) / "gt_masks.npz")["masks"]
    out = _make(tmp_path / "small", num_objects=8, seed=2, num_views=4, object_scale=0.5)
    masks = np.load(out / "gt_masks.npz")["masks"]
    assert load_scene_config(out).object_scale == 0.5
    objects_big, objects_small = ((big > 0) & (big < 255)).sum(), ((masks > 0) & (masks < 255)).sum()
    assert objects_small < 0.6 * objects_big
    assert all(((masks == k).sum() > 0) for k in range(1, 9))
    with pytest.raises(ValueError, match="object_scale"):
        SyntheticSceneConfig(output=tmp_path / "x", object_scale=0.0)


def test_rerender_from_transforms_reproduces_masks(ns_scene):
    """Rendering the rebuilt synthetic scene from the cameras parsed out of transforms.json gives gt_masks."""
    cfg = load_scene_config(ns_scene)
    names, c2w_gl, K, W, H = _read_transforms(ns_scene)
    scene = build_scene(cfg.num_objects, cfg.seed)
    r = render_views(scene, opengl_to_opencv(torch.from_numpy(c2w_gl)).float(), torch.from_numpy(K).float(), W, H)
    masks = np.load(ns_scene / "gt_masks.npz")["masks"]
    rendered = torch.where(r.instance >= 0, r.instance, 255).numpy()
    assert (rendered == masks).mean() > 0.999
    img = cv2.cvtColor(cv2.imread(str(ns_scene / "images" / names[5])), cv2.COLOR_BGR2RGB)
    assert np.abs(img.astype(int) - (r.rgb[5].numpy() * 255).round()).max() <= 1


def test_points_project_onto_their_instance(ns_scene):
    """Seed points projected with the written cameras land on pixels of their own instance.

    The crucial consistency check between images, masks, cameras and points of the synthetic scene:
    for points not occluded in a view (depth test against a rendered depth map), >= 90 % fall on a
    pixel whose GT mask id is the point's label (the rest within one pixel of it: silhouette edges),
    and their colour matches the image there.
    """
    cfg = load_scene_config(ns_scene)
    names, c2w_gl, K, W, H = _read_transforms(ns_scene)
    xyz, rgb, _ = _read_ply(ns_scene / "points3D.ply")
    labels = np.load(ns_scene / "points3D_labels.npy")
    masks = np.load(ns_scene / "gt_masks.npz")["masks"]
    scene = build_scene(cfg.num_objects, cfg.seed)
    c2w_cv = c2w_gl.copy()
    c2w_cv[:, :3, 1:3] *= -1  # OpenGL (y up, looking along -z) -> OpenCV (y down, +z)
    depth = render_views(scene, torch.from_numpy(c2w_cv).float(), torch.from_numpy(K).float(), W, H).depth.numpy()

    agree = total = near = 0
    colour_err = []
    kernel = np.ones((3, 3), np.uint8)
    for v in range(len(names)):
        # near[k]: pixels within one pixel of instance k's mask
        grown = np.stack([cv2.dilate((masks[v] == k).astype(np.uint8), kernel) for k in range(cfg.num_objects + 1)])
        w2c = np.linalg.inv(c2w_cv[v])
        cam = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
        y = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
        ok = (cam[:, 2] > 0) & (u >= 0) & (u < W) & (y >= 0) & (y < H)
        col, row = np.floor(u[ok]).astype(int), np.floor(y[ok]).astype(int)
        visible = cam[ok, 2] <= depth[v, row, col] * 1.05  # not occluded
        match = masks[v, row, col][visible] == labels[ok][visible]
        agree += int(match.sum())
        total += int(visible.sum())
        miss = ~match
        near += int(grown[labels[ok][visible][miss], row[visible][miss], col[visible][miss]].sum())
        img = cv2.cvtColor(cv2.imread(str(ns_scene / "images" / names[v])), cv2.COLOR_BGR2RGB)
        pix = img[row[visible][match], col[visible][match]].astype(int)
        colour_err.append(np.abs(pix - rgb[ok][visible][match].astype(int)).max(1))
    assert total > 10 * len(xyz)  # points are seen in many views
    assert agree / total >= 0.9, agree / total
    assert near >= 0.98 * (total - agree)  # misses are silhouette-edge pixels, not offsets
    assert np.median(np.concatenate(colour_err)) <= 12


def _fill_category(label: dict) -> dict:
    h, w = label["info"]["height"], label["info"]["width"]
    out = {}
    for obj in label["objects"]:
        m = out.setdefault(obj["category"], np.zeros((h, w), np.uint8))
        cv2.fillPoly(m, [np.asarray(obj["segmentation"], np.int32)], 1)
    return out


def test_lerf_polygons_match_gt_masks(ns_scene):
    """LeRF-OVS polygons of the synthetic scene, rasterised back, agree with the GT masks (IoU > 0.8)."""
    gt = np.load(ns_scene / "gt_masks.npz")
    names = list(gt["names"])
    inst = json.loads((ns_scene / "instances.json").read_text())
    ids = {i["name"]: i["id"] for i in inst}
    checked = 0
    for path in sorted((ns_scene / "label").glob("*.json")):
        label = json.loads(path.read_text())
        v = names.index(label["info"]["name"])
        mask = gt["masks"][v]
        assert (label["info"]["height"], label["info"]["width"]) == mask.shape
        assert "floor" not in {o["category"] for o in label["objects"]}
        for o in label["objects"]:
            x1, y1, x2, y2 = o["bbox"]
            pts = np.asarray(o["segmentation"])
            assert (x1, y1, x2, y2) == (*pts.min(0), *pts.max(0))
        filled = _fill_category(label)
        for k in range(1, len(inst)):
            if (mask == k).sum() >= 30:  # every clearly visible object is labelled
                assert inst[k]["name"] in filled
        for cat, m in filled.items():
            g = mask == ids[cat]
            iou = (g & (m > 0)).sum() / (g | (m > 0)).sum()
            assert iou > 0.8, (path.name, cat, iou)
            checked += 1
    assert checked >= 3 * len(list((ns_scene / "label").glob("*.json")))


def test_langsplat_features(ns_scene):
    """LangSplat-layout stand-in features of the synthetic scene index valid rows and carry the class.

    Levels are offset as LangSplat does (ids of a level are contiguous after the previous level's);
    default = m = l = the instance masks, s = upper/lower sub-parts inside them; every l-level mask's
    feature is nearest to its class vector, except the rows listed as corrupted, which are nearest
    to the wrong class they were given.
    """
    gt = np.load(ns_scene / "gt_masks.npz")
    text = json.loads((ns_scene / "text_embeddings.json").read_text())
    classes, vecs = list(text), np.array(list(text.values()), np.float32)
    corrupted = json.loads((ns_scene / "language_features" / "corrupted.json").read_text())
    bad = {(c["frame"], c["row"]): classes.index(c["assigned_class"]) for c in corrupted["corrupted"]}
    assert len(bad) == round(CORRUPT * corrupted["num_rows"]) > 0
    rows_total, l_checked, s_parts = 0, 0, 0
    for v, name in enumerate(gt["names"]):
        stem = Path(str(name)).stem
        s = np.load(ns_scene / "language_features" / f"{stem}_s.npy").astype(np.int64)
        f = np.load(ns_scene / "language_features" / f"{stem}_f.npy")
        rows_total += len(f)
        assert np.allclose(np.linalg.norm(f, axis=1), 1, atol=1e-5)
        mask = gt["masks"][v].astype(np.int64)
        offset = 0
        for level in range(4):
            ids = np.unique(s[level][s[level] >= 0])
            assert np.array_equal(ids, np.arange(offset, offset + len(ids)))  # contiguous, offset
            offset += len(ids)
        assert offset == len(f) and s.min() >= -1
        for level in (0, 2, 3):  # same partition as the GT instance masks
            assert np.array_equal(s[level] >= 0, mask != 255)
            for r in np.unique(s[level][s[level] >= 0]):
                assert len(np.unique(mask[s[level] == r])) == 1
        parts_per_instance = {}
        for r in np.unique(s[1][s[1] >= 0]):
            owner = np.unique(mask[s[1] == r])
            assert len(owner) == 1  # a sub-part lies inside one instance
            parts_per_instance[int(owner[0])] = parts_per_instance.get(int(owner[0]), 0) + 1
        s_parts += sum(n == 2 for n in parts_per_instance.values())
        for r in np.unique(s[3][s[3] >= 0]):
            true = int(np.unique(mask[s[3] == r])[0])
            nearest = int(np.argmax(vecs @ f[r]))
            assert nearest == bad.get((stem, int(r)), true), (stem, r)
            l_checked += 1
    assert rows_total == corrupted["num_rows"] and l_checked >= len(gt["names"]) * 3
    assert s_parts >= len(gt["names"])  # objects really split into two sub-parts


def test_colmap_layout_loads_in_nerfstudio(colmap_scene):
    """nerfstudio 1.1.5's ColmapDataParser reads the synthetic COLMAP layout with consistent poses."""
    from nerfstudio.data.dataparsers.colmap_dataparser import ColmapDataParserConfig

    cfg = load_scene_config(colmap_scene)
    assert not (colmap_scene / "transforms.json").exists()
    # plain float literals (numpy 2 writes repr(np.float64) as "np.float64(...)", which COLMAP readers reject)
    line = [l for l in (colmap_scene / "sparse/0/cameras.txt").read_text().splitlines() if not l.startswith("#")][0]
    assert all(re.fullmatch(r"-?\d+(\.\d+)?(e[-+]?\d+)?", tok) for tok in line.split()[4:]), line
    parser = ColmapDataParserConfig(
        data=colmap_scene, colmap_path=Path("sparse/0"), downscale_factor=1, eval_mode="all", load_3D_points=True
    ).setup()
    out = parser.get_dataparser_outputs(split="train")
    assert len(out.image_filenames) == cfg.num_views
    assert out.image_filenames[0] == colmap_scene / "images" / "frame_00000.jpg"
    cams = out.cameras
    assert int(cams.width[0]) == cfg.width and int(cams.height[0]) == cfg.height
    assert float(cams.cx[0]) == pytest.approx(cfg.width / 2) and float(cams.cy[0]) == pytest.approx(cfg.height / 2)
    assert float(cams.fx[0]) == pytest.approx(float(cams.fy[0])) and 0.5 * cfg.width < float(cams.fx[0]) < 3 * cfg.width

    # The parser's poses are our OpenGL camera-to-world up to its own world transform and scale.
    _, c2w_gl, _ = scene_cameras(cfg)
    T, scale = out.dataparser_transform.double(), out.dataparser_scale
    ours = T[:3, :3] @ c2w_gl[:, :3, :]
    ours[:, :, 3] = (ours[:, :, 3] + T[:3, 3]) * scale
    assert torch.allclose(cams.camera_to_worlds.double(), ours, atol=1e-4)
    xyz, rgb, _ = _read_ply(colmap_scene / "points3D.ply")
    pts = (torch.from_numpy(xyz).double() @ T[:3, :3].T + T[:3, 3]) * scale
    assert torch.allclose(out.metadata["points3D_xyz"].double(), pts, atol=1e-4)
    assert torch.equal(out.metadata["points3D_rgb"], torch.from_numpy(rgb))


def test_nerfstudio_layout_loads_in_nerfstudio(ns_scene):
    """nerfstudio's NerfstudioDataParser reads the synthetic transforms.json (3-D points off: no open3d)."""
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    cfg = load_scene_config(ns_scene)
    parser = NerfstudioDataParserConfig(data=ns_scene, eval_mode="all", load_3D_points=False).setup()
    out = parser.get_dataparser_outputs("train")
    assert len(out.image_filenames) == cfg.num_views
    names, c2w_gl, K, W, H = _read_transforms(ns_scene)
    assert float(out.cameras.fx[0]) == pytest.approx(K[0, 0]) and int(out.cameras.width[0]) == W
    T, scale = out.dataparser_transform.double(), out.dataparser_scale
    ours = T[:3, :3] @ torch.from_numpy(c2w_gl[:, :3, :])
    ours[:, :, 3] = (ours[:, :, 3] + T[:3, 3]) * scale
    assert torch.allclose(out.cameras.camera_to_worlds.double(), ours, atol=1e-4)


def test_quaternion_matches_nerfstudio_convention():
    """rotmat_to_qvec inverts nerfstudio's (COLMAP's) qvec2rotmat, with qw >= 0."""
    from nerfstudio.data.utils.colmap_parsing_utils import qvec2rotmat

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        R = qvec2rotmat(q)
        got = rotmat_to_qvec(R)
        assert got[0] >= 0 and np.allclose(qvec2rotmat(got), R, atol=1e-10)


def test_deterministic_for_a_seed(tmp_path):
    """Two synthetic scenes made with the same seed are byte-identical; another seed differs."""
    a = _make(tmp_path / "a", corrupt_fraction=0.2, num_views=6)
    b = _make(tmp_path / "b", corrupt_fraction=0.2, num_views=6)
    c = _make(tmp_path / "c", corrupt_fraction=0.2, num_views=6, seed=1)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "scene.json")
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file() and p.name != "scene.json")
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / "images/frame_00000.png").read_bytes() != (c / "images/frame_00000.png").read_bytes()


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"num_objects": 9}, "num_objects"),
        ({"num_objects": 0}, "num_objects"),
        ({"width": 0}, "width"),
        ({"num_views": -1}, "num_views"),
        ({"num_points": 0}, "num_points"),
        ({"corrupt_fraction": 1.5}, "corrupt_fraction"),
        ({"embedding_noise": -0.1}, "embedding_noise"),
        ({"embedding_dim": 1}, "embedding_dim"),
        ({"label_every": 0}, "label_every"),
        ({"device": "tpu"}, "device"),
    ],
)
def test_bad_parameters_raise(tmp_path, kw, needle):
    """Impossible synthetic scene parameters raise a ValueError naming the parameter."""
    with pytest.raises(ValueError, match=needle):
        SyntheticSceneConfig(output=tmp_path, **kw)


def test_non_empty_output_needs_overwrite(tmp_path):
    """A synthetic scene is not written over a non-empty folder unless overwrite is set."""
    (tmp_path / "keep.txt").write_text("user file")
    with pytest.raises(FileExistsError, match="overwrite"):
        _make(tmp_path, num_views=2)
    _make(tmp_path, num_views=2, overwrite=True)
    _make(tmp_path, num_views=3, overwrite=True)  # stale files of the previous run are replaced
    assert (tmp_path / "keep.txt").exists() and len(list((tmp_path / "images").iterdir())) == 3


def test_cli_main(tmp_path, monkeypatch, capsys):
    """The oig-synthetic CLI writes a synthetic scene and prints a summary."""
    from oig_nerfstudio.scripts import synthetic as scene

    out = tmp_path / "cli"
    argv = ["oig-synthetic", "--output", str(out), "--num-views", "3", "--num-objects", "2", "--no-progress"]
    monkeypatch.setattr(sys, "argv", argv)
    scene.main()
    assert len(list((out / "images").iterdir())) == 3
    assert "not CLIP" in capsys.readouterr().out



def test_cli_refuses_an_unwritable_or_non_empty_output_before_generating(tmp_path, monkeypatch):
    from oig_nerfstudio.scripts import synthetic as scene

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("x")
    for out, needle in ((a_file / "scene", f"{a_file} is a file, not a folder"), (a_file, "is a file: give a folder"),
                        (tmp_path / "full", "not empty: pass --overwrite")):
        monkeypatch.setattr(sys, "argv", ["oig-synthetic", "--output", str(out), "--num-views", "2"])
        with pytest.raises(SystemExit) as err:
            scene.main()
        assert needle in str(err.value.code)
    assert not (tmp_path / "full" / "images").exists()


@pytest.fixture(scope="module")
def walls_scene(tmp_path_factory) -> Path:
    """A tiny synthetic scene with walls (COLMAP layout, 10 % corrupted embeddings)."""
    return _make(tmp_path_factory.mktemp("walls"), walls=True, layout="colmap", corrupt_fraction=CORRUPT,
                 num_views=8, width=64, height=48, num_points=2000)


def test_walls_are_one_instance_in_every_output(walls_scene):
    """With --walls the wall is instance K+1 "wall" consistently: instance maps (re-rendered from the
    config), instances.json, text_embeddings.json, seed points on the wall planes and their labels, the
    LangSplat levels (whole at level s, like the floor), corrupted rows and no LeRF-OVS polygon."""
    from oig_nerfstudio.synthetic.ground_truth import gaussian_labels

    cfg = load_scene_config(walls_scene)
    K, wall = cfg.num_objects, cfg.num_objects + 1
    assert cfg.walls
    inst = json.loads((walls_scene / "instances.json").read_text())
    assert [i["id"] for i in inst] == list(range(K + 2)) and inst[0]["name"] == "floor"
    assert inst[wall]["name"] == "wall" and inst[wall]["shape"] == "walls"
    half, height = inst[wall]["dims"]
    assert height > max(i["dims"][-1] for i in inst[1:wall])  # above every object
    text = json.loads((walls_scene / "text_embeddings.json").read_text())
    assert list(text) == [i["name"] for i in inst] and "wall" in text

    masks = np.load(walls_scene / "gt_masks.npz")["masks"]
    scene, c2w_gl, K_ = scene_cameras(cfg)
    assert scene.has_walls and scene.wall_id == wall and scene.names[wall] == "wall"
    r = render_views(scene, opengl_to_opencv(c2w_gl).float(), K_.float(), cfg.width, cfg.height)
    assert np.array_equal(torch.where(r.instance >= 0, r.instance, 255).numpy(), masks)
    assert ((masks == wall).reshape(len(masks), -1).mean(1) > 0.05).all()  # the wall is in every view
    assert set(np.unique(masks)) <= set(range(K + 2)) | {255}

    xyz, _, _ = _read_ply(walls_scene / "points3D.ply")
    labels = np.load(walls_scene / "points3D_labels.npy")
    assert set(np.unique(labels)) == set(range(K + 2))
    on_wall = xyz[labels == wall]
    assert np.allclose(np.abs(on_wall[:, :2]).max(1), half, atol=1e-4)
    assert (on_wall[:, 2] >= -1e-4).all() and (on_wall[:, 2] <= height + 1e-4).all()
    assert (np.abs(xyz[labels != wall][:, :2]).max(1) < half - 1e-4).mean() > 0.99
    means = torch.from_numpy(on_wall[:50] + 1e-3).float()  # Gaussians at the wall take the wall's id
    assert (gaussian_labels(means, walls_scene, torch.eye(4)[:3], 1.0) == wall).all()

    classes, vecs = list(text), np.array(list(text.values()), np.float32)
    corrupted = json.loads((walls_scene / "language_features" / "corrupted.json").read_text())
    assert len(corrupted["corrupted"]) == round(CORRUPT * corrupted["num_rows"])
    assert any(c["true_class"] == "wall" for c in corrupted["corrupted"])
    assert any(c["assigned_class"] == "wall" for c in corrupted["corrupted"])
    bad = {(c["frame"], c["row"]): classes.index(c["assigned_class"]) for c in corrupted["corrupted"]}
    names = [f"frame_{i:05d}" for i in range(cfg.num_views)]
    for v, stem in enumerate(names):
        s = np.load(walls_scene / "language_features" / f"{stem}_s.npy").astype(np.int64)
        f = np.load(walls_scene / "language_features" / f"{stem}_f.npy")
        for level in range(4):  # every level, s included, has the whole wall as one mask
            rows = np.unique(s[level][masks[v] == wall])
            assert len(rows) == 1 and rows[0] >= 0
            assert np.array_equal(s[level] == rows[0], masks[v] == wall)
            assert int(np.argmax(vecs @ f[rows[0]])) == bad.get((stem, int(rows[0])), wall)
    for path in (walls_scene / "label").glob("*.json"):
        cats = {o["category"] for o in json.loads(path.read_text())["objects"]}
        assert cats and not cats & {"floor", "wall"}


def test_walls_do_not_hide_anything(walls_scene):
    """The walls are behind everything: the cameras are those of the scene without walls, every object and
    floor pixel is unchanged, the wall only replaces background, and it fills a fair share of each view."""
    cfg = load_scene_config(walls_scene)
    bare = dataclasses.replace(cfg, walls=False)
    scene, c2w_gl, K = scene_cameras(bare)
    assert not scene.has_walls and torch.equal(c2w_gl, scene_cameras(cfg)[1])
    half = scene_cameras(cfg)[0].floor_half_size
    assert (c2w_gl[:, :2, 3].abs().amax(1) > half).any()  # some cameras stand outside the walls
    r = render_views(scene, opengl_to_opencv(c2w_gl).float(), K.float(), cfg.width, cfg.height).instance.numpy()
    masks = np.load(walls_scene / "gt_masks.npz")["masks"].astype(np.int64)
    wall = cfg.num_objects + 1
    for k in range(cfg.num_objects + 1):  # floor and objects: the same pixels
        assert np.array_equal(masks == k, r == k), k
        assert (masks == k).sum() > 0
    assert (r[masks == wall] == -1).all()
    assert (masks == wall).mean() > 0.15


def test_object_names_leave_out_the_floor_and_the_walls(walls_scene):
    from oig_nerfstudio.synthetic.ground_truth import instance_names, object_names

    everything, objects = instance_names(walls_scene), object_names(walls_scene)
    assert set(everything) - set(objects) == {0, max(everything)}  # the floor (0) and the walls (K + 1)
    assert "floor" not in objects.values() and "wall" not in objects.values() and len(objects) == 4
