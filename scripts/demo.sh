#!/usr/bin/env bash
# Installs what is missing, then runs `mitexture demo` on built-in sample data.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
exec "$root/.venv/bin/mitexture" demo "$@"
