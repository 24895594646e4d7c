"""The repository is self-contained: no file names a path of the machine it was written on."""

from __future__ import annotations

import os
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


# --------------------------------------------------------------------------- set-up's torch
STUB_PYTHON = """#!/usr/bin/env bash
# a python whose pip finds the +cpu build only where $HAS_CPU_BUILD is 1
[ "$HAS_CPU_BUILD" = 1 ]
"""


@pytest.mark.skipif(
    shutil.which("bash") is None or os.uname().sysname != "Linux" or os.uname().machine != "x86_64",
    reason="the CUDA/CPU split of PyPI's torch is Linux x86_64's",
)
@pytest.mark.parametrize(
    "has_cpu_build, gpu, index, want",
    [
        ("1", False, "", "torch==2.13.0+cpu"),  # the configured sources hold it (a wheel folder)
        (
            "0",
            False,
            "",
            "torch==2.13.0+cpu --extra-index-url https://download.pytorch.org/whl/cpu",
        ),
        ("0", True, "", "torch==2.13.0"),  # an NVIDIA GPU: PyPI's CUDA build
        (
            "1",
            False,
            "https://example.org/cu130",
            "torch==2.13.0 --index-url https://example.org/cu130",
        ),
    ],
)
def test_setup_picks_the_cpu_torch_build_unless_there_is_a_gpu(
    tmp_path, has_cpu_build, gpu, index, want
):
    """scripts/torch_source.sh with pip and nvidia-smi stubbed: a stock machine (PyPI only,
    no GPU) gets the CPU build from PyTorch's CPU index, not PyPI's CUDA build."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    py = bin_dir / "python"
    py.write_text(STUB_PYTHON)
    py.chmod(0o755)
    smi = bin_dir / "nvidia-smi"  # ahead of any real one on PATH
    smi.write_text("#!/usr/bin/env bash\n" + ("echo 'GPU 0: NVIDIA H100'" if gpu else "exit 9"))
    smi.chmod(0o755)
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin", "HAS_CPU_BUILD": has_cpu_build}
    if index:
        env["MITEXTURE_TORCH_INDEX"] = index
    out = subprocess.run(
        ["bash", str(REPO / "scripts" / "torch_source.sh"), str(py)],
        env=env, capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    assert out == want
