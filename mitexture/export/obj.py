"""Wavefront OBJ + MTL export, textures referenced as ``textures/NAME.png`` next to the .obj.

OBJ's texture origin is the bottom-left of the image, MeshData's the top-left: vt = (u, 1 - v).
MeshData splits a vertex wherever its uv (or normal) changes; the OBJ writes each position
once (``v``) and the uvs and normals as their own lists (``vt``, ``vn``), so a closed mesh is
still closed in the file (one part, no open edges at the uv seams).

The MTL carries the classic diffuse map (``map_Kd``) plus the PBR extension (``Pr``/``Pm``,
``map_Pr``/``map_Pm``). Who reads what, checked with Blender 4.2/5.0 and three.js:

* Blender's OBJ importer reads the PBR extension, but marks the map_Pr / map_Pm images sRGB
  and so gamma-decodes the linear roughness and metallic (mean roughness 0.23 arrives as
  0.08). The MTL says so in a comment; set those two image nodes to Non-Color, or import the
  GLB, which is right everywhere. ``Ks`` becomes Blender's Specular IOR Level (the mean of
  its components): 0.5 is the principled BSDF's ``specular`` that the maps were optimised
  under (F0 0.04, IOR 1.5), as the GLB gets by default.
* three.js' MTLLoader ignores the PBR extension: it builds a Phong material from Kd, Ks, Ns
  and map_Kd (Ns here: the mean roughness in Blender's mapping, ``1000 (1 - r)^2``). Use the
  GLB with three.js.

PNGs are used because EXR support in OBJ tools is rare. ``Kd 1 1 1`` and ``Pr 1``/``Pm 1``
are multipliers, so the maps hold the final values, as in the glTF export.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..files import write_text
from ..material import MAPS
from .textures import write_textures

TEXTURE_DIR = "textures"
MTL_TAG = {"albedo": "map_Kd", "roughness": "map_Pr", "metallic": "map_Pm"}
"""The MTL statement that references each map."""


def _rows(fmt: str, arr: np.ndarray) -> str:
    buf = io.StringIO()
    np.savetxt(buf, arr, fmt=fmt)
    return buf.getvalue()


def weld_positions(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions, index): every distinct position once, in the order first met, and for each
    vertex the index of its position (the copies MeshData makes at seams are exact)."""
    v = np.asarray(vertices, np.float64)
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[np.asarray(inverse).reshape(-1)]


def obj_text(mesh: MeshData, mtl_name: str, material: str = "mitexture") -> str:
    """OBJ file content: one object; each position once, uvs and normals per MeshData vertex
    (faces index them separately: ``f v/vt/vn``)."""
    v, pos_index = weld_positions(mesh.vertices)
    vt = np.asarray(mesh.uv, np.float64).copy()
    vt[:, 1] = 1.0 - vt[:, 1]
    n = np.asarray(mesh.normals, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    corners = np.stack([pos_index[f], f, f], axis=-1).reshape(len(f), 9) + 1  # 1-based
    # positions in %.17g: the input's own float64 coordinates, exactly (a georeferenced
    # mesh keeps its detail); %.9g round-trips the float32 uvs and normals
    faces = _rows("f %d/%d/%d %d/%d/%d %d/%d/%d", corners)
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


SPECULAR = 0.5
"""Mitsuba's principled BSDF ``specular`` (its default, which every run renders with)."""

MTL_NOTE = """\
# mitexture export: albedo (sRGB), roughness and metallic (linear) maps.
# Blender's OBJ importer marks map_Pr and map_Pm sRGB and so gamma-decodes them (roughness
# reads too low): set their Image Texture nodes to Non-Color, or import model.glb instead.
# three.js' MTLLoader ignores Pr/Pm/map_Pr/map_Pm: use model.glb there.
# Ks 0.5 = the principled BSDF's specular (F0 0.04, IOR 1.5); Ns = the mean roughness for
# Phong readers (Ns = 1000 (1 - r)^2)."""


def phong_exponent(roughness: float) -> float:
    """Ns for a roughness, by Blender's OBJ mapping inverted (roughness = 1 - sqrt(Ns / 1000))."""
    r = float(np.clip(roughness, 0.0, 1.0))
    return 1000.0 * (1.0 - r) ** 2


def mtl_text(
    texture_names: Mapping[str, str], material: str = "mitexture", *, roughness: float = 0.5
) -> str:
    """MTL content; ``texture_names`` maps 'albedo'/'roughness'/'metallic' to relative paths,
    ``roughness`` is the maps' mean roughness (for ``Ns``)."""
    ks = f"{SPECULAR:g}"
    lines = [
        MTL_NOTE,
        f"newmtl {material}",
        "Ka 0 0 0",
        "Kd 1 1 1",
        f"Ks {ks} {ks} {ks}",
        f"Ns {phong_exponent(roughness):.4g}",
        "d 1",
        "illum 2",
        "Pr 1",
        "Pm 1",
    ]
    for key in MAPS:
        if key in texture_names:
            lines.append(f"{MTL_TAG[key]} {texture_names[key]}")
    return "\n".join(lines) + "\n"


def _mean_roughness(maps: Mapping[str, np.ndarray] | None, tex_dir: Path) -> float:
    if maps is not None and "roughness" in maps:
        r = np.asarray(maps["roughness"], np.float64)
    elif (tex_dir / "roughness.png").is_file():
        from ..assets.images import load_pixels

        r = load_pixels(tex_dir / "roughness.png", srgb=False)[..., 0]
    else:
        return 0.5
    r = r[np.isfinite(r)]
    return float(r.mean()) if r.size else 0.5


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
    names = {key: f"{TEXTURE_DIR}/{key}.png" for key in MAPS if (tex_dir / f"{key}.png").exists()}
    mtl = folder / f"{stem}.mtl"
    obj = folder / f"{stem}.obj"
    written.append(write_text(mtl, mtl_text(names, roughness=_mean_roughness(maps, tex_dir))))
    written.append(write_text(obj, obj_text(mesh, mtl.name)))
    return written
