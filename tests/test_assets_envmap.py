"""Envmaps: Radiance RGBE decoding (flat and RLE), EXR, validation, sphere-mean normalisation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mitexture import scenes
from mitexture.assets.envmap import (
    envmap_mean_luminance,
    load_envmap,
    normalize_envmap,
    save_envmap_exr,
)
from mitexture.assets.images import save_exr
from mitexture.errors import MitextureError


def _rgbe(rgb: np.ndarray) -> np.ndarray:
    """float (H, W, 3) -> RGBE bytes (H, W, 4), Walter's encoding."""
    m = rgb.max(-1)
    mant, e = np.frexp(m)
    scale = np.where(m > 1e-32, mant * 256.0 / np.where(m > 0, m, 1), 0.0)
    out = np.zeros(rgb.shape[:2] + (4,), np.uint8)
    out[..., :3] = np.floor(rgb * scale[..., None]).astype(np.uint8)
    out[..., 3] = np.where(m > 1e-32, e + 128, 0)
    return out


def _rle_channel(row: bytes) -> bytes:
    """One channel of a scanline in Radiance's new RLE (runs >= 3 coded as runs)."""
    out, i, n = bytearray(), 0, len(row)
    while i < n:
        j = i
        while j < n and row[j] == row[i] and j - i < 127:
            j += 1
        if j - i >= 3:
            out += bytes([128 + j - i, row[i]])
            i = j
            continue
        j = i
        while j < n and j - i < 128 and not (j + 2 < n and row[j] == row[j + 1] == row[j + 2]):
            j += 1
        out += bytes([j - i]) + row[i:j]
        i = j
    return bytes(out)


def write_hdr(path: Path, rgb: np.ndarray, *, rle: bool) -> np.ndarray:
    """Write an .hdr file; returns the exactly representable values it holds."""
    q = _rgbe(rgb)
    h, w = q.shape[:2]
    body = bytearray()
    for y in range(h):
        if rle:
            body += bytes([2, 2, w >> 8, w & 255])
            for c in range(4):
                body += _rle_channel(q[y, :, c].tobytes())
        else:
            body += q[y].tobytes()
    path.write_bytes(
        b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode() + bytes(body)
    )
    e = q[..., 3].astype(np.int32)
    return np.where(e[..., None] > 0, q[..., :3] * np.ldexp(1.0, e - 136)[..., None], 0.0)


def _test_image(h=6, w=40):
    rng = np.random.default_rng(0)
    img = rng.random((h, w, 3)) * 50
    img[:, 5:30] = [0.5, 0.25, 0.125]  # long runs for the RLE path
    img[2, 3] = 0  # a black pixel (exponent 0)
    return img


@pytest.mark.parametrize("rle", [False, True])
def test_hdr_decodes_exactly(tmp_path, rle):
    expected = write_hdr(tmp_path / "e.hdr", _test_image(), rle=rle)
    env = load_envmap(tmp_path / "e.hdr")
    assert env.shape == (6, 40, 3) and env.dtype == np.float32
    assert np.array_equal(env, expected.astype(np.float32))
    assert np.all(env[2, 3] == 0)


def test_hdr_bottom_up_orientation_is_flipped(tmp_path):
    write_hdr(tmp_path / "a.hdr", _test_image(), rle=False)
    data = (tmp_path / "a.hdr").read_bytes().replace(b"-Y 6 +X 40", b"+Y 6 +X 40")
    (tmp_path / "b.hdr").write_bytes(data)
    assert np.array_equal(load_envmap(tmp_path / "b.hdr"), load_envmap(tmp_path / "a.hdr")[::-1])


@pytest.mark.parametrize(
    "name, peak, mean", [("mud_road_puresky", 0.918, 0.3661), ("studio_small_03", 3520.0, 2.2137)]
)
def test_bundled_hdri_known_values(name, peak, mean):
    """The bundled Poly Haven HDRIs (run-length encoded RGBE, 2x2 box-filtered from 1k)."""
    env = load_envmap(scenes.envmap(name))
    assert env.shape == (256, 512, 3)
    # mud_road is a soft sky (no value above 1); studio_small_03 has lamps in the thousands.
    assert env.max() == pytest.approx(peak, rel=1e-3)
    assert envmap_mean_luminance(env) == pytest.approx(mean, rel=1e-3)
    assert env.min() >= 0 and np.isfinite(env).all()
    # Row 0 is the +Y pole: the sky is brighter than the ground.
    if name.startswith("mud_road"):
        assert env[:50].mean() > env[-50:].mean()


def test_exr_round_trip(tmp_path):
    env = _test_image().astype(np.float32)
    save_envmap_exr(tmp_path / "e.exr", env)
    assert np.array_equal(load_envmap(tmp_path / "e.exr"), env)
    rgba = np.concatenate([env, np.ones_like(env[..., :1])], -1)
    save_exr(tmp_path / "rgba.exr", rgba)
    assert load_envmap(tmp_path / "rgba.exr").shape == env.shape  # alpha dropped


def test_normalize_envmap_constant_and_weighting():
    env = np.full((32, 64, 3), 5.0, np.float32)
    assert np.allclose(normalize_envmap(env), 1.0, atol=1e-6)
    # Luminance uses Rec.709 weights: pure green of 1 has luminance 0.7152.
    green = np.zeros((32, 64, 3), np.float32)
    green[..., 1] = 1
    assert envmap_mean_luminance(green) == pytest.approx(0.7152, rel=1e-6)
    # Upper hemisphere lit, lower dark: half the sphere -> mean 0.5 -> scale 2.
    half = np.zeros((32, 64, 3), np.float32)
    half[:16] = 1
    assert np.allclose(normalize_envmap(half)[:16], 2.0, atol=1e-5)
    # L = |cos(theta)| has a sphere mean of exactly 1/2; the unweighted row mean is 2/pi.
    h = 256
    theta = np.pi * (np.arange(h) + 0.5) / h
    env = np.repeat(np.abs(np.cos(theta))[:, None, None], 8, axis=1).repeat(3, axis=2)
    assert envmap_mean_luminance(env) == pytest.approx(0.5, rel=1e-4)
    # A bright pole row counts for little: the weighting is by solid angle.
    pole = np.zeros((64, 128, 3), np.float32)
    pole[0] = 1
    assert envmap_mean_luminance(pole) < 1e-3


def test_normalize_bundled_hdri():
    path = scenes.envmap("st_fagans_interior")
    assert envmap_mean_luminance(normalize_envmap(load_envmap(path))) == pytest.approx(
        1.0, rel=1e-5
    )


# ------------------------------------------------------------------------------ errors


def test_errors(tmp_path):
    with pytest.raises(MitextureError, match="not found.*missing.hdr"):
        load_envmap(tmp_path / "missing.hdr")
    (tmp_path / "text.hdr").write_text("just some words\n")
    with pytest.raises(MitextureError, match="not a Radiance HDR.*text.hdr"):
        load_envmap(tmp_path / "text.hdr")
    (tmp_path / "env.png").write_bytes(b"\x89PNG")
    with pytest.raises(MitextureError, match="unsupported envmap format.*env.png"):
        load_envmap(tmp_path / "env.png")

    bad = np.ones((4, 8, 3), np.float32)
    bad[1, 1, 1] = np.nan
    save_exr(tmp_path / "nan.exr", bad)
    with pytest.raises(MitextureError, match="NaN/inf.*nan.exr"):
        load_envmap(tmp_path / "nan.exr")
    bad = np.ones((4, 8, 3), np.float32)
    bad[0, 0, 0] = -1
    save_exr(tmp_path / "neg.exr", bad)
    with pytest.raises(MitextureError, match="negative.*neg.exr"):
        load_envmap(tmp_path / "neg.exr")
    save_exr(tmp_path / "y.exr", np.ones((4, 8), np.float32))
    with pytest.raises(MitextureError, match="3 colour channels.*y.exr"):
        load_envmap(tmp_path / "y.exr")
    with pytest.raises(MitextureError, match="NaN/inf"):
        save_envmap_exr(tmp_path / "out.exr", np.full((4, 8, 3), np.inf, np.float32))
    assert not (tmp_path / "out.exr").exists()
    with pytest.raises(MitextureError, match="mean luminance is zero"):
        normalize_envmap(np.zeros((4, 8, 3), np.float32))


def test_truncated_hdr(tmp_path):
    write_hdr(tmp_path / "full.hdr", _test_image(), rle=True)
    data = (tmp_path / "full.hdr").read_bytes()
    (tmp_path / "cut.hdr").write_bytes(data[: len(data) // 2])
    with pytest.raises(MitextureError, match="truncated.*cut.hdr") as e:
        load_envmap(tmp_path / "cut.hdr")
    assert "\n" not in str(e.value)
