#!/usr/bin/env bash
# benchmarks/gpu.sh: the GPU benchmarks, as one time-boxed call.
#
#   BUDGET=500 bash benchmarks/gpu.sh preprocess association stages
#   DRY_RUN=1 BUDGET=500 bash benchmarks/gpu.sh all      # prints the plan and every command, runs nothing
#
# Run from the repository root on a machine with one CUDA GPU. The parts named on the command line
# run in the order given. BUDGET (seconds, default 540) is the wall time the whole call may take:
# each part gets at most its allowance (the table below), no step runs past BUDGET - RESERVE
# (RESERVE, default 15 s, is kept for packing the results), and a step with less than 10 s left is
# skipped and listed in skipped.txt. Waiting for gsplat's CUDA build and making the synthetic scene
# come out of the budget but not out of a part's allowance. Put the parts that need no gsplat first:
# they then run while gsplat compiles in the background (2-4 min on a fresh machine), on a host that
# the compile loads (preprocess/host.txt says so; run `preprocess` alone, or with a carried build,
# for quiet-host figures).
#
# Parts (allowance in s; * = needs gsplat's CUDA extension; + = needs the synthetic scene):
#   kmeans            40  k-means at 10^6 points: coarse 9-D K=64, fine 64 roots x 10  (bench.py kmeans)
#   query             30  query latency after the text encoder, 600 leaves x 640-D, 10^6 Gaussians (bench.py query)
#   nms               50  mask NMS of 200 masks at 1080x607, vectorised vs the pairwise reference (bench.py nms)
#   preprocess       150  s/image of SAM ViT-H + CLIP ConvNeXt-B on 4 fox photographs (random weights), five SAM
#                         variants (encoder precision : prompts per batch : decoder precision), each stage-2 part
#   sam_decoder       40  SAM's mask decoder, stock vs the shared first layer (bench.py sam_decoder)
#   preprocess_worst  90  preprocessing with every SAM candidate passing the filters (bench.py preprocess --all-pass)
#   sharded          120  sharded preprocessing of 12 fox images, 1 vs 2 worker processes (sharded_preprocess.py)
#   instance_losses   40  instance-stage losses of one 1080x1920 view, forward + backward (bench.py instance_losses)
#   lift_graph       200  the lifting's mask graph, dense vs sparse, 200 views x 2x10^5 Gaussians, 10/50/150 masks per view (bench.py lift_graph)
#   cudatests*       330  every test file with CUDA cases (a cuda mark, or a skip without CUDA), whole (pytest -q; junit XML);
#                         cut short, pytest gets SIGINT and still reports the failures so far
#   parity*          120  the torch rasterizer against gsplat's kernels (tests/test_gsplat_parity.py, error report), and
#                         the frozen-geometry cache against the uncached render on gsplat (tests/test_frozen_geometry.py)
#   tiny*            180  the tiny synthetic scene end to end: leaf purity, coverage, queries (synthetic_e2e.py)
#   scene            150  the realistic synthetic scene (200 views, 8 objects, 640-D stand-in embeddings, 10% of
#                         views corrupted), made once per machine and reused; the parts marked + make it if missing
#   association*+    120  association fast path vs the per-leaf reference, ~600 leaves x 200 views (bench.py association_gt)
#   train*+          330  openinsgaussian on 2.6% of the default schedule (RGB 1000, instance 300, coarse 200, fine 300
#                         steps): stage_stats.json (ms per step, peak memory), language binding; then the viewer's
#                         frame time with a query (bench.py viewer)
#   splatfacto*+      90  stock splatfacto on the same scene, 1000 steps (the speed baseline of `train`)
#   stages*+         260  all four stages at full resolution in one run (RGB 300, instance 300, coarse 200, fine 200), the
#                         adaptive k2's root counts on its checkpoint, per-root loop vs batched (bench.py adaptive_k2),
#                         then stock splatfacto at full resolution, 300 steps (STAGES_SPLATFACTO=0: not); console step times
#   uncached*+       170  the same four stages without the frozen-geometry cache (--pipeline.model.frozen-geometry-cache-gb 0),
#                         the baseline of the cached instance, coarse and fine steps of `stages`
#   profile*+        300  torch.profiler windows in every stage of the `stages` schedule (benchmarks/profile_stages.py):
#                         wall ms per step, GPU busy time, CPU/GPU ms per part of a step, synchronisations, launches;
#                         the instance window starts at step 545, after every training view's first visit in the stage
#                         (the datamanager's passes over the 180 views count from step 0, so the first whole pass inside
#                         the instance stage, 300-599, is 360-539; a first visit builds the view's cached geometry and
#                         mask layout), so it times the steady state; each window reports its first visits per step
#   profile_uncached*+ 240  the same windows in the instance, coarse and fine stages without the frozen-geometry cache
#   profile_over_cache*+ 240 the same windows in the coarse and fine stages with the fine stage's root rendered over the
#                         cached views (--pipeline.model.fine-root-over-cache True), beside the fine row of `profile`
#   figure*          150  the README's figure (docs/make_figure.py, FIGURE_WIDTH x FIGURE_HEIGHT, default 480 x 360): figure/figure.png
#   floor*+          300  the raw gsplat loop (benchmarks/raw_gsplat_loop.py) then our RGB stage, FLOOR_STEPS (default 2000)
#                         steps each at full resolution on the same scene, one after the other: the RGB step's ratio
#   densified*+      430  peak memory at a densified Gaussian count: RGB to step 10000 (densification's end),
#                         then instance 300, coarse 200, fine 200 steps
#   startup*+        260  ns-train's start-up on the scene (the e2e command): a fresh run of STARTUP_STEPS (default 200)
#                         steps under py-spy (record --idle; when py-spy is installed and may sample, e.g. its wheel among
#                         WHEELS), then the same run resumed from its checkpoint for as many steps more: each process's
#                         start-up (stage_stats.json notes.startup_seconds) and where the fresh one's went
#                         (benchmarks/startup_profile.py: startup_profile.txt)
#   fox*             150  fox photographs, RGB only, 3000 steps from a random start, then ns-eval PSNR / SSIM
#   e2e*+            all  the DEFAULT schedule (70k steps) end to end, preprocessing included (random-weight SAM ViT-H
#                         run and dropped, CLIP on the scene's ground-truth masks; overlapped with the RGB stage):
#                         takes whatever the call has left, then stops with SIGTERM (a checkpoint); the next call with
#                         `e2e` on the same warm machine resumes it, until the language is bound. Each segment's wall
#                         time goes to e2e_<name>_segments.txt. E2E_NAME (default e2e) names the run, E2E_ARGS adds
#                         ns-train arguments (e.g. E2E_NAME=e2e_seq E2E_ARGS="--pipeline.datamanager.overlap-preprocessing False"),
#                         E2E_METHOD the method (default openinsgaussian; E2E_NAME=e2e_fast E2E_METHOD=openinsgaussian-fast)
#   whole*           all  the whole-object benchmark (benchmarks/whole_objects.py --out $WORK/$WHOLE_NAME $WHOLE_ARGS):
#                         takes whatever the call has left; trained runs and measured rows are kept, so the next call
#                         with `whole` on the same warm machine goes on where this one stopped. WHOLE_NAME (default
#                         whole) names the output folder, WHOLE_ARGS the script's arguments
#                         (e.g. WHOLE_ARGS="--width 192 --height 144 --rgb 800 --layouts small ring --corrupt 0")
#   lift*            all  the lifting path against the codebook path (benchmarks/lifting.py --out $WORK/$LIFT_NAME $LIFT_ARGS):
#                         takes whatever the call has left; trained runs and measured rows are kept, so the next call
#                         with `lift` on the same warm machine goes on where this one stopped. LIFT_NAME (default lift)
#                         names the output folder, LIFT_ARGS the script's arguments (default: 100 views at 320x240,
#                         800 RGB steps, seeds 0-2 of the small and ring layouts, 25% corrupted, 3 scenes at a time)
#   lift_timing      360  the lifting's time alone after an 800-step RGB stage, 200 views at 1000x730, 2x10^5 points
#                         (benchmarks/lifting.py --timing-only; resumable as `lift`)
#   fast*            all  the fast schedule against the default one (benchmarks/fast_preset.py --out $WORK/$FAST_NAME $FAST_ARGS):
#                         resumable as `lift` (a training cut short goes on from its checkpoint at the next call).
#                         FAST_NAME (default fast) names the output folder, FAST_ARGS the script's arguments
#                         (default --jobs 6 and the fast schedule with masks on every view beside it, fast_every_view:
#                         the script's 100 views at 320x240, seeds 0-2 of the small and ring layouts, 25% corrupted,
#                         all six scenes at once). Every scene's rows come back as they are measured
#                         (fast_preset_<name>_<scene>.json); FAST_ROWS names such files (carried to the machine) whose
#                         rows are kept and whose runs are not trained again (fast_preset.py --rows)
#   all                   every part above but e2e, whole, lift and fast, in that order (about 2400 s: split it over several calls)
#
# Environment it expects (relative paths are from the repository root):
#   - python3 with torch and CUDA (PYTHON overrides the interpreter). If WHEELS (default .whl/) holds wheels,
#     they and this package are installed with one `pip install --no-index --no-deps --target $SITE` (default
#     /tmp/site), for a machine without network: wheels of nerfstudio 1.1.5, gsplat 1.4.0, open_clip_torch 4.3.0,
#     segment-anything 1.0, timm 1.0.31 and every dependency the machine lacks (fetched elsewhere with
#     `pip download --no-deps --only-binary=:all: --python-version 3.12 ... -d .whl NAME==VERSION`).
#     Without wheels the current environment is used as it is (`pip install -e .` done, as scripts/install.sh does).
#   - FOX (default .fox/): the fox capture of NVlabs/instant-ngp (data/nerf/fox: 67 photographs at 1080x1920,
#     transforms.json), for preprocess, preprocess_worst, sharded and fox.
#   - GSPLAT_BUILD (default .gsplat_build/gsplat_build.tgz): a gsplat CUDA build saved by an earlier call on
#     the same image; restored before anything else (ready in seconds instead of a 2-4 min compile). A call
#     that compiles gsplat itself saves its build as $OUT/gsplat_build.tgz.
#   - OUT (default bench_out/): three files, whatever the parts: results.tgz (everything under $R, packed
#     after every step, so a call cut short still brings back what finished), summary.txt (card, commit,
#     each part's exit code and seconds) and gsplat_build.tgz. R (default /tmp/oig_bench/results) is emptied at the start of every call;
#     WORK (default /tmp/oig_bench) keeps the scene, the runs and the full logs.
#   - Scene size: SCENE_WIDTH x SCENE_HEIGHT (default 1920 x 1080), SCENE_POINTS (default 200000);
#     ASSOC_DOWNSCALE (default 2) is the association's resolution divisor (use 1 with a 960x540 scene).
#   - QUIET_PREPROCESS=1: `preprocess` first waits for a running gsplat build to end (out of the budget, not
#     of its allowance), so that its figures come from a quiet host.
#   - COMMIT: the commit summary.txt records (default: `git rev-parse` there, which names the copy's last commit,
#     not uncommitted or newer work a tool copied over it: pass it when the tree travels without its history).
# Measured figures go to docs/benchmarks.md, with the card, the commit and the date.
set -u -o pipefail

BUDGET=${BUDGET:-540}
RESERVE=${RESERVE:-15}
MIN_STEP=10
DRY_RUN=${DRY_RUN:-}
PY=${PYTHON:-python3}
WHEELS=${WHEELS:-.whl}
SITE=${SITE:-/tmp/site}
FOX=${FOX:-.fox}
GSPLAT_BUILD=${GSPLAT_BUILD:-.gsplat_build/gsplat_build.tgz}
OUT=${OUT:-bench_out}
WORK=${WORK:-/tmp/oig_bench}
R=${R:-$WORK/results}
LOGS=$WORK/logs
SCENE_WIDTH=${SCENE_WIDTH:-1920}
SCENE_HEIGHT=${SCENE_HEIGHT:-1080}
SCENE_POINTS=${SCENE_POINTS:-200000}
SCENE_DIR=$WORK/scene_${SCENE_WIDTH}x${SCENE_HEIGHT}_${SCENE_POINTS}
ASSOC_DOWNSCALE=${ASSOC_DOWNSCALE:-2}
QUIET_PREPROCESS=${QUIET_PREPROCESS:-}
B="$PY benchmarks/bench.py"

ALL_PARTS=(kmeans query nms preprocess sam_decoder preprocess_worst sharded instance_losses lift_graph cudatests figure parity tiny scene
           association train splatfacto stages uncached profile profile_uncached profile_over_cache floor densified fox)
declare -A ALLOW=([kmeans]=40 [query]=30 [nms]=50 [preprocess]=150 [sam_decoder]=40 [preprocess_worst]=90
                  [sharded]=120 [instance_losses]=40 [lift_graph]=200 [parity]=120 [tiny]=180 [scene]=150 [association]=120
                  [train]=330 [splatfacto]=90 [stages]=260 [uncached]=170 [cudatests]=330 [profile]=300 [profile_uncached]=240 [profile_over_cache]=240 [figure]=150 [floor]=300 [densified]=430 [startup]=260 [fox]=150 [e2e]=100000 [whole]=100000 [lift]=100000 [lift_timing]=360 [fast]=100000)
NEEDS_GSPLAT=" cudatests figure parity tiny association train splatfacto stages uncached profile profile_uncached profile_over_cache floor densified startup fox e2e whole lift lift_timing fast "
NEEDS_SCENE=" association train splatfacto stages uncached profile profile_uncached profile_over_cache floor densified startup e2e "
NEEDS_FOX=" preprocess preprocess_worst sharded fox "

usage() { sed -n '2,/^set -u/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; }

# ---- arguments ------------------------------------------------------------------------------------
parts=()
for a in "$@"; do
  case $a in
    -h|--help) usage; exit 0 ;;
    all) parts+=("${ALL_PARTS[@]}") ;;
    *) [[ -n ${ALLOW[$a]+x} ]] || { echo "unknown part '$a'; the parts are: ${ALL_PARTS[*]} (or all)" >&2; exit 2; }
       parts+=("$a") ;;
  esac
done
(( ${#parts[@]} )) || { echo "usage: BUDGET=SECONDS bash benchmarks/gpu.sh PART... (bash benchmarks/gpu.sh --help lists the parts)" >&2; exit 2; }
[[ -f benchmarks/bench.py ]] || { echo "run this from the repository root (benchmarks/bench.py not found)" >&2; exit 2; }
[[ $BUDGET =~ ^[0-9]+$ ]] || { echo "BUDGET must be a whole number of seconds, got '$BUDGET'" >&2; exit 2; }
DEADLINE=$(( BUDGET - RESERVE ))
need_gsplat=""; need_fox=""
for p in "${parts[@]}"; do
  [[ $NEEDS_GSPLAT == *" $p "* ]] && need_gsplat=1
  [[ $NEEDS_FOX == *" $p "* ]] && need_fox=1
done
if [[ -n $need_fox && ! -d $FOX/images && -z $DRY_RUN ]]; then
  echo "the fox photographs are missing: put instant-ngp's data/nerf/fox at $FOX (or set FOX=...)" >&2; exit 2
fi

SECONDS=0
[[ -n $DRY_RUN ]] || mkdir -p "$OUT"
mkdir -p "$LOGS"
rm -rf "$R"; mkdir -p "$R"
SUMMARY=$R/summary.txt

# ---- results --------------------------------------------------------------------------------------
pack() {  # everything under $R -> $OUT/results.tgz (atomically), plus summary.txt beside it
  [[ -n $DRY_RUN ]] && return 0
  tar -czf "$OUT/results_tmp.tgz" -C "$R" . 2>/dev/null && mv "$OUT/results_tmp.tgz" "$OUT/results.tgz"
  cp "$SUMMARY" "$OUT/summary.txt" 2>/dev/null || true
}
note() { echo "$*" | tee -a "$SUMMARY"; }

# step WANT NAME CMD...: runs CMD with a timeout of at most WANT s that ends by the part's end and by the
# call's deadline; its whole output goes to $LOGS/NAME.log (copied, or its last 200 kB, to $R/PART/NAME.log)
step() {
  local want=$1 name=$2; shift 2
  local end=$(( PART_END < DEADLINE ? PART_END : DEADLINE ))
  local t=$(( end - SECONDS ))
  (( want > 0 && want < t )) && t=$want
  if (( t < MIN_STEP )); then echo "SKIPPED (time, $t s left): $PART/$name: $*" | tee -a "$R/skipped.txt"; return 124; fi
  echo "== [$SECONDS s] $PART/$name (timeout $t s): $(printf "%q " "$@")" | tee -a "$R/steps.log"
  [[ -n $DRY_RUN ]] && return 0
  local log=$LOGS/$name.log rc
  [[ -n ${APPEND_LOG:-} && -f $log ]] && mv "$log" "$log.prev"
  timeout -s "${STOP_SIGNAL:-TERM}" -k "${KILL_AFTER:-5}" "$t" "$@" > "$log" 2>&1; rc=$?
  tail -c 200000 "$log" > "$R/$PART/$name.log"
  tail -n 3 "$log"
  echo "   [$SECONDS s] $PART/$name exit $rc" | tee -a "$R/steps.log"
  pack
  return $rc
}
# the mean step time of each console row of nerfstudio (step, share, ms) -> $R/PART/console_NAME.txt
console_steps() { [[ -n $DRY_RUN ]] || grep -aoE "^[0-9]+ \([0-9.]+%\) +[0-9.]+ ms" "$LOGS/$1.log" | sort -un > "$R/$PART/console_$1.txt"; }

# ---- environment ----------------------------------------------------------------------------------
run_setup() {  # echoes in a dry run, runs otherwise (never past the deadline)
  echo "== setup: $(printf "%q " "$@")" | tee -a "$R/steps.log"
  [[ -n $DRY_RUN ]] || timeout -k 5 $(( DEADLINE - SECONDS > 1 ? DEADLINE - SECONDS : 1 )) "$@"
}
export PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
if compgen -G "$WHEELS/*.whl" > /dev/null; then
  # one pip command for the wheels and this package: with --target, a second install would keep the first
  # one's bin/ and drop its own console scripts. A warm machine keeps $SITE, and --target skips what is
  # there: this package is removed first, so the call runs the tree it was given.
  run_setup rm -rf "$SITE/oig_nerfstudio" "$SITE"/oig_nerfstudio-*.dist-info
  run_setup "$PY" -m pip install -q --no-index --no-deps --no-build-isolation --no-compile --no-cache-dir \
    --target "$SITE" "$WHEELS"/*.whl . || { echo "installing the wheels failed" >&2; exit 1; }
  export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH} PATH=$SITE/bin:$PATH
else
  echo "== setup: no wheels in $WHEELS/: using the current environment" | tee -a "$R/steps.log"
fi
if [[ -n $DRY_RUN ]]; then
  note "dry run: nothing is executed"
else
  timeout 30 nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$R/device.txt" 2>&1
  timeout 60 "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" >> "$R/device.txt" 2>&1
  nproc | sed 's/^/cpu cores /' >> "$R/device.txt"
  note "card: $(head -1 "$R/device.txt")"
  note "commit: ${COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}  date: $(date -u +%Y-%m-%dT%H:%MZ)"
fi

# gsplat's JIT-compiled CUDA extension: restored from a carried build, else compiled in the background
GSPLAT_DONE=$WORK/gsplat_done
gsplat_saved=""
gsplat_start() {
  if [[ -n $DRY_RUN ]]; then echo "== setup: gsplat build (restore $GSPLAT_BUILD if present, else compile in the background)"; return; fi
  local ext gs
  ext=$("$PY" -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))" 2>/dev/null)
  if [[ -n $ext && -f $GSPLAT_BUILD && ! -f $ext/gsplat_cuda.so ]]; then
    # tar keeps the build's file times; gsplat's installed sources are dated back before them, so ninja finds
    # every output newer than its inputs (touching the outputs instead makes ninja's deps log out of date:
    # a full rebuild)
    gs=$("$PY" -c "import importlib.util as u; print(u.find_spec('gsplat').submodule_search_locations[0])")
    mkdir -p "$ext" && tar -xzf "$GSPLAT_BUILD" -C "$ext" && find "$gs" -type f -exec touch -d 2000-01-01 {} + \
      && note "gsplat build restored from $GSPLAT_BUILD"
  fi
  rm -f "$GSPLAT_DONE"
  ( t0=$SECONDS
    MAX_JOBS=${MAX_JOBS:-10} "$PY" -c "from gsplat.cuda._backend import _C; print('gsplat extension loaded:', _C is not None)" \
      > "$LOGS/gsplat_build.log" 2>&1
    echo "gsplat ready $(( SECONDS - t0 )) s after its build (or load) started" >> "$LOGS/gsplat_build.log"
    touch "$GSPLAT_DONE" ) > /dev/null 2>&1 &
  GSPLAT_PID=$!
}
gsplat_wait() {  # until the build is done or UNTIL s into the call
  local until=$1 t0=$SECONDS
  [[ -n $DRY_RUN ]] && { echo "== wait for gsplat's build"; return 0; }
  while [[ ! -f $GSPLAT_DONE ]] && (( SECONDS < until )); do sleep 2; done
  if [[ -f $GSPLAT_DONE ]]; then
    (( SECONDS - t0 > 2 )) && note "waited $(( SECONDS - t0 )) s for gsplat's build"
    cp "$LOGS/gsplat_build.log" "$R/gsplat_build.log"
    if [[ -z $gsplat_saved && ! -f $GSPLAT_BUILD ]]; then  # a build made here: bring it back for next time
      local d
      d=$("$PY" -c "import torch.utils.cpp_extension as c; print(c._get_build_directory('gsplat_cuda', False))")
      if tar -czf "$OUT/gsplat_build.tgz" -C "$d" . 2>/dev/null; then
        note "gsplat build saved as $OUT/gsplat_build.tgz ($(du -h "$OUT/gsplat_build.tgz" | cut -f1)): next time put it at $GSPLAT_BUILD"
      fi
    fi
    gsplat_saved=1
    return 0
  fi
  note "gsplat's build is not ready after waiting $(( SECONDS - t0 )) s"; return 1
}
[[ -n $need_gsplat ]] && gsplat_start

# ---- the parts ------------------------------------------------------------------------------------
part_kmeans() { step 0 kmeans $B kmeans --out "$R/$PART"; }
part_query() { step 0 query $B query --out "$R/$PART"; }
part_nms() { step 0 nms $B nms --out "$R/$PART" --masks 200; }
part_preprocess() {
  if [[ -n $need_gsplat && -z $DRY_RUN && ! -f $GSPLAT_DONE ]]; then echo "gsplat compiling in the background" > "$R/$PART/host.txt"
  else echo "quiet (no gsplat compile running)" > "$R/$PART/host.txt"; fi
  step 0 preprocess $B preprocess --out "$R/$PART" --images "$FOX/images" --num 4 --masks 100 \
    --variants bfloat16:256,bfloat16:64,float32:64,bfloat16:256:bfloat16,bfloat16:1024:bfloat16
}
part_sam_decoder() { step 0 sam_decoder $B sam_decoder --out "$R/$PART"; }
part_preprocess_worst() { step 0 preprocess_all_pass $B preprocess --out "$R/$PART" --images "$FOX/images" --num 2 --masks 100 --all-pass; }
part_sharded() { step 0 sharded $PY benchmarks/sharded_preprocess.py --images "$FOX/images" --num 12 --workers 1 2 --out "$R/$PART"; }
part_lift_graph() { step 0 lift_graph $B lift_graph --out "$R/$PART" --gaussians 200000 --objects 10 50 150; }
part_instance_losses() { step 0 instance_losses $B instance_losses --out "$R/$PART"; }
part_parity() {
  OIG_PARITY_REPORT=$R/$PART/parity.jsonl step 0 parity "$PY" -m pytest -q -p no:cacheprovider tests/test_gsplat_parity.py \
    tests/test_frozen_geometry.py
}
part_cudatests() {  # every test file with a CUDA case (a cuda mark or a skip without CUDA)
  local files
  mapfile -t files < <(grep -lE "mark\.cuda|not torch\.cuda\.is_available\(\)" tests/test_*.py)
  (( ${#files[@]} )) || { note "cudatests: no test file with a CUDA case found under tests/"; return 1; }
  echo "${files[*]}" > "$R/$PART/files.txt"
  # SIGINT at the timeout: pytest stops as on Ctrl-C and still prints the failures so far and writes the XML
  STOP_SIGNAL=INT KILL_AFTER=20 step 0 cudatests "$PY" -m pytest -q -p no:cacheprovider -rfE --tb=short \
    --junitxml="$R/$PART/junit.xml" "${files[@]}"
}
part_tiny() {
  run_setup rm -rf "$WORK/tiny"
  step 0 tiny $PY benchmarks/synthetic_e2e.py --out "$WORK/tiny" --device cuda; local rc=$?
  [[ -n $DRY_RUN ]] || cp "$WORK/tiny/result.json" "$R/$PART/" 2>/dev/null
  return $rc
}
part_scene() {
  step 0 scene oig-synthetic --output "$SCENE_DIR" --num-views 200 --width "$SCENE_WIDTH" --height "$SCENE_HEIGHT" \
    --num-points "$SCENE_POINTS" --num-objects 8 --layout colmap --image-format jpg --device cuda --embedding-dim 640 \
    --corrupt-fraction 0.1 --overwrite --no-progress; local rc=$?
  [[ -n $DRY_RUN ]] && { dry_scene=1; return 0; }
  if (( rc == 0 )) && [[ -d $SCENE_DIR ]]; then touch "$SCENE_DIR/.complete"; du -sh "$SCENE_DIR" > "$R/$PART/scene_size.txt"; fi
  return $rc
}
part_association() {
  step 0 association_gt $B association_gt --out "$R/$PART" --scene "$SCENE_DIR" --leaves 600 --downscale "$ASSOC_DOWNSCALE" \
    --reference-leaves 8
}
# train_oig WANT NAME ARGS...: openinsgaussian on the scene; keeps stage_stats.json, the binding's log lines and
# the console's step times; sets cfg to the run's config.yml
train_oig() {
  local want=$1 name=$2; shift 2
  run_setup rm -rf "$WORK/runs_$name"
  step "$want" "$name" ns-train openinsgaussian --data "$SCENE_DIR" --output-dir "$WORK/runs_$name" --vis tensorboard \
    --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white "$@"
  local rc=$?
  cfg=""
  [[ -n $DRY_RUN ]] && { cfg="$WORK/runs_$name/.../config.yml"; return 0; }
  cfg=$(find "$WORK/runs_$name" -name config.yml 2>/dev/null | head -1)
  [[ -n $cfg ]] && cp "$(dirname "$cfg")/stage_stats.json" "$R/$PART/stage_stats_$name.json" 2>/dev/null
  grep -aE "Language bound|Masks ready|ssociation|train_iteration" "$LOGS/$name.log" | tail -6 > "$R/$PART/${name}_summary.txt"
  console_steps "$name"
  return $rc
}
# train_splatfacto WANT NAME STEPS [ARGS...]: stock splatfacto on the scene, the same background
train_splatfacto() {
  local want=$1 name=$2 steps=$3; shift 3
  run_setup rm -rf "$WORK/runs_$name"
  step "$want" "$name" $PY benchmarks/stock_splatfacto.py --data "$SCENE_DIR" --output-dir "$WORK/runs_$name" --vis tensorboard \
    --max-num-iterations "$steps" --steps-per-eval-image 100000 --steps-per-save 100000 \
    --pipeline.model.background-color white "$@" colmap --colmap-path sparse/0 --downscale-factor 1
  local rc=$?
  console_steps "$name"
  return $rc
}
# instance-feature learning rate 0.02 in every shortened schedule: with the default 0.001 (the reference's, for
# 10k instance steps) a few hundred steps leave the features near their random start and no leaf matches a mask
part_train() {
  train_oig 240 train --pipeline.model.rgb-end-step 1000 --pipeline.model.instance-end-step 1300 \
    --pipeline.model.coarse-end-step 1500 --pipeline.model.fine-end-step 1800 --max-num-iterations 1800 \
    --pipeline.model.codebook-update-every 100 --optimizers.means.scheduler.max-steps 1000 \
    --pipeline.model.stop-split-at 1000 --optimizers.ins-feat.optimizer.lr 0.02; local rc=$?
  if [[ -n $cfg ]]; then step 90 viewer $B viewer --out "$R/$PART" --config "$cfg" --text "red ball"; fi
  return $rc
}
part_splatfacto() { train_splatfacto 0 splatfacto 1000; }
part_stages() {
  train_oig 170 stages "${STAGES_ARGS[@]}"
  if [[ -n $cfg ]]; then step 90 adaptive_k2 $B adaptive_k2 --out "$R/$PART" --config "$cfg"; fi
  [[ ${STAGES_SPLATFACTO:-1} == 0 ]] || train_splatfacto 0 splatfacto_full_res 300 --pipeline.model.num-downscales 0
}
STAGES_ARGS=(--pipeline.model.num-downscales 0 --pipeline.model.rgb-end-step 300 --pipeline.model.instance-end-step 600
             --pipeline.model.coarse-end-step 800 --pipeline.model.fine-end-step 1000 --max-num-iterations 1000
             --pipeline.model.codebook-update-every 100 --optimizers.ins-feat.optimizer.lr 0.02)
part_uncached() { train_oig 0 stages_uncached "${STAGES_ARGS[@]}" --pipeline.model.frozen-geometry-cache-gb 0; }
part_profile() {
  run_setup rm -rf "$WORK/runs_profile"
  step 0 profile $PY benchmarks/profile_stages.py --out "$R/$PART" --windows 200 545 650 850 --steps 20 --trace -- \
    openinsgaussian --data "$SCENE_DIR" --output-dir "$WORK/runs_profile" --vis tensorboard \
    --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white "${STAGES_ARGS[@]}" \
    ${PROFILE_ARGS:-}
  local rc=$?
  [[ -n $DRY_RUN ]] || cp "$(find "$WORK/runs_profile" -name stage_stats.json | head -1)" "$R/$PART/stage_stats_profile.json" 2>/dev/null
  return $rc
}
part_profile_uncached() {
  run_setup rm -rf "$WORK/runs_profile_uncached"
  step 0 profile_uncached $PY benchmarks/profile_stages.py --out "$R/$PART" --windows 545 650 850 --steps 20 -- \
    openinsgaussian --data "$SCENE_DIR" --output-dir "$WORK/runs_profile_uncached" --vis tensorboard \
    --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white "${STAGES_ARGS[@]}" \
    --pipeline.model.frozen-geometry-cache-gb 0
}
part_profile_over_cache() {
  run_setup rm -rf "$WORK/runs_profile_over_cache"
  step 0 profile_over_cache $PY benchmarks/profile_stages.py --out "$R/$PART" --windows 650 850 --steps 20 -- \
    openinsgaussian --data "$SCENE_DIR" --output-dir "$WORK/runs_profile_over_cache" --vis tensorboard \
    --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.model.background-color white "${STAGES_ARGS[@]}" \
    --pipeline.model.fine-root-over-cache True
  local rc=$?
  [[ -n $DRY_RUN ]] || cp "$(find "$WORK/runs_profile_over_cache" -name stage_stats.json | head -1)" \
    "$R/$PART/stage_stats_profile_over_cache.json" 2>/dev/null
  return $rc
}
part_figure() {  # the README's figure (docs/make_figure.py) on a GPU-trained synthetic scene: $R/figure/figure.png
  step 0 figure $PY docs/make_figure.py --out "$R/$PART/figure.png" --device cuda --width "${FIGURE_WIDTH:-480}" \
    --height "${FIGURE_HEIGHT:-360}" --work "$WORK/figure"
}
part_floor() {
  local n=${FLOOR_STEPS:-2000}
  step 150 raw_loop $PY benchmarks/raw_gsplat_loop.py --data "$SCENE_DIR" --steps "$n" --out "$R/$PART"
  train_oig 0 floor_rgb --pipeline.datamanager.mask-source none --pipeline.model.num-downscales 0 \
    --pipeline.model.rgb-end-step "$n" --max-num-iterations "$n" --optimizers.means.scheduler.max-steps "$n"
}
part_densified() {
  train_oig 0 densified --pipeline.model.rgb-end-step 10000 --pipeline.model.instance-end-step 10300 \
    --pipeline.model.coarse-end-step 10500 --pipeline.model.fine-end-step 10700 --max-num-iterations 10700 \
    --pipeline.model.codebook-update-every 100 --optimizers.ins-feat.optimizer.lr 0.02
}
part_startup() {
  local n=${STARTUP_STEPS:-200} run=$WORK/runs_startup spy=() stats
  run_setup rm -rf "$run" "$WORK/cache_startup"
  if command -v py-spy > /dev/null && py-spy record -r 10 --idle -f raw -o /tmp/py_spy_probe.raw -- $PY -c "import time; time.sleep(1)" > /dev/null 2>&1; then
    spy=(py-spy record -r 50 --idle -f raw -o "$R/$PART/startup.raw" --)
  else
    note "startup: no py-spy that may sample here: start-ups only, no profile"
  fi
  local common=(--data "$SCENE_DIR" --output-dir "$run" --experiment-name startup --timestamp run --vis tensorboard
    --steps-per-eval-image 1000000 --steps-per-eval-all-images 1000000 --pipeline.model.background-color white
    --pipeline.datamanager.mask-source gt --pipeline.datamanager.cache-dir "$WORK/cache_startup"
    --pipeline.datamanager.preprocess.random-weights True --pipeline.datamanager.preprocess.sam-with-given-masks True)
  step 150 startup_fresh "${spy[@]}" ns-train openinsgaussian "${common[@]}" --max-num-iterations "$n" --steps-per-save "$n"
  [[ -n $DRY_RUN ]] && return 0
  [[ -f $R/$PART/startup.raw ]] && $PY benchmarks/startup_profile.py "$R/$PART/startup.raw" --rate 50 > "$R/$PART/startup_profile.txt" 2>&1
  local ckpt; ckpt=$(find "$run" -name nerfstudio_models -type d 2>/dev/null | head -1)
  if [[ -n $ckpt ]] && compgen -G "$ckpt/*.ckpt" > /dev/null; then
    step 120 startup_resumed ns-train openinsgaussian "${common[@]}" --max-num-iterations $(( 2 * n )) --steps-per-save "$n" \
      --load-dir "$ckpt"
  else
    note "startup: the fresh run left no checkpoint (startup_fresh.log says why): no resumed start-up"
  fi
  stats=$(find "$run" -name stage_stats.json | head -1)
  [[ -n $stats ]] && cp "$stats" "$R/$PART/stage_stats_startup.json" && note "startup: $($PY -c 'import json, sys
print("start-ups (fresh, resumed):", json.load(open(sys.argv[1])).get("notes", {}).get("startup_seconds"), "s")' "$stats")"
  grep -ahE "^\[[0-9:]{8}\]" "$LOGS/startup_fresh.log" "$LOGS/startup_resumed.log" | cut -c1-150 > "$R/$PART/startup_log_lines.txt"
}
part_fox() {
  run_setup rm -rf "$WORK/runs_fox"
  step 100 fox ns-train openinsgaussian --data "$FOX" --output-dir "$WORK/runs_fox" --vis tensorboard --max-num-iterations 3000 \
    --steps-per-eval-image 100000 --steps-per-save 100000 --pipeline.datamanager.mask-source none \
    --pipeline.model.rgb-end-step 3000 --optimizers.means.scheduler.max-steps 3000
  console_steps fox
  local fcfg="$WORK/runs_fox/.../config.yml"
  [[ -n $DRY_RUN ]] || fcfg=$(find "$WORK/runs_fox" -name config.yml 2>/dev/null | head -1)
  [[ -n $fcfg ]] || { note "fox: no config.yml, no evaluation"; return 1; }
  step 0 fox_eval ns-eval --load-config "$fcfg" --output-path "$R/$PART/fox_eval.json"
}

# the default schedule end to end, resumed across calls (see the part's line at the top)
part_e2e() {
  local name=${E2E_NAME:-e2e} run=$WORK/runs_${E2E_NAME:-e2e}
  local seg=$WORK/${name}_segments.txt ckpt args=() extra=()
  read -r -a extra <<< "${E2E_ARGS:-}"
  if [[ -f $run/.done ]]; then note "$name: already finished (delete $run to run it again)"; cp "$seg" "$R/$PART/" 2>/dev/null; return 0; fi
  ckpt=$(find "$run" -name nerfstudio_models -type d 2>/dev/null | head -1)
  [[ -n $ckpt ]] && compgen -G "$ckpt/*.ckpt" > /dev/null && args=(--load-dir "$ckpt")
  local t0=$SECONDS
  # SIGTERM 40 s before the call's deadline: the step ends, a checkpoint is written, ns-train exits 143
  PART_END=$(( DEADLINE - 40 )) KILL_AFTER=60 APPEND_LOG=1 step 0 "$name" ns-train "${E2E_METHOD:-openinsgaussian}" --data "$SCENE_DIR" \
    --output-dir "$run" --experiment-name "$name" --timestamp run --vis tensorboard \
    --steps-per-eval-image 1000000 --steps-per-eval-all-images 1000000 --pipeline.model.background-color white \
    --pipeline.datamanager.mask-source gt --pipeline.datamanager.cache-dir "$WORK/cache_$name" \
    --pipeline.datamanager.preprocess.random-weights True --pipeline.datamanager.preprocess.sam-with-given-masks True \
    "${extra[@]}" "${args[@]}"
  local rc=$?
  [[ -n $DRY_RUN ]] && return 0
  echo "segment $(( $( { [[ -f $seg ]] && wc -l < "$seg"; } || echo 0) + 1 )): $(( SECONDS - t0 )) s wall, exit $rc, resumed ${args[*]:+yes}" >> "$seg"
  (( rc == 0 )) && touch "$run/.done"
  if (( rc == 0 )); then  # the total, and the total less the resumed processes' start-ups (stage_stats.json's notes)
    $PY -c 'import json, re, sys
walls = [int(w) for w in re.findall(r"segment \d+: (\d+) s wall", open(sys.argv[1]).read())]
starts = json.load(open(sys.argv[2])).get("notes", {}).get("startup_seconds", [])
print(f"total: {sum(walls)} s in {len(walls)} segment(s); start-ups {starts} s; "
      f"less the resumed ones: {sum(walls) - sum(starts[1:]):.0f} s")' "$seg" "$(find "$run" -name stage_stats.json | head -1)" \
      >> "$seg" 2>&1
  fi
  cp "$seg" "$R/$PART/"
  cp "$(find "$run" -name stage_stats.json | head -1)" "$R/$PART/stage_stats_$name.json" 2>/dev/null
  cp "$(find "$run" -name config.yml | head -1)" "$R/$PART/config_$name.yml" 2>/dev/null
  grep -aE "Language bound|Masks ready|Background preprocessing|Preprocessing|Checkpoint|step [0-9]+|Stage" "$LOGS/$name.log" \
    | tail -30 > "$R/$PART/${name}_summary.txt"
  console_steps "$name"
  nvidia-smi --query-gpu=memory.used,memory.total --format=csv >> "$R/$PART/${name}_summary.txt" 2>/dev/null
  # timeout's 124 (it sent the SIGTERM) or ns-train's own 143: cut short with a checkpoint, the next call resumes
  return $(( rc == 124 || rc == 143 ? 0 : rc ))
}

# resumable SCRIPT NAME ARGS JSON GREP [LOG]: a benchmark script that keeps its finished rows under $WORK/NAME and goes on
# where an earlier call on the same warm machine stopped; SIGTERM 30 s before the call's deadline (a training in
# progress saves a checkpoint and is trained again next time). Its JSON and the log lines matching GREP come back
# (as NAME_LOG.txt, default NAME_summary.txt).
resumable() {
  local script=$1 name=$2 argline=$3 json=$4 pattern=$5 logname=${6:-summary} args=()
  local out=$WORK/$name
  eval "args=($argline)"  # shell words: a quoted argument stays one
  local end=$(( DEADLINE - 30 ))
  (( ALLOW[$PART] < 100000 )) && end=$PART_END  # a part with an allowance keeps to it
  PART_END=$end KILL_AFTER=20 APPEND_LOG=1 step 0 "$name" $PY "benchmarks/$script" --out "$out" "${args[@]}"
  local rc=$?
  [[ -n $DRY_RUN ]] && return 0
  cp "$out/$json.json" "$R/$PART/${json}_$name.json" 2>/dev/null
  local j  # the rows of scenes still training (--jobs): measured runs come back even where the machine does not
  for j in "$out"/jobs/*/"$json.json"; do
    [[ -f $j ]] && cp "$j" "$R/$PART/${json}_${name}_$(basename "$(dirname "$j")").json"
  done
  grep -aE "$pattern" "$LOGS/$name.log" > "$R/$PART/${name}_${logname}.txt" 2>/dev/null
  return $rc
}
# the whole-object and the lifting benchmarks (see their lines at the top)
part_whole() { resumable whole_objects.py "${WHOLE_NAME:-whole}" "${WHOLE_ARGS:-}" whole_objects "trained run" training; }
part_fast() {
  resumable fast_preset.py "${FAST_NAME:-fast}" \
    "${FAST_ARGS:---jobs 6 --variant fast_every_view '--pipeline.datamanager.mask-every 1'}${FAST_ROWS:+ --rows $FAST_ROWS}" \
    fast_preset "trained run|own process|measured"
}
LIFT_DEFAULT="--views 100 --width 320 --height 240 --rgb 800 --seeds 0 1 2 --layouts small ring --corrupt 0.25 --jobs 3"
part_lift() {
  resumable lifting.py "${LIFT_NAME:-lift}" "${LIFT_ARGS:-$LIFT_DEFAULT}" lifting "trained run|RGB run|after the RGB stage|Lifted|own process|measured"
}
part_lift_timing() {
  resumable lifting.py lift_timing "--timing-only --views 200 --width 1000 --height 730 --points 200000 --rgb 800 \
--layouts small --seeds 0" lifting "RGB run|after the RGB stage|Lifted"
}

dry_scene=""
scene_ready() { if [[ -n $DRY_RUN ]]; then [[ -n $dry_scene ]]; else [[ -f $SCENE_DIR/.complete ]]; fi; }

# ---- the plan, then the parts ---------------------------------------------------------------------
total=0
for p in "${parts[@]}"; do [[ $p == e2e || $p == whole || $p == lift || $p == fast ]] || total=$(( total + ALLOW[$p] )); done
note "budget $BUDGET s (parts until $DEADLINE s); parts: ${parts[*]}; their allowances add up to $total s"
(( total > DEADLINE )) && note "the allowances exceed the budget: the last parts will be cut short or skipped"

cfg=""
for PART in "${parts[@]}"; do
  mkdir -p "$R/$PART"
  if (( DEADLINE - SECONDS < MIN_STEP )); then
    echo "SKIPPED (time): part $PART" | tee -a "$R/skipped.txt"; note "$PART skipped (time)"; continue
  fi
  if [[ $NEEDS_SCENE == *" $PART "* ]] && ! scene_ready; then  # made once, outside the part's allowance
    _part=$PART; PART=scene; mkdir -p "$R/scene"; PART_END=$(( SECONDS + ALLOW[scene] )); t0=$SECONDS
    part_scene; note "scene (for $_part) exit $? in $(( SECONDS - t0 )) s"; PART=$_part
    scene_ready || { note "$PART skipped: no scene"; continue; }
  fi
  if [[ $NEEDS_GSPLAT == *" $PART "* || ( $PART == preprocess && -n $QUIET_PREPROCESS && -n $need_gsplat ) ]]; then
    gsplat_wait $(( DEADLINE - MIN_STEP )) || true
  fi
  t0=$SECONDS
  PART_END=$(( SECONDS + ALLOW[$PART] ))
  "part_$PART"; rc=$?
  note "$PART exit $rc in $(( SECONDS - t0 )) s"
  pack
done
[[ -n ${GSPLAT_PID:-} && ! -f $GSPLAT_DONE && -z $DRY_RUN ]] && note "gsplat's build (pid $GSPLAT_PID) is still running"
note "done at $SECONDS s of $BUDGET"
pack
