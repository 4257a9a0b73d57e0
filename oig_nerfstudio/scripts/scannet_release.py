"""A ScanNet scene of the OpenGaussian / OpenInsGaussian release, made readable by ``ns-train`` and ``ns-eval``.

The release's scene folder (its ``scripts/scannet2blender.py`` writes the camera files)::

    scene0000_00/color/0.jpg ...                 the images
    scene0000_00/language_features/0_s.npy ...   LangSplat's masks and features
    scene0000_00/points3d.ply                    the initial points (Gaussian i = point i: frozen, not densified)
    scene0000_00/transforms_train.json           {w, h, fl_x, fl_y, cx, cy, frames[{file_path (no extension),
    scene0000_00/transforms_test.json             transform_matrix (camera to world, OpenGL axes), fl_x ...}]}
    scene0000_00/scene0000_00_vh_clean_2.labels.ply   the per-point NYU40 ground truth (property "label")

:func:`prepare_scannet_scene` leaves a scene that already has a ``transforms.json`` or a COLMAP model as it
is. For the release's, it writes ``<out>/<scene>/transforms.json`` (nerfstudio's layout; the release's
train / test split kept as ``train_filenames`` / ``val_filenames`` / ``test_filenames``) beside links to the
scene's image folder, ``language_features/`` and ``points3d.ply``, with the intrinsics as the official reader
(``scene/dataset_readers.py`` ``readCamerasFromTransforms``) takes them: the frame's ``fl_x`` (else the
file's) for both axes, the file's ``cx`` / ``cy`` (else the image centre), the image's own size. The
ground truth becomes ``<out>/ground_truth/points3D_labels.npy`` with NYU40's names in ``labels.json``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from oig_nerfstudio.cli_args import CommandError

RELEASE_FILES = ("transforms_train.json", "transforms_test.json")
"""The release's camera files: the train split and the test split."""


def _image(scene: Path, file_path: str) -> Path:
    base = scene / file_path
    for candidate in (base, base.with_name(base.name + ".jpg"), base.with_name(base.name + ".png")):
        if candidate.is_file():
            return candidate
    raise CommandError(f"{scene}: no image for frame {file_path!r} ({file_path}.jpg or .png)")


def _frames(scene: Path, name: str) -> List[Dict]:
    from PIL import Image

    meta = json.loads((scene / name).read_text())
    out = []
    for frame in meta.get("frames", []):
        image = _image(scene, frame["file_path"])
        with Image.open(image) as im:
            width, height = im.size
        focal = frame.get("fl_x", meta.get("fl_x"))
        if focal is None and "K" in frame:
            focal = frame["K"][0][0]
        if focal is None and "camera_angle_x" in meta:
            focal = 0.5 * width / math.tan(0.5 * float(meta["camera_angle_x"]))
        if focal is None:
            raise CommandError(f"{scene / name}: frame {frame['file_path']!r} has no focal length (fl_x)")
        if "K" in frame:
            cx, cy = frame["K"][0][2], frame["K"][1][2]
        elif "cx" in meta:
            cx, cy = meta["cx"], meta["cy"]
        else:
            cx, cy = width / 2, height / 2
        out.append({"file_path": image.relative_to(scene).as_posix(), "transform_matrix": frame["transform_matrix"],
                    "fl_x": float(focal), "fl_y": float(focal), "cx": float(cx), "cy": float(cy),
                    "w": int(width), "h": int(height)})
    if not out:
        raise CommandError(f"{scene / name} lists no frames")
    return out


def _link(target: Path, link: Path) -> None:
    if link.is_symlink() or link.exists():
        if link.is_symlink() and Path(os.readlink(link)) == target:
            return
        raise CommandError(f"{link} exists and is not a link to {target}: remove it")
    link.symlink_to(target, target_is_directory=target.is_dir())


def release_transforms(scene: Path, out: Path) -> Path:
    """``out/<scene name>/transforms.json`` and its links for a scene of the release's layout; returns that folder."""
    scene = Path(scene).resolve()
    train = _frames(scene, RELEASE_FILES[0])
    test = _frames(scene, RELEASE_FILES[1]) if (scene / RELEASE_FILES[1]).is_file() else []
    data = Path(out) / scene.name
    data.mkdir(parents=True, exist_ok=True)
    meta: Dict = {"camera_model": "OPENCV", "frames": train + test}
    if test:
        names = lambda frames: [f["file_path"] for f in frames]  # noqa: E731
        meta.update(train_filenames=names(train), val_filenames=names(test), test_filenames=names(test))
    for first in sorted({Path(f["file_path"]).parts[0] for f in meta["frames"]} | {"language_features"}):
        if (scene / first).is_dir():
            _link(scene / first, data / first)
    if (scene / "points3d.ply").is_file():
        _link(scene / "points3d.ply", data / "points3d.ply")
        meta["ply_file_path"] = "points3d.ply"
    (data / "transforms.json").write_text(json.dumps(meta, indent=1))
    return data


def labels_from_ply(path: Path, out: Path, num_points: Optional[int] = None) -> Path:
    """``<scene>_vh_clean_2.labels.ply``'s per-vertex NYU40 ``label`` as ``out/points3D_labels.npy`` + ``labels.json``."""
    from plyfile import PlyData

    from oig_nerfstudio.eval.scannet import NYU40_LABELS

    vertex = PlyData.read(str(path))["vertex"].data
    if "label" not in (vertex.dtype.names or ()):
        raise CommandError(f"{path} has no per-vertex 'label' property: is it ScanNet's *_vh_clean_2.labels.ply?")
    labels = np.ascontiguousarray(vertex["label"]).astype(np.int32)
    if num_points is not None and labels.shape[0] != num_points:
        raise CommandError(f"{path} labels {labels.shape[0]} points, the scene's points3d.ply holds {num_points}: "
                           "the ScanNet protocol needs the two in the same order, one to one")
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "points3D_labels.npy", labels)
    (out / "labels.json").write_text(json.dumps({str(k): v for k, v in NYU40_LABELS.items()}))
    return out / "points3D_labels.npy"


def _point_count(ply: Path) -> Optional[int]:
    if not ply.is_file():
        return None
    from plyfile import PlyData

    return int(PlyData.read(str(ply))["vertex"].count)


def prepare_scannet_scene(scene: Path, out: Path) -> Path:
    """The data folder to train on, and the ground truth under ``out/ground_truth/`` when it comes from the
    labels .ply (see the module docstring). Returns the data folder."""
    scene = Path(scene)
    has_own = (scene / "transforms.json").is_file() or any(
        (scene / d / "cameras.bin").is_file() or (scene / d / "cameras.txt").is_file()
        for d in ("sparse/0", "colmap/sparse/0"))
    if has_own:
        data = scene
    elif (scene / RELEASE_FILES[0]).is_file():
        data = release_transforms(scene, Path(out) / "data")
    else:
        raise CommandError(f"{scene} has no cameras: expected transforms.json, sparse/0/ or the release's "
                           f"{RELEASE_FILES[0]}")
    labels_ply = scene / f"{scene.name}_vh_clean_2.labels.ply"
    if not (scene / "points3D_labels.npy").is_file() and labels_ply.is_file():
        labels_from_ply(labels_ply, Path(out) / "ground_truth", _point_count(scene / "points3d.ply"))
    return data


__all__: Tuple[str, ...] = ("labels_from_ply", "prepare_scannet_scene", "release_transforms")
