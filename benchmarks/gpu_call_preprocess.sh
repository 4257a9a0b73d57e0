#!/usr/bin/env bash
# The shortest useful device call (about 2.5 minutes, no gsplat build): preprocessing seconds per image
# on 4 fox photographs on a quiet host (SAM ViT-H + ConvNeXt CLIP, random weights; SAM variants
# bfloat16:256 (the CUDA default, first: the total of the defaults), bfloat16:64, float32:64, then 256 and
# 1024 prompts per batch with a bfloat16 decoder; each stage-2 part timed on 100 fixed masks, CLIP in its CUDA default bfloat16 and in
# float32), then SAM's mask decoder, stock against the shared first layer (bench.py sam_decoder).
# Carry .whl and .fox.   usage on the device:  LIMIT=170 bash benchmarks/gpu_call_preprocess.sh
set -o pipefail
LIMIT=${LIMIT:-170}
source benchmarks/gpu_env.sh
device_info
step 150 $B preprocess --out $R --images .fox/images --num 4 --masks 100 \
  --variants bfloat16:256,bfloat16:64,float32:64,bfloat16:256:bfloat16,bfloat16:1024:bfloat16 2>&1 | tail -6
step 40 $B sam_decoder --out $R 2>&1 | tail -1
pack; echo "total $SECONDS s"
