"""The repository is self-contained: no file names a path of the machine it was written on."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", ".ruff_cache", ".ipynb_checkpoints"}

# Where a development machine keeps checkouts, homes and scratch files. System locations a
# program may legitimately look in (/usr/lib for libLLVM, /proc/self/status) are not listed.
MACHINE_PATH = re.compile(
    r"(?<![\w.~$/-])(/(?:work|home|root|Users|tmp|mnt|media|scratch|private|var/folders)/"
    r"|[A-Za-z]:\\\\?(?:Users|work)\\)"
)


def tracked_files() -> list[Path]:
    """The repository's files: ``git ls-files`` in a checkout, else every file under it
    (a copy without .git) minus caches and the venv."""
    if (REPO / ".git").exists() and shutil.which("git"):
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True
        ).stdout
        return [REPO / p for p in out.decode().split("\0") if p]
    return [
        p for p in REPO.rglob("*") if p.is_file() and not SKIP_DIRS & set(p.relative_to(REPO).parts)
    ]


def test_the_pattern_finds_machine_paths_and_spares_system_ones():
    # built from pieces, so that this file does not hold what it forbids
    bad = ('Path("/{}/shared/data")', "--work /{}/x", "C:\\{}\\me", "cd /{}/u/repo")
    for text, root in zip(bad, ("work", "tmp", "Users", "home"), strict=True):
        assert MACHINE_PATH.search(text.format(root)), text
    for ok in ("/usr/lib/libLLVM.so", "/proc/self/status", "../shared/data", "~/.cache/mitexture"):
        assert not MACHINE_PATH.search(ok), ok
    assert not MACHINE_PATH.search("$TMPDIR/x") and not MACHINE_PATH.search("a/tmp/b")


def test_no_absolute_machine_paths_in_the_repository():
    files = tracked_files()
    assert len(files) > 50
    hits = []
    for p in files:
        if not p.is_file():  # deleted in the work tree, not yet committed
            continue
        data = p.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary: images, meshes' buffers
        for n, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                hits.append(f"{p.relative_to(REPO)}:{n}: {line.strip()[:120]}")
    if hits:
        pytest.fail("absolute paths of a machine in the repository:\n" + "\n".join(hits))
