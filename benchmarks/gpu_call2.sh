#!/usr/bin/env bash
# Device call 2: fox RGB training + PSNR, preprocessing seconds per image on the fox photographs
# (SAM ViT-H + ConvNeXt CLIP, random weights of the real architectures), NMS speed-up, k-means at
# 10^6 Gaussians, query latency. Carry .whl, .fox and .gsplat_build.
set -o pipefail
source benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/device.txt
git log -1 --format=%H 2>/dev/null | tee -a $OUT/device.txt
B="python3 benchmarks/bench.py"
timeout 60 $B kmeans --out $OUT 2>&1 | tail -1
timeout 60 $B query --out $OUT 2>&1 | tail -1
timeout 120 $B nms --out $OUT --masks 200 2>&1 | tail -1
timeout 200 $B preprocess --out $OUT --images .fox/images --num 8 --masks 100 2>&1 | tail -3
t0=$(date +%s)
timeout 240 ns-train openinsgaussian --data .fox --output-dir /tmp/fox --vis tensorboard --max-num-iterations 10000 \
  --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
  --pipeline.model.rgb-end-step 10000 --optimizers.means.scheduler.max-steps 10000 > /tmp/fox_train.log 2>&1
echo "fox train exit $? in $(( $(date +%s) - t0 )) s" | tee $OUT/fox.txt
grep -E "train_iteration|Finished" /tmp/fox_train.log | tail -3 >> $OUT/fox.txt
cfg=$(ls /tmp/fox/.fox/openinsgaussian/*/config.yml | head -1)
timeout 90 ns-eval --load-config $cfg --output-path $OUT/fox_eval.json > /tmp/fox_eval.log 2>&1; echo "eval exit $?" >> $OUT/fox.txt
cat $OUT/fox.txt; cat $OUT/fox_eval.json
