#!/usr/bin/env bash
# Installs what is missing, then runs `mitexture demo`: the bundled real photos (scenes/)
# transferred onto a bundled mesh, relit, scored and reported in OUT/report.html.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
exec "$root/.venv/bin/mitexture" demo "$@"
