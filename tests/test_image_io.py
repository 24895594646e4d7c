"""Image I/O against other tools: files written by Mitsuba and Pillow read by ours, files
written by ours read by them; file modes of everything written; one-line errors for bad files.

Every expected value here comes from the other tool or from a known integer array, never from
mitexture's own reader or writer.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageOps

from mitexture import files
from mitexture.assets import images as im
from mitexture.errors import MitextureError
from mitexture.export.textures import read_textures, write_textures

H, W = 5, 7  # not square: a transposed or flipped read cannot pass


@pytest.fixture(scope="module")
def mi():
    mitsuba = pytest.importorskip("mitsuba")
    if "llvm_ad_rgb" not in mitsuba.variants():
        pytest.skip("mitsuba llvm_ad_rgb variant unavailable")
    mitsuba.set_variant("llvm_ad_rgb")  # the variant the rest of the suite uses
    return mitsuba


def _srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 decode, written out here (independent of mitexture's curve)."""
    e = np.asarray(encoded, np.float64)
    return np.where(e <= 0.04045, e / 12.92, ((e + 0.055) / 1.055) ** 2.4)


# ------------------------------------------------------------------ other tools -> ours


def test_16bit_rgba_png_from_mitsuba(tmp_path, mi):
    rng = np.random.default_rng(1)
    known = rng.integers(0, 65536, (H, W, 4)).astype(np.uint16)
    mi.Bitmap(known, mi.Bitmap.PixelFormat.RGBA).write(str(tmp_path / "m.png"))
    raw = im.load_pixels(tmp_path / "m.png", srgb=False)
    assert raw.shape == (H, W, 4)
    np.testing.assert_array_equal(np.round(raw * 65535).astype(np.uint16), known)  # exact
    rgba = im.load_image(tmp_path / "m.png")
    np.testing.assert_allclose(rgba[..., :3], _srgb_decode(known[..., :3] / 65535), atol=1e-6)
    np.testing.assert_array_equal(np.round(rgba[..., 3] * 65535), known[..., 3])  # alpha linear


def test_radiance_hdr_from_mitsuba(tmp_path, mi):
    rng = np.random.default_rng(2)
    known = (10.0 ** rng.uniform(-3, 3, (H, W, 3))).astype(np.float32)
    known[1, 2] = 0.0  # black: RGBE exponent 0
    mi.Bitmap(known, mi.Bitmap.PixelFormat.RGB).write(str(tmp_path / "m.hdr"))
    ours = im.load_hdr(tmp_path / "m.hdr")
    assert ours.shape == (H, W, 3) and ours.dtype == np.float32
    # RGBE shares one exponent per pixel: the error is below 1/128 of the pixel's maximum.
    peak = known.max(-1, keepdims=True)
    assert np.all(np.abs(ours - known) <= peak / 128 + 1e-30)
    assert np.all(ours[1, 2] == 0.0)
    np.testing.assert_array_equal(ours, np.array(mi.Bitmap(str(tmp_path / "m.hdr"))))
    np.testing.assert_array_equal(im.load_image(tmp_path / "m.hdr")[..., :3], ours)


@pytest.mark.parametrize(
    "header",
    [
        b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\nEXPOSURE=2.0\n\n",  # FORMAT not the last line
        b"#?RADIANCE\n# no FORMAT line at all\n\n",
    ],
    ids=["exposure_after_format", "no_format"],
)
def test_radiance_hdr_header_variants(tmp_path, mi, header):
    rng = np.random.default_rng(11)
    mi.Bitmap(rng.random((H, W, 3)).astype(np.float32) * 5).write(str(tmp_path / "m.hdr"))
    data = (tmp_path / "m.hdr").read_bytes()
    (tmp_path / "v.hdr").write_bytes(header + data[data.index(b"\n\n") + 2 :])
    expected = np.array(mi.Bitmap(str(tmp_path / "m.hdr")))
    np.testing.assert_array_equal(im.load_hdr(tmp_path / "v.hdr"), expected)  # EXPOSURE ignored


@pytest.mark.parametrize("fmt", ["Y", "RGB", "RGBA"])
def test_exr_from_mitsuba(tmp_path, mi, fmt):
    rng = np.random.default_rng(3)
    known = (rng.random((H, W, len(fmt))) * 100 - 10).astype(np.float32)
    mi.Bitmap(known, getattr(mi.Bitmap.PixelFormat, fmt)).write(str(tmp_path / "m.exr"))
    np.testing.assert_array_equal(im.load_exr(tmp_path / "m.exr"), known)  # exact, unclipped
    rgba = im.load_image(tmp_path / "m.exr")
    np.testing.assert_array_equal(rgba[..., 0], known[..., 0])  # linear: no sRGB decoding


def _orientation_reference(img: Image.Image, orientation: int) -> np.ndarray:
    """What Pillow's exif_transpose displays for ``img`` tagged with ``orientation``."""
    exif = Image.Exif()
    exif[0x0112] = orientation
    img.info["exif"] = exif.tobytes()
    return np.asarray(ImageOps.exif_transpose(img))


@pytest.mark.parametrize("orientation", range(1, 9))
def test_16bit_grey_png_from_pillow_with_exif(tmp_path, orientation):
    rng = np.random.default_rng(4)
    known = rng.integers(0, 65536, (H, W)).astype(np.uint16)
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(known).save(tmp_path / "g.png", exif=exif.tobytes())  # mode I;16
    with Image.open(tmp_path / "g.png") as check:
        assert check.mode == "I;16" and check.getexif()[0x0112] == orientation
    expected = _orientation_reference(Image.fromarray(known), orientation)
    raw = im.load_pixels(tmp_path / "g.png", srgb=False)
    assert raw.shape == expected.shape + (1,)
    np.testing.assert_array_equal(np.round(raw[..., 0] * 65535).astype(np.uint16), expected)


@pytest.mark.parametrize("orientation", [3, 5, 6, 8])
def test_jpeg_from_pillow_with_exif(tmp_path, orientation):
    # 2 x 3 blocks of flat, distinct colours: JPEG keeps a flat block's colour within a few
    # levels, so each block's centre is compared with the known colour it must land on.
    colours = np.array(
        [
            [[250, 10, 10], [10, 250, 10], [10, 10, 250]],
            [[250, 250, 10], [10, 250, 250], [128, 128, 128]],
        ],
        np.uint8,
    )
    known = np.kron(colours, np.ones((16, 16, 1), np.uint8))
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(known).save(tmp_path / "p.jpg", exif=exif.tobytes(), quality=95)
    expected = _orientation_reference(Image.fromarray(known), orientation).astype(np.float64)
    ours = im.load_pixels(tmp_path / "p.jpg", srgb=False)
    assert ours.shape == expected.shape
    for r in range(8, expected.shape[0], 16):
        for c in range(8, expected.shape[1], 16):
            got = ours[r - 4 : r + 4, c - 4 : c + 4].mean((0, 1)) * 255
            np.testing.assert_allclose(got, expected[r, c], atol=6, err_msg=f"block at {r},{c}")
    linear = im.load_image(tmp_path / "p.jpg")
    np.testing.assert_allclose(linear[..., :3], _srgb_decode(ours), atol=1e-5)
    assert np.all(linear[..., 3] == 1.0)


def test_16bit_rgb_png_from_mitsuba_at_full_precision(tmp_path, mi):
    """A 16-bit RGB PNG by Mitsuba: Pillow reads it at 8 bits (the high bytes), ours at 16."""
    rng = np.random.default_rng(5)
    known = rng.integers(0, 65536, (H, W, 3)).astype(np.uint16)
    mi.Bitmap(known, mi.Bitmap.PixelFormat.RGB).write(str(tmp_path / "c.png"))
    ours = np.round(im.load_pixels(tmp_path / "c.png", srgb=False) * 65535).astype(np.uint16)
    np.testing.assert_array_equal(ours, known)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "c.png")), known >> 8)


# ------------------------------------------------------------------ ours -> other tools


def test_our_16bit_png_read_by_mitsuba_and_pillow(tmp_path, mi):
    rng = np.random.default_rng(6)
    known = rng.integers(0, 65536, (H, W, 4)).astype(np.uint16)
    im.save_png(tmp_path / "rgba.png", known / 65535.0, srgb=False, bits=16)
    bmp = mi.Bitmap(str(tmp_path / "rgba.png"))
    assert bmp.pixel_format() == mi.Bitmap.PixelFormat.RGBA
    assert bmp.component_format() == mi.Struct.Type.UInt16
    np.testing.assert_array_equal(np.array(bmp), known)
    # Pillow reads 16-bit colour at 8 bits: the high byte of each value, in RGBA order.
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "rgba.png")), known >> 8)
    grey = known[..., 0]
    im.save_png(tmp_path / "grey.png", grey / 65535.0, srgb=False, bits=16)
    with Image.open(tmp_path / "grey.png") as g:
        assert g.mode == "I;16"
        np.testing.assert_array_equal(np.asarray(g), grey)
    # sRGB encoding on save: Mitsuba's Bitmap says the file is gamma-encoded, values match.
    linear = rng.random((H, W, 3)).astype(np.float32)
    im.save_png(tmp_path / "srgb.png", linear, bits=16)
    back = np.array(mi.Bitmap(str(tmp_path / "srgb.png"))).astype(np.float64) / 65535
    np.testing.assert_allclose(_srgb_decode(back), linear, atol=2e-5)


def test_our_grey_alpha_16bit_png_keeps_grey_and_alpha(tmp_path):
    rng = np.random.default_rng(7)
    la = rng.integers(0, 65536, (H, W, 2)).astype(np.uint16)
    im.save_png(tmp_path / "la.png", la / 65535.0, srgb=False, bits=16)
    rgba = np.asarray(Image.open(tmp_path / "la.png").convert("RGBA"))  # 8-bit view
    np.testing.assert_array_equal(rgba[..., :3], np.repeat(la[..., :1] >> 8, 3, axis=2))
    np.testing.assert_array_equal(rgba[..., 3], la[..., 1] >> 8)


def test_our_exr_read_by_mitsuba_single_channel_as_y(tmp_path, mi):
    rng = np.random.default_rng(8)
    y = rng.random((H, W, 1)).astype(np.float32) * 3
    im.save_exr(tmp_path / "y.exr", y)
    bmp = mi.Bitmap(str(tmp_path / "y.exr"))
    assert bmp.pixel_format() == mi.Bitmap.PixelFormat.Y and bmp.channel_count() == 1
    np.testing.assert_array_equal(np.array(bmp).reshape(H, W, 1), y)
    rgb = rng.random((H, W, 3)).astype(np.float32) * 3
    im.save_exr(tmp_path / "rgb.exr", rgb)
    bmp = mi.Bitmap(str(tmp_path / "rgb.exr"))
    assert bmp.pixel_format() == mi.Bitmap.PixelFormat.RGB
    np.testing.assert_array_equal(np.array(bmp), rgb)
    # The texture writer's one-channel maps are the same 'Y' EXRs.
    write_textures(tmp_path / "tex", {"albedo": rgb, "roughness": y})
    bmp = mi.Bitmap(str(tmp_path / "tex" / "roughness.exr"))
    assert bmp.pixel_format() == mi.Bitmap.PixelFormat.Y
    np.testing.assert_array_equal(np.array(bmp).reshape(H, W, 1), y)


def test_read_textures_reads_16bit_png_maps_at_full_precision(tmp_path):
    rng = np.random.default_rng(9)
    known = rng.integers(0, 65536, (H, W, 3)).astype(np.uint16)
    im.save_png(tmp_path / "albedo.png", known / 65535.0, srgb=False, bits=16)
    albedo = read_textures(tmp_path)["albedo"]
    assert albedo.shape == (H, W, 3)
    np.testing.assert_allclose(albedo, _srgb_decode(known / 65535), atol=1e-6)


# ------------------------------------------------------------------ file modes


@pytest.mark.parametrize("umask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_written_files_have_ordinary_modes(tmp_path, umask):
    old = os.umask(umask)
    try:
        img = np.full((4, 4, 3), 0.5, np.float32)
        written = [
            im.save_png(tmp_path / "a8.png", img),
            im.save_png(tmp_path / "a16.png", img, bits=16),
            im.save_exr(tmp_path / "a.exr", img),
            files.write_json(tmp_path / "a.json", {"x": 1.0}),
            *write_textures(tmp_path / "textures", {"albedo": img}).values(),
        ]
    finally:
        os.umask(old)
    for p in written:
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, p


# ------------------------------------------------------------------ bad files


def _make(tmp_path: Path, kind: str, mi=None) -> Path:
    rng = np.random.default_rng(10)
    img = rng.random((32, 32, 3)).astype(np.float32)
    if kind == "png8":
        return im.save_png(tmp_path / "full.png", img)
    if kind == "png16":
        return im.save_png(tmp_path / "full.png", img, bits=16)
    if kind == "jpeg":
        Image.fromarray((img * 255).astype(np.uint8)).save(tmp_path / "full.jpg", quality=90)
        return tmp_path / "full.jpg"
    if kind == "exr":
        return im.save_exr(tmp_path / "full.exr", img)
    mi.Bitmap(img * 10).write(str(tmp_path / "full.hdr"))  # run-length encoded scanlines
    return tmp_path / "full.hdr"


def _assert_one_line_naming(exc: pytest.ExceptionInfo, path: Path) -> None:
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg, msg


def _flip(data: bytes, start: int, n: int) -> bytes:
    return data[:start] + bytes(b ^ 0x5A for b in data[start : start + n]) + data[start + n :]


def _corrupt(kind: str, data: bytes) -> bytes:
    """A damage each format can tell: a checksum, a table or a length that cannot hold."""
    if kind == "png8":  # the IHDR body: its CRC no longer matches
        return _flip(data, 16, 8)
    if kind == "png16":  # the first IDAT's data: its CRC no longer matches (libpng checks it)
        return _flip(data, data.index(b"IDAT") + 20, 16)
    if kind == "jpeg":  # the first Huffman table's code counts overflow
        return _flip(data, data.index(b"\xff\xc4") + 5, 16)
    if kind == "exr":  # EXR has no checksum: its header's attributes
        return _flip(data, 8, 16)
    # RGBE: the first run-length scanline announces a width other than the image's
    marker = data.index(bytes([2, 2, 0, 32]))
    return data[: marker + 3] + bytes([31]) + data[marker + 4 :]


@pytest.mark.parametrize("kind", ["png8", "png16", "jpeg", "exr", "hdr"])
def test_bad_files_give_one_line_errors_naming_the_file(tmp_path, kind, mi, capfd):
    full = _make(tmp_path, kind, mi)
    data = full.read_bytes()
    cases = {
        "missing": (None, "not found"),
        "empty": (b"", "empty"),
        "truncated": (data[: len(data) // 2], "truncated"),
        "corrupt": (_corrupt(kind, data), "corrupt"),
    }
    capfd.readouterr()
    for i, (body, words) in enumerate(cases.values()):
        path = tmp_path / f"{i}{full.suffix}"  # a name that cannot match the words
        if body is not None:
            path.write_bytes(body)
        with pytest.raises(MitextureError, match=words) as e:
            im.load_image(path)
        _assert_one_line_naming(e, path)
    assert "loadsave" not in capfd.readouterr().err  # OpenCV's multi-line log stays quiet


def test_text_with_an_image_name_is_not_an_image(tmp_path):
    for name in ("notes.png", "notes.jpg"):
        (tmp_path / name).write_text("hello, I am text\nand a second line")
        with pytest.raises(MitextureError, match="not an image") as e:
            im.load_image(tmp_path / name)
        _assert_one_line_naming(e, tmp_path / name)
    (tmp_path / "notes.hdr").write_text("hello")
    with pytest.raises(MitextureError, match="not a Radiance HDR") as e:
        im.load_hdr(tmp_path / "notes.hdr")
    _assert_one_line_naming(e, tmp_path / "notes.hdr")
