"""Tests of oig_nerfstudio.model.gaussian_io: pretrained Gaussians read back, with NaN or infinite values refused."""

from __future__ import annotations

import pytest
import torch

from oig_nerfstudio.model.gaussian_io import GaussianFileError, load_gaussians, write_3dgs_ply


def _params(n: int = 6):
    g = torch.Generator().manual_seed(0)
    return {
        "means": torch.randn(n, 3, generator=g), "scales": torch.randn(n, 3, generator=g) - 3,
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1),
        "features_dc": torch.randn(n, 3, generator=g), "features_rest": torch.randn(n, 3, 3, generator=g),
        "opacities": torch.randn(n, 1, generator=g),
    }


def test_ply_round_trip_and_non_finite_values_named(tmp_path):
    path = tmp_path / "good.ply"
    write_3dgs_ply(path, _params())
    torch.testing.assert_close(load_gaussians(path)["features_rest"], _params()["features_rest"])
    for key, value in (("opacities", float("nan")), ("features_rest", float("inf"))):
        bad = _params()
        bad[key].view(6, -1)[3, -1] = value
        path = tmp_path / f"bad_{key}.ply"
        write_3dgs_ply(path, bad)
        with pytest.raises(GaussianFileError, match=rf"bad_{key}\.ply: {key} of Gaussian 3 holds NaN or infinite"):
            load_gaussians(path)


def test_checkpoint_with_non_finite_values_named(tmp_path):
    params = _params()
    path = tmp_path / "step-000100.ckpt"
    torch.save({"pipeline": {f"_model.gauss_params.{k}": v for k, v in params.items()}}, path)
    torch.testing.assert_close(load_gaussians(path)["means"], params["means"])
    params["means"][5, 0] = float("-inf")
    torch.save({"pipeline": {f"_model.gauss_params.{k}": v for k, v in params.items()}}, path)
    with pytest.raises(GaussianFileError, match=r"step-000100\.ckpt: means of Gaussian 5 holds NaN or infinite"):
        load_gaussians(path)


def test_ply_with_uint8_properties_reads(tmp_path):
    """OpenGaussian's point clouds end with red/green/blue uint8 properties: the float columns then sit at
    unaligned offsets of each row, and still read."""
    import numpy as np
    from plyfile import PlyData, PlyElement

    path = tmp_path / "coloured.ply"
    write_3dgs_ply(path, _params())
    v = PlyData.read(str(path))["vertex"].data
    dtype = v.dtype.descr + [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(v), dtype=dtype)
    for name in v.dtype.names:
        data[name] = v[name]
    data["red"] = np.arange(6, dtype=np.uint8)
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    got = load_gaussians(path)
    torch.testing.assert_close(got["means"], _params()["means"])
    assert got["red"].tolist() == list(range(6))
