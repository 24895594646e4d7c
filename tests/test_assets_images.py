"""Image I/O: sRGB curve, PNG/JPEG/EXR/HDR loading, 16-bit precision, EXIF, atomic writes."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from mitexture import scenes
from mitexture.assets import images as im
from mitexture.errors import MitextureError


def _pil():
    from PIL import Image

    return Image


# ------------------------------------------------------------------------------ sRGB curve


def test_srgb_known_values_and_round_trip():
    # 0.5 encoded is 0.2140 linear; 188/255 is the classic "50 % grey" (0.5029 linear).
    assert im.srgb_to_linear(np.array(0.5)) == pytest.approx(0.214041, abs=1e-6)
    assert im.srgb_to_linear(np.array(188 / 255)) == pytest.approx(0.502886, abs=1e-5)
    assert im.srgb_to_linear(np.array(0.02)) == pytest.approx(0.02 / 12.92)
    x = np.linspace(0.0, 1.0, 1001)
    assert np.allclose(im.linear_to_srgb(im.srgb_to_linear(x)), x, atol=1e-9)
    assert np.allclose(im.srgb_to_linear(im.linear_to_srgb(x)), x, atol=1e-9)
    # The two branches meet at the threshold (no jump a gradient would trip on).
    t = 0.0031308
    assert im.linear_to_srgb(np.array(t - 1e-9)) == pytest.approx(
        im.linear_to_srgb(np.array(t + 1e-9)), abs=1e-6
    )
    assert im.srgb_to_linear(np.array(-0.3)) == 0.0
    assert im.srgb_to_linear(np.zeros(3, np.float32)).dtype == np.float32


def test_srgb_torch_matches_numpy_and_is_differentiable():
    torch = pytest.importorskip("torch")
    x = torch.linspace(-0.1, 1.2, 257, dtype=torch.float64, requires_grad=True)
    enc = im.linear_to_srgb_torch(x)
    assert np.allclose(enc.detach().numpy(), im.linear_to_srgb(x.detach().numpy()), atol=1e-12)
    enc.sum().backward()
    assert torch.isfinite(x.grad).all()
    assert (x.grad[x.detach() > 0] > 0).all()  # monotone
    y = torch.tensor([0.0, 1e-4, 0.04045, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    # gradcheck away from the kink at 0.04045 (finite differences straddle it there)
    smooth = torch.tensor([1e-4, 0.03, 0.5, 1.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(im.srgb_to_linear_torch, (smooth,))
    assert torch.autograd.gradcheck(im.linear_to_srgb_torch, (smooth,))
    dec = im.srgb_to_linear_torch(y)
    assert np.allclose(dec.detach().numpy(), im.srgb_to_linear(y.detach().numpy()), atol=1e-12)
    dec.sum().backward()
    assert torch.isfinite(y.grad).all()
    zero = torch.zeros(1, requires_grad=True)
    (grad,) = torch.autograd.grad(im.linear_to_srgb_torch(zero).sum(), [zero])
    assert torch.isfinite(grad).all()  # the bare pow would give inf at 0


# ------------------------------------------------------------------------------ PNG / JPEG


def test_8bit_png_decodes_to_linear_with_straight_alpha(tmp_path):
    Image = _pil()
    rgba = np.zeros((2, 3, 4), np.uint8)
    rgba[..., 0], rgba[..., 1], rgba[..., 2], rgba[..., 3] = 128, 255, 0, 64
    Image.fromarray(rgba).save(tmp_path / "a.png")
    out = im.load_image(tmp_path / "a.png")
    assert out.shape == (2, 3, 4) and out.dtype == np.float32
    assert out[0, 0, 0] == pytest.approx(0.2158605, abs=1e-6)  # sRGB 128 -> linear
    assert out[0, 0, 1] == pytest.approx(1.0)
    assert out[0, 0, 3] == pytest.approx(64 / 255)  # alpha is not sRGB-decoded, not premultiplied


def test_grayscale_and_rgb_without_alpha(tmp_path):
    Image = _pil()
    Image.fromarray(np.full((4, 5), 200, np.uint8)).save(tmp_path / "g.png")
    g = im.load_image(tmp_path / "g.png")
    assert g.shape == (4, 5, 4)
    assert np.all(g[..., 0] == g[..., 1]) and np.all(g[..., 1] == g[..., 2])
    assert np.all(g[..., 3] == 1.0)
    Image.fromarray(np.zeros((3, 3, 3), np.uint8)).save(tmp_path / "c.jpg")
    assert np.all(im.load_image(tmp_path / "c.jpg")[..., 3] == 1.0)


def test_16bit_gray_png_keeps_precision(tmp_path):
    Image = _pil()
    values = np.array([[1000, 1001, 1002, 65535]], np.uint16)
    Image.fromarray(values).save(tmp_path / "g16.png")  # Pillow writes mode I;16
    out = im.load_image(tmp_path / "g16.png")
    enc = im.linear_to_srgb(out[0, :, 0].astype(np.float64))
    assert np.allclose(enc * 65535, values[0], atol=0.02)
    assert len(np.unique(out[0, :3, 0])) == 3  # 8-bit truncation would merge them


def test_16bit_rgba_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.random((9, 7, 4)).astype(np.float32)
    im.save_png(tmp_path / "c16.png", x, bits=16)
    y = im.load_image(tmp_path / "c16.png")
    assert np.abs(y - x).max() < 1e-4  # 8 bits would give ~1e-2
    assert np.abs(y[..., 3] - x[..., 3]).max() <= 0.5 / 65535 + 1e-7


def _png16_with_all_filters(arr: np.ndarray) -> bytes:
    """Encode (H, W, 3) uint16 as PNG using filter type y % 5 on row y (all five filters)."""
    h, w, c = arr.shape
    bpp = 2 * c
    raw = arr.astype(">u2").reshape(h, w * c).view(np.uint8).reshape(h, w, bpp).astype(np.int32)
    pad = np.zeros((h + 1, w + 1, bpp), np.int32)
    pad[1:, 1:] = raw
    a, b, cc = pad[1:, :-1], pad[:-1, 1:], pad[:-1, :-1]
    p = a + b - cc
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - cc)
    paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, cc))
    preds = [np.zeros_like(a), a, b, (a + b) // 2, paeth]
    rows = []
    for y in range(h):
        ft = y % 5
        rows.append(bytes([ft]) + ((raw[y] - preds[ft][y]) & 0xFF).astype(np.uint8).tobytes())

    def chunk(kind, body):
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"".join(rows)))
        + chunk(b"IEND", b"")
    )


def test_16bit_png_decoder_handles_every_filter_type(tmp_path):
    rng = np.random.default_rng(1)
    arr = rng.integers(0, 65536, (11, 6, 3)).astype(np.uint16)
    (tmp_path / "f.png").write_bytes(_png16_with_all_filters(arr))
    out = im.load_image(tmp_path / "f.png")
    enc = np.round(im.linear_to_srgb(out[..., :3].astype(np.float64)) * 65535)
    assert np.abs(enc - arr).max() <= 1


def test_exif_orientation_is_applied(tmp_path):
    Image = _pil()
    # Stored 32 wide x 16 high: left half red, right half blue. Orientation 6 means "rotate
    # 90 degrees clockwise to display", so the displayed image is 16 wide x 32 high with the
    # red half on top.
    a = np.zeros((16, 32, 3), np.uint8)
    a[:, :16, 0] = 255
    a[:, 16:, 2] = 255
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(a).save(tmp_path / "r.jpg", exif=exif.tobytes(), quality=95)
    out = im.load_image(tmp_path / "r.jpg")
    assert out.shape[:2] == (32, 16)
    top, bottom = out[:12].mean((0, 1)), out[-12:].mean((0, 1))
    assert top[0] > 0.8 and top[2] < 0.1
    assert bottom[2] > 0.8 and bottom[0] < 0.1


def test_real_photo_loads(tmp_path):
    out = im.load_image(scenes.photos("bear_plushie") / "03.jpg")
    assert out.shape == (768, 768, 4) and 0.0 <= out.min() and out.max() <= 1.0


# ------------------------------------------------------------------------------ save_png


def test_save_png_srgb_flag(tmp_path):
    Image = _pil()
    x = np.full((2, 2, 3), 0.5, np.float32)
    im.save_png(tmp_path / "lin.png", x, srgb=False)
    im.save_png(tmp_path / "srgb.png", x)
    assert np.asarray(Image.open(tmp_path / "lin.png"))[0, 0, 0] == 128
    assert np.asarray(Image.open(tmp_path / "srgb.png"))[0, 0, 0] == 188
    im.save_png(tmp_path / "gray.png", np.full((3, 3), 0.25, np.float32), srgb=False)
    assert Image.open(tmp_path / "gray.png").mode == "L"


def test_save_is_atomic(tmp_path):
    target = tmp_path / "out.png"
    im.save_png(target, np.zeros((2, 2, 3), np.float32))
    before = target.read_bytes()
    with pytest.raises(MitextureError, match="non-finite"):
        im.save_png(target, np.full((2, 2, 3), np.nan, np.float32))
    assert target.read_bytes() == before  # a failed save leaves the old file alone
    im.save_exr(tmp_path / "out.exr", np.ones((2, 2, 3), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.exr", "out.png"]  # no temp files


# ------------------------------------------------------------------------------ EXR / HDR


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_exr_round_trip(tmp_path, channels):
    rng = np.random.default_rng(channels)
    x = (rng.random((5, 6, channels)) * 100).astype(np.float32)
    im.save_exr(tmp_path / "x.exr", x)
    y = im.load_exr(tmp_path / "x.exr")
    assert y.shape == (5, 6, channels) and np.array_equal(x, y)
    rgba = im.load_image(tmp_path / "x.exr")  # linear: no sRGB decoding, no clipping
    assert rgba.shape == (5, 6, 4) and np.array_equal(rgba[..., 0], x[..., 0])


def test_load_image_reads_flat_hdr(tmp_path):
    # 2x2 flat RGBE: mantissa 128 with exponent 129 is 128 * 2^(129-136) = 1.0.
    pixels = bytes([128, 0, 0, 129, 0, 128, 0, 130, 0, 0, 0, 0, 64, 64, 64, 136])
    (tmp_path / "t.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 2 +X 2\n" + pixels)
    out = im.load_image(tmp_path / "t.hdr")
    assert out.shape == (2, 2, 4)
    assert np.allclose(out[0, 0], [1, 0, 0, 1]) and np.allclose(out[0, 1], [0, 2, 0, 1])
    assert np.allclose(out[1, 0, :3], 0) and np.allclose(out[1, 1, :3], 64)


# ------------------------------------------------------------------------------ errors


def test_missing_file(tmp_path):
    with pytest.raises(MitextureError, match="not found.*nope.png"):
        im.load_image(tmp_path / "nope.png")


def test_truncated_png(tmp_path):
    Image = _pil()
    rng = np.random.default_rng(2)
    Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "full.png")
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "half.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(MitextureError, match="(truncated|corrupt).*half.png") as e:
        im.load_image(tmp_path / "half.png")
    assert "\n" not in str(e.value)


def test_truncated_16bit_png(tmp_path):
    im.save_png(tmp_path / "full.png", np.random.default_rng(3).random((32, 32, 3)), bits=16)
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "half.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(MitextureError, match="(truncated|corrupt).*half.png"):
        im.load_image(tmp_path / "half.png")


def test_not_an_image(tmp_path):
    (tmp_path / "notes.png").write_text("hello, I am text")
    with pytest.raises(MitextureError, match="not an image.*notes.png"):
        im.load_image(tmp_path / "notes.png")
    (tmp_path / "fake.exr").write_text("text")
    with pytest.raises(MitextureError, match="not an OpenEXR.*fake.exr"):
        im.load_image(tmp_path / "fake.exr")


def test_save_png_rejects_bad_input(tmp_path):
    with pytest.raises(MitextureError, match="bit depth"):
        im.save_png(tmp_path / "a.png", np.zeros((2, 2, 3)), bits=12)
    with pytest.raises(MitextureError, match="shape"):
        im.save_png(tmp_path / "a.png", np.zeros((2, 2, 5)))
