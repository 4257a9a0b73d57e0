#!/usr/bin/env bash
# Installs oig-nerfstudio and its tested stack into .venv (created if missing). Idempotent: a second
# run with an unchanged pyproject.toml returns at once.
#   torch 2.14.1 + torchvision 0.29.1 (on a CPU-only machine they still run; pip takes them from the
#   local wheel store when there is one), nerfstudio 1.1.5 + gsplat 1.4.0, segment-anything 1.0,
#   then open_clip_torch 4.3.0 and timm 1.0.31 with --no-deps: open_clip's ConvNeXt models need
#   timm >= 1.0.30, nerfstudio pins timm==0.6.7 but none of its code imports timm, so the override is
#   safe (`pip check` then names exactly that one conflict).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
stamp=.venv/.oig-installed
want=$(sha256sum pyproject.toml scripts/install.sh | sha256sum | cut -c1-16)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then exit 0; fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -c "import torch, torchvision" 2>/dev/null || python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
python -m pip install -q -e ".[dev]"
python -m pip install -q --no-deps "open_clip_torch==4.3.0" "timm==1.0.31"
python -c "import oig_nerfstudio.configs, open_clip, segment_anything, gsplat, nerfstudio" >/dev/null
echo "$want" > "$stamp"
echo "oig-nerfstudio installed in .venv"
