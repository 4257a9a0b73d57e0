"""Synthetic scenes with known ground truth, so the whole pipeline runs offline.

A scene is a textured checker floor and K objects of distinct analytic shapes, optionally with
walls (``--walls``), ray-cast exactly (:mod:`oig_nerfstudio.synthetic.render`). It is written in
the formats the real pipeline reads, with stand-in language features: **the embeddings are NOT CLIP
features**, they are one random unit vector per class plus noise, and the text-embedding table
holds the clean vectors.

Classes (``instances.json``; ids fixed per scene, names usable as text queries): id 0 is
"floor"; objects 1..K are K of: "red ball" (sphere), "blue box", "green cylinder", "yellow cone",
"purple egg" (ellipsoid), "orange capsule", "cyan pyramid", "pink hexagonal prism"; with
``--walls``, id K + 1 is "wall": the four walls together, one instance. Floor and objects keep
their ids either way; without walls, every file but scene.json (whose config records ``walls``) is
what it would be without the option.

World frame: z up, floor plane z = 0, objects on a ring about the origin; every file uses it.
Walls stand on the floor square's edges (|x| = |y| = floor half size), ``render.WALL_HEIGHT_FACTOR``
times the tallest object high, with vertical blue-grey stripes; they are seen only from the inside
(back faces culled, a "dollhouse" cut-away), so the near wall never hides the objects and the far
walls fill the view behind them.

Output layout (``<output>/``)::

    images/frame_00000.png        RGB (or .jpg), Lambertian shading, sky background
    transforms.json               nerfstudio layout: OPENCV camera, fl_x fl_y cx cy w h, k1=k2=p1=p2=0,
                                  frames[{file_path, transform_matrix (camera-to-world, OpenGL axes)}],
                                  ply_file_path = "points3D.ply"
    sparse/0/cameras.txt          colmap layout instead of transforms.json: PINHOLE camera,
    sparse/0/images.txt           world-to-camera (OpenCV axes), qw qx qy qz tx ty tz, empty 2-D tracks,
    sparse/0/points3D.txt         the seed points (error 0, empty tracks)
    points3D.ply                  binary little-endian x y z (float) red green blue (uchar): points on
                                  surfaces the cameras see (the floor and the walls sparser than the
                                  objects), shaded colour
    points3D_labels.npy           int32 [N] instance id per point, same order (the ScanNet protocol's GT)
    instances.json                [{"id", "name", "shape", "color", "center", "yaw", "dims"}], id 0 = floor
                                  (shape "plane", dims [half size]); walls: id K + 1, shape "walls",
                                  dims [half size, height], colour the stripes' mean
    gt_masks.npz                  masks uint8 [V, H, W] (instance id; 255 = background), names [V] file names
                                  (read by :mod:`oig_nerfstudio.data.gt_masks`)
    label/frame_00000.json        every label_every-th frame, LeRF-OVS format: info{height, width, name},
                                  objects[{category, bbox [x1, y1, x2, y2], segmentation [[x, y], ...]}]
                                  (one entry per connected piece of an object's mask; no floor, no wall);
                                  with --labels-output L: L/<output's name>/frame_00000.json and
                                  L/<output's name>/gt/frame_00000/<category>.jpg instead (the release's layout)
    language_features/frame_00000_s.npy  int16 [4, H, W] LangSplat levels (default, s, m, l); -1 = no mask;
                                  ids are global rows of _f.npy (level s ids start after default's, ...)
    language_features/frame_00000_f.npy  float32 [total masks, D] unit stand-in embeddings
    language_features/frame_00000_local.npy / _context.npy  the same rows before fusion (this
                                  project's extension of the layout): local = _f (class + noise, the
                                  corrupted rows included), context = never corrupted but blended
                                  with the view's other classes (``context_mix``)
    language_features/corrupted.json     which rows got a wrong class's vector
    text_embeddings.json          {class name: clean unit vector}, "floor" (and "wall") included
    scene.json                    the config, "synthetic": true and the stand-in-embedding note

Mask levels: default = l = m = the GT instance masks (floor and wall included); s = sub-parts:
each object split at half its height into a lower and an upper part (the floor and the wall stay
whole), so the level choice matters. Each mask row's embedding is its class vector plus Gaussian
noise of expected norm ``embedding_noise``, renormalised; a ``corrupt_fraction`` share of all rows
(chosen exactly, over all levels) uses a different class's vector instead (any other class, the
floor and the wall included, and wall rows are corrupted like any other).

Example::

    oig-synthetic --output data/synthetic                    # tiny: 24 views at 96x72, quick on a CPU
    oig-synthetic --output data/small --num-objects 8 --object-scale 0.5   # many small objects
    oig-synthetic --output data/room --walls --layout colmap                # a floor, walls and 4 objects
    oig-synthetic --output data/synthetic_big --num-views 200 --width 1920 --height 1080 \\
        --num-points 300000 --embedding-dim 640 --layout colmap --image-format jpg --device cuda
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from oig_nerfstudio.data.gt_masks import MASK_BACKGROUND
from oig_nerfstudio.progress import LoopProgress
from oig_nerfstudio.synthetic.config import SyntheticSceneConfig
from oig_nerfstudio.synthetic.release_layout import move_labels_to_release_layout
from oig_nerfstudio.synthetic.render import (
    FLOOR_COLORS,
    FLOOR_NAME,
    WALL_COLORS,
    WALL_NAME,
    SyntheticScene,
    add_walls,
    build_scene,
    make_cameras,
    opengl_to_opencv,
    render_views,
    sample_surface_points,
)

STAND_IN_NOTE = "stand-in embeddings: one vector per class with noise; not CLIP features"
LEVELS = ("default", "s", "m", "l")
"""LangSplat level order of the rows of ``_s.npy``."""
_RAYS_PER_CHUNK = 1 << 21
_MAX_PENDING_WRITES = 16
FLOOR_COLOR_MEAN = tuple(int(round((a + b) / 2)) for a, b in zip(*FLOOR_COLORS))
"""Mean albedo of the floor checker, recorded as the floor's colour in instances.json."""
WALL_COLOR_MEAN = tuple(int(round((a + b) / 2)) for a, b in zip(*WALL_COLORS))
"""Mean albedo of the wall stripes, recorded as the wall's colour in instances.json."""
UNLABELLED_CLASSES = (FLOOR_NAME, WALL_NAME)
"""Classes that get no LeRF-OVS label polygon: the room's surfaces, not objects."""


def frame_name(index: int, image_format: str) -> str:
    """Image file name of view ``index``: frame_00000.png."""
    return f"frame_{index:05d}.{image_format}"


# ----------------------------------------------------------------------------------------------
# Writers
# ----------------------------------------------------------------------------------------------


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qw, qx, qy, qz), qw >= 0, of a rotation matrix R: [3, 3] (COLMAP's convention)."""
    Rxx, Ryx, Rzx, Rxy, Ryy, Rzy, Rxz, Ryz, Rzz = R.flat
    K = (
        np.array(
            [
                [Rxx - Ryy - Rzz, 0, 0, 0],
                [Ryx + Rxy, Ryy - Rxx - Rzz, 0, 0],
                [Rzx + Rxz, Rzy + Ryz, Rzz - Rxx - Ryy, 0],
                [Ryz - Rzy, Rzx - Rxz, Rxy - Ryx, Rxx + Ryy + Rzz],
            ]
        )
        / 3.0
    )
    eigvals, eigvecs = np.linalg.eigh(K)
    q = eigvecs[[3, 0, 1, 2], np.argmax(eigvals)]
    return -q if q[0] < 0 else q


def write_transforms_json(
    path: Path, c2w_gl: np.ndarray, K: np.ndarray, width: int, height: int, names: Sequence[str]
) -> None:
    """nerfstudio transforms.json; c2w_gl: [V, 4, 4] camera-to-world, OpenGL axes; K: [3, 3]."""
    meta = {
        "camera_model": "OPENCV",
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "w": int(width),
        "h": int(height),
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": [
            {"file_path": f"images/{n}", "transform_matrix": m.tolist()} for n, m in zip(names, c2w_gl)
        ],
        "ply_file_path": "points3D.ply",
    }
    path.write_text(json.dumps(meta, indent=2))


def write_colmap_text(
    folder: Path,
    c2w_gl: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    names: Sequence[str],
    xyz: np.ndarray,
    rgb: np.ndarray,
):
    """COLMAP text model: cameras.txt (one PINHOLE), images.txt (world-to-camera), points3D.txt.

    Args:
        c2w_gl: [V, 4, 4] camera-to-world in OpenGL axes (converted to COLMAP's OpenCV axes here).
        xyz: [N, 3] points; rgb: [N, 3] uint8.
    """
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: 1\n1 PINHOLE {width} {height} {float(K[0, 0])!r} {float(K[1, 1])!r} {float(K[0, 2])!r} {float(K[1, 2])!r}\n"
    )
    w2c = np.linalg.inv(opengl_to_opencv(torch.from_numpy(c2w_gl)).numpy())
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(names)}, mean observations per image: 0",
    ]
    for i, (name, m) in enumerate(zip(names, w2c)):
        q, t = rotmat_to_qvec(m[:3, :3]), m[:3, 3]
        lines.append(f"{i + 1} " + " ".join(repr(float(x)) for x in (*q, *t)) + f" 1 {name}")
        lines.append("")  # no 2-D observations
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    header = (
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        f"# Number of points: {len(xyz)}, mean track length: 0\n"
    )
    ids = np.arange(1, len(xyz) + 1)
    table = np.column_stack([ids, xyz.astype(np.float64), rgb.astype(np.int64), np.zeros(len(xyz))])
    with open(folder / "points3D.txt", "w") as f:
        f.write(header)
        np.savetxt(f, table, fmt=["%d", "%.7g", "%.7g", "%.7g", "%d", "%d", "%d", "%.1f"])


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY with x, y, z (float32) and red, green, blue (uint8); xyz: [N, 3]."""
    from plyfile import PlyData, PlyElement

    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(xyz), dtype=dtype)
    for i, k in enumerate("xyz"):
        vertex[k] = xyz[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vertex[k] = rgb[:, i]
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(str(path))


def mask_polygons(mask: np.ndarray, min_area: int) -> List[np.ndarray]:
    """Outer contours [P, 2] (x, y) of the 8-connected pieces of a binary mask [H, W] with >= min_area pixels.

    Holes are not represented (LeRF-OVS polygons have none), so a piece is filled in when rasterised.
    """
    import cv2

    count, comp, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    polygons = []
    for c in range(1, count):
        if stats[c, cv2.CC_STAT_AREA] < min_area:
            continue
        contours, _ = cv2.findContours((comp == c).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        polygons.extend(cnt.reshape(-1, 2) for cnt in contours)
    return polygons


def lerf_label(instance_map: np.ndarray, names: Sequence[str], image_name: str, min_area: int) -> Dict[str, Any]:
    """LeRF-OVS label dict for one frame; instance_map: [H, W] ids (0 floor, 1..K objects, K + 1 wall if
    any, else background). The floor and the wall (UNLABELLED_CLASSES) get no polygons."""
    h, w = instance_map.shape
    objects = []
    for inst in range(len(names)):
        if names[inst] in UNLABELLED_CLASSES:
            continue
        for poly in mask_polygons(instance_map == inst, min_area):
            x1, y1 = poly.min(0)
            x2, y2 = poly.max(0)
            objects.append(
                {
                    "category": names[inst],
                    "bbox": [int(x1), int(y1), int(x2), int(y2)],
                    "segmentation": poly.astype(int).tolist(),
                }
            )
    return {"info": {"height": int(h), "width": int(w), "name": image_name}, "objects": objects}


def class_vectors(num_classes: int, dim: int, seed: int) -> np.ndarray:
    """[C, D] float32 unit vectors, one per class: random orthonormal when D >= C, random otherwise."""
    rng = np.random.default_rng([seed, 4])
    g = rng.standard_normal((dim, num_classes))
    if dim >= num_classes:
        q, r = np.linalg.qr(g)
        return (q * np.sign(np.diag(r))).T.astype(np.float32)
    return (g / np.linalg.norm(g, axis=0)).T.astype(np.float32)


def langsplat_levels(
    instance: torch.Tensor, part: torch.Tensor, num_instances: int, whole: Sequence[int] = (0,)
) -> Tuple[torch.Tensor, List[Tuple[str, int, int]]]:
    """LangSplat-style seg maps for one view.

    Args:
        instance: [H, W] int64 instance ids (-1 background); part: [H, W] 0 lower / 1 upper (-1 background).
        num_instances: K + 1 (floor included), K + 2 with walls.
        whole: ids that stay whole at level s (their part is always 0): the floor, and the wall if any.
    Returns:
        seg: [4, H, W] int64 global row ids (-1 = no mask), levels (default, s, m, l).
        rows: per row of _f.npy, (level, instance id, part) with part -1 for a whole-instance mask.
    """
    dev = instance.device
    present = torch.bincount(instance[instance >= 0].flatten(), minlength=num_instances) > 0
    # Sub-parts: index 2 * instance + part; the floor's (and wall's) single part is its "lower" slot.
    sub = torch.where(instance >= 0, 2 * instance + part, torch.full_like(instance, -1))
    sub_present = torch.bincount(sub[sub >= 0].flatten(), minlength=2 * num_instances) > 0
    seg, rows, offset = [], [], 0
    for level in LEVELS:
        if level == "s":
            keys, n_keys, flat = sub_present, 2 * num_instances, sub
        else:
            keys, n_keys, flat = present, num_instances, instance
        lut = torch.full((n_keys + 1,), -1, dtype=torch.long, device=dev)  # last slot: background
        ids = torch.nonzero(keys).flatten()
        lut[ids] = torch.arange(len(ids), device=dev) + offset
        seg.append(lut[torch.where(flat >= 0, flat, torch.full_like(flat, n_keys))])
        for k in ids.tolist():
            if level != "s":
                rows.append((level, k, -1))
            else:  # the floor (and the wall) has a single sub-part: the whole surface
                rows.append((level, k // 2, k % 2 if k // 2 not in whole else -1))
        offset += len(ids)
    return torch.stack(seg), rows


def stand_in_embeddings(
    row_classes: np.ndarray, vectors: np.ndarray, noise: float, corrupt_fraction: float, seed: int
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy unit embeddings for all mask rows of all views.

    Args:
        row_classes: [R] true class (instance id) per row; vectors: [C, D] clean class vectors.
    Returns:
        feats: [R, D] float32 unit rows; corrupted: [M] row indices given a wrong class; assigned: [R] class used.
    """
    rng = np.random.default_rng([seed, 5])
    num_rows, dim = len(row_classes), vectors.shape[1]
    assigned = row_classes.copy()
    n_bad = int(round(corrupt_fraction * num_rows))
    corrupted = np.sort(rng.choice(num_rows, size=n_bad, replace=False)) if n_bad else np.zeros(0, np.int64)
    if n_bad:  # a different class, uniformly among the others
        shift = rng.integers(1, len(vectors), size=n_bad)
        assigned[corrupted] = (row_classes[corrupted] + shift) % len(vectors)
    feats = vectors[assigned] + noise / math.sqrt(dim) * rng.standard_normal((num_rows, dim))
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    return feats.astype(np.float32), corrupted, assigned


def stand_in_context(
    row_classes: np.ndarray, row_meta, vectors: np.ndarray, noise: float, mix: float, seed: int
) -> np.ndarray:
    """Stand-in *context* features: never corrupted, but blended with the view's other classes.

    Row r of view v: normalize((1 - mix) * e_class + mix * mean of the classes in v + noise / 2).
    This imitates, crudely, what the paper attributes to context-aware features (robust to a bad
    crop, but carrying the surroundings); it is a stand-in, not a CLIP feature.
    """
    rng = np.random.default_rng([seed, 7])
    dim = vectors.shape[1]
    view_mean = []
    for rows in row_meta:
        classes = sorted({inst for _, inst, _ in rows})
        m = vectors[classes].mean(0) if classes else np.zeros(dim)
        view_mean += [m] * len(rows)
    ctx = (1 - mix) * vectors[row_classes] + mix * np.asarray(view_mean).reshape(-1, dim)
    ctx = ctx + 0.5 * noise / math.sqrt(dim) * rng.standard_normal(ctx.shape)
    return (ctx / np.linalg.norm(ctx, axis=1, keepdims=True)).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Generator
# ----------------------------------------------------------------------------------------------


def scale_objects(scene: SyntheticScene, factor: float) -> SyntheticScene:
    """The scene with every object's size multiplied by ``factor``, its centre and yaw kept (1: unchanged).

    Footprints only shrink for ``factor`` < 1, so objects still never overlap; the layout radius,
    floor size and look-at height follow the new sizes. A factor above 1 is checked for overlaps.
    """
    if factor == 1.0:
        return scene
    objects = [dataclasses.replace(o, dims=tuple(float(x * factor) for x in o.dims)) for o in scene.objects]
    for i, a in enumerate(objects):
        for b in objects[:i]:
            if math.dist(a.center, b.center) <= a.footprint + b.footprint:
                raise ValueError(f"object_scale={factor}: {a.name} and {b.name} would overlap; choose a smaller scale.")
    layout_radius = max(math.hypot(*o.center) + o.footprint for o in objects)
    mean_h = float(np.mean([o.height for o in objects]))
    return dataclasses.replace(scene, objects=objects, floor_half_size=layout_radius + 1.0,
                               layout_radius=layout_radius, look_at=(0.0, 0.0, 0.4 * mean_h))


def scene_cameras(config: SyntheticSceneConfig, scene: Optional[SyntheticScene] = None):
    """The scene and its cameras: (scene, c2w_gl [V, 4, 4] float64 OpenGL axes, K [3, 3] float64).

    The cameras depend on the objects only, so a scene's cameras are the same with and without walls.
    """
    if scene is None:
        scene = scale_objects(build_scene(config.num_objects, config.seed), config.object_scale)
        if config.walls:
            scene = add_walls(scene)
    c2w_gl, K = make_cameras(scene, config.num_views, config.width, config.height, config.seed)
    return scene, c2w_gl, K


def _owned_paths(out: Path) -> List[Path]:
    names = ["images", "label", "language_features", "sparse", "transforms.json", "points3D.ply",
             "points3D_labels.npy", "instances.json", "gt_masks.npz", "text_embeddings.json", "scene.json"]
    return [out / n for n in names]


def _prepare_output(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"Output {out} is a file; pass a folder path.")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"Output folder {out} is not empty; pass --overwrite or choose another --output.")
        for p in _owned_paths(out):  # only the generator's own files, never the whole folder
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    for sub in ("images", "label", "language_features"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def _resolve_device(name: str) -> torch.device:
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available here; pass --device cpu.")
    return torch.device(name)


_PART_NAMES = {-1: "whole", 0: "lower", 1: "upper"}


def make_synthetic_scene(config: SyntheticSceneConfig) -> Path:
    """Generate the scene described by ``config`` (see the module docstring for the layout).

    Returns:
        The output folder.
    """
    config.validate()
    device = _resolve_device(config.device)
    _prepare_output(Path(config.output), config.overwrite)
    threads = config.cpu_threads if device.type == "cpu" and config.cpu_threads > 0 else torch.get_num_threads()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _generate(config, device)
    finally:
        torch.set_num_threads(previous_threads)


def _generate(config: SyntheticSceneConfig, device: torch.device) -> Path:
    """All generation steps, writing into the prepared ``config.output``."""
    out = Path(config.output)

    scene, c2w_gl, K = scene_cameras(config)
    names = [frame_name(i, config.image_format) for i in range(config.num_views)]
    c2w_cv = opengl_to_opencv(c2w_gl).to(device=device, dtype=torch.float32)
    K_dev = K.to(device=device, dtype=torch.float32)

    masks, row_meta = _render_and_write_views(config, scene, c2w_cv, K_dev, names)
    num_corrupted = _write_language_features(config, out, scene.names, [Path(n).stem for n in names], row_meta)

    xyz, rgb, labels = (
        x.numpy() for x in sample_surface_points(
            scene, c2w_cv, K_dev, config.width, config.height, config.num_points, config.seed
        )
    )
    write_ply(out / "points3D.ply", xyz, rgb)
    np.save(out / "points3D_labels.npy", labels)
    if config.layout == "nerfstudio":
        write_transforms_json(out / "transforms.json", c2w_gl.numpy(), K.numpy(), config.width, config.height, names)
    else:
        write_colmap_text(
            out / "sparse" / "0", c2w_gl.numpy(), K.numpy(), config.width, config.height, names, xyz, rgb
        )
    np.savez_compressed(out / "gt_masks.npz", masks=masks, names=np.array(names))
    _write_scene_metadata(config, out, scene, num_points=len(xyz), num_corrupted=num_corrupted)
    if config.labels_output is not None:  # the release's layout, beside the scene (synthetic/release_layout.py)
        move_labels_to_release_layout(out, Path(config.labels_output))
    return out


def _render_and_write_views(
    config: SyntheticSceneConfig, scene: SyntheticScene, c2w_cv: torch.Tensor, K: torch.Tensor, names: List[str]
) -> Tuple[np.ndarray, List[List[Tuple[str, int, int]]]]:
    """Ray-cast all views in chunks; write images, ``_s.npy`` seg maps and LeRF-OVS labels.

    Returns:
        masks: [V, H, W] uint8 GT instance ids (255 background);
        row_meta: per view, (level, instance id, part) of each row its ``_f.npy`` will hold.
    """
    import cv2
    from rich.progress import BarColumn, TextColumn, TimeRemainingColumn

    out, V, W, H = Path(config.output), config.num_views, config.width, config.height
    masks = np.empty((V, H, W), dtype=np.uint8)
    row_meta: List[List[Tuple[str, int, int]]] = []
    jpg = [int(cv2.IMWRITE_JPEG_QUALITY), 95] if config.image_format == "jpg" else []

    def write_view(i: int, rgb: np.ndarray, seg: np.ndarray) -> None:
        stem = Path(names[i]).stem
        cv2.imwrite(str(out / "images" / names[i]), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), jpg)
        np.save(out / "language_features" / f"{stem}_s.npy", seg)
        if i % config.label_every == 0:
            label = lerf_label(masks[i], scene.names, names[i], config.min_label_area)
            (out / "label" / f"{stem}.json").write_text(json.dumps(label))

    columns = (
        TextColumn("[bold]synthetic views"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeRemainingColumn(),
    )
    views_per_chunk = max(1, _RAYS_PER_CHUNK // (W * H))
    with ThreadPoolExecutor(max_workers=4) as pool, LoopProgress(*columns, disable=not config.progress,
                                                                  unit="views") as bar:
        task = bar.add_task("Synthetic views", total=V)
        pending = []
        for start in range(0, V, views_per_chunk):
            chunk = slice(start, min(V, start + views_per_chunk))
            r = render_views(scene, c2w_cv[chunk], K, W, H)
            rgb = (r.rgb * 255).round().to(torch.uint8).cpu().numpy()
            masks[chunk] = torch.where(r.instance >= 0, r.instance, MASK_BACKGROUND).to(torch.uint8).cpu().numpy()
            for j in range(len(rgb)):
                seg, rows = langsplat_levels(r.instance[j], r.part[j], len(scene.names), scene.surface_ids)
                row_meta.append(rows)
                pending.append(pool.submit(write_view, start + j, rgb[j], seg.to(torch.int16).cpu().numpy()))
                while len(pending) > _MAX_PENDING_WRITES:  # bound the memory held by queued views
                    pending.pop(0).result()
            bar.advance(task, len(rgb))
        for f in pending:
            f.result()
    return masks, row_meta


def _write_language_features(
    config: SyntheticSceneConfig,
    out: Path,
    class_names: List[str],
    stems: List[str],
    row_meta: List[List[Tuple[str, int, int]]],
) -> int:
    """Write ``_f.npy`` per view, corrupted.json and text_embeddings.json; returns the corrupted row count.

    All rows of all views are drawn at once, so the corrupted share is exact.
    """
    vectors = class_vectors(len(class_names), config.embedding_dim, config.seed)
    row_classes = np.array([inst for rows in row_meta for _, inst, _ in rows], dtype=np.int64)
    feats, corrupted, assigned = stand_in_embeddings(
        row_classes, vectors, config.embedding_noise, config.corrupt_fraction, config.seed
    )
    starts = np.concatenate([[0], np.cumsum([len(r) for r in row_meta])]).astype(np.int64)
    context = stand_in_context(row_classes, row_meta, vectors, config.embedding_noise, config.context_mix, config.seed)
    for i, stem in enumerate(stems):
        rows = slice(starts[i], starts[i + 1])
        np.save(out / "language_features" / f"{stem}_f.npy", feats[rows])
        # this project's extension of the layout: the two features before fusion (stand-ins)
        np.save(out / "language_features" / f"{stem}_local.npy", feats[rows])
        np.save(out / "language_features" / f"{stem}_context.npy", context[rows])
    view_of_row = np.searchsorted(starts, corrupted, side="right") - 1
    entries = []
    for g, v in zip(corrupted.tolist(), view_of_row.tolist()):
        level, inst, part = row_meta[v][g - starts[v]]
        entries.append(
            {
                "frame": stems[v],
                "row": int(g - starts[v]),
                "level": level,
                "instance_id": int(inst),
                "part": _PART_NAMES[part],
                "true_class": class_names[inst],
                "assigned_class": class_names[int(assigned[g])],
            }
        )
    summary = {"corrupt_fraction": config.corrupt_fraction, "num_rows": int(len(feats)), "corrupted": entries}
    (out / "language_features" / "corrupted.json").write_text(json.dumps(summary, indent=1))
    table = {name: vectors[i].tolist() for i, name in enumerate(class_names)}
    (out / "text_embeddings.json").write_text(json.dumps(table))
    return len(entries)


def _write_scene_metadata(
    config: SyntheticSceneConfig, out: Path, scene: SyntheticScene, num_points: int, num_corrupted: int
) -> None:
    """instances.json and scene.json."""
    instances = [
        {
            "id": 0,
            "name": FLOOR_NAME,
            "shape": "plane",
            "color": list(FLOOR_COLOR_MEAN),
            "center": [0.0, 0.0],
            "yaw": 0.0,
            "dims": [scene.floor_half_size],
        }
    ]
    instances += [
        {
            "id": o.instance_id,
            "name": o.name,
            "shape": o.shape,
            "color": list(o.color),
            "center": list(o.center),
            "yaw": o.yaw,
            "dims": list(o.dims),
        }
        for o in scene.objects
    ]
    if scene.has_walls:
        instances.append(
            {
                "id": scene.wall_id,
                "name": WALL_NAME,
                "shape": "walls",
                "color": list(WALL_COLOR_MEAN),
                "center": [0.0, 0.0],
                "yaw": 0.0,
                "dims": [scene.floor_half_size, scene.wall_height],
            }
        )
    (out / "instances.json").write_text(json.dumps(instances, indent=1))
    meta = {
        "synthetic": True,
        "note": STAND_IN_NOTE,
        "scene_name": config.scene_name,
        "config": config.to_json(),
        "classes": scene.names,
        "num_points": int(num_points),
        "num_label_frames": len(range(0, config.num_views, config.label_every)),
        "num_corrupted_rows": int(num_corrupted),
        "world": "z up, floor plane z = 0; transforms.json camera axes OpenGL, sparse/0 camera axes OpenCV",
        "mask_background": MASK_BACKGROUND,
        "levels": list(LEVELS),
    }
    (out / "scene.json").write_text(json.dumps(meta, indent=1))


def load_scene_config(folder: Path) -> SyntheticSceneConfig:
    """The config a generated scene was made with (read back from its scene.json)."""
    meta = json.loads((Path(folder) / "scene.json").read_text())
    fields = {f.name for f in dataclasses.fields(SyntheticSceneConfig)}
    return SyntheticSceneConfig(**{k: v for k, v in meta["config"].items() if k in fields})

