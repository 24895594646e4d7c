"""``mitexture transfer`` / ``personalize`` end to end on tiny random models, as a user runs
them: the result folder, the DreamBooth cache, resume, every ablation preset, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import write_photos

from mitexture.cli import main
from mitexture.pipeline.run_folder import load_state

ABLATIONS = Path(__file__).resolve().parents[1] / "configs" / "ablations"
FAST = ["--steps", "3", "--res", "32", "--texture-res", "32", "--personalize-steps", "4"]
FAST_SET = [
    "texture.levels=2",
    "render.spp=1",
    "optim.checkpoint_every=2",
    "render.views_res=64",
    "render.views_spp=4",
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from mitexture.testing.procedural import procedural_mesh, save_obj

    root = tmp_path_factory.mktemp("transfer_inputs")
    return {
        "images": write_photos(root / "photos"),
        "mesh": save_obj(root / "vase.obj", procedural_mesh()),
    }


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return tmp_path / "cache"


def transfer_args(inputs, dirs, out, *extra, sets=()):
    args = [
        "transfer",
        "--images", inputs["images"],
        "--mesh", inputs["mesh"],
        "--out", out,
        "--model", dirs["model"],
        "--controlnet", dirs["controlnet"],
        *FAST,
        "--quiet",
        *extra,
    ]  # fmt: skip
    for s in [*FAST_SET, *sets]:
        args += ["--set", s]
    return [str(a) for a in args]


def test_transfer_writes_the_result_folder_and_reuses_the_personalised_model(
    inputs, tiny_sd_dirs, cache, tmp_path, capsys
):
    out = tmp_path / "r1"
    assert main(transfer_args(inputs, tiny_sd_dirs, out)) == 0
    for rel in [
        "config.yaml",
        "textures/albedo.png",
        "textures/roughness.exr",
        "model.glb",
        "model.obj",
        "scene.xml",
        "renders/left_front.png",
        "checkpoints/state.pt",
    ]:
        assert (out / rel).is_file(), rel
    m = json.loads((out / "metrics.json").read_text())
    p = m["personalize"]
    assert p["cached"] is False and p["steps_trained"] == 4 and len(p["cache_key"]) >= 16
    t = m["timings"]
    for phase in ("render", "condition", "encode", "eps_psi", "eps_phi", "backward", "rho"):
        assert t[f"{phase}_s"] > 0, phase
    assert t["steps"] == 3 and len(m["curve"]) == 3
    assert (cache / "dreambooth" / p["cache_key"] / "unet" / "config.json").is_file()
    capsys.readouterr()

    out2 = tmp_path / "r2"
    assert main(transfer_args(inputs, tiny_sd_dirs, out2, "--seed", "0")) == 0
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m2["personalize"]["cached"] is True
    assert m2["personalize"]["cache_key"] == p["cache_key"]
    assert "cached" in capsys.readouterr().out


def test_the_texture_moves_and_only_it_and_rho_train(inputs, tiny_sd_dirs, cache, tmp_path):
    from mitexture.config import TransferConfig, load_config
    from mitexture.pipeline.transfer import load_models, run_transfer

    cfg = load_config(
        TransferConfig,
        overrides=[
            f"model.model={tiny_sd_dirs['model']}",
            f"model.controlnet={tiny_sd_dirs['controlnet']}",
            "optim.steps=3",
            "render.res=32",
            "texture.res=32",
            "personalize.steps=2",
            "optim.lr=0.05",
            *FAST_SET,
        ],
    )
    models = load_models(cfg)
    before = {
        name: {k: v.clone() for k, v in getattr(models, name).state_dict().items()}
        for name in ("unet", "controlnet", "vae", "text_encoder")
    }
    run_transfer(
        inputs["images"], inputs["mesh"], None, tmp_path / "r", cfg, progress=False, models=models
    )
    for name, sd in before.items():
        for k, v in getattr(models, name).state_dict().items():
            assert torch.equal(v, sd[k]), f"{name}.{k}"
    state = load_state(tmp_path / "r" / "checkpoints" / "state.pt")
    assert state["guidance"]["rho"]["fc2.weight"].abs().sum() > 0  # rho left its zero start
    from mitexture.export.textures import read_textures

    albedo = read_textures(tmp_path / "r" / "textures")["albedo"]
    assert np.abs(albedo - 0.5).max() > 1e-3  # the texture moved from its grey start


def test_resume_continues_exactly(inputs, tiny_sd_dirs, cache, tmp_path, kill_at, restore_threads):
    """Killed past the warm-up, resumed: the texture and rho land where the uninterrupted
    run's do, to a tolerance far below how far they moved after the kill."""
    from conftest import assert_resumed_like_whole, state_maps

    full = tmp_path / "full"
    # one render thread: the gradient's scatter-adds then sum in one order, so the whole run
    # is a single reference (with two, the order and so every step's last bits vary)
    sets = ["optim.steps=10", "optim.warmup=2", "optim.checkpoint_every=5", "render.threads=1"]
    assert main(transfer_args(inputs, tiny_sd_dirs, full, sets=sets)) == 0

    cut = tmp_path / "cut"
    kill_at(8)  # 6 steps past the warm-up, 3 past the checkpoint at 5
    assert main(transfer_args(inputs, tiny_sd_dirs, cut, sets=sets)) == 130
    kill_at(None)
    assert not (cut / "metrics.json").exists()
    at_kill = load_state(cut / "checkpoints" / "state.pt")
    assert at_kill["step"] == 5
    at_kill_maps = state_maps(cut)
    assert main(transfer_args(inputs, tiny_sd_dirs, cut, "--resume", sets=sets)) == 0
    assert_resumed_like_whole(state_maps(cut), state_maps(full), at_kill_maps, rel=1e-2)
    a = load_state(full / "checkpoints" / "state.pt")
    b = load_state(cut / "checkpoints" / "state.pt")
    for k in a["guidance"]["rho"]:
        ra, rb, r0 = (s["guidance"]["rho"][k] for s in (a, b, at_kill))
        moved, diff = float((ra - r0).abs().max()), float((ra - rb).abs().max())
        print("rho", k, diff, moved)
        assert diff <= 1e-2 * moved, k
    assert b["step"] == 10 and len(b["curve"]) == 10
    assert [r["t"] for r in a["curve"]] == [r["t"] for r in b["curve"]]


def test_a_nan_in_the_denoisers_stops_the_run(
    inputs, tiny_sd_dirs, cache, tmp_path, capsys, monkeypatch
):
    """A NaN from the models (an overflowing half-precision UNet, say) reaching the PGSD
    gradient stops the run before it touches the texture: exit 2 with one line, no
    metrics.json, the last checkpoint kept and finite. (nan_to_num once turned it into a
    zero gradient and the run went on.)"""
    from mitexture.guidance.pgsd import PGSD

    real = PGSD.encode
    calls = []

    def encode(self, image):
        latents = real(self, image)
        calls.append(1)
        return latents * float("nan") if len(calls) == 5 else latents

    monkeypatch.setattr(PGSD, "encode", encode)
    out = tmp_path / "nan"
    sets = ["optim.steps=8", "optim.checkpoint_every=3"]
    capsys.readouterr()
    assert main(transfer_args(inputs, tiny_sd_dirs, out, sets=sets)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "distillation diverged at step 4" in err, err
    assert not (out / "metrics.json").exists()
    state = load_state(out / "checkpoints" / "state.pt")
    assert state["step"] == 3
    assert all(bool(torch.isfinite(v).all()) for v in state["texture"].values())


@pytest.mark.parametrize("preset", ["full", "no_controlnet"])
def test_an_ablation_preset_runs_through_the_cli(preset, inputs, tiny_sd_dirs, cache, tmp_path):
    """A preset end to end through the CLI with the random SD folder: the paper's row, and
    the one row that drops ``--controlnet``. What every row computes is checked by config
    and by its step's gradient in tests/test_ablations.py, at a fraction of a CLI run."""
    from mitexture.config import TransferConfig, load_config

    cfg = load_config(TransferConfig, ABLATIONS / f"{preset}.yaml")
    extra = ["--config", ABLATIONS / f"{preset}.yaml"]
    small = ["optim.steps=2", "hashgrid.log2_table=12", "render.forward_spp=2"]  # test size
    args = transfer_args(inputs, tiny_sd_dirs, tmp_path / preset, *extra, sets=small)
    has_controlnet = cfg.model.controlnet.strip().lower() not in ("", "none")
    if not has_controlnet:  # keep the preset's "none"
        i = args.index("--controlnet")
        del args[i : i + 2]
    assert main(args) == 0
    m = json.loads((tmp_path / preset / "metrics.json").read_text())
    assert m["timings"]["steps"] == 2
    assert all(np.isfinite(r["grad_norm"]) for r in m["curve"])
    assert (m["controlnet"] is None) == (not has_controlnet)
    assert m["backend"] == "diffusers"
    saved = load_config(TransferConfig, tmp_path / preset / "config.yaml")
    assert saved.texture.kind == "hashgrid" == cfg.texture.kind


def test_the_prior_sees_the_clean_render_and_the_gradient_is_the_cheap_ones(sphere, grad_env):
    """render.forward_spp: the value handed on is the forward_spp render (its own samples),
    the gradient into the maps exactly that of the spp render alone."""
    from mitexture.pipeline.transfer import render_for_prior
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    renderer = Renderer(sphere, grad_env, texture_res=16)
    cam = orbit_camera(20, 15, 3.2, (0, 0, 0), 40, 24)
    g = torch.Generator().manual_seed(0)
    maps = {
        "albedo": (0.2 + 0.6 * torch.rand(16, 16, 3, generator=g)).requires_grad_(True),
        "roughness": (0.3 + 0.4 * torch.rand(16, 16, 1, generator=g)).requires_grad_(True),
        "metallic": (0.1 * torch.rand(16, 16, 1, generator=g)).requires_grad_(True),
    }
    w = torch.rand(24, 24, 4, generator=g)

    def grads(img):
        for m in maps.values():
            m.grad = None
        (img * w).sum().backward()
        return {k: m.grad.clone() for k, m in maps.items()}

    split = render_for_prior(renderer, maps, cam, spp=2, forward_spp=32, seed=5)
    got = grads(split)
    clean = renderer.render_image(maps, cam, spp=32, seed=5 + (1 << 30))
    np.testing.assert_allclose(split.detach().numpy(), clean, atol=1e-6)
    cheap = renderer.render(maps, cam, spp=2, seed=5)
    assert np.abs(cheap.detach().numpy() - clean).max() > 1e-3  # the two values differ
    want = grads(cheap)
    for k in maps:
        assert torch.count_nonzero(want[k]) > 0, k
        torch.testing.assert_close(got[k], want[k], rtol=1e-5, atol=1e-7)
    same = render_for_prior(renderer, maps, cam, spp=2, forward_spp=0, seed=5)
    np.testing.assert_array_equal(same.detach().numpy(), cheap.detach().numpy())


def test_personalize_command_fills_the_cache(inputs, tiny_sd_dirs, cache, capsys):
    args = ["personalize", "--images", inputs["images"], "--model", tiny_sd_dirs["model"]]
    args = [str(a) for a in args] + ["--steps", "2", "--quiet"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "trained 2 steps" in first
    assert main(args) == 0
    assert "already cached" in capsys.readouterr().out


def test_missing_weights_are_one_line_and_write_nothing(inputs, cache, tmp_path, capsys):
    out = tmp_path / "r"
    args = [
        "transfer", "--images", str(inputs["images"]), "--mesh", str(inputs["mesh"]),
        "--out", str(out), "--model", "nobody/no-such-model", "--quiet",
    ]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "nobody/no-such-model" in err and "--model" in err
    assert not out.exists()


def test_bad_inputs_are_one_line_errors(inputs, tiny_sd_dirs, cache, tmp_path, capsys):
    out = tmp_path / "r"
    bad = [
        (["--images", tmp_path / "none"], "photo folder not found"),
        (["--set", "guidance.mode=xsd"], "guidance.mode"),
        (["--set", "guidance.nope=1"], "unknown config key 'guidance.nope'"),
        (["--set", "cameras.distance=[0.5, 2]"], "cameras.distance"),
    ]
    for extra, msg in bad:
        args = transfer_args(inputs, tiny_sd_dirs, out)
        args += [str(e) for e in extra]
        assert main(args) == 2, extra
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err
        assert not out.exists()
    assert main(["transfer", "--out", str(out)]) == 2
    assert "--images" in capsys.readouterr().err


def test_each_step_sees_the_envmap_turned_to_its_own_azimuth(sphere, grad_env):
    """render.light_rotation random: a step's renders (the backward's included, inside
    compute) see the envmap at light_azimuth(cfg, step), the same as a renderer built at that
    rotation; after the step, every render sees the run's own envmap.rotation_deg again.
    fixed: the step sees the run's own light."""
    from conftest import constant_maps

    from mitexture.config import load_transfer_config
    from mitexture.pipeline.transfer import Distiller, light_azimuth
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import orbit_camera

    cfg = load_transfer_config(
        None, ["envmap.rotation_deg=25", "seed=3", "render.light_rotation=random"]
    )
    maps = constant_maps(16, albedo=0.6, roughness=0.3)
    cam = orbit_camera(20, 15, 3.2, (0, 0, 0), 40, 24)

    def look(r):
        return r.render_image(maps, cam, spp=16, seed=1)

    renderer = Renderer(sphere, grad_env, texture_res=16, envmap_rotation_deg=25)
    own = look(renderer)
    dist = object.__new__(Distiller)  # the rotation only: no models needed
    dist.cfg, dist.renderer = cfg, renderer
    seen = {}
    dist._compute = lambda step, timings: seen.setdefault(step, look(renderer))
    for step in (0, 1):
        dist.compute(step, None)
        want = look(Renderer(sphere, grad_env, texture_res=16,
                             envmap_rotation_deg=light_azimuth(cfg, step)))  # fmt: skip
        np.testing.assert_allclose(seen[step], want, atol=1e-6)
        np.testing.assert_allclose(look(renderer), own, atol=1e-6)  # turned back
    assert np.abs(seen[0] - seen[1]).max() > 1e-2  # two steps, two lights
    assert light_azimuth(cfg, 1) == light_azimuth(cfg, 1) != light_azimuth(cfg, 2)

    cfg_fixed = load_transfer_config(None, ["envmap.rotation_deg=25"])  # fixed: the default
    dist.cfg, seen = cfg_fixed, {}
    dist.compute(0, None)
    np.testing.assert_allclose(seen[0], own, atol=1e-6)
