"""The offline appearance metric: its distances, image features, baselines and the whole
evaluation on a rendered sphere and on a tiny fitted result."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
from scipy.special import gamma
from scipy.stats import wasserstein_distance

from mitexture.assets.images import srgb_to_linear
from mitexture.errors import MitextureError
from mitexture.evaluate import (
    block_copy_maps,
    colour_swd,
    detail,
    detail_sums,
    erode,
    evaluate_appearance,
    exposure_factor,
    extract_patches,
    foreground_crop,
    mean_colour_maps,
    patch_swd,
    photo_luminance,
    sliced_wasserstein,
)
from mitexture.evaluate.suite import evaluate_run


def mean_abs_projection(d: int) -> float:
    """E|theta . e| for theta uniform on the unit sphere of R^d."""
    return gamma(d / 2) / (math.sqrt(math.pi) * gamma((d + 1) / 2))


# --------------------------------------------------------------------------- distances
def test_swd_of_a_set_with_itself_is_zero_and_symmetric():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(500, 3)), rng.normal(0.3, 1.2, size=(700, 3))
    assert sliced_wasserstein(a, a) == 0.0
    assert sliced_wasserstein(a, b) > 0.1
    assert sliced_wasserstein(a, b) == pytest.approx(sliced_wasserstein(b, a), rel=1e-12)
    # beyond max_points both sets are subsampled, still symmetrically
    assert sliced_wasserstein(a, b, max_points=100) == pytest.approx(
        sliced_wasserstein(b, a, max_points=100), rel=1e-12
    )


def test_swd_is_invariant_to_the_order_of_points():
    rng = np.random.default_rng(1)
    a, b = rng.random((400, 5)), rng.random((250, 5)) ** 2
    ref = sliced_wasserstein(a, b)
    assert sliced_wasserstein(a[rng.permutation(400)], b[rng.permutation(250)]) == pytest.approx(
        ref, rel=1e-6
    )


@pytest.mark.parametrize("n,m", [(300, 300), (300, 451), (17, 1000)])
def test_swd_in_1d_is_the_wasserstein_distance(n, m):
    rng = np.random.default_rng(n + m)
    a, b = rng.normal(size=n), rng.gamma(2.0, 0.7, size=m)
    # in 1D every unit projection is +-1, and W1 is invariant to a sign flip of both sets
    assert sliced_wasserstein(a, b) == pytest.approx(wasserstein_distance(a, b), rel=1e-5)


def test_swd_grows_linearly_with_a_shift():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2000, 3))
    e = np.array([1.0, 0.0, 0.0])
    d1 = sliced_wasserstein(x, x + 0.2 * e)
    d2 = sliced_wasserstein(x, x + 0.4 * e)
    # a shift by s moves every projection by s (theta . e): the SWD is s E|theta . e|
    assert d2 == pytest.approx(2 * d1, rel=1e-4)
    assert d1 == pytest.approx(0.2 * mean_abs_projection(3), rel=0.1)
    # two samples of Gaussians whose means differ by 0.5: the same, plus sampling noise
    y = rng.normal(size=(3000, 3)) + 0.5 * e
    assert sliced_wasserstein(x, y) == pytest.approx(0.5 * mean_abs_projection(3), abs=0.04)


def test_swd_is_deterministic_given_seed():
    rng = np.random.default_rng(3)
    a, b = rng.random((300, 4)), rng.random((200, 4)) * 1.5
    assert sliced_wasserstein(a, b, seed=5) == sliced_wasserstein(a, b, seed=5)
    assert sliced_wasserstein(a, b, seed=5) != sliced_wasserstein(a, b, seed=6)


def test_swd_rejects_bad_sets():
    with pytest.raises(MitextureError, match="dimension"):
        sliced_wasserstein(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(MitextureError, match="empty"):
        sliced_wasserstein(np.zeros((0, 3)), np.zeros((4, 3)))


# --------------------------------------------------------------------------- image features
def test_patches_lie_fully_inside_the_mask():
    rng = np.random.default_rng(4)
    h, w, size, stride = 23, 19, 7, 2
    image = rng.random((h, w, 3)).astype(np.float32)
    mask = np.zeros((h, w), np.float32)
    mask[1:21, 2:18] = 1.0
    mask[9:12, 8:10] = 0.0  # a hole
    image[mask < 0.5] = -1.0  # a value no foreground pixel has
    patches = extract_patches(image, mask, size, stride)
    expected = [
        image[y : y + size, x : x + size].ravel()
        for y in range(0, h - size + 1, stride)
        for x in range(0, w - size + 1, stride)
        if mask[y : y + size, x : x + size].all()
    ]
    assert patches.shape == (len(expected), size * size * 3) and len(expected) > 0
    np.testing.assert_array_equal(patches, np.stack(expected))
    assert patches.min() >= 0.0
    assert extract_patches(image[:5, :5], mask[:5, :5], size, stride).shape == (0, 147)


@pytest.mark.parametrize("box,out", [((40, 100), (51, 128)), ((20, 10), (128, 64))])
def test_foreground_crop_keeps_the_aspect(box, out):
    image = np.ones((300, 200, 3), np.float32)
    mask = np.zeros((300, 200), np.float32)
    bh, bw = box
    mask[50 : 50 + bh, 30 : 30 + bw] = 1.0
    image[50 : 50 + bh, 30 : 30 + bw] = [0.8, 0.2, 0.1]
    img, m = foreground_crop(image, mask, 128)
    assert img.shape == (*out, 3) and m.shape == out
    assert m.mean() > 0.95  # the box fills its crop
    np.testing.assert_allclose(img[m > 0.5].mean(0), [0.8, 0.2, 0.1], atol=0.03)
    with pytest.raises(MitextureError, match="empty foreground"):
        foreground_crop(image, np.zeros_like(mask))


def disc_photo(colour_top, colour_bottom, size=(120, 90)):
    """A disc with two coloured halves on white, and its mask."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    mask = (np.hypot(yy - h / 2, xx - w / 2) < 0.45 * min(h, w)).astype(np.float32)
    image = np.ones((h, w, 3), np.float32)
    image[(mask > 0) & (yy < h / 2)] = colour_top
    image[(mask > 0) & (yy >= h / 2)] = colour_bottom
    return image, mask


def test_colour_and_patch_swd_on_image_sets():
    red = disc_photo([0.8, 0.1, 0.1], [0.8, 0.1, 0.1])
    red_small = tuple(a[::2, ::2].copy() for a in red)
    blue = disc_photo([0.1, 0.1, 0.8], [0.1, 0.1, 0.8])
    # scale does not matter: every foreground is resized to 128 px first, and the white
    # fringe that resizing blends into the silhouette is un-composited away
    assert colour_swd([red], [red_small]) < 1e-4
    assert patch_swd([red], [red_small]) < 1e-4
    # every pixel differs by (0.7, 0, -0.7): a shift of the colour / patch distributions
    shift = np.linalg.norm([0.7, 0.0, -0.7])
    assert colour_swd([red], [blue]) == pytest.approx(shift * mean_abs_projection(3), rel=0.1)
    patch_shift = shift * 7  # sqrt(49) pixels per patch
    assert patch_swd([red], [blue]) == pytest.approx(
        patch_shift * mean_abs_projection(147), rel=0.1
    )


def test_mean_colour_and_block_copy_maps():
    top, bottom = np.array([0.9, 0.5, 0.1]), np.array([0.1, 0.3, 0.7])
    photo = disc_photo(top, bottom)
    mc = mean_colour_maps([photo], (16, 24))
    assert mc["albedo"].shape == (16, 24, 3) and mc["roughness"].shape == (16, 24, 1)
    np.testing.assert_allclose(mc["roughness"], 0.6)
    np.testing.assert_allclose(mc["metallic"], 0.0)
    # the mean is taken in sRGB (what the photos hold), then decoded to linear albedo
    np.testing.assert_allclose(mc["albedo"][0, 0], srgb_to_linear((top + bottom) / 2), atol=0.01)

    bc = block_copy_maps([photo], (64, 96), block=8, seed=0)
    assert bc["albedo"].shape == (64, 96, 3) and bc["metallic"].shape == (64, 96, 1)
    # every texel comes from inside the disc: one of its two colours (a blend at the split)
    alb = bc["albedo"].reshape(-1, 3)
    d = np.minimum(
        np.abs(alb - srgb_to_linear(top)).max(1), np.abs(alb - srgb_to_linear(bottom)).max(1)
    )
    assert np.quantile(d, 0.8) < 0.02 and (alb < 0.95).all()  # no white background
    again = block_copy_maps([photo], (64, 96), block=8, seed=0)
    np.testing.assert_array_equal(bc["albedo"], again["albedo"])


def test_detail_of_checkerboards_and_ramps():
    """|lap| of a one-pixel checkerboard is 4x its contrast; a ramp has none; grey has no
    chroma; red against green is all chroma in R - G."""
    yy, xx = np.mgrid[0:40, 0:40]
    check = ((yy + xx) % 2).astype(bool)[..., None]
    mask = np.ones((40, 40), np.float32)
    n_inside = (40 - 6) ** 2  # 3 px off the image border on every side
    grey = np.where(check, 0.8, 0.2) * np.ones(3)
    lum, chroma, n = detail_sums(grey, mask)
    assert n == n_inside
    assert lum / n == pytest.approx(4 * 0.6) and chroma == pytest.approx(0.0, abs=1e-9)
    rg = np.where(check, [1.0, 0.0, 0.5], [0.0, 1.0, 0.5])
    lum, chroma, n = detail_sums(rg, mask)
    assert lum / n == pytest.approx(4 * (0.7152 - 0.2126))
    assert chroma / n == pytest.approx(8.0)  # R - G alternates +-1; (R + G) / 2 - B is 0
    ramp = np.repeat((xx / 40.0)[..., None], 3, -1)
    assert detail_sums(ramp, mask)[:2] == pytest.approx((0.0, 0.0), abs=1e-9)


def test_detail_matches_an_independent_laplacian_and_erosion():
    from scipy import ndimage

    rng = np.random.default_rng(2)
    image = rng.random((50, 60, 3))
    yy, xx = np.mgrid[0:50, 0:60]
    mask = (np.hypot(yy - 25, xx - 28) < 20).astype(np.float32)
    mask[20:24, 10:40] = 0.0  # a slot the erosion must keep away from
    keep = ndimage.binary_erosion(mask > 0.5, np.ones((7, 7)), border_value=0)
    np.testing.assert_array_equal(erode(mask, 3), keep)
    lum = ndimage.laplace(image @ np.array([0.2126, 0.7152, 0.0722]))
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    chroma = np.abs(ndimage.laplace(r - g)) + np.abs(ndimage.laplace((r + g) / 2 - b))
    got = detail_sums(image, mask)
    assert got[2] == keep.sum() > 100
    assert got[0] == pytest.approx(np.abs(lum)[keep].sum(), rel=1e-9)
    assert got[1] == pytest.approx(chroma[keep].sum(), rel=1e-9)


def test_detail_of_a_set_is_scale_free_and_sees_chroma_grain():
    """A photo and its half-size copy have about the same detail (both are measured at
    128 px); per-pixel chroma noise of zero luminance raises chroma detail, not luminance."""
    top, bottom = [0.7, 0.6, 0.5], [0.5, 0.45, 0.4]
    photo = disc_photo(top, bottom, size=(256, 192))
    small = tuple(a[::2, ::2].copy() for a in photo)
    rng = np.random.default_rng(0)
    image, mask = photo
    noise = rng.normal(0, 0.03, image.shape[:2] + (1,)) * np.array([1.0, -0.2126 / 0.7152, 0])
    grainy = (np.clip(image + noise * (mask[..., None] > 0), 0, 1).astype(np.float32), mask)
    a, b, c = detail([photo]), detail([small]), detail([grainy])
    assert b["luminance"] == pytest.approx(a["luminance"], rel=0.35)
    assert c["chroma"] > 5 * a["chroma"]
    assert c["luminance"] < 2 * a["luminance"] + 0.01


def test_package_import_is_light():
    code = (
        "import sys, mitexture.evaluate; "
        "print(sorted(m for m in ('torch', 'mitsuba', 'drjit') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "[]", r.stderr


# --------------------------------------------------------------------------- the whole metric
T, RES, SPP = 64, 96, 8


def striped_maps(t: int = T) -> dict[str, np.ndarray]:
    """Vertical stripes (in u) of two colours, 8 texels wide."""
    u = np.arange(t)
    stripe = ((u // 8) % 2).astype(bool)[None, :, None]
    albedo = np.where(stripe, [0.6, 0.1, 0.05], [0.05, 0.3, 0.6]).astype(np.float32)
    return {
        "albedo": np.broadcast_to(albedo, (t, t, 3)).copy(),
        "roughness": np.full((t, t, 1), 0.5, np.float32),
        "metallic": np.zeros((t, t, 1), np.float32),
    }


@pytest.fixture(scope="module")
def sphere_photos(sphere, grad_env):
    """3 "photos" of the striped sphere under ``grad_env``, from views unlike the standard 4."""
    from mitexture.display import to_display
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import framing_distance, orbit_camera

    r = Renderer(sphere, grad_env, texture_res=T)
    dist = framing_distance(sphere.radius, 40.0)
    photos = []
    for i, az in enumerate((10.0, 130.0, 250.0)):
        cam = orbit_camera(az, 25.0, dist * 0.9, sphere.center, 40.0, RES)
        rgba = r.render(striped_maps(), cam, spp=SPP, seed=100 + i).detach().numpy()
        photos.append((to_display(rgba).astype(np.float32), np.clip(rgba[..., 3], 0, 1)))
    return photos


def test_true_texture_beats_the_mean_colour(sphere, grad_env, sphere_photos):
    kw = dict(res=RES, spp=SPP)
    truth = evaluate_appearance(sphere, striped_maps(), sphere_photos, grad_env, **kw)
    assert truth["colour_ratio"] < 0.5 and truth["patch_ratio"] < 0.5, truth
    assert truth["baseline_mean_colour"]["colour_swd"] == pytest.approx(
        truth["colour_swd"] / truth["colour_ratio"]
    )
    ratios = ("colour_ratio", "patch_ratio", "luminance_detail_ratio", "chroma_detail_ratio")
    block = truth["baseline_block_copy"]
    assert all(np.isfinite(block[k]) for k in ("colour_swd", "patch_swd", *ratios))
    # the photos' own texture seen from other views has about the photos' fine detail; the
    # flat baseline has less (shading only)
    assert 0.7 < truth["luminance_detail_ratio"] < 1.3, truth
    assert 0.7 < truth["chroma_detail_ratio"] < 1.3, truth
    flat = truth["baseline_mean_colour"]
    assert flat["chroma_detail_ratio"] < 0.5 * truth["chroma_detail_ratio"], flat
    assert truth["detail"]["chroma"] == pytest.approx(
        truth["chroma_detail_ratio"] * truth["photo_detail"]["chroma"]
    )
    assert truth["n_photos"] == 3 and truth["seconds"] > 0

    # the mean-colour maps are the baseline itself: same renders, same projections
    mean = evaluate_appearance(
        sphere, mean_colour_maps(sphere_photos, T), sphere_photos, grad_env, **kw
    )
    assert mean["colour_ratio"] == 1.0 and mean["patch_ratio"] == 1.0, mean

    green = {**striped_maps(), "albedo": np.full((T, T, 3), [0.05, 0.6, 0.05], np.float32)}
    wrong = evaluate_appearance(sphere, green, sphere_photos, grad_env, baselines=True, **kw)
    assert wrong["colour_ratio"] > 1.5 and wrong["patch_ratio"] > 1.0, wrong

    # per-texel colour speckle of no luminance: chroma grain the photos do not have (at 64
    # spp, so that the renders' own noise does not hide it)
    rng = np.random.default_rng(0)
    speckled = striped_maps()
    noise = rng.normal(0, 0.25, (T, T, 1)) * np.array([1.0, -0.2126 / 0.7152, 0.0])
    speckled["albedo"] = np.clip(speckled["albedo"] + noise, 0, 1).astype(np.float32)
    clean_64, grain_64 = (
        evaluate_appearance(sphere, m, sphere_photos, grad_env, res=RES, spp=64, baselines=False)
        for m in (striped_maps(), speckled)
    )
    assert grain_64["chroma_detail_ratio"] > 1.4 * clean_64["chroma_detail_ratio"], grain_64
    assert grain_64["luminance_detail_ratio"] < 1.25 * clean_64["luminance_detail_ratio"]

    plain = evaluate_appearance(sphere, green, sphere_photos, grad_env, baselines=False, **kw)
    assert "colour_ratio" not in plain and plain["colour_swd"] == wrong["colour_swd"]


def test_exposure_factor_meets_the_photos_median():
    rng = np.random.default_rng(7)
    rgb = rng.uniform(0.01, 0.4, (2, 16, 16, 3)).astype(np.float32)
    alpha = np.zeros((2, 16, 16, 1), np.float32)
    alpha[:, 4:12, 4:12] = 1.0
    alpha[:, 3, 4:12] = 0.7  # partly covered: premultiplied, counted un-premultiplied
    renders = list(np.concatenate([rgb * alpha, alpha], -1))
    k = exposure_factor(renders, 0.3)
    fg = alpha[..., 0] > 0.5
    lum = rgb[fg] @ np.array([0.2126, 0.7152, 0.0722])
    assert np.median(lum * k) == pytest.approx(0.3, rel=1e-5)
    # a brighter light (or an envmap x4) only changes the factor
    assert exposure_factor([r * [4, 4, 4, 1] for r in renders], 0.3) == pytest.approx(k / 4)
    black = [np.concatenate([np.zeros_like(rgb[0]), alpha[0]], -1)]
    assert exposure_factor(black, 0.3) == 1.0  # nothing to expose: left as it is
    # the photos' side: the median linear luminance of their sRGB foreground colours
    grey = np.full((10, 3), 0.5)
    assert photo_luminance(grey) == pytest.approx(float(srgb_to_linear(np.float64(0.5))))


def test_the_metric_does_not_see_the_envmap_brightness(sphere, grad_env, sphere_photos):
    """The same maps under the photos' envmap x0.25 / x4 score as under x1 once every
    texture is exposed to the photos; scored at the envmap's own brightness they do not."""
    from mitexture.evaluate.appearance import AppearanceScorer

    keys = ("colour_ratio", "patch_ratio", "luminance_detail_ratio", "chroma_detail_ratio")
    scorers = {
        match: AppearanceScorer(
            sphere, sphere_photos, grad_env, texture_res=T, match_exposure=match
        )
        for match in (True, False)
    }

    def scores(match: bool, scale: float, baselines: bool = True) -> dict:
        scorers[match].set_envmap(grad_env, scale=scale)
        # small views: the property holds at any size, and the test stays quick
        return scorers[match].score(striped_maps(), res=64, spp=4, baselines=baselines)

    ref = scores(True, 1.0)
    for scale in (0.25, 4.0):
        scaled = scores(True, scale)
        for k in keys:
            assert scaled[k] == pytest.approx(ref[k], rel=1e-3), (scale, k)
        assert scaled["exposure"] == pytest.approx(ref["exposure"] / scale, rel=1e-4)
        assert scaled["baseline_mean_colour"]["exposure"] == pytest.approx(
            ref["baseline_mean_colour"]["exposure"] / scale, rel=1e-4
        )
        # unexposed, a dim or a bright light is far from the photos whatever the texture
        raw = scores(False, scale, baselines=False)
        assert raw["exposure"] == 1.0 and not raw["exposure_matched"]
        assert raw["colour_swd"] > 10 * ref["colour_swd"], (scale, raw, ref)
        assert raw["patch_swd"] > 10 * ref["patch_swd"], (scale, raw, ref)


# --------------------------------------------------------------------------- a result folder
@pytest.fixture(scope="module")
def fitted(fit_sample, fitted_result, tmp_path_factory):
    """A tiny fitted result of the module's own and its views (RGBA PNGs: the photos,
    alpha = mask)."""
    out = tmp_path_factory.mktemp("evaluate") / "result"
    shutil.copytree(fitted_result, out)
    return out, fit_sample["views"]


def test_evaluate_result_folder(fitted, tmp_path):
    out, views = fitted
    scores = evaluate_run(out, views, clip=None, res=64, spp=4)["appearance"]
    assert scores["envmap"].endswith(("envmap.exr", "envmap.hdr"))
    assert scores["n_photos"] == 3
    for key in ("colour_swd", "patch_swd", "colour_ratio", "patch_ratio"):
        assert np.isfinite(scores[key]) and scores[key] >= 0, key
    for key in ("luminance_detail_ratio", "chroma_detail_ratio"):
        assert scores[key] >= 0 or math.isnan(scores[key]), key  # 32 px views: maybe no inside

    with pytest.raises(MitextureError, match="not found"):
        evaluate_run(tmp_path / "nowhere", views, clip=None)
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    for p in bare.glob("envmap.*"):
        p.unlink()
    with pytest.raises(MitextureError, match="no envmap"):
        evaluate_run(bare, views, clip=None, res=32, spp=1)
