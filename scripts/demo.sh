#!/usr/bin/env bash
# Installs what is missing, then runs `mitexture demo`: the bundled real photos (scenes/)
# transferred onto a bundled mesh, relit, scored and reported in OUT/report.html.
# OUT is the repository's demo_out/ wherever this is run from, unless --out says otherwise.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
for arg in "$@"; do
  case "$arg" in --out|--out=*|-h|--help) exec "$root/.venv/bin/mitexture" demo "$@" ;; esac
done
exec "$root/.venv/bin/mitexture" demo --out "$root/demo_out" "$@"
