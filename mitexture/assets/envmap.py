"""Environment maps: equirectangular, linear RGB, Mitsuba's default mapping.

Convention (docs/conventions.md): row 0 of the (H, W, 3) array is the +Y (up) pole, the image centre
looks along +Z. Nothing here rotates maps; callers hand the array to Mitsuba as-is.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mitexture.assets.images import REC709_LUMINANCE, load_exr, load_hdr, save_exr
from mitexture.errors import MitextureError

__all__ = ["envmap_mean_luminance", "load_envmap", "normalize_envmap", "save_envmap_exr"]

PathLike = str | os.PathLike

# Rec. 709 / sRGB primaries, the colour space of every map we read.
_LUMINANCE = np.array(REC709_LUMINANCE)


def _validate(env: np.ndarray, path: PathLike | str) -> np.ndarray:
    """Check an envmap array; returns it as contiguous (H, W, 3) float32."""
    if env.ndim != 3 or env.shape[2] not in (3, 4):
        shape = env.shape[2] if env.ndim == 3 else 1
        raise MitextureError(f"envmap must have 3 colour channels, got {shape}: {path}")
    env = env[..., :3]  # alpha in an RGBA EXR has no meaning for lighting
    if env.shape[0] < 2 or env.shape[1] < 2:
        raise MitextureError(f"envmap too small ({env.shape[1]}x{env.shape[0]}): {path}")
    finite = np.isfinite(env)
    if not finite.all():
        raise MitextureError(f"envmap has {int((~finite).sum())} NaN/inf values: {path}")
    if (env < 0).any():
        raise MitextureError(
            f"envmap has {int((env < 0).sum())} negative values (min {env.min():.3g}): {path}"
        )
    return np.ascontiguousarray(env, dtype=np.float32)


def load_envmap(path: PathLike) -> np.ndarray:
    """Load an equirectangular envmap (.hdr Radiance RGBE or .exr) as (H, W, 3) float32 linear.

    RGBA EXRs lose their alpha. Raises MitextureError for a missing or unreadable file, an
    unsupported extension, a channel count other than 3/4, or NaN/inf/negative values.
    """
    path = Path(path)
    if not path.exists():
        raise MitextureError(f"envmap file not found: {path}")
    ext = path.suffix.lower()
    if ext in (".hdr", ".pic", ".rgbe"):
        env = load_hdr(path)
    elif ext == ".exr":
        env = load_exr(path)
    else:
        raise MitextureError(
            f"unsupported envmap format {path.suffix!r} (use .hdr or .exr): {path}"
        )
    return _validate(env, path)


def save_envmap_exr(path: PathLike, array: np.ndarray) -> None:
    """Write an (H, W, 3) linear envmap as float32 EXR (atomically); same checks as loading."""
    env = _validate(np.asarray(array, dtype=np.float32), path)
    save_exr(path, env)


def _solid_angle_weights(height: int) -> np.ndarray:
    """(H,) per-row weights proportional to the solid angle of an equirect pixel."""
    # Row i spans latitudes around theta_i = pi * (i + 0.5) / H from the +Y pole; its pixels
    # cover an area proportional to sin(theta) = cos(latitude).
    theta = np.pi * (np.arange(height) + 0.5) / height
    return np.sin(theta)


def envmap_mean_luminance(env: np.ndarray) -> float:
    """Mean luminance over the sphere (solid-angle weighted) of an equirect (H, W, 3) map."""
    env = np.asarray(env, dtype=np.float64)
    lum = env[..., :3] @ _LUMINANCE  # (H, W)
    w = _solid_angle_weights(env.shape[0])
    return float((lum.mean(axis=1) * w).sum() / w.sum())


def normalize_envmap(env: np.ndarray) -> np.ndarray:
    """Scale an equirect envmap so its mean luminance over the sphere is 1.0 (float32).

    Comparable lighting across maps: a white diffuse surface lit by any normalised map has
    the same average brightness. Raises MitextureError for an all-black map.
    """
    mean = envmap_mean_luminance(env)
    if not mean > 0:
        raise MitextureError("cannot normalise an envmap whose mean luminance is zero")
    return (np.asarray(env, dtype=np.float32) * np.float32(1.0 / mean)).astype(np.float32)


def studio_envmap(width: int = 128) -> np.ndarray:
    """A neutral, soft studio light: white from everywhere, brighter from above.

    The default lighting of ``transfer`` when no envmap is given: colourless, so the texture
    takes on the photos' colours instead of compensating a tinted light; directional enough
    to shade the shape. Mean luminance 1.
    """
    h = width // 2
    theta = (np.arange(h) + 0.5) / h * np.pi  # 0 at the top row (+Y)
    up = np.cos(theta)
    lum = 1.0 + 0.6 * up  # 1.6 overhead, 0.4 from below
    env = np.repeat(np.repeat(lum[:, None, None], width, 1), 3, 2).astype(np.float32)
    return normalize_envmap(env)
