"""A writer of official OpenGaussian / OpenInsGaussian run folders, for the tests of the reader.

Written from the official code's save functions (``train.py`` ``save_kmeans`` and its checkpoint save,
``scene/gaussian_model.py`` ``capture`` / ``save_ply`` / ``construct_list_of_attributes``): the same files,
names, property order, dtypes and bit layout, from known Gaussians and a known codebook. Kept apart from
the reader (oig_nerfstudio/model/official_run.py) so that a mistake in one shows up against the other, and
pinned by a hand-computed byte string in tests/test_official_run.py.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, Optional

import numpy as np
import torch
from torch import Tensor

INS_FEAT_NAMES = ["ins_feat_r", "ins_feat_g", "ins_feat_b", "ins_feat_r2", "ins_feat_g2", "ins_feat_b2"]


def index_bits(num_points: int) -> int:
    """``save_kmeans``'s ``n_bits``: ceil(log2(len(cls_ids))), the number of Gaussians (not of clusters)."""
    return int(math.ceil(math.log2(num_points)))


def write_indices(path: Path, ids: np.ndarray, n_bits: int) -> None:
    """``kmeans_inds.bin``: each id in ``n_bits`` bits, most significant first, the whole string padded with 0s."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size and int(ids.max()) >= (1 << n_bits):
        raise ValueError(f"id {int(ids.max())} does not fit in {n_bits} bits (the official code would truncate it)")
    bits = [(int(v) >> (n_bits - 1 - b)) & 1 for v in ids for b in range(n_bits)]
    bits += [0] * (-len(bits) % 8)
    data = bytes(int("".join(map(str, bits[i : i + 8])), 2) for i in range(0, len(bits), 8))
    Path(path).write_bytes(data)


def write_codebook(folder: Path, centers: Tensor, ids: Tensor) -> None:
    """One level's folder: kmeans_inds.bin, kmeans_args.npy, kmeans_centers.pth."""
    folder.mkdir(parents=True, exist_ok=True)
    n_bits = index_bits(int(ids.numel()))
    write_indices(folder / "kmeans_inds.bin", ids.numpy(), n_bits)
    np.save(folder / "kmeans_args.npy", {"params": ["ins_feat"], "n_bits": n_bits, "total_len": int(ids.numel()) * n_bits})
    torch.save({"ins_feat": centers.clone()}, folder / "kmeans_centers.pth")


def write_point_cloud(path: Path, params: Dict[str, Tensor], ins_feat: Tensor) -> None:
    """``save_ply``: float properties in ``construct_list_of_attributes`` order, then red/green/blue uint8."""
    from plyfile import PlyData, PlyElement

    n = params["means"].shape[0]
    f_rest = params["features_rest"].transpose(1, 2).reshape(n, -1)  # channel-major, as save_ply flattens
    cols = [params["means"], torch.zeros(n, 3), ins_feat, params["features_dc"], f_rest, params["opacities"],
            params["scales"], params["quats"]]
    names = ["x", "y", "z", "nx", "ny", "nz", *INS_FEAT_NAMES, "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(f_rest.shape[1])] + ["opacity", "scale_0", "scale_1", "scale_2"]
    names += [f"rot_{i}" for i in range(4)]
    values = torch.cat([c.reshape(n, -1).float() for c in cols], dim=1).numpy()
    vis = np.clip((ins_feat[:, :3].numpy() + 1) / 2 * 255, 0, 255).astype(np.uint8)
    dtype = [(k, "f4") for k in names] + [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(n, dtype=dtype)
    for i, k in enumerate(names):
        data[k] = values[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        data[k] = vis[:, i]
    path.parent.mkdir(parents=True, exist_ok=True)
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))


def write_checkpoint(path: Path, params: Dict[str, Tensor], ins_feat: Tensor, ins_feat_q: Tensor, iteration: int,
                     with_instance_features: bool = True) -> None:
    """``torch.save((gaussians.capture(), iteration), chkpnt<N>.pth)``: the 14-tuple (or 3DGS's 12-tuple)."""
    n = params["means"].shape[0]
    p = {
        "xyz": torch.nn.Parameter(params["means"].clone()),
        "f_dc": torch.nn.Parameter(params["features_dc"][:, None, :].clone()),
        "f_rest": torch.nn.Parameter(params["features_rest"].clone()),
        "scaling": torch.nn.Parameter(params["scales"].clone()),
        "rotation": torch.nn.Parameter(params["quats"].clone()),
        "opacity": torch.nn.Parameter(params["opacities"].clone()),
        "ins_feat": torch.nn.Parameter(ins_feat.clone()),
    }
    optimizer = torch.optim.Adam([{"params": [v], "lr": 0.001, "name": k} for k, v in p.items()], lr=0.0, eps=1e-15)
    capture = [3, p["xyz"], p["f_dc"], p["f_rest"], p["scaling"], p["rotation"], p["opacity"], p["ins_feat"],
               ins_feat_q.clone(), torch.zeros(n), torch.zeros(n, 1), torch.zeros(n, 1), optimizer.state_dict(), 1.1]
    if not with_instance_features:
        del capture[7:9]
    torch.save((tuple(capture), iteration), path)


def write_official_run(run_dir: Path, iteration: int, params: Dict[str, Tensor], ins_feat: Tensor, root_ids: Tensor,
                       root_centers: Tensor, leaf_ids: Tensor, leaf_centers: Tensor, checkpoint: bool = True,
                       point_cloud: bool = True, ply_features: Optional[Tensor] = None) -> Path:
    """An official run folder for one saved iteration.

    Args:
        params: splatfacto-convention Gaussians in the COLMAP frame (features_rest [N, 15, 3]).
        ins_feat: the continuous features (the checkpoint's ``_ins_feat``). [N, 6]
        root_ids, root_centers: the coarse level, [N] and [k1, 9].
        leaf_ids, leaf_centers: the fine level, [N] (root * k2 + slot) and [k1 * k2 + 1, 6].
        ply_features: what the point cloud stores (default: the quantised features, leaf_centers[leaf_ids],
            as the official save after the coarse stage's start).
    """
    it_dir = run_dir / "point_cloud" / f"iteration_{iteration}"
    quantised = leaf_centers[leaf_ids]
    if point_cloud:
        write_point_cloud(it_dir / "point_cloud.ply", params, quantised if ply_features is None else ply_features)
    if checkpoint:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_checkpoint(run_dir / f"chkpnt{iteration}.pth", params, ins_feat, quantised, iteration)
    write_codebook(it_dir / "root_code_book", root_centers, root_ids)
    write_codebook(it_dir / "leaf_code_book", leaf_centers, leaf_ids)
    return run_dir


def random_run(n: int = 300, k1: int = 4, k2: int = 3, sh_degree: int = 3, seed: int = 0, pos_weight: float = 0.5):
    """Known Gaussians and a codebook consistent with them (every root's leaves used), COLMAP frame."""
    g = torch.Generator().manual_seed(seed)
    K = (sh_degree + 1) ** 2
    params = {
        "means": torch.randn(n, 3, generator=g) * 2.0,
        "scales": torch.randn(n, 3, generator=g) * 0.3 - 3.0,
        "quats": torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
        "features_dc": torch.randn(n, 3, generator=g),
        "features_rest": torch.randn(n, K - 1, 3, generator=g) * 0.1,
        "opacities": torch.randn(n, 1, generator=g),
    }
    ins_feat = torch.rand(n, 6, generator=g)
    root_ids = torch.arange(n) % k1
    slot = (torch.arange(n) // k1) % k2
    leaf_ids = root_ids * k2 + slot
    leaf_centers = torch.randn(k1 * k2 + 1, 6, generator=g)
    mean_xyz = torch.stack([params["means"][root_ids == r].mean(0) for r in range(k1)])
    root_centers = torch.cat([torch.randn(k1, 6, generator=g), pos_weight * mean_xyz], dim=1)
    return {"params": params, "ins_feat": ins_feat, "root_ids": root_ids, "root_centers": root_centers,
            "leaf_ids": leaf_ids, "leaf_centers": leaf_centers}
