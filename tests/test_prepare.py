"""``oig-prepare`` (oig_nerfstudio.scripts.prepare): argument checks, and SfM on real photographs.

The argument tests need neither pycolmap nor torch. The reconstruction tests run the real command
line on every other photograph of the fox capture (when ../shared is next to the checkout) at a
reduced resolution, and compare the recovered poses with the capture's known ones.
"""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oig_nerfstudio.scripts import prepare as prep
from oig_nerfstudio.scripts.prepare import PrepareCommand, PrepareError, validate

FOX = Path(__file__).resolve().parents[2] / "shared" / "scenes" / "fox"
FOX_SIZE = 640
"""Long side of the images SfM sees and writes in the fox tests."""
NOISE = ["zz_noise_0.jpg", "zz_noise_1.jpg"]
"""Photos of noise added to the fox photos; SfM must not place them."""


def _photo(path: Path, size=(40, 30)) -> None:
    from PIL import Image

    Image.new("RGB", size, (90, 120, 150)).save(path)


def _photos(folder: Path, n: int = 3, suffix: str = ".jpg") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        if suffix == ".HEIC":
            (folder / f"p{i:02d}{suffix}").write_bytes(b"")  # never opened: COLMAP cannot read the type
        else:
            _photo(folder / f"p{i:02d}{suffix}")
    return folder


def _cmd(photos, scene, **kw) -> PrepareCommand:
    return PrepareCommand(photos=Path(photos), scene=Path(scene), **kw)


# ---------------------------------------------------------------------------------------------
# argument and path checks (no pycolmap)


def test_valid_arguments_list_the_photos_sorted(tmp_path):
    photos = _photos(tmp_path / "ph", 4)
    (photos / "notes.txt").write_text("x")
    _photo(photos / "IMG_9.PNG")
    (photos / ".hidden.jpg").write_bytes(b"")  # hidden files (e.g. macOS ._ files) are skipped
    assert validate(_cmd(photos, tmp_path / "new" / "scene")) == ["IMG_9.PNG", "p00.jpg", "p01.jpg", "p02.jpg", "p03.jpg"]


def test_missing_photo_folder(tmp_path):
    with pytest.raises(PrepareError, match="does not exist"):
        validate(_cmd(tmp_path / "nowhere", tmp_path / "scene"))


def test_photo_path_that_is_a_file(tmp_path):
    f = tmp_path / "one.jpg"
    f.write_bytes(b"")
    with pytest.raises(PrepareError, match="not a folder"):
        validate(_cmd(f, tmp_path / "scene"))


def test_folder_without_photos(tmp_path):
    (tmp_path / "ph").mkdir()
    (tmp_path / "ph" / "readme.txt").write_text("x")
    with pytest.raises(PrepareError, match="no photos"):
        validate(_cmd(tmp_path / "ph", tmp_path / "scene"))


def test_unreadable_photo_types_are_named(tmp_path):
    photos = _photos(tmp_path / "ph", 5, ".HEIC")
    with pytest.raises(PrepareError, match="convert them to JPEG"):
        validate(_cmd(photos, tmp_path / "scene"))


def test_photos_in_a_sub_folder_are_pointed_at(tmp_path):
    _photos(tmp_path / "ph" / "day1", 5)
    with pytest.raises(PrepareError, match="sub-folder"):
        validate(_cmd(tmp_path / "ph", tmp_path / "scene"))


def test_too_few_photos(tmp_path):
    photos = _photos(tmp_path / "ph", 2)
    with pytest.raises(PrepareError, match="at least 3"):
        validate(_cmd(photos, tmp_path / "scene"))


def test_unreadable_photo_is_named(tmp_path):
    photos = _photos(tmp_path / "ph", 3)
    (photos / "p01.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(PrepareError, match="cannot read photo .*p01.jpg"):
        validate(_cmd(photos, tmp_path / "scene"))


def test_photos_of_different_sizes_need_one_camera_each(tmp_path):
    photos = _photos(tmp_path / "ph", 3)
    _photo(photos / "p01.jpg", size=(30, 40))  # a portrait among landscapes
    with pytest.raises(PrepareError, match=r"differ in size \(p00.jpg is 40x30, p01.jpg is 30x40\).*--no-single-camera"):
        validate(_cmd(photos, tmp_path / "scene"))
    assert len(validate(_cmd(photos, tmp_path / "scene", single_camera=False))) == 3


def test_non_empty_scene_needs_overwrite(tmp_path):
    photos = _photos(tmp_path / "ph")
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    with pytest.raises(PrepareError, match="--overwrite"):
        validate(_cmd(photos, scene))
    assert validate(_cmd(photos, scene, overwrite=True)) == ["p00.jpg", "p01.jpg", "p02.jpg"]
    assert validate(_cmd(photos, tmp_path / "empty_is_fine")) and not (tmp_path / "empty_is_fine").exists()


def test_scene_that_is_a_file(tmp_path):
    photos = _photos(tmp_path / "ph")
    (tmp_path / "scene").write_text("x")
    with pytest.raises(PrepareError, match="not a folder"):
        validate(_cmd(photos, tmp_path / "scene", overwrite=True))


def test_photos_inside_the_scene_images_folder_are_refused(tmp_path):
    photos = _photos(tmp_path / "scene" / "images")
    with pytest.raises(PrepareError, match="would replace them"):
        validate(_cmd(photos, tmp_path / "scene", overwrite=True))


def test_unwritable_scene_location(tmp_path, monkeypatch):
    photos = _photos(tmp_path / "ph")
    monkeypatch.setattr(prep.os, "access", lambda path, mode: Path(path) != tmp_path.resolve())
    with pytest.raises(PrepareError, match=re.escape(f"cannot write to {tmp_path.resolve()}")):
        validate(_cmd(photos, tmp_path / "a" / "b"))


@pytest.mark.parametrize("kw, match", [
    (dict(max_image_size=50), "--max-image-size 50 is too small"),
    (dict(sfm_max_image_size=10), "--sfm-max-image-size 10 is too small"),
    (dict(sequential_overlap=0), "--sequential-overlap"),
    (dict(max_num_features=20), "--max-num-features"),
    (dict(num_threads=0), "--num-threads"),
])
def test_bad_numbers(tmp_path, kw, match):
    photos = _photos(tmp_path / "ph")
    with pytest.raises(PrepareError, match=match):
        validate(_cmd(photos, tmp_path / "scene", **kw))
    validate(_cmd(photos, tmp_path / "scene", max_image_size=0, sfm_max_image_size=0))  # 0 = full size


def test_missing_pycolmap_gives_an_install_hint(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # makes `import pycolmap` raise ImportError
    with pytest.raises(PrepareError, match="pip install"):
        prep.prepare(_cmd(_photos(tmp_path / "ph"), tmp_path / "scene"))
    assert not (tmp_path / "scene").exists()


def test_command_line_error_is_fast_and_imports_neither_pycolmap_nor_torch(tmp_path):
    code = (
        "import sys\n"
        "from oig_nerfstudio.scripts import prepare\n"
        f"sys.argv = ['oig-prepare', {str(tmp_path / 'nowhere')!r}, {str(tmp_path / 'scene')!r}]\n"
        "try:\n"
        "    prepare.main()\n"
        "except SystemExit as e:\n"
        "    print('EXIT', e)\n"
        "print('LOADED', 'pycolmap' in sys.modules, 'torch' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "EXIT oig-prepare: photo folder" in proc.stdout and "does not exist" in proc.stdout
    assert "LOADED False False" in proc.stdout


# ---------------------------------------------------------------------------------------------
# real reconstructions (pycolmap)


def test_photos_without_common_structure_fail_clearly_and_keep_the_old_scene(tmp_path):
    pytest.importorskip("pycolmap", reason="pycolmap is not installed (pip install pycolmap)")
    from PIL import Image

    photos = tmp_path / "noise"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):  # independent noise: features, but no two photos see the same thing
        Image.fromarray(rng.integers(0, 256, (160, 200, 3), dtype=np.uint8)).save(photos / f"n{i}.png")
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "images" / "old.jpg").write_bytes(b"old")
    with pytest.raises(PrepareError, match=r"placed \d+ of 4 photos.*--matcher sequential.*--max-image-size"):
        prep.prepare(_cmd(photos, scene, overwrite=True, max_image_size=200))
    assert (scene / "images" / "old.jpg").read_bytes() == b"old"  # replaced only by a successful run
    assert sorted(p.name for p in scene.iterdir()) == ["images"]  # the work folder is gone
    with pytest.raises(PrepareError, match="placed"):
        prep.prepare(_cmd(photos, tmp_path / "new", max_image_size=200))
    assert not (tmp_path / "new").exists()  # a failed run leaves no empty scene folder


@pytest.fixture(scope="module")
def fox_scene(tmp_path_factory):
    """Every other fox photograph, plus two photos of noise, through `python -m oig_nerfstudio.scripts.prepare`."""
    if not (FOX / "transforms.json").exists():
        pytest.skip(f"the fox capture is not at {FOX} (../shared next to the checkout)")
    pytest.importorskip("pycolmap", reason="pycolmap is not installed (pip install pycolmap)")
    root = tmp_path_factory.mktemp("fox")
    photos = root / "photos"
    photos.mkdir()
    names = sorted(p.name for p in (FOX / "images").iterdir())[::2]
    for name in names:
        shutil.copy(FOX / "images" / name, photos / name)
    from PIL import Image

    rng = np.random.default_rng(0)
    for name in NOISE:  # the fox photos' size, nothing in common with them: they must be left out
        Image.fromarray(rng.integers(0, 256, (1920, 1080, 3), dtype=np.uint8)).save(photos / name, quality=90)
    scene = root / "scene"
    proc = subprocess.run([sys.executable, "-m", "oig_nerfstudio.scripts.prepare", str(photos), str(scene),
                           "--max-image-size", str(FOX_SIZE)], capture_output=True, text=True, timeout=900)
    print(proc.stdout[-3000:])
    assert proc.returncode == 0, f"oig-prepare failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return scene, names, proc.stdout


def _umeyama(src: np.ndarray, dst: np.ndarray):
    """Similarity (s, R, t), det R = +1, minimising the squared distances of s R src + t to dst."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    scale = np.trace(np.diag(sig) @ d) / (a ** 2).sum(1).mean()
    return scale, rot, md - scale * rot @ ms


def test_fox_photos_register_and_the_report_says_so(fox_scene):
    import pycolmap

    scene, names, stdout = fox_scene
    rec = pycolmap.Reconstruction(scene / "sparse" / "0")
    n = rec.num_reg_images()
    placed = {img.name for img in rec.images.values()}
    assert len(placed) == n and not placed & set(NOISE)
    assert len(placed & set(names)) >= 0.8 * len(names), f"only {n} of {len(names)} fox photos registered"
    assert f"registered images: {n} / {len(names) + len(NOISE)}" in stdout
    assert "not placed (left out of the scene):" in stdout and all(name in stdout for name in NOISE)
    assert f"3D points: {rec.num_points3D()}" in stdout and rec.num_points3D() > 1000
    assert "mean reprojection error" in stdout and f"ns-train openinsgaussian --data {scene}" in stdout
    written = sorted(p.name for p in (scene / "images").iterdir())
    assert written == sorted(img.name for img in rec.images.values())
    assert sorted(p.name for p in scene.iterdir()) == ["images", "sparse"]  # no work files left


def test_fox_cameras_are_pinhole_at_the_reduced_size(fox_scene):
    import pycolmap
    from PIL import Image

    scene, _, _ = fox_scene
    rec = pycolmap.Reconstruction(scene / "sparse" / "0")
    assert rec.num_cameras() == 1  # one shared camera by default
    for cam in rec.cameras.values():
        assert cam.model_name == "PINHOLE"
        assert max(cam.width, cam.height) <= FOX_SIZE
    img = next(iter(rec.images.values()))
    with Image.open(scene / "images" / img.name) as im:
        assert im.size == (img.camera.width, img.camera.height)


def test_fox_poses_agree_with_the_known_ones_up_to_a_similarity(fox_scene):
    import pycolmap

    scene, _, _ = fox_scene
    known = {Path(f["file_path"]).name: np.asarray(f["transform_matrix"], dtype=np.float64)
             for f in json.loads((FOX / "transforms.json").read_text())["frames"]}
    rec = pycolmap.Reconstruction(scene / "sparse" / "0")
    opengl_to_opencv = np.diag([1.0, -1.0, -1.0])  # camera axes: x right, y up, z back -> y down, z forward
    est_c, est_r, gt_c, gt_r = [], [], [], []
    for img in rec.images.values():
        cam_from_world = img.cam_from_world().matrix()  # OpenCV camera, world -> camera
        r, t = cam_from_world[:, :3], cam_from_world[:, 3]
        est_r.append(r.T)  # camera -> world rotation
        est_c.append(-r.T @ t)
        c2w = known[img.name]  # nerfstudio / OpenGL camera, camera -> world
        gt_r.append(c2w[:3, :3] @ opengl_to_opencv)
        gt_c.append(c2w[:3, 3])
    est_c, gt_c = np.array(est_c), np.array(gt_c)
    scale, rot, shift = _umeyama(est_c, gt_c)
    centre_err = np.linalg.norm(gt_c - (scale * est_c @ rot.T + shift), axis=1)
    spread = np.linalg.norm(gt_c - gt_c.mean(0), axis=1).mean()
    rot_err = np.array([np.degrees(np.arccos(np.clip((np.trace(g.T @ rot @ e) - 1) / 2, -1.0, 1.0)))
                        for g, e in zip(gt_r, est_r)])
    print(f"{len(est_c)} cameras: median rotation error {np.median(rot_err):.2f} deg (max {rot_err.max():.2f}), "
          f"median centre error {np.median(centre_err) / spread:.4f} of the camera spread")
    assert np.median(rot_err) < 5.0
    assert np.median(centre_err) < 0.05 * spread


def test_fox_scene_loads_in_the_dataparser_with_pinhole_cameras(fox_scene):
    import pycolmap
    import torch
    from nerfstudio.cameras.cameras import CameraType

    from oig_nerfstudio.data.dataparser import OIGDataParserConfig

    scene, _, _ = fox_scene
    rec = pycolmap.Reconstruction(scene / "sparse" / "0")
    outs = OIGDataParserConfig(data=scene, eval_mode="all").setup().get_dataparser_outputs("train")
    assert len(outs.image_filenames) == rec.num_reg_images()
    assert all(Path(p).parent == scene / "images" for p in outs.image_filenames)
    cams = outs.cameras
    assert torch.all(cams.camera_type == CameraType.PERSPECTIVE.value)
    assert cams.distortion_params is None or torch.all(cams.distortion_params == 0)
    assert int(cams.width.max()) <= FOX_SIZE and int(cams.height.max()) <= FOX_SIZE
    assert outs.metadata["points3D_xyz"].shape == (rec.num_points3D(), 3)
