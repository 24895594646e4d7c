"""The photometric fit on known-answer cases: it must recover the maps it was shown."""

from __future__ import annotations

import numpy as np
import pytest

from mitexture.config import FitConfig, load_config


def _fit(views_dir, mesh_path, env_path, out, overrides):
    from mitexture.pipeline.fit import run_fit

    cfg = load_config(FitConfig, None, overrides)
    return run_fit(views_dir, mesh_path, env_path, out, cfg, progress=False), cfg


@pytest.fixture(scope="module")
def spot_small(tmp_path_factory):
    """The bundled Spot with its albedo (box-filtered to 128), striped roughness, metallic 0:
    12 calibrated views under the bundled sky (``scenes.write_fit_views``), the studio for
    relighting."""
    from mitexture import scenes
    from mitexture.assets.mesh import load_mesh
    from mitexture.pipeline.synthetic import striped_roughness

    work = tmp_path_factory.mktemp("spot")
    mesh_path = scenes.mesh("spot")
    gt = {
        "albedo": scenes.setup_maps("spot_sky", 128)["albedo"],
        "roughness": striped_roughness(128),
        "metallic": np.zeros((128, 128, 1), np.float32),
    }
    scenes.write_fit_views(work / "views", "spot_sky", maps=gt, n_views=12, res=96, spp=32)
    envs = {"train": scenes.envmap("mud_road_puresky"), "test": scenes.envmap("studio_small_03")}
    return {
        "work": work,
        "mesh": load_mesh(mesh_path),
        "mesh_path": mesh_path,
        "gt": gt,
        "envs": envs,
    }


@pytest.mark.parametrize(
    "kind, extra",
    [
        ("bitmap", ["texture.levels=4", "optim.steps=90"]),
        # the field needs more steps; a 2^14 table is plenty for 128^2 texels (measured
        # 21.2 dB relit, 20.5 with the default 2^19 table, 1/32 of its size). Its 33 s run
        # with CI's e2e tests: the quick loop keeps the field's fit, resume and re-bake
        # checks (tests/test_cli.py) and the bitmap's known answer here
        pytest.param(
            "hashgrid",
            ["texture.kind=hashgrid", "hashgrid.log2_table=14", "optim.steps=150"],
            marks=pytest.mark.e2e,
        ),
    ],
)
def test_spot_fit_recovers_maps_and_relights(spot_small, kind, extra):
    from mitexture.assets.envmap import load_envmap
    from mitexture.pipeline.result import load_result
    from mitexture.pipeline.synthetic import relit_psnr
    from mitexture.render.camera import standard_views
    from mitexture.texture.bake import bake_texels

    s = spot_small
    metrics, cfg = _fit(
        s["work"] / "views",
        s["mesh_path"],
        s["envs"]["train"],
        s["work"] / f"out_{kind}",
        ["texture.res=128", "render.spp=2", *extra],
    )
    maps = load_result(s["work"] / f"out_{kind}").maps()
    cams = list(standard_views(s["mesh"].center, s["mesh"].radius, res=64).values())
    test_env = load_envmap(s["envs"]["test"])
    grey = {
        "albedo": np.full((8, 8, 3), 0.5, np.float32),
        "roughness": np.full((8, 8, 1), 0.5, np.float32),
        "metallic": np.zeros((8, 8, 1), np.float32),
    }
    fit_db = relit_psnr(s["mesh"], s["gt"], maps, test_env, cams, spp=32)
    grey_db = relit_psnr(s["mesh"], s["gt"], grey, test_env, cams, spp=32)
    # measured: bitmap 22.1 dB, hashgrid 21.2 dB, grey 15.6 dB; albedo MAE 0.081 (bitmap),
    # 0.101 (hashgrid) vs 0.353 for grey
    print(f"relit: {kind} fit {fit_db:.2f} dB, grey {grey_db:.2f} dB")
    assert fit_db > grey_db + 5, (fit_db, grey_db)
    # the albedo where the mesh has texels is close to the truth
    cov = bake_texels(s["mesh"], 128).coverage
    err = np.abs(maps["albedo"] - s["gt"]["albedo"])[cov].mean()
    grey_err = np.abs(0.5 - s["gt"]["albedo"])[cov].mean()
    print(f"grey albedo MAE {grey_err:.4f}")
    print(f"albedo MAE over covered texels {err:.4f}")
    assert err < 0.5 * grey_err, (err, grey_err)
    assert metrics["train_psnr_db"] > 20


def test_fit_separates_roughness_stripes(spot_small):
    """Roughness is identifiable under a light with highlights: glossy and matte stripes come
    out ordered the right way (under the soft training sky they hardly differ in the photos)."""
    from mitexture.assets.envmap import load_envmap
    from mitexture.pipeline.result import load_result
    from mitexture.pipeline.synthetic import write_fit_case
    from mitexture.texture.bake import bake_texels

    s = spot_small
    studio = s["work"] / "views_studio"
    write_fit_case(
        studio,
        s["mesh"],
        s["gt"],
        load_envmap(s["envs"]["test"]),
        n_views=12,
        res=96,
        spp=32,
        fmt="exr",
    )
    _fit(
        studio,
        s["mesh_path"],
        s["envs"]["test"],
        s["work"] / "out_studio",
        ["optim.steps=90", "texture.res=128", "texture.levels=4", "render.spp=2"],
    )
    maps = load_result(s["work"] / "out_studio").maps()
    cov = bake_texels(s["mesh"], 128).coverage
    gt_r = s["gt"]["roughness"][..., 0]
    fit_r = maps["roughness"][..., 0]
    lo, hi = fit_r[cov & (gt_r < 0.5)].mean(), fit_r[cov & (gt_r > 0.5)].mean()
    print(f"roughness glossy {lo:.3f} matte {hi:.3f}")
    assert hi - lo > 0.05, (lo, hi)  # measured 0.497 vs 0.599 (90 steps)


def test_the_training_psnr_leaves_the_renders_monte_carlo_noise_out():
    """metrics.json's train_psnr_db is the noise-free render's PSNR: from two renders with
    independent noise it matches the PSNR of their mean without noise, where one noisy
    render's PSNR falls with the noise (the shape of a fit's 16-spp renders under a few
    bright lights)."""
    from mitexture.pipeline.fit import psnr, psnr_foreground, psnr_noise_free
    from mitexture.pipeline.fit_drjit import _srgb_slope as slope

    rng = np.random.default_rng(0)
    h = w = 96
    target = np.zeros((h, w, 4), np.float32)
    target[16:80, 16:80, :3] = rng.uniform(0.1, 0.6, (64, 64, 3))
    target[16:80, 16:80, 3] = 1.0
    mean = target.copy()
    mean[..., :3] *= 1.0 + 0.1 * rng.standard_normal((h, w, 3)).astype(np.float32)  # the error
    mask = target[..., 3] > 0.5
    # the noise-free render's PSNR, to first order in its error (as the loss weighs it)
    truth = psnr(
        slope(target[..., :3]) * mean[..., :3], slope(target[..., :3]) * target[..., :3], mask
    )
    for sigma in (0.03, 0.06):
        noisy = []
        for _ in range(2):
            r = mean.copy()
            r[..., :3] += (
                sigma * rng.standard_normal((h, w, 3)).astype(np.float32) * target[..., 3:]
            )
            noisy.append(r)
        assert abs(psnr_noise_free(*noisy, target) - truth) < 0.3, sigma
        assert psnr_foreground(noisy[0], target) < truth - 1.0, sigma
