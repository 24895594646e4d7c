"""PGSD on tiny random Stable Diffusion components: the gradient's algebra, where it reaches,
what stays frozen, the camera encoder and the ablation switches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import perturbed

from mitexture.config import GuidanceConfig, TransferConfig, load_config
from mitexture.guidance.camera_encoder import CameraEncoder, camera_features
from mitexture.guidance.pgsd import PGSD, depth_condition, srgb_over_white
from mitexture.guidance.prompts import view_name
from mitexture.render.camera import orbit_camera

RES = 32  # the tiny model's image size


@pytest.fixture(autouse=True)
def _same_inputs_whatever_ran_before():
    """The tests draw their inputs from torch's global generator: seed it per test, so the
    inputs do not depend on which tests ran before (constructing PGSD does not reseed it)."""
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def renderer(sphere, grad_env):
    from mitexture.render.bridge import Renderer

    return Renderer(sphere, grad_env, texture_res=16)


def leaf_maps(seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "albedo": (0.2 + 0.6 * torch.rand(16, 16, 3, generator=g)).requires_grad_(True),
        "roughness": (0.3 + 0.4 * torch.rand(16, 16, 1, generator=g)).requires_grad_(True),
        "metallic": (0.1 + 0.5 * torch.rand(16, 16, 1, generator=g)).requires_grad_(True),
    }


def frame(renderer, maps, guidance, *, az=30.0, el=15.0):
    """Render one view, its normal condition and camera features, and encode the render."""
    from mitexture.pipeline.transfer import condition_map

    mesh = renderer.mesh
    cam = orbit_camera(az, el, 3.2 * mesh.radius, mesh.center, 40.0, RES)
    rgba = renderer.render(maps, cam, spp=2, seed=3)
    latents = guidance.encode(srgb_over_white(rgba))
    k = condition_map(renderer, cam, "normal")
    cond = guidance.condition_image(torch.from_numpy(k.transpose(2, 0, 1).copy())[None])
    feats = torch.from_numpy(camera_features(cam.to_world, mesh.center, mesh.radius))[None]
    return latents, cond, feats, view_name(az, el)


def gcfg(**kw) -> GuidanceConfig:
    c = GuidanceConfig(**kw)
    c.validate()
    return c


def test_zero_gradient_when_phi_is_psi_and_rho_is_zero(tiny_models, renderer):
    """eps_phi == eps_psi (same UNet) and rho's output is exactly zero at its start: the
    PGSD gradient, and with it every texture gradient, is exactly zero."""
    g = PGSD(tiny_models, tiny_models.unet, gcfg(phi="personalized"), "a photo of sks object")
    assert g.rho is not None and g.unet_phi is g.unet_psi
    maps = leaf_maps()
    latents, cond, feats, view = frame(renderer, maps, g)
    loss, info = g.loss(latents, cond, feats, view, 0, 10, torch.Generator().manual_seed(0))
    loss.backward()
    assert info.grad_norm == 0.0
    for k, m in maps.items():
        assert m.grad is not None, k
        assert torch.count_nonzero(m.grad) == 0, k


def test_gradient_reaches_every_map_and_matches_the_latent_gradient(tiny_models, renderer):
    psi = perturbed(tiny_models.unet)
    g = PGSD(tiny_models, psi, gcfg(), "a photo of sks object")
    maps = leaf_maps()
    latents, cond, feats, view = frame(renderer, maps, g)
    latents.retain_grad()
    gen = torch.Generator().manual_seed(0)
    loss, info = g.loss(latents, cond, feats, view, 0, 10, gen)
    loss.backward()
    # d loss / d z is the PGSD gradient w(t) (eps_psi - eps_phi), recomputed independently
    gen = torch.Generator().manual_seed(0)
    lo, hi = g.t_range(0, 10)
    t = torch.randint(lo, hi + 1, (1,), generator=gen)
    noise = torch.randn(latents.shape, generator=gen)
    ab = tiny_models.scheduler.alphas_cumprod[t].float()
    z_t = ab.sqrt() * latents.detach() + (1 - ab).sqrt() * noise
    text = g.text_for(view)
    with torch.no_grad():
        e_psi = g._unet(psi, z_t, t, text, cond)
        e_phi = g._unet(tiny_models.unet, z_t, t, text, cond, feats, phi=True)
    expect = (1 - ab) * (e_psi - e_phi)
    torch.testing.assert_close(latents.grad, expect, rtol=1e-5, atol=1e-7)
    assert info.grad_norm == pytest.approx(float(expect.norm()), rel=1e-5)
    for k, m in maps.items():
        assert torch.isfinite(m.grad).all(), k
        assert torch.count_nonzero(m.grad) > 0, k


def test_frozen_models_stay_bit_identical_and_rho_trains(tiny_models, renderer):
    psi = perturbed(tiny_models.unet)
    frozen = {
        "unet": tiny_models.unet,
        "psi": psi,
        "controlnet": tiny_models.controlnet,
        "vae": tiny_models.vae,
        "text_encoder": tiny_models.text_encoder,
    }
    before = {k: {n: p.clone() for n, p in m.state_dict().items()} for k, m in frozen.items()}
    g = PGSD(tiny_models, psi, gcfg(camera_lr=1e-2), "a photo of sks object")
    rho0 = {n: p.clone() for n, p in g.rho.state_dict().items()}
    maps = leaf_maps()
    opt = torch.optim.Adam(maps.values(), lr=0.05)
    for step in range(3):
        latents, cond, feats, view = frame(renderer, maps, g, az=40.0 * step)
        gen = torch.Generator().manual_seed(step)
        loss, _ = g.loss(latents, cond, feats, view, step, 3, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        loss_phi = g.update_phi(latents, cond, feats, view, gen)
        assert np.isfinite(loss_phi)
    for k, m in frozen.items():
        after = m.state_dict()
        assert after.keys() == before[k].keys(), k
        for n, p in after.items():
            assert torch.equal(p, before[k][n]), f"{k}.{n} changed"
        assert not any(p.requires_grad for p in m.parameters()), k
        assert getattr(m, "class_embedding", None) is None, k
    changed = [n for n, p in g.rho.state_dict().items() if not torch.equal(p, rho0[n])]
    assert "fc2.weight" in changed and "fc2.bias" in changed


def test_construction_leaves_the_global_rng_alone_and_is_seeded(tiny_models):
    """rho's (and the LoRA's) initial weights are a function of ``seed`` alone, and building
    PGSD draws nothing from the caller's random stream."""
    cfg = gcfg(lora=True)
    torch.manual_seed(123)
    state = torch.get_rng_state()
    gs = [PGSD(tiny_models, tiny_models.unet, cfg, "p", seed=s) for s in (7, 7, 8)]
    try:
        assert torch.equal(torch.get_rng_state(), state)
        torch.rand(1)  # a different global state must not matter either
        again = PGSD(tiny_models, tiny_models.unet, cfg, "p", seed=7)
        gs.append(again)
        for a, b in ((gs[0], gs[1]), (gs[0], again)):
            for n, x in a.rho.state_dict().items():
                assert torch.equal(x, b.rho.state_dict()[n]), n
            for x, y in zip(a.lora.parameters(), b.lora.parameters(), strict=True):
                assert torch.equal(x, y)
        assert not torch.equal(gs[0].rho.fc1.weight, gs[2].rho.fc1.weight)
    finally:
        for g in gs:
            g.lora.remove()  # the base UNet is shared by the whole test session


def test_a_nan_in_the_latents_stops_the_step_with_a_non_finite_norm(tiny_models):
    """One NaN texel gives NaN latents: the step raises (one line) with a non-finite
    grad_norm, and no gradient leaves it, even through the element-wise clip."""
    import math

    from mitexture.errors import MitextureError
    from mitexture.guidance.pgsd import NonFiniteGradient

    g = PGSD(tiny_models, perturbed(tiny_models.unet), gcfg(grad_clip=0.5), "a photo")
    z = torch.randn(1, tiny_models.latent_channels, 16, 16)
    z[0, 1, 3, 4] = float("nan")
    z.requires_grad_(True)
    with pytest.raises(NonFiniteGradient) as info:
        g.loss(z, None, torch.zeros(1, 16), "front", 4, 10, torch.Generator().manual_seed(0))
    err = info.value
    assert isinstance(err, MitextureError) and err.step == 4
    assert not math.isfinite(err.info.grad_norm)
    assert "\n" not in str(err) and "step 4" in str(err) and "latents" in str(err)
    assert z.grad is None
    # finite latents but a diverged eps_phi: the same stop, blamed on the predictions
    with torch.no_grad():
        g.rho.fc2.bias.fill_(float("inf"))
    z = torch.randn(1, tiny_models.latent_channels, 16, 16)
    with pytest.raises(NonFiniteGradient, match="predictions") as info:
        g.loss(z, None, torch.zeros(1, 16), "front", 0, 10, torch.Generator().manual_seed(0))
    assert not math.isfinite(info.value.info.grad_norm)


def test_camera_encoder_starts_at_zero_and_reaches_the_time_embedding(tiny_models):
    width = tiny_models.time_embed_dim
    assert width != 1280  # the tiny model: nothing may assume SD's width
    rho = CameraEncoder(width)
    x = torch.randn(4, 16)
    assert torch.count_nonzero(rho(x)) == 0
    torch.nn.init.normal_(rho.fc2.weight)
    g = PGSD(tiny_models, tiny_models.unet, gcfg(), "a photo of sks object")
    g.rho.load_state_dict(rho.state_dict())
    z = torch.randn(1, tiny_models.latent_channels, 16, 16)
    t = torch.tensor([500])
    text = g.text_for("front")
    e0 = g._unet(tiny_models.unet, z, t, text, None)
    e1 = g._unet(tiny_models.unet, z, t, text, None, x[:1], phi=True)
    assert (e1 - e0).abs().max() > 1e-4  # rho changes eps_phi ...
    e2 = g._unet(tiny_models.unet, z, t, text, None)
    assert torch.equal(e0, e2)  # ... only while it is attached


def test_a_frozen_camera_encoder_is_random_and_a_trained_one_starts_at_zero(tiny_models):
    """Only the output layer's start differs: zero for a rho to be trained (eps_phi starts as
    its UNet), torch's random default for a frozen one (else it would be no rho at all)."""
    x = torch.randn(4, 16)
    train = PGSD(tiny_models, tiny_models.unet, gcfg(), "p", seed=3)
    frozen = PGSD(tiny_models, tiny_models.unet, gcfg(camera_encoder="frozen"), "p", seed=3)
    assert torch.count_nonzero(train.rho(x)) == 0
    assert torch.count_nonzero(frozen.rho(x)) == frozen.rho(x).numel()
    assert torch.equal(train.rho.fc1.weight, frozen.rho.fc1.weight)
    assert all(p.requires_grad for p in train.rho.parameters())
    assert not any(p.requires_grad for p in frozen.rho.parameters())
    assert frozen.phi_optimizer is None
    # a perturbation of the time embedding of the order of the embedding's own spread
    t_emb = tiny_models.unet.time_embedding(tiny_models.unet.time_proj(torch.tensor([500.0])))
    ratio = float(frozen.rho(x).std() / t_emb.std())
    assert 0.01 < ratio < 10, ratio


def test_camera_features_are_scale_invariant():
    cam = orbit_camera(30, 20, 3.0, (1, 2, 3))
    big = orbit_camera(30, 20, 30.0, (10, 20, 30))
    a = camera_features(cam.to_world, (1, 2, 3), 1.0)
    b = camera_features(big.to_world, (10, 20, 30), 10.0)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_classifier_free_guidance_combines_two_passes(tiny_models):
    g = PGSD(tiny_models, tiny_models.unet, gcfg(cfg=7.5), "a photo of sks object")
    z = torch.randn(1, tiny_models.latent_channels, 16, 16)
    t = torch.tensor([300])
    with torch.no_grad():
        guided = g.predict(tiny_models.unet, z, t, "side", None, 7.5)
        c = g._unet(tiny_models.unet, z, t, g.text_for("side"), None)
        u = g._unet(tiny_models.unet, z, t, g.uncond, None)
    # one batched pass vs two single ones differ by float32 rounding (~2e-6 here), which
    # the scale amplifies up to 16-fold; a wrong formula is off by ~0.1 (|c - u| ~ 0.13)
    torch.testing.assert_close(guided, u + 7.5 * (c - u), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(guided, c)


def test_sds_uses_the_noise_and_the_weighting_is_one_minus_alpha_bar(tiny_models):
    g = PGSD(tiny_models, tiny_models.unet, gcfg(mode="sds"), "a photo of sks object")
    assert g.rho is None and g.phi_optimizer is None
    t = torch.tensor([10, 500, 970])
    ab = tiny_models.scheduler.alphas_cumprod[t]
    torch.testing.assert_close(g.weight(t), (1 - ab).float())
    z = torch.randn(1, tiny_models.latent_channels, 16, 16, requires_grad=True)
    gen = torch.Generator().manual_seed(5)
    loss, info = g.loss(z, None, None, "front", 0, 1, gen)
    loss.backward()
    gen = torch.Generator().manual_seed(5)
    lo, hi = g.t_range(0, 1)
    tt = torch.randint(lo, hi + 1, (1,), generator=gen)
    noise = torch.randn(z.shape, generator=gen)
    a = tiny_models.scheduler.alphas_cumprod[tt].float()
    with torch.no_grad():
        e = g._unet(
            tiny_models.unet, a.sqrt() * z + (1 - a).sqrt() * noise, tt, g.text_for("front"), None
        )
    torch.testing.assert_close(z.grad, (1 - a) * (e - noise), rtol=1e-5, atol=1e-7)


def test_timestep_range_and_annealing(tiny_models):
    g = PGSD(tiny_models, tiny_models.unet, gcfg(t_max_final=0.5), "p")
    assert g.t_range(0, 101) == (20, 980)
    assert g.t_range(100, 101) == (20, 500)
    lo, hi = g.t_range(50, 101)
    assert lo == 20 and 730 <= hi <= 750


def test_lora_is_only_on_in_eps_phi_and_trains(tiny_models, renderer):
    psi = perturbed(tiny_models.unet)
    g = PGSD(tiny_models, psi, gcfg(lora=True, camera_lr=1e-2), "a photo of sks object")
    try:
        _check_lora(g, tiny_models, renderer)
    finally:
        g.lora.remove()  # the base UNet is shared by the whole test session


def _check_lora(g, tiny_models, renderer):
    z = torch.randn(1, tiny_models.latent_channels, 16, 16)
    t = torch.tensor([400])
    text = g.text_for("front")
    with torch.no_grad():
        for p in g.lora.parameters():  # a non-zero adapter, to see where it acts
            p.add_(0.1)
        plain = tiny_models.unet(z, t, encoder_hidden_states=text).sample
        phi = g._unet(tiny_models.unet, z, t, text, None, torch.zeros(1, 16), phi=True)
        after = tiny_models.unet(z, t, encoder_hidden_states=text).sample
    assert (phi - plain).abs().max() > 1e-4
    assert torch.equal(plain, after)
    lora0 = [p.clone() for p in g.lora.parameters()]
    maps = leaf_maps()
    latents, cond, feats, view = frame(renderer, maps, g)
    g.update_phi(latents, cond, feats, view, torch.Generator().manual_seed(0))
    assert any(not torch.equal(a, b) for a, b in zip(lora0, g.lora.parameters(), strict=True))


def test_controlnet_sees_the_normal_map_convention(tiny_models, renderer):
    """The image handed to the ControlNet: camera-space normals, R = left, G = up,
    B = towards the viewer, background (0.5, 0.5, 1) — checked on the unit sphere."""
    seen = {}

    def hook(module, args, kwargs):
        seen["cond"] = kwargs["controlnet_cond"].detach().clone()

    h = tiny_models.controlnet.register_forward_pre_hook(hook, with_kwargs=True)
    try:
        g = PGSD(tiny_models, tiny_models.unet, gcfg(), "p")
        maps = leaf_maps()
        latents, cond, feats, view = frame(renderer, maps, g, az=0.0, el=0.0)
        g.loss(latents, cond, feats, view, 0, 1, torch.Generator().manual_seed(0))
    finally:
        h.remove()
    k = seen["cond"][0].permute(1, 2, 0).numpy()
    assert k.shape == (RES, RES, 3)
    c = RES // 2
    np.testing.assert_allclose(k[c, c], [0.5, 0.5, 1.0], atol=0.08)  # facing the viewer
    np.testing.assert_allclose(k[0, 0], [0.5, 0.5, 1.0], atol=1e-3)  # background
    # a point left of the centre (column < c) faces left: R > 0.5; above (row < c): G > 0.5
    left, top = k[c, c - 10], k[c - 10, c]
    assert left[0] > 0.75 and abs(left[1] - 0.5) < 0.1
    assert top[1] > 0.75 and abs(top[0] - 0.5) < 0.1


def test_depth_condition_is_bright_near_and_black_outside():
    depth = np.array([[1.0, 2.0], [4.0, 0.0]], np.float32)
    mask = np.array([[1.0, 1.0], [1.0, 0.0]], np.float32)
    d = depth_condition(depth, mask)
    assert d.shape == (2, 2, 3)
    assert d[0, 0, 0] > d[0, 1, 0] > d[1, 0, 0] > 0 and d[1, 1, 0] == 0
    assert d[0, 0, 0] == pytest.approx(1.0)


def test_srgb_over_white_composites_and_is_differentiable():
    rgba = torch.zeros(2, 2, 4)
    rgba[0, 0] = torch.tensor([0.18, 0.18, 0.18, 1.0])  # mid grey, opaque
    rgba[0, 1] = torch.tensor([0.0, 0.0, 0.0, 0.0])  # background
    rgba.requires_grad_(True)
    x = srgb_over_white(rgba)
    assert x.shape == (1, 3, 2, 2)
    assert x[0, :, 0, 0].sub(0.4613).abs().max() < 1e-3
    assert torch.equal(x[0, :, 0, 1], torch.ones(3))
    x.sum().backward()
    assert torch.isfinite(rgba.grad).all() and rgba.grad[0, 0, :3].abs().sum() > 0


def test_view_names():
    assert view_name(0, 10) == "front"
    assert view_name(90, 10) == view_name(-90, 10) == "side"
    assert view_name(180, 10) == view_name(-170, 0) == "back"
    assert view_name(30, 75) == "overhead"


def test_ablation_presets_load_and_differ():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs" / "ablations"
    names = sorted(p.stem for p in root.glob("*.yaml"))
    assert names == sorted(
        [
            "full",
            "no_controlnet",
            "depth_controlnet",
            "sds_cfg1",
            "sds_cfg100",
            "keep_lora",
            "personalized_phi",
            "cfg7_5",
            "frozen_camera_encoder",
        ]
    )
    cfgs = {n: load_config(TransferConfig, root / f"{n}.yaml") for n in names}
    assert not cfgs["no_controlnet"].model.use_controlnet
    assert cfgs["depth_controlnet"].model.condition == "depth"
    assert (cfgs["sds_cfg100"].guidance.mode, cfgs["sds_cfg100"].guidance.cfg) == ("sds", 100.0)
    assert cfgs["keep_lora"].guidance.lora and not cfgs["full"].guidance.lora
    assert cfgs["personalized_phi"].guidance.phi == "personalized"
    assert cfgs["cfg7_5"].guidance.cfg == 7.5
    assert cfgs["frozen_camera_encoder"].guidance.camera_encoder == "frozen"
    dumped = {n: repr(c) for n, c in cfgs.items()}
    assert len(set(dumped.values())) == len(names)  # every preset changes something


def test_shared_controlnet_pass_matches_separate_passes_under_mixed_guidance(tiny_models, renderer):
    """psi guided at 3, phi at 1: the one ControlNet pass (cond + uncond) serves both."""
    psi = perturbed(tiny_models.unet)
    g = PGSD(tiny_models, psi, gcfg(cfg=3.0, cfg_phi=1.0), "a photo of sks object")
    torch.nn.init.normal_(g.rho.fc2.weight, std=0.1)
    latents, cond, feats, view = frame(renderer, leaf_maps(), g)
    z = latents.detach().requires_grad_(True)
    loss, _ = g.loss(z, cond, feats, view, 0, 10, torch.Generator().manual_seed(2))
    loss.backward()
    gen = torch.Generator().manual_seed(2)
    lo, hi = g.t_range(0, 10)
    t = torch.randint(lo, hi + 1, (1,), generator=gen)
    noise = torch.randn(z.shape, generator=gen)
    with torch.no_grad():
        z_t = g.add_noise(z, noise, t)
        e_psi = g.predict(psi, z_t, t, view, cond, 3.0)
        e_phi = g.predict(tiny_models.unet, z_t, t, view, cond, 1.0, feats, phi=True)
    torch.testing.assert_close(z.grad, g.weight(t).view(-1, 1, 1, 1) * (e_psi - e_phi))
