"""The paper's ablation presets (configs/ablations/) compute what their rows say.

Each preset resolves to the diffusers backend, or stops in one line naming --model; it is
full.yaml with its row's change and nothing else; and on tiny random SD components, loaded
through the real loader, a distillation step of it shows the row's property. The expected
gradients come from an independent computation that calls diffusers' UNet2DConditionModel and
ControlNetModel directly (text through the tokenizer and text encoder, rho's offset added to
the UNet's time embedding by a forward hook, eps from v through the scheduler's own formula),
never from PGSD's helpers.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import perturbed, write_photos

from mitexture.cli import main
from mitexture.config import load_transfer_config, to_dict
from mitexture.guidance.prompts import view_prompt

ABLATIONS = Path(__file__).resolve().parents[1] / "configs" / "ablations"
PRESETS = sorted(p.stem for p in ABLATIONS.glob("*.yaml"))
PROMPT = "a photo of sks object"
RES = 32  # the tiny model's image size

# what each row changes in full.yaml (dotted keys -> value), and nothing else
ROWS = {
    "full": {},
    "sds_cfg1": {"guidance.mode": "sds"},
    "sds_cfg100": {"guidance.mode": "sds", "guidance.cfg": 100.0},
    "no_controlnet": {"model.controlnet": "none"},
    "depth_controlnet": {
        "model.controlnet": "lllyasviel/control_v11f1p_sd15_depth",
        "model.condition": "depth",
    },
    "keep_lora": {"guidance.lora": True},
    "personalized_phi": {"guidance.phi": "personalized"},
    "cfg7_5": {"guidance.cfg": 7.5},
    "frozen_camera_encoder": {"guidance.camera_encoder": "frozen"},
}


def flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


# --------------------------------------------------------------------------- without weights
def test_the_nine_presets_are_the_papers_rows():
    assert PRESETS == sorted(ROWS)


@pytest.mark.parametrize("preset", PRESETS)
def test_a_preset_is_full_with_its_rows_change_only(preset):
    full = flat(to_dict(load_transfer_config(ABLATIONS / "full.yaml")))
    cfg = flat(to_dict(load_transfer_config(ABLATIONS / f"{preset}.yaml")))
    diff = {k: cfg[k] for k in cfg if cfg[k] != full[k]}
    assert diff == ROWS[preset]


def test_full_is_the_papers_configuration():
    cfg = load_transfer_config(ABLATIONS / "full.yaml")
    assert cfg.model.resolved_backend == "diffusers"
    assert cfg.model.use_controlnet and cfg.model.condition == "normal"
    assert "normalbae" in cfg.model.controlnet
    g = cfg.guidance
    assert (g.mode, g.phi, g.camera_encoder, g.lora) == ("vsd", "base", "train", False)
    assert (g.cfg, g.cfg_phi, g.camera_lr) == (1.0, 1.0, 1e-4)
    assert cfg.texture.kind == "hashgrid"
    assert (cfg.hashgrid.lr_encoding, cfg.hashgrid.lr_mlp) == (0.01, 0.001)


@pytest.fixture
def photos_and_mesh(tmp_path_factory):
    from mitexture.testing.procedural import procedural_mesh, save_obj

    root = tmp_path_factory.mktemp("ablation_inputs")
    return write_photos(root / "photos"), save_obj(root / "vase.obj", procedural_mesh())


@pytest.mark.usefixtures("hub_offline")
@pytest.mark.parametrize("preset", PRESETS)
def test_without_model_a_preset_is_diffusers_and_stops_in_one_line(
    preset, photos_and_mesh, tmp_path, capsys, monkeypatch
):
    """No --model and no weights in the cache: the run resolves to Stable Diffusion and stops
    before writing anything, in one line naming --model. Forced onto the tiny backend, only
    sds_cfg1 (SDS means the same there) runs; every other row stops in one line too."""
    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    assert load_transfer_config(ABLATIONS / f"{preset}.yaml").model.resolved_backend == "diffusers"
    photos, mesh = photos_and_mesh
    out = tmp_path / "out"
    args = ["transfer", "--images", photos, "--mesh", mesh, "--out", out, "--quiet"]
    args = [str(a) for a in args] + ["--config", str(ABLATIONS / f"{preset}.yaml")]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--model" in err, err
    assert not out.exists()
    if preset == "sds_cfg1":
        cfg = load_transfer_config(ABLATIONS / "sds_cfg1.yaml", ["model.backend=tiny"])
        assert cfg.guidance.mode == "sds" and cfg.guidance.cfg == 1.0
        return
    assert main([*args, "--backend", "tiny"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--model" in err, err
    assert not out.exists()


# --------------------------------------------------------------------------- the independent side
def embed(models, text: str) -> torch.Tensor:
    """CLIP text embedding of ``text`` through the tokenizer and text encoder directly."""
    ids = models.tokenizer(
        [text], padding="max_length", max_length=77, truncation=True, return_tensors="pt"
    ).input_ids
    with torch.no_grad():
        return models.text_encoder(ids)[0]


def eps_direct(models, unet, z_t, t, text, cond, *, rho_offset=None) -> torch.Tensor:
    """One diffusers UNet call as epsilon: its ControlNet called directly on the same batch,
    rho's offset added to the output of the UNet's time embedding by a forward hook, v turned
    into eps with the scheduler's own x0 formula."""
    kwargs = {}
    if models.controlnet is not None and cond is not None:
        down, mid = models.controlnet(
            z_t, t, encoder_hidden_states=text, controlnet_cond=cond, return_dict=False
        )
        kwargs = {
            "down_block_additional_residuals": list(down),
            "mid_block_additional_residual": mid,
        }
    handle = None
    if rho_offset is not None:
        handle = unet.time_embedding.register_forward_hook(lambda m, i, out: out + rho_offset)
    try:
        with torch.no_grad():
            out = unet(z_t, t, encoder_hidden_states=text, **kwargs).sample.float()
    finally:
        if handle is not None:
            handle.remove()
    if models.scheduler.config.prediction_type == "v_prediction":
        x0 = models.scheduler.step(out, int(t[0]), z_t).pred_original_sample
        ab = models.scheduler.alphas_cumprod[t].float().view(-1, 1, 1, 1)
        out = (z_t - ab.sqrt() * x0) / (1 - ab).sqrt()
    return out


def expected_gradient(models, cfg, psi, phi, seen, *, lora=None) -> torch.Tensor:
    """w(t) (eps_psi - eps_phi) for the inputs a PGSD loss saw (``seen``, from
    :func:`distil_step`): t and the noise drawn as the loss draws them from its generator
    state, eps_psi guided at cfg, eps_phi the noise (SDS) or ``phi`` guided at cfg_phi with
    rho's offset on its conditional pass only (and ``lora`` switched on)."""
    g = cfg.guidance
    gen = torch.Generator().set_state(seen["gen_state"])
    lo, hi = round(g.t_min * 1000), min(999, round(g.t_max * 1000))
    t = torch.randint(lo, hi + 1, (1,), generator=gen)
    noise = torch.randn(seen["latents"].shape, generator=gen)
    ab = models.scheduler.alphas_cumprod[t].float().view(-1, 1, 1, 1)
    z_t = ab.sqrt() * seen["latents"] + (1 - ab).sqrt() * noise
    text_c = embed(models, view_prompt(PROMPT, seen["view"]))
    text_u = embed(models, "")
    cond = seen["cond"]

    def guided(unet, scale, offset=None):
        e_c = eps_direct(models, unet, z_t, t, text_c, cond, rho_offset=offset)
        if scale == 1.0:
            return e_c
        e_u = eps_direct(models, unet, z_t, t, text_u, cond)  # no prompt, no camera
        return e_u + scale * (e_c - e_u)

    e_psi = guided(psi, g.cfg)
    if g.mode == "sds":
        e_phi = noise
    else:
        if lora is not None:
            lora.enabled = True
        try:
            e_phi = guided(phi, g.cfg_phi, seen.get("rho_offset"))
        finally:
            if lora is not None:
                lora.enabled = False
    return (1 - ab) * (e_psi - e_phi)


def assert_close(actual, expected, rel=1e-4):
    err = float((actual - expected).norm())
    assert err <= rel * float(expected.norm()) + 1e-9, (err, float(expected.norm()))


def differ(a, b, rel=1e-2) -> bool:
    return float((a - b).norm()) > rel * float(b.norm())


# --------------------------------------------------------------------------- running the presets


@pytest.fixture(scope="module")
def renderer(sphere, grad_env):
    from mitexture.render.bridge import Renderer

    return Renderer(sphere, grad_env, texture_res=16)


def preset_run(preset, dirs, renderer, *sets, models=None):
    """(cfg, models, psi, Trainer, Distiller) of ``preset`` on the random SD folder at test
    size: the
    models loaded through the real loader (the random ControlNet standing in for the normal
    and the depth one), a perturbed copy of the base UNet as eps_psi."""
    from mitexture.pipeline.transfer import load_models, make_distillation

    overrides = [
        f"model.model={dirs['model']}",
        f"render.res={RES}",
        "render.spp=1",
        "render.forward_spp=2",
        "texture.res=16",
        "texture.levels=2",
        "hashgrid.log2_table=12",
        "optim.steps=4",
        *sets,
    ]
    cfg = load_transfer_config(ABLATIONS / f"{preset}.yaml", overrides)
    if cfg.model.use_controlnet:
        cfg = load_transfer_config(
            ABLATIONS / f"{preset}.yaml", [*overrides, f"model.controlnet={dirs['controlnet']}"]
        )
    assert cfg.model.resolved_backend == "diffusers"
    models = models or load_models(cfg)
    psi = perturbed(models.unet)
    trainer, dist = make_distillation(cfg, renderer, renderer.mesh, models, psi, PROMPT)
    return cfg, models, psi, trainer, dist


def distil_step(trainer, dist) -> dict:
    """One whole distillation step (``trainer.run_step(dist)``, texture and eps_phi updates);
    returns what its PGSD loss saw before eps_phi was updated (latents, condition, camera,
    view, generator state, rho's offset and the LoRA's state) and the gradient that reached
    the latents, with the step's record."""
    g = dist.guidance
    real = g.loss
    seen: dict = {}

    def loss(latents, cond, camera, view, step, steps, generator, timings=None):
        seen.update(
            latents=latents.detach().clone(),
            cond=None if cond is None else cond.detach().clone(),
            camera=camera.clone(),
            view=view,
            gen_state=generator.get_state(),
        )
        if g.rho is not None:
            with torch.no_grad():
                seen["rho_offset"] = g.rho(camera).detach().clone()
        if g.lora is not None:
            seen["lora"] = copy.deepcopy(g.lora.state_dict())
        latents.register_hook(lambda grad: seen.__setitem__("grad", grad.detach().clone()))
        return real(latents, cond, camera, view, step, steps, generator, timings)

    g.loss = loss
    try:
        seen["record"] = trainer.run_step(dist)
    finally:
        del g.loss
    return seen


@pytest.mark.parametrize("preset", ["full", "no_controlnet", "depth_controlnet", "cfg7_5"])
def test_the_step_gradient_is_the_independent_vsd_gradient(preset, tiny_sd_dirs, renderer):
    """VSD rows whose eps_phi is the base model + rho: the gradient at the latents of two
    whole steps is w(t) (eps_psi - eps_phi) computed by calling diffusers directly. rho is
    made non-zero first, so its hook (conditional half only) is what is checked; cfg7_5 runs
    eps_psi's two passes through one shared ControlNet pass that eps_phi's one pass slices."""
    cfg, models, psi, trainer, dist = preset_run(preset, tiny_sd_dirs, renderer)
    assert (models.controlnet is None) == (preset == "no_controlnet")
    with torch.no_grad():
        torch.nn.init.normal_(dist.guidance.rho.fc2.weight, std=0.1)
    for _ in range(2):
        seen = distil_step(trainer, dist)
        assert torch.count_nonzero(seen["rho_offset"]) > 0
        assert_close(seen["grad"], expected_gradient(models, cfg, psi, models.unet, seen))


def test_full_optimises_the_hash_grid_field_at_the_papers_rates(tiny_sd_dirs, renderer):
    from mitexture.texture.hashgrid import HashGridTexture

    cfg, models, psi, trainer, dist = preset_run("full", tiny_sd_dirs, renderer)
    assert isinstance(dist.texture, HashGridTexture)
    table, mlp = trainer.optimizer.param_groups
    assert table["params"] == [dist.texture.table] and table["base_lr"] == 0.01
    assert mlp["base_lr"] == 0.001
    before = [p.detach().clone() for p in dist.texture.parameters()]
    rho0 = copy.deepcopy(dist.guidance.rho.state_dict())
    for _ in range(3):
        trainer.run_step(dist)
    assert any(
        not torch.equal(a, b) for a, b in zip(before, dist.texture.parameters(), strict=True)
    )
    assert not torch.equal(rho0["fc2.weight"], dist.guidance.rho.fc2.weight)  # rho trains


def test_t_max_final_anneals_the_distillers_timesteps(tiny_sd_dirs, renderer):
    """guidance.t_max_final is wired: each step draws t below t_max annealed linearly over
    optim.steps, rho's updates keep the whole range."""
    from mitexture.guidance.pgsd import PGSD

    cfg, models, psi, trainer, dist = preset_run(
        "full", tiny_sd_dirs, renderer, "guidance.t_max_final=0.1"
    )
    calls = []
    real = PGSD.t_range

    def spy(self, step, steps):
        calls.append((step, steps))
        return real(self, step, steps)

    dist.guidance.t_range = spy.__get__(dist.guidance)
    records = [trainer.run_step(dist) for _ in range(cfg.optim.steps)]
    assert calls == [(s, cfg.optim.steps) for s in range(cfg.optim.steps)]
    assert dist.guidance.t_range(cfg.optim.steps - 1, cfg.optim.steps) == (20, 100)
    assert records[-1]["t"] <= 100


def test_sds_rows_are_w_times_eps_psi_minus_the_noise_and_vsd_differs(tiny_sd_dirs, renderer):
    """SDS at CFG 1 and 100: the latent gradient is w(t) (eps_psi - eps), eps the noise of
    the step; no camera encoder. VSD (full) on the same render, t and noise differs."""
    grads = {}
    for preset in ("sds_cfg1", "sds_cfg100"):
        cfg, models, psi, trainer, dist = preset_run(preset, tiny_sd_dirs, renderer)
        assert dist.guidance.rho is None and dist.guidance.phi_optimizer is None
        seen = distil_step(trainer, dist)
        assert_close(seen["grad"], expected_gradient(models, cfg, psi, None, seen))
        grads[preset] = seen
    # the full row with the same eps_psi on the same inputs
    cfg, models, psi, trainer, dist = preset_run("full", tiny_sd_dirs, renderer)
    seen = grads["sds_cfg1"]
    vsd = expected_gradient(models, cfg, psi, models.unet, {**seen, "rho_offset": None})
    assert differ(vsd, seen["grad"])
    assert differ(grads["sds_cfg100"]["grad"], seen["grad"])


def test_personalized_phi_gives_a_zero_gradient_at_step_0(tiny_sd_dirs, renderer):
    """eps_phi is the personalised UNet and rho starts at zero: eps_psi == eps_phi, so the
    first step's gradient is exactly zero and the texture does not move; once rho has
    trained, it is not."""
    cfg, models, psi, trainer, dist = preset_run("personalized_phi", tiny_sd_dirs, renderer)
    assert dist.guidance.unet_phi is dist.guidance.unet_psi
    before = [p.detach().clone() for p in dist.texture.parameters()]
    seen = distil_step(trainer, dist)
    assert seen["record"]["grad_norm"] == 0.0 and torch.count_nonzero(seen["grad"]) == 0
    assert torch.count_nonzero(expected_gradient(models, cfg, psi, psi, seen)) == 0
    assert all(torch.equal(a, b) for a, b in zip(before, dist.texture.parameters(), strict=True))
    seen = distil_step(trainer, dist)
    assert seen["record"]["grad_norm"] > 0
    assert_close(seen["grad"], expected_gradient(models, cfg, psi, psi, seen))


def test_frozen_rho_is_random_fixed_and_changes_the_gradient(tiny_sd_dirs, renderer):
    """The frozen encoder is non-zero, unchanged by the steps (nothing of eps_phi trains),
    its offset reaches the UNet as computed independently, and the gradient differs from
    that of no camera encoder on the same render, t and noise."""
    cfg, models, psi, trainer, dist = preset_run("frozen_camera_encoder", tiny_sd_dirs, renderer)
    g = dist.guidance
    assert g.phi_optimizer is None and not any(p.requires_grad for p in g.rho.parameters())
    rho0 = copy.deepcopy(g.rho.state_dict())
    assert torch.count_nonzero(rho0["fc2.weight"]) > 0
    for _ in range(2):
        seen = distil_step(trainer, dist)
        assert torch.count_nonzero(seen["rho_offset"]) > 0
        assert_close(seen["grad"], expected_gradient(models, cfg, psi, models.unet, seen))
        assert np.isnan(seen["record"]["loss_phi"])
    for k, v in g.rho.state_dict().items():
        assert torch.equal(v, rho0[k]), k
    no_rho = expected_gradient(models, cfg, psi, models.unet, {**seen, "rho_offset": None})
    assert differ(seen["grad"], no_rho)
    # and camera_encoder none computes exactly that on the same inputs
    from mitexture.guidance.pgsd import PGSD

    none = PGSD(models, psi, dataclasses.replace(cfg.guidance, camera_encoder="none"), PROMPT)
    assert none.rho is None
    z = seen["latents"].clone().requires_grad_(True)
    gen = torch.Generator().set_state(seen["gen_state"])
    loss, _ = none.loss(z, seen["cond"], seen["camera"], seen["view"], 1, cfg.optim.steps, gen)
    loss.backward()
    assert_close(z.grad, no_rho)


def test_keep_lora_changes_eps_phi_after_an_update(tiny_sd_dirs, renderer):
    """The LoRA starts as the plain model (its up-projections at zero); one step's update
    moves it, after which eps_phi (LoRA on) differs from the plain UNet on the same inputs,
    and the gradient matches the independent computation with the LoRA on."""
    cfg, models, psi, trainer, dist = preset_run("keep_lora", tiny_sd_dirs, renderer)
    g = dist.guidance
    try:
        z = torch.randn(1, models.latent_channels, 16, 16)
        t = torch.tensor([400])
        text = embed(models, PROMPT)

        def plain_and_lora():
            plain = eps_direct(models, models.unet, z, t, text, None)
            g.lora.enabled = True
            try:
                on = eps_direct(models, models.unet, z, t, text, None)
            finally:
                g.lora.enabled = False
            return plain, on

        plain, on = plain_and_lora()
        assert torch.equal(plain, on)
        for step in range(2):
            seen = distil_step(trainer, dist)
            lora_now = copy.deepcopy(g.lora.state_dict())
            g.lora.load_state_dict(seen["lora"])  # the LoRA the loss saw
            expected = expected_gradient(models, cfg, psi, models.unet, seen, lora=g.lora)
            g.lora.load_state_dict(lora_now)
            assert_close(seen["grad"], expected)
            plain2, on2 = plain_and_lora()
            assert torch.equal(plain2, plain)  # the base UNet itself never changes
            assert differ(on2, plain, rel=1e-6), step
    finally:
        g.lora.remove()


def test_cfg7_5_guides_eps_psi_only_and_phi_s_unconditional_pass_has_no_camera(
    tiny_sd_dirs, renderer
):
    cfg, models, psi, trainer, dist = preset_run("cfg7_5", tiny_sd_dirs, renderer)
    assert (cfg.guidance.cfg, cfg.guidance.cfg_phi) == (7.5, 1.0)
    # phi guided too (a user's choice): its unconditional pass sees no prompt and no camera
    cfg, models, psi, trainer, dist = preset_run(
        "cfg7_5", tiny_sd_dirs, renderer, "guidance.cfg_phi=3"
    )
    with torch.no_grad():
        torch.nn.init.normal_(dist.guidance.rho.fc2.weight, std=0.1)
        torch.nn.init.normal_(dist.guidance.rho.fc2.bias, std=0.1)  # rho(anything) != 0
    seen = distil_step(trainer, dist)
    assert_close(seen["grad"], expected_gradient(models, cfg, psi, models.unet, seen))


def sphere_depth(camera, radius: float = 1.0, sub: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(distance along the rays to the sphere at the origin, averaged over each pixel as the
    box-filtered depth AOV is; the discriminant at the pixel centre: > 0 inside the
    silhouette), by ray-sphere intersection on ``sub`` x ``sub`` rays per pixel. A sphere
    seen from its centre line is symmetric about the image centre, so the image axes' signs
    do not matter."""
    h, w = camera.height, camera.width
    tan_x = np.tan(np.radians(camera.fov_x_deg) / 2)
    dist = float(np.linalg.norm(np.asarray(camera.to_world)[:3, 3]))

    def trace(offset_x, offset_y):
        x = (2 * (np.arange(w) + offset_x) / w - 1) * tan_x
        y = (2 * (np.arange(h) + offset_y) / h - 1) * tan_x * h / w
        xx, yy = np.meshgrid(x, y)
        cos = 1 / np.sqrt(xx**2 + yy**2 + 1)
        disc = radius**2 - dist**2 * (1 - cos**2)
        return dist * cos - np.sqrt(np.maximum(disc, 0)), disc

    offsets = (np.arange(sub) + 0.5) / sub
    depth = np.mean([trace(ox, oy)[0] for ox in offsets for oy in offsets], axis=0)
    return depth, trace(0.5, 0.5)[1]


def test_the_depth_preset_feeds_inverse_depth_to_the_depth_controlnet(tiny_sd_dirs, renderer):
    """What the ControlNet named by the depth preset receives is the rendered inverse depth:
    an increasing affine function of 1 / distance (computed by ray-sphere intersection; to
    the faceting of the test sphere), brightest at the nearest point, equal channels, black
    off the object; exactly MiDaS-style normalised disparity of the step's depth AOV."""
    from mitexture.pipeline.transfer import sample_camera

    cfg, models, psi, trainer, dist = preset_run("depth_controlnet", tiny_sd_dirs, renderer)
    assert cfg.model.condition == "depth"
    assert models.controlnet_path == Path(tiny_sd_dirs["controlnet"]).resolve()
    fed = []
    hook = models.controlnet.register_forward_pre_hook(
        lambda m, args, kw: fed.append(kw["controlnet_cond"].detach().clone()), with_kwargs=True
    )
    try:
        seen = distil_step(trainer, dist)
    finally:
        hook.remove()
    assert_close(seen["grad"], expected_gradient(models, cfg, psi, models.unet, seen))
    k = fed[0][0].permute(1, 2, 0).numpy()
    assert k.shape == (RES, RES, 3)
    np.testing.assert_array_equal(k[..., 0], k[..., 1])
    np.testing.assert_array_equal(k[..., 0], k[..., 2])
    camera = sample_camera(cfg, renderer.mesh, 0, RES)[0]
    depth, disc = sphere_depth(camera, renderer.mesh.radius)
    inner, outside = disc > 0.5, disc < -0.5  # pixels clear of the silhouette's edge
    assert inner.sum() > 100 and outside.sum() > 20
    aov = renderer.render_aov(camera, spp=4, seed=0)  # the step's own depth AOV
    np.testing.assert_allclose(aov["depth"][inner], depth[inner], rtol=0.02)  # ray distance
    a = np.stack([np.ones(inner.sum()), 1 / depth[inner]], 1)
    coef, *_ = np.linalg.lstsq(a, k[..., 0][inner], rcond=None)
    residual = np.abs(a @ coef - k[..., 0][inner]).max()
    assert coef[1] > 0 and residual < 0.05, (coef, residual)  # affine in 1 / depth, near bright
    assert k[..., 0][inner].max() == pytest.approx(1.0, abs=0.02)
    assert np.all(k[outside] == 0)
    fg = aov["mask"] > 0.5
    disparity = 1 / np.maximum(aov["depth"], 1e-6)
    lo, hi = disparity[fg].min(), disparity[fg].max()
    expected = np.where(fg, 0.1 + 0.9 * (disparity - lo) / (hi - lo), 0) * aov["mask"]
    np.testing.assert_allclose(k[..., 0], expected, atol=1e-5)


def test_the_v_prediction_branch(tiny_sd_dirs, tiny_models, renderer):
    """A v-prediction model: the SDS gradient uses eps recovered from v by the scheduler's
    own x0 formula; and a denoiser that predicts the true v (the scheduler's get_velocity)
    gives eps equal to the noise, hence a zero SDS gradient."""
    from diffusers import DDPMScheduler

    from mitexture.guidance.pgsd import PGSD

    vsched = DDPMScheduler.from_config(tiny_models.scheduler.config, prediction_type="v_prediction")
    models = dataclasses.replace(tiny_models, scheduler=vsched)
    cfg, _, psi, trainer, dist = preset_run("sds_cfg1", tiny_sd_dirs, renderer, models=models)
    seen = distil_step(trainer, dist)
    assert_close(seen["grad"], expected_gradient(models, cfg, psi, None, seen))

    class TrueVelocity(torch.nn.Module):
        """Predicts the v of the one (z0, noise) pair it is told."""

        def forward(self, z_t, t, encoder_hidden_states=None, return_dict=True, **kw):
            return (vsched.get_velocity(self.z0, self.noise, t),)

    oracle = TrueVelocity()
    g = PGSD(models, oracle, dataclasses.replace(cfg.guidance, view_prompts=False), PROMPT)
    z0 = torch.randn(1, models.latent_channels, 16, 16, requires_grad=True)
    draws = torch.Generator().manual_seed(3)  # the loss's draws: t, then the noise
    torch.randint(20, 981, (1,), generator=draws)
    oracle.z0, oracle.noise = z0.detach(), torch.randn(z0.shape, generator=draws)
    loss, info = g.loss(z0, None, None, "front", 0, 1, torch.Generator().manual_seed(3))
    loss.backward()
    assert info.grad_norm < 1e-4 * float(oracle.noise.norm())
    assert float(z0.grad.abs().max()) < 1e-5
