#!/usr/bin/env bash
# The whole GPU benchmark suite in one device call (<= 9.5 min) on a fresh machine, in order of
# priority; every step writes its results under $R as it finishes (packed into $OUT/results.tgz) and steps are skipped when the
# call's time is nearly up (listed in skipped.txt). (gpu_call_parts.sh runs the same over three calls.)
#  - gsplat's CUDA build runs in the background while the steps that do not need it run:
#    k-means at 10^6, query latency, mask-NMS speed-up, the generation of a realistic SYNTHETIC scene
#    (200 views at 1920x1080, 8 objects, 2*10^5 seed points, 640-D stand-in embeddings, 10% corrupted),
#    preprocessing s/image on the fox photographs (SAM ViT-H + ConvNeXt CLIP, random weights; on a
#    host loaded by the build, so an upper bound); the build is then saved to $OUT (carry it as
#    .gsplat_build/ to skip the compile next time);
#  - openinsgaussian end to end on a stated fraction of the default schedule (stage step times,
#    peak memory, association + aggregation), the viewer's frame time with a query;
#  - association fast path vs the per-leaf reference on the scene's ground-truth leaves (960x540);
#  - stock splatfacto on the same scene; then, if time is left, the rest of benchmarks/gpu_call_rest.sh.
# Carry .whl and .fox (and .gsplat_build if saved before).
set -o pipefail
LIMIT=${LIMIT:-560}
source benchmarks/gpu_env.sh  # (also defines step / budget)
device_info
gsplat_build_bg
step 40 $B kmeans --out $R 2>&1 | tail -1
step 30 $B query --out $R 2>&1 | tail -1
step 50 $B nms --out $R --masks 200 2>&1 | tail -1
gen_scene 150 1920 1080 200000
step 130 $B preprocess --out $R --images .fox/images --num 3 --masks 100 2>&1 | tail -6
step 40 $B sam_decoder --out $R 2>&1 | tail -1
gsplat_wait 400; gsplat_save
# 2.6% of the default schedule (70k steps): RGB 1000, instance 300, coarse 200, fine 300
train_oig 200 --pipeline.model.rgb-end-step 1000 --pipeline.model.instance-end-step 1300 --pipeline.model.coarse-end-step 1500 \
  --pipeline.model.fine-end-step 1800 --max-num-iterations 1800 --pipeline.model.codebook-update-every 100 \
  --optimizers.means.scheduler.max-steps 1000 --pipeline.model.stop-split-at 1000 \
  --optimizers.ins-feat.optimizer.lr 0.02
[ -n "$cfg" ] && step 40 $B viewer --out $R --config $cfg --text "red ball" 2>&1 | tail -1
step 60 $B association_gt --out $R --scene /tmp/real --leaves 600 --downscale 2 --reference-leaves 8 2>&1 | tail -1
train_splatfacto 60 1000
cat $R/e2e.txt; echo "main part done at $SECONDS s"; pack
source benchmarks/gpu_call_rest.sh
