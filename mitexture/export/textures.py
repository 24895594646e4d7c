"""Texture maps on disk: ``textures/{albedo,roughness,metallic}.{png,exr}`` of the result folder.

Maps in memory are float32 (H, W, C) arrays, row 0 = top, all LINEAR. On disk (docs/conventions.md):
8-bit PNGs hold albedo sRGB-encoded and roughness/metallic linear (grayscale); EXRs hold the
same maps linear float32 and are the lossless copy every reader should prefer.

Only the maps' file semantics live here (shapes, EXR before PNG); which map is sRGB is the
material schema's (:mod:`mitexture.material`), the files are encoded and decoded by
:mod:`mitexture.assets.images`, written through :mod:`mitexture.files`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..assets.images import encode_png, load_pixels, save_exr
from ..errors import MitextureError
from ..files import write_bytes
from ..material import SRGB_MAPS
from ..tensors import to_numpy


def as_map(value: np.ndarray, name: str = "map") -> np.ndarray:
    """Return ``value`` as a float32 (H, W, C) array with C in (1, 3); (H, W) becomes (H, W, 1).

    Also accepts torch tensors on any device.
    """
    a = to_numpy(value)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 3) or a.shape[0] == 0 or a.shape[1] == 0:
        raise MitextureError(f"texture map '{name}' must be (H, W, 1|3), got shape {a.shape}")
    return a


def png_bytes(value: np.ndarray, srgb: bool) -> bytes:
    """8-bit PNG bytes of an (H, W, 1|3) linear map (grayscale for one channel), sRGB-encoded
    when ``srgb``: values are clipped to [0, 1] and NaN is stored as 0, +inf as 1."""
    a = np.nan_to_num(as_map(value), nan=0.0, posinf=1.0, neginf=0.0)
    return encode_png(a, srgb=srgb, bits=8)


def read_map(path: str | os.PathLike) -> np.ndarray:
    """Read one map file (EXR linear; 8/16-bit PNG sRGB-decoded when its name is in
    :data:`~mitexture.material.SRGB_MAPS`) as linear float32 (H, W, 1|3): alpha is dropped, grey stays one channel."""
    path = Path(path)
    a = load_pixels(path, srgb=path.stem in SRGB_MAPS)
    return as_map(a[:, :, : 1 if a.shape[2] <= 2 else 3], path.stem)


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
        written[f"{name}.exr"] = save_exr(folder / f"{name}.exr", a)
        png = png_bytes(a, srgb=name in SRGB_MAPS)
        written[f"{name}.png"] = write_bytes(folder / f"{name}.png", png)
    return written


def read_textures(folder: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the maps of ``folder`` back as linear float32 (H, W, C), preferring the EXR of each
    name over its PNG. Raises MitextureError when the folder holds no map."""
    folder = Path(folder)
    maps: dict[str, np.ndarray] = {}
    for p in sorted(folder.glob("*.exr")):
        if not p.name.startswith("."):
            maps[p.stem] = read_map(p)
    for p in sorted(folder.glob("*.png")):
        if not p.name.startswith(".") and p.stem not in maps:
            maps[p.stem] = read_map(p)
    if not maps:
        raise MitextureError(f"no texture maps (*.exr, *.png) in {folder}")
    return maps
