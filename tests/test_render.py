"""Renderer contracts on tiny scenes: AOVs and the ControlNet-normal convention, in-place
camera/envmap swaps, energy, uv orientation and map validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import constant_maps, gradient_envmap

from mitexture.errors import MitextureError
from mitexture.render import bridge
from mitexture.render.bridge import Renderer
from mitexture.render.camera import orbit_camera

RES = 32
DIST = 3.0
FOV = 40.0


def sphere_normal_map(res: int, dist: float, fov_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Analytic ControlNet-normal map of a unit sphere centred on the optical axis.

    Returns (encoded normals (res, res, 3), hit mask) at the pixel centres. Camera frame is
    Mitsuba's: +x left, +y up, +z forward; image column j grows to the right (= -x) and row i
    downwards (= -y). The result does not depend on the camera's pose.
    """
    t = np.tan(np.radians(fov_deg) / 2)
    c = (np.arange(res) + 0.5) / res * 2 - 1  # -1 .. 1, left->right / top->bottom
    x = -c[None, :] * t * np.ones((res, 1))
    y = -c[:, None] * t * np.ones((1, res))
    d = np.stack([x, y, np.ones_like(x)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    centre = np.array([0.0, 0.0, dist])
    b = d @ centre
    disc = b**2 - (dist**2 - 1)
    hit = disc > 0
    s = b - np.sqrt(np.maximum(disc, 0))
    n = d * s[..., None] - centre
    enc = np.stack([n[..., 0], n[..., 1], -n[..., 2]], -1) * 0.5 + 0.5
    enc[~hit] = (0.5, 0.5, 1.0)
    return enc, hit


@pytest.fixture(scope="module")
def renderer(sphere):
    return Renderer(sphere, gradient_envmap(), texture_res=16)


@pytest.mark.parametrize("az, el", [(0.0, 0.0), (90.0, 0.0), (37.0, 25.0)])
def test_normal_aov_is_camera_space_controlnet_convention(renderer, az, el):
    cam = orbit_camera(az, el, DIST, fov_x_deg=FOV, width=RES)
    aov = renderer.render_aov(cam, spp=16, seed=1)
    n, mask, depth = aov["normal"], aov["mask"], aov["depth"]
    assert n.shape == (RES, RES, 3) and mask.shape == (RES, RES) and depth.shape == (RES, RES)

    full = mask > 0.999
    row, col = RES // 2, RES // 2
    left = np.flatnonzero(full[row])[0]
    right = np.flatnonzero(full[row])[-1]
    top = np.flatnonzero(full[:, col])[0]
    bottom = np.flatnonzero(full[:, col])[-1]
    # image left = normals pointing to the viewer's left = R high; image top = G high
    assert n[row, left, 0] > 0.8 and n[row, right, 0] < 0.2
    assert n[top, col, 1] > 0.8 and n[bottom, col, 1] < 0.2
    assert abs(n[row, left, 1] - 0.5) < 0.1 and abs(n[top, col, 0] - 0.5) < 0.1
    centre = n[row - 1 : row + 1, col - 1 : col + 1].reshape(-1, 3)
    assert np.all(centre[:, 2] > 0.98)
    # background: exactly the ControlNet "no surface" colour
    assert np.array_equal(n[mask == 0], np.broadcast_to([0.5, 0.5, 1.0], n[mask == 0].shape))
    assert np.all(mask[[0, 0, -1, -1], [0, -1, 0, -1]] == 0)
    assert np.all(mask[row - 1 : row + 1, col - 1 : col + 1] > 0.999)

    # the whole map against the analytic sphere (tessellation and pixel footprint: ~1e-2)
    expected, hit = sphere_normal_map(RES, DIST, FOV)
    inside = full & hit
    assert inside.sum() > 0.5 * RES * RES
    assert np.abs(n[inside] - expected[inside]).max() < 0.06
    assert np.abs(n[inside] - expected[inside]).mean() < 0.01

    # depth: distance along the central ray to the front of the unit sphere
    assert abs(depth[row - 1 : row + 1, col - 1 : col + 1].mean() - (DIST - 1)) < 0.02
    assert np.all(depth[mask == 0] == 0)
    # normal_world is unit length on the surface, zero off it
    nw = aov["normal_world"]
    assert np.allclose(np.linalg.norm(nw[full], axis=-1), 1.0, atol=1e-3)
    assert np.all(nw[mask == 0] == 0)


def test_normal_world_matches_the_rotated_camera_space_normals(renderer):
    cam = orbit_camera(90.0, 0.0, DIST, fov_x_deg=FOV, width=RES)
    aov = renderer.render_aov(cam, spp=16, seed=1)
    row = RES // 2
    left = np.flatnonzero(aov["mask"][row] > 0.999)[0]
    # camera on +X looking at -X: the viewer's left is world +Z
    assert aov["normal_world"][row, left, 2] > 0.6


def test_camera_and_envmap_swaps_reuse_the_scene(sphere, monkeypatch):
    r = Renderer(sphere, gradient_envmap(), texture_res=8)
    scene = r.scene
    maps = constant_maps(8, 0.6, 0.5, 0.0)

    def no_rebuild(*args, **kwargs):
        raise AssertionError("scene rebuilt")

    monkeypatch.setattr(bridge, "build_scene", no_rebuild)
    cam_a = orbit_camera(0.0, 0.0, DIST, width=RES)
    cam_b = orbit_camera(180.0, 30.0, DIST, width=RES)
    img_a = r.render(maps, cam_a, spp=16, seed=0).numpy()
    img_b = r.render(maps, cam_b, spp=16, seed=0).numpy()
    # the gradient envmap lights the back (+Z sky side vs -Z) and the top differently
    assert np.abs(img_a - img_b).mean() > 0.01
    img_a2 = r.render(maps, cam_a, spp=16, seed=0).numpy()
    np.testing.assert_allclose(img_a2, img_a, atol=1e-6)  # same seed, same camera: same image

    # envmap of another resolution, then the scale: linear in the emitted radiance
    env2 = gradient_envmap(32, 64)[:, ::-1] * np.array([0.3, 1.0, 2.0], np.float32)
    r.set_envmap(np.ascontiguousarray(env2))
    img_c = r.render(maps, cam_a, spp=16, seed=0).numpy()
    assert np.abs(img_c - img_a).mean() > 0.01
    assert img_c[RES // 2, RES // 2, 2] > img_c[RES // 2, RES // 2, 0]  # the new env is bluer
    r.set_envmap(scale=2.0)
    img_d = r.render(maps, cam_a, spp=16, seed=0).numpy()
    np.testing.assert_allclose(img_d[..., :3], 2 * img_c[..., :3], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(img_d[..., 3], img_c[..., 3])
    # a different image size is a new film, still the same scene
    img_e = r.render(maps, cam_a.with_size(24, 16), spp=4).numpy()
    assert img_e.shape == (16, 24, 4)
    assert r.scene is scene


def test_set_envmap_padding_matches_mitsuba(sphere):
    import mitsuba as mi

    r = Renderer(sphere, np.ones((8, 16, 3), np.float32), texture_res=8)
    rng = np.random.default_rng(3)
    env = rng.uniform(0.1, 3.0, (12, 20, 3)).astype(np.float32)
    r.set_envmap(env)
    ours = np.array(r.params["emitter.data"])
    ref_scene = mi.load_dict(
        {"type": "scene", "emitter": {"type": "envmap", "bitmap": mi.Bitmap(env)}}
    )
    theirs = np.array(mi.traverse(ref_scene)["emitter.data"])
    assert ours.shape == theirs.shape == (12, 22, 3)
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(ours[:, 1:-1], env)
    np.testing.assert_array_equal(ours[:, 0], env[:, -1])
    np.testing.assert_array_equal(ours[:, -1], env[:, 0])


def test_envmap_rotation_is_a_turn_about_up(sphere):
    """Rotating by +90 deg about +Y carries +Z (image centre) to +X (column W/4), which equals
    rolling the equirect image left by a quarter."""
    env = gradient_envmap(16, 32)
    env[4:8, 14:18] += np.array([8.0, 0.0, 0.0], np.float32)  # a red blob near +Z, above horizon
    env = np.ascontiguousarray(env)
    maps = constant_maps(8, 0.8, 0.3, 0.0)
    cam = orbit_camera(60.0, 10.0, DIST, width=24)
    r = Renderer(sphere, env, texture_res=8, envmap_rotation_deg=90.0)
    rotated = r.render(maps, cam, spp=256, seed=2).numpy()
    r.set_envmap(np.roll(env, -8, axis=1), rotation_deg=0.0)
    rolled_ok = r.render(maps, cam, spp=256, seed=2).numpy()
    r.set_envmap(np.roll(env, 8, axis=1))
    rolled_wrong = r.render(maps, cam, spp=256, seed=2).numpy()
    err_ok = np.abs(rotated - rolled_ok).mean()
    err_wrong = np.abs(rotated - rolled_wrong).mean()
    assert err_ok < 0.25 * err_wrong, (err_ok, err_wrong)


def test_white_furnace_energy(sphere, white_env):
    """Uniform radiance 1, white albedo, roughness 1, metallic 0, direct light only.

    A white Lambertian sphere (convex: no self-shadowing, no interreflection) reflects exactly
    radiance 1 everywhere. The principled BSDF is not Lambertian: Disney diffuse at roughness 1
    has a retro-reflective Fresnel factor (F_D90 = 0.5 + 2 cos^2 theta_d > 1 near normal
    view) and a dielectric specular lobe (F0 = 0.04 at specular 0.5) is added on top, so the
    centre is a few percent above 1. Converged (4096 spp) centre mean: 1.047; specular-only
    (albedo 0): 0.0128. Bounds [0.95, 1.15] leave MC noise margin at 256 spp and would catch
    a missing 1/pi, a doubled light, a lost diffuse lobe or an envmap scale bug.
    """
    r = Renderer(sphere, white_env, texture_res=4)
    cam = orbit_camera(0.0, 0.0, DIST, width=RES)
    c = RES // 2
    patch = (slice(c - 3, c + 3), slice(c - 3, c + 3))
    img = r.render(constant_maps(4, 1.0, 1.0, 0.0), cam, spp=256, seed=0).numpy()
    centre = img[patch][..., :3].mean()
    assert 0.95 < centre < 1.15, centre
    assert np.allclose(img[patch][..., 3], 1.0)
    assert np.all(img[0, 0] == 0)  # emitters hidden: background is transparent black
    # the diffuse part is linear in albedo and the specular part does not depend on it
    # (metallic 0), so the image is affine in albedo: I(0.5) = (I(0) + I(1)) / 2 exactly
    img0 = r.render(constant_maps(4, 0.0, 1.0, 0.0), cam, spp=256, seed=0).numpy()
    img_half = r.render(constant_maps(4, 0.5, 1.0, 0.0), cam, spp=256, seed=0).numpy()
    np.testing.assert_allclose(img_half, (img0 + img) / 2, atol=2e-5)
    # with albedo 0 only the specular lobe remains
    assert 0.005 < img0[patch][..., :3].mean() < 0.06


def test_uv_orientation(sphere, grad_env):
    """v < 0.5 (texture rows 0..T/2) is the upper hemisphere; u > 0.5 is the +X side."""
    t = 16
    albedo = np.zeros((t, t, 3), np.float32)
    albedo[: t // 2, :, 0] = 1.0  # top rows red
    albedo[t // 2 :, :, 1] = 1.0  # bottom rows green
    albedo[:, t // 2 :, 2] = 1.0  # right columns (u > 0.5) get blue
    maps = constant_maps(t, 0.0, 1.0, 0.0)
    maps["albedo"] = albedo
    r = Renderer(sphere, np.ones((8, 16, 3), np.float32), texture_res=t)
    cam = orbit_camera(0.0, 0.0, DIST, width=RES)  # on +Z: image right = world +X
    img = r.render(maps, cam, spp=16, seed=0).numpy()
    a = img[..., 3] > 0.999
    top, bottom = a.copy(), a.copy()
    top[RES // 2 - 2 :] = False
    bottom[: RES // 2 + 2] = False
    assert img[top, 0].mean() > 0.5 and img[top, 1].mean() < 0.1
    assert img[bottom, 1].mean() > 0.5 and img[bottom, 0].mean() < 0.1
    left, right = a.copy(), a.copy()
    left[:, RES // 2 - 2 :] = False
    right[:, : RES // 2 + 2] = False
    assert img[right, 2].mean() > 0.5 and img[left, 2].mean() < 0.1


def test_maps_as_numpy_or_plain_tensors(sphere, grad_env):
    r = Renderer(sphere, grad_env, texture_res=8)
    cam = orbit_camera(20.0, 10.0, DIST, width=16)
    maps = constant_maps(8, 0.4, 0.6, 0.2)
    ref = r.render(maps, cam, spp=8, seed=5)
    assert isinstance(ref, torch.Tensor) and ref.shape == (16, 16, 4) and ref.dtype == torch.float32
    assert not ref.requires_grad
    as_torch = r.render({k: torch.from_numpy(v) for k, v in maps.items()}, cam, spp=8, seed=5)
    np.testing.assert_allclose(as_torch.numpy(), ref.numpy(), atol=1e-6)
    # float64 and 2-D single-channel maps are converted
    mixed = {
        "albedo": maps["albedo"].astype(np.float64),
        "roughness": maps["roughness"][..., 0],
        "metallic": torch.from_numpy(maps["metallic"][..., 0]),
    }
    np.testing.assert_allclose(r.render(mixed, cam, spp=8, seed=5).numpy(), ref.numpy(), atol=1e-6)
    # a texture resolution other than the one the scene was built with
    big = constant_maps(32, 0.4, 0.6, 0.2)
    np.testing.assert_allclose(r.render(big, cam, spp=8, seed=5).numpy(), ref.numpy(), atol=1e-5)
    # only the map that asks for grad gets one
    t = {k: torch.from_numpy(v.copy()) for k, v in maps.items()}
    t["albedo"].requires_grad_(True)
    out = r.render(t, cam, spp=8, seed=5)
    assert out.requires_grad
    out.sum().backward()
    assert t["albedo"].grad is not None and t["albedo"].grad.abs().sum() > 0
    assert t["roughness"].grad is None and t["metallic"].grad is None
    np.testing.assert_allclose(out.detach().numpy(), ref.numpy(), atol=1e-6)


@pytest.mark.parametrize(
    "name, shape",
    [
        ("albedo", (8, 8, 1)),
        ("albedo", (8, 8)),
        ("albedo", (8, 8, 4)),
        ("roughness", (8, 8, 3)),
        ("metallic", (2, 8, 8, 1)),
        ("metallic", (8,)),
    ],
)
def test_wrong_map_shapes_raise(sphere, grad_env, name, shape):
    r = _shared_small_renderer(sphere, grad_env)
    maps = constant_maps(8)
    maps[name] = np.zeros(shape, np.float32)
    with pytest.raises(MitextureError, match=name):
        r.render(maps, orbit_camera(0.0, 0.0, DIST, width=8), spp=1)


def test_bad_envmap_shape_raises(sphere, grad_env):
    r = _shared_small_renderer(sphere, grad_env)
    with pytest.raises(MitextureError):
        r.set_envmap(np.ones((8, 16), np.float32))
    with pytest.raises(MitextureError):
        r.set_envmap(np.ones((8, 16, 4), np.float32))


_small: dict = {}


def _shared_small_renderer(sphere, env) -> Renderer:
    if "r" not in _small:
        _small["r"] = Renderer(sphere, env, texture_res=8)
    return _small["r"]


def test_envmap_scale_change_reuses_the_compiled_kernels(sphere, grad_env):
    """A new scale must not be baked into the kernels as a literal (each new value would
    recompile them, ~1 s per render step)."""
    import drjit as dr

    r = Renderer(sphere, grad_env, texture_res=8)
    cam = orbit_camera(10.0, 10.0, DIST, width=16)
    maps = constant_maps(8)
    r.render(maps, cam, spp=4, seed=0)
    r.set_envmap(scale=float(np.random.default_rng().uniform(1.5, 2.5)))  # a never-seen value
    dr.kernel_history()  # clear
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        r.render(maps, cam, spp=4, seed=0)
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in history if k.get("type") == dr.KernelType.JIT]
    assert jit and all(k.get("cache_hit") for k in jit), [k.get("cache_hit") for k in jit]


def test_an_open_surface_is_textured_from_behind_too():
    """A single quad (an open mesh) under a uniform sky looks the same from its back as from
    its front: the BSDF is two-sided, so inner sides seen through openings are not black."""
    from mitexture.assets.mesh import MeshData

    v = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    quad = MeshData(v, f, uv, np.tile(np.float32([0, 0, 1]), (4, 1)))
    r = Renderer(quad, np.ones((8, 16, 3), np.float32), texture_res=4)
    maps = constant_maps(4, 0.6, 0.8, 0.0)
    front = r.render(maps, orbit_camera(0.0, 0.0, 4.0, width=24), spp=16, seed=0).numpy()
    back = r.render(maps, orbit_camera(180.0, 0.0, 4.0, width=24), spp=16, seed=0).numpy()
    on = (front[..., 3] > 0.999) & (back[..., 3] > 0.999)
    assert on.sum() > 50
    f_mean, b_mean = front[on, :3].mean(), back[on, :3].mean()
    assert f_mean > 0.3 and abs(b_mean - f_mean) < 0.05 * f_mean


def test_the_multijitter_sampler_is_unbiased_with_less_noise_at_the_same_spp(sphere):
    """render.sampler multijitter: under a small bright window (light from a few directions,
    where a fit's noise comes from) the same mean as independent samples, with less
    variance from seed to seed at a fit's 8 spp."""
    env = np.full((32, 64, 3), 0.05, np.float32)
    env[6:10, 20:26] = 40.0  # a window above and to the side
    cam = orbit_camera(20.0, 10.0, DIST, width=RES)
    maps = constant_maps(4, 0.6, 0.4, 0.0)
    stats = {}
    for kind in ("independent", "multijitter"):
        r = Renderer(sphere, env, texture_res=4, sampler=kind)
        imgs = np.stack([r.render(maps, cam, spp=8, seed=s).numpy()[..., :3] for s in range(12)])
        stats[kind] = (imgs.mean(0), imgs.var(0).mean())
    (mean_i, var_i), (mean_m, var_m) = stats["independent"], stats["multijitter"]
    assert var_m < 0.7 * var_i, (var_m, var_i)
    hit = mean_i.sum(-1) > 0
    # unbiased: the means agree to within their own noise (12 x 8 samples each)
    assert abs(mean_m[hit].mean() - mean_i[hit].mean()) < 0.05 * mean_i[hit].mean()
