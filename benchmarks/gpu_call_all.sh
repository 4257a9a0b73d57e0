#!/usr/bin/env bash
# The whole GPU benchmark suite in one device call (<= 9.5 min) on a fresh machine, in order of
# priority; every step writes its results under $R as it finishes (packed into $OUT/results.tgz) and steps are skipped when the
# call's time is nearly up (listed in skipped.txt).
#  - gsplat's CUDA build runs in the background while the steps that do not need it run:
#    k-means at 10^6, query latency, mask-NMS speed-up, preprocessing s/image on the fox photographs
#    (SAM ViT-H + ConvNeXt CLIP, random weights), and the generation of a realistic SYNTHETIC scene
#    (200 views at 1920x1080, 8 objects, 2*10^5 seed points, 640-D stand-in embeddings, 10% corrupted);
#    the build is then saved to $R (carry it as .gsplat_build/ to skip the compile next time);
#  - association fast path vs the per-leaf reference on that scene's ground-truth leaves (960x540);
#  - openinsgaussian end to end on a stated fraction of the default schedule (stage step times,
#    peak memory, association + aggregation), the viewer's frame time with a query;
#  - stock splatfacto on the same scene; then, if time is left, the rest of benchmarks/gpu_call_rest.sh.
# Carry .whl and .fox (and .gsplat_build if saved before).
set -o pipefail
LIMIT=${LIMIT:-560}
source benchmarks/gpu_env.sh  # (also defines step / budget)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/device.txt
python3 -c "import torch; print('torch', torch.__version__)" | tee -a $R/device.txt
gsplat_build_bg
benches_without_gsplat 3
t0=$SECONDS
step 150 oig-synthetic --output /tmp/real --num-views 200 --width 1920 --height 1080 --num-points 200000 \
  --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --corrupt-fraction 0.1 \
  --no-progress > /tmp/gen.log 2>&1
echo "generate exit $? in $(( SECONDS - t0 )) s" | tee $R/e2e.txt; du -sh /tmp/real | tee -a $R/e2e.txt
gsplat_wait 400; gsplat_save
step 60 $B association_gt --out $R --scene /tmp/real --leaves 600 --downscale 2 --reference-leaves 8 2>&1 | tail -1
# 2.6% of the default schedule (70k steps): RGB 1000, instance 300, coarse 200, fine 300
S="--pipeline.model.rgb-end-step 1000 --pipeline.model.instance-end-step 1300 --pipeline.model.coarse-end-step 1500 --pipeline.model.fine-end-step 1800 --max-num-iterations 1800 --pipeline.model.codebook-update-every 100 --optimizers.means.scheduler.max-steps 1000 --pipeline.model.stop-split-at 1000"
t0=$SECONDS
step 150 ns-train openinsgaussian --data /tmp/real --output-dir /tmp/runs --vis tensorboard --steps-per-eval-image 100000 \
  --steps-per-save 100000 --pipeline.model.background-color white $S > /tmp/train.log 2>&1
echo "openinsgaussian exit $? in $(( SECONDS - t0 )) s" | tee -a $R/e2e.txt
grep -E "Language bound|Masks ready|ssociation|train_iteration" /tmp/train.log | tail -6 >> $R/e2e.txt; tail -c 3000 /tmp/train.log > $R/train_tail.log
cfg=$(find /tmp/runs -name config.yml | head -1)
cp $(dirname "$cfg")/stage_stats.json $R/ 2>/dev/null; cat $R/stage_stats.json 2>/dev/null
[ -n "$cfg" ] && step 40 $B viewer --out $R --config $cfg --text "red ball" 2>&1 | tail -1
t0=$SECONDS
step 60 python3 benchmarks/stock_splatfacto.py --data /tmp/real --output-dir /tmp/sf --vis tensorboard \
  --max-num-iterations 1000 --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white \
  colmap --colmap-path sparse/0 --downscale-factor 1 > /tmp/sf.log 2>&1
echo "splatfacto exit $? in $(( SECONDS - t0 )) s" | tee -a $R/e2e.txt
grep -E "train_iteration|get_train_loss" /tmp/sf.log | tail -3 >> $R/e2e.txt; tail -c 1500 /tmp/sf.log > $R/sf_tail.log
cat $R/e2e.txt; echo "main part done at $SECONDS s"; pack
source benchmarks/gpu_call_rest.sh
