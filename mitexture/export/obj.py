"""Wavefront OBJ + MTL export, textures referenced as ``textures/NAME.png`` next to the .obj.

OBJ's texture origin is the bottom-left of the image, MeshData's the top-left: vt = (u, 1 - v).
The MTL carries the classic diffuse map (``map_Kd``) plus the PBR extension (``Pr``/``Pm``,
``map_Pr``/``map_Pm``, as read by Blender, three.js' MTLLoader and trimesh); PNGs are used
because EXR support in OBJ tools is rare. ``Kd 1 1 1`` and ``Pr 1``/``Pm 1`` are multipliers,
so the maps hold the final values, as in the glTF export.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..files import write_text
from .textures import write_textures

TEXTURE_DIR = "textures"


def _rows(fmt: str, arr: np.ndarray) -> str:
    buf = io.StringIO()
    np.savetxt(buf, arr, fmt=fmt)
    return buf.getvalue()


def obj_text(mesh: MeshData, mtl_name: str, material: str = "mitexture") -> str:
    """OBJ file content: one object, shared v/vt/vn indices (MeshData has seams split)."""
    v = np.asarray(mesh.vertices, np.float64)
    vt = np.asarray(mesh.uv, np.float64).copy()
    vt[:, 1] = 1.0 - vt[:, 1]
    n = np.asarray(mesh.normals, np.float64)
    f = np.asarray(mesh.faces, np.int64) + 1  # OBJ indices start at 1
    # positions in %.17g: the input's own float64 coordinates, exactly (a georeferenced
    # mesh keeps its detail); %.9g round-trips the float32 uvs and normals
    faces = _rows("f %d/%d/%d %d/%d/%d %d/%d/%d", np.repeat(f, 3, axis=1))
    return "".join(
        [
            "# mitexture export; vt origin bottom-left (OBJ rule)\n",
            f"mtllib {mtl_name}\n",
            "o mitexture\n",
            _rows("v %.17g %.17g %.17g", v),
            _rows("vt %.9g %.9g", vt),
            _rows("vn %.9g %.9g %.9g", n),
            f"usemtl {material}\n",
            "s off\n",
            faces,
        ]
    )


def mtl_text(texture_names: Mapping[str, str], material: str = "mitexture") -> str:
    """MTL content; ``texture_names`` maps 'albedo'/'roughness'/'metallic' to relative paths."""
    lines = [
        f"newmtl {material}",
        "Ka 0 0 0",
        "Kd 1 1 1",
        "Ks 0 0 0",
        "Ns 0",
        "d 1",
        "illum 1",
        "Pr 1",
        "Pm 1",
    ]
    for key, tag in (("albedo", "map_Kd"), ("roughness", "map_Pr"), ("metallic", "map_Pm")):
        if key in texture_names:
            lines.append(f"{tag} {texture_names[key]}")
    return "\n".join(lines) + "\n"


def write_obj(
    folder: str | os.PathLike,
    mesh: MeshData,
    maps: Mapping[str, np.ndarray] | None,
    *,
    stem: str = "model",
) -> list[Path]:
    """Write ``folder/STEM.obj`` and ``folder/STEM.mtl`` referencing ``textures/*.png``.

    When ``maps`` is given its maps are (re)written to ``folder/textures`` first; pass None when
    the textures are already there (``export_all`` writes them once for every format), in which
    case the MTL references whichever of albedo/roughness/metallic .png exist. Returns the
    written paths.
    """
    folder = Path(folder)
    tex_dir = folder / TEXTURE_DIR
    written: list[Path] = []
    if maps is not None:
        written += [p for k, p in write_textures(tex_dir, maps).items()]
    names = {
        key: f"{TEXTURE_DIR}/{key}.png"
        for key in ("albedo", "roughness", "metallic")
        if (tex_dir / f"{key}.png").exists()
    }
    mtl = folder / f"{stem}.mtl"
    obj = folder / f"{stem}.obj"
    written.append(write_text(mtl, mtl_text(names)))
    written.append(write_text(obj, obj_text(mesh, mtl.name)))
    return written
