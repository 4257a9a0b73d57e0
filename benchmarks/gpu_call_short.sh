#!/usr/bin/env bash
# A short device call (~6 min) for the two figures still missing that fit in one: preprocessing
# s/image on the fox photographs (#3; needs no gsplat, so it runs while gsplat's CUDA build runs in
# the background), then the association fast path vs the per-leaf reference on a SYNTHETIC 200-view
# scene at 960x540 (#4), then k-means and query latency again if time is left.
# Carry .whl and .fox.
set -o pipefail
LIMIT=${LIMIT:-370}
source benchmarks/gpu_env.sh  # (also defines step / budget / pack, results in $R)
device_info
gsplat_build_bg
step 110 $B preprocess --out $R --images .fox/images --num 3 --masks 100 2>&1 | tail -4
gen_scene 60 960 540 100000
gsplat_wait $(( LIMIT - 60 ))
step 50 $B association_gt --out $R --scene /tmp/real --leaves 600 --downscale 1 --reference-leaves 6 2>&1 | tail -1
step 40 $B kmeans --out $R 2>&1 | tail -1
step 30 $B query --out $R 2>&1 | tail -1
pack; echo "total $SECONDS s"; kill $GSPLAT_PID 2>/dev/null || true
