"""Tests of the synthetic scene's ray caster (oig_nerfstudio.synthetic.render) against a slow reference:
march along each ray and test an obviously-correct inside() predicate per shape (local frame, object
standing on z = 0)."""

from __future__ import annotations

import math

import pytest
import torch

from oig_nerfstudio.synthetic.render import CATALOGUE, SHAPES, SceneObject, SyntheticScene, trace_rays


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny tensors: one thread (see conftest)


def _inside(obj: SceneObject, p: torch.Tensor) -> torch.Tensor:
    """p: [..., 3] local-frame points -> bool [...]."""
    x, y, z = p.unbind(-1)
    d = obj.dims
    rho = torch.sqrt(x * x + y * y)
    if obj.shape == "sphere":
        return x * x + y * y + (z - d[0]) ** 2 <= d[0] ** 2
    if obj.shape == "ellipsoid":
        return (x / d[0]) ** 2 + (y / d[1]) ** 2 + ((z - d[2]) / d[2]) ** 2 <= 1
    if obj.shape == "box":
        return (x.abs() <= d[0]) & (y.abs() <= d[1]) & (z >= 0) & (z <= 2 * d[2])
    if obj.shape == "cylinder":
        return (rho <= d[0]) & (z >= 0) & (z <= d[1])
    if obj.shape == "cone":
        return (z >= 0) & (z <= d[1]) & (rho <= d[0] * (1 - z / d[1]))
    if obj.shape == "capsule":
        r, h = d
        return rho**2 + (z - z.clamp(r, h - r)) ** 2 <= r * r
    if obj.shape == "pyramid":
        return (z >= 0) & (z <= d[1]) & (torch.maximum(x.abs(), y.abs()) <= d[0] * (1 - z / d[1]))
    if obj.shape == "hexagonal_prism":
        ok = (z >= 0) & (z <= d[1])
        for k in range(6):
            a = math.pi / 6 + k * math.pi / 3
            ok &= x * math.cos(a) + y * math.sin(a) <= d[0] * math.cos(math.pi / 6)
        return ok
    raise AssertionError(obj.shape)


@pytest.mark.parametrize("shape", SHAPES)
def test_ray_caster_matches_marching_reference(shape):
    """Analytic ray-shape hits equal brute-force ray marching against the shape's inside test."""
    e = CATALOGUE[shape]
    obj = SceneObject(1, e.name, shape, e.color, e.pattern, center=(0.3, -0.2), yaw=0.7, dims=e.dims)
    scene = SyntheticScene(objects=[obj], floor_half_size=0.0, layout_radius=1.0)
    g = torch.Generator().manual_seed(SHAPES.index(shape))
    n = 96
    az, el = torch.rand(n, generator=g) * 2 * math.pi, 0.1 + torch.rand(n, generator=g) * 1.3
    centre = torch.tensor([obj.center[0], obj.center[1], obj.height / 2], dtype=torch.float64)
    origins = centre + 2.0 * torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1).double()
    aim = centre + (torch.rand(n, 3, generator=g).double() - 0.5) * torch.tensor([1.2, 1.2, 1.0]).double() * obj.height
    dirs = torch.nn.functional.normalize(aim - origins, dim=-1)
    hits = trace_rays(scene, origins, dirs)

    step = 4e-4
    ts = torch.arange(0, 4.0, step, dtype=torch.float64)
    pts = origins[:, None] + ts[None, :, None] * dirs[:, None]
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    rot = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)
    local = (pts - torch.tensor([*obj.center, 0.0], dtype=torch.float64)) @ rot
    inside = _inside(obj, local)
    ref_hit = inside.any(1)
    ref_t = torch.where(ref_hit, ts[inside.float().argmax(1)], torch.inf)

    got_hit = hits.instance == 1
    assert ref_hit.sum() > n // 3 and (got_hit == ref_hit).float().mean() >= 0.98
    both = got_hit & ref_hit
    assert torch.allclose(hits.t[both], ref_t[both], atol=2 * step)
    assert (hits.part[got_hit] >= 0).all() and (hits.part[~got_hit] == -1).all()


def test_walls_are_back_face_culled():
    """Walls are seen only from inside the floor square: a ray from outside passes the near wall and hits
    the object or the far wall behind it, a ray from inside hits the wall ahead, and the walls are striped."""
    from oig_nerfstudio.synthetic.render import WALL_COLORS, add_walls

    e = CATALOGUE["sphere"]
    ball = SceneObject(1, e.name, "sphere", e.color, e.pattern, center=(0.0, 0.0), yaw=0.0, dims=(0.2,))
    scene = add_walls(SyntheticScene(objects=[ball], floor_half_size=1.0, layout_radius=0.2), height=1.0)
    assert scene.wall_id == 2 and scene.names == ["floor", "red ball", "wall"] and scene.surface_ids == (0, 2)
    origins = torch.tensor(
        [
            [3.0, 0.5, 0.5],  # outside, towards -x: through the near wall x = 1 onto the far wall x = -1
            [3.0, 0.0, 0.2],  # outside, towards the ball behind the near wall
            [0.0, 0.5, 0.5],  # inside, towards +x: the wall x = 1 ahead
            [3.0, 0.5, 0.5],  # outside, away from the room: nothing
            [3.0, 0.5, 1.5],  # outside, above the walls: nothing
            [2.5, 2.5, 0.5],  # outside a corner, diagonally through it: the opposite corner's walls
            [0.3, -3.0, 0.5],  # outside, towards +y: the far wall y = 1
        ],
        dtype=torch.float64,
    )
    dirs = torch.tensor(
        [[-1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0], [-1, 0, 0], [-1, -0.9, 0], [0, 1, 0]], dtype=torch.float64
    )
    hits = trace_rays(scene, origins, dirs)
    assert hits.instance.tolist() == [2, 1, 2, -1, -1, 2, 2]
    expected_t = torch.tensor([4.0, 2.8, 1.0, math.inf, math.inf, 3.5, 4.0], dtype=torch.float64)
    assert torch.allclose(hits.t, expected_t)
    assert torch.allclose(hits.points[0], torch.tensor([-1.0, 0.5, 0.5], dtype=torch.float64))
    assert (hits.part[hits.instance == 2] == 0).all()

    # vertical stripes of the two wall colours along the far wall x = -1 (one shading: one normal)
    ys = torch.linspace(-0.95, 0.95, 40, dtype=torch.float64)
    o = torch.stack([torch.full_like(ys, 3.0), ys, torch.full_like(ys, 0.4)], -1)
    far = trace_rays(scene, o, torch.tensor([[-1.0, 0, 0]], dtype=torch.float64).expand_as(o))
    keep = far.instance == 2
    assert keep.sum() > 30
    colours = torch.unique((far.rgb[keep] * 255).round(), dim=0)
    assert len(colours) == 2
    ratio = colours / torch.tensor(WALL_COLORS, dtype=torch.float64).flip(0)
    assert torch.allclose(ratio, ratio[:1, :1].expand_as(ratio), atol=0.02)
