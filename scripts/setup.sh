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
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv"
  "$py" -m venv .venv
fi
stamp=.venv/.mitexture-installed
want="$(sha1sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing torch==2.13.0 (CPU) and mitexture"
  log=.venv/pip-install.log
  # torch first and pinned: an open range would pull a multi-GB CUDA build.
  if ! { .venv/bin/python -m pip install --disable-pip-version-check torch==2.13.0 &&
         .venv/bin/python -m pip install --disable-pip-version-check -e ".[dev]"; } >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "[setup] pip install failed; full log in $log" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi
