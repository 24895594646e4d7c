"""libLLVM discovery: Dr.Jit 1.5 needs LLVM >= 19; older ones abort or are rejected."""

from __future__ import annotations

import pytest

from mitexture import _llvm
from mitexture.errors import MitextureError


@pytest.fixture
def libdir(tmp_path, monkeypatch):
    monkeypatch.setattr(_llvm, "_SEARCH", [str(tmp_path)])
    monkeypatch.delenv("DRJIT_LIBLLVM_PATH", raising=False)
    monkeypatch.setattr(_llvm, "_problem", None)
    monkeypatch.setattr(_llvm.sys, "platform", "linux")
    return tmp_path


def test_picks_newest_suitable(libdir, monkeypatch):
    for name in [
        "libLLVM-14.so.1",
        "libLLVM-15.so",
        "libLLVM.so.19.1",
        "libLLVM-19.so",
        "libLLVM-20.so.1",
    ]:
        (libdir / name).touch()
    path, versions = _llvm.find_libllvm()
    assert path.endswith("libLLVM-20.so.1") and versions == [14, 15, 19, 20]
    _llvm.configure()
    import os

    assert os.environ["DRJIT_LIBLLVM_PATH"].endswith("libLLVM-20.so.1")
    _llvm.check("llvm_ad_rgb")  # no error


def test_only_old_llvm_gives_a_clear_error(libdir):
    (libdir / "libLLVM-15.so.1").touch()
    (libdir / "libLLVM-14.so").touch()
    _llvm.configure()
    with pytest.raises(MitextureError, match=r"libLLVM >= 19 \(found: 14, 15\).*libllvm19"):
        _llvm.check("llvm_ad_rgb")
    _llvm.check("cuda_ad_rgb")  # the CUDA variant does not need LLVM


def test_user_setting_wins(libdir, monkeypatch):
    (libdir / "libLLVM-19.so").touch()
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", "/custom/libLLVM.so")
    _llvm.configure()
    import os

    assert os.environ["DRJIT_LIBLLVM_PATH"] == "/custom/libLLVM.so"
