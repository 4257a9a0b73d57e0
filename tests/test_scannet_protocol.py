"""openinsgaussian-scannet on a SYNTHETIC scene written in the COLMAP layout (images/ + sparse/0, as
LeRF-OVS scenes come): Gaussian i stays initial point i, point-level metrics, ns-eval on the layout
without conversion, and a run interrupted mid-schedule that resumes from its checkpoint."""

import json
from dataclasses import replace

import pytest
import torch


@pytest.mark.slow
def test_scannet_protocol_resume_and_point_metrics(tmp_path, cli):
    from nerfstudio.utils.eval_utils import eval_setup

    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene
    from oig_nerfstudio.eval.open_vocab import evaluate_scannet

    tiny_scene = make_synthetic_scene(SyntheticSceneConfig(output=tmp_path / "scene", layout="colmap",
                                                           image_format="jpg", progress=False))

    from oig_nerfstudio.data.dataparser import read_ply_points
    from oig_nerfstudio.scripts.schedules import synthetic_args

    # (the tiny scene is 64x48 already: the protocol's half resolution is switched off here;
    # leaves seen in 2 views are kept, as the protocol's config says)
    args = synthetic_args(tiny_scene, tmp_path / "runs", method="openinsgaussian-scannet", min_views=2) + [
        "--pipeline.datamanager.camera-res-scale-factor", "1.0"]
    total = int(args[args.index("--max-num-iterations") + 1])
    coarse_end = int(args[args.index("--pipeline.model.coarse-end-step") + 1])
    first = coarse_end - 20  # stop inside the coarse stage
    a1 = list(args)
    a1[a1.index("--max-num-iterations") + 1] = str(first)
    cli(["ns-train", *a1])
    run_dir = sorted((tmp_path / "runs").glob("**/config.yml"))[-1].parent
    ckpts = sorted((run_dir / "nerfstudio_models").glob("*.ckpt"))
    assert ckpts and ckpts[-1].name == f"step-{first - 1:09d}.ckpt"
    # resume with the same command: --max-num-iterations is the schedule's end (an absolute step),
    # the run continues from the checkpoint's step to it
    proc = cli(["ns-train", *args, "--load-dir", run_dir / "nerfstudio_models", "--timestamp", "resumed"])
    assert "Language bound" in proc.stdout
    config = sorted((tmp_path / "runs").glob("**/resumed/config.yml"))[-1]
    stats = json.loads((config.parent / "stage_stats.json").read_text())["stages"]
    # stage statistics travel in the checkpoint: over both runs every stage has exactly its steps,
    # so the resumed run did only what was left (20 coarse steps, then the fine stage)
    ends = [int(args[args.index(f"--pipeline.model.{k}-end-step") + 1]) for k in ("rgb", "instance", "coarse", "fine")]
    lengths = dict(zip(("rgb", "instance", "coarse", "fine"), [ends[0]] + [b - a for a, b in zip(ends, ends[1:])]))
    assert {k: v["steps"] for k, v in stats.items()} == lengths

    _, pipe, _, step = eval_setup(config, test_mode="test")
    assert step == total - 1
    model = pipe.model
    xyz, _ = read_ply_points(tiny_scene / "points3D.ply")
    assert model.num_points == xyz.shape[0]  # no densification, no pruning
    out = pipe.datamanager.train_dataparser_outputs
    torch.testing.assert_close(model.means.detach().cpu(), out.metadata["points3D_xyz"])  # frozen, same order
    metrics = pipe.open_vocab_metrics()
    print({k: v for k, v in metrics.items() if k.startswith("scannet")})
    # Bars above chance (uniform random labels: mIoU ~0.1) and below what the official code's rules give on
    # this tiny scene: its 2000 frozen, undensified points rarely reach the association's silhouette
    # alpha > 0.8, so few leaves are bound (the earlier rules scored about twice as high; docs/fidelity.md
    # keeps the reference's rules as defaults for comparability).
    assert metrics["scannetscene_miou"] >= 0.2
    assert metrics["scannetscene_macc"] >= 0.35
    # Unbound leaves scored as no prediction: the first text loses its false positives and its
    # lucky true positives, so no class gains a true positive (mAcc cannot rise); same bars.
    # (the ScanNet part alone: the LeRF-OVS renders above are not redone)
    untied = evaluate_scannet(pipe, replace(pipe.config.open_vocab_eval, scannet_tied_scores="none")).metrics
    print("tied=none", untied)
    assert untied["scannetscene_macc"] <= metrics["scannetscene_macc"] + 1e-12
    assert untied["scannetscene_miou"] >= 0.2 and untied["scannetscene_macc"] >= 0.3
    # The ScanNet lists with a text table keyed as the official assets/text_features_oig.json (NYU40
    # spellings, e.g. "showercurtain"): the scene's classes renamed to NYU40 classes, their texts the
    # scene's class vectors, the other ScanNet texts random vectors. ns-eval's evaluation runs to the
    # end; with the paper's spelling the 19-class list is skipped with a message, the others evaluate.
    renamed = _scannet_named_scene(tiny_scene, tmp_path / "nyu40")
    ref_cfg = replace(pipe.config.open_vocab_eval, scannet_labels=renamed / "points3D_labels.npy",
                      scannet_class_lists="scannet", text_embeddings=renamed / "text_features_oig.json")
    ref = evaluate_scannet(pipe, ref_cfg)
    print("reference table", ref.metrics)
    assert ref.problems == [] and {f"scannet{k}_miou" for k in ("19", "15", "10")} <= set(ref.metrics)
    assert ref.metrics["scannet19_miou"] >= 0.3
    paper = evaluate_scannet(pipe, replace(ref_cfg, scannet_query_texts="paper"))
    assert "scannet19_miou" not in paper.metrics and "scannet10_miou" in paper.metrics
    assert any("'shower curtain'" in p and "'showercurtain'" in p for p in paper.problems)
    # ns-eval on the COLMAP layout: LeRF-OVS and ScanNet metrics in one JSON
    cli(["ns-eval", "--load-config", config, "--output-path", tmp_path / "eval.json"])
    results = json.loads((tmp_path / "eval.json").read_text())["results"]
    assert results["lerf_ovs_num_queries"] > 0 and "scannetscene_miou" in results
    # the whole-object keys: language rebound by coverage, so the floor's fragment leaves get the floor's
    # language (the reference binds almost none of them) and the point labels improve
    assert "lerf_ovs_miou_whole" in results
    assert results["scannetscene_miou_whole"] > results["scannetscene_miou"]
    assert results["scannetscene_miou_whole"] >= 0.5


def _scannet_named_scene(scene, out):
    """The synthetic scene's per-point labels with its classes renamed to NYU40 classes (floor stays
    floor, a wall stays wall; objects become chair, table, showercurtain, bathtub, ...), and a text table
    keyed by the official ScanNet query texts."""
    import numpy as np

    from oig_nerfstudio.eval.scannet import NYU40_LABELS, SCANNET19, query_texts

    out.mkdir(parents=True)
    instances = json.loads((scene / "instances.json").read_text())
    names = json.loads((scene / "text_embeddings.json").read_text())
    objects = ["chair", "table", "showercurtain", "bathtub", "sofa", "bed", "toilet", "sink"]
    nyu_id = {v: k for k, v in NYU40_LABELS.items()}
    mapping, table = {}, {}
    for inst in instances:
        nyu = inst["name"] if inst["name"] in ("floor", "wall") else objects[(inst["id"] - 1) % len(objects)]
        mapping[inst["id"]] = nyu_id[nyu]
        table[nyu] = names[inst["name"]]
    ids = np.load(scene / "points3D_labels.npy")
    np.save(out / "points3D_labels.npy", np.asarray([mapping.get(int(i), 0) for i in ids], dtype=np.int32))  # 0: unlabelled
    (out / "labels.json").write_text(json.dumps({str(k): v for k, v in NYU40_LABELS.items()}))
    rng = np.random.default_rng(0)
    dim = len(next(iter(table.values())))
    for text in query_texts(SCANNET19):
        if text not in table:
            v = rng.standard_normal(dim)
            table[text] = (v / np.linalg.norm(v)).tolist()
    (out / "text_features_oig.json").write_text(json.dumps(table))
    return out
