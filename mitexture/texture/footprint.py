"""How many texels one pixel of a view covers: the mip level the views sample.

A pixel measures the average of the texture over its footprint (box filter, jittered
samples), so texel detail finer than the footprint is not observed at all: the photometric
loss only constrains its average. :func:`texel_lod` measures the footprint as a GPU picks a
mip level, from the ratio of texel area to pixel area, here per triangle: every triangle
in front of a camera is projected with the pinhole model, and the median over all views of
its texels-per-pixel ratio, weighted by the pixels it covers, is the views' footprint.
Pure geometry (numpy, no render): occlusion is ignored, which on closed meshes counts the
far side at the ratio of similar distances. :func:`detail_skip_for` turns it into the
pyramid levels to leave out.
"""

from __future__ import annotations

import math

import numpy as np


def triangle_ratios(mesh, camera, res: int) -> tuple[np.ndarray, np.ndarray]:
    """(texels per pixel, pixels covered) of each triangle of ``mesh`` that lies in front of
    ``camera`` with its centroid inside the image; ``res``: the texture's texels per side."""
    v = np.asarray(mesh.vertices, np.float64)
    m = np.asarray(camera.to_world, np.float64)
    p = (v - m[:3, 3]) @ m[:3, :3]  # camera frame: x left, y up, z forward
    f = np.asarray(mesh.faces)
    z = p[:, 2]
    front = (z[f] > 1e-9).all(axis=1)
    focal = camera.width / (2.0 * math.tan(math.radians(camera.fov_x_deg) / 2.0))
    s = focal * p[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None]  # pixels from the centre
    a, b, c = s[f[:, 0]], s[f[:, 1]], s[f[:, 2]]
    px = 0.5 * np.abs(
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    )
    centre = (a + b + c) / 3.0
    inside = (np.abs(centre[:, 0]) <= camera.width / 2) & (
        np.abs(centre[:, 1]) <= camera.height / 2
    )
    t = np.asarray(mesh.uv, np.float64) * float(res)
    ta, tb, tc = t[f[:, 0]], t[f[:, 1]], t[f[:, 2]]
    tex = 0.5 * np.abs(
        (tb[:, 0] - ta[:, 0]) * (tc[:, 1] - ta[:, 1])
        - (tb[:, 1] - ta[:, 1]) * (tc[:, 0] - ta[:, 0])
    )
    ok = front & inside & (px > 0) & (tex > 0)
    return tex[ok] / px[ok], px[ok]


def texel_lod(mesh, cameras, res: int) -> float:
    """log2 of the texels one pixel spans along each axis, the pixel-weighted median over
    the views' triangles (see the module docstring); 0 means one texel per pixel, 2 means
    4 x 4 texels per pixel. NaN when no triangle is in view."""
    ratios, weights = [], []
    for cam in cameras:
        r, w = triangle_ratios(mesh, cam, res)
        ratios.append(r)
        weights.append(w)
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    w = np.concatenate(weights) if weights else np.zeros(0)
    if r.size == 0 or w.sum() <= 0:
        return float("nan")
    order = np.argsort(r)
    cum = np.cumsum(w[order])
    median = r[order][np.searchsorted(cum, 0.5 * cum[-1])]
    return 0.5 * math.log2(float(median))


def detail_skip_for(lod: float) -> int:
    """The pyramid levels finer than the views' footprint: the nearest mip level to ``lod``
    (a pixel then spans 0.7 to 1.4 texels of the finest level kept), 0 when unknown."""
    if not math.isfinite(lod):
        return 0
    return max(0, int(math.floor(lod + 0.5)))
