"""ns-eval, queries, export, pretrained Gaussians and bad labels on the trained SYNTHETIC tiny run.

The scene's embeddings are stand-ins (one vector per class plus noise), so the metrics check the
pipeline against known ground truth; they are not results on real data.
"""

import copy
import json
import re
import shutil

import numpy as np
import torch

from oig_nerfstudio.eval.open_vocab import OpenVocabEvalConfig, evaluate_lerf_ovs


def test_lerf_ovs_beats_random_and_shuffled_baselines(trained_pipeline):
    # The reference renders nothing for a selection with fewer than 100 visible small Gaussians, a
    # count made for real scenes (1e5-1e6 Gaussians); this scene has 2000 in all, its leaves tens:
    # the count is scaled down here, the other reference filters stay.
    cfg = OpenVocabEvalConfig(lerf_min_gaussians=10)
    ours = evaluate_lerf_ovs(trained_pipeline, cfg).metrics
    rand = evaluate_lerf_ovs(trained_pipeline, cfg, selector="random_leaf").metrics
    shuf = evaluate_lerf_ovs(trained_pipeline, cfg, selector="shuffled").metrics
    print("LeRF-OVS mIoU: pipeline %.3f, random leaf %.3f, shuffled binding %.3f"
          % (ours["lerf_ovs_miou"], rand["lerf_ovs_miou"], shuf["lerf_ovs_miou"]))
    assert ours["lerf_ovs_num_queries"] >= 10
    assert ours["lerf_ovs_miou"] >= 0.4
    assert ours["lerf_ovs_macc@0.25"] >= 0.7
    assert ours["lerf_ovs_miou"] > rand["lerf_ovs_miou"] + 0.2
    assert ours["lerf_ovs_miou"] > shuf["lerf_ovs_miou"] + 0.2
    # the reference's count as is: the same queries, the small selections scored as missing (0);
    # the earlier rule (every selected Gaussian rendered) is still available
    strict = evaluate_lerf_ovs(trained_pipeline, OpenVocabEvalConfig()).metrics
    assert strict["lerf_ovs_num_queries"] == ours["lerf_ovs_num_queries"]
    assert strict["lerf_ovs_miou"] <= ours["lerf_ovs_miou"] + 1e-9
    every = evaluate_lerf_ovs(trained_pipeline, OpenVocabEvalConfig(lerf_selection="all")).metrics
    assert every["lerf_ovs_miou"] >= 0.4 and every["lerf_ovs_num_queries"] == ours["lerf_ovs_num_queries"]


def test_ns_eval_reports_lerf_ovs_and_saves_masks(trained_run, tmp_path, cli):
    out = tmp_path / "eval.json"
    renders = tmp_path / "renders"
    proc = cli(["ns-eval", "--load-config", trained_run, "--output-path", out, "--render-output-path", renders])
    # the *_whole metrics' rebinding says what it is (not to be mistaken for the model's own language)
    assert re.search(r"Language bound \(\w+, the whole-object rebinding", proc.stdout), proc.stdout[-3000:]
    results = json.loads(out.read_text())["results"]
    for key in ("lerf_ovs_miou", "lerf_ovs_macc@0.25", "lerf_ovs_macc@0.5", "per_query", "psnr"):
        assert key in results, key
    assert all({"frame", "category", "iou"} <= set(q) for q in results["per_query"])
    assert len(list(renders.glob("lerf_ovs_*.png"))) == len(results["per_query"])


def test_malformed_labels_are_reported_and_the_rest_evaluates(trained_pipeline, tiny_scene, tmp_path):
    labels = tmp_path / "label"
    shutil.copytree(tiny_scene / "label", labels)
    (labels / "frame_00005.json").write_text("{ this is not json")
    good = sorted(labels.glob("frame_*.json"))[0]
    data = json.loads(good.read_text())
    bad_poly = copy.deepcopy(data)
    bad_poly["objects"][0]["segmentation"] = [[1, 1], [5, 5]]
    bad_poly["info"]["name"] = "frame_00001.png"
    (labels / "frame_00001.json").write_text(json.dumps(bad_poly))
    unknown = copy.deepcopy(data)
    unknown["objects"][0]["category"] = "unicorn"
    unknown["info"]["name"] = "frame_00002.png"
    (labels / "frame_00002.json").write_text(json.dumps(unknown))
    nocam = copy.deepcopy(data)
    nocam["info"]["name"] = "frame_09999.png"
    (labels / "frame_09999.json").write_text(json.dumps(nocam))
    res = evaluate_lerf_ovs(trained_pipeline, OpenVocabEvalConfig(label_path=labels))
    text = "\n".join(res.problems)
    assert "frame_00005.json" in text and "JSON" in text
    assert "frame_00001.json" in text and "2 points" in text
    assert "unicorn" in text
    assert "frame_09999" in text
    assert res.metrics["lerf_ovs_num_queries"] >= 10  # everything else still evaluated


def test_export_reads_back(trained_run, trained_pipeline, tmp_path, cli):
    from oig_nerfstudio.model.gaussian_io import read_3dgs_ply

    full = tmp_path / "scene.ply"
    cli(["oig-export", "--load-config", trained_run, "--output", full, "--label-text", "purple egg",
         "--label-text", "floor"])
    g = read_3dgs_ply(full)
    model = trained_pipeline.model
    assert g["means"].shape[0] == model.num_points
    for key in [f"ins_feat_{i}" for i in range(6)] + ["coarse_id", "leaf_id", "label", "label_score"]:
        assert key in g, key
    assert torch.equal(g["leaf_id"].long(), model.codebook.leaf_ids.cpu())
    assert set(g["label"].tolist()) - {-1} == {0, 1}  # the repeated --label-text: both texts label Gaussians
    leaves = np.load(full.with_suffix(".leaves.npz"))
    assert leaves["embeddings"].shape[0] == model.codebook.num_leaves
    assert leaves["label_texts"].tolist() == ["purple egg", "floor"]
    sub = tmp_path / "egg.ply"
    cli(["oig-export", "--load-config", trained_run, "--output", sub, "--query", "purple egg"])
    n = read_3dgs_ply(sub)["means"].shape[0]
    from oig_nerfstudio.query.session import QuerySession

    assert n == int(QuerySession.for_pipeline(trained_pipeline).query("purple egg").selected.sum())


def test_query_command_prints_and_writes(trained_run, tiny_scene, tmp_path, cli):
    other = next(o["name"] for o in json.loads((tiny_scene / "instances.json").read_text())
                 if o["name"] not in ("floor", "purple egg"))
    img = tmp_path / "q.png"
    proc = cli(["oig-query", "--load-config", trained_run, "--text", "purple egg", "--text", other,
                "--image-out", img, "--ply-out", tmp_path / "q.ply"])
    assert "'purple egg': leaf" in proc.stdout and f"{other!r}: leaf" in proc.stdout  # both repeated --text
    for i in range(2):  # one file per text
        assert (tmp_path / f"q_{i}.png").exists() and (tmp_path / f"q_{i}.ply").exists()


def test_ns_eval_without_labels_says_how_to_name_them_and_that_works(trained_run, tiny_scene, tmp_path, cli):
    """Labels elsewhere than the default places: ns-eval says where to name them, and naming them
    there (label_path under open_vocab_eval in the run's config.yml) evaluates them."""
    import yaml

    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene, ignore=shutil.ignore_patterns("label"))
    shutil.copytree(tiny_scene / "label", tmp_path / "my_labels")
    config = yaml.load(trained_run.read_text(), Loader=yaml.Loader)
    config.data = config.pipeline.datamanager.data = scene
    moved = tmp_path / "config.yml"
    moved.write_text(yaml.dump(config))
    out = tmp_path / "eval.json"
    cli(["ns-eval", "--load-config", moved, "--output-path", out])
    results = json.loads(out.read_text())["results"]
    said = " ".join(results.get("open_vocab_problems", []))
    assert "lerf_ovs_miou" not in results and "no LeRF-OVS labels found" in said
    assert "label_path under open_vocab_eval" in said and "--pipeline.open-vocab-eval.label-path" in said
    text = moved.read_text()
    assert text.count("label_path: null") == 1
    moved.write_text(text.replace("label_path: null", f"label_path: {tmp_path / 'my_labels'}"))
    cli(["ns-eval", "--load-config", moved, "--output-path", out])
    results = json.loads(out.read_text())["results"]
    assert results["lerf_ovs_num_queries"] >= 10 and "lerf_ovs_miou" in results


def test_pretrained_ply_renders_above_a_psnr_floor(trained_run, trained_pipeline, tmp_path):
    """Gaussians exported to a 3DGS .ply in the world frame, loaded back as pretrained Gaussians."""
    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.scripts.export import export_ply
    from oig_test_helpers import eval_psnr

    ply = tmp_path / "pretrained.ply"
    export_ply(trained_pipeline.model, ply)
    config, _, _, _ = eval_setup(trained_run, test_mode="test")
    config.pipeline.model.pretrained_gaussians = ply
    fresh = config.pipeline.setup(device="cpu", test_mode="test")
    assert fresh.model.schedule.rgb_end == 0  # the RGB stage is skipped
    psnr_loaded, psnr_trained = eval_psnr(fresh), eval_psnr(trained_pipeline)
    assert psnr_loaded > 15.0
    assert abs(psnr_loaded - psnr_trained) < 0.5, (psnr_loaded, psnr_trained)


def test_a_view_without_masks_trains_without_nans(trained_pipeline):
    model, dm = trained_pipeline.model, trained_pipeline.datamanager
    model.train()
    saved = model.step
    try:
        for step in (model.schedule.start_of("instance"), model.schedule.start_of("fine")):
            model.step = step
            cam, batch = dm.next_train(step)
            batch = dict(batch)
            batch["ins_mask"] = torch.full_like(batch["ins_mask"], -1)
            model.zero_grad()
            out = model(cam)
            losses = model.get_loss_dict(out, batch)
            total = sum(losses.values())
            total.backward()
            assert torch.isfinite(total)
            grad = model.gauss_params["ins_feat"].grad
            assert grad is None or torch.isfinite(grad).all()
    finally:
        model.step = saved
        model.eval()
