"""Using a finished result: regenerate its exports (``mitexture export``)."""

from __future__ import annotations

from pathlib import Path

from .result import load_result


def export_result(result: str | Path, *, fmt: str = "all", texture_res: int | None = None) -> list:
    """Regenerate a result's exports (and textures) from its checkpoint. At another
    ``texture_res`` than the run's they go to ``RESULT/exports/texture_<T>/``, beside the
    result's own files (which ``evaluate``, ``relight`` and the previews read), never over
    them."""
    from ..export import FORMATS, export_all
    from ..texture.dilate import chart_mask

    res = load_result(result)
    maps = res.maps_from_checkpoint(texture_res)
    formats = FORMATS if fmt == "all" else (fmt,)
    folder = res.path
    if texture_res is not None and int(texture_res) != res.config.texture.res:
        folder = res.path / "exports" / f"texture_{int(texture_res)}"
    return export_all(
        folder,
        res.mesh,
        maps,
        envmap_path=str(res.envmap_path),
        envmap_scale=res.config.envmap.scale,
        envmap_rotation_deg=res.config.envmap.rotation_deg,
        max_depth=res.config.render.max_depth,
        formats=formats,
        dilate_coverage=chart_mask(res.mesh, maps["albedo"].shape[0]),
    )
