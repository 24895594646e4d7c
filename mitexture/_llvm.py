"""Find a libLLVM that Dr.Jit's LLVM backend can use, before drjit is imported.

Dr.Jit 1.5 needs LLVM >= 19: with 15 or 16 the process aborts inside the first kernel, and 14
is rejected with a misleading "could not be found". Dr.Jit reads DRJIT_LIBLLVM_PATH, so we set
it to the newest suitable library unless the user already did.
"""

from __future__ import annotations

import glob
import os
import re
import sys

MIN_LLVM = 19
_SEARCH = [
    "/usr/lib/x86_64-linux-gnu",
    "/usr/lib/aarch64-linux-gnu",
    "/usr/lib64",
    "/usr/lib",
    "/usr/local/lib",
    "/usr/lib/llvm-*/lib",
    "/opt/homebrew/opt/llvm/lib",
    "/usr/local/opt/llvm/lib",
]
_VERSION = re.compile(r"libLLVM(?:-|\.so\.|\.)(\d+)")


def _candidates() -> list[tuple[int, str]]:
    found = []
    for d in _SEARCH:
        for path in glob.glob(os.path.join(d, "libLLVM*")):
            m = _VERSION.search(os.path.basename(path))
            if m:
                found.append((int(m.group(1)), path))
    return sorted(set(found), reverse=True)


def find_libllvm() -> tuple[str | None, list[int]]:
    """Return (path of the newest libLLVM >= 19 or None, all major versions seen)."""
    cands = _candidates()
    versions = sorted({v for v, _ in cands})
    for v, path in cands:
        if v >= MIN_LLVM:
            return path, versions
    return None, versions


_problem: str | None = None


def configure() -> None:
    """Set DRJIT_LIBLLVM_PATH unless the user did; remember a problem to report later."""
    global _problem
    if os.environ.get("DRJIT_LIBLLVM_PATH") or sys.platform == "darwin":
        return
    path, versions = find_libllvm()
    if path:
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    else:
        seen = ", ".join(map(str, versions)) if versions else "none"
        _problem = (
            f"Dr.Jit's LLVM backend needs libLLVM >= {MIN_LLVM} (found: {seen}); "
            "install it with `apt-get install -y libllvm19` or set DRJIT_LIBLLVM_PATH"
        )


def check(variant: str) -> None:
    """Raise a clear error if an LLVM variant is requested but no usable libLLVM exists."""
    from .errors import MitextureError

    if variant.startswith("llvm") and _problem:
        raise MitextureError(_problem)
