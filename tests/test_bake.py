"""Texel baking (mitexture.texture.bake) and seam dilation (mitexture.texture.dilate)."""

from __future__ import annotations

import numpy as np
import pytest

from mitexture import scenes
from mitexture.assets import MeshData
from mitexture.errors import MitextureError
from mitexture.texture.bake import bake_texels, rasterize_uv
from mitexture.texture.dilate import chart_mask, dilate, texel_coverage_from_uv

SPOT = scenes.mesh("spot")


def quad(uv_max_v: float = 1.0) -> MeshData:
    """Unit quad in the z=0 plane; uv (0, 0) (top-left texel) sits at world (0, 1, 0)."""
    v = np.array([[0, 1, 0], [1, 1, 0], [1, 0, 0], [0, 0, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, uv_max_v], [0, uv_max_v]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    n = np.tile(np.float32([0, 0, 1]), (4, 1))
    return MeshData(v, f, uv, n)


def uv_sphere(n_lat: int = 12, n_lon: int = 24) -> MeshData:
    """Sphere with an equirect-like uv layout (non-affine uv -> 3D map, seam split)."""
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.cos(T), np.sin(T) * np.sin(P)], -1).reshape(-1, 3)
    # Shrink the uv layout into [0.1, 0.9] so the map has uncovered borders.
    uv = np.stack([0.1 + 0.8 * P / (2 * np.pi), 0.1 + 0.8 * T / np.pi], -1).reshape(-1, 2)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return MeshData(
        v.astype(np.float32), f.astype(np.int32), uv.astype(np.float32), v.astype(np.float32)
    )


def load_spot() -> MeshData:
    import trimesh

    m = trimesh.load(SPOT, process=False)
    uv = np.asarray(m.visual.uv, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # OBJ (bottom-left) -> MeshData (top-left)
    n = np.asarray(m.vertex_normals, np.float32)
    return MeshData(
        np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32), uv, n, source=str(SPOT)
    )


def texel_centre_uv(i: np.ndarray, j: np.ndarray, h: int, w: int) -> np.ndarray:
    return np.stack([(j + 0.5) / w, (i + 0.5) / h], -1)


def barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of 2D points p (N, 2) in triangles tri (N, 3, 2), by solving."""
    m = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]], -1)  # (N, 2, 2)
    l12 = np.linalg.solve(m, (p - tri[:, 0])[..., None])[..., 0]
    return np.concatenate([1 - l12.sum(1, keepdims=True), l12], 1)


@pytest.mark.parametrize("make", [uv_sphere, load_spot], ids=["sphere", "spot"])
def test_position_matches_random_surface_points(make):
    """Independent check: random points on random faces -> their texel -> baked 3D point."""
    mesh = make()
    h, w = 384, 512  # non-square catches swapped H/W
    bake = bake_texels(mesh, (h, w))
    rng = np.random.default_rng(0)
    f = rng.integers(0, len(mesh.faces), 4000)
    lam = rng.dirichlet((4, 4, 4), len(f))
    uv_tri = mesh.uv[mesh.faces[f]].astype(np.float64)
    p = (lam[:, :, None] * uv_tri).sum(1)
    i = np.floor(p[:, 1] * h).astype(int)
    j = np.floor(p[:, 0] * w).astype(int)
    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    # Texel centre in the same face (by an independent solve), well inside it.
    e1, e2 = uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    ok &= area * h * w > 1e-3
    c = texel_centre_uv(i, j, h, w)
    lc = np.full_like(lam, -1.0)
    lc[ok] = barycentric(c[ok], uv_tri[ok])
    ok &= (lc > 1e-4).all(1)
    assert ok.sum() > 500
    expected = (lc[ok][:, :, None] * mesh.vertices[mesh.faces[f[ok]]]).sum(1)
    got = bake.position[i[ok], j[ok]]
    scale = mesh.radius
    np.testing.assert_allclose(got, expected, atol=1e-5 * scale)
    assert bake.coverage[i[ok], j[ok]].all()
    # Where uv charts do not overlap the covering face is the sampled face.
    assert (bake.face[i[ok], j[ok]] == f[ok]).mean() > 0.99


def test_normals_unit_and_interpolated():
    mesh = uv_sphere()
    bake = bake_texels(mesh, 128)
    np.testing.assert_allclose(np.linalg.norm(bake.normal, axis=-1), 1.0, atol=1e-5)
    # The sphere's vertex normals are its positions: interpolated normal ~ radial direction.
    cov = bake.coverage
    radial = bake.position[cov] / np.linalg.norm(bake.position[cov], axis=-1, keepdims=True)
    assert (np.sum(radial * bake.normal[cov], -1) > 0.98).all()


def test_uv_origin_is_top_left_texel():
    """uv (0, 0) is row 0: a quad using only the top half of uv space covers only top rows."""
    mesh = quad(uv_max_v=0.5)
    bake = bake_texels(mesh, 16)
    assert bake.coverage[:8].all() and not bake.coverage[8:].any()
    # Texel (0, 0) lies next to the vertex with uv (0, 0), world (0, 1, 0).
    np.testing.assert_allclose(bake.position[0, 0], [0.5 / 16, 1 - 0.5 / 16 * 2, 0], atol=1e-6)
    # Uncovered bottom rows copy the nearest covered row (row 7), column by column.
    np.testing.assert_array_equal(bake.position[12], bake.position[7])


def test_full_quad_has_no_cracks_and_valid_barycentrics():
    bake = bake_texels(quad(), (33, 47))
    assert bake.coverage.all()
    assert (bake.face >= 0).all()
    np.testing.assert_allclose(bake.barycentric.sum(-1), 1.0, atol=1e-6)
    assert (bake.barycentric >= 0).all()


def test_coverage_matches_uv_area_on_spot():
    mesh = load_spot()
    res = 512
    cov = rasterize_uv(mesh, res)[0]
    t = mesh.uv[mesh.faces].astype(np.float64)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    # Spot's charts do not overlap and barely leave [0, 1]: texel count ~ uv area.
    assert abs(cov.sum() / (res * res) - area) < 0.01 * area


def test_uncovered_texels_take_nearest_covered_texel():
    mesh = uv_sphere(6, 10)
    h = w = 40
    bake = bake_texels(mesh, (h, w))
    cov = bake.coverage
    assert 0 < cov.sum() < h * w
    assert (bake.face[~cov] == -1).all() and (bake.barycentric[~cov] == 0).all()
    ci, cj = np.nonzero(cov)
    ui, uj = np.nonzero(~cov)
    rng = np.random.default_rng(1)
    for k in rng.choice(len(ui), 60, replace=False):
        d2 = (ci - ui[k]) ** 2 + (cj - uj[k]) ** 2
        nearest = d2 == d2.min()
        candidates = bake.position[ci[nearest], cj[nearest]]
        assert (np.abs(candidates - bake.position[ui[k], uj[k]]).max(1) == 0).any()
        assert (
            np.abs(bake.normal[ci[nearest], cj[nearest]] - bake.normal[ui[k], uj[k]]).max(1) == 0
        ).any()


def test_no_coverage_raises():
    mesh = quad()
    mesh.uv = mesh.uv + 5.0  # entirely outside the texture
    with pytest.raises(MitextureError):
        bake_texels(mesh, 8)


def test_dilate_keeps_covered_and_fills_all():
    mesh = uv_sphere(6, 10)
    cov = texel_coverage_from_uv(mesh, 48)
    rng = np.random.default_rng(2)
    m = rng.random((48, 48, 3)).astype(np.float32)
    m[~cov] = np.nan  # unwritten texels
    out = dilate(m, cov)
    assert out.dtype == m.dtype and out.shape == m.shape
    assert np.array_equal(out[cov].view(np.uint32), m[cov].view(np.uint32))  # bit-identical
    assert np.isfinite(out).all()
    # Each filled value is the value of one of the nearest covered texels.
    ci, cj = np.nonzero(cov)
    ui, uj = np.nonzero(~cov)
    for k in rng.choice(len(ui), 40, replace=False):
        d2 = (ci - ui[k]) ** 2 + (cj - uj[k]) ** 2
        cand = m[ci[d2 == d2.min()], cj[d2 == d2.min()]]
        assert (cand == out[ui[k], uj[k]]).all(1).any()
    # 2D maps work too.
    out2 = dilate(m[:, :, 0], cov)
    np.testing.assert_array_equal(out2, out[:, :, 0])


@pytest.mark.parametrize("pixels", [0, 1, 3])
def test_dilate_rings(pixels):
    cov = np.zeros((20, 20), bool)
    cov[8:12, 8:12] = True
    m = np.full((20, 20, 1), np.nan, np.float32)
    m[cov] = 0.5
    out = dilate(m, cov, pixels=pixels)
    ii, jj = np.mgrid[:20, :20]
    cheb = np.maximum(np.maximum(8 - ii, ii - 11), np.maximum(8 - jj, jj - 11)).clip(0)
    filled = np.isfinite(out[:, :, 0])
    np.testing.assert_array_equal(filled, cheb <= pixels)
    assert (out[filled] == 0.5).all()


def test_chart_mask_contains_every_bilinear_tap():
    mesh = load_spot()
    h = w = 256
    mask = chart_mask(mesh, (h, w))
    cov = texel_coverage_from_uv(mesh, (h, w))
    assert (mask | ~cov).all()  # superset of the centre coverage
    assert mask.sum() > cov.sum()
    # Bilinear taps of random in-chart points all land in the mask...
    rng = np.random.default_rng(3)
    f = rng.integers(0, len(mesh.faces), 400_000)
    lam = rng.dirichlet((1, 1, 1), len(f))
    p = (lam[:, :, None] * mesh.uv[mesh.faces[f]]).sum(1)
    x, y = p[:, 0] * w - 0.5, p[:, 1] * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    touched = np.zeros_like(mask)
    for dx in (0, 1):
        for dy in (0, 1):
            r, c = y0 + dy, x0 + dx
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            assert mask[r[ok], c[ok]].all()
            touched[r[ok], c[ok]] = True
    # ...and the mask is not much more than what such lookups touch (it is conservative only
    # on the measure-zero square borders and for faces too small to be hit by the sampling).
    assert mask.sum() < 1.05 * touched.sum()


def test_chart_mask_catches_thin_slivers():
    """A sliver between texel centres covers no centre but bilinear lookups still touch it."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0.1, 0.51], [0.9, 0.51], [0.5, 0.52]], np.float32)  # between rows 4 and 5 of 10
    mesh = MeshData(v, np.array([[0, 1, 2]], np.int32), uv, np.tile(np.float32([0, 0, 1]), (3, 1)))
    assert not texel_coverage_from_uv(mesh, 10).any()
    mask = chart_mask(mesh, 10)
    assert mask[4:6, 1:9].all() and not mask[:4].any() and not mask[6:].any()
