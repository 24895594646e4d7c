#!/usr/bin/env bash
# Installs what is missing, then runs the test suite. Extra arguments go to pytest
# (e.g. `scripts/test.sh -m slow` for the long-running checks).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
exec .venv/bin/python -m pytest -q "$@"
