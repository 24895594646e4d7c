"""Texel baking: the surface point (position, normal) behind every texel of a UV map.

A neural texture field f(x) is turned into bitmaps by querying it at the 3D point of each
texel; this module computes those points by rasterising the mesh's uv triangles.

Conventions (see ``mitexture.assets``): uv (0, 0) is the top-left texel, so texel (i, j) --
row i, column j of an (H, W) map -- has its centre at uv = ((j + 0.5) / W, (i + 0.5) / H).

Chart borders: a texel belongs to a chart when its *centre* lies inside (or on the edge of) a
uv triangle; a small tolerance makes texel centres exactly on a shared edge land in one of the
two triangles rather than in neither, so charts have no cracks. Border texels whose centre lies
just outside the chart are uncovered and receive the position/normal of the nearest covered
texel, so every texel holds a valid surface point (and a field queried there gives values that
blend smoothly into the chart when bilinear filtering reaches over the border). Where uv charts
overlap (mirrored or stacked uvs) the triangle rasterised last wins. uvs outside [0, 1] are not
wrapped: the parts of triangles outside the texture are clipped away.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..assets import MeshData
from ..errors import MitextureError

# Candidate texels tested per rasterisation chunk: bounds peak memory whatever the triangle
# sizes, and keeps temporaries small enough to be recycled by the allocator (large fresh
# allocations page-fault on every chunk; measured ~2x slower at 4M).
_CHUNK_TEXELS = 500_000
# Tolerance on the (area-normalised, i.e. barycentric) edge functions: a texel centre exactly
# on an edge counts as inside, so neighbouring triangles leave no gaps between them.
_EDGE_EPS = 1e-7


@dataclass
class TexelBake:
    """Per-texel surface samples of a mesh, all arrays (H, W, ...) with row 0 = top."""

    position: np.ndarray
    """(H, W, 3) float32 surface point in the mesh's own coordinates (every texel valid)."""
    normal: np.ndarray
    """(H, W, 3) float32 unit interpolated vertex normal (every texel valid)."""
    coverage: np.ndarray
    """(H, W) bool, True where the texel centre lies inside some uv triangle."""
    face: np.ndarray
    """(H, W) int32 index of the covering face, -1 for uncovered texels."""
    barycentric: np.ndarray
    """(H, W, 3) float32 barycentric weights in ``face`` (0 for uncovered texels)."""

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the baked maps."""
        return self.coverage.shape  # type: ignore[return-value]


def resolution_hw(res: int | tuple[int, int]) -> tuple[int, int]:
    """Normalise a resolution argument to (H, W): an int means a square map."""
    if isinstance(res, (int, np.integer)):
        h = w = int(res)
    else:
        h, w = (int(r) for r in res)
    if h <= 0 or w <= 0:
        raise MitextureError(f"texture resolution must be positive, got {res!r}")
    return h, w


def _raster_chunks(
    uv: np.ndarray, faces: np.ndarray, h: int, w: int, margin: float = 0.0
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield (face, row, col, barycentric) for texels inside each uv triangle, chunk by chunk.

    Works in pixel coordinates where texel (i, j) has its centre at (x, y) = (j, i):
    x = u * W - 0.5, y = v * H - 0.5. Every triangle enumerates the texels of its bounding box
    (vectorised over all triangles of a chunk with np.repeat) and keeps those passing the three
    edge tests. ``margin`` > 0 makes the test conservative: a texel is kept when the closed
    square of half-size ``margin`` around its centre touches the triangle (separating-axis
    test: bbox overlap plus each edge function offset by margin * (|a| + |b|)). Barycentrics
    are only meaningful for margin 0 (they are returned unclamped).
    """
    p = np.empty((len(uv), 2), np.float64)
    p[:, 0] = uv[:, 0].astype(np.float64) * w - 0.5
    p[:, 1] = uv[:, 1].astype(np.float64) * h - 0.5
    tri = p[faces]  # (F, 3, 2)
    finite = np.isfinite(tri).all((1, 2))
    tri = np.where(finite[:, None, None], tri, -10.0)  # NaN uvs: parked outside, dropped below
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = finite & (np.abs(area2) > 1e-12)  # degenerate uv triangles cover nothing
    lo = np.ceil(tri.min(1) - margin).astype(np.int64)
    hi = np.floor(tri.max(1) + margin).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi[:, 0] = np.minimum(hi[:, 0], w - 1)
    hi[:, 1] = np.minimum(hi[:, 1], h - 1)
    bw = hi[:, 0] - lo[:, 0] + 1
    bh = hi[:, 1] - lo[:, 1] + 1
    keep &= (bw > 0) & (bh > 0)
    fidx = np.nonzero(keep)[0]
    if len(fidx) == 0:
        return
    counts = (bw * bh)[fidx]
    # Split the face list so that each chunk enumerates at most ~_CHUNK_TEXELS candidates
    # (a single huge triangle still forms its own chunk).
    csum = np.cumsum(counts)
    bounds = [0]
    while bounds[-1] < len(fidx):
        start_total = csum[bounds[-1] - 1] if bounds[-1] > 0 else 0
        nxt = int(np.searchsorted(csum, start_total + _CHUNK_TEXELS, side="right"))
        bounds.append(max(nxt, bounds[-1] + 1))
    # Edge functions e_k(x, y) = A_k x + B_k y + C_k for edges (b,c), (c,a), (a,b), oriented so
    # they are >= 0 inside whatever the triangle's winding in uv, and normalised by 2*area so
    # that for margin 0 they *are* the barycentric weights of a, b, c.
    inv = 1.0 / np.where(keep, area2, 1.0)
    # coef[f] = (A_0, A_1, A_2, B_0, B_1, B_2, E_0, E_1, E_2): E_k is edge k evaluated at the
    # face's bbox corner, so per-texel work uses small local offsets (one gather per chunk).
    coef = np.empty((len(faces), 9), np.float64)
    x0 = lo[:, 0].astype(np.float64)
    y0 = lo[:, 1].astype(np.float64)
    for k, (s, t) in enumerate(((b, c), (c, a), (a, b))):
        A = (s[:, 1] - t[:, 1]) * inv
        B = (t[:, 0] - s[:, 0]) * inv
        C = (s[:, 0] * t[:, 1] - t[:, 0] * s[:, 1]) * inv
        coef[:, k] = A
        coef[:, 3 + k] = B
        coef[:, 6 + k] = A * x0 + B * y0 + C
    # Dividing by the signed area makes the inside test e >= 0 whatever the winding in uv;
    # the conservative margin is rescaled by the same factor through |A| + |B|.
    slack = _EDGE_EPS + margin * (np.abs(coef[:, 0:3]) + np.abs(coef[:, 3:6]))
    for c0, c1 in zip(bounds[:-1], bounds[1:], strict=True):
        f = fidx[c0:c1]
        n = counts[c0:c1]
        owner = np.repeat(np.arange(len(f), dtype=np.int32), n)
        local = np.arange(int(n.sum()), dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)
        bwo = bw[f][owner]
        dx = local % bwo
        dy = local // bwo
        cf = coef[f][owner]
        bary = cf[:, 6:9] + cf[:, 0:3] * dx[:, None] + cf[:, 3:6] * dy[:, None]
        inside = (bary >= -slack[f][owner]).all(1)
        fo = f[owner[inside]]
        row = lo[fo, 1] + dy[inside]
        col = lo[fo, 0] + dx[inside]
        yield fo, row, col, bary[inside]


def _rasterize(
    mesh: MeshData, h: int, w: int, attributes: tuple[np.ndarray, ...] = ()
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Scatter face ids, barycentrics and interpolated per-vertex ``attributes`` into flat maps.

    Interpolation happens chunk by chunk right after rasterisation, so no (H*W, 3, 3) temporary
    and no boolean-mask pass over the full maps is ever needed (those dominated the run time).
    """
    faces = np.asarray(mesh.faces, np.int64)
    face = np.full(h * w, -1, np.int32)
    bary = np.zeros((h * w, 3), np.float32)
    out = [np.zeros((h * w, a.shape[1]), np.float32) for a in attributes]
    attrs = [np.asarray(a, np.float32) for a in attributes]
    for f, r, c, bw in _raster_chunks(np.asarray(mesh.uv), faces, h, w):
        flat = r * w + c
        # The tolerance lets weights dip to about -1e-7; clip and renormalise so they stay convex.
        bw = np.clip(bw, 0.0, None).astype(np.float32)
        bw /= np.maximum(bw.sum(1, keepdims=True), np.float32(1e-30))
        face[flat] = f
        bary[flat] = bw
        tri = faces[f]
        for a, o in zip(attrs, out, strict=True):
            o[flat] = (
                bw[:, 0:1] * a[tri[:, 0]] + bw[:, 1:2] * a[tri[:, 1]] + bw[:, 2:3] * a[tri[:, 2]]
            )
    return face, bary, out


def rasterize_uv(
    mesh: MeshData, res: int | tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (coverage (H,W) bool, face (H,W) int32, barycentric (H,W,3) float32) of uv triangles.

    A texel is covered when its centre lies inside a uv triangle (see the module docstring for
    borders and overlaps).
    """
    h, w = resolution_hw(res)
    face, bary, _ = _rasterize(mesh, h, w)
    face = face.reshape(h, w)
    return face >= 0, face, bary.reshape(h, w, 3)


def nearest_covered_index(coverage: np.ndarray) -> np.ndarray:
    """(H, W) flat index (row * W + col) of the nearest covered texel; covered texels map to
    themselves. Euclidean distance in texels, no wrap-around at the map's borders."""
    from scipy.ndimage import distance_transform_edt

    h, w = coverage.shape
    if coverage.all():
        return np.arange(h * w, dtype=np.int64).reshape(h, w)
    # The feature transform returns, for every element, the indices of the nearest zero of its
    # input: with ~coverage as input that is the nearest covered texel.
    idx = distance_transform_edt(~coverage, return_distances=False, return_indices=True)
    return idx[0].astype(np.int64) * w + idx[1]


def bake_texels(mesh: MeshData, res: int | tuple[int, int]) -> TexelBake:
    """Bake the 3D position and unit normal behind every texel of an (H, W) map of ``mesh``.

    Covered texels get the barycentric interpolation of their triangle's vertices and vertex
    normals; uncovered texels copy the nearest covered texel (Euclidean distance in texels), so
    all texels hold a valid surface point. Raises MitextureError if no texel is covered.
    """
    h, w = resolution_hw(res)
    face, bary, (position, normal) = _rasterize(
        mesh, h, w, (np.asarray(mesh.vertices), np.asarray(mesh.normals))
    )
    covered = face >= 0
    if not covered.any():
        raise MitextureError(
            f"no texel of the {w}x{h} map lies inside a uv triangle "
            "(uvs missing, degenerate or outside [0, 1])"
        )
    length = np.linalg.norm(normal, axis=1)
    # Interpolated normals can cancel (opposite vertex normals); use the geometric face normal
    # there so every texel still gets a unit normal.
    bad = covered & (length < 1e-6)
    if bad.any():
        v = np.asarray(mesh.vertices, np.float64)
        t = v[np.asarray(mesh.faces, np.int64)[face[bad]]]
        fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        fl = np.linalg.norm(fn, axis=1, keepdims=True)
        normal[bad] = np.where(fl > 0, fn / np.where(fl > 0, fl, 1.0), [0.0, 0.0, 1.0])
        length[bad] = 1.0
    normal /= np.where(length > 0, length, 1.0)[:, None]
    coverage = covered.reshape(h, w)
    nearest = nearest_covered_index(coverage).ravel()
    return TexelBake(
        position=position[nearest].reshape(h, w, 3),
        normal=normal[nearest].reshape(h, w, 3),
        coverage=coverage,
        face=face.reshape(h, w),
        barycentric=bary.reshape(h, w, 3),
    )
