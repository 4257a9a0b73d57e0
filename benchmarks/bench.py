"""Benchmarks of oig-nerfstudio, one subcommand per measurement, each writing ``<out>/<name>.json``.

    python benchmarks/bench.py kmeans --out DIR [--points 1000000]
    python benchmarks/bench.py query --out DIR [--leaves 600 --gaussians 1000000 --dim 640]
    python benchmarks/bench.py nms --out DIR [--masks 200 --height 1080 --width 607]
    python benchmarks/bench.py preprocess --out DIR --images .fox/images [--num 8 --masks 100]
    python benchmarks/bench.py sam_decoder --out DIR [--prompts 64 256 --precisions float32 bfloat16]
    python benchmarks/bench.py association --out DIR --config <config.yml> [--reference-leaves 16]
    python benchmarks/bench.py viewer --out DIR --config <config.yml> --text "red ball"
    python benchmarks/bench.py adaptive_k2 --out DIR --config <config.yml>
    python benchmarks/bench.py lift_graph --out DIR [--views 200 --gaussians 50000 --objects 10 50 100]

Timings use CUDA synchronisation (median of repeats after warm-up). Scenes made by ``oig-synthetic``
are SYNTHETIC with stand-in embeddings; real photographs (the fox capture) are used with random
weights of the real architectures, which give the networks' true cost but arbitrary masks, so the
mask-dependent stages run on a fixed, reported number of masks.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch


def sync():
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timeit(fn, repeat=10, warmup=2):
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def device_name():
    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"


def save(out: Path, name: str, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name(), "torch": torch.__version__, **result}
    (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    print(name, json.dumps(result))


# ----------------------------------------------------------------------------------------------
def bench_kmeans(a):
    from oig_nerfstudio.model.kmeans import kmeans, segmented_kmeans

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    g = torch.Generator(device=dev).manual_seed(0)
    x = torch.rand(a.points, 9, device=dev, generator=g)
    t_coarse = timeit(lambda: kmeans(x, 64, iters=10, seed=0), repeat=5, warmup=1)
    seg = torch.randint(0, 64, (a.points,), device=dev, generator=g)
    k = torch.full((64,), 10, device=dev, dtype=torch.long)
    t_fine = timeit(lambda: segmented_kmeans(x[:, :6], seg, k, 10, iters=10, seed=0), repeat=5, warmup=1)
    save(a.out, "kmeans", {"points": a.points, "coarse_k64_9d_10it_s": t_coarse,
                           "fine_64x10_6d_10it_s": t_fine, "init": "kmeans++"})


def bench_query(a):
    from oig_nerfstudio.query.field import query_leaves

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    emb = torch.nn.functional.normalize(torch.randn(a.leaves, a.dim, device=dev), dim=-1)
    valid = torch.ones(a.leaves, dtype=torch.bool, device=dev)
    leaf_ids = torch.randint(0, a.leaves, (a.gaussians,), device=dev)
    centers = torch.rand(a.leaves, 6, device=dev)
    text = torch.nn.functional.normalize(torch.randn(a.dim, device=dev), dim=0)
    t = timeit(lambda: query_leaves(text, emb, valid, leaf_ids, centers), repeat=50, warmup=5)
    save(a.out, "query", {"leaves": a.leaves, "gaussians": a.gaussians, "dim": a.dim,
                          "latency_ms_after_text_encoder": 1000 * t})


def bench_nms(a):
    from oig_nerfstudio.preprocess.mask_nms import mask_nms, mask_nms_reference

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    g = torch.Generator().manual_seed(0)
    H, W, n = a.height, a.width, a.masks
    # random boxes and ellipses, some nested and duplicated, like SAM's candidates
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    cy, cx = torch.rand(n, generator=g) * H, torch.rand(n, generator=g) * W
    ry, rx = torch.rand(n, generator=g) * H / 4 + 8, torch.rand(n, generator=g) * W / 4 + 8
    masks = ((yy[None] - cy[:, None, None]) / ry[:, None, None]) ** 2 + ((xx[None] - cx[:, None, None]) / rx[:, None, None]) ** 2 < 1
    masks[n // 2 : n // 2 + n // 10] = masks[: n // 10]
    scores = torch.rand(n, generator=g) * 0.3 + 0.7
    masks, scores = masks.to(dev), scores.to(dev)
    t_fast = timeit(lambda: mask_nms(masks, scores), repeat=5, warmup=1)
    t0 = time.perf_counter()
    ref = mask_nms_reference(masks, scores)
    sync()
    t_ref = time.perf_counter() - t0
    fast = mask_nms(masks, scores)
    same = bool(torch.equal(torch.as_tensor(fast).cpu(), torch.as_tensor(ref).cpu()))
    save(a.out, "nms", {"masks": n, "height": H, "width": W, "vectorised_s": t_fast, "reference_s": t_ref,
                        "speedup": t_ref / t_fast, "same_result": same})


def _fixed_masks(h, w, n, device, seed=0):
    """n SAM-like masks (ellipses of many sizes, some nested) at h x w. [n, h, w] bool"""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    cy, cx = (torch.rand(n, generator=g) * h).to(device), (torch.rand(n, generator=g) * w).to(device)
    r = torch.exp(torch.rand(n, generator=g) * 3.0).to(device) * min(h, w) / 60
    ry, rx = r * (0.6 + torch.rand(n, generator=g).to(device)), r * (0.6 + torch.rand(n, generator=g).to(device))
    return ((yy[None] - cy[:, None, None]) / ry[:, None, None]) ** 2 + ((xx[None] - cx[:, None, None]) / rx[:, None, None]) ** 2 < 1


def bench_sam_decoder(a):
    """SAM's mask decoder on one image's point prompts: stock (the image repeated per prompt) against
    :func:`oig_nerfstudio.preprocess.sam_decoder.decode_point_prompts` (the first layer's image side once).

    The decoder has the same architecture for vit_b / vit_l / vit_h (random weights here); the image
    embedding is random. For each prompt count and precision: both timings and the largest
    difference of their logits (float32 should agree to rounding).
    """
    from oig_nerfstudio.preprocess.precision import autocast, resolve_precision
    from oig_nerfstudio.preprocess.sam_decoder import decode_point_prompts
    from oig_nerfstudio.preprocess.sam_masks import build_sam

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    sam = build_sam("vit_b", random_weights=True, device=device)
    pe_enc, dec = sam.prompt_encoder, sam.mask_decoder
    g = torch.Generator().manual_seed(0)
    emb = torch.randn(1, 256, 64, 64, generator=g).to(device)
    image_pe = pe_enc.get_dense_pe()
    rows = []
    for precision in a.precisions:
        precision = resolve_precision(precision, device, "SAM decoder")
        for n in a.prompts:
            points = (torch.rand(n, 1, 2, generator=g) * 1024).to(device)
            labels = torch.ones(n, 1, dtype=torch.int, device=device)
            with torch.no_grad():
                sparse, dense = pe_enc(points=(points, labels), boxes=None, masks=None)

                def stock():
                    with autocast(precision, device):
                        return dec(image_embeddings=emb, image_pe=image_pe, sparse_prompt_embeddings=sparse,
                                   dense_prompt_embeddings=dense, multimask_output=True)

                def shared():
                    with autocast(precision, device):
                        return decode_point_prompts(dec, emb, image_pe, sparse, dense[:1])

                diff = (stock()[0].float() - shared()[0].float()).abs().max().item()
                repeat, warmup = (a.repeat, 1) if device.type == "cuda" else (1, 0)
                t_stock, t_shared = timeit(stock, repeat, warmup), timeit(shared, repeat, warmup)
            rows.append({"prompts": n, "precision": precision, "stock_ms": 1000 * t_stock, "shared_ms": 1000 * t_shared,
                         "speedup": t_stock / t_shared, "max_abs_logit_difference": diff})
            print(rows[-1], flush=True)
    save(a.out, "sam_decoder", {"runs": rows, "threads": torch.get_num_threads()})


def bench_preprocess(a):
    """Seconds per image of SAM automatic masks + CLIP features on real photographs (random weights).

    Stage 1 (SAM) runs the real generator with the paper's settings on every photograph: image
    encoder on the image and its 4 crops, decoder on all 5 x 32 x 32 prompts, every per-candidate
    filter, once per ``--variants`` entry (``PRECISION:POINTS_PER_BATCH[:DECODER_PRECISION]``: SAM
    encoder precision, decoder batch and decoder precision, float32 when not given; the models are
    built once; a decoder batch too large for the card is halved by the generator, and the size
    used is recorded; a variant that still runs out of GPU memory is recorded as such). Random
    weights let (almost) no candidate through, so stage 2 (small-region cleaning, mask NMS, id map, CLIP crops +
    context pooling) runs on ``--masks`` fixed SAM-like masks per image, each part timed on its own
    (the cleaning also with the whole-image reference; CLIP also in float32 where the default is
    bfloat16, and its crop building alone, batched and mask by mask). ``--all-pass`` sets the filter
    thresholds to 0 so that every candidate goes through the per-candidate post-processing
    (upsampling, stability, boxes, box NMS): its worst case. The total per image is the first
    variant's SAM time plus stage 2 (the first that ran, if one ran out of memory), and also the
    fastest variant's; none if every variant did.
    """
    import dataclasses
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np
    from PIL import Image

    from oig_nerfstudio.preprocess import per_image as P
    from oig_nerfstudio.preprocess.clip_features import context_features, crop_batches, local_features
    from oig_nerfstudio.preprocess.mask_nms import mask_nms
    from oig_nerfstudio.preprocess.sam_masks import SamMaskConfig, SamMaskGenerator, _clean_mask, _clean_mask_reference, masks_to_id_map

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    paths = sorted(Path(a.images).glob("*.jpg"))[: a.num]
    images = [P.downscale_image(np.asarray(Image.open(p).convert("RGB")), 1080) for p in paths]
    sam_cfg = SamMaskConfig(points_per_side=a.points_per_side)
    if a.all_pass:  # every candidate passes the per-mask filters: the post-processing's worst case
        sam_cfg = SamMaskConfig(points_per_side=a.points_per_side, pred_iou_thresh=0.0, stability_score_thresh=0.0)
    cfg = P.PreprocessConfig(random_weights=True, sam_model_type=a.sam_model, sam=sam_cfg)
    t0 = time.perf_counter()
    models = P.load_models(cfg, dev)
    sync()
    result = {"images": len(images), "preprocess_size": list(images[0].shape[:2]), "model_load_s": time.perf_counter() - t0,
              "sam": f"{a.sam_model} random weights", "points_per_side": a.points_per_side,
              "crop_n_layers": sam_cfg.crop_n_layers, "all_candidates_pass_filters": a.all_pass,
              "clip": f"{cfg.clip_model} random weights", "fixed_masks": a.masks, "variants": {}}

    def median_after_first(ts):  # the first image pays cuDNN / allocator warm-up
        return statistics.median(ts[1:] or ts)

    for variant in a.variants.split(","):
        precision, batch, *decoder = variant.split(":")
        gen = SamMaskGenerator(models.sam.model, dataclasses.replace(sam_cfg, encoder_precision=precision,
                                                                        points_per_batch=int(batch),
                                                                        decoder_precision=(decoder or ["float32"])[0]))
        times, survivors, out = [], [], None  # frees the previous variant's last masks, so this variant's peak is its own
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        try:
            for img in images:
                sync()
                t = time.perf_counter()
                out = gen.masks_for_level(img, "whole")
                sync()
                times.append(time.perf_counter() - t)
                survivors.append(len(out))
        except torch.cuda.OutOfMemoryError as err:  # a batch too large for the card: recorded, the others still run
            result["variants"][variant] = {"out_of_memory": str(err).splitlines()[0]}
            print(variant, "out of memory", flush=True)
            continue  # (the next variant empties the cache first, once this traceback is gone)
        result["variants"][variant] = {"sam_s_per_image": median_after_first(times), "first_image_s": times[0],
                                       "sam_survivors_random_weights": survivors,
                                       "encoder_precision": gen.encoder_precision,
                                       "decoder_precision": gen.decoder_precision,
                                       "points_per_batch_used": gen.points_per_batch,  # halved on out of memory
                                       "peak_gpu_memory_gb": (torch.cuda.max_memory_allocated() / 2**30
                                                              if torch.cuda.is_available() else None)}
        print(variant, result["variants"][variant], flush=True)

    clip32 = dataclasses.replace(models.clip, precision="float32")  # the same weights, the reference precision
    result["clip_precision"] = models.clip.precision
    parts = {k: [] for k in ("clean", "clean_reference", "nms", "id_map", "clip_local", "clip_context",
                             "clip_local_float32", "clip_context_float32", "clip_crops_batched", "clip_crops_per_mask",
                             "clip_local_unpadded")}
    informational = ("clean_reference", "clip_local_float32", "clip_context_float32", "clip_crops_batched",
                     "clip_crops_per_mask", "clip_local_unpadded")  # comparisons, or parts of clip_local: not in the total

    def crops(img, m, batched):  # the crops clip_local encodes (boxes + crop building), without the encoder
        timg = torch.from_numpy(img).to(dev).permute(2, 0, 1)
        return list(crop_batches(timg, m, models.clip.input_size, cfg.clip_batch_size, batched))

    def timed(name, fn):
        sync()
        t = time.perf_counter()
        out = fn()
        sync()
        parts[name].append(time.perf_counter() - t)
        return out

    area = sam_cfg.min_mask_region_area
    for i, img in enumerate(images):
        h, w = img.shape[:2]
        masks = _fixed_masks(h, w, a.masks, dev, seed=i)
        scores = torch.rand(a.masks, device=dev) * 0.3 + 0.7
        # small-region cleaning of every candidate (SAM's min_mask_region_area step, threads as the generator)
        with ThreadPoolExecutor(models.sam.num_threads) as pool:
            timed("clean", lambda: list(pool.map(lambda m: _clean_mask(m, area), list(masks.cpu().numpy()))))
            timed("clean_reference", lambda: list(pool.map(lambda m: _clean_mask_reference(m, area), list(masks.cpu().numpy()))))
        keep = timed("nms", lambda: mask_nms(masks, scores))
        m = masks[keep]
        id_map = timed("id_map", lambda: masks_to_id_map(m))
        timed("clip_local", lambda: local_features(img, m, models.clip, batch_size=cfg.clip_batch_size))
        timed("clip_context", lambda: context_features(img, id_map, models.clip, num_masks=m.shape[0]))
        timed("clip_crops_batched", lambda: crops(img, m, True))
        timed("clip_crops_per_mask", lambda: crops(img, m, False))
        # crop batches not padded to crop_bucket's sizes (the earlier behaviour): each image's mask count is a new shape
        timed("clip_local_unpadded", lambda: local_features(img, m, models.clip, batch_size=cfg.clip_batch_size,
                                                            pad_batches=False))
        if clip32.precision != models.clip.precision:  # on CUDA: the float32 reference, for comparison
            timed("clip_local_float32", lambda: local_features(img, m, clip32, batch_size=cfg.clip_batch_size))
            timed("clip_context_float32", lambda: context_features(img, id_map, clip32, num_masks=m.shape[0]))
    stage2 = {k: median_after_first(v) for k, v in parts.items() if v}
    rest = sum(v for k, v in stage2.items() if k not in informational)
    timed_variants = {k: v for k, v in result["variants"].items() if "sam_s_per_image" in v}
    result.update({"stage2_s_per_image": stage2, "clean_nms_idmap_clip_s_per_image": rest,
                   "masks_after_nms_example": int(keep.numel())})
    if timed_variants:  # (none when every variant ran out of memory: stage 2 is still recorded)
        first = next(iter(timed_variants.values()))["sam_s_per_image"]
        best_name, best = min(timed_variants.items(), key=lambda kv: kv[1]["sam_s_per_image"])
        result.update({"total_s_per_image_first_variant": first + rest, "fastest_variant": best_name,
                       "total_s_per_image_fastest_variant": best["sam_s_per_image"] + rest})
    save(a.out, "preprocess_all_pass" if a.all_pass else "preprocess", result)


def _load(config):
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipe, _, _ = eval_setup(Path(config), test_mode="val")
    return pipe


def bench_association(a):
    from oig_nerfstudio.model import association as A
    from oig_nerfstudio.model import association_reference as R

    pipe = _load(a.config)
    model, dm = pipe.model, pipe.datamanager
    t0 = time.perf_counter()
    inputs = A.build_inputs(model, dm)
    sync()
    t_inputs = time.perf_counter() - t0
    fast = A.associate_fast(model.backend, inputs, batch_pixels=model.config.association_batch_pixels)
    fast = A.associate_fast(model.backend, inputs, batch_pixels=model.config.association_batch_pixels)  # warm
    # reference on a subset of leaves, extrapolated to all (it makes one call per leaf and view)
    sub = A.AssociationInputs(**{**vars(inputs)})
    keep = inputs.leaf_ids < a.reference_leaves
    sub.leaf_ids = torch.where(keep, inputs.leaf_ids, torch.full_like(inputs.leaf_ids, 10**9))
    sub.num_leaves = a.reference_leaves
    ref = R.associate_reference(model.backend, sub)
    fsel = fast.leaf_index < a.reference_leaves
    same = (torch.equal(fast.leaf_index[fsel], ref.leaf_index) and torch.equal(fast.view_index[fsel], ref.view_index)
            and torch.equal(fast.mask_index[fsel], ref.mask_index))
    per_leaf = ref.seconds / a.reference_leaves
    V = inputs.viewmats.shape[0]
    save(a.out, "association", {
        "leaves": inputs.num_leaves, "views": V, "gaussians": int(inputs.means.shape[0]),
        "resolution": [inputs.height, inputs.width], "inputs_s": t_inputs,
        "fast_s": fast.seconds, "fast_calls": fast.num_calls, "fast_pairs": fast.num_pairs_rendered,
        "reference_s_measured": ref.seconds, "reference_leaves_measured": a.reference_leaves,
        "reference_s_extrapolated": per_leaf * inputs.num_leaves, "reference_calls": inputs.num_leaves * V,
        "speedup": per_leaf * inputs.num_leaves / fast.seconds, "same_matches_on_subset": bool(same),
        "matches": int(fast.leaf_index.numel())})


def bench_association_gt(a):
    """Association fast path vs the per-leaf reference at realistic scale, from a SYNTHETIC scene's ground
    truth (no training needed): Gaussians are the seed points, leaves are k-means pieces of the GT
    instances (about ``--leaves`` in all), masks are the GT instance masks, features per instance."""
    import numpy as np

    from oig_nerfstudio.data.dataparser import OIGDataParserConfig, read_ply_points
    from oig_nerfstudio.data.gt_masks import MASK_BACKGROUND, read_gt_masks
    from oig_nerfstudio.model import association as A
    from oig_nerfstudio.model import association_reference as R
    from oig_nerfstudio.model.kmeans import segmented_kmeans
    from oig_nerfstudio.model.openinsgaussian import OpenInsGaussianModelConfig
    from oig_nerfstudio.model.rendering import get_viewmat

    defaults = OpenInsGaussianModelConfig()  # the model's association rules (silhouette alpha, score threshold)

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    scene = Path(a.scene)
    outs = OIGDataParserConfig(data=scene, eval_mode="all").setup().get_dataparser_outputs("train")
    xyz, _ = read_ply_points(scene / "points3D.ply")
    labels = torch.from_numpy(np.load(scene / "points3D_labels.npy")).long().to(dev)
    T, sc = outs.dataparser_transform, outs.dataparser_scale
    pts = torch.from_numpy(xyz)
    means = ((torch.cat([pts, torch.ones_like(pts[:, :1])], 1) @ T.T) * sc).to(dev)
    N = means.shape[0]
    K = int(labels.max()) + 1
    counts = torch.bincount(labels, minlength=K)
    # leaves in proportion to the instance's points, so about --leaves in all (the floor, most of the points,
    # gets most of them; a cap of 64 per instance gave about half of --leaves)
    k_per = torch.clamp((counts.float() / N * a.leaves).round().long(), 1, a.leaves)
    res = segmented_kmeans(means, labels, k_per, int(k_per.max()), iters=5, seed=0)
    pair = labels * int(k_per.max()) + res.labels
    _, leaf_ids = torch.unique(pair, return_inverse=True)
    L = int(leaf_ids.max()) + 1
    g = torch.Generator(device=dev).manual_seed(0)
    inst_feat = torch.rand(K, 6, device=dev, generator=g)
    leaf_inst = torch.zeros(L, dtype=torch.long, device=dev).scatter_(0, leaf_ids, labels)
    leaf_feat = (inst_feat[leaf_inst] + 0.02 * torch.randn(L, 6, device=dev, generator=g)).clamp(0, 1)
    d = a.downscale
    cams = outs.cameras.to(dev)
    V = len(cams)
    W, H = int(cams.width[0]) // d, int(cams.height[0]) // d
    Ks = cams.get_intrinsics_matrices().to(dev)
    Ks[:, :2] /= d
    t0 = time.perf_counter()
    gt = read_gt_masks(scene / "gt_masks.npz")
    maps = []
    for p in outs.image_filenames:
        m = torch.from_numpy(gt[Path(p).stem].astype(np.int64))[d // 2 :: d, d // 2 :: d][:H, :W]
        m[m == MASK_BACKGROUND] = -1
        maps.append(m)
    mask_maps = torch.stack(maps).to(dev)
    print(f"association_gt: {V} mask maps of {H}x{W} read in {time.perf_counter() - t0:.1f} s", flush=True)
    M = K
    flat = (torch.arange(V, device=dev)[:, None, None] * M + mask_maps.clamp_min(0))[mask_maps >= 0]
    areas = torch.bincount(flat, minlength=V * M).reshape(V, M)
    inputs = A.AssociationInputs(
        means=means, quats=torch.tensor([[1.0, 0, 0, 0]], device=dev).expand(N, 4).contiguous(),
        scales=torch.full((N, 3), a.scale, device=dev), opacities=torch.full((N,), 0.9, device=dev),
        leaf_ids=leaf_ids, leaf_features=leaf_feat[leaf_ids], viewmats=get_viewmat(cams.camera_to_worlds), Ks=Ks,
        sizes=torch.tensor([[W, H]] * V, device=dev), mask_maps=mask_maps, mask_areas=areas,
        mask_features=inst_feat[None].expand(V, M, 6).contiguous(), num_leaves=L,
        silhouette_threshold=defaults.silhouette_threshold, score_threshold=defaults.association_threshold)
    backend = "gsplat" if dev == "cuda" else "torch"
    A.associate_fast(backend, inputs, batch_pixels=a.batch_pixels)  # warm-up
    fast = A.associate_fast(backend, inputs, batch_pixels=a.batch_pixels)
    print(f"association_gt: fast path {fast.seconds:.2f} s ({fast.num_calls} calls, {L} leaves)", flush=True)
    sub = A.AssociationInputs(**{**vars(inputs)})
    sub.leaf_ids = torch.where(leaf_ids < a.reference_leaves, leaf_ids, torch.full_like(leaf_ids, 10**9))
    sub.num_leaves = a.reference_leaves
    ref = R.associate_reference(backend, sub)
    fsel = fast.leaf_index < a.reference_leaves
    same = (torch.equal(fast.leaf_index[fsel], ref.leaf_index) and torch.equal(fast.view_index[fsel], ref.view_index)
            and torch.equal(fast.mask_index[fsel], ref.mask_index))
    correct = float((leaf_inst[fast.leaf_index] == fast.mask_index).float().mean()) if fast.leaf_index.numel() else 0.0
    per_leaf = ref.seconds / a.reference_leaves
    save(a.out, "association_gt", {
        "scene": "synthetic (oig-synthetic), GT leaves", "leaves": L, "views": V, "gaussians": N,
        "resolution": [H, W], "fast_s": fast.seconds, "fast_calls": fast.num_calls,
        "fast_pairs_rendered": fast.num_pairs_rendered, "reference_leaves_measured": a.reference_leaves,
        "reference_s_measured": ref.seconds, "reference_s_extrapolated": per_leaf * L, "reference_calls": L * V,
        "speedup": per_leaf * L / fast.seconds, "same_matches_on_subset": bool(same),
        "matches": int(fast.leaf_index.numel()), "matches_to_own_instance": correct})


def bench_instance_losses(a):
    """The instance stage's losses on one view, forward + backward: the two separate functions (the
    reference) against ``instance_stage_losses`` (one pass), and that one pass as it was before its
    statistics went sort-free (``sorted_one_pass``: masked pixels gathered, ids numbered by a sort); with the
    view's layout kept (training), the hand-written backward (the library's) against autograd's, at full size and on
    a 16x16 map (``tiny_*``: next to no kernel work, so the host's cost per call). SYNTHETIC
    mask map: ``--masks`` random rectangles painted largest first (78% of the pixels covered at 960x540)."""
    from oig_nerfstudio.model import instance_losses as il

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    g = torch.Generator().manual_seed(0)
    H, W = a.height, a.width
    mask_map = torch.full((H, W), -1, dtype=torch.long)
    sizes = torch.rand(a.masks, 2, generator=g).sort(0, descending=True).values * 0.5 + 0.05
    for i, (h, w) in enumerate(sizes.tolist()):
        y = int(torch.randint(0, max(1, int(H * (1 - h))), (1,), generator=g))
        x = int(torch.randint(0, max(1, int(W * (1 - w))), (1,), generator=g))
        mask_map[y : y + int(H * h), x : x + int(W * w)] = i
    mask_map = mask_map.to(dev)
    feat = torch.rand(H, W, 6, generator=g).to(dev).requires_grad_(True)

    def separate():
        feat.grad = None
        ls = il.intra_mask_smoothing_loss(feat, mask_map)
        lc = il.inter_mask_contrastive_loss(il.mask_mean_features(feat, mask_map)[0])
        (0.1 * ls + lc).backward()

    def one_pass():
        feat.grad = None
        ls, lc = il.instance_stage_losses(feat, mask_map)
        (0.1 * ls + lc).backward()

    def sorted_one_pass():
        """The earlier one pass: masked pixels gathered, ids numbered by torch.unique (the baseline)."""
        feat.grad = None
        flat, ids = feat.reshape(-1, 6), mask_map.reshape(-1)
        masked = ids >= 0
        pix = flat[masked]
        _, row, counts = torch.unique(ids[masked], sorted=True, return_inverse=True, return_counts=True)
        means = pix.new_zeros(counts.shape[0], 6).index_add_(0, row, pix) / counts[:, None]
        dist = (pix - means.index_select(0, row)).square().sum(-1).clamp_min(1e-30).sqrt()
        ls = (dist.new_zeros(counts.shape[0]).index_add_(0, row, dist) / counts).mean()
        (0.1 * ls + il.inter_mask_contrastive_loss(means)).backward()

    kept = il.mask_layout(mask_map)  # what training does: the view's layout made once
    kept_plain = il.mask_layout(mask_map, groups=1)

    def one_pass_kept_on(layout, f, masks, backward="written"):
        def run():
            f.grad = None
            ls, lc = il.instance_stage_losses(f, masks, layout=layout, backward=backward)
            (0.1 * ls + lc).backward()
        return run

    def one_pass_kept(layout):
        return one_pass_kept_on(layout, feat, mask_map)

    t_sep, t_one = timeit(separate, repeat=a.repeat), timeit(one_pass, repeat=a.repeat)
    t_kept, t_kept_plain = timeit(one_pass_kept(kept), repeat=a.repeat), timeit(one_pass_kept(kept_plain), repeat=a.repeat)
    t_sorted = timeit(sorted_one_pass, repeat=a.repeat)

    t_autograd = timeit(one_pass_kept_on(kept, feat, mask_map, "autograd"), repeat=a.repeat)
    # the host's share: the same losses on a 16x16 map (their kernels take next to nothing there)
    tiny_masks = mask_map[:: max(1, H // 16), :: max(1, W // 16)][:16, :16].contiguous()
    tiny_feat = torch.rand(*tiny_masks.shape, 6, generator=g).to(dev).requires_grad_(True)
    tiny_layout = il.mask_layout(tiny_masks)
    t_tiny_fused = timeit(one_pass_kept_on(tiny_layout, tiny_feat, tiny_masks), repeat=a.repeat * 5)
    t_tiny_autograd = timeit(one_pass_kept_on(tiny_layout, tiny_feat, tiny_masks, "autograd"), repeat=a.repeat * 5)
    interleaved_gather = il.gather_slots
    il.gather_slots = lambda values, slot, spread, layout: values.index_select(0, slot)  # the gather as it was
    try:  # on autograd's path, whose backward scatters through the gather (the written backward never does)
        t_kept_plain_gather = timeit(one_pass_kept_on(kept, feat, mask_map, "autograd"), repeat=a.repeat)
    finally:
        il.gather_slots = interleaved_gather
    separate()
    g_sep = feat.grad.clone()
    sorted_one_pass()
    g_sorted = feat.grad.clone()
    one_pass()
    save(a.out, "instance_losses", {
        "resolution": [H, W], "masks": a.masks, "masked_fraction": float((mask_map >= 0).float().mean()),
        "separate_ms": 1000 * t_sep, "one_pass_ms": 1000 * t_one, "speedup": t_sep / t_one,
        "sorted_one_pass_ms": 1000 * t_sorted, "speedup_over_sorted": t_sorted / t_one,
        "kept_layout_ms": 1000 * t_kept, "kept_layout_groups": kept.groups, "kept_layout_plain_scatter_ms": 1000 * t_kept_plain,
        "kept_layout_autograd_plain_gather_ms": 1000 * t_kept_plain_gather,
        "kept_layout_autograd_backward_ms": 1000 * t_autograd, "tiny_map": list(tiny_masks.shape),
        "tiny_fused_ms": 1000 * t_tiny_fused, "tiny_autograd_backward_ms": 1000 * t_tiny_autograd,
        "max_abs_grad_difference": float((feat.grad - g_sep).abs().max()),
        "max_abs_grad_difference_sorted": float((feat.grad - g_sorted).abs().max())})


def bench_adaptive_k2(a):
    """The fine stage's start on a trained run: the reference's per-root mask counts, the per-(root, view) loop
    against the batched path (the library's), and whether they agree."""
    from oig_nerfstudio.model import adaptive_k2 as K

    pipe = _load(a.config)
    model = pipe.model
    cameras, maps = pipe.training_views()
    if not maps:
        raise SystemExit(f"{a.config}: the run has no training mask maps (mask source none?)")
    model.build_pseudo_gt(pipe.training_views, "fine")
    args = (model, cameras, maps, model.pseudo_gt_tables, model.pseudo_gt_keep, model.source_scale())
    K.root_mask_counts_fast(*args)  # warm-up (lazy loads, kernels)
    sync()
    t0 = time.perf_counter()
    fast = K.root_mask_counts_fast(*args)
    sync()
    t_fast = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = K.root_mask_counts(*args)
    sync()
    t_ref = time.perf_counter() - t0
    save(a.out, "adaptive_k2", {
        "views": len(maps), "roots": int(model.codebook.num_roots), "gaussians": int(model.num_points),
        "resolution": list(maps[0].shape), "reference_s": t_ref, "fast_s": t_fast, "speedup": t_ref / t_fast,
        "same_counts": bool(torch.equal(fast[0], ref[0])), "same_occurrences": bool(torch.equal(fast[1], ref[1])),
        "roots_occurring": int(fast[1].any(0).sum()), "max_count": int(fast[0].max())})


def bench_viewer(a):
    from oig_nerfstudio.query.session import QuerySession

    pipe = _load(a.config)
    model, dm = pipe.model, pipe.datamanager
    model.eval()
    cam = dm.train_dataset.cameras[0:1].to(model.device)
    t_plain = timeit(lambda: model.get_outputs_for_camera(cam), repeat=10, warmup=2)
    session = QuerySession.for_model(model, data_dir=Path(dm.config.dataparser.data))
    t_q = timeit(lambda: session.set_query(a.text), repeat=10, warmup=2)
    t_active = timeit(lambda: model.get_outputs_for_camera(cam), repeat=10, warmup=2)
    save(a.out, "viewer", {"resolution": [int(cam.height), int(cam.width)], "gaussians": int(model.num_points),
                           "frame_ms_no_query": 1000 * t_plain, "frame_ms_query_active": 1000 * t_active,
                           "set_query_ms_including_text_lookup": 1000 * t_q})


# ----------------------------------------------------------------------------------------------
def lift_graph_votes(views: int, gaussians: int, objects: int, visible: float, seed: int = 0):
    """SYNTHETIC lifting votes: every Gaussian belongs to one of ``objects`` objects; in each view it is visible
    with probability ``visible``, and each object's visible Gaussians are one mask of that view (a member,
    weight in (0.5, 1], its centre on it): ``views x objects`` masks."""
    from oig_nerfstudio.model.lift_weights import LiftVotes

    g = torch.Generator().manual_seed(seed)
    obj = torch.randint(0, objects, (gaussians,), generator=g)
    vis = torch.rand(views, gaussians, generator=g) < visible
    gi, v = torch.nonzero(vis.T, as_tuple=True)  # sorted by Gaussian
    mask = v * objects + obj[gi]
    weight = 0.5 + 0.5 * torch.rand(gi.numel(), generator=g)
    ones = torch.ones(gi.numel(), dtype=torch.bool)
    total = torch.zeros(gaussians).index_add_(0, gi, weight)
    mask_view = torch.arange(views).repeat_interleave(objects)
    return LiftVotes(gi, mask, weight, ones, ones.clone(), vis, total, mask_view, torch.arange(objects).repeat(views))


def _lift_graph_child(args, queue):
    import resource

    views, gaussians, objects, visible, graph, max_elements, device = args
    from oig_nerfstudio.model.lift_grouping import group_masks

    votes = lift_graph_votes(views, gaussians, objects, visible)
    if device == "cuda":
        votes = dataclasses.replace(votes, **{k: v.cuda() for k, v in vars(votes).items() if torch.is_tensor(v)})
        torch.cuda.reset_peak_memory_stats()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    sync()
    t = time.perf_counter()
    try:
        groups = group_masks(votes, 0.5, 0.8, 0.15, 2, 0.3, max_elements=max_elements, graph=graph)
    except (RuntimeError, MemoryError) as err:  # out of memory
        queue.put({"error": str(err).splitlines()[0][:200]})
        return
    sync()
    seconds = time.perf_counter() - t
    peak = (torch.cuda.max_memory_allocated() if device == "cuda"
            else (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024)
    queue.put({"seconds": seconds, "peak_bytes": int(peak), "num_links": groups.num_links,
               "num_parts": groups.num_parts, "num_objects": groups.num_objects,
               "part_of_gaussian_sum": int(groups.part_of_gaussian.sum())})


def bench_lift_graph(a):
    """The lifting's mask graph, the dense [M, M] products against the sparse co-member pairs, on SYNTHETIC votes
    (:func:`lift_graph_votes`): wall seconds of ``group_masks`` and its peak memory (CUDA: allocated, votes
    included; CPU: the growth of the process's resident high-water mark past the votes), each run in a fresh
    process; both must give the same grouping."""
    import multiprocessing as mp

    device = "cuda" if torch.cuda.is_available() else "cpu"
    ctx = mp.get_context("spawn")
    rows = []
    for objects in a.objects:
        first = None
        for graph in a.graphs:
            q = ctx.Queue()
            proc = ctx.Process(target=_lift_graph_child,
                               args=((a.views, a.gaussians, objects, a.visible, graph, a.max_elements, device), q))
            proc.start()
            proc.join()
            res = q.get() if not q.empty() else {"error": f"the process ended with exit code {proc.exitcode}"}
            row = {"views": a.views, "gaussians": a.gaussians, "masks": a.views * objects, "graph": graph, **res}
            if "error" not in res:
                first = first or res
                row["same_grouping"] = all(res[k] == first[k] for k in ("num_links", "num_parts", "part_of_gaussian_sum"))
            rows.append(row)
            print(json.dumps(row), flush=True)
    save(a.out, "lift_graph", {"visible": a.visible, "max_elements": a.max_elements, "synthetic": True, "rows": rows})



def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("kmeans", "query", "nms", "preprocess", "sam_decoder", "association", "association_gt", "viewer",
                 "instance_losses", "adaptive_k2", "lift_graph"):
        p = sub.add_parser(name)
        p.add_argument("--out", type=Path, required=True)
        if name == "kmeans":
            p.add_argument("--points", type=int, default=1_000_000)
        if name == "query":
            p.add_argument("--leaves", type=int, default=600)
            p.add_argument("--gaussians", type=int, default=1_000_000)
            p.add_argument("--dim", type=int, default=640)
        if name == "nms":
            p.add_argument("--masks", type=int, default=200)
            p.add_argument("--height", type=int, default=1080)
            p.add_argument("--width", type=int, default=607)
        if name == "preprocess":
            p.add_argument("--images", type=Path, required=True)
            p.add_argument("--num", type=int, default=8)
            p.add_argument("--masks", type=int, default=100)
            p.add_argument("--sam-model", default="vit_h")
            p.add_argument("--points-per-side", type=int, default=32)
            p.add_argument("--variants", default="float32:64,bfloat16:64,bfloat16:256,bfloat16:64:bfloat16,bfloat16:256:bfloat16,bfloat16:1024:bfloat16",
                           help="SAM runs to time, each ENCODER_PRECISION:POINTS_PER_BATCH[:DECODER_PRECISION] (models built once)")
            p.add_argument("--all-pass", action="store_true",
                           help="thresholds 0: every SAM candidate reaches the box NMS and mask post-processing")
        if name == "sam_decoder":
            p.add_argument("--prompts", type=int, nargs="+", default=[64, 256])
            p.add_argument("--precisions", nargs="+", default=["float32", "bfloat16"])
            p.add_argument("--repeat", type=int, default=10, help="timed repeats on CUDA (one on the CPU)")
        if name in ("association", "viewer", "adaptive_k2"):
            p.add_argument("--config", type=Path, required=True)
        if name == "association":
            p.add_argument("--reference-leaves", type=int, default=16)
        if name == "viewer":
            p.add_argument("--text", default="red ball")
        if name == "instance_losses":
            p.add_argument("--height", type=int, default=1080)
            p.add_argument("--width", type=int, default=1920)
            p.add_argument("--masks", type=int, default=30)
            p.add_argument("--repeat", type=int, default=20)
        if name == "association_gt":
            p.add_argument("--scene", type=Path, required=True)
            p.add_argument("--leaves", type=int, default=600)
            p.add_argument("--downscale", type=int, default=2)
            p.add_argument("--scale", type=float, default=0.01)
            p.add_argument("--batch-pixels", type=int, default=1 << 25)
            p.add_argument("--reference-leaves", type=int, default=12)
        if name == "lift_graph":
            p.add_argument("--views", type=int, default=200)
            p.add_argument("--gaussians", type=int, default=50_000)
            p.add_argument("--objects", type=int, nargs="+", default=[10, 50, 100], help="masks per view")
            p.add_argument("--visible", type=float, default=0.3, help="chance that a Gaussian is visible in a view")
            p.add_argument("--graphs", nargs="+", default=["dense", "sparse"], choices=["dense", "sparse"])
            p.add_argument("--max-elements", type=int, default=1 << 27, help="model.lift_batch_elements")
    a = ap.parse_args()
    globals()[f"bench_{a.cmd}"](a)


if __name__ == "__main__":
    main()
