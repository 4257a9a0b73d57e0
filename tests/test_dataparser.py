"""Scene reading (oig_nerfstudio.data.dataparser): layouts, the open3d-free point cloud, bad input.

Scenes here are SYNTHETIC (oig-synthetic) unless stated; the fox capture is used when ../shared is
next to the checkout.
"""

import shutil
from pathlib import Path

import pytest
import torch

from oig_nerfstudio.data.dataparser import OIGDataParserConfig, SceneDataError, read_ply_points

FOX = Path(__file__).resolve().parents[2] / "shared" / "scenes" / "fox"


def _outputs(data, **kw):
    return OIGDataParserConfig(data=Path(data), **kw).setup().get_dataparser_outputs("train")


@pytest.fixture(scope="module")
def colmap_scene(tmp_path_factory):
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    return make_synthetic_scene(SyntheticSceneConfig(output=tmp_path_factory.mktemp("c") / "s", layout="colmap",
                                                     image_format="jpg", progress=False))


def test_nerfstudio_layout_reads_seed_points_in_file_order(tiny_scene):
    outs = _outputs(tiny_scene)
    xyz, rgb = read_ply_points(tiny_scene / "points3D.ply")
    pts = outs.metadata["points3D_xyz"]
    assert pts.shape == (xyz.shape[0], 3)
    T, s = outs.dataparser_transform, outs.dataparser_scale
    expected = (torch.cat([torch.from_numpy(xyz), torch.ones(len(xyz), 1)], 1) @ T.T) * s
    torch.testing.assert_close(pts, expected)  # same points, same order (Gaussian i = point i)
    assert torch.equal(outs.metadata["points3D_rgb"], torch.from_numpy(rgb))


def test_colmap_layout_is_detected(colmap_scene, tiny_scene):
    outs = _outputs(colmap_scene, eval_mode="all")
    assert len(outs.image_filenames) == 24
    assert outs.metadata["points3D_xyz"].shape[0] > 1000


def test_missing_data_folder_is_a_clear_error(tmp_path):
    with pytest.raises(SceneDataError, match="does not exist"):
        _outputs(tmp_path / "nowhere")


def test_folder_without_a_layout_is_a_clear_error(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(SceneDataError, match="neither a transforms.json"):
        _outputs(tmp_path)


def test_missing_images_are_listed(tiny_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    (scene / "images" / "frame_00003.png").unlink()
    (scene / "images" / "frame_00007.png").unlink()
    with pytest.raises(SceneDataError, match=r"2 image\(s\).*frame_00003.png"):
        _outputs(scene)


def test_corrupt_transforms_json(tiny_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    (scene / "transforms.json").write_text("{ not json")
    with pytest.raises(SceneDataError, match="could not be read as JSON"):
        _outputs(scene)


def test_corrupt_point_cloud(tiny_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    (scene / "points3D.ply").write_bytes(b"ply\nformat garbage\n")
    with pytest.raises(SceneDataError, match="could not be read"):
        _outputs(scene)


def test_unknown_backend_is_a_clear_error():
    from oig_nerfstudio.model.rendering import resolve_backend

    with pytest.raises(ValueError, match="unknown rasterizer backend 'cuda-fast'"):
        resolve_backend("cuda-fast", torch.device("cpu"))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs a CUDA device"):
            resolve_backend("gsplat", torch.device("cpu"))
    assert resolve_backend("auto", torch.device("cpu")) == "torch"


@pytest.mark.slow
def test_unknown_backend_on_the_command_line_is_rejected(tiny_scene, tmp_path, cli):
    proc = cli(["ns-train", "openinsgaussian", "--data", str(tiny_scene), "--output-dir", str(tmp_path),
                    "--pipeline.model.rasterizer-backend", "cuda-fast"], check=False, timeout=300)
    assert proc.returncode != 0
    assert "cuda-fast" in proc.stderr + proc.stdout


@pytest.mark.skipif(not FOX.exists(), reason="the fox capture (../shared/scenes/fox) is not beside this checkout")
def test_instant_ngp_layout_of_the_fox_capture():
    """Real photographs: instant-ngp transforms.json (no camera_model), OPENCV distortion, 1080x1920."""
    outs = _outputs(FOX)
    cams = outs.cameras
    assert int(cams.width[0]) == 1080 and int(cams.height[0]) == 1920
    assert float(cams.distortion_params.abs().sum()) > 0
    assert "points3D_xyz" not in outs.metadata  # no seed point cloud: random initialisation


def test_a_folder_of_photos_points_to_oig_prepare(tmp_path):
    """Photos without poses: the error says how to make a scene from them."""
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (8, 8)).save(photos / "a.jpg")
    with pytest.raises(SceneDataError, match="oig-prepare"):
        OIGDataParserConfig(data=photos).setup().get_dataparser_outputs("train")


def test_an_image_of_another_size_than_its_camera_is_named(tiny_scene, tmp_path):
    import json

    from PIL import Image

    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("oig_cache"))
    small = scene / "images" / "frame_00002.png"
    with Image.open(small) as im:
        w, h = im.size
        im.resize((w // 2, h // 2)).save(small)
    with pytest.raises(SceneDataError, match=rf"frame_00002.png is {w // 2}x{h // 2} but its camera says {w}x{h}") as err:
        _outputs(scene)
    assert "resize the images" in str(err.value) and "in each frame" in str(err.value)
    # the advice works: intrinsics per frame, the resized one's scaled
    meta = json.loads((scene / "transforms.json").read_text())
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    shared = {k: meta.pop(k) for k in keys}
    for frame in meta["frames"]:
        scale = 0.5 if frame["file_path"].endswith("frame_00002.png") else 1.0
        frame.update({k: v * scale if k in ("fl_x", "fl_y", "cx", "cy") else int(v * scale) for k, v in shared.items()})
    (scene / "transforms.json").write_text(json.dumps(meta))
    out = _outputs(scene)
    sizes = {p.name: (int(c.width), int(c.height)) for p, c in zip(out.image_filenames, out.cameras)}
    assert sizes["frame_00002.png"] == (w // 2, h // 2) and sizes["frame_00000.png"] == (w, h)
