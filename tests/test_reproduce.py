"""Tests of oig_nerfstudio.scripts.reproduce (``oig-reproduce``): its ns-train command lines, tables and paper
values, its argument checks, and, slow, the whole command on a synthetic scene in the LeRF-OVS release's layout
(compressed schedule flags passed through after ``--``)."""

import json
import subprocess
import sys

import pytest

from oig_nerfstudio.scripts import reproduce as R
from oig_nerfstudio.cli_args import CommandError


def test_flags_after_the_separator_go_to_ns_train():
    assert R.split_arguments(["lerf-ovs", "--root", "r", "--", "--max-num-iterations", "9"]) == (
        "lerf-ovs", ["--root", "r"], ["--max-num-iterations", "9"])
    assert R.split_arguments(["scannet", "--root", "r"]) == ("scannet", ["--root", "r"], [])
    with pytest.raises(CommandError, match="unknown table 'lerf'"):
        R.split_arguments(["lerf", "--root", "r"])


def test_ns_train_command_lines(tmp_path):
    cmd = R.LerfOvsCommand(root=tmp_path / "lerf", labels=tmp_path / "label", official_runs=tmp_path / "og",
                           output=tmp_path / "out", text_embeddings=tmp_path / "t.json")
    args = R.ns_train_arguments(cmd, "teatime", tmp_path / "lerf" / "teatime", ["--pipeline.model.min-views", "3"])
    assert args[:3] == ["openinsgaussian", "--data", str(tmp_path / "lerf" / "teatime")]
    flags = dict(zip(args[3::2], args[4::2]))
    assert flags["--pipeline.model.scene-preset"] == "teatime"
    assert flags["--pipeline.open-vocab-eval.label-path"] == str(tmp_path / "label")
    assert flags["--pipeline.model.official-run"] == str(tmp_path / "og" / "teatime")
    assert flags["--pipeline.open-vocab-eval.text-embeddings"] == str(tmp_path / "t.json")
    assert flags["--vis"] == "tensorboard" and args[-2:] == ["--pipeline.model.min-views", "3"]  # ours last
    other = R.ns_train_arguments(R.LerfOvsCommand(root=tmp_path), "kitchen", tmp_path / "kitchen")
    assert "--pipeline.model.scene-preset" not in other and "--pipeline.model.official-run" not in other
    assert other[other.index("--pipeline.open-vocab-eval.label-path") + 1] == str(tmp_path / "label")

    gt = tmp_path / "sn" / "scene0000_00" / "ground_truth" / "points3D_labels.npy"
    gt.parent.mkdir(parents=True)
    gt.write_bytes(b"")
    sn = R.ns_train_arguments(R.ScanNetCommand(root=tmp_path, output=tmp_path / "sn"), "scene0000_00", tmp_path)
    assert sn[0] == "openinsgaussian-scannet" and sn[sn.index("--pipeline.open-vocab-eval.scannet-labels") + 1] == str(gt)


def test_bad_arguments_are_named_before_anything_runs(tmp_path):
    (tmp_path / "figurines").mkdir()
    with pytest.raises(CommandError, match="no scene folder ramen"):
        R.validate(R.LerfOvsCommand(root=tmp_path, scenes=("figurines", "ramen")))
    with pytest.raises(CommandError, match="no label JSONs"):
        R.validate(R.LerfOvsCommand(root=tmp_path, scenes=("figurines",)))
    (tmp_path / "label" / "figurines").mkdir(parents=True)
    (tmp_path / "label" / "figurines" / "frame_00041.json").write_text("{}")
    with pytest.raises(CommandError, match="no run folder figurines"):
        R.validate(R.LerfOvsCommand(root=tmp_path, scenes=("figurines",), official_runs=tmp_path / "og"))
    R.validate(R.LerfOvsCommand(root=tmp_path, scenes=("figurines",), output=tmp_path / "out"))


def test_the_paper_values_add_up_to_its_means():
    """The per-scene values (appendix tables) average to the main tables' means, to their rounding."""
    for i, mean in enumerate(R.PAPER_LERF_MEAN):
        assert sum(v[i] for v in R.PAPER_LERF.values()) / 4 == pytest.approx(mean, abs=0.006)
    for lst, (miou, macc) in R.PAPER_SCANNET_MEAN.items():
        assert sum(v[lst][0] for v in R.PAPER_SCANNET.values()) / 10 == pytest.approx(miou, abs=0.006)
        assert sum(v[lst][1] for v in R.PAPER_SCANNET.values()) / 10 == pytest.approx(macc, abs=0.006)
    assert tuple(R.PAPER_LERF) == R.LERF_SCENES and tuple(R.PAPER_SCANNET) == R.SCANNET_SCENES


def test_tables_put_ours_beside_the_paper():
    ours = {s: {"lerf_ovs_miou": 0.5, "lerf_ovs_macc@0.25": 0.75, "lerf_ovs_macc@0.5": 0.25,
                "lerf_ovs_ground_truth": "images"} for s in R.LERF_SCENES}
    table = R.lerf_table(ours)
    assert "| figurines | 50.00 | 53.75 | 75.00 | 76.79 | 25.00 | 58.93 | images |" in table
    assert "| **mean of 4** | 50.00 | 42.62 | 75.00 | 62.11 | 25.00 | 45.99 | |" in table
    two = R.lerf_table({"figurines": ours["figurines"], "teatime": {**ours["teatime"], "lerf_ovs_miou": 0.3}})
    assert "| **mean of 2** | 40.00 | 56.15 |" in two  # the paper's mean over the same two scenes
    sn = R.scannet_table({"scene0000_00": {"scannet19_miou": 0.4, "scannet19_macc": 0.6, "scannet15_miou": 0.4,
                                           "scannet15_macc": 0.6, "scannet10_miou": 0.5, "scannet10_macc": 0.7}})
    assert "| scene0000_00 | 40.00 | 42.30 | 60.00 | 61.49 | 40.00 | 40.54 | 60.00 | 62.08 | 50.00 | 47.44 |" in sn


@pytest.mark.slow
def test_lerf_ovs_command_runs_end_to_end_on_a_synthetic_scene_in_the_release_layout(tmp_path):
    from oig_nerfstudio.scripts.schedules import synthetic_flags
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    root, labels, out = tmp_path / "lerf_ovs", tmp_path / "lerf_ovs" / "label", tmp_path / "out"
    make_synthetic_scene(SyntheticSceneConfig(output=root / "figurines", layout="colmap", width=64, height=48,
                                              num_points=2000, labels_output=labels, progress=False))
    command = [sys.executable, "-m", "oig_nerfstudio.scripts.reproduce", "lerf-ovs", "--root", str(root),
               "--scenes", "figurines", "--output", str(out), "--",
               *synthetic_flags(), "--pipeline.model.scene-preset", "none"]  # the preset's k1 64 is for real scenes
    proc = subprocess.run(command, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())["scenes"]["figurines"]
    ours = json.loads((out / "figurines" / "eval.json").read_text())["results"]
    assert results["lerf_ovs_miou"] == ours["lerf_ovs_miou"] and results["lerf_ovs_ground_truth"] == "images"
    assert results["lerf_ovs_miou"] > 0.2, results
    row = f"| figurines | {100 * ours['lerf_ovs_miou']:.2f} | 53.75 | {100 * ours['lerf_ovs_macc@0.25']:.2f} | 76.79 |"
    assert row in proc.stdout and "| **mean of 1** |" in proc.stdout
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "the results of an earlier run" in again.stdout and row in again.stdout
