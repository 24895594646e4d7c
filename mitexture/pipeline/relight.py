"""Using a finished result: relight it under new envmaps, regenerate its exports."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import MitextureError
from . import result as R


def load_result(result: str | Path):
    """(mesh, maps, config dict) of a finished or checkpointed result folder."""
    import yaml

    result = Path(result)
    if not result.is_dir():
        raise MitextureError(f"result folder not found: {result}")
    mesh = R.load_mesh_npz(result / R.CKPT / "mesh.npz")
    cfg_path = result / "config.yaml"
    if not cfg_path.is_file():
        cfg_path = result / R.CKPT / "config.yaml"
    cfg = yaml.safe_load(cfg_path.read_text()) if cfg_path.is_file() else {}
    if (result / "textures" / "albedo.exr").is_file():
        from ..export.textures import read_textures

        maps = read_textures(result / "textures")
    else:
        maps = maps_from_checkpoint(result)
    return mesh, maps, cfg


def maps_from_checkpoint(result: Path, texture_res: int | None = None) -> dict:
    """The maps held by ``checkpoints/state.pt``, baked at ``texture_res`` (default: the
    run's own resolution). A bitmap is resampled; a hash-grid field is queried anew at the
    texels of the new resolution."""
    import torch

    from ..config import FitConfig, TransferConfig, from_dict
    from .fit import ParamEMA, make_texture

    path = Path(result) / R.CKPT / "state.pt"
    if not path.is_file():
        raise MitextureError(f"no checkpoint in {path.parent}")
    try:
        state = torch.load(path, weights_only=False)
    except Exception as exc:
        raise MitextureError(f"checkpoint {path} is unreadable: {exc}") from None
    # a transfer run's config has the distillation sections; a fit's does not
    cls = TransferConfig if "guidance" in state["config"] else FitConfig
    cfg = from_dict(cls, state["config"])
    tex = make_texture(cfg, mesh=R.load_mesh_npz(Path(result) / R.CKPT / "mesh.npz"))
    tex.load_state_dict(state["texture"])
    if state.get("ema"):  # the averaged parameters are the result
        ema = ParamEMA(tex, 0.0)
        ema.load_state_dict(state["ema"])
        ema.copy_to(tex)
    return tex.bake(texture_res)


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
    from ..render.bridge import Renderer
    from ..render.camera import framing_distance, orbit_camera, standard_views
    from .render_io import contact_sheet, save_render_png, to_display

    if not envmaps:
        raise MitextureError("relight needs at least one --envmap")
    envs = [(Path(e), load_envmap(e)) for e in envmaps]  # all checked before rendering
    mesh, maps, cfg = load_result(result)
    out = Path(out) if out else Path(result) / "relight"
    out.mkdir(parents=True, exist_ok=True)
    max_depth = int(cfg.get("render", {}).get("max_depth", 2))
    r = Renderer(mesh, envs[0][1], texture_res=maps["albedo"].shape[:2], max_depth=max_depth)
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
    for path, env in envs:
        r.set_envmap(env, scale=scale, rotation_deg=rotation_deg)
        row = []
        for name, cam in views.items():
            img = r.render(maps, cam, spp=spp, seed=3).numpy()
            save_render_png(out / path.stem / f"{name}.png", img)
            row.append(to_display(img))
            bar.update()
        rows.append(row)
    bar.close()
    sheet = (np.clip(contact_sheet(rows), 0, 1) * 255 + 0.5).astype(np.uint8)
    Image.fromarray(sheet).save(out / "contact_sheet.png")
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
            img = to_display(r.render(maps, cam, spp=max(4, spp // 4), seed=i).numpy())
            frames.append(Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)))
        frames[0].save(
            out / "turntable.gif",
            save_all=True,
            append_images=frames[1:],
            duration=max(20, 4000 // turntable),
            loop=0,
        )
    return out


def export_result(result: str | Path, *, fmt: str = "all", texture_res: int | None = None) -> list:
    """Regenerate a result's exports (and textures) from its checkpoint."""
    import yaml

    from ..export import export_all
    from ..texture.dilate import chart_mask

    result = Path(result)
    if not result.is_dir():
        raise MitextureError(f"result folder not found: {result}")
    mesh = R.load_mesh_npz(result / R.CKPT / "mesh.npz")
    maps = maps_from_checkpoint(result, texture_res)
    res = maps["albedo"].shape[0]
    run = {}
    if (result / R.CKPT / "run.json").is_file():
        import json

        run = json.loads((result / R.CKPT / "run.json").read_text())
    cfg = {}
    if (result / "config.yaml").is_file():
        cfg = yaml.safe_load((result / "config.yaml").read_text()) or {}
    formats = ("glb", "obj", "mitsuba") if fmt == "all" else (fmt,)
    own_env = sorted(result.glob("envmap.*"))
    return export_all(
        result,
        mesh,
        maps,
        envmap_path=str(own_env[0]) if own_env else run.get("envmap"),
        envmap_scale=float(cfg.get("envmap", {}).get("scale", 1.0)),
        formats=formats,
        dilate_coverage=chart_mask(mesh, res),
    )
