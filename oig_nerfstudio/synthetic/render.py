"""Analytic scene content, cameras and a vectorised ray caster for the synthetic scene.

This is the geometry half of :mod:`oig_nerfstudio.synthetic.scene` (which writes the files).
Everything here is exact: every pixel is one ray through the pixel centre, the nearest analytic
surface hit wins, and shading is Lambertian with one directional light plus ambient (no shadows,
no anti-aliasing), so images, instance masks and depth maps agree pixel for pixel.

World frame (shared by every output layout): z up, the floor is the plane z = 0, lengths in
scene units (about a metre), the objects stand on a ring around the origin.

Optional walls (:func:`add_walls`) stand on the floor's four edges, the planes |x| = floor_half_size
and |y| = floor_half_size. They are back-face culled, a "dollhouse" cut-away: a wall is hit only on
its inner side, i.e. where a ray leaves the floor's square, so it never hides anything on the floor,
whether the camera stands inside or outside the square; a camera outside sees the far walls behind
the objects through the near wall.

Camera convention of the public functions: ``camtoworlds`` are OpenCV camera-to-world matrices
(x right, y down, camera looks along +z) and ``Ks`` pinhole intrinsics, as in gsplat. Pixel
(row i, column j) is sampled at the continuous image point (j + 0.5, i + 0.5), which is
nerfstudio's and COLMAP's pixel-centre convention. Ray directions have a camera-space z
component of 1, so the hit distance ``t`` is the z-depth.
"""

from __future__ import annotations

import dataclasses
import math
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from oig_nerfstudio.synthetic.config import MAX_OBJECTS, SHAPES

# ----------------------------------------------------------------------------------------------
# Scene content (the shapes: synthetic/config.py)
# ----------------------------------------------------------------------------------------------

FLOOR_NAME = "floor"
WALL_NAME = "wall"
"""Class name of the walls: all four walls are one instance, id K + 1."""
BACKGROUND_ID = -1
"""Instance / part id of rays that hit nothing (written as 255 in uint8 masks)."""


@dataclass(frozen=True)
class CatalogueEntry:
    """One object kind: its shape, the class name used as text query, colour and texture."""

    shape: str
    name: str
    color: Tuple[int, int, int]
    pattern: str  # "bands" (horizontal), "stripes" (vertical, by azimuth) or "checker" (both)
    dims: Tuple[float, ...]  # nominal size, see SceneObject.dims


# Class names are plain colour + noun phrases, so each one reads as a text query.
CATALOGUE: Dict[str, CatalogueEntry] = {
    e.shape: e
    for e in (
        CatalogueEntry("sphere", "red ball", (214, 40, 40), "bands", (0.28,)),
        CatalogueEntry("box", "blue box", (40, 84, 214), "checker", (0.27, 0.21, 0.24)),
        CatalogueEntry("cylinder", "green cylinder", (46, 160, 67), "stripes", (0.22, 0.55)),
        CatalogueEntry("cone", "yellow cone", (232, 196, 32), "bands", (0.27, 0.62)),
        CatalogueEntry("ellipsoid", "purple egg", (142, 62, 196), "stripes", (0.30, 0.21, 0.25)),
        CatalogueEntry("capsule", "orange capsule", (240, 128, 32), "checker", (0.17, 0.68)),
        CatalogueEntry("pyramid", "cyan pyramid", (32, 190, 200), "bands", (0.27, 0.52)),
        CatalogueEntry("hexagonal_prism", "pink hexagonal prism", (236, 96, 168), "stripes", (0.25, 0.36)),
    )
}

FLOOR_COLORS = ((176, 172, 164), (112, 110, 106))
"""Light / dark squares of the floor checker (RGB)."""
FLOOR_CELL = 0.25
"""Side of one floor checker square (scene units)."""
WALL_COLORS = ((168, 184, 208), (104, 118, 148))
"""Light / dark vertical stripes of the walls (RGB): blue-grey, unlike the floor's neutral greys and every object."""
WALL_STRIPE = 0.2
"""Width of one wall stripe (scene units)."""
WALL_HEIGHT_FACTOR = 2.5
"""Default wall height: this many times the tallest object."""
LIGHT_DIR = (0.45, 0.3, 1.0)
"""Direction towards the light (normalised at use)."""
AMBIENT, DIFFUSE = 0.35, 0.65
PATTERN_DARKEN = 0.4
"""Albedo factor of the dark pattern cells is 1 - PATTERN_DARKEN."""
SKY_COLORS = ((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
"""Background colour at the horizon and looking straight up (linear blend by ray elevation); white, so
that training with `--pipeline.model.background-color white` models the background exactly."""


@dataclass
class SceneObject:
    """One object standing on the floor.

    ``dims`` by shape (scene units): sphere (r,); box (half x, half y, half z); cylinder (r, height);
    cone (base r, height); ellipsoid (semi x, semi y, semi z); capsule (r, height);
    pyramid (half base, height); hexagonal_prism (circumradius, height).
    """

    instance_id: int
    name: str
    shape: str
    color: Tuple[int, int, int]
    pattern: str
    center: Tuple[float, float]
    yaw: float
    dims: Tuple[float, ...]

    @property
    def height(self) -> float:
        """Top of the object above the floor."""
        d = self.dims
        if self.shape == "sphere":
            return 2 * d[0]
        if self.shape in ("box", "ellipsoid"):
            return 2 * d[2]
        return d[-1]

    @property
    def footprint(self) -> float:
        """Radius of a vertical cylinder about the centre that contains the object."""
        d = self.dims
        if self.shape == "box":
            return math.hypot(d[0], d[1])
        if self.shape == "ellipsoid":
            return max(d[0], d[1])
        if self.shape == "pyramid":
            return d[0] * math.sqrt(2.0)
        return d[0]


@dataclass
class SyntheticScene:
    """Floor plus K objects (instance ids 1..K; the floor is id 0), and optionally walls (id K + 1)."""

    objects: List[SceneObject]
    floor_half_size: float
    layout_radius: float
    """Radius of a disk about the origin that contains every object's footprint."""
    look_at: Tuple[float, float, float] = (0.0, 0.0, 0.2)
    wall_height: float = 0.0
    """Height of the walls on the floor's edges (0: no walls)."""

    @property
    def has_walls(self) -> bool:
        """Whether the scene has walls."""
        return self.wall_height > 0

    @property
    def wall_id(self) -> int:
        """Instance id of the walls, K + 1 (only meaningful when ``has_walls``)."""
        return len(self.objects) + 1

    @property
    def surface_ids(self) -> Tuple[int, ...]:
        """Instance ids of the room's surfaces (floor, and walls if any): whole, unlabelled, sparsely seeded."""
        return (0, self.wall_id) if self.has_walls else (0,)

    @property
    def names(self) -> List[str]:
        """Class name per instance id: [floor, object 1, ..., object K] (+ [wall] with walls)."""
        return [FLOOR_NAME] + [o.name for o in self.objects] + ([WALL_NAME] if self.has_walls else [])


def add_walls(scene: SyntheticScene, height: Optional[float] = None) -> SyntheticScene:
    """The scene with walls on the floor's edges, ``height`` high (default WALL_HEIGHT_FACTOR x the tallest object).

    The default stands well above the objects and the cameras' look-at point, so in most views the far
    walls fill the view behind the objects and the floor up to the image's top edge, as in a room.
    """
    if height is None:
        height = WALL_HEIGHT_FACTOR * max(o.height for o in scene.objects)
    if not (height > 0 and math.isfinite(height)):
        raise ValueError(f"wall height {height}: must be a finite number > 0.")
    return dataclasses.replace(scene, wall_height=float(height))


def build_scene(num_objects: int, seed: int) -> SyntheticScene:
    """Choose ``num_objects`` distinct shapes and place them without overlap on a ring.

    Sizes vary by +-12 % and yaws are random; everything is fixed by ``seed``.
    """
    if not 1 <= num_objects <= MAX_OBJECTS:
        raise ValueError(f"num_objects must be between 1 and {MAX_OBJECTS} (one per shape), got {num_objects}.")
    rng = np.random.default_rng([seed, 1])
    shapes = [SHAPES[i] for i in sorted(rng.choice(MAX_OBJECTS, size=num_objects, replace=False))]
    rng.shuffle(shapes)  # which shape sits in which ring slot
    objects = []
    for k, shape in enumerate(shapes):
        entry = CATALOGUE[shape]
        scale = float(rng.uniform(0.88, 1.12))
        objects.append(
            SceneObject(
                instance_id=k + 1,
                name=entry.name,
                shape=shape,
                color=entry.color,
                pattern=entry.pattern,
                center=(0.0, 0.0),
                yaw=float(rng.uniform(0, 2 * math.pi)),
                dims=tuple(float(x * scale) for x in entry.dims),
            )
        )
    # Ring slots: neighbours are at least (r_i + r_j + gap) apart, so objects never overlap.
    gap = 0.12
    r_max = max(o.footprint for o in objects)
    ring = 0.0 if num_objects == 1 else max(0.5, (r_max + gap / 2) / math.sin(math.pi / num_objects)) + 0.05
    phase = float(rng.uniform(0, 2 * math.pi))
    for k, obj in enumerate(objects):
        for _ in range(100):  # jitter each slot a little, keeping the gap to placed objects
            ang = phase + 2 * math.pi * k / num_objects + float(rng.uniform(-0.15, 0.15)) / max(num_objects, 1)
            rad = ring + (float(rng.uniform(-0.05, 0.05)) if num_objects > 1 else 0.0)
            c = (rad * math.cos(ang), rad * math.sin(ang))
            if all(math.dist(c, o.center) >= obj.footprint + o.footprint + gap for o in objects[:k]):
                break
        else:  # fall back to the unjittered slot
            ang = phase + 2 * math.pi * k / num_objects
            c = (ring * math.cos(ang), ring * math.sin(ang))
        obj.center = (float(c[0]), float(c[1]))
    for i, a in enumerate(objects):  # invariant: footprints are disjoint
        for b in objects[:i]:
            if math.dist(a.center, b.center) <= a.footprint + b.footprint:
                raise RuntimeError(f"internal error: {a.name} and {b.name} overlap (seed {seed}); try another seed.")
    layout_radius = max(math.hypot(*o.center) + o.footprint for o in objects)
    mean_h = float(np.mean([o.height for o in objects]))
    return SyntheticScene(
        objects=objects,
        floor_half_size=layout_radius + 1.0,
        layout_radius=layout_radius,
        look_at=(0.0, 0.0, 0.4 * mean_h),
    )


# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------


def look_at_opengl(eyes: Tensor, target: Tensor) -> Tensor:
    """Camera-to-world matrices in nerfstudio / OpenGL axes (x right, y up, looking along -z).

    Args:
        eyes: [V, 3] camera centres.
        target: [3] point every camera looks at.
    Returns:
        [V, 4, 4] float64.
    """
    eyes = eyes.double()
    forward = torch.nn.functional.normalize(target.double()[None] - eyes, dim=-1)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(forward)
    right = torch.nn.functional.normalize(torch.linalg.cross(forward, up), dim=-1)
    cam_up = torch.linalg.cross(right, forward)
    c2w = torch.eye(4, dtype=torch.float64).repeat(len(eyes), 1, 1)
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, cam_up, -forward, eyes
    return c2w


def opengl_to_opencv(c2w: Tensor) -> Tensor:
    """Flip camera y and z axes: [..., 4, 4] OpenGL camera-to-world -> OpenCV (and back)."""
    out = c2w.clone()
    out[..., :3, 1:3] *= -1
    return out


def make_cameras(
    scene: SyntheticScene, num_views: int, width: int, height: int, seed: int
) -> Tuple[Tensor, Tensor]:
    """Cameras on a hemisphere band around the scene, all looking at ``scene.look_at``.

    Azimuths are evenly spaced (with seeded jitter); elevations spread quasi-randomly over
    22-52 degrees (golden-ratio sequence). The shorter image side spans 50 degrees. Each camera
    backs off along its viewing direction until the bounding boxes of all objects project inside
    the image with a 6 % margin, so every object is (nearly) fully in frame in every view.

    Returns:
        camtoworlds: [V, 4, 4] float64, OpenGL / nerfstudio axes.
        K: [3, 3] float64 pinhole intrinsics shared by all views (principal point at the centre).
    """
    rng = np.random.default_rng([seed, 2])
    fov_short = math.radians(50.0)
    focal = 0.5 * min(width, height) / math.tan(fov_short / 2)
    K = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=torch.float64)
    idx = np.arange(num_views)
    azim = 2 * np.pi * (idx + rng.uniform(-0.25, 0.25, num_views)) / num_views
    elev = np.radians(22.0 + 30.0 * np.mod(0.5 + idx * 0.6180339887, 1.0))
    dirs = torch.from_numpy(np.stack([np.cos(azim) * np.cos(elev), np.sin(azim) * np.cos(elev), np.sin(elev)], -1))
    target = torch.tensor(scene.look_at, dtype=torch.float64)
    corners = torch.tensor(
        [
            (o.center[0] + sx * o.footprint, o.center[1] + sy * o.footprint, z)
            for o in scene.objects
            for sx in (-1, 1)
            for sy in (-1, 1)
            for z in (0.0, o.height)
        ],
        dtype=torch.float64,
    )
    margin = 0.06
    dist = torch.full((num_views,), 0.6 * (scene.layout_radius + 0.1) / math.tan(fov_short / 2), dtype=torch.float64)
    for _ in range(60):  # grow each camera's distance by 4 % until everything fits
        c2w = opengl_to_opencv(look_at_opengl(target + dirs * dist[:, None], target))
        cam = (corners[None] - c2w[:, None, :3, 3]) @ c2w[:, :3, :3]  # [V, C, 3] camera coordinates
        u = focal * cam[..., 0] / cam[..., 2] + width / 2
        v = focal * cam[..., 1] / cam[..., 2] + height / 2
        inside = (
            (cam[..., 2] > 0)
            & (u > margin * width)
            & (u < (1 - margin) * width)
            & (v > margin * height)
            & (v < (1 - margin) * height)
        ).all(-1)
        if bool(inside.all()):
            break
        dist = torch.where(inside, dist, dist * 1.04)
    dist = dist * torch.from_numpy(rng.uniform(1.0, 1.08, num_views))
    return look_at_opengl(target + dirs * dist[:, None], target), K


def camera_rays(camtoworlds: Tensor, Ks: Tensor, width: int, height: int, pixels: Optional[Tensor] = None):
    """Rays through pixel centres (or through given sub-pixel image points).

    Args:
        camtoworlds: [V, 4, 4] OpenCV camera-to-world.
        Ks: [V, 3, 3] intrinsics.
        pixels: optional [V, P, 2] continuous image points (x, y); default all pixel centres.
    Returns:
        origins, directions: [V, P, 3] each (P = H * W, row-major, by default); directions have
        camera-space z = 1, so the ray parameter is the z-depth.
    """
    dev, dt = camtoworlds.device, camtoworlds.dtype
    if pixels is None:
        ys, xs = torch.meshgrid(
            torch.arange(height, device=dev, dtype=dt), torch.arange(width, device=dev, dtype=dt), indexing="ij"
        )
        pixels = torch.stack([xs, ys], -1).reshape(1, -1, 2) + 0.5
        pixels = pixels.expand(len(camtoworlds), -1, -1)
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    d_cam = torch.stack(
        [(pixels[..., 0] - cx) / fx, (pixels[..., 1] - cy) / fy, torch.ones_like(pixels[..., 0])], -1
    )
    directions = d_cam @ camtoworlds[:, :3, :3].transpose(1, 2)
    origins = camtoworlds[:, None, :3, 3].expand_as(directions)
    return origins, directions


# ----------------------------------------------------------------------------------------------
# Ray-primitive intersection. Local frame: object centre on the floor at the origin, z up.
# Each function takes o, d: [N, 3] and returns t: [N] (inf on a miss) and normals: [N, 3].
# Cameras are always outside every solid, so the first positive root is the visible hit.
# ----------------------------------------------------------------------------------------------

_EPS = 1e-6
_INF = float("inf")


def _quadratic_roots(a: Tensor, b: Tensor, c: Tensor) -> Tuple[Tensor, Tensor]:
    """Both roots of a t^2 + 2 b t + c = 0 (inf where none); [N] each, smaller first."""
    a = torch.where(a.abs() < 1e-12, torch.full_like(a, 1e-12), a)
    disc = b * b - a * c
    sq = disc.clamp_min(0).sqrt()
    t0, t1 = (-b - sq) / a, (-b + sq) / a
    lo, hi = torch.minimum(t0, t1), torch.maximum(t0, t1)
    miss = disc < 0
    return lo.masked_fill(miss, _INF), hi.masked_fill(miss, _INF)


def _nearest(*cands: Tuple[Tensor, Tensor]) -> Tuple[Tensor, Tensor]:
    """Pick, per ray, the smallest positive t among (t [N], normal [N, 3]) candidates."""
    t_best = torch.full_like(cands[0][0], _INF)
    n_best = torch.zeros_like(cands[0][1])
    for t, n in cands:
        t = torch.where(t > _EPS, t, torch.full_like(t, _INF))
        closer = t < t_best
        t_best = torch.where(closer, t, t_best)
        n_best = torch.where(closer[:, None], n, n_best)
    return t_best, n_best


def intersect_ellipsoid(o: Tensor, d: Tensor, center: Tuple[float, float, float], radii) -> Tuple[Tensor, Tensor]:
    """Ellipsoid (a sphere when the radii are equal) with axis-aligned semi-axes ``radii``."""
    c = o.new_tensor(center)
    r = o.new_tensor(radii).expand(3)
    oc, dd = (o - c) / r, d / r
    lo, hi = _quadratic_roots((dd * dd).sum(-1), (oc * dd).sum(-1), (oc * oc).sum(-1) - 1)
    t = torch.where(lo > _EPS, lo, torch.where(hi > _EPS, hi, torch.full_like(hi, _INF)))
    n = torch.nn.functional.normalize((o + t.nan_to_num(posinf=0)[:, None] * d - c) / (r * r), dim=-1)
    return t, n


def intersect_vertical_cylinder(o: Tensor, d: Tensor, r: float, z0: float, z1: float, caps: bool = True):
    """Cylinder about the z axis, radius ``r``, from z0 to z1, optionally with flat caps."""
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    lo, hi = _quadratic_roots(a, b, o[:, 0] ** 2 + o[:, 1] ** 2 - r * r)
    cands = []
    for t in (lo, hi):
        z = o[:, 2] + t.nan_to_num(posinf=0) * d[:, 2]
        t = t.masked_fill((z < z0) | (z > z1), _INF)
        p = o + t.nan_to_num(posinf=0)[:, None] * d
        n = torch.nn.functional.normalize(torch.stack([p[:, 0], p[:, 1], torch.zeros_like(t)], -1), dim=-1)
        cands.append((t, n))
    if caps:
        for zc, sign in ((z0, -1.0), (z1, 1.0)):
            cands.append(_disk(o, d, zc, r, sign))
    return _nearest(*cands)


def _disk(o: Tensor, d: Tensor, z: float, r: float, sign: float) -> Tuple[Tensor, Tensor]:
    """Horizontal disk of radius r at height z, normal (0, 0, sign)."""
    dz = torch.where(d[:, 2].abs() < 1e-12, torch.full_like(d[:, 2], 1e-12), d[:, 2])
    t = (z - o[:, 2]) / dz
    p = o + t[:, None] * d
    t = t.masked_fill(p[:, 0] ** 2 + p[:, 1] ** 2 > r * r, _INF)
    n = o.new_tensor([0.0, 0.0, sign]).expand_as(o)
    return t, n


def intersect_cone(o: Tensor, d: Tensor, r: float, h: float) -> Tuple[Tensor, Tensor]:
    """Upright cone: base disk of radius ``r`` at z = 0, apex at (0, 0, h)."""
    k2 = (r / h) ** 2
    wo, wd = h - o[:, 2], -d[:, 2]  # x^2 + y^2 = k^2 (h - z)^2
    a = d[:, 0] ** 2 + d[:, 1] ** 2 - k2 * wd * wd
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1] - k2 * wo * wd
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - k2 * wo * wo
    lo, hi = _quadratic_roots(a, b, c)
    cands = []
    for t in (lo, hi):
        p = o + t.nan_to_num(posinf=0, neginf=0)[:, None] * d
        t = t.masked_fill((p[:, 2] < 0) | (p[:, 2] > h), _INF)
        n = torch.nn.functional.normalize(torch.stack([p[:, 0], p[:, 1], k2 * (h - p[:, 2])], -1), dim=-1)
        cands.append((t, n))
    cands.append(_disk(o, d, 0.0, r, -1.0))
    return _nearest(*cands)


def intersect_convex_polytope(o: Tensor, d: Tensor, normals: Tensor, offsets: Tensor) -> Tuple[Tensor, Tensor]:
    """Convex solid {x : normals @ x <= offsets} (slab method).

    Args:
        normals: [P, 3] outward unit plane normals; offsets: [P].
    """
    denom = d @ normals.T  # [N, P]
    num = offsets[None] - o @ normals.T
    tp = num / torch.where(denom.abs() < 1e-12, torch.full_like(denom, 1e-12), denom)
    entering = denom < 0
    t_enter, face = torch.where(entering, tp, torch.full_like(tp, -_INF)).max(-1)
    t_exit = torch.where(denom > 0, tp, torch.full_like(tp, _INF)).min(-1).values
    parallel_out = ((denom.abs() < 1e-12) & (num < 0)).any(-1)
    hit = (t_enter <= t_exit) & (t_enter > _EPS) & ~parallel_out
    return torch.where(hit, t_enter, torch.full_like(t_enter, _INF)), normals[face]


def _polytope_planes(obj: SceneObject, device, dtype) -> Tuple[Tensor, Tensor]:
    """Plane normals [P, 3] and offsets [P] of the box, pyramid or hexagonal prism."""
    d = obj.dims
    if obj.shape == "box":
        n = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
        off = [d[0], d[0], d[1], d[1], 2 * d[2], 0.0]
    elif obj.shape == "pyramid":
        b, h = d
        s = math.hypot(h, b)
        n = [(h / s, 0, b / s), (-h / s, 0, b / s), (0, h / s, b / s), (0, -h / s, b / s), (0, 0, -1)]
        off = [h * b / s] * 4 + [0.0]
    elif obj.shape == "hexagonal_prism":
        R, h = d
        angs = [math.pi / 6 + k * math.pi / 3 for k in range(6)]
        n = [(math.cos(a), math.sin(a), 0) for a in angs] + [(0, 0, 1), (0, 0, -1)]
        off = [R * math.cos(math.pi / 6)] * 6 + [h, 0.0]
    else:
        raise ValueError(f"{obj.shape} is not a polytope")
    return torch.tensor(n, device=device, dtype=dtype), torch.tensor(off, device=device, dtype=dtype)


def intersect_object(obj: SceneObject, o: Tensor, d: Tensor) -> Tuple[Tensor, Tensor]:
    """Hit distance [N] and local-frame normal [N, 3] of ``obj`` for local-frame rays o, d: [N, 3]."""
    dims = obj.dims
    if obj.shape == "sphere":
        return intersect_ellipsoid(o, d, (0.0, 0.0, dims[0]), dims[0])
    if obj.shape == "ellipsoid":
        return intersect_ellipsoid(o, d, (0.0, 0.0, dims[2]), dims)
    if obj.shape == "cylinder":
        return intersect_vertical_cylinder(o, d, dims[0], 0.0, dims[1])
    if obj.shape == "cone":
        return intersect_cone(o, d, dims[0], dims[1])
    if obj.shape == "capsule":  # union of convex parts: the nearest of their hits
        r, h = dims
        return _nearest(
            intersect_vertical_cylinder(o, d, r, r, h - r, caps=False),
            intersect_ellipsoid(o, d, (0.0, 0.0, r), r),
            intersect_ellipsoid(o, d, (0.0, 0.0, h - r), r),
        )
    return intersect_convex_polytope(o, d, *_polytope_planes(obj, o.device, o.dtype))


def _yaw_matrix(yaw: float, device, dtype) -> Tensor:
    """[3, 3] rotation about z (local -> world)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], device=device, dtype=dtype)


def _object_pattern(obj: SceneObject, p_local: Tensor) -> Tensor:
    """0/1 texture cell [N] of local-frame surface points p_local: [N, 3]."""
    bands = torch.floor(p_local[:, 2] / (obj.height / 5.0)).long() % 2
    azim = torch.atan2(p_local[:, 1], p_local[:, 0])
    stripes = torch.floor((azim + math.pi) / (2 * math.pi) * 8).long() % 2
    if obj.pattern == "bands":
        return bands
    if obj.pattern == "stripes":
        return stripes
    return bands ^ stripes


def _meets_bounding_sphere(obj: SceneObject, o: Tensor, d: Tensor) -> Tensor:
    """bool [N]: does the ray (o, d: [N, 3]) pass within the object's bounding sphere (ahead of o)?"""
    c = o.new_tensor([obj.center[0], obj.center[1], 0.5 * obj.height])
    radius = 1.01 * math.hypot(obj.footprint, 0.5 * obj.height)
    oc = c - o
    dd = (d * d).sum(-1)
    proj = (oc * d).sum(-1)  # |d|^2 * (distance along the ray to the closest approach)
    dist2 = (oc * oc).sum(-1) - proj * proj / dd
    return (dist2 <= radius * radius) & ((proj > 0) | ((oc * oc).sum(-1) <= radius * radius))


@dataclass
class RayHits:
    """Nearest-surface result for N rays."""

    t: Tensor
    """[N] hit distance along the ray (inf where nothing is hit)."""
    instance: Tensor
    """[N] int64 instance id: 0 floor, 1..K objects, K + 1 walls (if any), -1 background."""
    part: Tensor
    """[N] int64 sub-part: 0 lower half (or the whole floor / walls), 1 upper half, -1 background."""
    rgb: Tensor
    """[N, 3] shaded colour in [0, 1] (sky colour on background rays)."""
    points: Tensor
    """[N, 3] world hit points (zeros on background rays)."""


def _intersect_walls(o: Tensor, d: Tensor, half: float, height: float) -> Tuple[Tensor, Tensor]:
    """Inner sides of the four walls |x| = half, |y| = half, 0 <= z <= height (back faces culled).

    A wall is hit only by a ray travelling outwards through it (where it leaves the square), and its
    normal is the inward one, the side that is seen.
    """
    cands = []
    for axis in (0, 1):
        other = 1 - axis
        for sign in (1.0, -1.0):
            da = d[:, axis]
            outward = sign * da > 1e-12
            t = (sign * half - o[:, axis]) / torch.where(outward, da, torch.full_like(da, sign))
            p = o + t.clamp_min(0)[:, None] * d
            ok = outward & (p[:, other].abs() <= half) & (p[:, 2] >= 0) & (p[:, 2] <= height)
            n = torch.zeros(3, device=o.device, dtype=o.dtype)
            n[axis] = -sign
            cands.append((t.masked_fill(~ok, _INF), n.expand_as(o)))
    return _nearest(*cands)


def trace_rays(scene: SyntheticScene, origins: Tensor, directions: Tensor) -> RayHits:
    """Cast rays against the floor, the walls (if any) and every object; keep the nearest hit.

    Args:
        origins: [N, 3] world ray origins; directions: [N, 3] (any positive length).
    """
    dev, dt = origins.device, origins.dtype
    n_rays = len(origins)
    best_t = torch.full((n_rays,), _INF, device=dev, dtype=dt)
    best_id = torch.full((n_rays,), BACKGROUND_ID, device=dev, dtype=torch.long)
    best_n = torch.zeros_like(origins)

    # Floor: the square |x|, |y| <= floor_half_size of the plane z = 0, seen from above.
    dz = directions[:, 2]
    t_floor = -origins[:, 2] / torch.where(dz.abs() < 1e-12, torch.full_like(dz, -1e-12), dz)
    p = origins + t_floor.clamp_min(0)[:, None] * directions
    inside = (p[:, :2].abs() <= scene.floor_half_size).all(-1) & (t_floor > _EPS) & (origins[:, 2] > 0)
    t_floor = torch.where(inside, t_floor, torch.full_like(t_floor, _INF))
    closer = t_floor < best_t
    best_t, best_id = torch.where(closer, t_floor, best_t), best_id.masked_fill(closer, 0)
    best_n[closer] = best_n.new_tensor([0.0, 0.0, 1.0])

    if scene.has_walls:
        t_wall, n_wall = _intersect_walls(origins, directions, scene.floor_half_size, scene.wall_height)
        closer = t_wall < best_t
        best_t, best_id = torch.where(closer, t_wall, best_t), best_id.masked_fill(closer, scene.wall_id)
        best_n = torch.where(closer[:, None], n_wall, best_n)

    for obj in scene.objects:
        # Only rays that meet the object's bounding sphere are intersected exactly.
        idx = torch.nonzero(_meets_bounding_sphere(obj, origins, directions)).flatten()
        o, d = origins[idx], directions[idx]
        rot = _yaw_matrix(obj.yaw, dev, dt)
        centre = origins.new_tensor([obj.center[0], obj.center[1], 0.0])
        # world -> local: p_l = R^T (p - c); as row vectors p_l = (p - c) @ R
        t, n_local = intersect_object(obj, (o - centre) @ rot, d @ rot)
        closer = t < best_t[idx]
        idx = idx[closer]
        best_t[idx] = t[closer]
        best_id[idx] = obj.instance_id
        best_n[idx] = n_local[closer] @ rot.T

    hit = best_id != BACKGROUND_ID
    points = origins + torch.where(hit, best_t, torch.zeros_like(best_t))[:, None] * directions
    albedo = torch.zeros_like(origins)
    part = torch.full_like(best_id, BACKGROUND_ID)

    sel = best_id == 0
    cell = (torch.floor(points[sel, 0] / FLOOR_CELL) + torch.floor(points[sel, 1] / FLOOR_CELL)).long() % 2
    albedo[sel] = torch.tensor(FLOOR_COLORS, device=dev, dtype=dt)[cell] / 255.0
    part[sel] = 0
    if scene.has_walls:  # vertical stripes along each wall's horizontal coordinate
        sel = best_id == scene.wall_id
        along = torch.where(best_n[sel, 0].abs() > 0.5, points[sel, 1], points[sel, 0])
        stripe = torch.floor(along / WALL_STRIPE).long() % 2
        albedo[sel] = torch.tensor(WALL_COLORS, device=dev, dtype=dt)[stripe] / 255.0
        part[sel] = 0
    for obj in scene.objects:
        sel = best_id == obj.instance_id
        centre = origins.new_tensor([obj.center[0], obj.center[1], 0.0])
        p_local = (points[sel] - centre) @ _yaw_matrix(obj.yaw, dev, dt)
        shade = 1.0 - PATTERN_DARKEN * _object_pattern(obj, p_local).to(dt)
        albedo[sel] = origins.new_tensor(obj.color)[None] / 255.0 * shade[:, None]
        part[sel] = (p_local[:, 2] >= 0.5 * obj.height).long()

    light = torch.nn.functional.normalize(origins.new_tensor(LIGHT_DIR), dim=0)
    lambert = (best_n @ light).clamp_min(0)
    rgb = albedo * (AMBIENT + DIFFUSE * lambert)[:, None]
    elev = torch.nn.functional.normalize(directions, dim=-1)[:, 2].clamp(0, 1)[:, None]
    sky = origins.new_tensor(SKY_COLORS[0]) * (1 - elev) + origins.new_tensor(SKY_COLORS[1]) * elev
    rgb = torch.where(hit[:, None], rgb, sky).clamp(0, 1)
    return RayHits(t=best_t, instance=best_id, part=part, rgb=rgb, points=torch.where(hit[:, None], points, 0.0))


@dataclass
class SceneRender:
    """Per-pixel render of V views."""

    rgb: Tensor
    """[V, H, W, 3] float in [0, 1]."""
    depth: Tensor
    """[V, H, W] camera z-depth (inf on background)."""
    instance: Tensor
    """[V, H, W] int64: 0 floor, 1..K objects, K + 1 walls (if any), -1 background."""
    part: Tensor
    """[V, H, W] int64: 0 lower half / floor / walls, 1 upper half, -1 background."""


@contextmanager
def _exact_matmul():
    """Full fp32 matmuls while ray casting (TF32 would move hits by ~1e-3 of the distance on GPUs)."""
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(previous)


def render_views(scene: SyntheticScene, camtoworlds: Tensor, Ks: Tensor, width: int, height: int) -> SceneRender:
    """Ray-cast V views at once (all on ``camtoworlds.device``).

    Args:
        camtoworlds: [V, 4, 4] OpenCV camera-to-world matrices.
        Ks: [V, 3, 3] or [3, 3] pinhole intrinsics.
        width, height: image size in pixels.

    Example:
        >>> scene = build_scene(4, seed=0)
        >>> c2w_gl, K = make_cameras(scene, 8, 96, 72, seed=0)
        >>> out = render_views(scene, opengl_to_opencv(c2w_gl).float(), K.float(), 96, 72)
        >>> out.rgb.shape
        torch.Size([8, 72, 96, 3])
    """
    num_views = len(camtoworlds)
    if Ks.dim() == 2:
        Ks = Ks.expand(num_views, 3, 3)
    with _exact_matmul():
        origins, directions = camera_rays(camtoworlds, Ks.to(camtoworlds), width, height)
        hits = trace_rays(scene, origins.reshape(-1, 3), directions.reshape(-1, 3))
    shape = (num_views, height, width)
    return SceneRender(
        rgb=hits.rgb.reshape(*shape, 3),
        depth=hits.t.reshape(shape),
        instance=hits.instance.reshape(shape),
        part=hits.part.reshape(shape),
    )


FLOOR_POINT_ACCEPT = 0.3
"""Share of floor (and wall) hits kept when sampling seed points, so objects get denser points than the surfaces."""


def sample_surface_points(
    scene: SyntheticScene,
    camtoworlds: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    num_points: int,
    seed: int,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Points on surfaces the cameras see, like an SfM point cloud with known labels.

    Rays through uniformly random sub-pixel positions of random views are cast; hits are kept
    (floor and wall hits with probability FLOOR_POINT_ACCEPT) until ``num_points`` are collected, so
    each surface gets points in proportion to the image area it covers. Random numbers come from
    numpy, so the result does not depend on the device.

    Args:
        camtoworlds: [V, 4, 4] OpenCV camera-to-world; Ks: [V, 3, 3] or [3, 3].
    Returns:
        xyz: [N, 3] float32 world points; rgb: [N, 3] uint8 shaded colour; labels: [N] int32 instance ids.
    """
    rng = np.random.default_rng([seed, 3])
    dev = camtoworlds.device
    if Ks.dim() == 2:
        Ks = Ks.expand(len(camtoworlds), 3, 3)
    Ks = Ks.to(camtoworlds)
    xyz, rgb, labels, have = [], [], [], 0
    for _ in range(64):
        n_cand = max(1024, int(2.5 * (num_points - have)))
        view = torch.from_numpy(rng.integers(0, len(camtoworlds), n_cand)).to(dev)
        pix = torch.from_numpy(rng.uniform(0, 1, (n_cand, 2)) * np.array([width, height])).to(camtoworlds)
        keep_floor = torch.from_numpy(rng.uniform(0, 1, n_cand) < FLOOR_POINT_ACCEPT).to(dev)
        with _exact_matmul():
            origins, directions = camera_rays(camtoworlds[view], Ks[view], width, height, pix[:, None])
            hits = trace_rays(scene, origins[:, 0], directions[:, 0])
        surface = hits.instance == 0
        if scene.has_walls:
            surface |= hits.instance == scene.wall_id
        keep = ((hits.instance >= 0) & ~surface) | (surface & keep_floor)
        xyz.append(hits.points[keep])
        rgb.append(hits.rgb[keep])
        labels.append(hits.instance[keep])
        have += int(keep.sum())
        if have >= num_points:
            break
    else:
        raise RuntimeError("Could not sample enough surface points; the cameras see almost nothing.")
    xyz_t = torch.cat(xyz)[:num_points].float().cpu()
    rgb_t = (torch.cat(rgb)[:num_points] * 255).round().to(torch.uint8).cpu()
    return xyz_t, rgb_t, torch.cat(labels)[:num_points].to(torch.int32).cpu()


__all__ = [
    "BACKGROUND_ID",
    "CATALOGUE",
    "FLOOR_NAME",
    "MAX_OBJECTS",
    "SHAPES",
    "RayHits",
    "SceneObject",
    "SceneRender",
    "SyntheticScene",
    "WALL_NAME",
    "add_walls",
    "build_scene",
    "camera_rays",
    "look_at_opengl",
    "make_cameras",
    "opengl_to_opencv",
    "render_views",
    "sample_surface_points",
    "trace_rays",
]
