"""Bitmap pyramid parameters: ranges, straight-through clamp, material prior, set_maps."""

from __future__ import annotations

import numpy as np
import pytest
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


def opponent(albedo: torch.Tensor) -> torch.Tensor:
    """(R - G, (R + G) / 2 - B) of an (H, W, 3) map."""
    r, g, b = albedo.unbind(-1)
    return torch.stack([r - g, (r + g) / 2 - b], -1)


def _fine_and_coarse(tex):
    """The albedo of ``tex`` after small random levels, and without its two finest."""
    torch.manual_seed(0)
    with torch.no_grad():
        for p in tex.pyramid[:-1]:
            p.add_(torch.randn_like(p) * 0.05)  # small: no texel reaches a bound
    full = tex.maps()["albedo"]
    assert 0 < full.min() and full.max() < 1
    with torch.no_grad():
        fine = [p.clone() for p in tex.pyramid[:2]]
        for p in tex.pyramid[:2]:
            p.zero_()
        coarse = tex.maps()["albedo"]
        for p, f in zip(tex.pyramid[:2], fine, strict=True):
            p.copy_(f)
    return full, coarse


def test_relative_grey_detail_scales_the_coarse_colour():
    """grey_detail relative: below chroma_skip a level is one grey channel, a
    brightness factor on the coarse levels' colour, so every texel keeps the coarse hue and
    saturation (R : G : B) while its brightness has the fine detail; the grey channel's
    gradient is the map's gradient along that colour."""
    tex = BitmapTexture(32, 4, material_skip=1, chroma_skip=2, grey_detail="relative")
    with torch.no_grad():  # a saturated brown: an offset would change its hue
        tex.pyramid[-1][:3] = torch.tensor([0.45, 0.23, 0.12])[:, None, None]
    full, coarse = _fine_and_coarse(tex)
    ratio = full / coarse
    torch.testing.assert_close(ratio[..., 0], ratio[..., 1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ratio[..., 0], ratio[..., 2], atol=1e-5, rtol=1e-5)
    assert (ratio[..., 0] - 1).abs().max() > 0.05  # the grey levels' detail
    assert (opponent(full) - opponent(coarse)).abs().max() > 1e-3  # not an offset
    w = torch.randn(32, 32, 3)
    (tex.maps()["albedo"] * w).sum().backward()
    want = (w * coarse.detach()).sum(-1)
    torch.testing.assert_close(tex.pyramid[0].grad[0], want, atol=1e-5, rtol=1e-4)


def test_srgb_grey_detail_keeps_the_encoded_chroma():
    """grey_detail srgb: the grey levels add one offset to the coarse colour's sRGB-encoded
    R, G and B, so the encoded map's opponent chroma is the coarse levels' (a linear offset
    changes it: the same offset is a larger step on a dark channel's encoding); the grey
    channel's gradient is the map's through the decoding's slope at each channel."""
    from mitexture.assets.images import linear_to_srgb_torch, srgb_to_linear_torch

    tex = BitmapTexture(32, 4, material_skip=1, chroma_skip=2, grey_detail="srgb")
    with torch.no_grad():  # a saturated brown, its blue channel dark
        tex.pyramid[-1][:3] = torch.tensor([0.45, 0.23, 0.1])[:, None, None]
    full, coarse = _fine_and_coarse(tex)
    enc_full, enc_coarse = linear_to_srgb_torch(full), linear_to_srgb_torch(coarse)
    torch.testing.assert_close(opponent(enc_full), opponent(enc_coarse), atol=2e-6, rtol=0)
    assert (opponent(full) - opponent(coarse)).abs().max() > 1e-3  # linear chroma moves
    assert (enc_full - enc_coarse).abs().max() > 0.05  # the grey levels' detail
    w = torch.randn(32, 32, 3)
    (tex.maps()["albedo"] * w).sum().backward()
    enc = enc_full.detach().requires_grad_(True)
    (srgb_to_linear_torch(enc) * w).sum().backward()
    torch.testing.assert_close(tex.pyramid[0].grad[0], enc.grad.sum(-1), atol=1e-5, rtol=1e-4)
    # offsets past a channel's bound: the colour's lowest channel stops at 0 (its highest at
    # 1) and the others with it, so the chroma is still the coarse levels' (clipped one by
    # one, blue went to 0 alone: a saturated red speck)
    with torch.no_grad():
        tex.pyramid[0][:1] = torch.linspace(-1, 1, 32)[None, :, None].expand(1, 32, 32)
    dark_and_light = linear_to_srgb_torch(tex.maps()["albedo"].detach())
    assert (dark_and_light.amin(-1) < 1e-6).float().mean() > 0.2
    assert (dark_and_light.amax(-1) > 1 - 1e-6).float().mean() > 0.1
    torch.testing.assert_close(opponent(dark_and_light), opponent(enc_coarse), atol=2e-6, rtol=0)


def test_chroma_skip_leaves_colour_to_the_coarse_levels():
    """grey_detail additive: below chroma_skip a level is one grey channel: the maps'
    opponent chroma is that of the coarse levels alone, their luminance has the fine
    detail, and the grey channel's gradient is the sum of the map's R, G and B gradients."""
    tex = BitmapTexture(32, 4, material_skip=1, chroma_skip=2, grey_detail="additive")
    assert [tex.level_channels(i) for i in range(4)] == [1, 3, 5, 5]
    assert [p.shape[0] for p in tex.pyramid] == [1, 3, 5, 5]
    full, coarse = _fine_and_coarse(tex)
    torch.testing.assert_close(opponent(full), opponent(coarse), atol=1e-6, rtol=0)
    lum = torch.tensor([0.2126, 0.7152, 0.0722])
    assert ((full - coarse) @ lum).abs().max() > 0.05  # the grey levels' luminance detail
    w = torch.randn(32, 32, 3)
    (tex.maps()["albedo"] * w).sum().backward()
    torch.testing.assert_close(tex.pyramid[0].grad[0], w.sum(-1), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("grey_detail", ["relative", "additive", "srgb"])
def test_set_maps_with_chroma_skip_keeps_luminance_and_coarse_colour(grey_detail):
    """set_maps puts colour at level chroma_skip and the luminance the coarse colour misses
    in the grey finest level: the maps' luminance is the input's, their chroma the input's
    area average (here a map whose colour varies at 4x4: nearly the input)."""
    rng = np.random.default_rng(1)
    coarse = rng.uniform(0.3, 0.7, (4, 4, 3)).astype(np.float32)
    colour = torch.nn.functional.interpolate(
        torch.from_numpy(coarse).permute(2, 0, 1)[None], size=(32, 32), mode="bilinear",
        align_corners=False,
    )[0].permute(1, 2, 0)  # fmt: skip
    grey = torch.from_numpy(rng.uniform(-0.1, 0.1, (32, 32, 1)).astype(np.float32))
    # fine detail of the kind each mode holds exactly: an offset, a brightness factor or an
    # offset to the encoding
    from mitexture.assets.images import linear_to_srgb_torch, srgb_to_linear_torch

    albedo = {
        "additive": colour + grey,
        "relative": colour * (1 + 2 * grey),
        "srgb": srgb_to_linear_torch(linear_to_srgb_torch(colour) + grey),
    }[grey_detail].numpy()
    maps = {
        "albedo": albedo,
        "roughness": np.full((32, 32, 1), 0.4, np.float32),
        "metallic": np.zeros((32, 32, 1), np.float32),
    }
    tex = BitmapTexture(32, 3, chroma_skip=2, grey_detail=grey_detail)
    tex.set_maps(maps)
    got = tex.maps()["albedo"].detach()
    lum = torch.tensor([0.2126, 0.7152, 0.0722])
    # (srgb: the luminance of the encoded map, the space its offsets are in)
    space = linear_to_srgb_torch if grey_detail == "srgb" else (lambda x: x)
    want = space(torch.from_numpy(albedo)) @ lum
    torch.testing.assert_close(space(got) @ lum, want, atol=1e-5, rtol=0)
    # the colour survives as far as an 8x8 pyramid level can hold it
    # (relative: the fine detail scales the coarse colour's error too, by up to 1.2)
    bound = 0.1 if grey_detail == "additive" else 0.12
    err = (opponent(got) - opponent(torch.from_numpy(albedo))).abs()
    assert err.mean() < 0.02 and err.max() < bound, (err.mean(), err.max())
    torch.testing.assert_close(tex.maps()["roughness"].detach(), torch.full((32, 32, 1), 0.4))


def test_chroma_skip_config_and_fit_backend():
    import pytest

    from mitexture.config import FitConfig, load_config
    from mitexture.errors import MitextureError
    from mitexture.texture import make_texture

    with pytest.raises(MitextureError, match="chroma_skip"):
        load_config(FitConfig, overrides=["texture.chroma_skip=-1"])
    cfg = load_config(
        FitConfig, overrides=["texture.chroma_skip=1", "texture.res=32", "texture.levels=3"]
    )
    tex = make_texture(cfg, backend="drjit")  # the grey-detail pyramid is a torch module
    assert isinstance(tex, BitmapTexture) and tex.pyramid[0].shape[0] == 1
    other = BitmapTexture(32, 3, material_skip=2)
    with pytest.raises(RuntimeError):
        tex.load_state_dict(other.state_dict())


def test_metallic_margin_lets_only_a_steady_push_make_metal():
    """texture.metallic_margin: the map starts at 0, zero-mean gradient noise leaves it there
    over a run's worth of Adam steps, and a steady push makes metal after about margin / lr
    steps; without the margin the same noise random-walks metallic up."""

    def run(margin, drift):
        tex = BitmapTexture(16, 2, metallic_margin=margin)
        opt = torch.optim.Adam(tex.parameters(), lr=0.01)
        g = torch.Generator().manual_seed(0)
        for _ in range(300):
            opt.zero_grad()
            noise = torch.randn(16, 16, 1, generator=g)
            (tex.maps()["metallic"] * -(noise + drift)).sum().backward()
            opt.step()
        return tex.maps()["metallic"].detach()

    start = BitmapTexture(16, 2, metallic_margin=0.5).maps()["metallic"].detach()
    assert float(start.max()) == 0.0
    free, held = run(0.0, 0.0), run(0.5, 0.0)
    assert free.mean() > 0.05  # noise alone: metal appears
    assert held.mean() < 0.2 * free.mean()  # the margin holds most of it at 0
    assert run(0.5, 1.0).min() > 0.5  # a steady push still gets through
