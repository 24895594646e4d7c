"""Mitsuba 3 scene export: ``scene.xml`` + ``mesh.ply`` + the linear EXR textures.

Written with numpy and the standard library only (no mitsuba import), so exporting works
where Mitsuba is not installed; the tests load and render the result with Mitsuba.

Conventions, checked against Mitsuba 3.9:
* Mitsuba's PLY loader reads texture coordinates from vertex properties ``u``/``v`` (also
  ``s``/``t`` and ``texture_u``/``texture_v``; not ``texture_s``/``texture_t``) and does NOT
  flip v (only its OBJ loader does), while its lookup puts uv (0, 0) at the top-left texel --
  MeshData's rule. So the PLY stores MeshData uvs unchanged.
* Textures are the linear float32 EXRs. Bitmaps from EXR are never gamma-decoded, so albedo
  needs no flag (and ``raw`` would disable spectral upsampling in spectral variants); the
  scalar maps are marked ``raw="true"`` as Mitsuba's docs ask for non-colour data, which also
  keeps them right if someone points them at an 8-bit PNG.
* Sensor: Mitsuba's camera frame (+x left, +y up, looking down +z); ``look_at`` builds the
  same matrix as ``mi.ScalarTransform4f().look_at``.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..files import write_bytes
from ..material import BSDF_PARAM, MAPS, SRGB_MAPS


def write_ply(path: str | os.PathLike, mesh: MeshData) -> Path:
    """Binary little-endian PLY with positions, normals and uvs (u, v; MeshData rule, no flip)."""
    v = np.asarray(mesh.vertices, np.float32)
    n = np.asarray(mesh.normals, np.float32)
    uv = np.asarray(mesh.uv, np.float32)
    f = np.asarray(mesh.faces, np.int32)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment mitexture export\n"
        f"element vertex {len(v)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property float u\nproperty float v\n"
        f"element face {len(f)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    vert = np.concatenate([v, n, uv], axis=1).astype("<f4")
    face = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    return write_bytes(path, header.encode("ascii") + vert.tobytes() + face.tobytes())


def look_at(
    origin: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, 1, 0)
) -> np.ndarray:
    """4x4 camera-to-world matrix in Mitsuba's convention (same as ``Transform4f.look_at``)."""
    o, t, u = (np.asarray(x, np.float64) for x in (origin, target, up))
    d = t - o
    d /= np.linalg.norm(d)
    left = np.cross(u, d)
    if np.linalg.norm(left) < 1e-9:  # up parallel to the view direction: pick another up
        left = np.cross([0.0, 0.0, 1.0] if abs(d[1]) > 0.9 else [0.0, 1.0, 0.0], d)
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, o
    return m


def default_camera(mesh: MeshData, fov: float = 40.0) -> np.ndarray:
    """A front view (from +Z, Y-up) framing the mesh's bounding sphere for a ``fov``-degree
    camera; returns the to_world matrix."""
    dist = mesh.radius / np.sin(np.radians(fov) / 2) * 1.1
    c = mesh.center.astype(np.float64)
    return look_at(c + np.array([0.0, 0.0, dist]), c)


def _add(parent: ET.Element, tag: str, name: str | None = None, **attrs: str) -> ET.Element:
    el = ET.SubElement(parent, tag)
    if name is not None:
        el.set("name", name)
    for k, val in attrs.items():
        el.set(k, val)
    return el


def _add_sensor(
    scene: ET.Element, to_world: np.ndarray, fov: float, resolution: tuple[int, int], spp: int
) -> None:
    sensor = _add(scene, "sensor", type="perspective", id="camera")
    _add(sensor, "float", "fov", value=repr(float(fov)))
    _add(sensor, "string", "fov_axis", value="x")
    tr = _add(sensor, "transform", "to_world")
    m = np.asarray(to_world, np.float64).reshape(4, 4)
    _add(tr, "matrix", value=" ".join(repr(float(x)) for x in m.ravel()))
    sampler = _add(sensor, "sampler", type="independent")
    _add(sampler, "integer", "sample_count", value=str(int(spp)))
    film = _add(sensor, "film", type="hdrfilm")
    _add(film, "integer", "width", value=str(int(resolution[0])))
    _add(film, "integer", "height", value=str(int(resolution[1])))
    _add(film, "string", "pixel_format", value="rgba")
    _add(film, "rfilter", type="box")  # the renderer's pixel filter


def _add_emitter(scene: ET.Element, env: str | None, scale: float, rotation_deg: float) -> None:
    if env is None:  # a uniform white sky, so the scene still renders
        em = _add(scene, "emitter", type="constant", id="envmap")
        _add(em, "rgb", "radiance", value=repr(float(scale)))
        return
    em = _add(scene, "emitter", type="envmap", id="envmap")
    _add(em, "string", "filename", value=env)
    _add(em, "float", "scale", value=repr(float(scale)))
    # about +Y, as the renderer turns it (render.scene.rotation_y: right-handed)
    rot = _add(em, "transform", "to_world")
    _add(rot, "rotate", y="1", angle=repr(float(rotation_deg)))


def _add_shape(
    scene: ET.Element, mesh_file: str, textures: Mapping[str, str | float | Sequence[float]]
) -> None:
    ext = Path(mesh_file).suffix.lower().lstrip(".")
    # Fixed ids give stable mi.traverse keys: 'mesh.bsdf.brdf_0.base_color.data', 'envmap.data'
    shape = _add(scene, "shape", type=ext, id="mesh")
    _add(shape, "string", "filename", value=mesh_file)
    if ext == "obj":  # Mitsuba's OBJ loader flips v by default, which is the OBJ rule we write
        _add(shape, "boolean", "flip_tex_coords", value="true")
    # two-sided, as the renderer that made the maps: open meshes show their inner side
    two = _add(shape, "bsdf", type="twosided", id="bsdf")
    bsdf = _add(two, "bsdf", type="principled")
    for key in MAPS:
        if key not in textures:
            continue
        param = BSDF_PARAM[key]
        raw = key not in SRGB_MAPS  # raw: Mitsuba must not sRGB-decode a linear map's 8-bit file
        value = textures[key]
        if not isinstance(value, (str, os.PathLike)):  # a constant: linear RGB or a scalar
            v = np.atleast_1d(np.asarray(value, np.float64))
            if key == "albedo":
                rgb = v if v.size == 3 else np.repeat(v[:1], 3)
                _add(bsdf, "rgb", param, value=" ".join(repr(float(x)) for x in rgb))
            else:
                _add(bsdf, "float", param, value=repr(float(v[0])))
            continue
        tex = _add(bsdf, "texture", param, type="bitmap")
        _add(tex, "string", "filename", value=Path(value).as_posix())
        # the renderer's lookup: bilinear, clamped (uv charts do not tile)
        _add(tex, "string", "wrap_mode", value="clamp")
        if raw:
            _add(tex, "boolean", "raw", value="true")


def write_scene_xml(
    path: str | os.PathLike,
    mesh_file: str,
    textures: Mapping[str, str | float | Sequence[float]],
    *,
    envmap_path: str | os.PathLike | None = None,
    envmap_scale: float = 1.0,
    envmap_rotation_deg: float = 0.0,
    to_world: np.ndarray | None = None,
    fov: float = 40.0,
    resolution: tuple[int, int] = (512, 512),
    spp: int = 128,
    max_depth: int = 2,
    hide_emitters: bool = True,
) -> Path:
    """Write a Mitsuba 3 scene: the mesh with a principled BSDF fed by bitmap textures, an
    envmap (or a constant white emitter when ``envmap_path`` is None) and the prb integrator.

    ``mesh_file`` and the ``textures`` paths ({'albedo'|'roughness'|'metallic': path}, linear EXR
    recommended; a number or an RGB triple instead of a path is a constant: linear RGB for
    albedo) are written as given -- relative paths resolve against the XML's folder when
    loaded with ``mi.load_file``. ``envmap_path`` is written relative when it lies inside the
    XML's folder (a self-contained, relocatable result), absolute otherwise. ``to_world`` (4x4,
    Mitsuba camera frame) and ``fov`` (degrees, horizontal) add a perspective sensor; without
    it the scene has no sensor and callers pass their own.

    To reproduce a run, pass what its renderer used: ``envmap_rotation_deg`` (the envmap's
    rotation about +Y, ``envmap.rotation_deg``) and ``max_depth`` (``render.max_depth``: 2 =
    direct light only, 3 = one bounce). ``hide_emitters`` (default, as the renderer) keeps
    the envmap out of the background: black with alpha 0, ready to composite; False shows it.
    """
    env = None
    if envmap_path is not None:
        env_abs = Path(envmap_path).resolve()
        try:
            env = env_abs.relative_to(Path(path).resolve().parent).as_posix()
        except ValueError:
            env = str(env_abs)
    scene = ET.Element("scene", version="3.0.0")
    integ = _add(scene, "integrator", type="prb")
    _add(integ, "integer", "max_depth", value=str(int(max_depth)))
    # as the renderer: the envmap lights the object but is not seen behind it (alpha 0)
    _add(integ, "boolean", "hide_emitters", value="true" if hide_emitters else "false")
    if to_world is not None:
        _add_sensor(scene, to_world, fov, resolution, spp)
    _add_emitter(scene, env, envmap_scale, envmap_rotation_deg)
    _add_shape(scene, mesh_file, textures)
    ET.indent(scene)
    return write_bytes(path, (ET.tostring(scene, encoding="unicode") + "\n").encode("utf-8"))
