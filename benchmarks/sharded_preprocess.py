"""Sharded preprocessing benchmark: seconds and images/s of preprocess_images per worker count.

    python benchmarks/sharded_preprocess.py --images DIR --num N --workers 1 2 4 --out DIR \\
        [--sam-model vit_h] [--points-per-side 32] [--crop-n-layers 1] [--accept-all-masks]

Runs ``preprocess_images`` (SAM automatic masks + CLIP local and context features) on the first N
jpgs of DIR, each downscaled by the preprocessing's own rule (``downscale_image``, max_height
1080), once per worker count (``num_workers``; 1 = the in-process path), each into a fresh cache
folder, and writes ``<out>/sharded_preprocess.json``. Times are wall-clock seconds of the whole
call, starting the workers and building their models included: what a user waits for.

The real architectures run with random weights (``random_weights=True``): the networks' true cost,
but arbitrary masks. Random weights let (almost) no SAM candidate pass its thresholds, so CLIP then
has (almost) no mask to encode; ``--accept-all-masks`` sets SAM's two thresholds and the mask NMS
score threshold to 0, so CLIP encodes every mask the NMS keeps. The masks per image are reported.

On a machine with several GPUs, N workers use ``cuda:0 .. cuda:N-1`` round-robin; with one GPU,
``--workers 1 2`` measures two processes sharing it. CPU smoke test (about 2 minutes on 2 cores;
no crop layers, so one SAM encoder pass per image):

    python benchmarks/sharded_preprocess.py --images <fox>/images --num 2 --workers 1 2 \\
        --out bench_out --sam-model vit_b --points-per-side 4 --crop-n-layers 0
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from pathlib import Path


def _digest(features) -> str:
    """One hash of every result (mask maps, scores, features): equal runs give equal digests."""
    h = hashlib.sha256()
    for f in features:
        for x in (f.mask_map, f.scores, f.local, f.context):
            if x is not None:
                h.update(x.contiguous().numpy().tobytes())
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path, required=True, help="folder of .jpg images (the first --num, sorted)")
    ap.add_argument("--num", type=int, default=16, help="images to preprocess")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to measure")
    ap.add_argument("--out", type=Path, required=True, help="folder for sharded_preprocess.json")
    ap.add_argument("--sam-model", default="vit_h", choices=["vit_h", "vit_l", "vit_b"])
    ap.add_argument("--points-per-side", type=int, default=32)
    ap.add_argument("--crop-n-layers", type=int, default=1)
    ap.add_argument("--accept-all-masks", action="store_true", help="SAM and NMS score thresholds 0: CLIP encodes every kept mask")
    ap.add_argument("--keep-caches", action="store_true", help="keep the cache folders under --out")
    a = ap.parse_args()

    import dataclasses

    import numpy as np
    import torch
    from PIL import Image

    from oig_nerfstudio.preprocess.per_image import PreprocessConfig, downscale_image
    from oig_nerfstudio.preprocess.run import preprocess_images
    from oig_nerfstudio.preprocess.sam_masks import SamMaskConfig

    paths = sorted(a.images.glob("*.jpg"))[: a.num]
    if not paths:
        raise SystemExit(f"no .jpg images in {a.images}")
    sam = SamMaskConfig(points_per_side=a.points_per_side, crop_n_layers=a.crop_n_layers)
    if a.accept_all_masks:
        sam = dataclasses.replace(sam, pred_iou_thresh=0.0, stability_score_thresh=0.0, nms_score_thresh=0.0)
    base = PreprocessConfig(sam_model_type=a.sam_model, sam=sam, random_weights=True)
    images = [downscale_image(np.asarray(Image.open(p).convert("RGB")), base.max_height) for p in paths]
    names = [p.name for p in paths]

    gpus = torch.cuda.device_count()
    result = {
        "devices": [torch.cuda.get_device_name(i) for i in range(gpus)] or ["cpu"],
        "cuda_device_count": gpus,
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "images": len(images),
        "image_size": list(images[0].shape[:2]),
        "sam": f"{a.sam_model} random weights",
        "clip": f"{base.clip_model} random weights",
        "sam_settings": dataclasses.asdict(sam),
        "runs": [],
    }
    a.out.mkdir(parents=True, exist_ok=True)
    first_digest = None
    for workers in a.workers:
        cache_dir = a.out / "sharded_preprocess_cache" / f"workers_{workers}"
        shutil.rmtree(cache_dir, ignore_errors=True)  # a fresh cache: every image is computed
        config = dataclasses.replace(base, num_workers=workers)
        start = time.perf_counter()
        out = preprocess_images(images, names, config, cache_dir, progress=False)
        seconds = time.perf_counter() - start
        assert not any(f.from_cache for f in out)
        digest = _digest(out)
        first_digest = first_digest or digest
        run = {
            "workers": workers,
            "seconds": round(seconds, 3),
            "images_per_s": round(len(images) / seconds, 4),
            "masks_per_image": round(float(np.mean([f.num_masks for f in out])), 2),
            "same_results_as_first_run": digest == first_digest,
        }
        result["runs"].append(run)
        print(json.dumps(run), flush=True)
        if not a.keep_caches:
            shutil.rmtree(cache_dir, ignore_errors=True)
    if not a.keep_caches:
        shutil.rmtree(a.out / "sharded_preprocess_cache", ignore_errors=True)
    t1 = result["runs"][0]["seconds"]
    for run in result["runs"]:
        run[f"speedup_vs_{result['runs'][0]['workers']}_workers"] = round(t1 / run["seconds"], 3)
    (a.out / "sharded_preprocess.json").write_text(json.dumps(result, indent=1))
    print("sharded_preprocess", json.dumps(result))


if __name__ == "__main__":  # needed: spawned workers import this file as __mp_main__
    main()
