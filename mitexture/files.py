"""Atomic file writes: every file mitexture writes goes through :func:`atomic_path`.

A file is written to a temporary name in its own folder and renamed over its target, so a
reader (or a run killed mid-write) sees the old file or the new one, never half of one. The
file gets the mode an ordinary ``open(path, "w")`` would give it (0666 less the umask), not
the 0600 of ``tempfile.mkstemp``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

PathLike = str | os.PathLike

__all__ = [
    "atomic_path",
    "default_mode",
    "json_safe",
    "save_torch",
    "write_bytes",
    "write_json",
    "write_text",
]


def default_mode() -> int:
    """0666 less the process umask: what ``open(path, "w")`` creates."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block succeeds it replaces ``path``.

    Parent folders are created. On error the temporary file is removed and ``path`` is left
    as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, default_mode())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path: PathLike, data: bytes) -> Path:
    """Atomically write ``data`` to ``path``; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: PathLike, text: str) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return write_bytes(path, text.encode("utf-8"))


def json_safe(o: Any) -> Any:
    """``o`` with NaN and infinities as None and numpy/Path values as plain Python ones:
    strict JSON readers (JavaScript, jq) reject Python's bare NaN."""
    import numpy as np

    if isinstance(o, bool | int | str) or o is None:
        return o
    if isinstance(o, float | np.floating):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist())
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: PathLike, obj: Any) -> Path:
    """Atomically write ``obj`` as strict JSON (indented; NaN/inf as null)."""
    text = json.dumps(json_safe(obj), indent=2, allow_nan=False)
    return write_text(path, text + "\n")


def save_torch(path: PathLike, obj: Any) -> Path:
    """``torch.save`` of tensors and plain data, atomically (a kill mid-write keeps the
    previous checkpoint). Read it back with ``torch.load(path, weights_only=True)``."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return write_bytes(path, buf.getvalue())


class Locked(Exception):
    """The lock is held by another process (``holder``: what it wrote into the lock file)."""

    def __init__(self, path: Path, holder: str):
        super().__init__(f"{path} is locked by {holder or 'another process'}")
        self.path, self.holder = path, holder


@contextlib.contextmanager
def lock(path: PathLike, *, wait: bool = True) -> Iterator[None]:
    """Hold an exclusive advisory lock on the file ``path`` for the block (created if need
    be; the holder's pid is written into it). ``wait=False`` raises :class:`Locked` at once
    when another process holds it. The operating system releases the lock when its process
    dies, however it dies, so a killed run never leaves a stale lock behind. A no-op where
    ``fcntl`` does not exist (Windows)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path, "a+")  # noqa: SIM115 - held open for the block
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            fh.seek(0)
            raise Locked(path, fh.read().strip()) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
    finally:
        fh.close()
