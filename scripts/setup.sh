#!/usr/bin/env bash
# Idempotent set-up: libLLVM >= 19 for Dr.Jit's LLVM backend, a .venv in the repository root
# with torch (CPU build) and mitexture installed in editable mode. Seconds when already done.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

have_llvm() {
  # Dr.Jit 1.5 needs LLVM >= 19 (older ones abort in the first kernel).
  local f v
  for f in /usr/lib/x86_64-linux-gnu/libLLVM*.so* /usr/lib/aarch64-linux-gnu/libLLVM*.so* \
           /usr/lib/libLLVM*.so* /usr/local/lib/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so*; do
    [ -e "$f" ] || continue
    v=$(basename "$f" | sed -nE 's/^libLLVM[-.]?(so\.)?([0-9]+).*/\2/p')
    [ -n "$v" ] && [ "$v" -ge 19 ] && return 0
  done
  [ -n "${DRJIT_LIBLLVM_PATH:-}" ] && [ -e "$DRJIT_LIBLLVM_PATH" ] && return 0
  return 1
}

if ! have_llvm; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing libllvm19 (Dr.Jit's LLVM backend needs LLVM >= 19)"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
  else
    echo "mitexture needs libLLVM >= 19. Install it with: sudo apt-get install -y libllvm19" >&2
    exit 1
  fi
fi

py="${PYTHON:-python3}"
if ! command -v "$py" >/dev/null 2>&1; then
  echo "mitexture needs Python >= 3.10: '$py' not found (set PYTHON=/path/to/python3)" >&2
  exit 1
fi
# .venv/.mitexture-venv is written once the venv is whole (.mitexture-installed by earlier
# set-ups, after their install): a venv left half-made (an interrupted run, a Python without
# ensurepip) is made again, never mistaken for a good one
whole() { [ -f .venv/.mitexture-venv ] || [ -f .venv/.mitexture-installed ]; }
if [ -e .venv ] && { ! whole || ! .venv/bin/python -c "" >/dev/null 2>&1; }; then
  echo "[setup] .venv is incomplete or broken; making it again"
  rm -rf .venv
fi
if [ ! -e .venv ]; then
  if ! "$py" -c "import ensurepip, venv" >/dev/null 2>&1; then
    echo "mitexture's set-up needs Python's venv module with ensurepip (Debian/Ubuntu: sudo apt-get install python3-venv)" >&2
    exit 1
  fi
  echo "[setup] creating .venv"
  if ! "$py" -m venv .venv; then
    rm -rf .venv
    echo "[setup] '$py -m venv .venv' failed" >&2
    exit 1
  fi
  touch .venv/.mitexture-venv
fi
stamp=.venv/.mitexture-installed
want="$(sha1sum pyproject.toml scripts/torch_source.sh | sha1sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  # torch first and pinned, as the build this machine needs (scripts/torch_source.sh: the
  # CPU build without an NVIDIA GPU); an open range would pull PyPI's multi-GB CUDA build
  read -r -a torch_args <<<"$(bash scripts/torch_source.sh .venv/bin/python)"
  echo "[setup] installing ${torch_args[*]} and mitexture"
  log=.venv/pip-install.log
  if ! { .venv/bin/python -m pip install --disable-pip-version-check "${torch_args[@]}" &&
         .venv/bin/python -m pip install --disable-pip-version-check -e ".[dev]"; } >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "[setup] pip install failed; full log in $log" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
