#!/usr/bin/env bash
# The smallest useful device call (for when little device time is left), in order of priority:
# k-means at 10^6, query latency, mask-NMS speed-up, preprocessing s/image on the fox photographs
# (these need no gsplat build, which runs in the background meanwhile), a SYNTHETIC 200-view scene
# at 960x540 (the association resolution of a 1080p capture at association_downscale 2), the
# association fast path vs the per-leaf reference on its ground-truth leaves, then a short
# openinsgaussian run on that scene (stage step times, peak memory), stock splatfacto on it, and the
# viewer's frame time with a query.
# Carry .whl and .fox.
set -o pipefail
LIMIT=${LIMIT:-300}
source benchmarks/gpu_env.sh  # (also defines step / budget / pack, results in $R)
device_info
gsplat_build_bg
benches_without_gsplat 3
gen_scene 60 960 540 100000
gsplat_wait $(( LIMIT - 30 ))
step 45 $B association_gt --out $R --scene /tmp/real --leaves 600 --downscale 1 --reference-leaves 6 2>&1 | tail -1
train_oig 90 --pipeline.model.rgb-end-step 500 --pipeline.model.instance-end-step 700 --pipeline.model.coarse-end-step 800 \
  --pipeline.model.fine-end-step 1000 --max-num-iterations 1000 --pipeline.model.codebook-update-every 100 \
  --optimizers.means.scheduler.max-steps 500 --pipeline.model.stop-split-at 500 \
  --optimizers.ins-feat.optimizer.lr 0.02
train_splatfacto 45 500
[ -n "$cfg" ] && step 30 $B viewer --out $R --config $cfg --text "red ball" 2>&1 | tail -1
pack; echo "total $SECONDS s"; kill $GSPLAT_PID 2>/dev/null || true
