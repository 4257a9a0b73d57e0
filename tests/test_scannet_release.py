"""Tests of oig_nerfstudio.scripts.scannet_release: a scene in the ScanNet release's layout (transforms_train.json,
transforms_test.json, color/, points3d.ply, the labels .ply) read by our dataparser with the release's split and
the official reader's intrinsics, and its per-point ground truth."""

import json

import numpy as np
import pytest
from PIL import Image

from oig_nerfstudio.cli_args import CommandError
from oig_nerfstudio.scripts.scannet_release import prepare_scannet_scene
from oig_nerfstudio.synthetic.scene import write_ply


def _release_scene(tmp_path, n_points=50):
    scene = tmp_path / "scene0000_00"
    (scene / "color").mkdir(parents=True)
    for i in range(3):
        Image.fromarray(np.full((24, 32, 3), 40 * i, dtype=np.uint8)).save(scene / "color" / f"{i}.jpg")
    poses = [np.eye(4) for _ in range(3)]
    for i, pose in enumerate(poses):
        pose[:3, 3] = [i, 0.5 * i, 1.0]
    frames = [{"file_path": f"color/{i}", "transform_matrix": poses[i].tolist()} for i in range(3)]
    frames[1]["fl_x"] = 30.0  # a frame's own focal length wins over the file's (the official reader's rule)
    top = {"w": 1296, "h": 968, "fl_x": 25.0, "fl_y": 99.0, "cx": 15.5, "cy": 11.5}
    (scene / "transforms_train.json").write_text(json.dumps({**top, "frames": frames[:2]}))
    (scene / "transforms_test.json").write_text(json.dumps({**top, "frames": frames[2:]}))
    rng = np.random.default_rng(0)
    write_ply(scene / "points3d.ply", rng.normal(size=(n_points, 3)).astype(np.float32),
              rng.integers(0, 255, (n_points, 3)).astype(np.uint8))
    from plyfile import PlyData, PlyElement

    labels = np.zeros(n_points, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("label", "u2")])
    labels["label"] = np.arange(n_points) % 5
    PlyData([PlyElement.describe(labels, "vertex")]).write(str(scene / "scene0000_00_vh_clean_2.labels.ply"))
    return scene


def test_release_scene_reads_with_its_split_intrinsics_and_labels(tmp_path):
    from oig_nerfstudio.data.dataparser import OIGDataParserConfig

    scene = _release_scene(tmp_path)
    data = prepare_scannet_scene(scene, tmp_path / "out")
    assert data == tmp_path / "out" / "data" / "scene0000_00" and (data / "color").is_symlink()
    parser = OIGDataParserConfig(data=data).setup()
    train, test = parser.get_dataparser_outputs("train"), parser.get_dataparser_outputs("val")
    assert [p.name for p in train.image_filenames] == ["0.jpg", "1.jpg"] and [p.name for p in test.image_filenames] == ["2.jpg"]
    cams = train.cameras
    assert cams.fx.squeeze(-1).tolist() == [25.0, 30.0] and cams.fy.squeeze(-1).tolist() == [25.0, 30.0]  # fl_x for both
    assert cams.width.squeeze(-1).tolist() == [32, 32] and cams.cx.squeeze(-1).tolist() == [15.5, 15.5]  # the image's size
    assert train.metadata["points3D_xyz"].shape == (50, 3)
    gt = np.load(tmp_path / "out" / "ground_truth" / "points3D_labels.npy")
    assert gt.tolist() == (np.arange(50) % 5).tolist()
    names = json.loads((tmp_path / "out" / "ground_truth" / "labels.json").read_text())
    assert names["1"] == "wall" and names["5"] == "chair"
    assert prepare_scannet_scene(scene, tmp_path / "out") == data  # a second call keeps the links


def test_release_scene_errors(tmp_path):
    scene = _release_scene(tmp_path)
    from oig_nerfstudio.synthetic.scene import write_ply as write

    write(scene / "points3d.ply", np.zeros((7, 3), np.float32), np.zeros((7, 3), np.uint8))
    with pytest.raises(CommandError, match="labels 50 points, the scene's points3d.ply holds 7"):
        prepare_scannet_scene(scene, tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CommandError, match="has no cameras"):
        prepare_scannet_scene(tmp_path / "empty", tmp_path / "out2")
