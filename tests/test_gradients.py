"""Texture gradients through the torch <-> Dr.Jit bridge against central finite differences.

Scene: the unit uv-sphere, 16x16 maps, 32x32 px, lit by a smooth envmap with a broad bright
blob (so roughness and metallic visibly move the highlight). Loss: sum(render * W) with a
fixed weight image W. The finite difference uses the same seed for f(x + h d) and
f(x - h d), so the primal random numbers cancel; the autodiff pass uses Mitsuba's separate
gradient seed, so the two are independent estimates and the tolerance covers the gradient's
own Monte Carlo noise. Roughness and metallic change the importance sampling (lobe choice,
half-vector distribution), which makes f piecewise smooth in them: their h is larger.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import gradient_envmap

from mitexture.material import SLICES
from mitexture.render.bridge import Renderer
from mitexture.render.camera import orbit_camera
from mitexture.texture.bitmap import BitmapTexture

T = 16
RES = 32
SPP = 256
SEED = 3

# (map, h, tolerance on |ad - fd| / |fd|). Measured relative errors, SEED = 3 (and the worst
# over seeds 0, 1, 2, 5): albedo 0.0003 (0.0025), roughness 0.017 (0.048), metallic 0.0004
# (0.016); pyramid levels 1/2: 0.038/0.024 (0.019). Tolerances are about twice the worst.
CASES = [("albedo", 0.01, 0.02), ("roughness", 0.05, 0.10), ("metallic", 0.05, 0.05)]


def blob_envmap() -> np.ndarray:
    env = gradient_envmap(16, 32)
    yy, xx = np.mgrid[0:16, 0:32]
    blob = 6.0 * np.exp(-((yy - 4) ** 2 / (2 * 2.0**2) + (xx - 12) ** 2 / (2 * 3.0**2)))
    return np.ascontiguousarray((env + blob[..., None]).astype(np.float32))


@pytest.fixture(scope="module")
def setup(sphere):
    r = Renderer(sphere, blob_envmap(), texture_res=T)
    cam = orbit_camera(20.0, 20.0, 3.0, width=RES)
    rng = np.random.default_rng(0)
    base = {
        "albedo": (0.3 + 0.4 * rng.random((T, T, 3))).astype(np.float32),
        "roughness": np.full((T, T, 1), 0.5, np.float32),
        "metallic": np.full((T, T, 1), 0.3, np.float32),
    }
    return r, cam, base


def aligned_weights(img_plus: np.ndarray, img_minus: np.ndarray, seed: int) -> torch.Tensor:
    """W = 0.7 sign(dI) + U(-0.3, 0.3), dI from a big perturbation rendered with another seed.

    A positive or purely random W nearly cancels roughness's net effect (it mostly moves the
    highlight around), leaving a derivative smaller than the noise; aligning W with the
    image's own change makes the directional derivative large, the noise keeps every pixel
    weighted differently.
    """
    rng = np.random.default_rng(seed)
    w = 0.7 * np.sign(img_plus - img_minus) + rng.uniform(-0.3, 0.3, img_plus.shape)
    return torch.from_numpy(w.astype(np.float32))


def render(r, cam, maps, spp, seed) -> np.ndarray:
    with torch.no_grad():
        t = {k: torch.as_tensor(np.asarray(v, np.float32)) for k, v in maps.items()}
        return r.render(t, cam, spp=spp, seed=seed).numpy()


def loss_value(r, cam, maps, w, spp=SPP, seed=SEED) -> float:
    return float((render(r, cam, maps, spp, seed).astype(np.float64) * w.numpy()).sum())


def autodiff_grads(r, cam, maps, w, spp=SPP, seed=SEED) -> dict[str, np.ndarray]:
    t = {k: torch.from_numpy(v.copy()).requires_grad_(True) for k, v in maps.items()}
    (r.render(t, cam, spp=spp, seed=seed) * w).sum().backward()
    return {k: v.grad.numpy() for k, v in t.items()}


@pytest.mark.parametrize("name, h, tol", CASES)
def test_map_gradient_matches_finite_difference(setup, name, h, tol):
    r, cam, base = setup
    rng = np.random.default_rng(len(name))
    # a random direction on the +X half of the texture (u > 0.5): a transposed or mirrored
    # gradient would weight other texels and disagree
    d = rng.random(base[name].shape).astype(np.float32)
    d[:, : T // 2] = 0.0
    w = aligned_weights(
        render(r, cam, dict(base, **{name: base[name] + 0.2 * d}), 512, 99),
        render(r, cam, dict(base, **{name: base[name] - 0.2 * d}), 512, 99),
        seed=1,
    )
    grad = autodiff_grads(r, cam, base, w)[name]
    ad = float((grad.astype(np.float64) * d).sum())
    plus = dict(base, **{name: base[name] + h * d})
    minus = dict(base, **{name: base[name] - h * d})
    fd = (loss_value(r, cam, plus, w) - loss_value(r, cam, minus, w)) / (2 * h)
    rel = abs(ad - fd) / abs(fd)
    print(f"{name}: autodiff {ad:.4f} finite difference {fd:.4f} rel. error {rel:.4f}")
    assert abs(fd) > 10.0  # the test measures something
    assert rel < tol


def test_invisible_texels_get_exactly_zero_gradient(setup):
    """The camera (azimuth 20) sees u in about [0.3, 0.8]; columns 0-2 (u < 0.19) lie on the
    back of the sphere, where no camera ray lands (direct light only: shadow rays read no
    textures)."""
    r, cam, base = setup
    w = torch.from_numpy(np.random.default_rng(2).uniform(-1, 1, (RES, RES, 4)).astype(np.float32))
    grads = autodiff_grads(r, cam, base, w, spp=64)
    for name, g in grads.items():
        assert np.all(g[T // 4 : 3 * T // 4, :3] == 0.0), name
        assert np.all(g[:, -2:] == 0.0), name
        assert np.abs(g[:, T // 2 - 2 : T // 2 + 3]).sum() > 0, name  # the front does get gradient


@pytest.mark.parametrize("level", [1, 2])
def test_pyramid_gradient_matches_finite_difference(setup, level):
    """Gradient w.r.t. a coarse level of a 3-level BitmapTexture (all five channels at once),
    through the bilinear upsampling and the straight-through clamp (values stay in range)."""
    r, cam, _ = setup
    tex = BitmapTexture(res=T, levels=3, init_albedo=0.5, init_roughness=0.5, init_metallic=0.3)
    rng = np.random.default_rng(10 + level)
    with torch.no_grad():
        tex.pyramid[0].add_(torch.from_numpy(rng.uniform(-0.1, 0.1, (5, T, T)).astype(np.float32)))
    param = tex.pyramid[level]
    d = torch.from_numpy(rng.random(tuple(param.shape)).astype(np.float32))
    d[SLICES["albedo"]] *= 0.2  # albedo's gradient dwarfs the others: let them count too

    def maps_at(step: float) -> dict[str, np.ndarray]:
        with torch.no_grad():
            param.add_(step * d)
            out = tex.maps_numpy()
            param.sub_(step * d)
        return out

    w = aligned_weights(
        render(r, cam, maps_at(0.2), 512, 99), render(r, cam, maps_at(-0.2), 512, 99), 1
    )
    tex.zero_grad()
    (r.render(tex.maps(), cam, spp=SPP, seed=SEED) * w).sum().backward()
    ad = float((param.grad * d).sum())

    h = 0.03
    fd = (loss_value(r, cam, maps_at(h), w) - loss_value(r, cam, maps_at(-h), w)) / (2 * h)
    rel = abs(ad - fd) / abs(fd)
    print(
        f"pyramid level {level}: autodiff {ad:.4f} finite difference {fd:.4f} rel. error {rel:.4f}"
    )
    assert abs(fd) > 10.0
    assert rel < 0.08
