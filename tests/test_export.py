"""oig-export (scripts/export.py): labels that say where there is none, and the file ns-export would write.

Through the real command line on the trained SYNTHETIC tiny run (stand-in embeddings).
"""

import os
import sys

import numpy as np
import pytest
import torch

from oig_nerfstudio.model.gaussian_io import read_3dgs_ply


def _header(path):
    with open(path, "rb") as f:
        head = f.read(4096)
    return head[: head.index(b"end_header")].decode()


def test_unbound_gaussians_get_no_label_and_the_file_and_the_summary_say_how_many(trained_run, trained_pipeline,
                                                                                 tmp_path, cli):
    model = trained_pipeline.model
    bound = model.leaf_valid[model.codebook.leaf_ids].cpu()
    assert not bool(bound.all()), "the tiny run binds every leaf: this test needs unbound ones"
    out = tmp_path / "labelled.ply"
    proc = cli(["oig-export", "--load-config", trained_run, "--output", out, "--label-text", "purple egg",
                "--label-text", "floor"])
    g = read_3dgs_ply(out)
    n, none = int(bound.numel()), int((~bound).sum())
    assert torch.equal(g["label"] == -1, ~bound)  # no language, no label (not text 0)
    assert torch.all(g["label_score"][~bound] == -1)
    assert set(g["label"][bound].tolist()) <= {0, 1}
    assert "label_filled" not in g
    header = _header(out)
    assert f"comment label -1: {none} of {n} Gaussians have no label" in header
    assert "0=purple egg; 1=floor" in header
    assert f"{n - none} of {n} Gaussians labelled, {none} without a label (label -1" in proc.stdout
    assert "--unlabelled nearest" in proc.stdout


def test_unlabelled_nearest_lends_each_the_label_of_the_nearest_labelled_gaussian(trained_run, tmp_path, cli):
    from oig_nerfstudio.query.field import nearest_labelled_reference

    plain, near = tmp_path / "plain.ply", tmp_path / "near.ply"
    cli(["oig-export", "--load-config", trained_run, "--output", plain, "--label-text", "purple egg",
         "--label-text", "floor"])
    proc = cli(["oig-export", "--load-config", trained_run, "--output", near, "--label-text", "purple egg",
                "--label-text", "floor", "--unlabelled", "nearest"])
    a, b = read_3dgs_ply(plain), read_3dgs_ply(near)
    own = a["label"] >= 0
    assert torch.equal(b["label_filled"] == 1, ~own) and bool((b["label"] >= 0).all())
    assert torch.equal(b["label"][own], a["label"][own]) and torch.equal(b["label_score"][own], a["label_score"][own])
    source = nearest_labelled_reference(b["means"], own)  # the world frame: nearest is the same as in training's
    assert torch.equal(b["label"][~own], a["label"][source[~own]])
    assert f"{int((~own).sum())} by the nearest labelled Gaussian (label_filled 1)" in proc.stdout
    assert "took the label and score of the nearest labelled Gaussian" in _header(near)


@pytest.mark.slow
def test_no_world_frame_writes_what_ns_export_gaussian_splat_writes(trained_run, tmp_path, cli):
    """The README's route when ns-export cannot import open3d (it needs the system's libusb): oig-export
    --no-world-frame. nerfstudio's exporter imports open3d at its top but its gaussian-splat export never uses
    it, so ns-export runs here with an empty stand-in module, and both files hold the same Gaussians (ns-export
    leaves out those of opacity below 1/255)."""
    import subprocess

    stub = tmp_path / "stub" / "open3d"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text('"""stand-in for open3d: nerfstudio\'s exporter imports it at its top"""\n')
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(stub.parent), os.environ.get("PYTHONPATH", "")])}
    exe = os.path.join(os.path.dirname(sys.executable), "ns-export")
    proc = subprocess.run([exe, "gaussian-splat", "--load-config", str(trained_run), "--output-dir",
                           str(tmp_path / "ns")], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ours = tmp_path / "ours.ply"
    cli(["oig-export", "--load-config", trained_run, "--output", ours, "--no-world-frame"])
    theirs, mine = read_3dgs_ply(tmp_path / "ns" / "splat.ply"), read_3dgs_ply(ours)
    kept = mine["opacities"].reshape(-1) >= -5.5373  # ns-export's filter: logit(1/255)
    assert theirs["means"].shape[0] == int(kept.sum()) > 0
    for key in ("means", "scales", "quats", "features_dc", "features_rest", "opacities"):
        np.testing.assert_allclose(theirs[key].numpy(), mine[key][kept].numpy(), rtol=0, atol=1e-6, err_msg=key)
    assert "leaf_id" in mine and "leaf_id" not in theirs  # and ours carries the instances
