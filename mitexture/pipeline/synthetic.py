"""Known-answer data made by the project's own renderer: calibrated views of a textured mesh.

Used by the bundled sample's fit views (:mod:`mitexture.scenes`), the procedural sample
(:mod:`mitexture.testing.procedural`), the tests and the benchmarks: render N views of a mesh
with ground-truth maps under an envmap, save them as a ``transforms.json`` folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..assets import MeshData


def fibonacci_views(
    n: int,
    center,
    radius: float,
    *,
    res: int = 256,
    fov_deg: float = 40.0,
    elevation_range=(-20.0, 60.0),
    seed: int = 0,
    margin: float = 1.1,
):
    """``n`` cameras spread evenly in azimuth (golden angle) and elevation around the mesh."""
    from ..render.camera import framing_distance, orbit_camera

    rng = np.random.default_rng(seed)
    dist = framing_distance(radius, fov_deg, margin)
    lo, hi = elevation_range
    offset = rng.uniform(0, 360)
    cams = []
    for i in range(n):
        az = (offset + i * 137.50776) % 360.0
        el = lo + (hi - lo) * (i + 0.5) / n
        cams.append(orbit_camera(az, el, dist, center, fov_deg, res))
    return cams


def striped_roughness(res: int, stripes: int = 8, lo: float = 0.25, hi: float = 0.8) -> np.ndarray:
    """(res, res, 1) roughness map with vertical stripes alternating between lo and hi."""
    x = (np.arange(res) + 0.5) / res
    row = np.where((np.floor(x * stripes) % 2) == 0, lo, hi).astype(np.float32)
    return np.broadcast_to(row[None, :, None], (res, res, 1)).copy()


def _renderer(mesh: MeshData, envmap: np.ndarray, maps: dict, max_depth: int):
    from ..config import RenderConfig
    from ..render.bridge import make_renderer

    return make_renderer(
        mesh, envmap, RenderConfig(max_depth=max_depth), texture_res=maps["albedo"].shape[:2]
    )


def render_views(renderer, maps: dict, cameras, *, spp: int = 64, seed: int = 12345) -> np.ndarray:
    """(N, H, W, 4) straight-alpha linear images of ``maps`` from ``cameras``."""
    out = []
    for i, cam in enumerate(cameras):
        img = renderer.render_image(maps, cam, spp=spp, seed=seed + i).copy()
        a = img[..., 3:4]
        img[..., :3] = np.where(a > 1e-6, img[..., :3] / np.maximum(a, 1e-6), 0.0)
        out.append(img)
    return np.stack(out).astype(np.float32)


def write_fit_case(
    folder: Path,
    mesh: MeshData,
    maps: dict,
    envmap: np.ndarray,
    *,
    n_views: int = 24,
    res: int = 256,
    spp: int = 64,
    seed: int = 0,
    max_depth: int = 2,
    fmt: str = "exr",
) -> Path:
    """Render ``n_views`` calibrated views of ``mesh`` with ``maps`` into ``folder``."""
    from ..assets.views import save_views

    r = _renderer(mesh, envmap, maps, max_depth)
    cams = fibonacci_views(n_views, mesh.center, mesh.radius, res=res, seed=seed)
    images = render_views(r, maps, cams, spp=spp, seed=seed * 7919 + 1)
    save_views(folder, images, np.stack([c.to_world for c in cams]), cams[0].fov_x_deg, fmt=fmt)
    return Path(folder)


def relit_psnr(
    mesh: MeshData,
    gt_maps: dict,
    maps: dict,
    envmap: np.ndarray,
    cameras,
    *,
    spp: int = 64,
    max_depth: int = 2,
) -> float:
    """Foreground sRGB PSNR between renders of ``maps`` and ``gt_maps`` under ``envmap``.

    The two are rendered with different seeds, so Monte Carlo noise counts against the
    fit exactly as it would against a re-render of the ground truth.
    """
    from .fit import psnr_foreground

    gt = render_views(
        _renderer(mesh, envmap, gt_maps, max_depth), gt_maps, cameras, spp=spp, seed=1000
    )
    fit = render_views(_renderer(mesh, envmap, maps, max_depth), maps, cameras, spp=spp, seed=2000)
    vals = []
    for a, b in zip(fit, gt, strict=False):
        a = a.copy()
        b = b.copy()
        a[..., :3] *= a[..., 3:4]
        b[..., :3] *= b[..., 3:4]
        vals.append(psnr_foreground(a, b))
    return float(np.mean(vals))
