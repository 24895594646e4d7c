"""The views' texel footprint (texture.detail_skip: auto) and the pyramid that skips the
levels no pixel resolves."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mitexture.assets.mesh import MeshData
from mitexture.errors import MitextureError
from mitexture.render.bridge import Renderer
from mitexture.render.camera import Camera, look_at
from mitexture.texture.bitmap import BitmapTexture
from mitexture.texture.footprint import detail_skip_for, texel_lod, triangle_ratios


def test_triangle_ratio_is_texel_area_over_pixel_area():
    """A triangle facing the camera at distance d: its pixel area is its world area times
    (focal / d)^2, its texel area its uv area times res^2 (an independent computation)."""
    d, fov, w, res = 4.0, 40.0, 100, 256
    v = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.4, 0.0]])
    uv = np.array([[0.1, 0.1], [0.3, 0.1], [0.1, 0.2]], np.float32)
    tri = MeshData(v, np.array([[0, 1, 2]], np.int32), uv, np.tile(np.float32([0, 0, 1]), (3, 1)))
    cam = Camera(look_at((0, 0, d), (0, 0, 0)), fov, w, w)
    ratio, px = triangle_ratios(tri, cam, res)
    focal = w / (2 * math.tan(math.radians(fov / 2)))
    expect_px = 0.5 * 0.5 * 0.4 * (focal / d) ** 2
    np.testing.assert_allclose(px, [expect_px], rtol=1e-9)
    np.testing.assert_allclose(ratio, [0.5 * 0.2 * 0.1 * res**2 / expect_px], rtol=1e-6)  # f32 uv
    behind = Camera(look_at((0, 0, d), (0, 0, 2 * d)), fov, w, w)
    assert triangle_ratios(tri, behind, res)[0].size == 0


def quad(half: float = 1.0) -> MeshData:
    v = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    return MeshData(v.astype(np.float32), f, uv, np.tile(np.float32([0, 0, 1]), (4, 1)))


@pytest.mark.parametrize("dist,width", [(3.0, 64), (6.0, 48)])
def test_texel_lod_of_a_facing_quad_matches_the_pinhole_geometry(dist, width):
    """A quad 2 units wide with uv over [0, 1], seen square-on from ``dist``: one pixel is
    2 dist tan(fov / 2) / width units wide, one texel 2 / res, so the mip level is
    log2(dist tan(fov / 2) res / width)."""
    res, fov = 1024, 30.0
    cam = Camera(look_at((0, 0, dist), (0, 0, 0)), fov, width, width)
    expected = math.log2(dist * math.tan(math.radians(fov / 2)) * res / width)
    assert texel_lod(quad(), [cam], res) == pytest.approx(expected, abs=1e-6)


def test_texel_lod_without_hits_is_nan_and_skips_nothing():
    away = Camera(look_at((0, 0, 3), (0, 0, 6)), 30.0, 16, 16)
    lod = texel_lod(quad(), [away], 1024)
    assert math.isnan(lod) and detail_skip_for(lod) == 0


@pytest.mark.parametrize("lod,skip", [(-1.0, 0), (0.3, 0), (0.6, 1), (1.37, 1), (2.5, 3)])
def test_detail_skip_is_the_nearest_mip_level(lod, skip):
    assert detail_skip_for(lod) == skip


def test_skipped_pyramid_is_the_upsampled_coarser_pyramid():
    """BitmapTexture(res, L, detail_skip=s) optimises the pyramid of a res / 2**s texture and
    shows it upsampled: the same parameters in a res / 2**s texture, bilinearly doubled s
    times (an independent computation), give the same maps; gradients reach every level."""
    torch.manual_seed(0)
    a = BitmapTexture(64, 3, detail_skip=2, material_skip=1)
    b = BitmapTexture(16, 3, material_skip=1)
    assert [tuple(p.shape) for p in a.pyramid] == [(3, 16, 16), (5, 8, 8), (5, 4, 4)]
    with torch.no_grad():
        for pa, pb in zip(a.pyramid, b.pyramid, strict=True):
            pa.uniform_(-0.2, 0.2).add_(0.5 if pa.shape[-1] == 4 else 0.0)
            pb.copy_(pa)
    up = b.packed()[None]
    for size in (32, 64):
        up = F.interpolate(up, size=(size, size), mode="bilinear", align_corners=False)
    up = up[0]
    np.testing.assert_allclose(a.packed().detach(), torch.clamp(up, 0, 1).detach(), atol=1e-6)
    a.maps()["albedo"].sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in a.pyramid)


def test_set_maps_with_skipped_levels_keeps_the_average():
    t = BitmapTexture(32, 2, detail_skip=1)
    rng = np.random.default_rng(0)
    maps = {
        "albedo": rng.uniform(0.2, 0.8, (32, 32, 3)).astype(np.float32),
        "roughness": np.full((32, 32, 1), 0.4, np.float32),
        "metallic": np.zeros((32, 32, 1), np.float32),
    }
    t.set_maps(maps)
    out = t.bake()
    assert out["albedo"].shape == (32, 32, 3)
    assert abs(out["albedo"].mean() - maps["albedo"].mean()) < 0.01
    np.testing.assert_allclose(out["roughness"], 0.4, atol=1e-6)


def test_detail_skip_config_is_checked():
    from mitexture.config import FitConfig, load_config
    from mitexture.texture import resolve_detail_skip

    assert load_config(FitConfig, None, []).texture.detail_skip == "auto"
    assert load_config(FitConfig, None, ["texture.detail_skip=2"]).texture.detail_skip == 2
    for bad in ("texture.detail_skip=-1", "texture.detail_skip=most", "texture.detail_skip=7"):
        with pytest.raises(MitextureError, match="detail_skip"):
            load_config(FitConfig, None, [bad])
    tc = load_config(FitConfig, None, ["texture.res=64", "texture.levels=3"]).texture
    assert resolve_detail_skip(tc, 1) == 1
    assert resolve_detail_skip(tc, 5) == 2  # 64 >> (2 + 2) = 4: the coarsest level keeps 4
    assert resolve_detail_skip(tc, None) == 0


def test_leaving_out_unresolved_levels_removes_texel_noise(sphere, grad_env):
    """Views far coarser than the texture (24 px views of a 128^2 texture: a pixel spans
    ~3 texels) under 2 spp: with every level optimised the fitted albedo carries texel noise
    that the ground truth (a smooth pattern) does not have; with ``auto`` the pyramid starts
    at the views' mip level and the albedo error is clearly lower."""
    from mitexture.pipeline.fit import fit_textures, measured_detail_skip
    from mitexture.render.camera import orbit_camera
    from mitexture.texture.bake import bake_texels

    t = 128
    u, v = np.meshgrid(np.linspace(0, 1, t), np.linspace(0, 1, t))
    base = 0.45 + 0.3 * np.sin(2 * np.pi * 3 * u) * np.cos(2 * np.pi * 2 * v)
    gt = {
        "albedo": np.stack([base, 0.8 - base * 0.5, np.full_like(base, 0.4)], -1).astype(
            np.float32
        ),
        "roughness": np.full((t, t, 1), 0.6, np.float32),
        "metallic": np.zeros((t, t, 1), np.float32),
    }
    r = Renderer(sphere, grad_env * 2.0, texture_res=t)
    cams = [orbit_camera(az, el, 3.0, width=24) for az in range(0, 360, 60) for el in (-25, 25)]
    targets = torch.stack([torch.from_numpy(r.render_image(gt, c, spp=64, seed=i))
                           for i, c in enumerate(cams)])  # fmt: skip
    cov = bake_texels(sphere, t).coverage
    errs = {}
    for skip in ("auto", 0):
        cfg = load_fit_cfg(t, skip)
        if skip == "auto":
            measured, lod = measured_detail_skip(cfg, sphere, cams)
            assert lod > 1.0 and measured >= 1, lod
        maps = fit_textures(r, cams, targets, cfg, progress=False).final_texture().bake()
        errs[skip] = float(np.abs(maps["albedo"] - gt["albedo"])[cov].mean())
    print("albedo MAE", errs)
    assert errs["auto"] < 0.8 * errs[0], errs


def load_fit_cfg(t, skip):
    from mitexture.config import FitConfig, load_config

    return load_config(
        FitConfig,
        None,
        [f"texture.res={t}", "texture.levels=3", f"texture.detail_skip={skip}",
         "optim.steps=50", "render.spp=2", "optim.ema=0.9"],
    )  # fmt: skip
