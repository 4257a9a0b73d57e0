#!/usr/bin/env bash
# The demo: installs what is needed (scripts/install.sh), then runs the whole pipeline on a generated
# synthetic scene (scene -> training -> text queries -> LeRF-OVS metrics). Arguments go to oig-demo.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install.sh
. .venv/bin/activate
exec oig-demo "$@"
