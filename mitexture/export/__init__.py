"""Export of a textured result into the result folder layout of docs/conventions.md.

``DIR/textures/{albedo,roughness,metallic}.{png,exr}``, ``DIR/model.glb``,
``DIR/model.obj`` + ``model.mtl``, ``DIR/scene.xml`` + ``DIR/mesh.ply``. numpy / PIL / OpenEXR
only: no mitsuba, drjit or torch import.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..errors import MitextureError
from ..material import MAPS
from .gltf import write_glb
from .mitsuba_xml import default_camera, write_ply, write_scene_xml
from .obj import TEXTURE_DIR, write_obj
from .textures import as_map, read_textures, write_textures

__all__ = [
    "export_all",
    "read_textures",
    "write_glb",
    "write_obj",
    "write_ply",
    "write_scene_xml",
    "write_textures",
]

FORMATS = ("glb", "obj", "mitsuba")


def export_all(
    folder: str | os.PathLike,
    mesh: MeshData,
    maps: Mapping[str, np.ndarray],
    *,
    envmap_path: str | os.PathLike | None = None,
    envmap_scale: float = 1.0,
    envmap_rotation_deg: float = 0.0,
    max_depth: int = 2,
    formats: Iterable[str] = FORMATS,
    dilate_coverage: np.ndarray | None = None,
) -> list[Path]:
    """Write textures and every requested format of the result into ``folder``.

    ``maps`` holds linear float32 (H, W, C) maps (albedo required; roughness, metallic).
    With ``dilate_coverage`` ((H, W) bool, e.g. ``chart_mask``) every map first has its
    uncovered texels filled from the nearest covered texel, so bilinear lookups and mip-maps
    never pull in unwritten texels; maps of another resolution than the mask raise. The scene's
    sensor is a front view framing the mesh; its envmap is turned by ``envmap_rotation_deg``
    about +Y and its integrator stops at ``max_depth``: pass the run's ``envmap.rotation_deg``
    and ``render.max_depth`` so that ``scene.xml`` renders as the run did. Returns the written
    paths.
    """
    formats = tuple(formats)
    unknown = set(formats) - set(FORMATS)
    if unknown:
        raise MitextureError(f"unknown export format(s) {sorted(unknown)}; choose from {FORMATS}")
    if "albedo" not in maps:
        raise MitextureError("export needs an 'albedo' map")
    folder = Path(folder)
    arrays = {k: as_map(v, k) for k, v in maps.items()}
    if dilate_coverage is not None:
        from ..texture.dilate import dilate

        cov = np.asarray(dilate_coverage, bool)
        for k, a in arrays.items():
            if a.shape[:2] != cov.shape:
                raise MitextureError(
                    f"map '{k}' is {a.shape[1]}x{a.shape[0]} but the coverage mask is {cov.shape[1]}x{cov.shape[0]}"
                )
            arrays[k] = dilate(a, cov)

    written = list(write_textures(folder / TEXTURE_DIR, arrays).values())
    if "glb" in formats:
        written.append(write_glb(folder / "model.glb", mesh, arrays))
    if "obj" in formats:
        written += write_obj(folder, mesh, None, stem="model")
    if "mitsuba" in formats:
        written.append(write_ply(folder / "mesh.ply", mesh))
        textures = {k: f"{TEXTURE_DIR}/{k}.exr" for k in MAPS if k in arrays}
        written.append(
            write_scene_xml(
                folder / "scene.xml",
                "mesh.ply",
                textures,
                envmap_path=envmap_path,
                envmap_scale=envmap_scale,
                envmap_rotation_deg=envmap_rotation_deg,
                max_depth=max_depth,
                to_world=default_camera(mesh),
            )
        )
    return written
