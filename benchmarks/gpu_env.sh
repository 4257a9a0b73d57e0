#!/usr/bin/env bash
# Source this at the start of a device call (the GPU machine has no network): installs the carried
# wheels (.whl/, fetched here with ../shared/tools/gpu-wheels.sh .whl) and this package into
# /tmp/site in ONE pip command (with --target, a second install keeps the first one's bin/ folder
# and drops its own console scripts, such as oig-synthetic; --upgrade would drop the first's,
# such as ns-train), and restores a carried gsplat CUDA build if there is one (saves the ~3 min compile).
#   usage on the device:  source benchmarks/gpu_env.sh
set -e
export PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
# (a warm machine keeps /tmp/site, and pip --target skips what is already there: remove this package
# first, so the call runs the tree it carried, not the one of an earlier call)
rm -rf /tmp/site/oig_nerfstudio /tmp/site/oig_nerfstudio-*.dist-info
python3 -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --no-cache-dir --target /tmp/site \
  .whl/*.whl . 2>&1 | grep -v "^\s*$" | tail -3 || true
export PYTHONPATH=/tmp/site
export PATH=/tmp/site/bin:$PATH
ext=$(python3 -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))" 2>/dev/null || true)
if [ -n "$ext" ] && [ -f .gsplat_build/gsplat_build.tgz ] && [ ! -f "$ext/gsplat_cuda.so" ]; then
  # tar keeps the build's mtimes; gsplat's sources, just installed, are dated back before them, so ninja
  # finds every output newer than its inputs. (Touching the outputs instead, as this did until
  # 2026-12-19, makes them newer than ninja's deps log, which then counts as out of date: a full
  # rebuild, about 250 s on the H200, that the training waited for.) A warm machine keeps its build.
  gs=$(python3 -c "import importlib.util as u; print(u.find_spec('gsplat').submodule_search_locations[0])")
  mkdir -p "$ext" && tar -xzf .gsplat_build/gsplat_build.tgz -C "$ext" && find "$gs" -type f -exec touch -d 2000-01-01 {} + \
    && echo "restored gsplat build into $ext"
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
         echo "== [$SECONDS s] $*" | tee -a $R/steps.log; timeout $t "$@" 2>&1 | tee -a $R/steps.log; local rc=${PIPESTATUS[0]}
         pack; return $rc; }  # (every step's whole output is kept in $R/steps.log)

# gsplat's CUDA build in the background while the steps that need no gsplat run (detached from
# stdout, so a `| tee` of the call ends with the script); gsplat_wait SECONDS waits for it until that
# point of the call; gsplat_save puts the build in $OUT (carry it as .gsplat_build/ next time).
gsplat_build_bg() {
  rm -f /tmp/gsplat_done  # (a warm machine keeps the last call's)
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
# SAM in float32 / bfloat16 encoder, decoder batches of 64 / 256), SAM's mask decoder stock against
# the shared first layer (sam_decoder).
B="python3 benchmarks/bench.py"
benches_without_gsplat() {
  step 40 $B kmeans --out $R 2>&1 | tail -1
  step 30 $B query --out $R 2>&1 | tail -1
  step 50 $B nms --out $R --masks 200 2>&1 | tail -1
  step 110 $B preprocess --out $R --images .fox/images --num $1 --masks 100 2>&1 | tail -4
  step 40 $B sam_decoder --out $R 2>&1 | tail -1
}

# The steps gpu_call_all.sh and gpu_call_min.sh share, each sized by its arguments.
device_info() {  # card, memory, driver and torch version -> $R/device.txt
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $R/device.txt
  python3 -c "import torch; print('torch', torch.__version__)" | tee -a $R/device.txt
}
# gen_scene MAX_SECONDS WIDTH HEIGHT POINTS: the realistic SYNTHETIC scene in /tmp/real (200 views,
# 8 objects, COLMAP layout, 640-D stand-in embeddings, 10% corrupted views) -> $R/gen.txt
gen_scene() {
  local t0=$SECONDS
  step $1 oig-synthetic --output /tmp/real --num-views 200 --width $2 --height $3 --num-points $4 \
    --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 --corrupt-fraction 0.1 \
    --overwrite --no-progress > /tmp/gen.log 2>&1
  echo "generate ${2}x${3} exit $? in $(( SECONDS - t0 )) s" | tee $R/gen.txt; du -sh /tmp/real | tee -a $R/gen.txt
}
# train_oig MAX_SECONDS SCHEDULE_ARGS...: openinsgaussian on /tmp/real -> $R/e2e.txt, train_tail.log,
# stage_stats.json (stage step times, peak memory); sets cfg to the run's config.yml
train_oig() {
  local max=$1; shift; local t0=$SECONDS
  step $max ns-train openinsgaussian --data /tmp/real --output-dir /tmp/runs --vis tensorboard --steps-per-eval-image 100000 \
    --steps-per-save 100000 --pipeline.model.background-color white "$@" > /tmp/train.log 2>&1
  echo "openinsgaussian exit $? in $(( SECONDS - t0 )) s" | tee -a $R/e2e.txt
  grep -E "Language bound|Masks ready|ssociation|train_iteration" /tmp/train.log | tail -6 >> $R/e2e.txt; tail -c 3000 /tmp/train.log > $R/train_tail.log
  cfg=$(find /tmp/runs -name config.yml | head -1)
  [ -n "$cfg" ] && cp $(dirname "$cfg")/stage_stats.json $R/ 2>/dev/null; cat $R/stage_stats.json 2>/dev/null
}
# train_splatfacto MAX_SECONDS STEPS [MODEL_ARGS...]: stock splatfacto on /tmp/real, same background -> $R/e2e.txt,
# sf_tail.log
train_splatfacto() {
  local max=$1 steps=$2; shift 2; local t0=$SECONDS
  step $max python3 benchmarks/stock_splatfacto.py --data /tmp/real --output-dir /tmp/sf --vis tensorboard \
    --max-num-iterations $steps --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white \
    "$@" colmap --colmap-path sparse/0 --downscale-factor 1 > /tmp/sf.log 2>&1
  echo "splatfacto exit $? in $(( SECONDS - t0 )) s" | tee -a $R/e2e.txt
  grep -E "train_iteration|get_train_loss" /tmp/sf.log | tail -3 >> $R/e2e.txt; tail -c 1500 /tmp/sf.log > $R/sf_tail.log
}
