"""Thousands of render + backward steps must neither crash nor leak (mitsuba3 issue #662:
SVBRDF optimisations crashing after hundreds of renders).

Run with ``scripts/test.sh -m slow -s`` (``-s`` shows the timing and RSS numbers).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import gradient_envmap

from mitexture import scenes
from mitexture.assets import MeshData
from mitexture.render.bridge import Renderer
from mitexture.render.camera import orbit_camera
from mitexture.texture.bitmap import BitmapTexture

SPOT = scenes.mesh("spot")
STEPS = 2000
WARMUP = 200
RES = 64
SPP = 4
TEX = 256


def rss_mb() -> float:
    """Resident set size of this process (VmRSS), in MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def load_mesh() -> MeshData:
    """Spot (a real mesh with uv seams), scaled to radius ~1."""
    import trimesh

    m = trimesh.load(SPOT, process=False, force="mesh")
    v = np.asarray(m.vertices, np.float32)
    v = (v - (v.min(0) + v.max(0)) / 2) / np.linalg.norm(v.max(0) - v.min(0)) * 2  # radius ~1
    uv = np.asarray(m.visual.uv, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]  # OBJ origin bottom-left -> Mitsuba's top-left
    return MeshData(
        v,
        np.asarray(m.faces, np.int32),
        uv,
        np.asarray(m.vertex_normals, np.float32),
        source=str(SPOT),
    )


def soak_scene(metallic: bool = True):
    """Spot under a smooth envmap, 16 random cameras, and reference maps: a checker albedo,
    roughness varying with it, metallic too unless ``metallic`` is False."""
    mesh = load_mesh()
    r = Renderer(mesh, gradient_envmap(32, 64), texture_res=TEX)
    rng = np.random.default_rng(0)
    cams = [
        orbit_camera(az, el, 3.0, width=RES)
        for az, el in zip(rng.uniform(-180, 180, 16), rng.uniform(-20, 50, 16), strict=True)
    ]
    yy, xx = np.mgrid[0:TEX, 0:TEX]
    checker = ((yy // 32 + xx // 32) % 2).astype(np.float32)[..., None]
    ref_maps = {
        "albedo": (0.2 + 0.6 * checker * np.array([1.0, 0.6, 0.3], np.float32)).astype(np.float32),
        "roughness": np.full((TEX, TEX, 1), 0.3, np.float32) + 0.5 * checker,
        "metallic": 0.6 * (1 - checker) if metallic else np.zeros((TEX, TEX, 1), np.float32),
    }
    return mesh, r, cams, ref_maps


@pytest.mark.slow
def test_two_thousand_fit_steps_do_not_crash_or_leak():
    if not Path("/proc/self/status").exists():
        pytest.skip("needs /proc/self/status for RSS")
    _, r, cams, ref_maps = soak_scene()
    refs = [r.render(ref_maps, c, spp=64, seed=1000 + i) for i, c in enumerate(cams)]

    tex = BitmapTexture(res=TEX, levels=3)
    opt = torch.optim.Adam(tex.parameters(), lr=0.01)
    rss, losses, t0 = {}, [], time.perf_counter()
    for step in range(1, STEPS + 1):
        i = step % len(cams)
        img = r.render(tex.maps(), cams[i], spp=SPP, seed=step)
        loss = (img - refs[i]).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step % 50 == 0:
            # exercise the in-place envmap update; 0 and 360 deg light alike, so the
            # references stay valid
            r.set_envmap(rotation_deg=360.0 * (step // 50 % 2), scale=1.0)
        if step in (1, WARMUP, 500, 1000, 1500, STEPS):
            rss[step] = rss_mb()
            print(
                f"step {step:5d}  loss {np.mean(losses[-50:]):.4f}  RSS {rss[step]:.0f} MB  "
                f"{time.perf_counter() - t0:.1f} s"
            )
    elapsed = time.perf_counter() - t0
    growth = rss[STEPS] - rss[WARMUP]
    print(
        f"{STEPS} steps in {elapsed:.1f} s ({1000 * elapsed / STEPS:.1f} ms/step), "
        f"RSS step {WARMUP}: {rss[WARMUP]:.0f} MB, step {STEPS}: {rss[STEPS]:.0f} MB "
        f"(+{growth:.0f} MB)"
    )
    assert np.all(np.isfinite(losses))
    # the fit actually ran (running mean 0.0375 -> ~0.017 by step 200 in the measured run);
    # afterwards the 4-spp loss creeps up slowly at this constant lr (0.017 -> 0.020 by step
    # 2000), so the end is only required to stay below the start
    first = np.mean(losses[:20])
    assert np.mean(losses[WARMUP - 50 : WARMUP + 50]) < 0.8 * first
    assert np.mean(losses[-100:]) < first
    assert growth < max(0.15 * rss[WARMUP], 150.0), rss


@pytest.mark.slow
def test_two_thousand_drjit_fit_steps_do_not_crash_or_leak():
    """fit's own loop as ``mitexture fit`` runs it (the Dr.Jit texture, loss, Adam and
    average, through the Trainer): 2000 steps, the loss falls, RSS stays flat."""
    from mitexture.config import FitConfig, load_config
    from mitexture.pipeline.fit import make_objective, make_trainer
    from mitexture.texture import make_texture

    if not Path("/proc/self/status").exists():
        pytest.skip("needs /proc/self/status for RSS")
    mesh, r, cams, ref_maps = soak_scene(metallic=False)
    # renders are premultiplied by coverage already, as fit's targets are
    targets = torch.from_numpy(
        np.stack([r.render_image(ref_maps, c, spp=64, seed=1000 + i) for i, c in enumerate(cams)])
    )
    cfg = load_config(
        FitConfig,
        overrides=[f"texture.res={TEX}", f"render.spp={SPP}", f"optim.steps={STEPS}"],
    )
    tex = make_texture(cfg, r.device, mesh=mesh, backend="drjit")
    trainer = make_trainer(cfg, tex)
    objective = make_objective(cfg, r, tex, cams, targets)
    rss, losses, t0 = {}, [], time.perf_counter()
    while trainer.step < STEPS:
        losses.append(trainer.run_step(objective)["loss"])
        step = trainer.step
        if step in (1, WARMUP, 500, 1000, 1500, STEPS):
            rss[step] = rss_mb()
            print(
                f"step {step:5d}  loss {np.mean(losses[-50:]):.5f}  RSS {rss[step]:.0f} MB  "
                f"{time.perf_counter() - t0:.1f} s"
            )
    growth = rss[STEPS] - rss[WARMUP]
    print(f"{STEPS} drjit fit steps, RSS +{growth:.0f} MB after step {WARMUP}")
    assert np.all(np.isfinite(losses))
    # measured: 0.051 over the first 5 steps, 0.024 at the end (the rest is the 8-spp
    # renders' own noise against the 64-spp references, which no fit removes)
    assert np.mean(losses[-100:]) < 0.7 * np.mean(losses[:5])
    assert growth < max(0.15 * rss[WARMUP], 150.0), rss
