"""Scene construction: mesh + textured ``principled`` BSDF + envmap + one perspective sensor."""

from __future__ import annotations

import numpy as np

from ..assets import MeshData
from ..material import BSDF_PARAM, MAPS


def pad_envmap(env: np.ndarray) -> np.ndarray:
    """(H, W, 3) equirect -> (H, W+2, 3) with the wrap columns Mitsuba's envmap stores."""
    env = np.asarray(env, np.float32)
    return np.ascontiguousarray(np.concatenate([env[:, -1:], env, env[:, :1]], axis=1))


def rotation_y(deg: float) -> np.ndarray:
    """4x4 rotation about the world's +Y (up) axis."""
    a = np.radians(deg)
    m = np.eye(4)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    return m


def unit_frame(mesh: MeshData) -> tuple[np.ndarray, float]:
    """(center, scale) of the frame the scene is built in: x_scene = (x - center) * scale puts
    the mesh in the unit sphere. Computed in float64 before anything is cast to Mitsuba's
    float32, so a mesh 1e-5 across (closer than the camera's near clip) or 1e7 from the
    origin (past its far clip, and rounded to metres in float32) renders as the same mesh
    at the origin does; a uniform scale and a shift change no image."""
    from ..assets.mesh import normalization

    return normalization(mesh)


def to_scene(matrix: np.ndarray, frame: tuple[np.ndarray, float]) -> np.ndarray:
    """A rigid camera-to-world matrix of the mesh's own coordinates, in the scene's frame."""
    center, scale = frame
    m = np.array(matrix, np.float64)
    m[:3, 3] = (m[:3, 3] - center) * scale
    return m


def mitsuba_mesh(mi, mesh: MeshData, bsdf, name: str = "mesh", frame=None):
    """An in-memory ``mi.Mesh`` (no v flip: MeshData.uv already follows Mitsuba's rule), in
    ``frame`` (:func:`unit_frame`; None: the mesh's own coordinates)."""
    import drjit as dr

    props = mi.Properties()
    props["bsdf"] = bsdf
    m = mi.Mesh(
        name,
        vertex_count=len(mesh.vertices),
        face_count=len(mesh.faces),
        props=props,
        has_vertex_normals=True,
        has_vertex_texcoords=True,
    )
    p = mi.traverse(m)
    c = np.ascontiguousarray
    v = np.asarray(mesh.vertices, np.float64)
    if frame is not None:
        v = (v - frame[0]) * frame[1]
    p["vertex_positions"] = dr.ravel(mi.Point3f(c(v.T, dtype=np.float32)))
    p["faces"] = dr.ravel(mi.Vector3u(c(mesh.faces.T, dtype=np.uint32)))
    p["vertex_normals"] = dr.ravel(mi.Normal3f(c(mesh.normals.T, dtype=np.float32)))
    p["vertex_texcoords"] = dr.ravel(mi.Point2f(c(mesh.uv.T, dtype=np.float32)))
    p.update()
    return m


def bitmap_texture(mi, data: np.ndarray) -> dict:
    """A float32 ``bitmap`` texture dict (8-bit ones are not differentiable in Mitsuba)."""
    data = np.ascontiguousarray(data, dtype=np.float32)
    if data.ndim == 2:
        data = data[..., None]
    return {
        "type": "bitmap",
        "data": mi.TensorXf(data),
        "raw": True,  # maps are linear: no sRGB decoding
        "filter_type": "bilinear",
        "wrap_mode": "clamp",  # uv charts do not tile; clamp avoids bleeding across borders
    }


def build_scene(
    mi,
    mesh: MeshData,
    maps: dict[str, np.ndarray] | None,
    envmap: np.ndarray,
    *,
    bsdf=None,
    envmap_scale: float = 1.0,
    envmap_rotation_deg: float = 0.0,
    max_depth: int = 2,
    width: int = 256,
    height: int = 256,
    fov_x_deg: float = 40.0,
    rfilter: str = "box",
    sampler: str = "independent",
    frame=None,
):
    """The Mitsuba scene of a textured mesh lit by an envmap (emitters hidden from the camera),
    the mesh in ``frame`` (:func:`unit_frame`; None: its own coordinates).

    ``max_depth`` 2 = direct lighting only, 3 = one indirect bounce (``prb`` integrator).
    The surface is a two-sided principled BSDF over the bitmaps ``maps``, or ``bsdf`` when
    given (an already loaded BSDF, e.g. with other textures).
    """
    if bsdf is None:
        # two-sided: Mitsuba's principled BSDF is black from behind, and open meshes (scans,
        # shells, models with holes) show their inner side through the openings; a closed
        # mesh with outward winding renders the same either way
        bsdf = mi.load_dict(
            {
                "type": "twosided",
                "bsdf": {
                    "type": "principled",
                    **{BSDF_PARAM[k]: bitmap_texture(mi, maps[k]) for k in MAPS},
                },
            }
        )
    sensor = {
        "type": "perspective",
        "fov": float(fov_x_deg),
        "fov_axis": "x",
        "to_world": mi.ScalarTransform4f().look_at(
            origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0]
        ),
        "film": {
            "type": "hdrfilm",
            "width": int(width),
            "height": int(height),
            "pixel_format": "rgba",
            "rfilter": {"type": rfilter},
        },
        "sampler": {"type": sampler},
    }
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "prb", "max_depth": int(max_depth), "hide_emitters": True},
            "emitter": {
                "type": "envmap",
                "bitmap": mi.Bitmap(np.ascontiguousarray(envmap, dtype=np.float32)),
                "scale": float(envmap_scale),
                "to_world": mi.ScalarTransform4f(rotation_y(envmap_rotation_deg).tolist()),
            },
            "mesh": mitsuba_mesh(mi, mesh, bsdf, frame=frame),
            "sensor": sensor,
        }
    )
