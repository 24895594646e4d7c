"""The camera's exposure: the renders the denoisers and the colour anchor see are exposed to
the photos, so an envmap's absolute brightness does not reach the texture."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import gradient_envmap, write_photos

from mitexture.assets.photos import Photos
from mitexture.errors import MitextureError
from mitexture.render.exposure import (
    auto_exposure,
    expose,
    exposure_for,
    object_luminance,
    photo_luminance,
)

SMALL = [
    "render.res=32", "texture.res=16", "texture.levels=2", "tiny.size=16",
    "tiny.channels=[8, 16]", "tiny.photo_res=40", "optim.steps=2",
]  # fmt: skip


def _photos(value=0.6):
    """Two photos: a foreground of sRGB ``value`` grey plus one brighter patch, on white."""
    imgs, masks = [], []
    for _ in range(2):
        img = np.ones((20, 20, 3), np.float32)
        m = np.zeros((20, 20), np.float32)
        m[4:16, 4:16] = 1.0
        img[4:16, 4:16] = value
        img[4:6, 4:16] = 0.9  # 24 of 144 foreground pixels: the median stays at ``value``
        imgs.append(img)
        masks.append(m)
    return Photos(imgs, masks, [])


def _renderer(mesh, env, res=16):
    from mitexture.render.bridge import Renderer

    return Renderer(mesh, env, texture_res=res)


def test_the_photos_luminance_is_the_median_of_their_linear_foreground():
    from mitexture.assets.images import srgb_to_linear

    assert photo_luminance(_photos(0.6)) == pytest.approx(float(srgb_to_linear(np.float64(0.6))))
    empty = Photos([np.ones((4, 4, 3), np.float32)], [np.zeros((4, 4), np.float32)], [])
    with pytest.raises(MitextureError, match="no foreground"):
        photo_luminance(empty)


def test_the_exposure_brings_the_median_object_luminance_to_the_target():
    rng = np.random.default_rng(0)
    img = np.zeros((10, 10, 4), np.float32)
    img[2:8, 2:8, 3] = 1.0
    img[2:8, 2:8, :3] = rng.uniform(0.01, 0.2, (6, 6, 3))
    img[1, 1] = [0.05, 0.05, 0.05, 0.5]  # a half-covered edge pixel: not the object
    k = exposure_for([img], 0.3)
    assert np.median(object_luminance([expose(img, k)])) == pytest.approx(0.3, rel=1e-6)
    assert object_luminance([img]).size == 36
    # un-premultiplied: coverage 0.8 of radiance 0.25 is luminance 0.25
    edge = np.zeros((1, 1, 4), np.float32)
    edge[0, 0] = [0.2, 0.2, 0.2, 0.8]
    assert object_luminance([edge])[0] == pytest.approx(0.25, rel=1e-6)
    for bad in (
        [np.zeros((4, 4, 4), np.float32)],
        [np.dstack([np.zeros((4, 4, 3)), np.ones((4, 4))])],
    ):
        with pytest.raises(MitextureError) as err:
            exposure_for(bad, 0.3)
        assert "\n" not in str(err.value)


def test_expose_scales_colour_not_coverage_and_carries_the_gradient():
    rgba = torch.rand(6, 5, 4, requires_grad=True)
    out = expose(rgba, 2.5)
    torch.testing.assert_close(out[..., :3], rgba[..., :3] * 2.5)
    torch.testing.assert_close(out[..., 3], rgba[..., 3])
    out.sum().backward()
    assert torch.equal(rgba.grad[..., :3], torch.full((6, 5, 3), 2.5))
    assert torch.equal(rgba.grad[..., 3], torch.ones(6, 5))
    assert expose(rgba, 1.0) is rgba


@pytest.mark.parametrize("scale", [4.0, 0.3])
def test_an_envmap_scaled_by_s_gives_the_exposure_over_s_and_the_same_exposed_render(sphere, scale):
    """Renders are linear in the envmap (its sampling is scale-invariant), so with the same
    seeds the exposure is k / s and the exposed renders are the same images (4 is a power of
    two: exactly; 0.3: to float rounding)."""
    from mitexture.render.camera import standard_views

    env = gradient_envmap()
    maps = {
        "albedo": np.full((16, 16, 3), [0.5, 0.3, 0.2], np.float32),
        "roughness": np.full((16, 16, 1), 0.5, np.float32),
        "metallic": np.zeros((16, 16, 1), np.float32),
    }
    cams = list(standard_views(np.zeros(3), 1.0, res=24).values())
    base, bright = _renderer(sphere, env), _renderer(sphere, env * np.float32(scale))
    k = auto_exposure(base, maps, cams, 0.2, spp=8)
    ks = auto_exposure(bright, maps, cams, 0.2, spp=8)
    assert ks * scale == pytest.approx(k, rel=1e-5)
    a = expose(base.render_image(maps, cams[0], spp=8, seed=3), k)
    b = expose(bright.render_image(maps, cams[0], spp=8, seed=3), ks)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    lum = object_luminance(
        [expose(base.render_image(maps, c, spp=8, seed=i), k) for i, c in enumerate(cams)]
    )
    assert np.median(lum) == pytest.approx(0.2, rel=1e-5)  # the same seeds as auto_exposure's


def test_the_prior_and_the_colour_anchor_see_the_same_images_under_a_scaled_envmap(sphere):
    """A distillation step under the envmap and under 4x it: the same exposure-corrected
    image reaches the denoiser (and the same colour error), the texture gets the same
    gradient; without the exposure both differ."""
    from mitexture.assets.images import srgb_to_linear
    from mitexture.config import load_transfer_config
    from mitexture.guidance import tiny
    from mitexture.pipeline.trainer import PhaseTimings
    from mitexture.pipeline.transfer import (
        PHASES,
        make_distillation,
        mean_photo_colour,
        run_exposure,
    )

    photos = _photos(0.5)
    unet = tiny.build_unet(16, [8, 16], seed=0).eval().requires_grad_(False)
    models = tiny.tiny_models(unet)
    env = gradient_envmap()

    def step(env_scale, exposure):
        cfg = load_transfer_config(None, [*SMALL, f"render.exposure={exposure}"])
        r = _renderer(sphere, env * np.float32(env_scale))
        colour = mean_photo_colour(photos)
        _, dist = make_distillation(
            cfg, r, sphere, models, unet, "", init_rgb=srgb_to_linear(colour)
        )
        dist.set_colour_target(colour)
        dist.set_exposure(run_exposure(cfg, r, sphere, photos, srgb_to_linear(colour)))
        seen = []
        real = dist.guidance.encode
        dist.guidance.encode = lambda image: seen.append(image.detach().clone()) or real(image)
        rec = dist.compute(0, PhaseTimings(PHASES))
        grad = torch.cat([p.grad.flatten() for p in dist.texture.parameters()])
        return dist.exposure, seen[0], rec["colour_err"], grad

    k1, img1, err1, g1 = step(1.0, "auto")
    k4, img4, err4, g4 = step(4.0, "auto")
    assert k4 == pytest.approx(k1 / 4, rel=1e-6)
    torch.testing.assert_close(img4, img1, rtol=0, atol=1e-5)
    assert err4 == pytest.approx(err1, abs=1e-5)
    torch.testing.assert_close(g4, g1, rtol=1e-4, atol=1e-7)
    _, raw1, raw_err1, _ = step(1.0, 1)
    _, raw4, raw_err4, _ = step(4.0, 1)
    assert float((raw4 - raw1).abs().max()) > 0.1 and abs(raw_err4 - raw_err1) > 0.05


def test_the_exposure_key_and_a_run_saved_before_it(tmp_path):
    import yaml

    from mitexture.config import TransferConfig, load_config, load_saved_config, to_dict

    assert load_config(TransferConfig).render.exposure == "auto"
    assert load_config(TransferConfig, overrides=["render.exposure=2"]).render.exposure == 2.0
    for bad in ("0", "-1", "bright"):
        with pytest.raises(MitextureError, match="render.exposure") as err:
            load_config(TransferConfig, overrides=[f"render.exposure={bad}"])
        assert "\n" not in str(err.value)
    data = to_dict(TransferConfig())
    del data["render"]["exposure"]  # saved before the key: its renders were not exposed
    p = tmp_path / "config.yaml"
    p.write_text(yaml.safe_dump(data))
    assert load_saved_config(TransferConfig, p).render.exposure == 1.0


@pytest.mark.slow  # five tiny transfers: about 1-2 minutes on 2 cores
def test_the_same_photos_mesh_and_envmap_scaled_give_the_same_texture(tmp_path, monkeypatch):
    """transfer under an envmap x0.25, x1 and x4: with the exposure the textures agree (mean
    colour and texel by texel); with the renders unexposed (render.exposure=1) they do not."""
    from mitexture.assets.envmap import save_envmap_exr
    from mitexture.cli import main
    from mitexture.export.textures import read_map
    from mitexture.testing.procedural import procedural_mesh, save_obj

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    photos = write_photos(tmp_path / "photos", size=(72, 80))
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())
    env = gradient_envmap(32, 64)
    envs = {}
    for s in (0.25, 1.0, 4.0):
        envs[s] = tmp_path / f"env_{s}.exr"
        save_envmap_exr(envs[s], env * np.float32(s))

    def run(s, exposure):
        out = tmp_path / f"r_{s}_{exposure}"
        a = [
            "transfer", "--images", photos, "--mesh", mesh, "--envmap", envs[s], "--out", out,
            "--steps", "16", "--res", "48", "--texture-res", "32", "--quiet",
            "--set", "tiny.size=16", "--set", "tiny.channels=[8, 16]", "--set", "tiny.steps=20",
            "--set", "tiny.photo_res=40", "--set", "texture.levels=2",
            "--set", "optim.warmup=2", "--set", "optim.lr=0.05",
            "--set", "render.views_res=32", "--set", "render.views_spp=2",
            "--set", f"render.exposure={exposure}",
        ]  # fmt: skip
        assert main([str(x) for x in a]) == 0
        m = json.loads((out / "metrics.json").read_text())
        return read_map(out / "textures" / "albedo.exr"), m["exposure"]

    (t1, k1), (tq, kq), (t4, k4) = (run(s, "auto") for s in (1.0, 0.25, 4.0))
    assert kq == pytest.approx(4 * k1, rel=1e-5) and k4 == pytest.approx(k1 / 4, rel=1e-5)
    for t in (tq, t4):
        assert np.abs(t.mean((0, 1)) - t1.mean((0, 1))).max() < 0.01
        assert np.abs(t - t1).mean() < 0.01
    (uq, _), (u4, _) = (run(s, 1) for s in (0.25, 4.0))
    assert np.abs(uq.mean((0, 1)) - u4.mean((0, 1))).max() > 0.05  # the light reached it
