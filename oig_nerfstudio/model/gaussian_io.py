"""Reading and writing Gaussians: 3DGS ``.ply`` files, splatfacto checkpoints, frame changes.

A 3DGS ``.ply`` (the format of the original implementation, read by common Gaussian viewers)
stores per vertex: ``x y z``, ``nx ny nz``, ``f_dc_0..2`` (SH band 0), ``f_rest_*`` (higher
bands, channel-major: all of R's coefficients, then G's, then B's), ``opacity`` (logit),
``scale_0..2`` (log), ``rot_0..3`` (quaternion wxyz). Extra per-vertex scalar properties (the
instance feature, cluster ids) may follow; readers that do not know them ignore them.

Parameters here use splatfacto's conventions: ``means [N,3]``, ``scales [N,3]`` (log),
``quats [N,4]`` (wxyz), ``features_dc [N,3]``, ``features_rest [N,K-1,3]``, ``opacities [N,1]``
(logit).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from oig_nerfstudio.model.torch_rasterizer import sh_bases

GAUSSIAN_KEYS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")


class GaussianFileError(ValueError):
    """A Gaussian file that cannot be read; the message says what is wrong."""


def write_3dgs_ply(path: Path, params: Mapping[str, Tensor], extra: Optional[Mapping[str, Tensor]] = None,
                   comments: Sequence[str] = ()) -> None:
    """Write Gaussians as a binary little-endian 3DGS ``.ply``.

    Args:
        path: output file.
        params: splatfacto-convention tensors (see module docstring).
        extra: additional per-Gaussian columns; a [N] tensor becomes one property ``name``, a
            [N, d] tensor becomes ``name_0 .. name_{d-1}``. Integer tensors are stored as int32.
        comments: ``comment`` lines of the header (one line each, ASCII), e.g. what the extra columns mean.
    """
    from plyfile import PlyData, PlyElement

    p = {k: params[k].detach().cpu() for k in GAUSSIAN_KEYS}
    n = p["means"].shape[0]
    rest = p["features_rest"].transpose(1, 2).reshape(n, -1)  # [N, 3*(K-1)], channel-major
    cols = [("x", p["means"][:, 0]), ("y", p["means"][:, 1]), ("z", p["means"][:, 2])]
    cols += [(f"n{a}", torch.zeros(n)) for a in "xyz"]
    cols += [(f"f_dc_{i}", p["features_dc"][:, i]) for i in range(3)]
    cols += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
    cols += [("opacity", p["opacities"].reshape(n))]
    cols += [(f"scale_{i}", p["scales"][:, i]) for i in range(3)]
    cols += [(f"rot_{i}", p["quats"][:, i]) for i in range(4)]
    for name, value in (extra or {}).items():
        value = value.detach().cpu()
        if value.shape[0] != n:
            raise ValueError(f"extra column {name!r} has {value.shape[0]} rows for {n} Gaussians")
        if value.dim() == 1:
            cols.append((name, value))
        else:
            cols += [(f"{name}_{i}", value[:, i]) for i in range(value.shape[1])]
    dtype = [(name, "i4" if not torch.is_floating_point(v) else "f4") for name, v in cols]
    data = np.empty(n, dtype=dtype)
    for name, v in cols:
        data[name] = v.numpy()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a comment is one ASCII header line
    lines = [" ".join(str(c).split()).encode("ascii", "backslashreplace").decode() for c in comments]
    PlyData([PlyElement.describe(data, "vertex")], text=False, comments=lines).write(str(path))


def read_3dgs_ply(path: Path) -> Dict[str, Tensor]:
    """Read a 3DGS ``.ply`` into splatfacto-convention tensors (plus any extra columns).

    Returns:
        ``means, scales, quats, features_dc, features_rest, opacities`` and, for every other
        vertex property, a [N] tensor under its own name.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.exists():
        raise GaussianFileError(f"{path} does not exist: give the path of a 3DGS .ply or a splatfacto .ckpt")
    try:
        v = PlyData.read(str(path))["vertex"]
    except Exception as err:
        raise GaussianFileError(f"{path} is not a readable .ply ({err})") from err
    names = list(v.data.dtype.names or ())
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2"]
    need += [f"rot_{i}" for i in range(4)]
    missing = [k for k in need if k not in names]
    if missing:
        raise GaussianFileError(
            f"{path} is not a 3DGS Gaussian file: it lacks {', '.join(missing)} "
            "(a plain point cloud cannot be used as pretrained Gaussians; use it as the seed point cloud instead)"
        )

    def col(k: str) -> Tensor:  # a copy: with uint8 properties (OpenGaussian's red/green/blue) rows are unaligned
        return torch.from_numpy(np.ascontiguousarray(v[k], dtype=np.float32))

    rest_names = sorted((k for k in names if k.startswith("f_rest_")), key=lambda k: int(k.split("_")[-1]))
    n = len(v.data)
    if len(rest_names) % 3:
        raise GaussianFileError(f"{path}: {len(rest_names)} f_rest columns is not a multiple of 3")
    rest = torch.stack([col(k) for k in rest_names], -1) if rest_names else torch.zeros(n, 0)
    out = {
        "means": torch.stack([col("x"), col("y"), col("z")], -1),
        "features_dc": torch.stack([col(f"f_dc_{i}") for i in range(3)], -1),
        "features_rest": rest.reshape(n, 3, -1).transpose(1, 2).contiguous(),
        "opacities": col("opacity")[:, None],
        "scales": torch.stack([col(f"scale_{i}") for i in range(3)], -1),
        "quats": torch.stack([col(f"rot_{i}") for i in range(4)], -1),
    }
    known = set(need) | set(rest_names) | {"nx", "ny", "nz"}
    for k in names:
        if k not in known:
            out[k] = torch.from_numpy(np.ascontiguousarray(v[k]))
    check_finite_gaussians(out, path)
    return out


def check_finite_gaussians(params: Mapping[str, Tensor], source: Path) -> None:
    """Raise :class:`GaussianFileError` naming the file, the parameter and the first Gaussian when a
    per-Gaussian parameter holds NaN or infinite values (they would poison every render)."""
    for k in GAUSSIAN_KEYS:
        value = params.get(k)
        if value is None or not torch.is_floating_point(value) or value.numel() == 0:
            continue
        bad = ~torch.isfinite(value.reshape(value.shape[0], -1)).all(dim=1)
        if bool(bad.any()):
            rows = torch.nonzero(bad).squeeze(1)
            raise GaussianFileError(
                f"{source}: {k} of Gaussian {int(rows[0])} holds NaN or infinite values ({rows.numel()} of "
                f"{value.shape[0]} Gaussians): the training that wrote it diverged; use an earlier checkpoint "
                "or retrain"
            )


def read_splatfacto_checkpoint(path: Path) -> Dict[str, Tensor]:
    """Gaussian parameters of a nerfstudio splatfacto (or openinsgaussian) ``.ckpt``."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)["pipeline"]
    except Exception as err:
        raise GaussianFileError(f"{path} is not a readable nerfstudio checkpoint ({err})") from err
    out = {}
    for k in GAUSSIAN_KEYS:
        key = next((s for s in (f"_model.gauss_params.{k}", f"model.gauss_params.{k}") if s in state), None)
        if key is None:
            raise GaussianFileError(f"{path} holds no Gaussians (no gauss_params.{k}): is it a splatfacto checkpoint?")
        out[k] = state[key].float()
    check_finite_gaussians(out, path)
    return out


def load_gaussians(path: Path) -> Dict[str, Tensor]:
    """Pretrained Gaussians from a 3DGS ``.ply`` or a splatfacto ``.ckpt``."""
    path = Path(path)
    if path.suffix.lower() == ".ply":
        return read_3dgs_ply(path)
    if path.suffix.lower() == ".ckpt":
        return read_splatfacto_checkpoint(path)
    raise GaussianFileError(f"{path}: pretrained Gaussians must be a 3DGS .ply or a nerfstudio .ckpt")


def quat_multiply(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product of wxyz quaternions. [..., 4] x [..., 4] -> [..., 4]"""
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def rotmat_to_quat(R: Tensor) -> Tensor:
    """A proper rotation matrix [3, 3] as a wxyz unit quaternion [4]."""
    R = R.double()
    t = torch.trace(R)
    if t > 0:
        s = torch.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(torch.argmax(torch.diagonal(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = torch.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [None] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[i + 1] = 0.25 * s
        q[j + 1] = (R[j, i] + R[i, j]) / s
        q[k + 1] = (R[k, i] + R[i, k]) / s
    return torch.stack([torch.as_tensor(x, dtype=torch.float64) for x in q]).float()


def sh_rotation(R: Tensor, degree: int) -> Tensor:
    """The linear map [K, K] taking SH coefficients of a function to those of the function rotated by R.

    SH bands are closed under rotation, so each band's (2l+1) x (2l+1) block is found exactly by
    least squares on random directions: if f(d) = sum c_i Y_i(d), then the rotated function
    g(d) = f(R^T d) has coefficients D c with Y(R^T d) = Y(d) D.
    """
    K = (degree + 1) ** 2
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(4 * K + 16, 3, generator=g, dtype=torch.float64), dim=-1)
    A = sh_bases(degree, dirs)  # [M, K]
    B = sh_bases(degree, dirs @ R.double())  # rows: Y(R^T d)
    D = torch.zeros(K, K, dtype=torch.float64)
    for l in range(degree + 1):
        s = slice(l * l, (l + 1) ** 2)
        D[s, s] = torch.linalg.lstsq(A[:, s], B[:, s]).solution
    return D.float()


def transform_gaussians(params: Mapping[str, Tensor], transform: Tensor, scale: float) -> Dict[str, Tensor]:
    """Bring Gaussians from a world frame into nerfstudio's dataparser frame.

    x' = scale * (R x + t) for the dataparser's ``transform`` [3, 4] (R a rotation) and
    ``scale``: orientations rotate with R, sizes grow by ``scale``, and view-dependent colour
    (SH bands >= 1) is rotated exactly.

    Args:
        params: splatfacto-convention tensors.
        transform: [3, 4] (or [4, 4]) rigid transform.
        scale: the dataparser's scale factor.
    """
    T = transform[:3, :4].double()
    U, _, Vh = torch.linalg.svd(T[:, :3])
    R = U @ Vh  # nearest rotation; nerfstudio's orientation transforms are rotations
    if torch.det(R) < 0:
        raise GaussianFileError("the dataparser transform is a reflection; Gaussians cannot be transformed by it")
    out = dict(params)
    out["means"] = (scale * (params["means"].double() @ R.T + T[:, 3])).float()
    out["scales"] = params["scales"] + float(np.log(scale))
    out["quats"] = quat_multiply(rotmat_to_quat(R).expand_as(params["quats"]), params["quats"])
    K = params["features_rest"].shape[1] + 1
    degree = int(round(K**0.5)) - 1
    if degree > 0:
        D = sh_rotation(R.float(), degree)
        coeffs = torch.cat([params["features_dc"][:, None, :], params["features_rest"]], 1)  # [N, K, 3]
        rotated = torch.einsum("ij,njc->nic", D, coeffs)
        out["features_rest"] = rotated[:, 1:].contiguous()
    return out


def untransform_gaussians(params: Mapping[str, Tensor], transform: Tensor, scale: float) -> Dict[str, Tensor]:
    """The inverse of :func:`transform_gaussians` (dataparser frame back to the world frame)."""
    T = transform[:3, :4].double()
    U, _, Vh = torch.linalg.svd(T[:, :3])
    R = U @ Vh
    inv = torch.cat([R.T, (-R.T @ T[:, 3:4])], 1)  # x = R^T x' - R^T t
    p = dict(params)
    p["means"] = params["means"] / scale
    p["scales"] = params["scales"] - float(np.log(scale))
    return transform_gaussians(p, inv.float(), 1.0)
