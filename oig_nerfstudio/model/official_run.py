"""Starting from an official run: OpenGaussian's or OpenInsGaussian's trained Gaussians and two-level codebook.

The official OpenInsGaussian results start from OpenGaussian's trained runs (``scripts/train_lerf.sh`` passes
``--start_checkpoint .../chkpnt70000.pth``; docs/fidelity.md rows 8.1, 8.3): stages 0-2 (3DGS, instance
features, both codebook levels) are OpenGaussian's, and only the language binding (stage 3) and the
evaluation run on top. ``--pipeline.model.official-run <run folder>`` does the same here: the Gaussians, their
continuous instance features and the codebook's root and leaf assignments and centres are read from the run,
every training stage is skipped, and the pipeline binds language (association + attention aggregation) with
this package's code at its only step.

What the official code writes (``train.py`` ``save_kmeans`` and the checkpoint save, ``scene/gaussian_model.py``
``capture`` / ``save_ply``, ``utils/opengs_utlis.py`` ``load_code_book``), for the iteration ``N`` saved::

    <run>/chkpnt<N>.pth                 torch.save((GaussianModel.capture(), N)): a 14-tuple (active_sh_degree,
                                        _xyz, _features_dc [N,1,3], _features_rest [N,15,3], _scaling (log),
                                        _rotation (wxyz), _opacity (logit), _ins_feat (continuous, unnormalised),
                                        _ins_feat_q, max_radii2D, xyz_gradient_accum, denom, optimizer state,
                                        spatial_lr_scale); a plain 3DGS checkpoint is the 12-tuple without the
                                        two instance-feature entries
    <run>/point_cloud/iteration_<N>/
        point_cloud.ply                 x y z nx ny nz, ins_feat_r ins_feat_g ins_feat_b ins_feat_r2 ins_feat_g2
                                        ins_feat_b2, f_dc_0..2, f_rest_0..44, opacity, scale_0..2, rot_0..3 (float)
                                        and red green blue (uint8, a visualisation); once the coarse stage has
                                        started, the ins_feat_* columns hold the QUANTISED features
                                        (save_ply(save_q=["ins_feat"]))
        root_code_book/                 the coarse level
            kmeans_centers.pth          {"ins_feat": [k1, 9]}: [raw feature (6), pos_weight * xyz (COLMAP units)]
            kmeans_inds.bin             every Gaussian's root id in n_bits bits, most significant bit first,
                                        the bit string zero-padded to whole bytes
            kmeans_args.npy             np.save of {"params": ["ins_feat"], "n_bits": ceil(log2(N)),
                                        "total_len": N * n_bits} (a pickled object array)
        leaf_code_book/                 the fine level, the same three files: centres [k1 * k2 + 1, 6], ids
                                        root * k2 + slot; k1 * k2 is the dummy leaf of a Gaussian whose root the
                                        fine stage never reassigned
    <run>/cluster_lang.npz              stage 3's result (leaf_feat, leaf_score, occu_count, leaf_ind): not read,
                                        the language is bound again here

The continuous features, which the official association renders (``origin_feat=True``), are only in the
checkpoint; without one the point cloud's features are used, with a warning when they are the quantised
ones. The Gaussians live in the COLMAP frame and units; they are brought into nerfstudio's frame with the
dataparser's transform (:func:`~oig_nerfstudio.model.gaussian_io.transform_gaussians`), as
``--pipeline.model.pretrained-gaussians`` does for a .ply. The root centres stay in COLMAP units, which is
this package's coarse space (``codebook_position_units = "source"``). k2 is the leaf codebook's size over k1;
leaves are numbered compactly by :class:`~oig_nerfstudio.model.codebook.TwoLevelCodebook` and keep the
official numbering root * k2 + slot where a rule needs it (the query's leaf-number condition).

Example::

    run = read_official_run(Path("output/figurines"))      # the latest iteration with a leaf codebook
    book = official_codebook(run, pos_weight=0.5)
"""

from __future__ import annotations

import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor
from torch.nn import Parameter

from nerfstudio.models.splatfacto import num_sh_bases
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.model.codebook import TwoLevelCodebook
from oig_nerfstudio.model.gaussian_io import GaussianFileError, check_finite_gaussians, read_3dgs_ply, transform_gaussians
from oig_nerfstudio.model.kmeans import SegmentedKMeansResult

INS_FEAT_COLUMNS = ("ins_feat_r", "ins_feat_g", "ins_feat_b", "ins_feat_r2", "ins_feat_g2", "ins_feat_b2")
"""The point cloud's instance-feature properties, in feature order (``GaussianModel.construct_list_of_attributes``)."""
CHECKPOINT_FIELDS = 14
"""Entries of ``GaussianModel.capture()`` with the instance features (a plain 3DGS capture has 12)."""
FEATURE_DIM = 6
"""The official instance-feature dimension."""
POSITION_WEIGHT_TOLERANCE = 0.05
"""Relative difference between the configured and the run's pos_weight above which a warning is given."""


class OfficialRunError(ValueError):
    """An official run that cannot be read; the message names the file and what to do."""


@dataclass
class OfficialRun:
    """One saved iteration of an official run, as read (COLMAP frame, splatfacto's parameter conventions)."""

    run_dir: Path
    """The run folder (holding point_cloud/ and the chkpnt*.pth files)."""
    iteration: int
    """The iteration read (point_cloud/iteration_<N>)."""
    params: Dict[str, Tensor]
    """means [N, 3], scales [N, 3] (log), quats [N, 4] (wxyz), features_dc [N, 3], features_rest [N, K-1, 3],
    opacities [N, 1] (logit), in the COLMAP frame."""
    ins_feat: Tensor
    """Instance feature of every Gaussian, unnormalised. [N, 6]"""
    feature_source: str
    """Where the features and Gaussians came from: "checkpoint" (continuous features) or "point_cloud"."""
    root_ids: Tensor
    """Root of every Gaussian. [N] int64"""
    root_centers: Tensor
    """Root centres [raw feature, pos_weight * xyz]. [k1, 9]"""
    leaf_ids: Tensor
    """Official leaf of every Gaussian, root * k2 + slot (k1 * k2: the dummy leaf). [N] int64"""
    leaf_centers: Tensor
    """Leaf centres, the dummy one last. [k1 * k2 + 1, 6]"""

    @property
    def num_points(self) -> int:
        """N, the number of Gaussians."""
        return int(self.ins_feat.shape[0])

    @property
    def num_roots(self) -> int:
        """k1."""
        return int(self.root_centers.shape[0])

    @property
    def slots_per_root(self) -> int:
        """k2: the leaf codebook holds k1 * k2 centres and the dummy one."""
        return (int(self.leaf_centers.shape[0]) - 1) // self.num_roots


# --------------------------------------------------------------------------------------------
# the codebook files
# --------------------------------------------------------------------------------------------
class _ArgsUnpickler(pickle.Unpickler):
    """Unpickles what ``np.save`` writes for a dict (an object array) and nothing else: no code runs."""

    ALLOWED = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
               ("numpy", "ndarray"), ("numpy", "dtype")}

    def find_class(self, module: str, name: str):
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        if name == "_reconstruct":
            return np.ndarray.__reduce__(np.zeros(()))[0]  # numpy's own reconstructor, whatever its module
        return getattr(np, name)


def read_kmeans_args(path: Path) -> Dict:
    """``kmeans_args.npy``: ``{"params": [...], "n_bits": int, "total_len": int}``, read without running code."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            header = np.lib.format.read_array_header_1_0(f) if version == (1, 0) else np.lib.format.read_array_header_2_0(f)
            if header[2] != np.dtype(object):
                raise OfficialRunError(f"{path}: expected the pickled dict np.save writes, got a {header[2]} array")
            value = _ArgsUnpickler(f).load()
    except OfficialRunError:
        raise
    except Exception as err:
        raise OfficialRunError(f"{path} is not the codebook's kmeans_args.npy ({err})") from err
    args = value.item() if isinstance(value, np.ndarray) and value.shape == () else value
    if not isinstance(args, dict) or not {"params", "n_bits", "total_len"} <= set(args):
        raise OfficialRunError(f"{path}: expected a dict with params, n_bits and total_len, got {args!r:.200}")
    return args


def read_cluster_ids(path: Path, n_bits: int, total_len: int) -> np.ndarray:
    """The ids of ``kmeans_inds.bin``: ``total_len`` bits, ``n_bits`` per id, most significant first. [total_len / n_bits]"""
    path = Path(path)
    if n_bits < 1 or total_len % n_bits:
        raise OfficialRunError(f"{path}: total_len {total_len} is not a multiple of n_bits {n_bits}")
    bits = np.unpackbits(np.fromfile(path, dtype=np.uint8))
    if bits.size < total_len or bits.size - total_len >= 8:
        raise OfficialRunError(
            f"{path} holds {bits.size} bits, but kmeans_args.npy describes {total_len}: the files belong to "
            "different saves; copy the iteration's folder again"
        )
    weights = np.left_shift(np.int64(1), np.arange(n_bits - 1, -1, -1, dtype=np.int64))
    return bits[:total_len].reshape(-1, n_bits).astype(np.int64) @ weights


def read_codebook(folder: Path, num_points: int) -> Tuple[Tensor, Tensor]:
    """One level of a saved codebook (``root_code_book/`` or ``leaf_code_book/``).

    Args:
        folder: the level's folder, holding kmeans_centers.pth, kmeans_inds.bin and kmeans_args.npy.
        num_points: N, the Gaussians of the same iteration.

    Returns:
        The centres [K, D] (float32, CPU) and every Gaussian's id [N] (int64).
    """
    folder = Path(folder)
    files = {name: folder / name for name in ("kmeans_centers.pth", "kmeans_inds.bin", "kmeans_args.npy")}
    missing = [name for name, p in files.items() if not p.is_file()]
    if missing:
        raise OfficialRunError(f"{folder} lacks {', '.join(missing)}: it is not a complete codebook folder of an "
                               "official run (train.py save_kmeans writes all three)")
    try:
        centers = torch.load(files["kmeans_centers.pth"], map_location="cpu", weights_only=True)
    except Exception as err:
        raise OfficialRunError(f"{files['kmeans_centers.pth']} could not be read ({err})") from err
    if not isinstance(centers, dict) or not isinstance(centers.get("ins_feat"), Tensor):
        raise OfficialRunError(f"{files['kmeans_centers.pth']}: expected {{'ins_feat': centres}}, got {type(centers).__name__}")
    args = read_kmeans_args(files["kmeans_args.npy"])
    params = list(args["params"])
    if "ins_feat" not in params:
        raise OfficialRunError(f"{files['kmeans_args.npy']}: no 'ins_feat' among its params {params}")
    ids = read_cluster_ids(files["kmeans_inds.bin"], int(args["n_bits"]), int(args["total_len"]))
    if ids.size != len(params) * num_points:
        raise OfficialRunError(
            f"{folder}: the codebook assigns {ids.size // max(1, len(params))} Gaussians, the point cloud holds "
            f"{num_points}: the codebook and the Gaussians come from different iterations"
        )
    ids = ids.reshape(len(params), num_points)[params.index("ins_feat")]
    c = centers["ins_feat"].detach().float().cpu()
    if c.dim() != 2 or c.shape[0] < 1:
        raise OfficialRunError(f"{files['kmeans_centers.pth']}: centres must be [K, D], got {tuple(c.shape)}")
    return c, torch.from_numpy(ids)


# --------------------------------------------------------------------------------------------
# the Gaussians
# --------------------------------------------------------------------------------------------
def read_official_checkpoint(path: Path) -> Tuple[Dict[str, Tensor], Tensor]:
    """Gaussians (splatfacto's conventions, COLMAP frame) and continuous instance features of a ``chkpnt<N>.pth``."""
    path = Path(path)
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise OfficialRunError(f"{path} could not be read as an OpenGaussian checkpoint ({err})") from err
    if not (isinstance(saved, (tuple, list)) and len(saved) == 2 and isinstance(saved[0], (tuple, list))):
        raise OfficialRunError(f"{path}: expected (GaussianModel.capture(), iteration), as OpenGaussian's train.py saves")
    capture = saved[0]
    if len(capture) == CHECKPOINT_FIELDS - 2:
        raise OfficialRunError(
            f"{path} is a plain 3DGS checkpoint (no instance features): it is where an OpenGaussian run starts, "
            "not its output; train from its point cloud with --pipeline.model.pretrained-gaussians <point_cloud.ply>"
        )
    if len(capture) != CHECKPOINT_FIELDS:
        raise OfficialRunError(f"{path}: a capture of {len(capture)} entries, expected OpenGaussian's {CHECKPOINT_FIELDS}")
    xyz, f_dc, f_rest, scaling, rotation, opacity, ins_feat = (capture[i] for i in range(1, 8))
    tensors = [xyz, f_dc, f_rest, scaling, rotation, opacity, ins_feat]
    if not all(isinstance(t, Tensor) for t in tensors):
        raise OfficialRunError(f"{path}: entries 1-7 of the capture must be tensors")
    n = xyz.shape[0]
    shapes = {"_xyz": (xyz, (n, 3)), "_features_dc": (f_dc, (n, 1, 3)), "_scaling": (scaling, (n, 3)),
              "_rotation": (rotation, (n, 4)), "_opacity": (opacity, (n, 1))}
    for name, (t, shape) in shapes.items():
        if tuple(t.shape) != shape:
            raise OfficialRunError(f"{path}: {name} has shape {tuple(t.shape)}, expected {shape}")
    if f_rest.dim() != 3 or f_rest.shape[0] != n or f_rest.shape[2] != 3:
        raise OfficialRunError(f"{path}: _features_rest has shape {tuple(f_rest.shape)}, expected [{n}, K - 1, 3]")
    _check_features(ins_feat, n, f"{path}: _ins_feat")
    params = {
        "means": xyz.detach().float(),
        "features_dc": f_dc.detach().float()[:, 0, :],
        "features_rest": f_rest.detach().float(),
        "scales": scaling.detach().float(),
        "quats": rotation.detach().float(),
        "opacities": opacity.detach().float(),
    }
    check_finite_gaussians(params, path)
    return params, ins_feat.detach().float()


def read_official_point_cloud(path: Path) -> Tuple[Dict[str, Tensor], Tensor]:
    """Gaussians (COLMAP frame) and instance features of an official ``point_cloud.ply``."""
    path = Path(path)
    try:
        cols = read_3dgs_ply(path)
    except GaussianFileError as err:
        raise OfficialRunError(str(err)) from err
    missing = [c for c in INS_FEAT_COLUMNS if c not in cols]
    if missing:
        raise OfficialRunError(f"{path} lacks {', '.join(missing)}: it is a 3DGS point cloud without OpenGaussian's "
                               "instance features (use --pipeline.model.pretrained-gaussians for it)")
    feat = torch.stack([cols[c].float() for c in INS_FEAT_COLUMNS], dim=-1)
    _check_features(feat, cols["means"].shape[0], f"{path}: ins_feat_*")
    return {k: cols[k] for k in ("means", "features_dc", "features_rest", "scales", "quats", "opacities")}, feat


def _check_features(feat: Tensor, n: int, what: str) -> None:
    if feat.dim() != 2 or tuple(feat.shape) != (n, FEATURE_DIM):
        raise OfficialRunError(f"{what} has shape {tuple(feat.shape)}, expected [{n}, {FEATURE_DIM}] (the official 6-D feature)")
    bad = ~torch.isfinite(feat).all(dim=1)
    if bool(bad.any()):
        raise OfficialRunError(f"{what}: {int(bad.sum())} of {n} Gaussians hold NaN or infinite instance features")


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------
_ITERATION = re.compile(r"^iteration_(\d+)$")


def _iterations(point_cloud: Path) -> List[Tuple[int, Path]]:
    found = []
    for d in point_cloud.iterdir() if point_cloud.is_dir() else ():
        m = _ITERATION.match(d.name)
        if m and d.is_dir():
            found.append((int(m.group(1)), d))
    return sorted(found)


def locate_iteration(path: Path) -> Tuple[Path, int, Path]:
    """The run folder, the iteration and its ``point_cloud/iteration_<N>`` folder an ``official_run`` path names.

    ``path`` is a run folder (its latest iteration with a leaf codebook is used) or one of its
    ``point_cloud/iteration_<N>`` folders.
    """
    path = Path(path)
    if not path.exists():
        raise OfficialRunError(f"official run {path} does not exist: pass the output folder of an OpenGaussian / "
                               "OpenInsGaussian training (the one holding point_cloud/ and chkpnt<N>.pth)")
    m = _ITERATION.match(path.name)
    if m and path.is_dir():
        it_dir, iteration = path, int(m.group(1))
        run_dir = path.parent.parent
    else:
        iterations = _iterations(path / "point_cloud")
        if not iterations:
            raise OfficialRunError(f"{path} holds no point_cloud/iteration_<N>/ folder: it is not the output folder of "
                                   "an OpenGaussian / OpenInsGaussian training")
        complete = [(i, d) for i, d in iterations if (d / "leaf_code_book").is_dir()]
        if not complete:
            names = ", ".join(d.name for _, d in iterations)
            raise OfficialRunError(f"{path}/point_cloud has {names} but none with a leaf_code_book/: the run stopped "
                                   "before its fine codebook stage; its language cannot be bound")
        iteration, it_dir = complete[-1]
        run_dir = path
    for level in ("root_code_book", "leaf_code_book"):
        if not (it_dir / level).is_dir():
            raise OfficialRunError(f"{it_dir} has no {level}/: both codebook levels are needed (the fine stage saves them)")
    return run_dir, iteration, it_dir


def read_official_run(path: Path) -> OfficialRun:
    """Read one iteration of an official run (see the module docstring); raises :class:`OfficialRunError`."""
    run_dir, iteration, it_dir = locate_iteration(path)
    checkpoint = run_dir / f"chkpnt{iteration}.pth"
    ply = it_dir / "point_cloud.ply"
    if checkpoint.is_file():
        params, feat = read_official_checkpoint(checkpoint)
        source = "checkpoint"
    elif ply.is_file():
        params, feat = read_official_point_cloud(ply)
        source = "point_cloud"
    else:
        raise OfficialRunError(f"{run_dir} has neither chkpnt{iteration}.pth nor {ply.relative_to(run_dir)}: the "
                               f"Gaussians of iteration {iteration} are missing")
    n = feat.shape[0]
    root_centers, root_ids = read_codebook(it_dir / "root_code_book", n)
    leaf_centers, leaf_ids = read_codebook(it_dir / "leaf_code_book", n)
    run = OfficialRun(run_dir, iteration, params, feat, source, root_ids, root_centers, leaf_ids, leaf_centers)
    _check_codebook(run, it_dir)
    if source == "point_cloud" and _quantised(run):
        warnings.warn(
            f"{ply} holds the quantised instance features (every Gaussian's equals its leaf centre: OpenGaussian "
            f"saves those once the codebook stages start), and no chkpnt{iteration}.pth is beside it: the association "
            "runs on them, where the official one renders the continuous features of the checkpoint",
            RuntimeWarning, stacklevel=2,
        )
    return run


def _check_codebook(run: OfficialRun, it_dir: Path) -> None:
    k1, n_leaves = run.num_roots, int(run.leaf_centers.shape[0])
    if tuple(run.root_centers.shape) != (k1, FEATURE_DIM + 3):
        raise OfficialRunError(f"{it_dir}/root_code_book: centres of shape {tuple(run.root_centers.shape)}, expected "
                               f"[k1, {FEATURE_DIM + 3}] (feature and position)")
    if run.leaf_centers.shape[1] != FEATURE_DIM or n_leaves < k1 + 1 or (n_leaves - 1) % k1:
        raise OfficialRunError(f"{it_dir}/leaf_code_book: centres of shape {tuple(run.leaf_centers.shape)}, expected "
                               f"[k1 * k2 + 1, {FEATURE_DIM}] with k1 = {k1} roots")
    k2 = run.slots_per_root
    if int(run.root_ids.max()) >= k1:
        raise OfficialRunError(f"{it_dir}/root_code_book assigns root {int(run.root_ids.max())}, but has {k1} centres")
    if int(run.leaf_ids.max()) > k1 * k2:
        raise OfficialRunError(f"{it_dir}/leaf_code_book assigns leaf {int(run.leaf_ids.max())}, but has {k1 * k2 + 1} centres")
    dummy = run.leaf_ids == k1 * k2
    if bool(dummy.any()):
        roots = torch.unique(run.root_ids[dummy]).tolist()
        raise OfficialRunError(
            f"{int(dummy.sum())} Gaussians of {it_dir} are on the dummy leaf {k1 * k2}: the fine stage never reassigned "
            f"root(s) {roots[:10]}{' ...' if len(roots) > 10 else ''} (it visits one root every 300 steps); use an "
            "iteration after the whole fine stage (OpenGaussian's last)"
        )
    wrong = (run.leaf_ids // k2) != run.root_ids
    if bool(wrong.any()):
        raise OfficialRunError(f"{int(wrong.sum())} Gaussians of {it_dir} have a leaf outside their root (leaf // {k2} "
                               "!= root): the two codebook folders come from different saves")


def _quantised(run: OfficialRun) -> bool:
    """Whether every Gaussian's feature equals its leaf centre (the point cloud's quantised features)."""
    return bool(torch.allclose(run.ins_feat, run.leaf_centers[run.leaf_ids], atol=1e-6, rtol=0.0))


def estimate_position_weight(run: OfficialRun) -> Optional[float]:
    """The pos_weight the roots were clustered with: least squares of the centres' position part against their
    members' mean position (None when no root has members or the positions are all 0)."""
    k1 = run.num_roots
    xyz = run.params["means"].double()
    counts = torch.bincount(run.root_ids, minlength=k1).double()
    sums = torch.zeros(k1, 3, dtype=torch.float64).index_add_(0, run.root_ids, xyz)
    used = counts > 0
    mean = sums[used] / counts[used, None]
    denom = float((mean * mean).sum())
    if denom <= 0:
        return None
    return float((run.root_centers[used, FEATURE_DIM:].double() * mean).sum()) / denom


def official_codebook(run: OfficialRun, pos_weight: float) -> TwoLevelCodebook:
    """The run's two codebook levels as a :class:`TwoLevelCodebook` (raw feature space, COLMAP-unit positions)."""
    k1, k2 = run.num_roots, run.slots_per_root
    slot = run.leaf_ids % k2
    valid = torch.zeros(k1, k2, dtype=torch.bool)
    valid[run.root_ids, slot] = True  # a slot holds a leaf when a Gaussian sits on it
    fine_centers = run.leaf_centers[: k1 * k2].reshape(k1, k2, FEATURE_DIM).clone()
    fine_centers[~valid] = 0.0
    book = TwoLevelCodebook(coarse_centers=run.root_centers.clone(), coarse_ids=run.root_ids.clone(),
                            feature_dim=FEATURE_DIM, pos_weight=float(pos_weight), feature_space="raw")
    return book.with_fine(SegmentedKMeansResult(fine_centers, slot, valid))


def _fit_sh(rest: Tensor, dim_sh: int) -> Tensor:
    """SH bands above 0 padded with zeros or cut to ``dim_sh`` coefficients. [N, dim_sh - 1, 3]"""
    out = torch.zeros(rest.shape[0], dim_sh - 1, 3)
    m = min(rest.shape[1] + 1, dim_sh) - 1
    out[:, :m] = rest[:, :m]
    return out


# --------------------------------------------------------------------------------------------
# into the model
# --------------------------------------------------------------------------------------------
def load_official_run(model, path: Path) -> Dict:
    """Replace a model's Gaussians, instance features and codebook by an official run's.

    Args:
        model: an :class:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModel` built on the run's scene
            (its dataparser transform brings the COLMAP frame into nerfstudio's).
        path: the run folder or one of its ``point_cloud/iteration_<N>`` folders.

    Returns:
        A summary (iteration, Gaussians, roots, leaves, feature source), also logged.
    """
    cfg = model.config
    if getattr(cfg, "pretrained_gaussians", None) is not None:
        raise OfficialRunError("--pipeline.model.pretrained-gaussians and --pipeline.model.official-run are both given: "
                               "an official run brings its own Gaussians; drop one")
    if int(cfg.instance_feature_dim) != FEATURE_DIM:
        raise OfficialRunError(f"an official run has {FEATURE_DIM}-D instance features; the model is configured with "
                               f"--pipeline.model.instance-feature-dim {cfg.instance_feature_dim}")
    meta = model.kwargs.get("metadata") or {}
    if "dataparser_transform" not in meta:
        raise OfficialRunError("an official run's Gaussians (COLMAP frame) need the dataparser transform to come into the "
                               "training frame: use the openinsgaussian datamanager (oig dataparser)")
    run = read_official_run(Path(path))
    params = transform_gaussians(run.params, meta["dataparser_transform"], float(meta["dataparser_scale"]))
    params["features_rest"] = _fit_sh(params["features_rest"], num_sh_bases(cfg.sh_degree))
    params["ins_feat"] = run.ins_feat
    device = model.device
    for name, value in params.items():
        model.gauss_params[name] = Parameter(value.float().contiguous().to(device))
    estimate = estimate_position_weight(run)
    pos_weight = float(cfg.position_weight)
    if estimate is not None and abs(estimate - pos_weight) > POSITION_WEIGHT_TOLERANCE * max(abs(pos_weight), 1e-6):
        warnings.warn(
            f"the official run's root centres were clustered with pos_weight about {estimate:.3g}, the model is configured "
            f"with {pos_weight:g}: check --pipeline.model.scene-preset (it sets the scene's other settings too)",
            RuntimeWarning, stacklevel=2,
        )
    model.codebook = official_codebook(run, pos_weight).to(device)
    info = {"official_run": str(run.run_dir), "iteration": run.iteration, "num_gaussians": run.num_points,
            "num_roots": run.num_roots, "slots_per_root": run.slots_per_root,
            "num_leaves": int(model.codebook.num_leaves), "features": run.feature_source}
    CONSOLE.log(f"Official run {run.run_dir}, iteration {run.iteration}: {run.num_points} Gaussians and "
                f"{'continuous' if run.feature_source == 'checkpoint' else 'point-cloud'} instance features, "
                f"{run.num_roots} roots x {run.slots_per_root} leaf slots ({model.codebook.num_leaves} leaves in use); "
                "every training stage is skipped, language is bound at the only step")
    return info


__all__ = [
    "INS_FEAT_COLUMNS",
    "OfficialRun",
    "OfficialRunError",
    "estimate_position_weight",
    "load_official_run",
    "locate_iteration",
    "official_codebook",
    "read_cluster_ids",
    "read_codebook",
    "read_kmeans_args",
    "read_official_checkpoint",
    "read_official_point_cloud",
    "read_official_run",
]
