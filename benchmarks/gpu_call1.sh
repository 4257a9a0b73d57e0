#!/usr/bin/env bash
# Device call 1: gsplat build, rasterizer parity, synthetic end-to-end on gsplat, fox RGB training.
# Run from the repository root on the GPU machine with .whl/ and .fox/ carried.
set -o pipefail
source benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee $OUT/device.txt
python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name(0))" | tee -a $OUT/device.txt
t0=$(date +%s); python3 -c "from gsplat.cuda._backend import _C; print('gsplat ext', _C is not None)"
echo "gsplat compile $(( $(date +%s) - t0 )) s" | tee -a $OUT/device.txt
d=$(python3 -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))")
du -sh $d; ls -la $d | head -40 > $OUT/gsplat_build_listing.txt
( cd $d && tar -czf /tmp/gsplat_build.tgz . ) && ls -la /tmp/gsplat_build.tgz
[ $(stat -c %s /tmp/gsplat_build.tgz) -lt 16000000 ] && cp /tmp/gsplat_build.tgz $OUT/
OIG_PARITY_REPORT=$OUT/parity.jsonl timeout 120 python3 -m pytest -q -p no:cacheprovider tests/test_gsplat_parity.py 2>&1 | tail -6
timeout 180 python3 benchmarks/synthetic_e2e.py --out /tmp/e2e --device cuda 2>&1 | grep -v Warn | tail -3
cp /tmp/e2e/result.json $OUT/synthetic_e2e_gpu.json 2>/dev/null; tail -c 3000 /tmp/e2e/train.log > $OUT/e2e_train_tail.log 2>/dev/null
t0=$(date +%s)
timeout 300 ns-train openinsgaussian --data .fox --output-dir /tmp/fox --vis tensorboard --max-num-iterations 3000 \
  --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
  --pipeline.model.rgb-end-step 3000 --optimizers.means.scheduler.max-steps 3000 > /tmp/fox_train.log 2>&1
echo "fox train exit $? in $(( $(date +%s) - t0 )) s" | tee $OUT/fox.txt
tail -c 2000 /tmp/fox_train.log > $OUT/fox_train_tail.log
cfg=$(ls /tmp/fox/.fox/openinsgaussian/*/config.yml | head -1)  # (the data folder is the hidden .fox)
timeout 90 ns-eval --load-config $cfg --output-path $OUT/fox_eval.json > /tmp/fox_eval.log 2>&1; echo "eval exit $?" >> $OUT/fox.txt
tail -c 1500 /tmp/fox_eval.log >> $OUT/fox.txt; cat $OUT/fox_eval.json 2>/dev/null | head -30
