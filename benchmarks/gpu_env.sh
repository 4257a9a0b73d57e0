#!/usr/bin/env bash
# Source this at the start of a device call (the GPU machine has no network): installs the carried
# wheels (.whl/, fetched here with ../shared/tools/gpu-wheels.sh .whl) and this package into
# /tmp/site in ONE pip command (with --target, a second install keeps the first one's bin/ folder
# and drops its own console scripts, such as oig-synthetic; --upgrade would drop the first's,
# such as ns-train), and restores a carried gsplat CUDA build if there is one (saves the ~3 min compile).
#   usage on the device:  source benchmarks/gpu_env.sh
set -e
export PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
python3 -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --no-cache-dir --target /tmp/site \
  .whl/*.whl . 2>&1 | grep -v "^\s*$" | tail -3 || true
export PYTHONPATH=/tmp/site
export PATH=/tmp/site/bin:$PATH
ext=$(python3 -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))" 2>/dev/null || true)
if [ -n "$ext" ] && [ -f .gsplat_build/gsplat_build.tgz ]; then
  mkdir -p "$ext" && tar -xzf .gsplat_build/gsplat_build.tgz -C "$ext" && find "$ext" -type f -exec touch {} + && echo "restored gsplat build into $ext"
  # (outputs touched after the sources were installed, so ninja sees nothing to rebuild)
fi
set +e

# Time-boxed steps for the device calls: `step MAX_SECONDS command ...` runs the command under a timeout
# that never goes past LIMIT seconds of the call, and skips it (noted in $R/skipped.txt) when too
# little time is left, so partial results still come back.
# $OUT brings back at most 8 files: results go to $R and are packed into $OUT/results.tgz after every step.
export R=/tmp/res; mkdir -p $R
pack() { tar -czf $OUT/results_tmp.tgz -C $R . 2>/dev/null && mv $OUT/results_tmp.tgz $OUT/results.tgz; }
SECONDS=0
budget() { local want=$1; local left=$(( ${LIMIT:-470} - SECONDS )); [ $left -lt $want ] && echo $left || echo $want; }
step() { local t=$(budget $1); shift; if [ $t -lt 10 ]; then echo "SKIPPED (time): $*" | tee -a $R/skipped.txt; return 1; fi
         echo "== [$SECONDS s] $*"; timeout $t "$@"; local rc=$?; pack; return $rc; }

# gsplat's CUDA build in the background while the steps that need no gsplat run (detached from
# stdout, so a `| tee` of the call ends with the script); gsplat_wait SECONDS waits for it until that
# point of the call; gsplat_save puts the build in $OUT (carry it as .gsplat_build/ next time).
gsplat_build_bg() {
  ( t0=$SECONDS; MAX_JOBS=10 python3 -c "from gsplat.cuda._backend import _C; print('gsplat ext', _C is not None)" > /tmp/gsplat_build.log 2>&1
    echo "gsplat ready after $(( SECONDS - t0 )) s (built in the background)" >> $R/device.txt; touch /tmp/gsplat_done ) > /dev/null 2>&1 &
  GSPLAT_PID=$!
}
gsplat_wait() { while [ ! -f /tmp/gsplat_done ] && [ $SECONDS -lt $1 ]; do sleep 2; done; tail -2 /tmp/gsplat_build.log; }
gsplat_save() {
  [ -f .gsplat_build/gsplat_build.tgz ] && return
  local d=$(python3 -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))")
  (cd $d && tar -czf $OUT/gsplat_build.tgz . && ls -la $OUT/gsplat_build.tgz)
}

# The benchmarks that need no gsplat: k-means at 10^6, query latency (600 leaves, 10^6 Gaussians),
# mask-NMS speed-up, preprocessing s/image on N fox photographs (SAM ViT-H + ConvNeXt CLIP, random weights;
# SAM in float32 / bfloat16 encoder, decoder batches of 64 / 256).
B="python3 benchmarks/bench.py"
benches_without_gsplat() {
  step 40 $B kmeans --out $R 2>&1 | tail -1
  step 30 $B query --out $R 2>&1 | tail -1
  step 50 $B nms --out $R --masks 200 2>&1 | tail -1
  step 110 $B preprocess --out $R --images .fox/images --num $1 --masks 100 2>&1 | tail -4
}
