"""Using a finished result: relight it under new envmaps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import MitextureError
from .result import load_result


def envmap_names(paths: list[Path]) -> list[str]:
    """One folder name per envmap: its file stem, made unique when two share one
    (``a/ok.exr`` and ``b/ok.exr`` -> ``a_ok``, ``b_ok``; then a counter)."""
    stems = [p.stem for p in paths]
    names = []
    for p, stem in zip(paths, stems, strict=True):
        name = stem if stems.count(stem) == 1 else f"{p.resolve().parent.name}_{stem}"
        base, k = name, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


def relight(
    result: str | Path,
    envmaps: list[str | Path],
    *,
    out: str | Path | None = None,
    n_views: int | None = None,
    turntable: int | None = None,
    res: int = 512,
    spp: int = 64,
    scale: float = 1.0,
    rotation_deg: float = 0.0,
    progress: bool = True,
) -> Path:
    """Render ``result`` under each envmap; write PNGs, a contact sheet and a turntable GIF."""
    from PIL import Image

    from ..assets.envmap import load_envmap
    from ..display import contact_sheet, save_picture, save_render_png, to_display, to_uint8
    from ..files import atomic_path
    from ..render.camera import framing_distance, orbit_camera, standard_views

    if not envmaps:
        raise MitextureError("relight needs at least one --envmap")
    for name, value in (("--scale", scale), ("--rotation", rotation_deg)):
        if not np.isfinite(value):
            raise MitextureError(f"{name} must be a finite number, not {value}")
    if scale <= 0:
        raise MitextureError(f"--scale must be > 0, not {scale}")
    envs = [(Path(e), load_envmap(e)) for e in envmaps]  # all checked before rendering
    names = envmap_names([p for p, _ in envs])
    loaded = load_result(result)
    mesh, maps = loaded.mesh, loaded.maps()
    out = Path(out) if out else Path(result) / "relight"
    out.mkdir(parents=True, exist_ok=True)
    r = loaded.renderer(envs[0][1], texture_res=maps["albedo"].shape[:2])
    if n_views:
        dist = framing_distance(mesh.radius, 40.0)
        views = {
            f"view_{i:02d}": orbit_camera(
                360.0 * i / n_views - 45.0, 15.0, dist, mesh.center, 40.0, res
            )
            for i in range(n_views)
        }
    else:
        views = standard_views(mesh.center, mesh.radius, res=res)
    rows = []
    from tqdm import tqdm

    bar = tqdm(
        total=len(envs) * len(views),
        desc="relight",
        unit="img",
        dynamic_ncols=True,
        disable=not progress,
    )
    for (_, env), folder in zip(envs, names, strict=True):
        r.set_envmap(env, scale=scale, rotation_deg=rotation_deg)
        row = []
        for name, cam in views.items():
            img = r.render_image(maps, cam, spp=spp, seed=3)
            save_render_png(out / folder / f"{name}.png", img)
            row.append(to_display(img))
            bar.update()
        rows.append(row)
    bar.close()
    save_picture(out / "contact_sheet.png", contact_sheet(rows))
    if turntable:
        r.set_envmap(envs[0][1], scale=scale, rotation_deg=rotation_deg)
        dist = framing_distance(mesh.radius, 40.0)
        frames = []
        for i in tqdm(
            range(turntable),
            desc="turntable",
            unit="frame",
            dynamic_ncols=True,
            disable=not progress,
        ):
            cam = orbit_camera(360.0 * i / turntable, 15.0, dist, mesh.center, 40.0, res)
            img = to_display(r.render_image(maps, cam, spp=max(4, spp // 4), seed=i))
            frames.append(Image.fromarray(to_uint8(img)))
        with atomic_path(out / "turntable.gif") as tmp:
            frames[0].save(
                tmp,
                format="GIF",
                save_all=True,
                append_images=frames[1:],
                duration=max(20, 4000 // turntable),
                loop=0,
            )
    return out
