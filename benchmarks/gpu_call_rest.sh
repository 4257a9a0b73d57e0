#!/usr/bin/env bash
# The lower-priority GPU benchmarks (sourced at the end of gpu_call_all.sh, or run as their own call
# with .whl, .fox and .gsplat_build carried): preprocessing s/image on a quiet host, sharded preprocessing with 1 and 2 worker processes on
# one GPU, fox (real photographs) RGB training + ns-eval PSNR, and preprocessing with every SAM
# candidate passing the filters (the post-processing's worst case).
set -o pipefail
[ -n "$R" ] || { LIMIT=${LIMIT:-560}; source benchmarks/gpu_env.sh; nvidia-smi --query-gpu=name --format=csv,noheader | tee $R/device_rest.txt; }
# preprocessing again once gsplat's build no longer loads the host (gpu_call_all's first run overlaps it)
mkdir -p $R/quiet
[ -n "$QUIET_DONE" ] || step 110 $B preprocess --out $R/quiet --images .fox/images --num 4 --masks 100 2>&1 | tail -4
step 120 python3 benchmarks/sharded_preprocess.py --images .fox/images --num 12 --workers 1 2 --out $R 2>&1 | tail -3
t0=$SECONDS
step 80 ns-train openinsgaussian --data .fox --output-dir /tmp/fox --vis tensorboard --max-num-iterations 3000 \
  --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
  --pipeline.model.rgb-end-step 3000 --optimizers.means.scheduler.max-steps 3000 > /tmp/fox_train.log 2>&1
echo "fox train exit $? in $(( SECONDS - t0 )) s" | tee $R/fox.txt; grep -E "train_iteration" /tmp/fox_train.log >> $R/fox.txt
tail -c 1500 /tmp/fox_train.log > $R/fox_train_tail.log
cfg=$(find /tmp/fox -name config.yml | head -1); echo "fox config: $cfg" >> $R/fox.txt
[ -n "$cfg" ] && step 45 ns-eval --load-config $cfg --output-path $R/fox_eval.json > /tmp/fox_eval.log 2>&1
tail -c 800 /tmp/fox_eval.log >> $R/fox.txt; cat $R/fox.txt; grep -E "psnr|ssim" $R/fox_eval.json
step 60 $B preprocess --out $R --images .fox/images --num 2 --masks 100 --all-pass 2>&1 | tail -1
pack; echo "total $SECONDS s"
