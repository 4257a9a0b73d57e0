#!/usr/bin/env bash
# Installs what is needed (scripts/install.sh) and runs the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install.sh
. .venv/bin/activate
exec python -m pytest -q "$@"
