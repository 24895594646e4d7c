#!/usr/bin/env bash
# Prints the pip arguments (one line) that install the torch build this machine should get:
#   scripts/torch_source.sh PYTHON [VERSION]
# PyPI's Linux x86_64 torch is the CUDA build (GBs of nvidia-* wheels); a machine without an
# NVIDIA GPU wants the CPU build, which lives on PyTorch's own CPU wheel index. In order:
#   1. $MITEXTURE_TORCH_INDEX set: torch from that index (e.g. a CUDA wheel index of PyTorch's).
#   2. pip's configured sources already hold the CPU build (VERSION+cpu, e.g. a local wheel
#      folder): that one. The check asks for the +cpu build by name, so it downloads nothing
#      and fails at once where no source has it.
#   3. Linux x86_64 with an NVIDIA GPU (nvidia-smi lists one): PyPI's CUDA build.
#   4. Linux x86_64 otherwise: the CPU build from PyTorch's CPU wheel index, beside the
#      configured sources (which keep serving torch's own dependencies).
#   5. Anything else (macOS, aarch64): PyPI's build, which is the CPU one there.
set -euo pipefail
py="$1"
version="${2:-2.13.0}"
cpu_index="${MITEXTURE_TORCH_CPU_INDEX:-https://download.pytorch.org/whl/cpu}"

if [ -n "${MITEXTURE_TORCH_INDEX:-}" ]; then
  echo "torch==$version --index-url $MITEXTURE_TORCH_INDEX"
  exit 0
fi
if "$py" -m pip install --disable-pip-version-check --dry-run --no-deps --ignore-installed \
     --quiet "torch==$version+cpu" >/dev/null 2>&1; then
  echo "torch==$version+cpu"
  exit 0
fi
if [ "$(uname -s)" = Linux ] && [ "$(uname -m)" = x86_64 ]; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    echo "torch==$version"
  else
    echo "torch==$version+cpu --extra-index-url $cpu_index"
  fi
  exit 0
fi
echo "torch==$version"
