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
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/device.txt
gsplat_build_bg
benches_without_gsplat 3
t0=$SECONDS
step 60 oig-synthetic --output /tmp/real --num-views 200 --width 960 --height 540 --num-points 100000 \
  --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --corrupt-fraction 0.1 \
  --no-progress > /tmp/gen.log 2>&1
echo "generate exit $? in $(( SECONDS - t0 )) s" | tee $R/gen.txt
gsplat_wait $(( LIMIT - 30 ))
step 45 $B association_gt --out $R --scene /tmp/real --leaves 600 --downscale 1 --reference-leaves 6 2>&1 | tail -1
S="--pipeline.model.rgb-end-step 500 --pipeline.model.instance-end-step 700 --pipeline.model.coarse-end-step 800 --pipeline.model.fine-end-step 1000 --max-num-iterations 1000 --pipeline.model.codebook-update-every 100 --optimizers.means.scheduler.max-steps 500 --pipeline.model.stop-split-at 500"
t0=$SECONDS
step 90 ns-train openinsgaussian --data /tmp/real --output-dir /tmp/runs --vis tensorboard --steps-per-eval-image 100000 \
  --steps-per-save 100000 --pipeline.model.background-color white $S > /tmp/train.log 2>&1
echo "openinsgaussian exit $? in $(( SECONDS - t0 )) s" | tee $R/e2e.txt
grep -E "Language bound|Masks ready|ssociation|train_iteration" /tmp/train.log | tail -6 >> $R/e2e.txt; tail -c 3000 /tmp/train.log > $R/train_tail.log
cfg=$(find /tmp/runs -name config.yml | head -1); cp $(dirname "$cfg")/stage_stats.json $R/ 2>/dev/null; cat $R/stage_stats.json
t0=$SECONDS
step 45 python3 benchmarks/stock_splatfacto.py --data /tmp/real --output-dir /tmp/sf --vis tensorboard \
  --max-num-iterations 500 --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white \
  colmap --colmap-path sparse/0 --downscale-factor 1 > /tmp/sf.log 2>&1
echo "splatfacto exit $? in $(( SECONDS - t0 )) s" | tee -a $R/e2e.txt; grep -E "train_iteration" /tmp/sf.log | tail -2 >> $R/e2e.txt
[ -n "$cfg" ] && step 30 $B viewer --out $R --config $cfg --text "red ball" 2>&1 | tail -1
pack; echo "total $SECONDS s"; kill $GSPLAT_PID 2>/dev/null
