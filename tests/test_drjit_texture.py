"""fit's Dr.Jit loop against independent computations: the pyramid, clamp, TV, Adam, moving
average and photometric loss against their torch versions (torch's interpolate, autograd
and optimiser are the reference), the upsampling's adjoint against its transpose, and the
whole step's gradient against central finite differences through Mitsuba."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import gradient_envmap

from mitexture.render import init

mi = init("llvm_ad_rgb")
import drjit as dr  # noqa: E402

from mitexture.material import CHANNELS, MAPS  # noqa: E402
from mitexture.pipeline.drjit_optim import DrJitAdam, DrJitEMA  # noqa: E402
from mitexture.pipeline.fit_drjit import PhotometricTarget, photometric_loss  # noqa: E402
from mitexture.pipeline.trainer import ParamEMA  # noqa: E402
from mitexture.texture import drjit_ops  # noqa: E402
from mitexture.texture.bitmap import BitmapTexture, total_variation  # noqa: E402
from mitexture.texture.drjit_bitmap import DrJitBitmapTexture  # noqa: E402


def twin_textures(res, levels, material_skip, detail_skip, seed=0):
    """A torch and a Dr.Jit texture holding the same random (partly out-of-range) levels."""
    torch.manual_seed(seed)
    kw = dict(material_skip=material_skip, detail_skip=detail_skip, roughness_range=(0.1, 0.9))
    t = BitmapTexture(res, levels, **kw)
    with torch.no_grad():
        for p in t.pyramid:
            p.add_(torch.randn_like(p) * 0.3)
    d = DrJitBitmapTexture(res, levels, **kw)
    d.load_state_dict(t.state_dict())
    return t, d


def level_grads(d: DrJitBitmapTexture) -> list[np.ndarray]:
    return [d.level_tensor(lvl, d.grads[lvl]).numpy() for lvl in range(d.n_levels)]


def upsampled(d: DrJitBitmapTexture, maps: dict) -> dict:
    """``d.maps()`` (each at its native size) bilinearly doubled up to ``d.res``, on Dr.Jit's
    own AD graph (its gather adjoint, independent of the texture's hand-written one)."""
    out = {}
    for k, t in maps.items():
        c, size, x = CHANNELS[k], t.shape[0], t.array
        for nxt in d._upsampling_sizes(k):  # the chain's sizes; its values are checked
            x = drjit_ops.resize_bilinear(x, (size, size), (nxt, nxt), c)
            size = nxt
        out[k] = mi.TensorXf(x, (size, size, c))
    return out


# (res, levels, material_skip, detail_skip): powers of two take the gather adjoint; 20 and 24
# reach 5 -> 10 and 3 -> 6 (doublings) but also 2 -> 5 and 1 -> 3 (the general resize)
CASES = [(32, 5, 2, 1), (16, 1, 0, 0), (64, 3, 1, 2), (20, 3, 1, 1), (24, 4, 0, 0)]


@pytest.mark.parametrize("res, levels, material_skip, detail_skip", CASES)
def test_maps_and_gradients_equal_the_torch_pyramid(res, levels, material_skip, detail_skip):
    t, d = twin_textures(res, levels, material_skip, detail_skip)
    mt, native = t.maps(), d.maps()
    # the renderer gets each map where it varies: albedo at the finest level, roughness and
    # metallic at level material_skip
    for k in MAPS:
        n = res >> (detail_skip + (0 if k == "albedo" else material_skip))
        assert tuple(native[k].shape) == (n, n, CHANNELS[k])
    md = upsampled(d, native)
    rng = np.random.default_rng(1)
    w = {k: rng.normal(size=tuple(v.shape)).astype(np.float32) for k, v in mt.items()}
    sum((mt[k] * torch.from_numpy(w[k])).sum() for k in MAPS).backward()
    loss = dr.sum(md["albedo"].array * mi.Float(w["albedo"].ravel()))
    for k in ("roughness", "metallic"):
        loss += dr.sum(md[k].array * mi.Float(w[k].ravel()))
    dr.backward(loss)
    d.backward()
    for k in MAPS:
        assert tuple(md[k].shape) == tuple(mt[k].shape)
        np.testing.assert_allclose(np.array(md[k]), mt[k].detach().numpy(), atol=1e-6)
    np.testing.assert_allclose(d.packed_numpy(), t.packed().detach().numpy(), atol=1e-6)
    for g, p in zip(level_grads(d), t.pyramid, strict=True):
        ref = p.grad.numpy()
        assert np.abs(ref).max() > 0
        np.testing.assert_allclose(g, ref, atol=1e-5 * np.abs(ref).max())
    # the bake goes through the same resampling
    for k, v in d.bake(res // 2).items():
        np.testing.assert_allclose(v, t.bake(res // 2)[k], atol=1e-6)


@pytest.mark.parametrize(
    "src, dst, c",
    [
        ((4, 4), (8, 8), 3),
        ((3, 8), (6, 16), 1),
        ((1, 1), (2, 2), 1),
        ((3, 5), (6, 10), 2),
        ((2, 3), (5, 7), 1),
    ],
)
def test_resize_adjoint_is_the_transpose(src, dst, c):
    """<resize(x), g> == <x, resize_adjoint(g)> for random x, g: the hand-written backward
    pass of the doubling (edges included) and the general resize's are exact adjoints."""
    rng = np.random.default_rng(src[0] * 100 + dst[1] * 10 + c)
    x = mi.Float(rng.normal(size=src[0] * src[1] * c).astype(np.float32))
    g = mi.Float(rng.normal(size=dst[0] * dst[1] * c).astype(np.float32))
    lhs = float(dr.sum(drjit_ops.resize_bilinear(x, src, dst, c) * g)[0])
    rhs = float(dr.sum(x * drjit_ops.resize_adjoint(g, src, dst, c))[0])
    assert abs(lhs - rhs) < 1e-4 * max(1.0, abs(lhs))


def test_maps_keep_their_bounds_exactly_and_gradients_pass_the_clamp():
    """Straight-through clamp: values pushed far outside every bound are clamped exactly,
    and every texel of the finest level still gets the maps' gradient."""
    d = DrJitBitmapTexture(16, 2, roughness_range=(0.1, 0.9))
    rng = np.random.default_rng(0)
    for lvl, level in enumerate(d.levels):
        d.set_level(
            lvl,
            {
                k: mi.Float(rng.normal(size=dr.width(v)).astype(np.float32) * 3)
                for k, v in level.items()
            },
        )
    maps = d.maps()
    r = np.array(maps["roughness"])
    assert r.min() == np.float32(0.1) and r.max() == np.float32(0.9)
    a = np.array(maps["albedo"])
    assert a.min() == 0.0 and a.max() == 1.0
    dr.backward(dr.sum(maps["albedo"].array) + dr.sum(maps["roughness"].array))
    d.backward()
    assert np.all(np.array(d.grads[0]["albedo"]) == 1.0)
    assert np.all(np.array(d.grads[0]["roughness"]) == 1.0)
    assert np.all(np.array(d.grads[0]["metallic"]) == 0.0)


@pytest.mark.parametrize("res, levels, material_skip", [(32, 5, 2), (24, 4, 0)])
def test_srgb_albedo_levels_decode_into_the_map_with_its_gradient(res, levels, material_skip):
    """``albedo_space="srgb"``: the levels sum (and clamp) to the albedo's sRGB encoding,
    decoded into the linear map the renderer sees; the levels' gradient is the map's through
    the curve's slope. The reference: torch's linear pyramid holding the same levels, its
    albedo decoded by torch's differentiable curve (autograd)."""
    from mitexture.assets.images import srgb_to_linear_torch

    t, lin = twin_textures(res, levels, material_skip, 0)
    d = DrJitBitmapTexture(
        res, levels, material_skip=material_skip, roughness_range=(0.1, 0.9), albedo_space="srgb"
    )
    d.load_state_dict({**t.state_dict(), "albedo_space": "srgb"})
    mt, up = t.maps(), upsampled(d, d.maps())
    ref = {**mt, "albedo": srgb_to_linear_torch(mt["albedo"])}
    rng = np.random.default_rng(2)
    w = {k: rng.normal(size=tuple(v.shape)).astype(np.float32) for k, v in mt.items()}
    sum((ref[k] * torch.from_numpy(w[k])).sum() for k in MAPS).backward()
    dr.backward(sum((dr.sum(up[k].array * mi.Float(w[k].ravel())) for k in MAPS), mi.Float(0)))
    d.backward()
    for k in MAPS:
        np.testing.assert_allclose(np.array(up[k]), ref[k].detach().numpy(), atol=2e-6)
    # the dark texels' slope (1/12.92 on the toe) is 20-30x the bright ones' smaller
    a = mt["albedo"].detach().numpy()
    assert a.min() == 0.0 and a.max() == 1.0 and np.mean(a < 0.04045) > 0.05
    for g, p in zip(level_grads(d), t.pyramid, strict=True):
        np.testing.assert_allclose(g, p.grad.numpy(), atol=1e-5 * np.abs(p.grad.numpy()).max())


def test_srgb_albedo_starts_at_the_linear_colour_asked_for():
    d = DrJitBitmapTexture(16, 3, albedo_space="srgb", init_albedo=0.2)
    np.testing.assert_allclose(np.array(d.maps()["albedo"]), 0.2, rtol=1e-6)
    d.init_albedo([0.01, 0.3, 0.9])
    np.testing.assert_allclose(
        np.array(d.maps()["albedo"]).reshape(-1, 3), [[0.01, 0.3, 0.9]] * 256, rtol=1e-5
    )
    # its levels mean another thing than a linear pyramid's: neither loads the other's
    with pytest.raises(RuntimeError, match="srgb"):
        DrJitBitmapTexture(16, 3).load_state_dict(d.state_dict())
    with pytest.raises(RuntimeError, match="linear"):
        d.load_state_dict(DrJitBitmapTexture(16, 3).state_dict())
    with pytest.raises(ValueError, match="linear albedo only"):
        BitmapTexture(16, 3, albedo_space="srgb")


def texture_with(levels_content: str, seed: int = 0) -> DrJitBitmapTexture:
    """A 64^2, 4-level texture at material_skip 2 whose roughness/metallic (16^2) are smooth
    (only the coarsest level, 8^2, set) or texel noise (level 2 set), pushed partly out of
    their ranges."""
    d = DrJitBitmapTexture(64, 4, material_skip=2, roughness_range=(0.1, 0.9))
    rng = np.random.default_rng(seed)
    lvl = 3 if levels_content == "smooth" else 2
    d.set_level(
        lvl,
        {
            k: mi.Float((0.5 + 0.45 * rng.normal(size=dr.width(v))).astype(np.float32))
            for k, v in d.levels[lvl].items()
        },
    )
    return d


@pytest.mark.parametrize("content, lo, hi", [("smooth", 1.0, 1.25), ("noise", 1.25, 2.0)])
def test_material_priors_on_native_maps_value_the_written_maps(content, lo, hi):
    """The TV and metallic priors on the native 16^2 maps against the same priors on the
    written 64^2 maps (torch's total_variation, as a torch texture's maps are valued): the TV
    nearly equal on content coarser than the native texels, at most twice as strong on texel
    noise (the upsampling cancels some of its differences); the mean exact."""
    from mitexture.config import OptimConfig
    from mitexture.pipeline.fit_drjit import material_priors

    d = texture_with(content)
    oc = OptimConfig()
    oc.tv_roughness, oc.tv_metallic, oc.metallic_prior, oc.tv_albedo = 0.03, 0.05, 0.0, 0.0
    native = d.maps()
    assert native["roughness"].shape[0] == 16
    full = {k: torch.from_numpy(v) for k, v in d.bake().items()}
    tv = float(material_priors(native, d.res, oc)[0])
    ref = 0.03 * float(total_variation(full["roughness"])) + 0.05 * float(
        total_variation(full["metallic"])
    )
    assert lo <= tv / ref <= hi, tv / ref
    oc.tv_roughness = oc.tv_metallic = 0.0
    oc.metallic_prior = 0.1
    mean = float(material_priors(native, d.res, oc)[0])
    assert mean == pytest.approx(0.1 * float(full["metallic"].mean()), rel=1e-5)


def test_albedo_tv_prior_is_the_mean_of_its_channels_tv():
    """optim.tv_albedo on Dr.Jit maps: each channel's TV apart (a gather per channel, not
    neighbouring channels taken for neighbouring texels), their mean, as torch's prior of
    the same (H, W, 3) map; its gradient is that of torch's."""
    from mitexture.config import OptimConfig
    from mitexture.pipeline.fit_drjit import material_priors

    rng = np.random.default_rng(3)
    albedo = rng.random((12, 12, 3)).astype(np.float32)
    albedo[..., 1] *= 0.1  # channels of different contrast: a mix-up shows
    oc = OptimConfig()
    oc.tv_roughness = oc.tv_metallic = oc.metallic_prior = 0.0
    oc.tv_albedo = 0.2
    a = mi.TensorXf(albedo)
    dr.enable_grad(a)
    loss = material_priors({"albedo": a}, 12, oc)
    dr.backward(loss)
    ref_in = torch.from_numpy(albedo).requires_grad_(True)
    ref = 0.2 * total_variation(ref_in)
    ref.backward()
    assert float(loss[0]) == pytest.approx(float(ref.detach()), rel=1e-5)
    np.testing.assert_allclose(np.array(dr.grad(a)), ref_in.grad.numpy(), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("content", ["smooth", "noise"])
def test_renders_of_native_maps_match_renders_of_the_written_maps(sphere, content):
    """fit renders roughness and metallic at their native 16^2; the result's renders use the
    written 64^2 upsampling: the two images (same samples) differ by less than one 256-spp
    draw from another (measured 0.18x smooth, 0.63x texel noise, mean abs)."""
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    d = texture_with(content, seed=3)
    r = Renderer(sphere, gradient_envmap(16, 32) * 2.0, texture_res=64)
    cam = orbit_camera(20.0, 20.0, 3.0, width=48)
    with dr.suspend_grad():
        a = np.array(r.render_drjit(d.maps(), cam, spp=256, seed=1))
    b = r.render_image(d.bake(), cam, spp=256, seed=1)
    c = r.render_image(d.bake(), cam, spp=256, seed=2)  # another draw: the noise floor
    err, floor = np.abs(a - b).mean(), np.abs(c - b).mean()
    print(f"{content}: native vs written {err:.5f}, noise floor {floor:.5f}")
    assert err < (0.3 if content == "smooth" else 0.8) * floor


@pytest.mark.parametrize("h, w", [(16, 16), (5, 3), (2, 4)])
def test_total_variation_equals_torch(h, w):
    """Value and gradient, including ties (a constant block, where |.| has slope 0)."""
    rng = np.random.default_rng(h + w)
    a = rng.normal(size=(h, w, 1)).astype(np.float32)
    a[: h // 2, : w // 2] = 0.25
    t = torch.from_numpy(a).requires_grad_(True)
    ref = total_variation(t)
    ref.backward()
    x = mi.Float(a.ravel())
    dr.enable_grad(x)
    v = drjit_ops.total_variation(x, h, w)
    dr.backward(v)
    assert abs(float(v[0]) - float(ref.detach())) < 1e-5
    np.testing.assert_allclose(np.array(dr.grad(x)), t.grad.numpy().ravel(), atol=1e-6)


def test_adam_and_the_moving_average_equal_torch():
    """Three steps with a changing rate and per-level groups: the levels, Adam's moments and
    the average match torch.optim.Adam and ParamEMA; the state dicts load into each other."""
    t, d = twin_textures(16, 3, 1, 0)
    rates = [0.03, 0.01, 0.02]
    opt_t = torch.optim.Adam(
        [{"params": [p], "lr": r} for p, r in zip(t.pyramid, rates, strict=True)],
        betas=(0.9, 0.99),
    )
    opt_d = DrJitAdam(d, [{"levels": [i], "lr": r, "base_lr": r} for i, r in enumerate(rates)])
    ema_t, ema_d = ParamEMA(t, 0.9), DrJitEMA(d, 0.9)
    rng = np.random.default_rng(3)
    for step in range(3):
        scale = [1.0, 0.5, 0.25][step]
        for g_t, g_d, r in zip(opt_t.param_groups, opt_d.param_groups, rates, strict=True):
            g_t["lr"] = g_d["lr"] = r * scale
        w = {
            k: rng.normal(size=(16, 16, c)).astype(np.float32)
            for k, c in zip(MAPS, (3, 1, 1), strict=True)
        }
        opt_t.zero_grad()
        mt = t.maps()
        sum(((mt[k] - 0.5) ** 2 * torch.from_numpy(w[k])).sum() for k in MAPS).backward()
        opt_t.step()
        ema_t.update(t)
        opt_d.zero_grad()
        md = upsampled(d, d.maps())
        loss = dr.sum(dr.square(md["albedo"].array - 0.5) * mi.Float(w["albedo"].ravel()))
        for k in ("roughness", "metallic"):
            loss += dr.sum(dr.square(md[k].array - 0.5) * mi.Float(w[k].ravel()))
        dr.backward(loss)
        d.backward()
        opt_d.step()
        ema_d.update(d)
    for lvl, p in enumerate(t.pyramid):
        np.testing.assert_allclose(d.level_tensor(lvl).numpy(), p.detach().numpy(), atol=2e-6)
    sd_t, sd_d = opt_t.state_dict(), opt_d.state_dict()
    for i in range(3):
        for k in ("exp_avg", "exp_avg_sq"):
            ref = sd_t["state"][i][k].numpy()
            np.testing.assert_allclose(sd_d["state"][i][k].numpy(), ref, atol=1e-6, rtol=1e-4)
        assert float(sd_d["state"][i]["step"]) == 3
    for a, b in zip(ema_d.state_dict()["shadow"], ema_t.state_dict()["shadow"], strict=True):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=2e-6)
    # torch's optimiser state resumes the Dr.Jit optimiser
    other = DrJitAdam(d, [{"levels": [i], "lr": r, "base_lr": r} for i, r in enumerate(rates)])
    other.load_state_dict(sd_t)
    assert other.t == [3, 3, 3]
    np.testing.assert_allclose(
        d.level_tensor(0, other.exp_avg[0]).numpy(), sd_t["state"][0]["exp_avg"].numpy(), atol=1e-7
    )


def test_a_checkpoint_of_another_layout_is_refused():
    d = DrJitBitmapTexture(16, 3, material_skip=1)
    other = BitmapTexture(16, 3, material_skip=0).state_dict()
    with pytest.raises(RuntimeError, match="pyramid.0"):
        d.load_state_dict(other)
    with pytest.raises(RuntimeError, match="levels"):
        d.load_state_dict(BitmapTexture(16, 2).state_dict())


def torch_photometric_loss(render, target, kind):
    """The photometric loss's formula in torch (the reference): over the union of both
    coverages, ``srgb_mse`` the squared linear error weighted by the sRGB slope at the target
    (floored at 0.02), ``l1`` / ``l2`` on sRGB-encoded values."""
    from mitexture.assets.images import linear_to_srgb_torch

    mask = ((render[..., 3:4].detach() > 0) | (target[..., 3:4] > 0)).float()
    if kind == "srgb_mse":
        x = torch.clamp(target[..., :3], min=0.02)
        w = torch.where(
            x <= 0.0031308, torch.full_like(x, 12.92), (1.055 / 2.4) * x ** (1.0 / 2.4 - 1.0)
        )
        err = (w * (render[..., :3] - target[..., :3])).square()
    else:
        diff = linear_to_srgb_torch(render[..., :3]) - linear_to_srgb_torch(target[..., :3])
        err = diff.abs() if kind == "l1" else diff.square()
    return (err * mask).sum() / torch.clamp(mask.sum() * 3, min=1.0)


@pytest.mark.parametrize("kind", ["srgb_mse", "l1", "l2"])
def test_photometric_loss_equals_torch(kind):
    """Value and gradient w.r.t. the render, over the union of both coverages (the render
    covers pixels the target does not, and the other way round)."""
    rng = np.random.default_rng(7)
    h, w = 12, 10
    render = rng.uniform(0, 0.8, (h, w, 4)).astype(np.float32)
    target = rng.uniform(0, 0.8, (h, w, 4)).astype(np.float32)
    render[:4, :, 3] = 0.0
    target[:, :3, 3] = 0.0
    target[..., :3] *= target[..., 3:]
    r_t = torch.from_numpy(render).requires_grad_(True)
    ref = torch_photometric_loss(r_t, torch.from_numpy(target), kind)
    ref.backward()
    r_d = mi.TensorXf(render)
    dr.enable_grad(r_d)
    value = photometric_loss(r_d, PhotometricTarget(target), kind)
    dr.backward(value)
    ref = float(ref.detach())
    assert abs(float(value[0]) - ref) < 1e-6 * max(1.0, ref)
    np.testing.assert_allclose(np.array(dr.grad(r_d)), r_t.grad.numpy(), atol=1e-6, rtol=1e-4)


# (adjoint samples, tolerance): measured rel. errors at 1024 primal spp, seeds 11-13: 0.024 /
# 0.006 / 0.014 with the adjoint at 1024 too; with 256, seeds 11-15: up to 0.059
@pytest.mark.parametrize("spp_grad, tol", [(0, 0.06), (256, 0.12)])
def test_fit_step_gradient_matches_finite_difference(sphere, spp_grad, tol):
    """d loss / d (a coarse level) of the Dr.Jit fit step — render, photometric loss and TV
    prior, back through Mitsuba's adjoint, the clamp and the upsampling adjoint — against central
    finite differences with the primal seed held fixed (the autodiff pass draws its own
    samples, so the two are independent estimates: the tolerance covers that noise)."""
    from mitexture.config import FitConfig
    from mitexture.pipeline.fit_drjit import FitObjective
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    # at 256 spp (primal and adjoint) the errors reach 0.13: the gradient's own noise
    T, res, spp = 16, 32, 1024
    r = Renderer(sphere, gradient_envmap(16, 32) * 2.0, texture_res=T)
    cam = orbit_camera(20.0, 20.0, 3.0, width=res)
    cfg = FitConfig()
    cfg.render.spp, cfg.texture.res, cfg.texture.levels = spp, T, 3
    cfg.render.spp_grad = spp_grad  # fewer adjoint samples: noisier, still unbiased
    cfg.optim.tv_roughness = 0.03
    rng = np.random.default_rng(0)
    truth = {
        "albedo": (0.2 + 0.6 * rng.random((T, T, 3))).astype(np.float32),
        "roughness": np.full((T, T, 1), 0.3, np.float32),
        "metallic": np.full((T, T, 1), 0.0, np.float32),
    }
    target = torch.from_numpy(r.render_image(truth, cam, spp=512, seed=5))[None]
    tex = DrJitBitmapTexture(T, 3, material_skip=1, init_metallic=0.2)
    objective = FitObjective(cfg, r, tex, [cam], target)
    lvl = 1
    direction = {
        k: mi.Float(rng.random(dr.width(v)).astype(np.float32)) for k, v in tex.levels[lvl].items()
    }
    base = {k: mi.Float(dr.detach(v)) for k, v in tex.levels[lvl].items()}

    def loss_at(step: float) -> float:
        tex.set_level(lvl, {k: base[k] + step * direction[k] for k in base})
        with dr.suspend_grad():
            return float(objective.view_loss(tex.maps(), 0, seed=11)[0])

    tex.set_level(lvl, base)
    dr.backward(objective.view_loss(tex.maps(), 0, seed=11))
    tex.backward()
    ad = sum(float(dr.sum(g * direction[k])[0]) for k, g in tex.grads[lvl].items())
    h = 0.02
    fd = (loss_at(h) - loss_at(-h)) / (2 * h)
    rel = abs(ad - fd) / abs(fd)
    print(f"level {lvl}: autodiff {ad:.5f} finite difference {fd:.5f} rel. error {rel:.4f}")
    assert abs(fd) > 1e-3
    assert rel < tol


def test_a_torch_texture_takes_the_bridge_to_the_same_gradients(sphere):
    """fit's one step with a torch texture: its maps cross into Dr.Jit (``TorchMaps``) and
    ``dr.backward`` of the Dr.Jit loss lands in the torch pyramid's ``.grad``, as the Dr.Jit
    twin's own backward lands in its levels (the same maps at every level's resolution, the
    same samples: the same loss and gradients); a map that is not a function of the
    parameters crosses as a constant."""
    from mitexture.config import FitConfig
    from mitexture.pipeline.fit_drjit import FitObjective, TorchMaps
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    T = 16
    r = Renderer(sphere, gradient_envmap(16, 32) * 2.0, texture_res=T)
    cam = orbit_camera(20.0, 20.0, 3.0, width=24)
    cfg = FitConfig()
    cfg.render.spp, cfg.texture.res, cfg.optim.tv_roughness = 16, T, 0.03
    t, d = twin_textures(T, 3, 0, 0)
    target = torch.from_numpy(r.render_image(d.bake(), cam, spp=16, seed=5))[None] * 0.8
    ours, twin = FitObjective(cfg, r, t, [cam], target), FitObjective(cfg, r, d, [cam], target)
    assert isinstance(ours.source, TorchMaps) and twin.source is d
    losses = []
    for objective in (ours, twin):
        loss = objective.view_loss(objective.source.maps(), 0, seed=11)
        dr.backward(loss)
        objective.source.backward()
        losses.append(float(loss[0]))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    for lvl, p in enumerate(t.pyramid):
        ref = level_grads(d)[lvl]
        np.testing.assert_allclose(p.grad.numpy(), ref, rtol=1e-3, atol=1e-6 * np.abs(ref).max())

    class Partly(torch.nn.Module):
        res = T

        def __init__(self):
            super().__init__()
            self.rgb = torch.nn.Parameter(torch.full((3,), 0.5))

        def maps(self):
            return {
                "albedo": self.rgb.expand(T, T, 3).contiguous(),
                "roughness": torch.full((T, T, 1), 0.5),
                "metallic": torch.zeros(T, T, 1),
            }

    tex = Partly()
    maps = TorchMaps(tex).maps()
    assert not dr.grad_enabled(maps["roughness"]) and dr.grad_enabled(maps["albedo"])
    dr.backward(dr.sum(maps["albedo"].array) + dr.sum(maps["roughness"].array))
    np.testing.assert_allclose(tex.rgb.grad.numpy(), [T * T] * 3)


@pytest.mark.parametrize("h, w, c", [(1, 4, 3), (3, 8, 1), (8, 4, 2), (5, 12, 4), (16, 16, 3)])
def test_packet_upsampling_equals_the_per_element_one(h, w, c):
    """The doubling's packet path (widths divisible by 4) gives bit for bit what the
    one-lane-per-element path gives, edges included, and both equal torch's bilinear."""
    rng = np.random.default_rng(h * 100 + w * 10 + c)
    a = rng.normal(size=(h, w, c)).astype(np.float32)
    x = mi.Float(a.ravel())
    packets = np.array(drjit_ops._upsample2_packets(x, h, w, c))
    elements = np.array(drjit_ops._upsample2_elements(x, h, w, c))
    assert np.array_equal(packets, elements)
    ref = torch.nn.functional.interpolate(
        torch.from_numpy(a).permute(2, 0, 1)[None], size=(2 * h, 2 * w), mode="bilinear"
    )
    np.testing.assert_allclose(
        packets.reshape(2 * h, 2 * w, c), ref[0].permute(1, 2, 0).numpy(), atol=1e-6
    )


@pytest.mark.parametrize("h, w, c", [(1, 4, 3), (3, 8, 1), (8, 4, 2), (5, 12, 4), (16, 16, 3)])
def test_packet_adjoint_equals_the_per_element_one(h, w, c):
    """The doubling's backward pass on packets gives bit for bit the per-element one, edges
    included (the transpose property itself: test_resize_adjoint_is_the_transpose)."""
    rng = np.random.default_rng(h * 100 + w * 10 + c + 1)
    g = mi.Float(rng.normal(size=4 * h * w * c).astype(np.float32))
    packets = np.array(drjit_ops._upsample2_adjoint_packets(g, h, w, c))
    elements = np.array(drjit_ops._upsample2_adjoint_elements(g, h, w, c))
    assert np.array_equal(packets, elements)


def test_fit_steps_render_with_their_stages_samples_and_size(sphere):
    """With ``render.spp_start`` and ``render.res_start`` the objective renders each step's
    view with the samples and the image size of that step's stage (image and adjoint pass),
    as ``FitRenderConfig.stage_at`` lays them out, the same Monte Carlo seed as without
    stages, and compares it with the view area-averaged to that size."""
    from mitexture.config import FitConfig
    from mitexture.pipeline.fit_drjit import FitObjective
    from mitexture.pipeline.trainer import PhaseTimings
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    class Recording(Renderer):
        calls: list = []

        def render_drjit(self, maps, camera, *, spp=4, seed=0, spp_grad=0):
            self.calls.append((camera.width, camera.height, spp, spp_grad, seed))
            return super().render_drjit(maps, camera, spp=spp, seed=seed, spp_grad=spp_grad)

    T, steps = 8, 6
    r = Recording(sphere, gradient_envmap(16, 32), texture_res=T)
    cam = orbit_camera(20.0, 20.0, 3.0, width=16)
    cfg = FitConfig()
    cfg.texture.res, cfg.texture.levels, cfg.optim.steps = T, 1, steps
    cfg.render.spp, cfg.render.spp_grad, cfg.render.spp_start = 8, 4, 2
    cfg.render.res, cfg.render.res_start = 16, 0.5
    grey = {k: np.full((T, T, CHANNELS[k]), 0.5, np.float32) for k in MAPS}
    target = torch.from_numpy(r.render_image(grey, cam, spp=4))[None]
    objective = FitObjective(cfg, r, DrJitBitmapTexture(T, 1), [cam], target)
    timings = PhaseTimings(objective.phases)
    Recording.calls.clear()
    for step in range(steps):
        objective.compute(step, timings)
    assert [c[:4] for c in Recording.calls] == (
        [(8, 8, 2, 1)] * 2 + [(8, 8, 4, 2)] * 2 + [(16, 16, 8, 4)] * 2
    )
    assert [c[4] for c in Recording.calls] == [objective.view_at(s, 0)[1] for s in range(steps)]
    # the half-size stage's loss is against the view area-averaged to 8 px: each of its
    # pixels the mean of a 2 x 2 block of the 16 px view (premultiplied colour, coverage)
    small = target[0].numpy().reshape(8, 2, 8, 2, 4).mean(axis=(1, 3))
    _, views = objective.stage_views[0.5]
    assert np.allclose(np.asarray(views[0].value).reshape(small.shape), small, atol=1e-6)
