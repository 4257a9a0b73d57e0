#!/usr/bin/env bash
# Device call A (one fresh machine, <= 9.5 min): gsplat build (saved to $OUT for later calls),
# k-means at 10^6, query latency, NMS speed-up, preprocessing s/image on the fox photographs (normal
# and all-candidates-pass), fox RGB training + ns-eval PSNR, then a SYNTHETIC 200-view scene at
# 960x540 (the association resolution of a 1080p capture at association_downscale 2) and the
# association fast path against the per-leaf reference on its ground-truth leaves.
# Carry .whl and .fox (and .gsplat_build if a build was saved before).
set -o pipefail
LIMIT=${LIMIT:-545}
source benchmarks/gpu_env.sh  # (also defines step / budget)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/device.txt
python3 -c "import torch; print('torch', torch.__version__)" | tee -a $OUT/device.txt
t0=$SECONDS; python3 -c "from gsplat.cuda._backend import _C; print('gsplat ext', _C is not None)"
echo "gsplat ready in $(( SECONDS - t0 )) s" | tee -a $OUT/device.txt
d=$(python3 -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))")
[ -f .gsplat_build/gsplat_build.tgz ] || { (cd $d && tar -czf $OUT/gsplat_build.tgz .); ls -la $OUT/gsplat_build.tgz; }
B="python3 benchmarks/bench.py"
step 40 $B kmeans --out $OUT 2>&1 | tail -1
step 30 $B query --out $OUT 2>&1 | tail -1
step 50 $B nms --out $OUT --masks 200 2>&1 | tail -1
step 80 $B preprocess --out $OUT --images .fox/images --num 4 --masks 100 2>&1 | tail -1
t0=$SECONDS
step 80 ns-train openinsgaussian --data .fox --output-dir /tmp/fox --vis tensorboard --max-num-iterations 3000 \
  --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
  --pipeline.model.rgb-end-step 3000 --optimizers.means.scheduler.max-steps 3000 > /tmp/fox_train.log 2>&1
echo "fox train exit $? in $(( SECONDS - t0 )) s" | tee $OUT/fox.txt; grep -E "train_iteration" /tmp/fox_train.log >> $OUT/fox.txt
tail -c 1500 /tmp/fox_train.log > $OUT/fox_train_tail.log
cfg=$(find /tmp/fox -name config.yml | head -1); echo "fox config: $cfg" >> $OUT/fox.txt
[ -n "$cfg" ] && step 45 ns-eval --load-config $cfg --output-path $OUT/fox_eval.json > /tmp/fox_eval.log 2>&1
tail -c 800 /tmp/fox_eval.log >> $OUT/fox.txt; cat $OUT/fox.txt; grep -E "psnr|ssim" $OUT/fox_eval.json
t0=$SECONDS
step 50 oig-synthetic --output /tmp/real --num-views 200 --width 960 --height 540 --num-points 100000 \
  --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --no-progress > /tmp/gen.log 2>&1
echo "generate exit $? in $(( SECONDS - t0 )) s" | tee $OUT/gen.txt; tail -c 600 /tmp/gen.log >> $OUT/gen.txt
step 70 $B association_gt --out $OUT --scene /tmp/real --leaves 600 --downscale 1 --reference-leaves 8 2>&1 | tail -1
step 60 $B preprocess --out $OUT --images .fox/images --num 2 --masks 100 --all-pass 2>&1 | tail -1
echo "total $SECONDS s"
