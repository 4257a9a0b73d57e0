"""Scene reading: nerfstudio ``transforms.json`` or COLMAP (``images/`` + ``sparse/0``), no open3d.

:class:`OIGDataParser` is nerfstudio's own ``Nerfstudio`` parser with three changes:

- ``data_format="auto"`` also reads COLMAP layouts (the layout LeRF-OVS scenes come in) through
  nerfstudio's ``ColmapDataParser``, so ``ns-train openinsgaussian --data <scene>`` works on
  both without conversion; an instant-ngp ``transforms.json`` (no ``camera_model`` key, as in the
  fox capture) is read as a perspective/OPENCV camera, which is what it is;
- the seed point cloud named by ``ply_file_path`` is read with ``plyfile`` instead of open3d
  (open3d cannot be installed on the GPU machine), keeping the file's point order, so that
  Gaussian i is initial point i (the ScanNet protocol relies on it);
- bad input fails early with a message that says what to do: a missing data folder, a folder
  with neither layout, images named by the poses that do not exist or do not decode (checked in
  parallel, remembered per file in ``<data>/oig_cache``, :mod:`oig_nerfstudio.data.image_check`),
  images of another size than their camera, an unreadable point cloud.

``downscale_factor`` defaults to 1 so that nerfstudio never stops to ask whether to create
downscaled image folders (a prompt would hang a CI run); resize with the datamanager's
``camera_res_scale_factor`` instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Type

import numpy as np
import torch

from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.data.image_check import DECODED_CACHE_NAME, DamagedImagesError, check_images_decode


class SceneDataError(ValueError):
    """Raised when a scene folder cannot be read; the message says what to fix."""


@dataclass
class OIGDataParserConfig(NerfstudioDataParserConfig):
    """Reads nerfstudio, instant-ngp and COLMAP scene folders, without open3d."""

    _target: Type = field(default_factory=lambda: OIGDataParser)
    data_format: Literal["auto", "nerfstudio", "colmap"] = "auto"
    """Scene layout: 'nerfstudio' (transforms.json), 'colmap' (images/ + sparse/0), or 'auto' to detect."""
    colmap_path: Path = Path("sparse/0")
    """COLMAP model folder, relative to the data folder (colmap/sparse/0 is also tried in auto mode)."""
    images_path: Path = Path("images")
    """Image folder of a COLMAP layout, relative to the data folder."""
    downscale_factor: Optional[int] = 1
    """Read images from images_<factor>/ folders; 1 reads full-size images (resize with camera_res_scale_factor)."""
    load_3D_points: bool = True
    """Load the seed point cloud (ply_file_path of transforms.json, or points3D of a COLMAP model)."""


class OIGDataParser(Nerfstudio):
    """nerfstudio's parser, extended to COLMAP layouts and an open3d-free point cloud reader."""

    config: OIGDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        data = Path(self.config.data)
        if not data.exists():
            raise SceneDataError(
                f"data folder {data} does not exist: pass --data <scene folder> (a folder with transforms.json, "
                "or a COLMAP layout images/ + sparse/0); `oig-synthetic --output <folder>` makes a synthetic one"
            )
        fmt = self._detect_format(data)
        if fmt == "colmap":
            outputs = self._colmap_outputs(data, split)
        else:
            outputs = self._nerfstudio_outputs(split)
        _check_images_exist(outputs.image_filenames, data)
        try:
            check_images_decode(outputs.image_filenames, self._decoded_cache(data))
        except DamagedImagesError as err:
            raise SceneDataError(str(err)) from err
        _check_image_sizes(outputs, data, fmt)
        # the model needs these to bring pretrained Gaussians (a 3DGS .ply in the data's frame) into this frame
        outputs.metadata["dataparser_transform"] = outputs.dataparser_transform
        outputs.metadata["dataparser_scale"] = float(outputs.dataparser_scale)
        return outputs

    @staticmethod
    def _decoded_cache(data: Path) -> Path:
        """Where the images that decoded are remembered: ``<data>/oig_cache`` (beside the preprocessing cache)."""
        folder = data.parent if data.suffix == ".json" else data
        return folder / "oig_cache" / DECODED_CACHE_NAME

    def _detect_format(self, data: Path) -> str:
        if self.config.data_format != "auto":
            return self.config.data_format
        if data.suffix == ".json" or (data / "transforms.json").exists():
            return "nerfstudio"
        if self._colmap_dir(data) is not None:
            return "colmap"
        raise SceneDataError(
            f"{data} holds neither a transforms.json (nerfstudio / instant-ngp layout) nor a COLMAP model "
            f"({self.config.colmap_path}/ or colmap/sparse/0/ with cameras, images, points3D): "
            "point --data at a scene folder in one of these layouts; for a folder of photos, make one first "
            f"with `oig-prepare {data} SCENE_DIR` (structure from motion) and train on SCENE_DIR"
        )

    def _colmap_dir(self, data: Path) -> Optional[Path]:
        for rel in (self.config.colmap_path, Path("colmap/sparse/0")):
            d = data / rel
            if (d / "cameras.bin").exists() or (d / "cameras.txt").exists():
                return rel
        return None

    def _nerfstudio_outputs(self, split: str) -> DataparserOutputs:
        import nerfstudio.data.dataparsers.nerfstudio_dataparser as ns_parser

        original = ns_parser.load_from_json

        def load_with_defaults(path: Path) -> Dict:
            try:
                meta = original(path)
            except (OSError, ValueError) as err:
                raise SceneDataError(f"{path} could not be read as JSON ({err}): fix or regenerate the file") from err
            if "frames" not in meta or not meta["frames"]:
                raise SceneDataError(f"{path} has no 'frames': it must list the images and their poses")
            if "camera_model" not in meta and "fl_x" in meta:
                meta["camera_model"] = "OPENCV"  # instant-ngp layout: pinhole with Brown distortion
            return meta

        ns_parser.load_from_json = load_with_defaults
        try:
            return super()._generate_dataparser_outputs(split)
        except KeyError as err:
            raise SceneDataError(
                f"{self.config.data}/transforms.json lacks the key {err}: each frame needs file_path and "
                "transform_matrix, and the intrinsics (fl_x, fl_y, cx, cy, w, h) must be given globally or per frame"
            ) from err
        finally:
            ns_parser.load_from_json = original

    def _colmap_outputs(self, data: Path, split: str) -> DataparserOutputs:
        from nerfstudio.data.dataparsers.colmap_dataparser import ColmapDataParserConfig

        rel = self._colmap_dir(data)
        if rel is None:
            raise SceneDataError(f"no COLMAP model (cameras.bin / cameras.txt) under {data / self.config.colmap_path}")
        c = self.config
        colmap_config = ColmapDataParserConfig(
            data=data,
            scale_factor=c.scale_factor,
            downscale_factor=c.downscale_factor,
            scene_scale=c.scene_scale,
            orientation_method=c.orientation_method,
            center_method=c.center_method,
            auto_scale_poses=c.auto_scale_poses,
            eval_mode=c.eval_mode,
            train_split_fraction=c.train_split_fraction,
            eval_interval=c.eval_interval,
            images_path=c.images_path,
            colmap_path=rel,
            load_3D_points=c.load_3D_points,
        )
        return colmap_config.setup()._generate_dataparser_outputs(split)

    def _load_3D_points(self, ply_file_path: Path, transform_matrix: torch.Tensor, scale_factor: float):
        """Seed points from a PLY file, in file order, in the dataparser's frame and scale.

        Returns:
            ``{"points3D_xyz": [N, 3] float32, "points3D_rgb": [N, 3] uint8}`` or None if empty.
        """
        xyz, rgb = read_ply_points(ply_file_path)
        if xyz.shape[0] == 0:
            CONSOLE.log(f"[yellow]{ply_file_path} has no points: Gaussians start from a random point cloud")
            return None
        points = torch.from_numpy(xyz)
        points = torch.cat([points, torch.ones_like(points[:, :1])], dim=-1) @ transform_matrix.T
        points = points * scale_factor
        return {"points3D_xyz": points.float(), "points3D_rgb": torch.from_numpy(rgb)}


def read_ply_points(path: Path):
    """Read vertex positions and colours of a PLY point cloud (ascii or binary), in file order.

    Args:
        path: a .ply file with vertex properties x, y, z and optionally red, green, blue.

    Returns:
        xyz [N, 3] float32 and rgb [N, 3] uint8 (grey 128 when the file has no colours).
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise SceneDataError(f"seed point cloud {path} does not exist: fix ply_file_path in transforms.json or remove it")
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"]
    except Exception as err:  # plyfile raises several exception types on corrupt input
        raise SceneDataError(f"seed point cloud {path} could not be read ({err}): regenerate or remove it") from err
    names = vertex.data.dtype.names or ()
    if not all(k in names for k in ("x", "y", "z")):
        raise SceneDataError(f"seed point cloud {path} has no x, y, z vertex properties")
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=-1).astype(np.float32)
    if all(k in names for k in ("red", "green", "blue")):
        rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=-1)
        if rgb.dtype.kind == "f":  # some writers store colours as floats in [0, 1]
            rgb = np.clip(rgb * 255.0 + 0.5, 0, 255)
        rgb = rgb.astype(np.uint8)
    else:
        rgb = np.full_like(xyz, 128, dtype=np.uint8)
    return xyz, rgb


def _check_images_exist(filenames: List[Path], data: Path) -> None:
    missing = [p for p in filenames if not Path(p).exists()]
    if missing:
        shown = ", ".join(str(p) for p in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise SceneDataError(
            f"{len(missing)} image(s) named by the poses in {data} do not exist: {shown}{more}. "
            "Restore the images or remove their frames from the pose file"
        )


def _check_image_sizes(outputs: DataparserOutputs, data: Path, fmt: str) -> None:
    """Every image must have its camera's width and height (nerfstudio asserts it later, inside a
    thread pool and naming no file); only the image headers are read."""
    from PIL import Image

    widths = outputs.cameras.width.reshape(-1).tolist()
    heights = outputs.cameras.height.reshape(-1).tolist()
    wrong = []
    for path, w, h in zip(outputs.image_filenames, widths, heights):
        try:
            with Image.open(path) as im:
                size = im.size
        except Exception as err:  # PIL raises several types on damaged files
            raise SceneDataError(f"image {path} cannot be read ({err}): restore it or remove its frame") from err
        if size != (int(w), int(h)):
            wrong.append(f"{path} is {size[0]}x{size[1]} but its camera says {int(w)}x{int(h)}")
    if wrong:
        shown = "; ".join(wrong[:5]) + (f"; and {len(wrong) - 5} more" if len(wrong) > 5 else "")
        fix = ("give every frame its own intrinsics in transforms.json (fl_x, fl_y, cx, cy, w, h in each frame, "
               "scaled for the resized ones, and none at the top level: nerfstudio ignores per-frame values "
               "when the top level has them)"
               if fmt != "colmap" else "give these images a camera of their size in the COLMAP model")
        raise SceneDataError(
            f"{len(wrong)} image(s) in {data} differ in size from their camera: {shown}. Every image must have "
            f"its camera's width and height: resize the images to the camera's size, or {fix}"
        )
