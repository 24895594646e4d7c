"""The tiny backend: a pixel-space prior trained on the photos, distilled through PGSD."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import write_photos

from mitexture.assets.photos import Photos, load_photos
from mitexture.cli import main
from mitexture.config import GuidanceConfig, TinyConfig
from mitexture.guidance import tiny
from mitexture.guidance.pgsd import PGSD
from mitexture.pipeline.run_folder import load_state
from mitexture.testing.procedural import procedural_mesh, save_obj

SMALL = TinyConfig(size=16, channels=[8, 16], steps=40, batch=8, lr=3e-3, photo_res=48)


def two_tone_photos():
    """One photo: a red square object on white, a green stripe inside it."""
    img = np.ones((60, 80, 3), np.float32)
    mask = np.zeros((60, 80), np.float32)
    mask[10:50, 20:60] = 1.0
    img[10:50, 20:60] = [0.8, 0.1, 0.1]
    img[28:32, 20:60] = [0.1, 0.8, 0.1]
    return Photos([img], [mask], [])


def test_patches_lie_on_the_object():
    sampler = tiny.PatchSampler(two_tone_photos(), size=16, photo_res=48, min_fg=0.95)
    p = sampler.sample(64, torch.Generator().manual_seed(0))
    assert p.shape == (64, 3, 16, 16)
    white = (p > 0.9).all(1).float().mean((1, 2))  # the background is pure white
    assert white.max() < 0.06


def test_the_batched_sampler_draws_whole_crops_of_the_foreground_at_every_scale():
    """The one-gather sampler must give what slicing would: each patch a contiguous crop (or
    its mirror) of one scaled photo, lying on the foreground, with every scale, both photos
    and both flips drawn."""
    h, w = 40, 56
    img = np.ones((h, w, 3), np.float32)
    mask = np.zeros((h, w), np.float32)
    mask[4:36, 4:52] = 1.0
    # photo 0: a horizontal ramp in red, a vertical one in green; photo 1: blue
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img[..., 0], img[..., 1] = xx / w, yy / h
    img[..., 2] = 0.5
    other = img.copy()
    other[..., 2] = 0.0
    photos = Photos([img, other], [mask, mask], [])
    sampler = tiny.PatchSampler(photos, size=8, photo_res=32, scales=(0.8, 1.25), min_fg=0.95)
    p = (sampler.sample(400, torch.Generator().manual_seed(0)) + 1) / 2
    assert p.shape == (400, 3, 8, 8)
    red, green, blue = p[:, 0], p[:, 1], p[:, 2]
    # one row of red is the same ramp in every row, one column of green likewise: one crop
    torch.testing.assert_close(red, red[:, :1].expand_as(red))
    torch.testing.assert_close(green, green[:, :, :1].expand_as(green))
    assert ((green[:, 1:] - green[:, :-1]) > 0).all()  # top to bottom, never flipped in y
    dx = (red[:, :, 1:] - red[:, :, :-1]).mean((1, 2))
    assert (dx > 0).any() and (dx < 0).any()  # flipped in x and not
    # the step of the ramp tells the scale (0.8 -> wider steps than 1.25)
    steps = dx.abs()
    assert steps.max() > 1.4 * steps.min()
    assert (blue.flatten(1).std(1) < 1e-6).all() and set(
        blue[:, 0, 0].round(decimals=2).tolist()
    ) == {0.0, 0.5}
    # on the foreground only: the white background has red = green = blue = 1
    assert (p < 0.999).any(1).float().mean() == 1.0


def test_foreground_crops_follow_the_alpha_and_carry_gradients():
    img = torch.rand(1, 3, 40, 40, requires_grad=True)
    alpha = torch.zeros(40, 40)
    alpha[5:25, 10:30] = 1.0
    crops = tiny.foreground_crops(img, alpha, 8, 6, torch.Generator().manual_seed(1))
    assert crops.shape == (6, 3, 8, 8)
    crops.sum().backward()
    assert (img.grad[0, 0][alpha == 0] == 0).all() and img.grad.sum() > 0


def test_the_prior_learns_the_photo_patches():
    photos = two_tone_photos()
    unet, losses = tiny.train_tiny_prior(photos, SMALL, seed=0, progress=False)
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    assert not any(p.requires_grad for p in unet.parameters())


def test_phi_copy_starts_equal_to_psi_so_the_first_gradient_is_zero():
    unet = tiny.build_unet(16, [8, 16], seed=0).eval().requires_grad_(False)
    models = tiny.tiny_models(unet)
    assert models.image_size == 16 and models.vae_scale_factor == 1
    g = PGSD(models, unet, GuidanceConfig(phi="copy", view_prompts=False), "")
    assert g.unet_phi is not unet and all(p.requires_grad for p in g.unet_phi.parameters())
    x = torch.rand(4, 3, 16, 16, requires_grad=True)
    z = g.encode(x)
    torch.testing.assert_close(z, x * 2 - 1)  # pixel space
    feats = torch.zeros(4, 16)
    loss, info = g.loss(z, None, feats, "plain", 0, 10, torch.Generator().manual_seed(0))
    loss.backward()
    assert info.grad_norm == 0.0 and torch.count_nonzero(x.grad) == 0
    before = [p.clone() for p in g.unet_phi.parameters()]
    g.update_phi(z, None, feats, "plain", torch.Generator().manual_seed(1))
    assert any(not torch.equal(a, b) for a, b in zip(before, g.unet_phi.parameters(), strict=True))
    # eps_phi moved, so the next gradient is not zero; eps_psi itself never changes
    z2 = g.encode(x.detach().requires_grad_(True))
    _, info2 = g.loss(z2, None, feats, "plain", 1, 10, torch.Generator().manual_seed(0))
    assert info2.grad_norm > 0
    assert all(not p.requires_grad for p in unet.parameters())


def test_phi_patches_trains_eps_phi_on_the_first_patches_only():
    """guidance.phi_patches k: eps_phi's update is the update on the first k latents (their
    cameras with them), the rest of the step's crops left out."""
    unet = tiny.build_unet(16, [8, 16], seed=0).eval().requires_grad_(False)
    models = tiny.tiny_models(unet)
    z = torch.rand(4, 3, 16, 16) * 2 - 1
    feats = torch.randn(4, 16)
    after = []
    for k, zz, ff in ((2, z, feats), (0, z[:2], feats[:2]), (0, z, feats)):
        g = PGSD(models, unet, GuidanceConfig(phi="copy", view_prompts=False, phi_patches=k), "")
        g.update_phi(zz, None, ff, "plain", torch.Generator().manual_seed(1))
        after.append(torch.cat([p.detach().flatten() for p in g.phi_params]))
    torch.testing.assert_close(after[0], after[1], rtol=0, atol=0)
    assert not torch.equal(after[0], after[2])  # all four patches train it otherwise


def test_transfer_without_a_model_uses_the_tiny_backend(tmp_path, monkeypatch, capsys):

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    photos = write_photos(tmp_path / "photos", size=(72, 80))
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())
    args = [
        "transfer", "--images", photos, "--mesh", mesh, "--out", tmp_path / "r",
        "--steps", "3", "--res", "48", "--texture-res", "32", "--quiet",
        "--set", "tiny.size=16", "--set", "tiny.channels=[8, 16]", "--set", "tiny.steps=5",
        "--set", "tiny.photo_res=40", "--set", "texture.levels=2",
        "--set", "render.views_res=48", "--set", "render.views_spp=4",
    ]  # fmt: skip
    args = [str(a) for a in args]
    assert main(args) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["backend"] == "tiny" and m["controlnet"] is None
    assert m["personalize"]["steps_trained"] == 5 and not m["personalize"]["cached"]
    assert m["timings"]["steps"] == 3
    cfg = (tmp_path / "r" / "config.yaml").read_text()
    assert "phi: copy" in cfg and "patches: 8" in cfg  # the tiny defaults were applied
    state = load_state(tmp_path / "r" / "checkpoints" / "state.pt")
    assert state["guidance"]["phi"] is not None
    capsys.readouterr()
    args[args.index(str(tmp_path / "r"))] = str(tmp_path / "r2")
    assert main(args) == 0
    m2 = json.loads((tmp_path / "r2" / "metrics.json").read_text())
    assert (
        m2["personalize"]["cached"]
        and m2["personalize"]["cache_key"] == m["personalize"]["cache_key"]
    )


def test_the_tiny_backend_honours_the_personalisation_steps(tmp_path, monkeypatch, capsys):
    """--personalize-steps (transfer) and --steps (personalize) are the tiny prior's training
    steps; 0 cannot train a prior and is refused in one line."""
    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    photos = write_photos(tmp_path / "photos", size=(72, 80))
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())
    small = [
        "--set", "tiny.size=16", "--set", "tiny.channels=[8, 16]", "--set", "tiny.photo_res=40",
    ]  # fmt: skip
    transfer = [
        "transfer", "--images", photos, "--mesh", mesh, "--out", tmp_path / "r",
        "--steps", "1", "--res", "48", "--texture-res", "32", "--quiet", *small,
        "--set", "texture.levels=2", "--set", "render.views_res=32", "--set", "render.views_spp=2",
    ]  # fmt: skip
    assert main([str(a) for a in [*transfer, "--personalize-steps", "6"]]) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["personalize"]["steps_trained"] == 6
    assert main(["personalize", "--images", str(photos), "--steps", "4", "--quiet", *small]) == 0
    assert "trained 4 steps" in capsys.readouterr().out
    transfer[transfer.index(tmp_path / "r")] = tmp_path / "r0"
    assert main([str(a) for a in [*transfer, "--personalize-steps", "0"]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tiny backend" in err
    assert not (tmp_path / "r0").exists()


def test_tiny_config_errors():
    from mitexture.config import load_transfer_config
    from mitexture.errors import MitextureError

    with pytest.raises(MitextureError, match="tiny.size"):
        load_transfer_config(None, ["tiny.size=30", "tiny.channels=[8, 16, 32]"])
    with pytest.raises(MitextureError, match="model.controlnet=none"):
        load_transfer_config(None, ["model.model=x", "guidance.patches=4"])
    assert load_transfer_config(None, []).model.resolved_backend == "tiny"
    assert load_transfer_config(None, ["model.model=x"]).guidance.patches == 0


def test_load_photos_helper_shapes(tmp_path):
    ph = load_photos(write_photos(tmp_path / "p", n=2))
    assert len(ph) == 2 and ph.images[0].shape[2] == 3


def test_tiny_transfer_resumes_exactly(tmp_path, monkeypatch, kill_at, restore_threads):
    """A tiny-backend run killed past the warm-up resumes to the uninterrupted result
    (eps_phi's copy and its optimiser are part of the checkpoint), to a tolerance far below
    how far the texture moved after the kill."""
    from conftest import assert_resumed_like_whole, state_maps

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    photos = write_photos(tmp_path / "photos", size=(72, 80))
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())

    def args(out, *extra):
        a = [
            "transfer", "--images", photos, "--mesh", mesh, "--out", out,
            "--steps", "12", "--res", "48", "--texture-res", "32", "--quiet",
            "--set", "tiny.size=16", "--set", "tiny.channels=[8, 16]", "--set", "tiny.steps=3",
            "--set", "tiny.photo_res=40", "--set", "texture.levels=2",
            "--set", "render.views_res=32", "--set", "render.views_spp=2",
            "--set", "optim.checkpoint_every=6", "--set", "optim.warmup=2",
            # one render thread: the gradient's scatter-adds then sum in one order, so the
            # uninterrupted run is a single reference to compare with (with two, their
            # order, and so the last bits of every step, vary from run to run)
            "--set", "render.threads=1", *extra,
        ]  # fmt: skip
        return [str(x) for x in a]

    assert main(args(tmp_path / "full")) == 0
    kill_at(9)  # past the 2-step warm-up and the checkpoint at 6
    assert main(args(tmp_path / "cut")) == 130
    kill_at(None)
    at_kill = state_maps(tmp_path / "cut")
    assert main(args(tmp_path / "cut", "--resume")) == 0
    assert_resumed_like_whole(
        state_maps(tmp_path / "cut"), state_maps(tmp_path / "full"), at_kill, rel=1e-2
    )
    a = load_state(tmp_path / "full" / "checkpoints" / "state.pt")
    b = load_state(tmp_path / "cut" / "checkpoints" / "state.pt")
    assert b["step"] == 12 and [c["t"] for c in b["curve"]] == [c["t"] for c in a["curve"]]
    for k in a["guidance"]["phi"]:  # the renders it trains on carry the same tiny noise
        torch.testing.assert_close(
            a["guidance"]["phi"][k], b["guidance"]["phi"][k], rtol=1e-3, atol=1e-6
        )


def test_colour_anchor_gradient_is_the_mean_error_on_every_foreground_pixel():
    from mitexture.pipeline.transfer import colour_anchor_loss

    g = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, 12, 10, generator=g, dtype=torch.float64, requires_grad=True)
    alpha = torch.zeros(12, 10, dtype=torch.float64)
    alpha[2:9, 3:8] = 1.0
    target = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    loss, err = colour_anchor_loss(image, alpha, target)
    loss.backward()
    fg = alpha > 0.5
    mean = image.detach()[0][:, fg].mean(1)
    assert torch.isclose(loss, fg.sum() * ((mean - target) ** 2).sum())
    assert err == pytest.approx(float((mean - target).norm()))
    expect = 2 * (mean - target)
    assert torch.allclose(image.grad[0][:, fg], expect[:, None].expand(-1, int(fg.sum())))
    assert (image.grad[0][:, ~fg] == 0).all()
    # against central finite differences at one foreground pixel
    h = 1e-6
    for c in range(3):
        p = image.detach().clone()
        p[0, c, 4, 5] += h
        m = image.detach().clone()
        m[0, c, 4, 5] -= h
        fd = (colour_anchor_loss(p, alpha, target)[0] - colour_anchor_loss(m, alpha, target)[0]) / (
            2 * h
        )
        assert abs(float(fd) - float(image.grad[0, c, 4, 5])) < 1e-6


def test_level_lr_slows_the_fine_levels_of_the_pyramid():
    from mitexture.config import load_transfer_config
    from mitexture.errors import MitextureError
    from mitexture.pipeline.trainer import make_optimizer
    from mitexture.texture.bitmap import BitmapTexture

    cfg = load_transfer_config(None, ["optim.lr=0.02", "optim.level_lr=0.5"])
    tex = BitmapTexture(32, levels=3)
    opt = make_optimizer(tex, cfg.optim)
    lrs = [g["lr"] for g in opt.param_groups]
    assert [g["params"][0].shape[-1] for g in opt.param_groups] == [32, 16, 8]
    assert np.allclose(lrs, [0.005, 0.01, 0.02])
    with pytest.raises(MitextureError, match="level_lr"):
        load_transfer_config(None, ["optim.level_lr=0"])


def test_colour_anchor_pulls_the_renders_to_the_photos_mean_colour(tmp_path, monkeypatch):
    """From a grey start, the anchored run's mean render colour ends much nearer the photos'
    than the same run without the anchor (same seeds, same prior)."""

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    photos = write_photos(tmp_path / "photos", size=(72, 80))
    mesh = save_obj(tmp_path / "vase.obj", procedural_mesh())

    def run(out, anchor):
        a = [
            "transfer", "--images", photos, "--mesh", mesh, "--out", tmp_path / out,
            "--steps", "20", "--set", "optim.warmup=4", "--res", "48", "--texture-res", "32", "--quiet",
            "--set", "tiny.size=16", "--set", "tiny.channels=[8, 16]", "--set", "tiny.steps=3",
            "--set", "tiny.photo_res=40", "--set", "texture.levels=2",
            "--set", "texture.init_from_photos=false", "--set", "optim.lr=0.1",
            "--set", "optim.lr_final=0.05",
            "--set", "render.views_res=32", "--set", "render.views_spp=2",
            "--set", f"optim.colour_anchor={anchor}",
        ]  # fmt: skip
        assert main([str(x) for x in a]) == 0
        curve = json.loads((tmp_path / out / "metrics.json").read_text())["curve"]
        return [c["colour_err"] for c in curve]

    free, anchored = run("free", 0.0), run("anchored", 3.0)
    assert free[0] == pytest.approx(anchored[0])  # the same first render
    # the mean varies from view to view: compare the last 10 steps' average
    assert np.mean(anchored[-10:]) < 0.6 * np.mean(free[-10:])
    assert np.mean(anchored[-10:]) < 0.6 * anchored[0]


def _small_prior_and_batch():
    """The noise schedule, a small untrained prior and one (patches, noise, timesteps) batch."""
    ab = tiny.make_scheduler().alphas_cumprod.float()
    base = tiny.build_unet(16, [8, 16], seed=0).train()
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(8, 3, 16, 16, generator=gen) * 2 - 1
    noise, t = torch.randn(x0.shape, generator=gen), torch.randint(0, 1000, (8,), generator=gen)
    return ab, base, (x0, noise, t)


def test_the_prior_step_in_channels_last_and_fused_adamw_is_the_nchw_step():
    """Training's layout (NHWC weights and input, fused AdamW) must only be faster: from the
    same weights on the same batch, the loss and every (clipped) gradient match the plain
    layout's, and the fused AdamW moves weights as the per-tensor one does."""
    import copy

    ab, base, (x0, noise, t) = _small_prior_and_batch()
    nets, losses = [], []
    for cl in (False, True):
        net = copy.deepcopy(base)
        if cl:
            net.to(memory_format=torch.channels_last)
        # lr 0: the step leaves the weights alone and its gradients in .grad
        losses.append(tiny.prior_step(net, tiny.prior_optimizer(net, 0.0), x0, noise, t, ab, cl))
        nets.append(net)
    assert abs(losses[0] - losses[1]) < 1e-5 * losses[0]
    # against the whole gradient's scale: biases in front of a per-channel GroupNorm have a
    # gradient that is zero but for rounding (~1e-9), which layouts round differently
    scale = max(float(p.grad.abs().max()) for p in nets[0].parameters())
    for pa, pb in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        torch.testing.assert_close(pa.grad / scale, pb.grad / scale, rtol=0, atol=1e-5)
    # the fused AdamW against the per-tensor one, on the same gradients
    a, b = copy.deepcopy(base), copy.deepcopy(base)
    opts = [tiny.prior_optimizer(a, 1e-2, fused=False), tiny.prior_optimizer(b, 1e-2)]
    assert opts[1].defaults.get("fused")
    for k in range(3):
        for pa, pb, g in zip(a.parameters(), b.parameters(), nets[0].parameters(), strict=True):
            pa.grad = g.grad * (k + 1)
            pb.grad = g.grad.clone() * (k + 1)
        for o in opts:
            o.step()
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)
    moved = zip(a.parameters(), base.parameters(), strict=True)
    assert any(not torch.equal(pa, p0) for pa, p0 in moved)


def test_the_prior_rate_warms_up_linearly_then_decays_to_its_final_fraction():
    rates = [tiny.prior_lr(2e-3, s, 100, warmup=10, final=0.05) for s in range(101)]
    np.testing.assert_allclose(rates[:10], 2e-3 * np.arange(1, 11) / 10)
    assert rates[10] == pytest.approx(2e-3) and rates[100] == pytest.approx(1e-4)
    assert all(np.diff(rates[10:]) <= 0)
    # a short run warms up for a tenth of its steps at most
    short = [tiny.prior_lr(2e-3, s, 20, warmup=10) for s in range(21)]
    assert short[:4] == pytest.approx(
        [1e-3, 2e-3, 2e-3, 2e-3 * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi / 18)))]
    )


def test_the_bfloat16_prior_step_follows_the_float32_gradient():
    """tiny.precision bfloat16: the forward under autocast, everything else float32; the
    loss and the gradient direction are the float32 step's up to bfloat16's 8-bit mantissa."""
    import copy

    ab, base, (x0, noise, t) = _small_prior_and_batch()
    nets, losses = [], []
    for bf16 in (False, True):
        net = copy.deepcopy(base)
        opt = tiny.prior_optimizer(net, 0.0)
        losses.append(tiny.prior_step(net, opt, x0, noise, t, ab, False, bf16))
        nets.append(net)
    assert abs(losses[0] - losses[1]) < 0.02 * losses[0]
    ga = torch.cat([p.grad.flatten() for p in nets[0].parameters()])
    gb = torch.cat([p.grad.flatten() for p in nets[1].parameters()])
    assert float(F.cosine_similarity(ga, gb, dim=0)) > 0.99
    assert all(p.dtype == torch.float32 for p in nets[1].parameters())


def test_auto_precision_is_bfloat16_only_where_it_is_native(monkeypatch):
    for native, want in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(tiny, "bfloat16_native", lambda device="cpu", n=native: n)
        assert tiny.prior_precision(TinyConfig(), "cpu") == want
        assert tiny.prior_precision(TinyConfig(precision="float32"), "cpu") == "float32"
        assert tiny.prior_precision(TinyConfig(precision="bfloat16"), "cpu") == "bfloat16"
    assert not tiny.bfloat16_native("cuda")  # the CPU check says nothing of a GPU
