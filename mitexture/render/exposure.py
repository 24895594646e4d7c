"""Exposure: a render's brightness set as an auto-exposing camera sets a photo's.

Photos are auto-exposed, so they fix an object's albedo only up to a brightness scale, and an
envmap's absolute brightness is an accident of its file (of the shared ones, mean luminance
0.37 to 2.2). ``transfer`` therefore multiplies every linear render that its denoisers and its
colour anchor see by one exposure k, fixed at the start of the run (:func:`auto_exposure`):
the k at which a flat texture of the photos' mean colour renders, at the 4 standard views,
with the photos' median foreground luminance. Renders are linear in the envmap's radiance,
so an envmap scaled by s gives k / s and the same exposed images: the texture no longer
depends on the file's brightness. The envmap itself keeps its brightness for relighting and
the exports; k is a setting of the camera, not of the light or the material.
"""

from __future__ import annotations

import numpy as np

from ..assets.images import REC709_LUMINANCE, srgb_to_linear
from ..errors import MitextureError

LUMINANCE = np.asarray(REC709_LUMINANCE, np.float64)
"""Rec. 709 luminance weights of linear R, G, B."""

EXPOSURE_SPP = 64
"""Samples per pixel of the renders :func:`auto_exposure` measures (the median over some
10^4 object pixels then moves by well under 1 % between seeds)."""

EXPOSURE_RES = 256
"""Largest render width :func:`auto_exposure` measures at (a median needs no more)."""


def photo_luminance(photos, *, threshold: float = 0.5) -> float:
    """Median linear luminance of the photos' foreground pixels (``mask > threshold``, every
    photo's pixels pooled); ``photos``: a :class:`~mitexture.assets.photos.Photos` (sRGB)."""
    lum = [
        srgb_to_linear(img[m > threshold]).astype(np.float64) @ LUMINANCE
        for img, m in zip(photos.images, photos.masks, strict=True)
    ]
    values = np.concatenate(lum) if lum else np.zeros(0)
    if values.size == 0:
        raise MitextureError("the photos have no foreground pixels to expose the renders to")
    return float(np.median(values))


def object_luminance(renders, *, threshold: float = 0.5) -> np.ndarray:
    """Linear luminance of every object pixel (coverage > ``threshold``, un-premultiplied) of
    ``renders``: (H, W, 4) premultiplied RGBA arrays; one flat float64 array."""
    out = []
    for img in renders:
        a = np.asarray(img[..., 3], np.float64)
        fg = a > threshold
        rgb = np.asarray(img[..., :3], np.float64)[fg] / a[fg][:, None]
        out.append(rgb @ LUMINANCE)
    return np.concatenate(out) if out else np.zeros(0)


def exposure_for(renders, target: float) -> float:
    """The multiplier k at which the median object luminance of ``renders`` (linear RGBA)
    is ``target``; a one-line error when they show no lit object."""
    lum = object_luminance(renders)
    if lum.size == 0:
        raise MitextureError("the exposure renders show no object: nothing to expose")
    med = float(np.median(lum))
    if not np.isfinite(med) or med <= 0:
        raise MitextureError(
            "the object renders black under this envmap (median luminance "
            f"{med:.3g}): no exposure can show it; check the envmap and envmap.scale"
        )
    return float(target) / med


def auto_exposure(renderer, maps: dict, cameras, target: float, *, spp=EXPOSURE_SPP, seed=0):
    """:func:`exposure_for` the renders of ``maps`` (numpy or torch, as
    :meth:`~mitexture.render.bridge.Renderer.render` takes them) from ``cameras`` (an
    iterable of :class:`~mitexture.render.camera.Camera`) under ``renderer``'s envmap."""
    renders = [
        renderer.render_image(maps, cam, spp=spp, seed=seed + i) for i, cam in enumerate(cameras)
    ]
    return exposure_for(renders, target)


def expose(rgba, k: float):
    """``rgba`` (..., 4) premultiplied linear, torch or numpy, with RGB times ``k`` and the
    coverage as it is (differentiable in torch; the value itself when k is 1)."""
    if k == 1.0:
        return rgba
    if isinstance(rgba, np.ndarray):
        return np.concatenate([rgba[..., :3] * np.float32(k), rgba[..., 3:]], -1)
    import torch

    return torch.cat([rgba[..., :3] * float(k), rgba[..., 3:]], -1)
