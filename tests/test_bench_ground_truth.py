"""The fit benchmarks' independent ground truth (benchmarks/ground_truth.py) agrees with
mitexture's conventions: the same scene renders the same through both renderers, its view
folders and meshes read back through mitexture's own loaders as written."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import ground_truth as gt  # noqa: E402


def _surface(mesh) -> gt.Surface:
    return gt.Surface(
        np.asarray(mesh.vertices, np.float64),
        np.asarray(mesh.faces, np.int64),
        np.asarray(mesh.uv, np.float64),
        np.asarray(mesh.normals, np.float64),
    )


def _asymmetric_albedo(n: int = 32) -> np.ndarray:
    """Red on the left half of the texture, blue in its top quarter: any flip shows."""
    a = np.full((n, n, 3), 0.5, np.float32)
    a[:, : n // 2] = [0.8, 0.1, 0.1]
    a[: n // 4] = [0.1, 0.2, 0.8]
    return a


def test_renders_as_mitexture_does(sphere, grad_env):
    from mitexture.render.bridge import make_renderer
    from mitexture.render.camera import Camera

    s = _surface(sphere)
    albedo = _asymmetric_albedo()
    rough = np.full((4, 4, 1), 0.6, np.float32)
    metal = np.zeros((4, 4, 1), np.float32)
    c2w = gt.look_at((1.5, 1.2, 2.5), (0.0, 0.0, 0.0))
    ours = gt.render(
        s, gt.Maps(albedo, rough, metal), grad_env, [c2w], res=32, spp=16, max_depth=2
    )[0]
    cam = Camera(c2w @ np.diag([-1.0, 1.0, -1.0, 1.0]), gt.FOV_X_DEG, 32, 32)
    r = make_renderer(sphere, grad_env, texture_res=albedo.shape[:2])

    def theirs(a):
        img = r.render_image({"albedo": a, "roughness": rough, "metallic": metal}, cam, spp=16)
        return img[..., :3], img[..., 3]

    def err(x, y):
        return float(np.abs(x[0] - y[0]).mean()), float(np.abs(x[1] - y[1]).mean())

    same = err(ours, theirs(albedo))
    assert same[1] < 0.01  # the same silhouette
    flipped = err(ours, theirs(albedo[::-1].copy()))  # the texture's v flipped
    mirrored = err(ours, theirs(albedo[:, ::-1].copy()))
    assert same[0] < 0.3 * min(flipped[0], mirrored[0])
    assert same[0] < 0.02  # (equal in fact: the same Mitsuba scene, seed 0 in both)


def test_views_read_back_by_mitexture(tmp_path):
    from mitexture.assets.views import GL_TO_MITSUBA, load_views

    c2ws = [gt.look_at((0.0, 0.5, 3.0), (0, 0, 0)), gt.look_at((2.0, 1.0, -1.0), (0, 0, 0))]
    rng = np.random.default_rng(0)
    straight = rng.uniform(0.05, 0.9, (2, 8, 8, 3)).astype(np.float32)
    alpha = np.clip(rng.uniform(-0.5, 1.5, (2, 8, 8)), 0, 1).astype(np.float32)
    images = [(straight[i] * alpha[i][..., None], alpha[i]) for i in range(2)]
    gt.write_views(tmp_path / "views", c2ws, images)
    v = load_views(tmp_path / "views")
    assert v.fov_x_deg == pytest.approx(gt.FOV_X_DEG)
    np.testing.assert_allclose(v.to_world, np.stack(c2ws) @ GL_TO_MITSUBA, atol=1e-12)
    np.testing.assert_allclose(v.images[..., 3], alpha, atol=1 / 255)
    # colour is stored straight (un-premultiplied), as a photo's with its mask
    seen = alpha > 0.05
    np.testing.assert_allclose(v.images[..., :3][seen], straight[seen], atol=0.02)


def test_obj_round_trip_and_mitexture_reads_the_same_uvs(tmp_path, sphere):
    from mitexture.assets.mesh import load_mesh

    s = _surface(sphere)
    path = gt.write_obj(tmp_path / "m.obj", s)
    back = gt.read_surface(path)
    corners = lambda m: np.concatenate([m.V[m.F], m.UV[m.F]], -1).reshape(-1, 5)  # noqa: E731
    np.testing.assert_allclose(corners(back), corners(s), atol=1e-6)
    np.testing.assert_allclose(back.N[back.F], s.N[s.F], atol=1e-6)
    theirs = load_mesh(path, cache_dir=tmp_path)
    np.testing.assert_allclose(theirs.uv[theirs.faces], s.UV[s.F], atol=1e-6)


def test_roughness_scores_of_the_truth(sphere):
    s = _surface(sphere)
    r = gt.striped_roughness(64)
    ok = gt.roughness_scores(s, r, s, gt.Maps(np.ones((4, 4, 3)), r, np.zeros((8, 8, 1))))
    assert ok["layout_iou"] == pytest.approx(1.0)
    assert ok["roughness_mae"] == pytest.approx(0.0, abs=1e-6)
    assert ok["roughness_mae_constant"] == pytest.approx(0.275, abs=0.01)
    moved = gt.Surface(s.V, s.F, s.UV * 0.5, s.N)  # another layout: no texel-space score
    assert gt.roughness_scores(s, r, moved, gt.Maps(r, r, r))["roughness_mae"] is None


def test_sun_holds_its_share_of_the_power():
    env = np.full((64, 128, 3), 0.5, np.float32)
    out = gt.add_sun(env, fraction=0.7, radius_deg=3.0)
    w = np.sin((np.arange(64) + 0.5) / 64 * np.pi)[:, None]
    lum = lambda e: float(((e @ [0.2126, 0.7152, 0.0722]) * w).sum())  # noqa: E731
    assert 1 - lum(env) / lum(out) == pytest.approx(0.7, abs=0.01)
    row = np.unravel_index(out[..., 0].argmax(), out.shape[:2])[0]
    assert 90 - (row + 0.5) / 64 * 180 == pytest.approx(40.0, abs=3.0)
