"""The hash-grid BRDF field: encoding, sparse forward/backward, baking, gradients, fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_gradients import SEED, SPP, aligned_weights, blob_envmap, loss_value, render

from mitexture.render.bridge import Renderer
from mitexture.render.camera import orbit_camera
from mitexture.texture.bake import bake_texels
from mitexture.texture.dilate import chart_mask
from mitexture.texture.hashgrid import (
    HashGridLayout,
    HashGridTexture,
    field_smoothness,
    normalize_points,
)

T = 16


def test_layout_levels_dense_then_hashed():
    lay = HashGridLayout(levels=16, features=2, log2_table=19, base_res=16, per_level_scale=1.447)
    assert lay.grid_res[0] == 17  # s_0 = 15: points up to 15.5, corners up to 16
    assert lay.dense[:5] == [True] * 5 and not any(lay.dense[5:])
    # the finest level resolves about base * scale^15 ~ 4100 cells per bbox side
    assert 4000 < lay.scales[-1] < 4200
    sizes = np.diff(lay.offsets)
    assert sizes[0] == 17**3 and all(sizes[5:] == 2**19)


def test_corner_weights_are_trilinear_and_rows_in_their_level():
    lay = HashGridLayout(levels=6, log2_table=10, base_res=4, per_level_scale=2.0)
    x = np.random.default_rng(0).random((500, 3))
    rows, w = (t.numpy() for t in lay.corners(x))
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    for lvl in range(lay.levels):
        r = rows[:, lvl]
        assert (r >= lay.offsets[lvl]).all() and (r < lay.offsets[lvl + 1]).all()
    # dense level 0 (s = 3): the weighted corner positions reproduce the point
    r0 = lay.grid_res[0]
    idx = rows[:, 0] - lay.offsets[0]
    corner = np.stack([idx % r0, (idx // r0) % r0, idx // (r0 * r0)], -1).astype(np.float64)
    pos = (w[:, 0, :, None] * corner).sum(1)
    np.testing.assert_allclose(pos, x * lay.scales[0] + 0.5, atol=1e-5)


def test_normalize_points_is_isotropic_and_inside_unit_cube():
    p = np.array([[0.0, 0.0, 0.0], [4.0, 1.0, 2.0]])
    x = normalize_points(p, p.min(0), p.max(0))
    assert (x > 0).all() and (x < 1).all()
    d = x[1] - x[0]
    np.testing.assert_allclose(d / d[0], [1.0, 0.25, 0.5])  # aspect kept


@pytest.fixture(scope="module")
def field(sphere):
    tex = HashGridTexture(sphere, res=T, levels=6, log2_table=12, base_res=4, hidden=16)
    with torch.no_grad():  # a non-trivial field: random table of a realistic magnitude
        tex.table.copy_(torch.randn_like(tex.table) * 0.5)
    return tex


def test_sparse_path_matches_direct_gather(field, sphere):
    """The precomputed CSR forward and its hand-made transpose (backward) agree with a plain
    gather of the table at the same points, values and table gradients alike."""
    readable = chart_mask(sphere, T).ravel()
    pts = bake_texels(sphere, T).position.reshape(-1, 3)[readable]
    w = torch.randn(int(readable.sum()), 5)

    field.zero_grad()
    packed = field.packed().reshape(5, -1)[:, torch.from_numpy(np.flatnonzero(readable))].t()
    (packed * w).sum().backward()
    g_sparse = field.table.grad.clone()

    field.zero_grad()
    direct = field.field(pts)
    (direct * w).sum().backward()
    g_direct = field.table.grad.clone()

    torch.testing.assert_close(packed, direct, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g_sparse, g_direct, rtol=1e-4, atol=1e-6)
    assert g_direct.abs().sum() > 0


def test_outputs_in_range_and_start_at_init(sphere):
    tex = HashGridTexture(
        sphere, res=T, levels=4, log2_table=10, init_albedo=0.3, init_roughness=0.7
    )
    maps = tex.maps_numpy()
    np.testing.assert_allclose(maps["albedo"], 0.3, atol=1e-3)
    np.testing.assert_allclose(maps["roughness"], 0.7, atol=1e-3)
    with torch.no_grad():
        tex.table.copy_(torch.randn_like(tex.table) * 50)
    m = tex.maps_numpy()
    assert m["albedo"].min() >= 0 and m["albedo"].max() <= 1
    assert m["roughness"].min() >= 0.05 and m["roughness"].max() <= 1
    assert m["metallic"].min() >= 0 and m["metallic"].max() <= 1


def test_bake_at_training_res_matches_renders_and_other_res_is_the_same_field(field, sphere):
    readable = chart_mask(sphere, T)
    seen = field.maps_numpy()
    baked = field.bake()
    for k in seen:
        np.testing.assert_allclose(baked[k][readable], seen[k][readable], atol=1e-5)
    # at 2x the resolution the bake queries the same continuous field: values at a texel of
    # the fine map equal the field at that texel's own point
    fine = field.bake(2 * T)
    tb = bake_texels(sphere, 2 * T)
    with torch.no_grad():
        direct = field.field(tb.position.reshape(-1, 3)).numpy().reshape(2 * T, 2 * T, 5)
    np.testing.assert_allclose(fine["albedo"], direct[..., :3], atol=1e-6)
    assert fine["albedo"].shape == (2 * T, 2 * T, 3)


def test_field_gradient_matches_finite_difference(sphere):
    """Loss = sum(render * W) through the renderer, as a function of the hash table and the
    MLP's first layer together (one random direction over both)."""
    r = Renderer(sphere, blob_envmap(), texture_res=T)
    cam = orbit_camera(20.0, 20.0, 3.0, width=32)
    tex = HashGridTexture(sphere, res=T, levels=6, log2_table=12, base_res=4, hidden=16)
    rng = np.random.default_rng(4)
    with torch.no_grad():
        tex.table.copy_(torch.from_numpy(rng.normal(0, 0.3, tuple(tex.table.shape))).float())
    params = [tex.table, tex.mlp[0].weight]
    dirs = [torch.from_numpy(rng.random(tuple(p.shape))).float() for p in params]

    def maps_at(step: float) -> dict[str, np.ndarray]:
        with torch.no_grad():
            for p, d in zip(params, dirs, strict=True):
                p.add_(step * d)
            out = tex.maps_numpy()
            for p, d in zip(params, dirs, strict=True):
                p.sub_(step * d)
        return out

    w = aligned_weights(
        render(r, cam, maps_at(0.3), 512, 99), render(r, cam, maps_at(-0.3), 512, 99), 1
    )
    tex.zero_grad()
    (r.render(tex.maps(), cam, spp=SPP, seed=SEED) * w).sum().backward()
    ad = float(sum((p.grad * d).sum() for p, d in zip(params, dirs, strict=True)))
    h = 0.02
    fd = (loss_value(r, cam, maps_at(h), w) - loss_value(r, cam, maps_at(-h), w)) / (2 * h)
    rel = abs(ad - fd) / abs(fd)
    print(f"hash field: autodiff {ad:.4f} finite difference {fd:.4f} rel. error {rel:.4f}")
    assert abs(fd) > 10.0
    assert rel < 0.08


def test_field_smoothness_counts_only_chart_neighbours():
    a = np.zeros((4, 4, 3))
    a[:, 2:] = 1.0  # one vertical edge
    cov = np.ones((4, 4), bool)
    # 12 vertical-neighbour pairs (all 0), 12 horizontal pairs of which 4 cross the edge
    assert field_smoothness(a, cov) == pytest.approx(4 / 24)
    cov[:, 2:] = False  # the edge now lies on a chart border: it does not count
    assert field_smoothness(a, cov) == 0.0


@pytest.mark.parametrize("level_major", [False, True])
@pytest.mark.parametrize("hidden_layers", [0, 1, 2])
def test_chunked_mlp_matches_autograd_reference(monkeypatch, hidden_layers, level_major):
    """The chunked MLP (recomputing activations in backward) against torch's own autograd of
    the same layers, in float64 and with chunks smaller than the input (5 of them); also fed
    the level-major (L, N, F) layout of the sparse encoding."""
    import mitexture.texture.hashgrid as hg

    monkeypatch.setattr(hg, "_MLP_ROWS", 7)
    gen = torch.Generator().manual_seed(hidden_layers)
    dims = [6] + [5] * hidden_layers + [5]
    params = []
    for i in range(len(dims) - 1):
        params += [
            torch.randn(dims[i + 1], dims[i], generator=gen, dtype=torch.float64),
            torch.randn(dims[i + 1], generator=gen, dtype=torch.float64),
        ]
    params = [p.requires_grad_() for p in params]
    x = torch.randn(33, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    if level_major:  # 3 levels x 2 features: x[n, 2 l + f] = x3[l, n, f]
        x3 = x.detach().view(33, 3, 2).permute(1, 0, 2).contiguous().requires_grad_()
        x = x3.permute(1, 0, 2).reshape(33, 6)
    fed = x3 if level_major else x
    lo = torch.tensor([0.0, 0.0, 0.0, 0.05, 0.0], dtype=torch.float64)
    hi = torch.ones(5, dtype=torch.float64)

    def reference(x, *params):
        a = x
        for i in range(0, len(params), 2):
            a = a @ params[i].t() + params[i + 1]
            if i < len(params) - 2:
                a = torch.relu(a)
        return lo + (hi - lo) * torch.sigmoid(a)

    torch.testing.assert_close(hg._ChunkedMLP.apply(fed, lo, hi, *params), reference(x, *params))
    w = torch.randn(33, 5, generator=gen, dtype=torch.float64)
    got = torch.autograd.grad(
        (hg._ChunkedMLP.apply(fed, lo, hi, *params) * w).sum(), [fed, *params]
    )
    want = torch.autograd.grad((reference(x, *params) * w).sum(), [fed, *params])
    for g, r in zip(got, want, strict=True):
        torch.testing.assert_close(g, r)
