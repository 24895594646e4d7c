"""Clipped photo channels as lower bounds: recorded from the files' codes, carried through the
premultiplied and resampled targets, read one-sidedly by fit's Dr.Jit loss."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mitexture.render import init

mi = init("llvm_ad_rgb")
import drjit as dr  # noqa: E402

from mitexture.pipeline.fit import (  # noqa: E402
    clipped_share,
    premultiplied_targets,
    resample_targets,
)
from mitexture.pipeline.fit_drjit import PhotometricTarget, photometric_loss  # noqa: E402

KINDS = ["srgb_mse", "l1", "l2"]


def case(seed=3, h=10, w=9):
    """A premultiplied render and a (H, W, 7) target: random colours, partial coverage on
    both sides, a third of the covered target channels clipped (clipped coverage = alpha)."""
    rng = np.random.default_rng(seed)
    render = rng.uniform(0.05, 0.9, (h, w, 4)).astype(np.float32)
    target = rng.uniform(0.05, 0.9, (h, w, 4)).astype(np.float32)
    render[:3, :, 3] = 0.0
    target[:, :2, 3] = 0.0
    render[..., :3] *= render[..., 3:]
    target[..., :3] *= target[..., 3:]
    sat = (rng.random((h, w, 3)) < 0.33) & (target[..., 3:] > 0)
    clip = sat * target[..., 3:]
    return render, target, np.concatenate([target, clip], -1).astype(np.float32), sat


def loss_and_grad(render, target, kind, clipped="lower_bound"):
    r = mi.TensorXf(render)
    dr.enable_grad(r)
    value = photometric_loss(r, PhotometricTarget(target, clipped), kind)
    dr.backward(value)
    return float(value[0]), np.array(dr.grad(r))


@pytest.mark.parametrize("kind", KINDS)
def test_a_clipped_channel_has_no_gradient_above_its_target_and_the_normal_one_below(kind):
    render, plain, target, sat = case()
    _, g_plain = loss_and_grad(render, plain, kind)
    _, g = loss_and_grad(render, target, kind)
    above = np.zeros(render.shape, bool)
    above[..., :3] = sat & (render[..., :3] > plain[..., :3])
    below = np.zeros(render.shape, bool)
    below[..., :3] = sat & (render[..., :3] < plain[..., :3])
    assert above.sum() > 10 and below.sum() > 10  # both sides are exercised
    assert np.all(g[above] == 0.0)
    assert np.all(g_plain[above] != 0.0)  # ... where the exact target would pull down
    # below the bound, and on every unclipped channel: the normal gradient, bit for bit
    np.testing.assert_array_equal(g[~above], g_plain[~above])


@pytest.mark.parametrize("kind", KINDS)
def test_the_one_sided_loss_is_the_normal_loss_with_the_overshoot_removed(kind):
    """Its value: the render's clipped channels above their targets replaced by the targets
    (no error there) give the normal loss of a four-channel target."""
    render, plain, target, sat = case(seed=5)
    value, _ = loss_and_grad(render, target, kind)
    lowered = render.copy()
    rgb = lowered[..., :3]
    rgb[sat] = np.minimum(rgb, plain[..., :3])[sat]
    ref, _ = loss_and_grad(lowered, plain, kind)
    assert value == pytest.approx(ref, rel=1e-6)
    assert value < loss_and_grad(render, plain, kind)[0]


@pytest.mark.parametrize("kind", KINDS)
def test_the_gradient_agrees_with_finite_differences_on_both_sides_of_the_bound(kind):
    render, _, target, sat = case(seed=7)
    _, g = loss_and_grad(render, target, kind)
    far = (np.abs(render[..., :3] - target[..., :3]) > 0.05) & (render[..., 3:] > 0)
    ys, xs, cs = np.nonzero(sat & far)  # off the bound's kink and the sRGB clamp at 0
    checked = {True: 0, False: 0}
    h = 1e-3
    for y, x, c in list(zip(ys, xs, cs, strict=True))[:12]:
        lo, hi = render.copy(), render.copy()
        lo[y, x, c] -= h
        hi[y, x, c] += h
        with dr.suspend_grad():
            f = [
                float(photometric_loss(mi.TensorXf(im), PhotometricTarget(target), kind)[0])
                for im in (hi, lo)
            ]
        fd = (f[0] - f[1]) / (2 * h)
        assert g[y, x, c] == pytest.approx(fd, rel=0.02, abs=2e-5)
        checked[bool(render[y, x, c] > target[y, x, c])] += 1
    assert min(checked.values()) >= 2


@pytest.mark.parametrize("kind", KINDS)
def test_without_clipped_pixels_the_loss_is_bit_identical(kind):
    """Four channels, seven with no clipped coverage, and ``target`` mode on clipped ones: the
    loss and gradient of today's four-channel target, exactly."""
    render, plain, target, _ = case(seed=9)
    ref = loss_and_grad(render, plain, kind)
    unclipped = target.copy()
    unclipped[..., 4:] = 0.0
    assert PhotometricTarget(unclipped).lower is None
    for other in (
        loss_and_grad(render, unclipped, kind),
        loss_and_grad(render, target, kind, clipped="target"),
    ):
        assert other[0] == ref[0]
        np.testing.assert_array_equal(other[1], ref[1])


def test_ignore_leaves_the_clipped_channels_out_of_the_loss():
    render, plain, target, sat = case(seed=11)
    value, g = loss_and_grad(render, target, "srgb_mse", clipped="ignore")
    assert np.all(g[..., :3][sat] == 0.0)
    # the mean over the remaining channels: the per-channel errors of the plain loss
    _, g_plain = loss_and_grad(render, plain, "srgb_mse")
    kept = np.zeros(render.shape, bool)
    kept[..., :3] = ~sat
    n_plain = ((render[..., 3] > 0) | (plain[..., 3] > 0)).sum() * 3
    n_kept = (kept & ((render[..., 3:] > 0) | (plain[..., 3:] > 0))).sum()
    np.testing.assert_allclose(g[kept], g_plain[kept] * n_plain / n_kept, rtol=1e-5)


def test_a_bad_mode_or_shape_is_refused():
    _, plain, target, _ = case()
    with pytest.raises(ValueError, match="clipped"):
        PhotometricTarget(target, "clamp")
    with pytest.raises(ValueError, match="7"):
        PhotometricTarget(target[..., :5])


def test_bad_config_value_is_a_one_line_error():
    from mitexture.config import FitConfig, from_dict
    from mitexture.errors import MitextureError

    assert FitConfig().optim.clipped == "lower_bound"
    assert from_dict(FitConfig, {"optim": {"clipped": "ignore"}}).optim.clipped == "ignore"
    with pytest.raises(MitextureError, match="optim.clipped"):
        from_dict(FitConfig, {"optim": {"clipped": "clamp"}})


# ------------------------------------------------------------------- targets and resampling


def test_premultiplied_targets_carry_the_clipped_coverage():
    rng = np.random.default_rng(0)
    images = rng.random((2, 4, 6, 4)).astype(np.float32)
    images[0, 0, :, 3] = 0.0  # a clipped code where nothing is covered is no bound
    sat = np.zeros((2, 4, 6, 3), bool)
    none = premultiplied_targets(images)
    assert none.shape[-1] == 4
    assert torch.equal(premultiplied_targets(images, sat), none)
    sat[0, 0, :, 0] = True
    assert premultiplied_targets(images, sat).shape[-1] == 4  # alpha 0 there
    sat[1, 2, 3] = [True, False, True]
    t = premultiplied_targets(images, sat)
    assert t.shape == (2, 4, 6, 7)
    assert torch.equal(t[..., :4], none)
    a = float(images[1, 2, 3, 3])
    assert t[1, 2, 3, 4:].tolist() == pytest.approx([a, 0.0, a])
    assert int((t[..., 4:] > 0).sum()) == 2
    with pytest.raises(ValueError, match="saturated"):
        premultiplied_targets(images, sat[:, :2])


def test_a_resampled_pixel_with_any_clipped_area_is_a_lower_bound():
    """Area averaging mixes clipped and unclipped pixels with the colours' own weights: the
    colours resample as without clipping, and a 4x4 block with one clipped texel keeps a
    clipped coverage of 1/16 of the block's covered area (a lower bound)."""
    images = np.ones((1, 8, 8, 4), np.float32) * 0.5
    images[..., 3] = 1.0
    sat = np.zeros((1, 8, 8, 3), bool)
    sat[0, 1, 2, 0] = True  # one texel of the top-left block, red only
    sat[0, 4:, 4:, :] = True  # the whole bottom-right block
    t = resample_targets(premultiplied_targets(images, sat), 2)
    plain = resample_targets(premultiplied_targets(images), 2)
    assert t.shape == (1, 2, 2, 7)
    assert torch.equal(t[..., :4], plain)
    frac = (t[..., 4:] / t[..., 3:4])[0]
    assert frac[0, 0].tolist() == pytest.approx([1 / 16, 0, 0])
    assert frac[1, 1].tolist() == pytest.approx([1, 1, 1])
    assert float(frac[0, 1].abs().sum() + frac[1, 0].abs().sum()) == 0.0
    lower = PhotometricTarget(t[0].numpy()).lower
    assert np.array(lower).reshape(2, 2, 4).sum() == 1 + 3
    assert clipped_share(t) == pytest.approx(4 / 12)
    assert clipped_share(plain) == 0.0


# ------------------------------------------------------------------------------ view files


def _write_views(folder, files):
    folder.mkdir()
    frames = []
    for name, write in files.items():
        write(folder / name)
        frames.append({"file_path": name, "transform_matrix": np.eye(4).tolist()})
    (folder / "transforms.json").write_text(json.dumps({"camera_angle_x": 0.7, "frames": frames}))
    return folder


def test_views_record_the_channels_an_8_bit_png_stored_at_255(tmp_path):
    from PIL import Image

    from mitexture.assets.images import save_exr, srgb_to_linear
    from mitexture.assets.views import load_views

    rng = np.random.default_rng(1)
    codes = rng.integers(240, 256, (5, 7, 4), dtype=np.uint8)  # many 255s, some 254s
    codes[..., 3] = 255
    codes[0, 0, 3] = 128  # alpha (here mostly 255) is coverage, never a clipped colour
    grey = rng.integers(250, 256, (5, 7), dtype=np.uint8)

    def rgba(p):
        Image.fromarray(codes, "RGBA").save(p)

    def gray(p):
        Image.fromarray(grey, "L").save(p)

    views = load_views(_write_views(tmp_path / "v", {"a.png": rgba, "b.png": gray}))
    assert views.saturated.shape == (2, 5, 7, 3)
    np.testing.assert_array_equal(views.saturated[0], codes[..., :3] == 255)
    np.testing.assert_array_equal(views.saturated[1], np.repeat(grey[..., None] == 255, 3, -1))
    # the colours decode as before: sRGB codes to linear
    np.testing.assert_allclose(
        views.images[0, ..., :3], srgb_to_linear(codes[..., :3] / 255.0), rtol=1e-6
    )

    lin = np.concatenate([srgb_to_linear(codes[..., :3] / 255.0), np.ones((5, 7, 1))], -1)

    def exr(p):
        save_exr(p, lin.astype(np.float32))

    assert load_views(_write_views(tmp_path / "e", {"a.exr": exr})).saturated is None
    mixed = load_views(_write_views(tmp_path / "m", {"a.exr": exr, "b.png": rgba}))
    assert not mixed.saturated[0].any()  # a float view is not clipped, even at 1.0
    np.testing.assert_array_equal(mixed.saturated[1], codes[..., :3] == 255)


def test_a_16_bit_png_saturates_at_65535(tmp_path):
    from mitexture.assets.images import load_image_saturation, save_png

    img = np.array([[[1.5, 0.5, 1.0], [0.999, 0.2, 0.0]]], np.float32)
    save_png(tmp_path / "a.png", img, bits=16)
    _, sat = load_image_saturation(tmp_path / "a.png")
    assert sat.tolist() == [[[True, False, True], [False, False, False]]]


# ---------------------------------------------------------------------------- the fit's path


def test_the_fit_reads_clipped_views_with_the_configured_mode(fit_sample, tmp_path):
    """``mitexture fit`` on views brightened until a third of the object's pixels clip: the
    targets carry the clipped coverage (metrics.json's ``clipped_share``), the step's
    targets are lower bounds there (``optim.clipped``), and ``target`` reads them as before."""
    import shutil

    from conftest import fit_argv
    from PIL import Image

    from mitexture.cli import main
    from mitexture.config import FitConfig
    from mitexture.pipeline.fit import FitRun

    views = Path(shutil.copytree(fit_sample["views"], tmp_path / "views"))
    for png in views.rglob("*.png"):
        rgba = np.asarray(Image.open(png)).copy()
        rgba[..., :3] = np.minimum(rgba[..., :3].astype(np.int32) * 3, 255)
        Image.fromarray(rgba).save(png)
    assert main(fit_argv(fit_sample, tmp_path / "r", "--steps", "2", views=views)) == 0
    share = json.loads((tmp_path / "r" / "metrics.json").read_text())["clipped_share"]
    assert 0.05 < share < 0.95

    from mitexture.render.bridge import make_renderer

    inputs = {"views": views, "mesh": fit_sample["mesh"], "envmap": fit_sample["envmap"]}
    targets = {}
    for mode in ("lower_bound", "ignore", "target"):
        cfg = FitConfig()
        cfg.optim.clipped, cfg.texture.res, cfg.texture.levels, cfg.render.res = mode, 32, 2, 32
        run = FitRun(tmp_path / mode, cfg, inputs)
        mesh, envmap, _ = run.load_inputs()
        r = make_renderer(mesh, envmap, cfg.render, cfg.envmap, texture_res=32)
        targets[mode] = run.build(r, mesh)[1].views[0]
    assert run.targets.shape[-1] == 7
    lower = np.array(targets["lower_bound"].lower)
    assert 0 < lower.mean() < 0.75
    assert targets["target"].lower is None and targets["ignore"].lower is None
    np.testing.assert_array_equal(
        np.array(targets["ignore"].colour), np.array(targets["target"].colour) & ~lower
    )
