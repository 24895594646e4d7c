"""Seam dilation of texture maps and the uv masks it needs.

Texels outside every uv chart are never written by the optimiser, yet bilinear filtering at a
chart border and the coarser levels of a mip-map both average them in. ``dilate`` copies the
nearest chart texel into them so those lookups see chart colours instead of black (or NaN, or
whatever the buffer held) -- it is applied to every exported map.
"""

from __future__ import annotations

import numpy as np

from ..assets import MeshData
from .bake import _raster_chunks, nearest_covered_index, rasterize_uv, resolution_hw


def dilate(map: np.ndarray, coverage: np.ndarray, *, pixels: int | None = None) -> np.ndarray:
    """Fill uncovered texels of ``map`` (H, W[, C]) with the value of the nearest covered texel.

    Covered texels are returned bit-identical. With ``pixels`` None every uncovered texel is
    filled; otherwise only the rings up to ``pixels`` texels away (chessboard distance, i.e. the
    texels ``pixels`` rounds of 3x3 dilation would reach -- what bilinear taps and 2^k mip boxes
    touch), and the rest keeps its input values. The value copied is always that of the nearest
    covered texel in Euclidean distance (ties broken by scipy's feature transform). Returns a new
    array of the same dtype; a map with no covered texel is returned unchanged (copied).
    """
    coverage = np.asarray(coverage, bool)
    if map.shape[:2] != coverage.shape:
        raise ValueError(f"map {map.shape} and coverage {coverage.shape} differ in (H, W)")
    out = np.array(map, copy=True)
    if coverage.all() or not coverage.any() or pixels == 0:
        return out
    h, w = coverage.shape
    nearest = nearest_covered_index(coverage)
    fill = ~coverage
    if pixels is not None:
        if pixels < 0:
            raise ValueError(f"pixels must be >= 0 or None, got {pixels}")
        from scipy.ndimage import distance_transform_cdt

        fill &= distance_transform_cdt(~coverage, metric="chessboard") <= pixels
    flat_src = out.reshape(h * w, -1)
    flat_src[fill.ravel()] = flat_src[nearest[fill]]
    return out


def texel_coverage_from_uv(mesh: MeshData, res: int | tuple[int, int]) -> np.ndarray:
    """(H, W) bool: texels whose centre lies inside some uv triangle of ``mesh`` (as baked)."""
    return rasterize_uv(mesh, res)[0]


def chart_mask(mesh: MeshData, res: int | tuple[int, int]) -> np.ndarray:
    """(H, W) bool: every texel that a bilinear lookup at any point inside a uv chart can touch.

    A bilinear lookup at pixel coordinate x = u * W - 0.5 reads texels floor(x) and floor(x)+1,
    i.e. every texel j with |j - x| < 1 (same for rows). So a texel is in the mask when the
    closed square of half-size one texel around its centre touches a uv triangle -- a
    conservative rasterisation, which also catches slivers thinner than a texel that cover no
    texel centre at all. It contains ``texel_coverage_from_uv`` plus a ring of about one texel.
    Texels in this mask are the ones renders actually read: optimise (or dilate from) them, and
    treat the rest as padding. Lookups wrapping around the texture's border are not included.
    """
    h, w = resolution_hw(res)
    mask = np.zeros(h * w, bool)
    faces = np.asarray(mesh.faces, np.int64)
    for _, r, c, _ in _raster_chunks(np.asarray(mesh.uv), faces, h, w, margin=1.0):
        mask[r * w + c] = True
    return mask.reshape(h, w)
