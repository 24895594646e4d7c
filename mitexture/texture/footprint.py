"""How many texels one pixel of a view covers: the mip level the views sample.

A pixel measures the average of the texture over its footprint (box filter, jittered
samples), so texel detail finer than the footprint is not observed at all: the photometric
loss only constrains its average. :func:`texel_lod` measures the footprint from the uv at
the views' pixel centres, as a GPU picks a mip level: ``log2`` of the square root of the texel area one
pixel spans (the absolute determinant of the screen-to-texel Jacobian), the median over
every pixel of every view whose neighbours hit the mesh too (robust to uv seams, where neighbouring pixels jump
across the atlas). :func:`detail_skip_for` turns it into the pyramid levels to leave out.
"""

from __future__ import annotations

import math

import numpy as np


def pixel_texel_areas(uv: np.ndarray, mask: np.ndarray, res: int) -> np.ndarray:
    """Texel area (in texels^2) under each fully covered pixel of one view.

    ``uv``: (H, W, 2) texture coordinates, ``mask``: (H, W) hits. Forward differences
    to the right and down neighbours give the Jacobian; pixels whose neighbours are not
    fully covered (silhouettes) are left out. Returns a flat array.
    """
    t = np.asarray(uv, np.float64) * float(res)
    full = np.asarray(mask, np.float64) > 0.5
    dx = t[:-1, 1:] - t[:-1, :-1]
    dy = t[1:, :-1] - t[:-1, :-1]
    ok = full[:-1, :-1] & full[:-1, 1:] & full[1:, :-1]
    area = np.abs(dx[..., 0] * dy[..., 1] - dx[..., 1] * dy[..., 0])
    return area[ok]


def texel_lod(renderer, cameras, res: int) -> float:
    """log2 of the texels one pixel spans along each axis, median over the views (see the
    module docstring); 0 means one texel per pixel, 2 means 4 x 4 texels per pixel. NaN when
    no view has a fully covered pixel."""
    areas = []
    for cam in cameras:
        uv, hit = renderer.uv_at_pixels(cam)
        areas.append(pixel_texel_areas(uv, hit, res))
    a = np.concatenate(areas) if areas else np.zeros(0)
    a = a[a > 0]
    if a.size == 0:
        return float("nan")
    return 0.5 * math.log2(float(np.median(a)))


def detail_skip_for(lod: float) -> int:
    """The pyramid levels finer than the views' footprint: the nearest mip level to ``lod``
    (a pixel then spans 0.7 to 1.4 texels of the finest level kept), 0 when unknown."""
    if not math.isfinite(lod):
        return 0
    return max(0, int(math.floor(lod + 0.5)))
