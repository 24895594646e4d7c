"""Texture maps on disk: ``textures/{albedo,roughness,metallic}.{png,exr}`` of the result folder.

Maps in memory are float32 (H, W, C) arrays, row 0 = top, all LINEAR. On disk (DESIGN.md):
8-bit PNGs hold albedo sRGB-encoded and roughness/metallic linear (grayscale); EXRs hold the
same maps linear float32 and are the lossless copy every reader should prefer.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from ..assets.images import linear_to_srgb, srgb_to_linear
from ..errors import MitextureError

SRGB_MAPS = frozenset({"albedo"})
"""Maps whose 8-bit files are sRGB-encoded (colours); every other map is stored linear."""
STANDARD_MAPS = ("albedo", "roughness", "metallic")


def as_map(value: np.ndarray, name: str = "map") -> np.ndarray:
    """Return ``value`` as a float32 (H, W, C) array with C in (1, 3); (H, W) becomes (H, W, 1).

    Also accepts torch tensors (detached and moved to the CPU here, without importing torch).
    """
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    a = np.asarray(value, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 3) or a.shape[0] == 0 or a.shape[1] == 0:
        raise MitextureError(f"texture map '{name}' must be (H, W, 1|3), got shape {a.shape}")
    return a


def to_uint8(value: np.ndarray, srgb: bool) -> np.ndarray:
    """Quantise a linear map to 8 bits (sRGB-encoded when ``srgb``); clips to [0, 1], NaN -> 0."""
    a = np.nan_to_num(np.asarray(value, np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    a = np.clip(a, 0.0, 1.0)
    if srgb:
        a = linear_to_srgb(a)
    return np.round(a * 255.0).astype(np.uint8)


def encode_png(value: np.ndarray, srgb: bool) -> bytes:
    """PNG bytes of an (H, W, 1|3) linear map (8-bit; grayscale for one channel)."""
    from PIL import Image

    u8 = to_uint8(as_map(value), srgb)
    img = Image.fromarray(u8[:, :, 0], "L") if u8.shape[2] == 1 else Image.fromarray(u8, "RGB")
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Write via a temporary file in the same folder and os.replace it, so readers (and a run
    killed mid-write) never see a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Atomically write ``data`` to ``path`` (creating parent folders)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, lambda p: p.write_bytes(data))
    return path


def write_exr(path: str | os.PathLike, value: np.ndarray) -> Path:
    """Atomically write a linear float32 EXR: one channel as 'Y' (Mitsuba reads it as a
    single-channel bitmap), three as 'RGB'. ZIP compression (lossless)."""
    import OpenEXR

    path = Path(path)
    a = np.ascontiguousarray(as_map(value, path.stem))
    channels = {"Y": np.ascontiguousarray(a[:, :, 0])} if a.shape[2] == 1 else {"RGB": a}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, lambda p: OpenEXR.File(header, channels).write(str(p)))
    return path


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """Read an EXR written by ``write_exr`` (or any RGB/Y EXR) as float32 (H, W, 1|3)."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch or "RGBA" in ch:
            px = ch["RGB"].pixels if "RGB" in ch else ch["RGBA"].pixels[:, :, :3]
        elif "Y" in ch:
            px = ch["Y"].pixels[:, :, None]
        elif all(k in ch for k in "RGB"):
            px = np.stack([ch[k].pixels for k in "RGB"], -1)
        elif len(ch) == 1:
            px = next(iter(ch.values())).pixels
            px = px[:, :, None] if px.ndim == 2 else px
        else:
            raise MitextureError(f"{path}: unsupported EXR channels {sorted(ch)}")
        return np.array(px, dtype=np.float32)


def read_png(path: str | os.PathLike, srgb: bool) -> np.ndarray:
    """Read an 8/16-bit PNG as linear float32 (H, W, 1|3), sRGB-decoding when ``srgb``."""
    from PIL import Image

    with Image.open(path) as img:
        if img.mode == "L":
            a = np.asarray(img, np.float32)[:, :, None] / 255.0
        elif img.mode.startswith("I"):  # 16-bit grayscale
            a = np.asarray(img, np.float32)[:, :, None] / 65535.0
        else:
            a = np.asarray(img.convert("RGB"), np.float32) / 255.0
    return (srgb_to_linear(a) if srgb else a).astype(np.float32)


def write_textures(folder: str | os.PathLike, maps: Mapping[str, np.ndarray]) -> dict[str, Path]:
    """Write every map as ``NAME.png`` (8-bit) and ``NAME.exr`` (linear float32) into ``folder``.

    ``albedo`` is sRGB-encoded in its PNG, other maps are stored linear (roughness, metallic).
    Values outside [0, 1] are clipped in the PNGs only. Returns {"albedo.png": path, ...}.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for name, value in maps.items():
        a = as_map(value, name)
        written[f"{name}.exr"] = write_exr(folder / f"{name}.exr", a)
        png = encode_png(a, srgb=name in SRGB_MAPS)
        written[f"{name}.png"] = write_bytes_atomic(folder / f"{name}.png", png)
    return written


def read_textures(folder: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the maps of ``folder`` back as linear float32 (H, W, C), preferring the EXR of each
    name over its PNG. Raises MitextureError when the folder holds no map."""
    folder = Path(folder)
    maps: dict[str, np.ndarray] = {}
    for p in sorted(folder.glob("*.exr")):
        if not p.name.startswith("."):
            maps[p.stem] = read_exr(p)
    for p in sorted(folder.glob("*.png")):
        if not p.name.startswith(".") and p.stem not in maps:
            maps[p.stem] = read_png(p, srgb=p.stem in SRGB_MAPS)
    if not maps:
        raise MitextureError(f"no texture maps (*.exr, *.png) in {folder}")
    return maps
