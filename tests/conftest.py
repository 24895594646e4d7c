"""Shared fixtures: a tiny uv-sphere built in numpy and small envmaps.

The sphere's parameterisation is chosen so that the tests can reason about where every texel
lands:

* v = theta / pi, theta the polar angle from +Y: v = 0 (texture row 0, the top of the image
  array) is the north pole, so texels with v < 0.5 lie on the upper (y > 0) hemisphere.
* u = 0.5 faces +Z (the default camera side), u increases towards +X; the seam (u = 0 / 1) is
  at the back (-Z), invisible from a camera on +Z.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from mitexture.assets import MeshData


def uv_sphere(n_lat: int = 24, n_lon: int = 48, radius: float = 1.0) -> MeshData:
    """A unit uv-sphere with a split seam, outward winding, exact normals."""
    theta = np.linspace(0.0, np.pi, n_lat + 1)
    u = np.linspace(0.0, 1.0, n_lon + 1)
    phi = 2 * np.pi * u + np.pi  # u = 0.5 -> phi = 2 pi -> +Z
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    uu, _ = np.meshgrid(u, theta, indexing="xy")
    normals = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1)
    uv = np.stack([uu, th / np.pi], -1)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = idx[:-1, :-1], idx[1:, :-1]
    c, d = idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    verts = (normals * radius).reshape(-1, 3)
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cross, axis=1)
    faces = faces[area > 1e-10]  # the pole rows hold one degenerate triangle per quad
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = (cross * tri.mean(1)).sum(1) < 0
    faces[inward] = faces[inward][:, ::-1]
    return MeshData(
        vertices=verts.astype(np.float32),
        faces=faces.astype(np.int32),
        uv=uv.reshape(-1, 2).astype(np.float32),
        normals=normals.reshape(-1, 3).astype(np.float32),
        source="",
        key="test-uv-sphere",
    )


def gradient_envmap(h: int = 16, w: int = 32) -> np.ndarray:
    """A smooth, clearly non-constant envmap: bright warm sky, dim blue ground, an azimuth ramp."""
    y = np.linspace(1.0, 0.0, h, dtype=np.float32)[:, None, None]
    x = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :, None]
    env = (
        0.2
        + 1.5 * y * np.array([1.0, 0.8, 0.6], np.float32)
        + 0.6 * x * np.array([0.2, 0.5, 1.0], np.float32)
    )
    return np.ascontiguousarray(env.astype(np.float32))


@pytest.fixture(scope="session")
def sphere() -> MeshData:
    """Unit uv-sphere at the origin (see the module docstring for its uv layout)."""
    return uv_sphere()


@pytest.fixture(scope="session")
def white_env() -> np.ndarray:
    """A constant envmap of radiance 1."""
    return np.ones((8, 16, 3), np.float32)


@pytest.fixture(scope="session")
def grad_env() -> np.ndarray:
    """A small non-constant envmap (16 x 32)."""
    return gradient_envmap()


def constant_maps(t: int, albedo=0.5, roughness=0.5, metallic=0.0) -> dict[str, np.ndarray]:
    """Uniform (t, t, C) float32 maps."""
    return {
        "albedo": np.full((t, t, 3), albedo, np.float32),
        "roughness": np.full((t, t, 1), roughness, np.float32),
        "metallic": np.full((t, t, 1), metallic, np.float32),
    }


# --------------------------------------------------------------------------- diffusion models
@pytest.fixture
def hub_offline(monkeypatch, tmp_path):
    """No Hugging Face hub, and an empty hub cache so the user's own cache cannot leak into
    a test (use with ``pytestmark = pytest.mark.usefixtures("hub_offline")``)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hub"))
    monkeypatch.delenv("HF_HOME", raising=False)


def fake_cache_repo(hub, repo_id: str, source, commit: str):
    """``source`` as ``snapshot_download`` leaves a repo in the HF cache ``hub``:
    content-addressed blobs, a snapshot of relative symlinks to them, refs/main naming the
    commit. Returns the snapshot folder."""
    repo = hub / ("models--" + repo_id.replace("/", "--"))
    snapshot = repo / "snapshots" / commit
    for f in sorted(p for p in source.rglob("*") if p.is_file()):
        data = f.read_bytes()
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        blob.write_bytes(data)
        link = snapshot / f.relative_to(source)
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(blob, link.parent), link)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    return snapshot


@pytest.fixture(scope="session")
def tiny_sd_dirs(tmp_path_factory) -> dict:
    """Tiny random SD 1.5-style pipeline + ControlNet + TAESD folders (diffusers layout)."""
    from mitexture.testing.random_sd import save_random_sd

    return save_random_sd(tmp_path_factory.mktemp("tiny_sd"), "tiny", seed=0, tiny_vae=True)


@pytest.fixture(scope="session")
def tiny_models(tiny_sd_dirs):
    """The tiny models loaded through the real loader (frozen; tests must not modify them)."""
    from mitexture.guidance.models import load_diffusion_models

    return load_diffusion_models(str(tiny_sd_dirs["model"]), str(tiny_sd_dirs["controlnet"]))


def write_photos(folder, n: int = 3, size=(40, 48), seed: int = 0):
    """``n`` RGBA PNG "photos": a striped, coloured disc on a transparent background."""
    from mitexture.assets.images import save_png

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(n):
        cy, cx = h / 2 + rng.uniform(-3, 3), w / 2 + rng.uniform(-3, 3)
        r = min(h, w) * 0.38
        alpha = np.clip(r - np.hypot(yy - cy, xx - cx), 0, 1).astype(np.float32)
        stripes = 0.5 + 0.5 * np.sin((xx + yy) / 3.0 + i)
        rgb = np.stack([0.7 * stripes + 0.1, 0.2 + 0.0 * xx, 0.6 * (1 - stripes) + 0.1], -1)
        save_png(folder / f"{i:02d}.png", np.dstack([rgb, alpha]).astype(np.float32))
    return folder


# --------------------------------------------------------------------------- killed runs
@pytest.fixture
def kill_at(monkeypatch):
    """``kill_at(step)``: every optimisation loop run afterwards is interrupted (Ctrl-C) just
    before it takes ``step``; ``kill_at(None)`` lets runs go on again."""
    from mitexture.pipeline.trainer import Trainer

    real = Trainer.run_step

    def arm(step):
        if step is None:
            monkeypatch.setattr(Trainer, "run_step", real)
            return

        def dying(self, objective):
            if self.step == step:
                raise KeyboardInterrupt
            return real(self, objective)

        monkeypatch.setattr(Trainer, "run_step", dying)

    return arm


def state_maps(result_dir) -> dict:
    """The maps held by a result folder's checkpoint (the averaged parameters, baked)."""
    from mitexture.pipeline.result import load_result

    return load_result(result_dir).maps_from_checkpoint()


def assert_resumed_like_whole(resumed: dict, whole: dict, at_kill: dict, rel: float = 1e-3):
    """A resumed run's maps equal the uninterrupted run's, to a tolerance far below how far
    the maps moved after the kill (so the check means something)."""
    for k in whole:
        moved = float(np.abs(whole[k] - at_kill[k]).max())
        diff = float(np.abs(resumed[k] - whole[k]).max())
        print(f"resume {k}: diff {diff:.2e}, moved after the kill {moved:.2e}")
        if k == "albedo":  # the albedo must move for the comparison to mean anything
            assert moved > 1e-3, "the maps did not move after the kill: the test proves nothing"
        assert diff <= rel * max(moved, 1e-4), k


def perturbed(unet, scale=0.05, seed=1):
    """A stand-in for a personalised (DreamBooth) UNet: the base one with every weight
    nudged by ``scale`` of its layer's mean magnitude."""
    import copy

    import torch

    u = copy.deepcopy(unet)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in u.parameters():
            p.add_(scale * p.abs().mean() * torch.randn(p.shape, generator=g))
    return u


@pytest.fixture
def restore_threads():
    """Give Dr.Jit's and torch's thread pools back their sizes after a test that caps them
    (render.threads caps them for the whole process)."""
    import drjit as dr
    import torch

    from mitexture.render import init

    init()
    before = (dr.thread_count(), torch.get_num_threads())
    yield
    dr.set_thread_count(before[0])
    torch.set_num_threads(before[1])


# --------------------------------------------------------------------------- a small fit
FIT_FAST = ["--texture-res", "32", "--spp", "1", "--quiet", "--set", "texture.levels=2"]
FIT_FAST += ["--set", "render.views_res=32", "--set", "render.views_spp=2"]
"""The flags of the smallest fit that still writes a whole result folder."""


@pytest.fixture(scope="session")
def fit_sample(tmp_path_factory) -> dict:
    """The procedural vase's fit case, made once for the session: 3 calibrated views of 32 px,
    the mesh and the sky (``write_sample``'s dict). Read only."""
    from mitexture.testing.procedural import write_sample

    return write_sample(
        tmp_path_factory.mktemp("fit_sample"),
        n_views=3,
        res=32,
        texture_res=32,
        spp=8,
        sky_width=32,
    )


def fit_argv(sample, out, *extra, mesh=None, views=None) -> list[str]:
    """``mitexture fit`` on ``sample`` into ``out`` with :data:`FIT_FAST` and ``extra``."""
    argv = [
        "fit", "--views", views or sample["views"], "--mesh", mesh or sample["mesh"],
        "--envmap", sample["envmap"], "--out", out, *FIT_FAST, *extra,
    ]  # fmt: skip
    return [str(a) for a in argv]


@pytest.fixture(scope="session")
def fitted_result(fit_sample, tmp_path_factory) -> Path:
    """A finished 6-step fit of :func:`fit_sample`, made once for the session. Read only:
    a test that changes a result works on :func:`result_copy`."""
    from mitexture.cli import main

    out = tmp_path_factory.mktemp("fitted") / "result"
    assert main(fit_argv(fit_sample, out, "--steps", "6")) == 0
    return out


@pytest.fixture
def result_copy(fitted_result, tmp_path) -> Path:
    """A copy of :func:`fitted_result` of the test's own, to damage, export or relight."""
    import shutil

    return Path(shutil.copytree(fitted_result, tmp_path / "r"))
