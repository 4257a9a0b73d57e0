"""The training-free lifting path (``--pipeline.model.mode lift``): the lifted codebook by hand, the lifting
mode's schedule, and a lifted run on the SYNTHETIC tiny scene (stand-in embeddings) through ns-train, ns-eval
(reference and *_whole keys, ScanNet point labels), oig-query, oig-export, the viewer's query controls and
a lifting from a 3DGS PLY. The figures check the pipeline against known ground truth, not real data."""

import json

import pytest
import torch

from oig_nerfstudio.model import lift_grouping as LG
from oig_nerfstudio.model.lifting import PART_CODE_RADIUS, lift_instances, lifted_codebook


def hand_groups():
    """3 parts (0 and 2 in object 0, 1 in object 1) over 8 Gaussians; Gaussians 6 and 7 unassigned."""
    part = torch.tensor([0, 0, 1, 1, 2, 2, -1, -1])
    return LG.LiftGroups(part, (part >= 0).float(), torch.tensor([0, 1, 0]), torch.tensor([0, 1, 2]),
                         torch.tensor([[0, 0, 0], [1, 0, 1], [2, 1, 0]]), torch.ones(3))


def test_lifted_codebook_by_hand():
    groups = hand_groups()
    positions = torch.arange(24, dtype=torch.float32).reshape(8, 3)
    book, codes, leaf_of_part = lifted_codebook(groups, positions, feature_dim=6, pos_weight=0.5, seed=0)
    assert book.num_roots == 3 and book.num_leaves == 4  # 2 objects + the unassigned root
    assert book.coarse_ids.tolist() == [0, 0, 1, 1, 0, 0, 2, 2]
    assert book.fine_ids.tolist() == [0, 0, 0, 0, 1, 1, 0, 0]
    assert leaf_of_part.tolist() == [0, 2, 1]  # leaves in (root, slot) order: (0,0) (0,1) (1,0) (2,0)
    assert torch.equal(book.leaf_ids, torch.tensor([0, 0, 2, 2, 1, 1, 3, 3]))
    torch.testing.assert_close(codes, book.leaf_centers[book.leaf_ids])
    c = book.leaf_centers
    assert float((c[0] - c[1]).norm()) <= 2 * PART_CODE_RADIUS + 1e-6  # parts of one object: neighbours (< 0.9)
    assert float((c[0] - c[2]).norm()) > 0.9 and float((c[1] - c[2]).norm()) > 0.9
    assert float(c[3].norm()) == 0.0 and float(c[:3].norm(dim=1).min()) > 0.9  # the unassigned leaf: code 0
    # the roots' position part is the mean centre of their Gaussians, weighted like the codebook's
    torch.testing.assert_close(book.coarse_centers[1, 6:], 0.5 * positions[2:4].mean(0))
    # the same seed gives the same codes
    torch.testing.assert_close(lifted_codebook(groups, positions, 6, 0.5, seed=0)[1], codes)


def test_no_unassigned_gaussians_means_no_extra_root():
    groups = hand_groups()
    groups.part_of_gaussian = torch.tensor([0, 0, 1, 1, 2, 2, 2, 0])
    book, _, _ = lifted_codebook(groups, torch.zeros(8, 3), feature_dim=6, pos_weight=0.5)
    assert book.num_roots == 2 and book.num_leaves == 3


def test_lift_mode_schedule_has_only_the_rgb_stage():
    from oig_test_helpers import make_model

    model = make_model(mode="lift", rgb_end_step=100)
    assert [model.stage_at(s) for s in (0, 99, 100, 5000)] == ["rgb", "rgb", "done", "done"]
    assert model.schedule.total_steps == 100
    model.stage_cb(100)  # the codebook stages' work never runs in the lifting mode
    assert model.codebook is None
    codebook = make_model(rgb_end_step=100)
    assert codebook.config.mode == "codebook" and codebook.stage_at(100) == "instance"
    with pytest.raises(ValueError, match="mode"):
        make_model(mode="lifted")


# ----------------------------------------------------------------------------------------------
# a lifted run (slow: the lifted_run fixture trains the RGB stage)
# ----------------------------------------------------------------------------------------------
def test_lifted_run_trains_only_the_rgb_stage_then_lifts(lifted_run, lifted_pipeline, tiny_scene):
    model = lifted_pipeline.model
    ckpts = sorted((lifted_run.parent / "nerfstudio_models").glob("step-*.ckpt"))
    assert ckpts[-1].name == f"step-{model.config.rgb_end_step - 1:09d}.ckpt"  # cut from the codebook schedule
    stats = json.loads((lifted_run.parent / "stage_stats.json").read_text())
    assert set(stats["stages"]) == {"rgb"}  # no gradient step after the RGB stage
    assert stats["notes"]["lift_seconds"] > 0 and stats["language"]["association_overlap"] == "lift"
    assert model.num_points == 2000  # no densification: Gaussian i is seed point i
    info = model.lift_info
    assert info["num_parts"] >= 4 and info["num_matches"] == model.lift_matches.shape[0]
    assert model.language_info["lift_seconds"] >= info["lift_seconds"]


def test_lifted_leaves_are_the_objects_and_queries_find_them(lifted_pipeline, tiny_scene):
    from oig_nerfstudio.query.session import QuerySession
    from oig_nerfstudio.synthetic.ground_truth import instance_names, pipeline_gaussian_labels, selection_majority

    model = lifted_pipeline.model
    labels = pipeline_gaussian_labels(lifted_pipeline, tiny_scene).cpu()
    book = model.codebook
    leaf_ids = book.leaf_ids.cpu()
    for leaf in torch.nonzero(model.leaf_valid.cpu()).flatten().tolist():
        counts = torch.bincount(labels[leaf_ids == leaf], minlength=int(labels.max()) + 1)
        assert float(counts.max()) / float(counts.sum()) >= 0.85, (leaf, counts.tolist())
    unassigned = book.leaf_centers.norm(dim=1) == 0
    assert not bool(model.leaf_valid.cpu()[unassigned.cpu()].any())  # the unassigned leaf never gets language
    session = QuerySession.for_pipeline(lifted_pipeline)
    for inst, name in instance_names(tiny_scene).items():
        res = session.query(name)
        majority, share = selection_majority(labels, res.selected.cpu())
        assert majority == inst, (name, majority, share)
        obj = labels == inst
        assert float((obj & res.selected.cpu()).sum()) / float(obj.sum()) >= 0.6, name


def test_fast_grouping_equals_the_reference_on_the_run(lifted_pipeline):
    model, dm = lifted_pipeline.model, lifted_pipeline.datamanager
    names = ("codebook", "lift_matches", "lift_info", "leaf_embeddings", "leaf_valid", "leaf_num_views",
             "gaussian_mask_votes")
    saved = {k: getattr(model, k) for k in names}
    feat = model.ins_feat.detach().clone()
    try:
        lift_instances(model, dm)
        assert torch.equal(model.codebook.leaf_ids, saved["codebook"].leaf_ids)  # as the run lifted them
        assert torch.equal(model.lift_matches, saved["lift_matches"]) and torch.equal(model.ins_feat, feat)
        lift_instances(model, dm, reference=True)
        assert torch.equal(model.codebook.leaf_ids, saved["codebook"].leaf_ids)
        assert torch.equal(model.lift_matches, saved["lift_matches"])
        assert model.lift_info["grouping_path"] == "reference"
    finally:
        for k, v in saved.items():
            setattr(model, k, v)
        model.gauss_params["ins_feat"].data = feat


def test_ns_eval_on_a_lifted_run_reports_both_key_families_and_scannet(lifted_run, lifted_pipeline, tmp_path, cli):
    from oig_nerfstudio.eval.open_vocab import OpenVocabEvalConfig, evaluate_lerf_ovs

    out = tmp_path / "eval.json"
    cli(["ns-eval", "--load-config", lifted_run, "--output-path", out])
    results = json.loads(out.read_text())["results"]
    for key in ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_miou_whole", "lerf_ovs_macc@0.25_whole",
                "scannetscene_miou", "scannetscene_miou_whole", "psnr"):
        assert key in results, (key, results.get("open_vocab_problems"))
    assert results["scannetscene_miou"] >= 0.5
    cfg = OpenVocabEvalConfig(lerf_min_gaussians=10)  # the reference's 100 is sized for real scenes
    ours = evaluate_lerf_ovs(lifted_pipeline, cfg).metrics
    shuffled = evaluate_lerf_ovs(lifted_pipeline, cfg, selector="shuffled").metrics
    assert ours["lerf_ovs_num_queries"] >= 10 and ours["lerf_ovs_miou"] >= 0.4
    assert ours["lerf_ovs_miou"] > shuffled["lerf_ovs_miou"] + 0.2


def test_query_export_and_viewer_on_a_lifted_run(lifted_run, lifted_pipeline, tiny_scene, tmp_path, cli):
    from oig_nerfstudio.model.gaussian_io import read_3dgs_ply

    proc = cli(["oig-query", "--load-config", lifted_run, "--text", "purple egg", "--image-out", tmp_path / "q.png"])
    assert "'purple egg': leaf" in proc.stdout and (tmp_path / "q.png").exists()
    ply = tmp_path / "scene.ply"
    cli(["oig-export", "--load-config", lifted_run, "--output", ply, "--label-text", "purple egg", "--label-text", "floor"])
    g = read_3dgs_ply(ply)
    model = lifted_pipeline.model
    assert torch.equal(g["leaf_id"].long(), model.codebook.leaf_ids.cpu())
    bound = model.leaf_valid.cpu()[model.codebook.leaf_ids.cpu()]  # Gaussians whose leaf has language
    labels = g["label"].long()
    assert bool((labels[~bound] == -1).all()) and set(labels[bound].tolist()) == {0, 1}
    # the viewer's controls (what ns-viewer's text box calls) and the selection output it shows
    status = model.query_controls.apply("purple egg")
    assert "best leaf" in status, status
    cam = lifted_pipeline.datamanager.train_dataset.cameras[0:1].to(model.device)
    with torch.no_grad():
        out = model.get_outputs_for_camera(cam)
    for key in ("selection", "selection_overlay", "relevancy", "fine_clusters", "coarse_clusters"):
        assert key in out, key
    model.query_controls.apply("")
    assert model.query_state is None


def test_lifting_from_a_ply_takes_one_step(lifted_pipeline, tiny_scene, tmp_path, cli):
    """Pretrained Gaussians (a 3DGS PLY of the lifted run's): one step that trains nothing, then the lifting;
    the objects come out as from the run itself."""
    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.query.session import QuerySession
    from oig_nerfstudio.scripts.export import export_ply
    from oig_nerfstudio.scripts.schedules import synthetic_args
    from oig_nerfstudio.synthetic.ground_truth import instance_names, pipeline_gaussian_labels, selection_majority

    ply = tmp_path / "rgb.ply"
    export_ply(lifted_pipeline.model, ply)
    out = tmp_path / "runs"
    cli(["ns-train", *synthetic_args(tiny_scene, out), "--pipeline.model.mode", "lift",
         "--pipeline.model.pretrained-gaussians", ply])  # the schedule's --max-num-iterations is cut to 1
    config = sorted(out.glob("**/config.yml"))[-1]
    assert [p.name for p in (config.parent / "nerfstudio_models").glob("*.ckpt")] == ["step-000000000.ckpt"]
    _, pipe, _, _ = eval_setup(config, test_mode="val")
    torch.testing.assert_close(pipe.model.means.detach().cpu(), lifted_pipeline.model.means.detach().cpu(),
                               atol=1e-4, rtol=0)  # the one step trained nothing
    labels = pipeline_gaussian_labels(pipe, tiny_scene).cpu()
    session = QuerySession.for_pipeline(pipe)
    for inst, name in instance_names(tiny_scene).items():
        assert selection_majority(labels, session.query(name).selected.cpu())[0] == inst, name
