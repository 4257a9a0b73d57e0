#!/usr/bin/env bash
# Installs what is needed (scripts/install.sh) and runs the test suite.
#   ./scripts/test.sh            the whole suite (what CI runs)
#   ./scripts/test.sh --quick    the quick lane: everything but the tests that train (-m "not slow")
# Other arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/install.sh
. .venv/bin/activate
args=()
for a in "$@"; do
  if [ "$a" = "--quick" ]; then args+=(-m "not slow"); else args+=("$a"); fi
done
exec python -m pytest -q ${args[@]+"${args[@]}"}
