#!/usr/bin/env bash
# The prepared GPU check (at most a few minutes): fit and transfer (tiny and diffusers
# backends) with CUDA, a short fit compared with the CPU's. Needs a CUDA build of torch and
# Mitsuba's cuda_ad_rgb; sets up nothing else. Details: scripts/gpu_check.py.
#   scripts/gpu_check.sh [--device cpu]   (cpu: a dry run of the same stages without a GPU)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-$root/.venv/bin/python}"
[ -x "$py" ] || py=python3
cd "$root"
exec timeout 480 "$py" scripts/gpu_check.py "$@"
