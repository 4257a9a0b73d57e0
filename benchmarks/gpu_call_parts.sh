#!/usr/bin/env bash
# The suite of gpu_call_all.sh split over three calls to one warm machine (each at most LIMIT s),
# so that training gets a call of its own and is not cut off by the 10-minute limit. Run PART=1,
# then PART=2, then PART=3, each straight after the last (a warm machine keeps /tmp between calls:
# the installed wheels, the gsplat build, the scene, the results in $R, which every part packs).
#  1: k-means, query latency, mask-NMS, preprocessing (host loaded by gsplat's build in the
#     background), the realistic SYNTHETIC scene (200 views 1920x1080, 8 objects, 2*10^5 points),
#     the gsplat build saved to $OUT, the association fast path vs the per-leaf reference (600 leaves);
#  2: preprocessing on a quiet host (4 fox images), openinsgaussian end to end on 2.6% of the
#     default schedule (stage step times, peak memory), the viewer's frame time with a query,
#     stock splatfacto on the same scene (regenerated first if this machine is fresh);
#  3: benchmarks/gpu_call_rest.sh without its quiet preprocessing (sharded preprocessing, fox RGB
#     training + PSNR, the SAM post-processing's worst case).
#  4: (a fresh machine, with .gsplat_build carried) part 1's scene and association, then part 2's
#     training, viewer and splatfacto.
#  5: part 4 with part 2's quiet-host preprocessing first (once the restored gsplat build has loaded,
#     or after 40 s; steps.log says which), for a session with budget for two calls: then PART=3.
#  6: (a fresh machine) the instance losses one-pass vs separate, the scene, the association speed-up (on
#     2026-12-20 part 5's 80 s for it went reading the masks: gt_masks.npz was decompressed once per view, since
#     fixed), then the RGB and instance stages at full resolution, and stock splatfacto at full resolution; on an
#     H100 first the quiet-host preprocessing with the default SAM settings and 256 prompts per batch.
#  7: (a fresh machine) the instance losses (sort-free against sorted), part 6's H100 preprocessing, the association speed-up at about 600 leaves (part 6 on
#     2026-12-20 had 290: a cap of 64 leaves per instance), then all four stages at full resolution in one run
#     and stock splatfacto at full resolution, the console's step times of both kept (console_*.txt).
#  9: part 7 for a short budget (~250 s): no preprocessing, no splatfacto, the four stages 200/200/150/150 steps.
#  8: (straight after 7, warm) peak memory at a densified Gaussian count: the RGB stage to step 10000 (densification's
#     default end) on the default coarse-to-fine resolutions, then 300 instance, 200 coarse and 200 fine steps.
# Carry .whl and .fox (and .gsplat_build if saved).  usage: PART=1 LIMIT=540 bash benchmarks/gpu_call_parts.sh
set -o pipefail
LIMIT=${LIMIT:-540}
source benchmarks/gpu_env.sh
# openinsgaussian end to end on /tmp/real, 2.6% of the default schedule (70k steps): RGB 1000, instance
# 300, coarse 200, fine 300 (instance-feature lr 0.02, as the compressed schedules use: with the default
# 0.001, 300 instance steps leave the features near their random start and no leaf matches a mask, as
# on 2026-12-19); then the viewer's frame time with a query, and stock splatfacto on the same scene
train_e2e() {
  train_oig 240 --pipeline.model.rgb-end-step 1000 --pipeline.model.instance-end-step 1300 --pipeline.model.coarse-end-step 1500 \
    --pipeline.model.fine-end-step 1800 --max-num-iterations 1800 --pipeline.model.codebook-update-every 100 \
    --optimizers.means.scheduler.max-steps 1000 --pipeline.model.stop-split-at 1000 \
    --optimizers.ins-feat.optimizer.lr 0.02
  [ -n "$cfg" ] && step 90 $B viewer --out $R --config $cfg --text "red ball" 2>&1 | tail -1
  train_splatfacto 90 1000; cat $R/e2e.txt
}
# preprocessing s/image on 4 fox photographs, once gsplat's build no longer loads the host
quiet_preprocess() { mkdir -p $R/quiet; step $1 $B preprocess --out $R/quiet --images .fox/images --num 4 --masks 100 2>&1 | tail -6; }
# association_gt_step MAX_SECONDS: the fast path against the per-leaf reference on /tmp/real (600 leaves, 8 measured)
association_gt_step() { step $1 $B association_gt --out $R --scene /tmp/real --leaves 600 --downscale 2 --reference-leaves 8 2>&1 | tail -3; }
# parts 4 and 5 on a fresh machine: the realistic scene, the association speed-up once gsplat is ready, train_e2e
scene_association_training() {
  gen_scene 150 1920 1080 200000; gsplat_wait $(( LIMIT - 100 ))
  association_gt_step 80
  train_e2e
}
# console_steps LOG NAME: nerfstudio's console rows (step, mean step time over its window) -> $R/console_NAME.txt
console_steps() { grep -aoE "^[0-9]+ \([0-9.]+%\) +[0-9.]+ ms" $1 | sort -un > $R/console_$2.txt; }
case ${PART:?set PART=1 to 9} in
1) device_info; gsplat_build_bg; benches_without_gsplat 3; gen_scene 150 1920 1080 200000
   gsplat_wait $(( LIMIT - 100 )); gsplat_save
   association_gt_step 90 ;;
2) quiet_preprocess 120
   [ -f /tmp/real/transforms.json ] || [ -d /tmp/real/sparse ] || gen_scene 150 1920 1080 200000
   train_e2e ;;
3) QUIET_DONE=1 source benchmarks/gpu_call_rest.sh ;;
4) device_info; gsplat_build_bg; scene_association_training ;;
5) device_info; gsplat_build_bg; gsplat_wait 40
   [ -f /tmp/gsplat_done ] && echo "gsplat ready before the quiet preprocessing" | tee -a $R/steps.log \
     || echo "gsplat still building during the quiet preprocessing" | tee -a $R/steps.log
   quiet_preprocess 110; scene_association_training ;;
6) device_info; gsplat_build_bg; step 40 $B instance_losses --out $R 2>&1 | tail -1
   if grep -q H100 $R/device.txt; then  # issue #3's target is for an H100: its defaults and 256 per batch
     gsplat_wait 60; mkdir -p $R/quiet
     step 90 $B preprocess --out $R/quiet --images .fox/images --num 3 --masks 100 --variants bfloat16:256,bfloat16:64 2>&1 | tail -3
   fi
   gen_scene 150 1920 1080 200000; gsplat_wait $(( LIMIT - 100 ))
   association_gt_step 150
   # the RGB and instance stages both at full resolution (no coarse-to-fine schedule), 300 steps each,
   # and stock splatfacto at full resolution: the step-time comparison at the same pixel count
   train_oig 150 --pipeline.model.num-downscales 0 --pipeline.model.rgb-end-step 300 --pipeline.model.instance-end-step 600 \
     --max-num-iterations 600 --optimizers.ins-feat.optimizer.lr 0.02
   train_splatfacto 80 300 --pipeline.model.num-downscales 0; cat $R/e2e.txt ;;
7) device_info; gsplat_build_bg; step 40 $B instance_losses --out $R 2>&1 | tail -1
   if grep -q H100 $R/device.txt; then
     gsplat_wait 60; mkdir -p $R/quiet
     step 100 $B preprocess --out $R/quiet --images .fox/images --num 3 --masks 100 --variants bfloat16:256,bfloat16:64 2>&1 | tail -3
   fi
   gen_scene 150 1920 1080 200000; gsplat_wait $(( LIMIT - 100 ))
   association_gt_step 120
   train_oig 170 --pipeline.model.num-downscales 0 --pipeline.model.rgb-end-step 300 --pipeline.model.instance-end-step 600 \
     --pipeline.model.coarse-end-step 800 --pipeline.model.fine-end-step 1000 --max-num-iterations 1000 \
     --pipeline.model.codebook-update-every 100 --optimizers.ins-feat.optimizer.lr 0.02
   console_steps /tmp/train.log oig
   train_splatfacto 80 300 --pipeline.model.num-downscales 0; console_steps /tmp/sf.log splatfacto; cat $R/e2e.txt ;;
9) device_info; gsplat_build_bg; step 30 $B instance_losses --out $R 2>&1 | tail -1
   gen_scene 60 1920 1080 200000; gsplat_wait $(( LIMIT - 100 ))
   association_gt_step 80
   train_oig $(( LIMIT - SECONDS - 5 )) --pipeline.model.num-downscales 0 --pipeline.model.rgb-end-step 200 \
     --pipeline.model.instance-end-step 400 --pipeline.model.coarse-end-step 550 --pipeline.model.fine-end-step 700 \
     --max-num-iterations 700 --pipeline.model.codebook-update-every 100 --optimizers.ins-feat.optimizer.lr 0.02
   console_steps /tmp/train.log oig ;;
8) [ -f $R/stage_stats.json ] && mv $R/stage_stats.json $R/stage_stats_part7.json; rm -rf /tmp/runs
   train_oig $(( LIMIT - 20 )) --pipeline.model.rgb-end-step 10000 --pipeline.model.instance-end-step 10300 \
     --pipeline.model.coarse-end-step 10500 --pipeline.model.fine-end-step 10700 --max-num-iterations 10700 \
     --pipeline.model.codebook-update-every 100 --optimizers.ins-feat.optimizer.lr 0.02
   console_steps /tmp/train.log oig_densified ;;
esac
pack; echo "part $PART done at $SECONDS s"
