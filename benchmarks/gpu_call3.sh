#!/usr/bin/env bash
# Device call 3: a realistic SYNTHETIC scene (200 views at 1920x1080, 8 objects, 2*10^5 seed points,
# 640-D stand-in embeddings, 10% corrupted), generated there; openinsgaussian end to end on a stated
# fraction of the schedule (stage times, peak memory, association), the association fast path
# against the per-leaf reference, viewer frame time with a query, then stock splatfacto on the same
# scene. Carry .whl and .gsplat_build.
set -o pipefail
source benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/device.txt
t0=$(date +%s)
timeout 200 oig-synthetic --output /tmp/real --num-views 200 --width 1920 --height 1080 --num-points 200000 \
  --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --corrupt-fraction 0.1 \
  --no-progress > /tmp/gen.log 2>&1
echo "generate exit $? in $(( $(date +%s) - t0 )) s" | tee $OUT/e2e.txt; du -sh /tmp/real | tee -a $OUT/e2e.txt
S="--pipeline.model.rgb-end-step 3000 --pipeline.model.instance-end-step 4000 --pipeline.model.coarse-end-step 4500 --pipeline.model.fine-end-step 5500 --max-num-iterations 5500 --pipeline.model.codebook-update-every 250 --optimizers.means.scheduler.max-steps 3000"
t0=$(date +%s)
timeout 300 ns-train openinsgaussian --data /tmp/real --output-dir /tmp/runs --vis tensorboard --steps-per-eval-image 100000 \
  --steps-per-save 100000 --pipeline.model.background-color white $S > /tmp/train.log 2>&1
echo "openinsgaussian exit $? in $(( $(date +%s) - t0 )) s" | tee -a $OUT/e2e.txt
grep -E "Language bound|Masks ready|train_iteration" /tmp/train.log | tail -4 >> $OUT/e2e.txt
cfg=$(ls /tmp/runs/real/openinsgaussian/*/config.yml | head -1)
cp $(dirname $cfg)/stage_stats.json $OUT/ 2>/dev/null
timeout 150 python3 benchmarks/bench.py association --out $OUT --config $cfg --reference-leaves 12 2>&1 | tail -1
timeout 60 python3 benchmarks/bench.py viewer --out $OUT --config $cfg --text "red ball" 2>&1 | tail -1
t0=$(date +%s)
timeout 150 python3 benchmarks/stock_splatfacto.py --data /tmp/real --output-dir /tmp/sf --vis tensorboard \
  --max-num-iterations 3000 --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white \
  colmap --colmap-path sparse/0 --downscale-factor 1 > /tmp/sf.log 2>&1
echo "splatfacto exit $? in $(( $(date +%s) - t0 )) s" | tee -a $OUT/e2e.txt
grep -E "train_iteration" /tmp/sf.log | tail -2 >> $OUT/e2e.txt; tail -c 1500 /tmp/sf.log > $OUT/sf_tail.log
cat $OUT/e2e.txt $OUT/stage_stats.json
