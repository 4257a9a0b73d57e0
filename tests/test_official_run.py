"""Tests of oig_nerfstudio.model.official_run: reading an official OpenGaussian / OpenInsGaussian run folder
(written here by tests/official_format.py from known Gaussians and a known codebook), bringing it into a model,
and, slow, ns-train from such a run (no stage trains, language is bound) then ns-eval on a synthetic scene."""

import json
import pickle
import shutil
import warnings

import numpy as np
import pytest
import torch

from official_format import random_run, write_checkpoint, write_codebook, write_indices, write_official_run
from oig_nerfstudio.model import official_run as R


def _write(tmp_path, iteration=70000, **kwargs):
    run = random_run()
    write_official_run(tmp_path / "run", iteration, run["params"], run["ins_feat"], run["root_ids"],
                       run["root_centers"], run["leaf_ids"], run["leaf_centers"], **kwargs)
    return tmp_path / "run", run


def test_index_file_bit_layout_by_hand(tmp_path):
    """Ids 0..4 in 3 bits, most significant first: 000 001 010 011 100, padded with a 0 to 16 bits."""
    path = tmp_path / "kmeans_inds.bin"
    write_indices(path, np.arange(5), 3)
    assert path.read_bytes() == bytes([0b00000101, 0b00111000])
    assert R.read_cluster_ids(path, 3, 15).tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(R.OfficialRunError, match="describes 24"):
        R.read_cluster_ids(path, 3, 24)


def test_kmeans_args_are_read_without_running_code(tmp_path):
    good = tmp_path / "kmeans_args.npy"
    np.save(good, {"params": ["ins_feat"], "n_bits": 9, "total_len": 2700})
    assert R.read_kmeans_args(good) == {"params": ["ins_feat"], "n_bits": 9, "total_len": 2700}

    class Evil:
        def __reduce__(self):
            return (shutil.rmtree, (str(tmp_path / "victim"),))

    (tmp_path / "victim").mkdir()
    bad = tmp_path / "evil.npy"
    with open(bad, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump(Evil(), f)
    with pytest.raises(R.OfficialRunError, match="refusing to load"):
        R.read_kmeans_args(bad)
    assert (tmp_path / "victim").is_dir()


def test_a_run_in_the_official_format_reads_back_exactly(tmp_path):
    path, run = _write(tmp_path)
    got = R.read_official_run(path)
    assert (got.iteration, got.feature_source, got.num_points) == (70000, "checkpoint", 300)
    for k, v in run["params"].items():
        torch.testing.assert_close(got.params[k], v)
    torch.testing.assert_close(got.ins_feat, run["ins_feat"])  # the continuous features, not the ply's quantised ones
    assert torch.equal(got.root_ids, run["root_ids"]) and torch.equal(got.leaf_ids, run["leaf_ids"])
    torch.testing.assert_close(got.root_centers, run["root_centers"])
    torch.testing.assert_close(got.leaf_centers, run["leaf_centers"])
    assert (got.num_roots, got.slots_per_root) == (4, 3)
    assert R.estimate_position_weight(got) == pytest.approx(0.5, rel=1e-5)


def test_a_point_cloud_only_run_reads_the_ply_and_warns_of_quantised_features(tmp_path):
    path, run = _write(tmp_path, checkpoint=False)
    with pytest.warns(RuntimeWarning, match="quantised"):
        got = R.read_official_run(path)
    assert got.feature_source == "point_cloud"
    torch.testing.assert_close(got.ins_feat, run["leaf_centers"][run["leaf_ids"]])
    torch.testing.assert_close(got.params["features_rest"], run["params"]["features_rest"])  # channel-major f_rest
    path2, run2 = _write(tmp_path / "b", checkpoint=False, ply_features=random_run()["ins_feat"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        R.read_official_run(path2)  # continuous features in the ply (before the coarse stage): no warning


def test_codebook_keeps_the_official_leaf_numbers(tmp_path):
    path, run = _write(tmp_path)
    book = R.official_codebook(R.read_official_run(path), pos_weight=0.5)
    k2 = book.fine_centers.shape[1]
    numbers = book.leaf_to_coarse * k2 + book.leaf_to_fine
    assert torch.equal(numbers[book.leaf_ids], run["leaf_ids"])
    assert torch.equal(book.coarse_ids, run["root_ids"]) and book.feature_space == "raw"
    torch.testing.assert_close(book.leaf_features(), run["leaf_centers"][run["leaf_ids"]])
    assert int(book.fine_valid.sum()) == book.num_leaves == 12


def test_latest_iteration_with_a_leaf_codebook_or_the_one_named(tmp_path):
    path, run = _write(tmp_path, iteration=70000)
    write_codebook(path / "point_cloud" / "iteration_80000" / "root_code_book", run["root_centers"], run["root_ids"])
    (path / "point_cloud" / "iteration_30000").mkdir()
    assert R.locate_iteration(path)[1] == 70000  # 80000 has no leaf codebook
    assert R.locate_iteration(path / "point_cloud" / "iteration_70000")[:2] == (path, 70000)


def _corrupt(kind, path, run):
    it = path / "point_cloud" / "iteration_70000"
    if kind == "missing":
        return path / "nothing"
    if kind == "no_leaf_codebook":
        shutil.rmtree(it / "leaf_code_book")
    elif kind == "no_index_file":
        (it / "leaf_code_book" / "kmeans_inds.bin").unlink()
    elif kind == "other_count":
        write_codebook(it / "root_code_book", run["root_centers"], run["root_ids"][:200])
    elif kind == "five_dims":
        (path / "chkpnt70000.pth").unlink()
        ins = run["leaf_centers"][run["leaf_ids"]]
        from official_format import write_point_cloud

        write_point_cloud(it / "point_cloud.ply", run["params"], ins)
        from plyfile import PlyData, PlyElement

        v = PlyData.read(str(it / "point_cloud.ply"))["vertex"].data
        keep = [n for n in v.dtype.names if n != "ins_feat_b2"]
        from numpy.lib.recfunctions import repack_fields

        PlyData([PlyElement.describe(repack_fields(v[keep]), "vertex")]).write(str(it / "point_cloud.ply"))
    elif kind == "plain_3dgs":
        write_checkpoint(path / "chkpnt70000.pth", run["params"], run["ins_feat"], run["ins_feat"], 70000,
                         with_instance_features=False)
    elif kind == "dummy_leaf":
        ids = run["leaf_ids"].clone()
        ids[:5] = 12
        write_codebook(it / "leaf_code_book", run["leaf_centers"], ids)
    elif kind == "leaf_outside_root":
        write_codebook(it / "leaf_code_book", run["leaf_centers"], (run["leaf_ids"] + 3) % 12)
    elif kind == "root_dims":
        write_codebook(it / "root_code_book", run["root_centers"][:, :8], run["root_ids"])
    elif kind == "leaf_count":
        write_codebook(it / "leaf_code_book", run["leaf_centers"][:11], run["leaf_ids"])
    return path


@pytest.mark.parametrize("kind,message", [
    ("missing", "does not exist"),
    ("no_leaf_codebook", "before its fine codebook stage"),
    ("no_index_file", "lacks kmeans_inds.bin"),
    ("other_count", "different iterations"),
    ("five_dims", "lacks ins_feat_b2"),
    ("plain_3dgs", "plain 3DGS checkpoint"),
    ("dummy_leaf", "dummy leaf 12"),
    ("leaf_outside_root", "leaf outside their root"),
    ("root_dims", r"expected \[k1, 9\]"),
    ("leaf_count", r"k1 \* k2 \+ 1"),
])
def test_bad_runs_get_clear_errors(tmp_path, kind, message):
    path, run = _write(tmp_path)
    with pytest.raises(R.OfficialRunError, match=message):
        R.read_official_run(_corrupt(kind, path, run))


def _model(metadata, **config):
    from test_openinsgaussian import make_model

    return make_model(metadata=metadata, **config)


def _rotation(deg):
    a = np.deg2rad(deg)
    return torch.tensor([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def test_loading_into_a_model_brings_the_gaussians_into_the_dataparser_frame(tmp_path):
    path, run = _write(tmp_path)
    T = torch.cat([_rotation(30.0), torch.tensor([[0.5], [-1.0], [2.0]])], dim=1)
    model = _model({"dataparser_transform": T, "dataparser_scale": 0.25}, position_weight=0.5)
    info = R.load_official_run(model, path)
    assert info["num_gaussians"] == model.num_points == 300 and info["features"] == "checkpoint"
    expect = 0.25 * (run["params"]["means"] @ T[:, :3].T + T[:, 3])
    torch.testing.assert_close(model.means.detach(), expect, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(model.gauss_params["scales"].detach(), run["params"]["scales"] + float(np.log(0.25)))
    torch.testing.assert_close(model.ins_feat.detach(), run["ins_feat"])
    # the roots' positions stay in COLMAP units: the model's source frame gives back the official positions
    torch.testing.assert_close(model.source_positions(), run["params"]["means"], rtol=1e-4, atol=1e-4)
    assert torch.equal(model.codebook.coarse_ids.cpu(), run["root_ids"])


def test_pretrained_gaussians_and_an_official_run_exclude_each_other(tmp_path):
    path, _ = _write(tmp_path)
    model = _model({"dataparser_transform": torch.eye(4)[:3], "dataparser_scale": 1.0})
    model.config.pretrained_gaussians = tmp_path / "g.ply"
    with pytest.raises(R.OfficialRunError, match="drop one"):
        R.load_official_run(model, path)


def test_a_model_configured_with_another_pos_weight_is_warned(tmp_path):
    path, _ = _write(tmp_path)
    model = _model({"dataparser_transform": torch.eye(4)[:3], "dataparser_scale": 1.0}, position_weight=0.1)
    with pytest.warns(RuntimeWarning, match="pos_weight about 0.5"):
        R.load_official_run(model, path)


def test_an_official_run_and_the_lifting_mode_exclude_each_other(tmp_path):
    with pytest.raises(ValueError, match="use one or the other"):
        _model({}, official_run=tmp_path, mode="lift")


def test_official_run_skips_every_stage_and_its_only_step_trains_nothing(tmp_path):
    model = _model({}, official_run=tmp_path)
    assert model.schedule.total_steps == 0 and model.stage_at(0) == "done"
    model.train()
    losses = model.get_loss_dict({}, {})
    (loss,) = losses.values()
    loss.backward()
    assert all(p.grad is None for p in model.gauss_params.values())


# --------------------------------------------------------------------------------------------
# slow: ns-train from an official run on a synthetic scene, then ns-eval
# --------------------------------------------------------------------------------------------
def _ground_truth_run(scene, out, iteration=70000):
    """An official run from the scene's ground truth: the seed points as Gaussians (COLMAP frame), one root per
    instance, the floor split into two leaves, features one vector per instance."""
    from nerfstudio.models.splatfacto import RGB2SH
    from sklearn.neighbors import NearestNeighbors

    from oig_nerfstudio.data.dataparser import read_ply_points

    xyz, rgb = read_ply_points(scene / "points3D.ply")
    labels = torch.from_numpy(np.load(scene / "points3D_labels.npy").astype(np.int64))
    xyz = torch.from_numpy(xyz).float()
    n = xyz.shape[0]
    dist, _ = NearestNeighbors(n_neighbors=4).fit(xyz.numpy()).kneighbors(xyz.numpy())
    params = {
        "means": xyz,
        "scales": torch.log(torch.from_numpy(dist[:, 1:].mean(1)).float().clamp_min(1e-4))[:, None].repeat(1, 3),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        "features_dc": RGB2SH(torch.from_numpy(rgb).float() / 255.0),
        "features_rest": torch.zeros(n, 15, 3),
        "opacities": torch.full((n, 1), 4.0),
    }
    k1, k2 = int(labels.max()) + 1, 2
    g = torch.Generator().manual_seed(0)
    inst_feat = torch.rand(k1, 6, generator=g) * 2 - 1
    ins_feat = inst_feat[labels] + 0.01 * torch.randn(n, 6, generator=g)
    slot = ((labels == 0) & (xyz[:, 0] > 0)).long()  # the floor in two leaves
    leaf_ids = labels * k2 + slot
    leaf_centers = torch.zeros(k1 * k2 + 1, 6)
    for leaf in torch.unique(leaf_ids):
        leaf_centers[leaf] = ins_feat[leaf_ids == leaf].mean(0)
    root_centers = torch.stack([torch.cat([ins_feat[labels == r].mean(0), 0.5 * xyz[labels == r].mean(0)])
                                for r in range(k1)])
    write_official_run(out, iteration, params, ins_feat, labels, root_centers, leaf_ids, leaf_centers)
    return out, params, ins_feat


@pytest.mark.slow
def test_ns_train_from_an_official_run_binds_language_and_ns_eval_scores_it(tmp_path, cli):
    from oig_nerfstudio.model.gaussian_io import transform_gaussians
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    scene = make_synthetic_scene(SyntheticSceneConfig(output=tmp_path / "scene", layout="colmap", width=96, height=72,
                                                      num_points=6000, progress=False))
    run, params, ins_feat = _ground_truth_run(scene, tmp_path / "official")
    out = tmp_path / "runs"
    cli(["ns-train", "openinsgaussian", "--data", scene, "--output-dir", out, "--vis", "tensorboard",
         "--pipeline.model.official-run", run, "--pipeline.model.min-views", "3",
         "--pipeline.model.position-weight", "0.5"])
    config = sorted(out.glob("**/config.yml"))[-1]
    ckpts = sorted((config.parent / "nerfstudio_models").glob("*.ckpt"))
    assert [c.name for c in ckpts] == ["step-000000000.ckpt"]  # one step, the default 70000 cut to it
    state = torch.load(ckpts[0], map_location="cpu", weights_only=False)["pipeline"]
    meta = json.loads((config.parent / "dataparser_transforms.json").read_text())
    expect = transform_gaussians(params, torch.tensor(meta["transform"]), float(meta["scale"]))
    torch.testing.assert_close(state["_model.gauss_params.means"], expect["means"], rtol=1e-5, atol=1e-5)
    assert torch.equal(state["_model.gauss_params.ins_feat"], ins_feat)  # the one step trained nothing
    extra = state["_model._extra_state"]
    assert int(extra["leaf_valid"].sum()) >= 4 and extra["language_info"]["aggregation"] == "attention"

    cli(["ns-eval", "--load-config", config, "--output-path", tmp_path / "eval.json"])
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    # the ground-truth segmentation, bound by our association and aggregation: the objects' queries find them
    assert results["lerf_ovs_num_queries"] > 0
    assert results["lerf_ovs_miou"] > 0.55, results["lerf_ovs_miou"]  # untrained Gaussians: silhouettes with holes
    assert results["lerf_ovs_macc@0.25"] > 0.8, results["lerf_ovs_macc@0.25"]
    # Gaussian i = seed point i: every point labelled through its leaf's language, against the instance ids
    assert results["scannetscene_miou"] > 0.95, results["scannetscene_miou"]
