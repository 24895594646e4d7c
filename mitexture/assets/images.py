"""Image I/O in one colour-space contract: every array in memory is LINEAR float.

* 8/16-bit PNG and JPEG files are sRGB-encoded; they are decoded to linear on load and encoded
  on save (``srgb=False`` stores data maps such as roughness/metallic as-is).
* EXR and Radiance HDR files are linear and pass through unchanged.
* Alpha is straight (not premultiplied) and never sRGB-encoded.
* Arrays are (H, W, C) with row 0 = top of the image.

Every bad input raises :class:`~mitexture.errors.MitextureError` with a one-line message that
names the file. All writes are atomic (temporary file in the target folder, then ``os.replace``)
so an interrupted run never leaves a half-written image behind.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import warnings
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mitexture.errors import MitextureError

if TYPE_CHECKING:  # torch is heavy: only the *_torch functions import it, lazily.
    import torch

__all__ = [
    "atomic_path",
    "linear_to_srgb",
    "linear_to_srgb_torch",
    "load_exr",
    "load_hdr",
    "load_image",
    "save_exr",
    "save_png",
    "srgb_to_linear",
    "srgb_to_linear_torch",
]

PathLike = str | os.PathLike

# The IEC 61966-2-1 constants. The decode threshold is 0.04045 and the encode threshold its
# image 0.0031308; both branches meet there to within float precision.
_SRGB_DECODE_T = 0.04045
_SRGB_ENCODE_T = 0.0031308

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"


# --------------------------------------------------------------------------------------------
# sRGB transfer curve
# --------------------------------------------------------------------------------------------


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values to linear with the exact piecewise sRGB curve.

    Negative inputs are clamped to 0; values above 1 follow the curve's analytic extension.
    The result is float32 for integer/float32 input, float64 for float64 input.
    """
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float32)
    x = np.maximum(x, 0)
    # np.maximum keeps the unused pow branch off the tiny values (no underflow noise).
    high = ((np.maximum(x, _SRGB_DECODE_T) + 0.055) / 1.055) ** 2.4
    return np.where(x <= _SRGB_DECODE_T, x / 12.92, high).astype(x.dtype, copy=False)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Encode linear values with the exact piecewise sRGB curve (inverse of srgb_to_linear).

    Negative inputs are clamped to 0; no upper clamp (callers clip before quantising).
    """
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float32)
    x = np.maximum(x, 0)
    high = 1.055 * np.maximum(x, _SRGB_ENCODE_T) ** (1 / 2.4) - 0.055
    return np.where(x <= _SRGB_ENCODE_T, x * 12.92, high).astype(x.dtype, copy=False)


def srgb_to_linear_torch(x: torch.Tensor) -> torch.Tensor:
    """Differentiable torch version of :func:`srgb_to_linear` (input clamped to >= 0)."""
    import torch

    x = torch.clamp(x, min=0.0)
    # The pow branch sees max(x, T) so neither it nor its gradient is evaluated near 0,
    # where torch.where would otherwise propagate NaN/inf gradients from the unused branch.
    high = ((torch.clamp(x, min=_SRGB_DECODE_T) + 0.055) / 1.055) ** 2.4
    return torch.where(x <= _SRGB_DECODE_T, x / 12.92, high)


def linear_to_srgb_torch(x: torch.Tensor) -> torch.Tensor:
    """Differentiable torch version of :func:`linear_to_srgb` (input clamped to >= 0).

    The gradient is finite everywhere (x**(1/2.4) has an infinite slope at 0, which the
    linear toe and the clamped pow avoid).
    """
    import torch

    x = torch.clamp(x, min=0.0)
    high = 1.055 * torch.clamp(x, min=_SRGB_ENCODE_T) ** (1 / 2.4) - 0.055
    return torch.where(x <= _SRGB_ENCODE_T, x * 12.92, high)


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    The temporary file lives in the same folder so ``os.replace`` is a rename on one
    filesystem (atomic on POSIX and Windows). On error the temporary file is removed and
    ``path`` is left untouched. Parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _require_file(path: PathLike, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise MitextureError(f"{what} not found: {path}")
    if not path.is_file():
        raise MitextureError(f"{what} is not a file: {path}")
    return path


def _to_rgba(arr: np.ndarray, path: Path) -> np.ndarray:
    """(H, W) or (H, W, 1|2|3|4) float -> (H, W, 4) float32 (gray broadcast, alpha=1 if absent)."""
    if arr.ndim == 2:
        arr = arr[..., None]
    c = arr.shape[2]
    if c == 1:
        rgb, alpha = np.repeat(arr, 3, axis=2), None
    elif c == 2:
        rgb, alpha = np.repeat(arr[..., :1], 3, axis=2), arr[..., 1:2]
    elif c in (3, 4):
        rgb, alpha = arr[..., :3], (arr[..., 3:4] if c == 4 else None)
    else:
        raise MitextureError(f"unsupported channel count {c} in image: {path}")
    if alpha is None:
        alpha = np.ones(arr.shape[:2] + (1,), arr.dtype)
    return np.ascontiguousarray(np.concatenate([rgb, alpha], axis=2), dtype=np.float32)


def _apply_exif_orientation(arr: np.ndarray, orientation: int) -> np.ndarray:
    """numpy equivalent of PIL.ImageOps.exif_transpose for the 16-bit PNG path."""
    if orientation == 2:
        return arr[:, ::-1]
    if orientation == 3:
        return arr[::-1, ::-1]
    if orientation == 4:
        return arr[::-1]
    if orientation == 5:
        return arr.swapaxes(0, 1)
    if orientation == 6:
        return np.rot90(arr, -1)
    if orientation == 7:
        return arr.swapaxes(0, 1)[::-1, ::-1]
    if orientation == 8:
        return np.rot90(arr, 1)
    return arr


# --------------------------------------------------------------------------------------------
# 16-bit PNG (Pillow silently truncates 16-bit RGB/RGBA PNGs to 8 bits, so we decode them)
# --------------------------------------------------------------------------------------------

_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> channels (3 = palette never 16-bit)


def _png_chunks(data: bytes, path: Path) -> Iterator[tuple[bytes, bytes]]:
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        ctype = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if len(body) != length or pos + 12 + length > len(data):
            raise MitextureError(f"truncated PNG (chunk {ctype!r} cut short): {path}")
        yield ctype, body
        if ctype == b"IEND":
            return
        pos += 12 + length
    raise MitextureError(f"truncated PNG (no IEND chunk): {path}")


def _png_ihdr(data: bytes) -> tuple[int, int, int, int, int] | None:
    """(width, height, bit_depth, colour_type, interlace) from a PNG's IHDR, or None."""
    if not data.startswith(_PNG_SIGNATURE) or len(data) < 33 or data[12:16] != b"IHDR":
        return None
    w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
    return w, h, depth, ctype, interlace


def _png_unfilter(rows: np.ndarray, filters: np.ndarray, bpp: int, path: Path) -> np.ndarray:
    """Undo PNG scanline filters for (H, W*bpp) uint8 data.

    Average and Paeth predict from the left, upper and upper-left *reconstructed* pixels, so a
    pixel depends only on pixels of a smaller x + y: every anti-diagonal can be reconstructed
    at once. That turns an H*W Python loop into H+W vectorised steps.
    """
    if np.any(filters > 4):
        raise MitextureError(f"corrupt PNG (invalid filter type {int(filters.max())}): {path}")
    h = rows.shape[0]
    w = rows.shape[1] // bpp
    src = rows.reshape(h, w, bpp).astype(np.int32)
    # One zero row/column of padding so the predictors need no boundary cases.
    out = np.zeros((h + 1, w + 1, bpp), np.int32)
    for k in range(h + w - 1):
        y = np.arange(max(0, k - w + 1), min(h, k + 1))
        x = k - y
        a = out[y + 1, x]
        b = out[y, x + 1]
        c = out[y, x]
        ft = filters[y][:, None]
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        pred = np.select(
            [ft == 0, ft == 1, ft == 2, ft == 3], [0, a, b, (a + b) // 2], default=paeth
        )
        out[y + 1, x + 1] = (src[y, x] + pred) & 0xFF
    return out[1:, 1:].astype(np.uint8).reshape(h, w * bpp)


def _read_png16(data: bytes, path: Path) -> np.ndarray | None:
    """Decode a non-interlaced 16-bit PNG to (H, W, C) uint16; None if this path can't."""
    ihdr = _png_ihdr(data)
    if ihdr is None:
        return None
    w, h, depth, ctype, interlace = ihdr
    if depth != 16 or ctype not in _PNG_CHANNELS or interlace != 0:
        return None
    idat = b"".join(body for ctype_, body in _png_chunks(data, path) if ctype_ == b"IDAT")
    try:
        raw = zlib.decompress(idat)
    except zlib.error as exc:
        raise MitextureError(f"corrupt or truncated PNG ({exc}): {path}") from None
    channels = _PNG_CHANNELS[ctype]
    bpp = 2 * channels
    stride = w * bpp + 1
    if len(raw) < h * stride:
        raise MitextureError(f"truncated PNG (image data too short): {path}")
    scan = np.frombuffer(raw, np.uint8, count=h * stride).reshape(h, stride)
    pixels = _png_unfilter(scan[:, 1:], scan[:, 0], bpp, path)
    return pixels.view(">u2").reshape(h, w, channels).astype(np.uint16)


def _write_png16(path: Path, arr: np.ndarray) -> None:
    """Write (H, W, C) uint16, C in 1..4, as a 16-bit PNG (Pillow can't write 16-bit colour)."""
    h, w, c = arr.shape
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    rows = arr.astype(">u2").reshape(h, w * c).view(np.uint8)
    # Filter 0 (none) on every row: simple, and zlib still compresses smooth maps well.
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = zlib.crc32(kind + body) & 0xFFFFFFFF
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", crc)

    png = (
        _PNG_SIGNATURE
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, ctype, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )
    path.write_bytes(png)


# --------------------------------------------------------------------------------------------
# Radiance RGBE (.hdr)
# --------------------------------------------------------------------------------------------


def _rgbe_rle_scanline(data: bytes, pos: int, width: int, path: Path) -> tuple[np.ndarray, int]:
    """Decode one 'new' RLE scanline starting after its 4-byte marker: (width, 4) uint8."""
    line = np.empty((4, width), np.uint8)
    n_data = len(data)
    for ch in range(4):
        x = 0
        while x < width:
            if pos >= n_data:
                raise MitextureError(f"truncated Radiance HDR (scanline data ends early): {path}")
            count = data[pos]
            pos += 1
            if count > 128:  # a run: one byte repeated count-128 times
                count -= 128
                if count > width - x or pos >= n_data:
                    raise MitextureError(f"corrupt Radiance HDR (bad run length): {path}")
                line[ch, x : x + count] = data[pos]
                pos += 1
            else:  # a literal span of count bytes
                if count == 0 or count > width - x or pos + count > n_data:
                    raise MitextureError(f"corrupt Radiance HDR (bad literal length): {path}")
                line[ch, x : x + count] = np.frombuffer(data, np.uint8, count, pos)
                pos += count
            x += count
    return line.T, pos


def _rgbe_flat_scanline(data: bytes, pos: int, width: int, path: Path) -> tuple[np.ndarray, int]:
    """Decode one uncompressed scanline, including the old (1, 1, 1, n) repeat encoding."""
    if pos + 4 * width > len(data):
        raise MitextureError(f"truncated Radiance HDR (scanline data ends early): {path}")
    px = np.frombuffer(data, np.uint8, 4 * width, pos).reshape(width, 4)
    if not np.any((px[:, 0] == 1) & (px[:, 1] == 1) & (px[:, 2] == 1)):
        return px, pos + 4 * width  # the common case: plain pixels
    out = np.empty((width, 4), np.uint8)
    x, shift = 0, 0
    while x < width:
        if pos + 4 > len(data):
            raise MitextureError(f"truncated Radiance HDR (scanline data ends early): {path}")
        r, g, b, e = data[pos : pos + 4]
        pos += 4
        if r == 1 and g == 1 and b == 1:
            if x == 0:
                raise MitextureError(f"corrupt Radiance HDR (repeat before any pixel): {path}")
            count = e << shift
            if count > width - x:
                raise MitextureError(f"corrupt Radiance HDR (bad repeat count): {path}")
            out[x : x + count] = out[x - 1]
            x += count
            shift += 8
        else:
            out[x] = (r, g, b, e)
            x += 1
            shift = 0
    return out, pos


def load_hdr(path: PathLike) -> np.ndarray:
    """Read a Radiance RGBE ``.hdr`` file to (H, W, 3) float32 linear RGB.

    Supports flat scanlines, the old repeat encoding and the common per-channel RLE. The
    header's EXPOSURE line is ignored, as most readers (and the files we ship) do; XYZE files
    and orientations other than ``-Y H +X W`` / ``+Y H +X W`` are rejected.
    """
    path = _require_file(path, "HDR image")
    data = path.read_bytes()
    if not data.startswith(b"#?"):
        raise MitextureError(f"not a Radiance HDR file (missing '#?' signature): {path}")
    # Header: text lines up to an empty line, then the resolution line.
    end = data.find(b"\n\n")
    if end < 0:
        raise MitextureError(f"truncated Radiance HDR (header not terminated): {path}")
    header = data[:end].decode("latin-1").splitlines()
    fmt = next((ln.split("=", 1)[1].strip() for ln in header if ln.startswith("FORMAT=")), None)
    if fmt is not None and fmt != "32-bit_rle_rgbe":
        raise MitextureError(f"unsupported Radiance HDR format {fmt!r} (need RGBE): {path}")
    res_end = data.find(b"\n", end + 2)
    if res_end < 0:
        raise MitextureError(f"truncated Radiance HDR (no resolution line): {path}")
    res = data[end + 2 : res_end].decode("latin-1").split()
    if len(res) != 4 or res[0] not in ("-Y", "+Y") or res[2] != "+X":
        raise MitextureError(f"unsupported Radiance HDR resolution line {' '.join(res)!r}: {path}")
    try:
        height, width = int(res[1]), int(res[3])
    except ValueError:
        raise MitextureError(f"corrupt Radiance HDR resolution line: {path}") from None
    if height <= 0 or width <= 0:
        raise MitextureError(f"corrupt Radiance HDR (size {width}x{height}): {path}")

    rgbe = np.empty((height, width, 4), np.uint8)
    pos = res_end + 1
    for y in range(height):
        head = data[pos : pos + 4]
        # 'New' RLE: marker (2, 2, width_hi, width_lo); only defined for 8 <= width < 32768.
        if (
            8 <= width < 32768
            and len(head) == 4
            and head[0] == 2
            and head[1] == 2
            and (head[2] << 8 | head[3]) == width
        ):
            rgbe[y], pos = _rgbe_rle_scanline(data, pos + 4, width, path)
        else:
            rgbe[y], pos = _rgbe_flat_scanline(data, pos, width, path)
    if res[0] == "+Y":  # bottom-to-top storage: flip so that row 0 is the top
        rgbe = rgbe[::-1]

    e = rgbe[..., 3].astype(np.int32)
    # Walter's rgbe.c convention (value = mantissa * 2^(e-136), e == 0 -> black), as Mitsuba.
    scale = np.where(e > 0, np.ldexp(np.float32(1.0), e - 136), 0.0).astype(np.float32)
    return np.ascontiguousarray(rgbe[..., :3].astype(np.float32) * scale[..., None])


# --------------------------------------------------------------------------------------------
# OpenEXR
# --------------------------------------------------------------------------------------------


def load_exr(path: PathLike) -> np.ndarray:
    """Read an OpenEXR file to (H, W, C) float32 (C = 1 for 'Y', 3 for RGB, 4 for RGBA).

    Only the first part is read; half/uint channels are converted to float32.
    """
    import OpenEXR

    path = _require_file(path, "EXR image")
    with open(path, "rb") as fh:
        if fh.read(4) != _EXR_MAGIC:
            raise MitextureError(f"not an OpenEXR file (bad magic number): {path}")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = {
                name: np.asarray(ch.pixels, dtype=np.float32)
                for name, ch in exr.parts[0].channels.items()
            }
    except Exception as exc:  # OpenEXR raises bare RuntimeErrors with multi-line text
        msg = " ".join(str(exc).split())[:200]
        raise MitextureError(f"corrupt or truncated EXR ({msg}): {path}") from None
    for names in (("R", "G", "B", "A"), ("R", "G", "B"), ("Y", "A"), ("Y",)):
        if all(n in channels for n in names):
            if names == ("Y", "A"):  # luminance + alpha: expand Y so the result is RGBA
                names = ("Y", "Y", "Y", "A")
            return np.ascontiguousarray(np.stack([channels[n] for n in names], axis=-1))
    raise MitextureError(
        f"unsupported EXR channels {sorted(channels)} (need Y or R,G,B[,A]): {path}"
    )


def save_exr(path: PathLike, array: np.ndarray) -> None:
    """Write float32 linear data as OpenEXR (ZIP): (H, W)/(H, W, 1) -> 'Y', 3 -> RGB, 4 -> RGBA."""
    import OpenEXR

    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3, 4):
        raise MitextureError(f"cannot save array of shape {arr.shape} as EXR: {path}")
    names = {1: "Y", 3: "RGB", 4: "RGBA"}[arr.shape[2]]
    channels = {n: np.ascontiguousarray(arr[..., i]) for i, n in enumerate(names)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp, OpenEXR.File(header, channels) as exr:
        exr.write(str(tmp))


# --------------------------------------------------------------------------------------------
# Public load/save
# --------------------------------------------------------------------------------------------


def _load_pil(path: Path, data: bytes) -> np.ndarray:
    """PNG/JPEG/... via Pillow -> (H, W, 4) float32 linear RGB + straight alpha."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()  # decode now: truncated files fail here, not later
            orientation = im.getexif().get(0x0112, 1)
            png16 = _read_png16(data, path)
            if png16 is not None:
                arr = _apply_exif_orientation(png16, orientation).astype(np.float32) / 65535.0
                return _encoded_to_linear(arr, path)
            ihdr = _png_ihdr(data)
            if ihdr is not None and ihdr[2] == 16 and ihdr[3] in (2, 4, 6):
                warnings.warn(
                    f"interlaced 16-bit colour PNG read at 8-bit precision: {path}", stacklevel=3
                )
            im = ImageOps.exif_transpose(im)
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
                # 16-bit grayscale PNG: Pillow gives integer modes, full range is 0..65535.
                arr = np.asarray(im, dtype=np.float32) / 65535.0
            elif mode == "F":  # float TIFF and friends store linear data
                return _to_rgba(np.asarray(im, dtype=np.float32), path)
            else:
                if mode in ("1", "L"):
                    target = "L"
                elif mode in ("LA", "La"):
                    target = "LA"
                elif mode in ("RGBA", "RGBa", "PA") or "transparency" in im.info:
                    target = "RGBA"
                else:  # RGB, P, CMYK, YCbCr, ...
                    target = "RGB"
                arr = np.asarray(im.convert(target), dtype=np.float32) / 255.0
    except MitextureError:
        raise
    except UnidentifiedImageError:
        raise MitextureError(f"not an image (format not recognised): {path}") from None
    except (OSError, SyntaxError, ValueError, struct.error, zlib.error) as exc:
        msg = " ".join(str(exc).split())[:200]
        raise MitextureError(f"corrupt or truncated image ({msg}): {path}") from None
    return _encoded_to_linear(arr, path)


def _encoded_to_linear(arr: np.ndarray, path: Path) -> np.ndarray:
    """sRGB-encoded colour in [0, 1] (+ linear alpha) -> (H, W, 4) float32 linear."""
    rgba = _to_rgba(arr, path)
    rgba[..., :3] = srgb_to_linear(rgba[..., :3])
    return rgba


def load_image(path: PathLike) -> np.ndarray:
    """Load an image as (H, W, 4) float32: linear RGB + straight alpha (1 where absent).

    8/16-bit PNG/JPEG (and other Pillow formats) are treated as sRGB-encoded and decoded;
    EXR and Radiance HDR are linear. EXIF orientation is applied; grayscale becomes RGB.
    """
    path = _require_file(path, "image")
    ext = path.suffix.lower()
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if ext == ".exr" or magic == _EXR_MAGIC:
        return _to_rgba(load_exr(path), path)
    if ext in (".hdr", ".pic", ".rgbe") or magic[:2] == b"#?":
        return _to_rgba(load_hdr(path), path)
    return _load_pil(path, path.read_bytes())


def save_png(
    path: PathLike, rgb_or_rgba_linear: np.ndarray, *, srgb: bool = True, bits: int = 8
) -> None:
    """Save a linear float image (H, W[, 1|2|3|4]) as an 8- or 16-bit PNG.

    With ``srgb=True`` colour channels are sRGB-encoded (alpha never is); with ``srgb=False``
    values are stored as-is (roughness/metallic maps). Values are clipped to [0, 1] and rounded.
    """
    if bits not in (8, 16):
        raise MitextureError(f"PNG bit depth must be 8 or 16, not {bits}: {path}")
    arr = np.asarray(rgb_or_rgba_linear, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4) or arr.shape[0] * arr.shape[1] == 0:
        raise MitextureError(f"cannot save array of shape {arr.shape} as PNG: {path}")
    if not np.all(np.isfinite(arr)):
        raise MitextureError(f"cannot save non-finite values (NaN/inf) as PNG: {path}")
    arr = arr.copy()
    n_color = 1 if arr.shape[2] <= 2 else 3  # channels after the colour ones are alpha
    if srgb:
        arr[..., :n_color] = linear_to_srgb(arr[..., :n_color])
    maxval = 255 if bits == 8 else 65535
    q = np.round(np.clip(arr, 0.0, 1.0) * maxval)
    with atomic_path(path) as tmp:
        if bits == 16:
            _write_png16(tmp, q.astype(np.uint16))
        else:
            from PIL import Image

            q8 = q.astype(np.uint8)
            # Pillow infers L / LA / RGB / RGBA from the array's shape.
            img = Image.fromarray(q8[..., 0] if q8.shape[2] == 1 else q8)
            img.save(tmp, format="PNG")
