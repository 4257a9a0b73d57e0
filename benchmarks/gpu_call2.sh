#!/usr/bin/env bash
# One device call (<= 10 min) of the benchmark suite; every step writes its JSON under $OUT as it
# finishes, and steps are skipped once the call's time is nearly up. Carry .whl, .fox, .gsplat_build.
#  1. k-means at 10^6 Gaussians, query latency (600 leaves, 10^6 Gaussians), mask-NMS speed-up
#  2. preprocessing s/image on the fox photographs (SAM ViT-H + ConvNeXt CLIP, random weights)
#  3. fox (real photographs, 1080x1920, OPENCV distortion): RGB training + ns-eval PSNR
#  4. a realistic SYNTHETIC scene generated there (200 views, 1920x1080, 8 objects, 2e5 points)
#  5. association fast path vs per-leaf reference on its GT leaves (~600)
#  6. openinsgaussian end to end on a stated fraction of the schedule (stage times, memory)
#  7. viewer frame time with a query; 8. stock splatfacto on the same scene
set -o pipefail
LIMIT=${LIMIT:-370}
source benchmarks/gpu_env.sh  # (also defines step / budget)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee $OUT/device.txt
B="python3 benchmarks/bench.py"
step 40 $B kmeans --out $OUT 2>&1 | tail -1
step 30 $B query --out $OUT 2>&1 | tail -1
step 60 $B nms --out $OUT --masks 200 2>&1 | tail -1
step 100 $B preprocess --out $OUT --images .fox/images --num 4 --masks 100 2>&1 | tail -1
t0=$SECONDS
step 110 ns-train openinsgaussian --data .fox --output-dir /tmp/fox --vis tensorboard --max-num-iterations 4000 \
  --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
  --pipeline.model.rgb-end-step 4000 --optimizers.means.scheduler.max-steps 4000 > /tmp/fox_train.log 2>&1
echo "fox train exit $? in $(( SECONDS - t0 )) s" | tee $OUT/fox.txt; grep -E "train_iteration" /tmp/fox_train.log >> $OUT/fox.txt
cfg=$(ls /tmp/fox/.fox/openinsgaussian/*/config.yml 2>/dev/null | head -1)
[ -n "$cfg" ] && step 40 ns-eval --load-config $cfg --output-path $OUT/fox_eval.json > /tmp/fox_eval.log 2>&1
cp $(dirname "$cfg")/stage_stats.json $OUT/fox_stage_stats.json 2>/dev/null; cat $OUT/fox.txt $OUT/fox_eval.json 2>/dev/null | head -20
t0=$SECONDS
step 150 oig-synthetic --output /tmp/real --num-views 200 --width 1920 --height 1080 --num-points 200000 \
  --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --corrupt-fraction 0.1 \
  --no-progress > /tmp/gen.log 2>&1
echo "generate exit $? in $(( SECONDS - t0 )) s" | tee $OUT/e2e.txt; du -sh /tmp/real | tee -a $OUT/e2e.txt
step 70 $B association_gt --out $OUT --scene /tmp/real --leaves 600 --reference-leaves 8 2>&1 | tail -1
S="--pipeline.model.rgb-end-step 2000 --pipeline.model.instance-end-step 2700 --pipeline.model.coarse-end-step 3000 --pipeline.model.fine-end-step 3500 --max-num-iterations 3500 --pipeline.model.codebook-update-every 250 --optimizers.means.scheduler.max-steps 2000 --pipeline.model.stop-split-at 2000"
t0=$SECONDS
step 150 ns-train openinsgaussian --data /tmp/real --output-dir /tmp/runs --vis tensorboard --steps-per-eval-image 100000 \
  --steps-per-save 100000 --pipeline.model.background-color white $S > /tmp/train.log 2>&1
echo "openinsgaussian exit $? in $(( SECONDS - t0 )) s" | tee -a $OUT/e2e.txt
grep -E "Language bound|Masks ready|train_iteration" /tmp/train.log | tail -4 >> $OUT/e2e.txt; tail -c 3000 /tmp/train.log > $OUT/train_tail.log
cfg=$(ls /tmp/runs/real/openinsgaussian/*/config.yml 2>/dev/null | head -1)
cp $(dirname "$cfg")/stage_stats.json $OUT/ 2>/dev/null
[ -n "$cfg" ] && step 40 $B viewer --out $OUT --config $cfg --text "red ball" 2>&1 | tail -1
t0=$SECONDS
step 70 python3 benchmarks/stock_splatfacto.py --data /tmp/real --output-dir /tmp/sf --vis tensorboard \
  --max-num-iterations 2000 --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white \
  colmap --colmap-path sparse/0 --downscale-factor 1 > /tmp/sf.log 2>&1
echo "splatfacto exit $? in $(( SECONDS - t0 )) s" | tee -a $OUT/e2e.txt
grep -E "train_iteration" /tmp/sf.log | tail -2 >> $OUT/e2e.txt; tail -c 1500 /tmp/sf.log > $OUT/sf_tail.log
cat $OUT/e2e.txt $OUT/stage_stats.json 2>/dev/null; echo "total $SECONDS s"
