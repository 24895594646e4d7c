"""Bitmap pyramid parameters: ranges, straight-through clamp, material prior, set_maps."""

from __future__ import annotations

import numpy as np
import torch

from mitexture.texture.bitmap import BitmapTexture, total_variation


def test_maps_stay_in_range_and_gradients_pass_the_clamp():
    tex = BitmapTexture(16, 3, roughness_range=(0.1, 0.9))
    with torch.no_grad():
        for p in tex.pyramid:
            p.add_(torch.randn_like(p) * 3)  # push far outside every bound
    maps = tex.maps()
    assert maps["albedo"].min() >= 0 and maps["albedo"].max() <= 1
    assert maps["roughness"].min() >= 0.1 - 1e-6 and maps["roughness"].max() <= 0.9 + 1e-6
    assert maps["metallic"].min() >= 0 and maps["metallic"].max() <= 1
    sum(m.sum() for m in maps.values()).backward()
    # straight-through: every parameter of the finest level gets gradient, clamped or not
    assert (tex.pyramid[0].grad != 0).all()


def test_material_skip_keeps_roughness_and_metallic_coarse():
    tex = BitmapTexture(32, 4, material_skip=2)
    assert [p.shape[0] for p in tex.pyramid] == [3, 3, 5, 5]
    with torch.no_grad():
        for p in tex.pyramid:
            p.add_(torch.randn_like(p) * 0.1)
    m = tex.maps()
    # albedo holds full-resolution detail, roughness is a bilinear upsampling of 8x8 data
    assert total_variation(m["albedo"]) > 3 * total_variation(m["roughness"])
    grads = torch.autograd.grad(m["roughness"][16, 16, 0], list(tex.pyramid), allow_unused=True)
    assert grads[0] is None or (grads[0] == 0).all()


def test_set_maps_round_trip():
    rng = np.random.default_rng(0)
    maps = {
        "albedo": rng.uniform(0, 1, (16, 16, 3)).astype(np.float32),
        "roughness": rng.uniform(0.2, 0.8, (16, 16, 1)).astype(np.float32),
        "metallic": rng.uniform(0, 1, (16, 16, 1)).astype(np.float32),
    }
    tex = BitmapTexture(16, 3)
    tex.set_maps(maps)
    out = tex.maps_numpy()
    for k in maps:
        np.testing.assert_allclose(out[k], maps[k], atol=1e-6)


def test_parameter_average_removes_jitter():
    """Polyak averaging of noisy iterates lands nearer the optimum than the last iterate."""
    from mitexture.pipeline.trainer import ParamEMA

    torch.manual_seed(0)
    tex = BitmapTexture(8, 1)
    ema = ParamEMA(tex, 0.98)
    target = tex.pyramid[0].detach().clone()
    for _ in range(400):
        with torch.no_grad():
            tex.pyramid[0].copy_(target + 0.1 * torch.randn_like(target))
        ema.update(tex)
    last_err = (tex.pyramid[0] - target).abs().mean()
    ema.copy_to(tex)
    avg_err = (tex.pyramid[0] - target).abs().mean()
    assert avg_err < last_err / 3, (float(avg_err), float(last_err))
