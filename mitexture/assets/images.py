"""Image I/O in one colour-space contract: every array in memory is LINEAR float.

* 8/16-bit PNG and JPEG files are sRGB-encoded; they are decoded to linear on load and encoded
  on save (``srgb=False`` stores data maps such as roughness/metallic as-is).
* EXR and Radiance HDR files are linear and pass through unchanged.
* Alpha is straight (not premultiplied) and never sRGB-encoded.
* Arrays are (H, W, C) with row 0 = top of the image.

The files are decoded and encoded by well-kept libraries, never by hand: Pillow for 8-bit PNG,
JPEG and its other formats (EXIF orientation included), OpenCV for 16-bit PNG (Pillow reads
16-bit colour PNGs at 8 bits and cannot write them) and Radiance RGBE, OpenEXR for EXR. cv2 is
imported only where it is used, so ``import mitexture`` stays fast.

Every bad input raises :class:`~mitexture.errors.MitextureError` with a one-line message that
names the file. Every write goes through :mod:`mitexture.files`: atomic (an interrupted run
never leaves a half-written image behind) and with an ordinary file mode.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mitexture.errors import MitextureError, one_line
from mitexture.files import atomic_path, write_bytes

if TYPE_CHECKING:  # torch is heavy: only the *_torch functions import it, lazily.
    import torch

__all__ = [
    "encode_png",
    "linear_to_srgb",
    "linear_to_srgb_torch",
    "load_exr",
    "load_hdr",
    "load_image",
    "load_image_saturation",
    "load_pixels",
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
_IMAGE_MAGIC = {_PNG_SIGNATURE: "PNG", b"\xff\xd8\xff": "JPEG"}  # for "corrupt", not "not an image"
_HDR_SUFFIXES = (".hdr", ".pic", ".rgbe")
_RGBE_FORMAT = "32-bit_rle_rgbe"
_HDR_HEADER_MAX = 1 << 16  # a Radiance header (text lines + resolution) is a few hundred bytes
_EXIF_ORIENTATION = 0x0112


# --------------------------------------------------------------------------------------------
# sRGB transfer curve
# --------------------------------------------------------------------------------------------

REC709_LUMINANCE = (0.2126, 0.7152, 0.0722)
"""Rec. 709 / sRGB luminance weights of R, G and B (they sum to 1: a grey offset d adds d)."""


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
# Helpers
# --------------------------------------------------------------------------------------------


def _require_file(path: PathLike, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise MitextureError(f"{what} not found: {path}")
    if not path.is_file():
        raise MitextureError(f"{what} is not a file: {path}")
    if path.stat().st_size == 0:
        raise MitextureError(f"{what} is an empty file (0 bytes): {path}")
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
    """numpy equivalent of PIL.ImageOps.exif_transpose, for the pixels OpenCV decodes."""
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


@contextlib.contextmanager
def _pillow_errors(path: Path) -> Iterator[None]:
    """Turn what Pillow raises for a bad file into one-line errors that name ``path``."""
    from PIL import UnidentifiedImageError

    try:
        yield
    except UnidentifiedImageError:
        with open(path, "rb") as fh:
            head = fh.read(8)
        kind = next((k for magic, k in _IMAGE_MAGIC.items() if head.startswith(magic)), None)
        if kind is not None:  # e.g. a PNG whose IHDR checksum fails: Pillow "cannot identify" it
            raise MitextureError(f"corrupt {kind} (its header cannot be read): {path}") from None
        raise MitextureError(f"not an image (format not recognised): {path}") from None
    except (OSError, SyntaxError, ValueError, struct.error, zlib.error) as exc:
        raise MitextureError(f"corrupt or truncated image ({one_line(exc)}): {path}") from None


# --------------------------------------------------------------------------------------------
# OpenCV: 16-bit PNG and Radiance RGBE
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _quiet_opencv() -> Iterator:
    """Yield cv2 with its own log silenced: a file it cannot read becomes our one-line error,
    not a multi-line log on stderr (libpng still prints its own one-line warning)."""
    import cv2

    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield cv2
    finally:
        cv2.utils.logging.setLogLevel(level)


def _swap_red_blue(arr: np.ndarray) -> np.ndarray:
    """RGB(A) <-> BGR(A), OpenCV's channel order; other channel counts pass unchanged."""
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        return arr[..., [2, 1, 0, 3][: arr.shape[2]]]
    return arr


def _opencv_decode(source: Path | bytes, path: Path, what: str) -> np.ndarray:
    """Decode a file (or its bytes) with OpenCV as stored (IMREAD_UNCHANGED: depth, channels,
    no EXIF rotation) -> (H, W[, C]) in RGB(A) order. OpenCV answers None for a file it cannot
    decode; that becomes a one-line error naming ``path``."""
    with _quiet_opencv() as cv2:
        try:
            if isinstance(source, bytes):
                arr = cv2.imdecode(np.frombuffer(source, np.uint8), cv2.IMREAD_UNCHANGED)
            else:
                arr = cv2.imread(str(source), cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:
            raise MitextureError(f"corrupt or truncated {what} ({one_line(exc)}): {path}") from None
    if arr is None:
        raise MitextureError(f"corrupt or truncated {what} (OpenCV cannot decode it): {path}")
    return _swap_red_blue(arr)


def _png_bit_depth(head: bytes) -> int | None:
    """The bit depth in a PNG's IHDR chunk (always the first one), None if ``head`` is no PNG."""
    if head.startswith(_PNG_SIGNATURE) and head[12:16] == b"IHDR" and len(head) > 24:
        return head[24]
    return None


def _load_png16(path: Path) -> np.ndarray:
    """A 16-bit PNG (grey, grey + alpha as RGBA, RGB, RGBA) -> (H, W[, C]) float32 in [0, 1],
    still sRGB-encoded. OpenCV decodes it at full precision; its IMREAD_UNCHANGED ignores the
    EXIF orientation, so Pillow reads that tag and numpy applies it."""
    from PIL import Image

    data = path.read_bytes()
    arr = _opencv_decode(data, path, "PNG")
    with _pillow_errors(path), Image.open(io.BytesIO(data)) as im:
        orientation = int(im.getexif().get(_EXIF_ORIENTATION, 1))
    return _apply_exif_orientation(arr, orientation).astype(np.float32) / 65535.0


def load_hdr(path: PathLike) -> np.ndarray:
    """Read a Radiance RGBE ``.hdr`` file to (H, W, 3) float32 linear RGB (OpenCV decodes it).

    Values follow Walter's rgbe.c (mantissa * 2^(e - 136), exponent 0 is black), as Mitsuba
    reads them. The header's EXPOSURE line is ignored, as most readers do; XYZE files and
    orientations other than ``-Y H +X W`` / ``+Y H +X W`` (rows stored bottom to top) are
    rejected.
    """
    path = _require_file(path, "HDR image")
    with open(path, "rb") as fh:
        head = fh.read(_HDR_HEADER_MAX)
    if not head.startswith(b"#?"):
        raise MitextureError(f"not a Radiance HDR file (missing '#?' signature): {path}")
    # Header: text lines up to an empty line, then the resolution line.
    end = head.find(b"\n\n")
    if end < 0:
        raise MitextureError(f"truncated Radiance HDR (header not terminated): {path}")
    header = head[:end].decode("latin-1").splitlines()
    fmt = next((ln.split("=", 1)[1].strip() for ln in header if ln.startswith("FORMAT=")), None)
    if fmt is not None and fmt != _RGBE_FORMAT:
        raise MitextureError(f"unsupported Radiance HDR format {fmt!r} (need RGBE): {path}")
    res_end = head.find(b"\n", end + 2)
    if res_end < 0:
        raise MitextureError(f"truncated Radiance HDR (no resolution line): {path}")
    res = head[end + 2 : res_end].decode("latin-1").split()
    if len(res) != 4 or res[0] not in ("-Y", "+Y") or res[2] != "+X":
        raise MitextureError(f"unsupported Radiance HDR resolution line {' '.join(res)!r}: {path}")
    try:
        height, width = int(res[1]), int(res[3])
    except ValueError:
        raise MitextureError(f"corrupt Radiance HDR resolution line: {path}") from None
    if height <= 0 or width <= 0:
        raise MitextureError(f"corrupt Radiance HDR (size {width}x{height}): {path}")

    if res[0] == "+Y" or header[-1].strip() != f"FORMAT={_RGBE_FORMAT}":
        # OpenCV reads only the common header (the FORMAT line last, rows top to bottom):
        # give it that header in front of the same pixel data, and flip the rows back below.
        canonical = f"#?RADIANCE\nFORMAT={_RGBE_FORMAT}\n\n-Y {height} +X {width}\n".encode()
        rgb = _opencv_decode(canonical + path.read_bytes()[res_end + 1 :], path, "Radiance HDR")
    else:
        rgb = _opencv_decode(path, path, "Radiance HDR")
    if rgb.shape != (height, width, 3) or rgb.dtype != np.float32:
        raise MitextureError(f"corrupt Radiance HDR (decoded as {rgb.shape} {rgb.dtype}): {path}")
    if res[0] == "+Y":  # bottom-to-top storage: flip so that row 0 is the top
        rgb = rgb[::-1]
    return np.ascontiguousarray(rgb)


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
        raise MitextureError(f"corrupt or truncated EXR ({one_line(exc)}): {path}") from None
    for names in (("R", "G", "B", "A"), ("R", "G", "B"), ("Y", "A"), ("Y",)):
        if all(n in channels for n in names):
            if names == ("Y", "A"):  # luminance + alpha: expand Y so the result is RGBA
                names = ("Y", "Y", "Y", "A")
            return np.ascontiguousarray(np.stack([channels[n] for n in names], axis=-1))
    raise MitextureError(
        f"unsupported EXR channels {sorted(channels)} (need Y or R,G,B[,A]): {path}"
    )


def save_exr(path: PathLike, array: np.ndarray) -> Path:
    """Write float32 linear data as OpenEXR (ZIP, lossless), atomically; returns the path.

    (H, W)/(H, W, 1) is stored as the single channel 'Y' (Mitsuba reads it as a one-channel
    bitmap), 3 channels as R, G, B, 4 as R, G, B, A.
    """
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
    return Path(path)


# --------------------------------------------------------------------------------------------
# Public load/save
# --------------------------------------------------------------------------------------------


def _load_pil(path: Path) -> tuple[np.ndarray, bool]:
    """PNG/JPEG/... via Pillow, EXIF orientation applied -> ((H, W[, C]) float32, encoded):
    ``encoded`` says the values are 8/16-bit ones in [0, 1] (sRGB colour), not linear floats."""
    from PIL import Image, ImageOps

    with _pillow_errors(path), Image.open(path) as im:
        im.load()  # decode now: truncated files fail here, not later
        im = ImageOps.exif_transpose(im)
        mode = im.mode
        if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
            # 16-bit grayscale (TIFF, ...): Pillow gives integer modes, full range 0..65535.
            return np.asarray(im, dtype=np.float32) / 65535.0, True
        if mode == "F":  # float TIFF and friends store linear data
            return np.asarray(im, dtype=np.float32), False
        if mode in ("1", "L"):
            target = "L"
        elif mode in ("LA", "La"):
            target = "LA"
        elif mode in ("RGBA", "RGBa", "PA") or "transparency" in im.info:
            target = "RGBA"
        else:  # RGB, P, CMYK, YCbCr, ...
            target = "RGB"
        return np.asarray(im.convert(target), dtype=np.float32) / 255.0, True


def _load_stored(path: PathLike) -> tuple[np.ndarray, bool]:
    """(H, W, C) float32 as the file stores it, and whether its values are integer codes
    scaled to [0, 1] (8/16-bit PNG, JPEG, ...: sRGB colour) rather than linear floats."""
    path = _require_file(path, "image")
    ext = path.suffix.lower()
    with open(path, "rb") as fh:
        head = fh.read(32)
    if ext == ".exr" or head[:4] == _EXR_MAGIC:
        return load_exr(path), False
    if ext in _HDR_SUFFIXES or head[:2] == b"#?":
        return load_hdr(path), False
    if _png_bit_depth(head) == 16:
        arr, encoded = _load_png16(path), True
    else:
        arr, encoded = _load_pil(path)
    return np.array(arr[..., None] if arr.ndim == 2 else arr, dtype=np.float32), encoded


def _colour_channels(arr: np.ndarray) -> int:
    """How many of an (H, W, C) image's channels are colour (the rest is alpha)."""
    return 1 if arr.shape[2] <= 2 else 3


def load_pixels(path: PathLike, *, srgb: bool = True) -> np.ndarray:
    """Load an image as (H, W, C) float32 with the file's own channels: 1 grey, 2 grey + alpha,
    3 RGB, 4 RGBA (a 16-bit grey + alpha PNG comes as RGBA).

    EXR and Radiance HDR are linear and returned as stored. 8/16-bit files (PNG, JPEG, ...)
    hold values in [0, 1]: with ``srgb`` their colour channels are sRGB-decoded to linear
    (alpha never is); with ``srgb=False`` they are returned as stored (data maps such as
    roughness, metallic, masks). EXIF orientation is applied.
    """
    arr, encoded = _load_stored(path)
    if srgb and encoded:
        n_color = _colour_channels(arr)
        arr[..., :n_color] = srgb_to_linear(arr[..., :n_color])
    return arr


def load_image(path: PathLike) -> np.ndarray:
    """Load an image as (H, W, 4) float32: linear RGB + straight alpha (1 where absent).

    8/16-bit PNG/JPEG (and other Pillow formats) are treated as sRGB-encoded and decoded;
    EXR and Radiance HDR are linear. EXIF orientation is applied; grayscale becomes RGB.
    """
    return _to_rgba(load_pixels(path), Path(path))


def load_image_saturation(path: PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`load_image`, and which colour channels the file stored at its maximum code
    (255 in 8 bits, 65535 in 16): (H, W, 3) bool, grey broadcast to RGB; None for EXR and
    Radiance HDR, whose floats are not clipped by the format.

    A camera's saturated channel says "at least this bright", not "this bright" (``fit``
    reads it as a lower bound). It is read from the stored codes, in straight colour, before
    any decoding, premultiplication or resampling mixes clipped and unclipped values.
    """
    arr, encoded = _load_stored(path)
    saturated = None
    n_color = _colour_channels(arr)
    if encoded:
        # codes / maxval: the maximum code is exactly 1.0 in float32
        saturated = arr[..., :n_color] >= 1.0
        if n_color == 1:
            saturated = np.repeat(saturated, 3, axis=2)
        arr[..., :n_color] = srgb_to_linear(arr[..., :n_color])
    return _to_rgba(arr, Path(path)), saturated


def encode_png(array: np.ndarray, *, srgb: bool = True, bits: int = 8, name: str = "PNG") -> bytes:
    """The bytes of an 8- or 16-bit PNG file of a linear float image (H, W[, 1|2|3|4]).

    With ``srgb=True`` colour channels are sRGB-encoded (alpha never is); with ``srgb=False``
    values are stored as-is (roughness/metallic maps). Values are clipped to [0, 1] and
    rounded; NaN/inf are refused. 8 bits go through Pillow (grey, grey + alpha, RGB, RGBA),
    16 bits through OpenCV (grey, RGB, RGBA; grey + alpha is stored as RGBA). ``name`` (the
    file, say) goes into the error messages.
    """
    if bits not in (8, 16):
        raise MitextureError(f"PNG bit depth must be 8 or 16, not {bits}: {name}")
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4) or arr.shape[0] * arr.shape[1] == 0:
        raise MitextureError(f"cannot save array of shape {arr.shape} as PNG: {name}")
    if not np.all(np.isfinite(arr)):
        raise MitextureError(f"cannot save non-finite values (NaN/inf) as PNG: {name}")
    arr = arr.copy()
    n_color = 1 if arr.shape[2] <= 2 else 3  # channels after the colour ones are alpha
    if srgb:
        arr[..., :n_color] = linear_to_srgb(arr[..., :n_color])
    maxval = 255 if bits == 8 else 65535
    q = np.round(np.clip(arr, 0.0, 1.0) * maxval)
    if bits == 8:
        from PIL import Image

        q8 = q.astype(np.uint8)
        buf = io.BytesIO()
        # Pillow infers L / LA / RGB / RGBA from the array's shape.
        Image.fromarray(q8[..., 0] if q8.shape[2] == 1 else q8).save(buf, format="PNG")
        return buf.getvalue()
    q16 = q.astype(np.uint16)
    if q16.shape[2] == 2:  # OpenCV writes 1, 3 or 4 channels
        q16 = q16[..., [0, 0, 0, 1]]
    with _quiet_opencv() as cv2:
        ok, png = cv2.imencode(".png", _swap_red_blue(q16), [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise MitextureError(f"OpenCV could not encode the array {q16.shape} as PNG: {name}")
    return png.tobytes()


def save_png(
    path: PathLike, rgb_or_rgba_linear: np.ndarray, *, srgb: bool = True, bits: int = 8
) -> Path:
    """Save a linear float image (H, W[, 1|2|3|4]) as an 8- or 16-bit PNG, atomically.

    With ``srgb=True`` colour channels are sRGB-encoded (alpha never is); with ``srgb=False``
    values are stored as-is (roughness/metallic maps). Values are clipped to [0, 1] and rounded.
    Returns the path.
    """
    return write_bytes(path, encode_png(rgb_or_rgba_linear, srgb=srgb, bits=bits, name=str(path)))
