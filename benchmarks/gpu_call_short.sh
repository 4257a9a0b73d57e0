#!/usr/bin/env bash
# A short device call (about 4 min) with the benchmarks that matter most, when device time is scarce:
# k-means at 10^6, query latency, NMS speed-up, preprocessing s/image on the fox photographs, fox RGB
# training + PSNR, and the association fast path vs the reference on a SYNTHETIC 200-view scene at the
# association resolution of a 1080p capture (960x540 = 1080p at association_downscale 2).
# Carry .whl, .fox, .gsplat_build.
set -o pipefail
LIMIT=${LIMIT:-205}
source benchmarks/gpu_env.sh  # (also defines step / budget)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/device.txt
B="python3 benchmarks/bench.py"
step 30 $B kmeans --out $OUT 2>&1 | tail -1
step 20 $B query --out $OUT 2>&1 | tail -1
step 40 $B nms --out $OUT --masks 200 2>&1 | tail -1
step 60 $B preprocess --out $OUT --images .fox/images --num 3 --masks 100 2>&1 | tail -1
t0=$SECONDS
step 70 ns-train openinsgaussian --data .fox --output-dir /tmp/fox --vis tensorboard --max-num-iterations 3000 \
  --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
  --pipeline.model.rgb-end-step 3000 --optimizers.means.scheduler.max-steps 3000 > /tmp/fox_train.log 2>&1
echo "fox train exit $? in $(( SECONDS - t0 )) s" | tee $OUT/fox.txt; grep -E "train_iteration" /tmp/fox_train.log >> $OUT/fox.txt
cfg=$(ls /tmp/fox/.fox/openinsgaussian/*/config.yml 2>/dev/null | head -1)
[ -n "$cfg" ] && step 35 ns-eval --load-config $cfg --output-path $OUT/fox_eval.json > /tmp/fox_eval.log 2>&1
cp $(dirname "$cfg")/stage_stats.json $OUT/fox_stage_stats.json 2>/dev/null; cat $OUT/fox.txt; grep -E "psnr|ssim" $OUT/fox_eval.json
t0=$SECONDS
step 45 oig-synthetic --output /tmp/real --num-views 200 --width 960 --height 540 --num-points 100000 \
  --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --no-progress > /tmp/gen.log 2>&1
echo "generate exit $? in $(( SECONDS - t0 )) s" | tee $OUT/gen.txt
step 45 $B association_gt --out $OUT --scene /tmp/real --leaves 600 --downscale 1 --reference-leaves 6 2>&1 | tail -1
echo "total $SECONDS s"
