"""DrJitAdam at the gradients a fit gives it: torch.optim.Adam's update, epsilon included.

A fit's texel gradients are tiny (one step at 256 px on a 1024^2 pyramid: the finest level's
median 9e-8, its 10 % quantile 5e-9; benchmarks/README.md, ``adam.py``), the size of Adam's
epsilon (1e-8), so where epsilon enters the update matters: torch adds it to the
bias-corrected sqrt(v_hat), ``drjit.opt.Adam`` to the uncorrected one (and takes
m * rsqrt(v + eps^2)), which moves such texels by up to 20 % less in the first steps. These
are the reasons DrJitAdam is not the library's (beside a kernel and a full pass per map)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mitexture.render import init

mi = init("llvm_ad_rgb")
import drjit as dr  # noqa: E402

from mitexture.pipeline.drjit_optim import DrJitAdam  # noqa: E402
from mitexture.texture.drjit_bitmap import DrJitBitmapTexture  # noqa: E402


def fit_scale_gradients(tex, rng) -> list[dict]:
    """Per-level gradients with magnitudes log-uniform over 1e-10..1e-5, random signs, a
    tenth exactly zero (texels no view sees)."""
    out = []
    for level in tex.levels:
        g = {}
        for k, v in level.items():
            n = dr.width(v)
            a = 10.0 ** rng.uniform(-10, -5, n) * rng.choice([-1.0, 1.0], n)
            a[rng.uniform(size=n) < 0.1] = 0.0
            g[k] = mi.Float(a.astype(np.float32))
        out.append(g)
    return out


def test_adam_equals_torch_at_a_fits_gradient_scale():
    """Five steps, a rate per level that the schedule changes every step, the update
    deferred into the next maps() as in a fit: the levels and moments are torch's."""
    rng = np.random.default_rng(5)
    tex = DrJitBitmapTexture(16, 3, material_skip=1)
    for lvl, level in enumerate(tex.levels):
        tex.set_level(
            lvl,
            {
                k: mi.Float(rng.normal(0, 0.1, dr.width(v)).astype(np.float32))
                for k, v in level.items()
            },
        )
    rates = [0.0075, 0.015, 0.03]
    params = [tex.level_tensor(lvl).clone().requires_grad_(True) for lvl in range(3)]
    ref = torch.optim.Adam(
        [{"params": [p], "lr": r} for p, r in zip(params, rates, strict=True)], betas=(0.9, 0.99)
    )
    opt = DrJitAdam(tex, [{"levels": [i], "lr": r, "base_lr": r} for i, r in enumerate(rates)])
    start = [p.detach().clone() for p in params]
    for step in range(5):
        scale = [0.2, 0.6, 1.0, 0.8, 0.5][step]
        for g_t, g_d, r in zip(ref.param_groups, opt.param_groups, rates, strict=True):
            g_t["lr"] = g_d["lr"] = r * scale
        grads = fit_scale_gradients(tex, rng)
        for lvl, p in enumerate(params):
            p.grad = tex.level_tensor(lvl, grads[lvl])
        ref.step()
        opt.zero_grad()
        tex.grads = grads
        opt.step()
        tex.maps()  # evaluates the deferred update of each map's native level
    moved = max(float((p.detach() - s).abs().max()) for p, s in zip(params, start, strict=True))
    assert moved > 0.05  # the tiny gradients do move the levels (Adam normalises them)
    for lvl, p in enumerate(params):
        np.testing.assert_allclose(tex.level_tensor(lvl).numpy(), p.detach().numpy(), atol=1e-6)
    sd, sd_t = opt.state_dict(), ref.state_dict()
    for lvl in range(3):
        for k in ("exp_avg", "exp_avg_sq"):
            a, b = sd["state"][lvl][k].numpy(), sd_t["state"][lvl][k].numpy()
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-3 * float(np.abs(b).max()))
        assert float(sd["state"][lvl]["step"]) == 5


def test_the_moment_floor_moves_weakly_observed_texels_in_proportion_to_their_evidence():
    """optim.moment_floor: texels whose gradients are far weaker than their level's typical
    one (a texel few pixels see) move in proportion to their gradient, not by about lr as
    under plain Adam, while texels at the typical size move as plain Adam moves them; the
    moments (the checkpoint) are plain Adam's either way; texels without gradient (outside
    the charts) do not lower the level's mean."""
    rng = np.random.default_rng(1)
    moved = {}
    for floor in (0.0, 1.0):
        tex = DrJitBitmapTexture(16, 1, material_skip=0)
        n = dr.width(tex.levels[0]["albedo"])
        strong = np.arange(n) % 4 == 0  # a quarter of the texels: the typical gradient
        unseen = np.arange(n) % 4 == 1
        opt = DrJitAdam(tex, [{"levels": [0], "lr": 0.01, "base_lr": 0.01}], moment_floor=floor)
        start = np.array(tex.levels[0]["albedo"])
        for _ in range(10):
            g = {}
            for k, v in tex.levels[0].items():
                w = dr.width(v)
                a = np.where(np.arange(w) % 4 == 0, 1e-6, 1e-8) * rng.choice([-1.0, 1.0], w)
                a[np.arange(w) % 4 == 1] = 0.0
                g[k] = mi.Float(a.astype(np.float32))
            tex.grads = [g]
            opt.step()
            tex.maps()
        d = np.abs(np.array(tex.levels[0]["albedo"]) - start)
        moved[floor] = (d[strong].mean(), d[~strong & ~unseen].mean(), d[unseen].max())
        state = opt.state_dict()["state"][0]["exp_avg_sq"]
        assert float(state.max()) > 0
    adam_strong, adam_weak, _ = moved[0.0]
    strong_, weak_, unseen_ = moved[1.0]
    assert adam_weak > 0.3 * adam_strong  # plain Adam: the weak texels move nearly as far
    assert weak_ < 0.05 * strong_  # floored: 100x weaker gradients, far smaller steps
    assert strong_ == pytest.approx(adam_strong, rel=0.35)
    assert unseen_ == 0.0
