"""Load triangle meshes (OBJ, PLY, glTF/GLB, ...) into :class:`MeshData`, Mitsuba-ready.

What this module guarantees (see ``mitexture.assets.MeshData``):

* One uv and one normal per vertex; vertices are split at uv seams.
* ``uv`` follows Mitsuba's lookup rule, (0, 0) = top-left texel. trimesh hands out OBJ-style
  uvs (origin bottom-left) for every format -- it flips glTF's top-left uvs on load (verified
  on evo_bowl.gltf against the raw accessor) -- so we store ``v = 1 - v_trimesh`` everywhere.
* Multi-node scenes are merged with their node transforms; coordinates are not recentred.
* Missing, partial or unusable uvs are replaced by an xatlas atlas, cached on disk.
* Degenerate faces are dropped (with a note and a warning).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import os
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mitexture.assets import MeshData
from mitexture.errors import MitextureError

__all__ = [
    "compute_vertex_normals",
    "default_cache_dir",
    "generate_uv_atlas",
    "load_mesh",
    "normalization",
]

log = logging.getLogger(__name__)

PathLike = str | os.PathLike
UVMode = Literal["auto", "keep", "generate"]

SUPPORTED_EXTENSIONS = (".obj", ".ply", ".gltf", ".glb", ".off", ".stl")

# xatlas packing: a 1024-texel target with 2 texels of padding around every chart keeps
# bilinear lookups (and mip level 1) from bleeding across chart borders.
_ATLAS_RESOLUTION = 1024
_ATLAS_PADDING = 2
# Bump when the atlas options or cache layout change, so old cache files are not reused.
_ATLAS_CACHE_VERSION = "1"

# 'auto' keeps a file's uvs only if they map into the texture: a little slack for meshes
# like spot (a few uvs at -0.05), but tiling layouts (animal.obj spans u in [-39, 12]) would
# make one texel drive many places on the surface, which texture optimisation can't use.
_UV_RANGE_SLACK = 0.1
# ... and only if at most this fraction of faces has a collapsed (zero-area) uv triangle.
_UV_MAX_COLLAPSED_FRACTION = 0.05


def default_cache_dir() -> Path:
    """The cache root: ``$MITEXTURE_CACHE`` or ``~/.cache/mitexture``."""
    env = os.environ.get("MITEXTURE_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mitexture"


def normalization(mesh: MeshData) -> tuple[np.ndarray, float]:
    """(center (3,), scale) mapping the mesh into the unit sphere: x_norm = (x - center) * scale.

    The centre is the bounding-box centre; the farthest vertex lands on radius 1. Only vertices
    referenced by faces count (stray unreferenced vertices must not shrink the object).
    Computed in float64.
    """
    return _frame(mesh.vertices, mesh.faces)


def _frame(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    used = vertices[np.unique(faces)] if len(faces) else vertices
    used = np.asarray(used, np.float64)
    center = (used.min(0) + used.max(0)) / 2
    radius = float(np.linalg.norm(used - center, axis=1).max())
    return center, (1.0 / radius if radius > 0 else 1.0)


_UNWRAP_RADIUS = 100.0
"""xatlas sees the mesh recentred and scaled to this radius: its tolerances are absolute,
and at radius 1 the small faces of a coarse mesh (animal.obj) collapse in the atlas."""

UNWRAP_WARN_FACES = 200_000
"""Above this many faces, unwrapping (xatlas) takes minutes: say so before it starts."""


def _warn_big_unwrap(n_faces: int, path: Path, notes: list[str]) -> None:
    if n_faces > UNWRAP_WARN_FACES:
        minutes = 1.5 * (n_faces / 375_000) ** 1.6  # measured: 375k faces 90 s, 1.5M 15+ min
        _note(
            notes,
            f"{path.name} has {n_faces:,} faces and no usable uvs: generating them with xatlas "
            f"takes about {minutes:.0f} min (once; cached). To skip it, give the mesh uvs "
            "(e.g. Blender's Smart UV Project) or decimate it",
            warn=True,
        )


def compute_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float64.

    Vertices that share a position (copies made at uv seams) share their normal, so seams
    don't show up as shading creases. Vertices touched by no face get +Y.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # cross() has length 2 * area: summing unnormalised face normals is area weighting.
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    _, group = np.unique(v, axis=0, return_inverse=True)
    group = group.reshape(-1)
    acc = np.zeros((group.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, group[f[:, k]], fn)
    n = acc[group]
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1), [0.0, 1.0, 0.0])


# --------------------------------------------------------------------------------------------
# Reading and merging
# --------------------------------------------------------------------------------------------


class _Part:
    """One geometry instance of a scene, already in world coordinates."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, uv: Any, normals: Any):
        self.vertices = vertices
        self.faces = faces
        self.uv = uv  # (V, 2) trimesh-convention uvs or None
        self.normals = normals  # (V, 3) from the file or None


def _gltf_with_default_material(path: Path) -> tuple[bytes, str] | None:
    """glTF/GLB bytes with a material added to material-less primitives that have uvs.

    trimesh (4.x/5.x) only reads TEXCOORD_0 of primitives that reference a material, so a
    geometry-only glTF would silently lose its uvs. Returns None when no patch is needed.
    """
    import json
    import struct

    raw = path.read_bytes()
    glb = raw[:4] == b"glTF"
    try:
        if glb:
            (json_len,) = struct.unpack("<I", raw[12:16])
            doc = json.loads(raw[20 : 20 + json_len])
        else:
            doc = json.loads(raw)
        prims = [p for m in doc.get("meshes", []) for p in m.get("primitives", [])]
    except (ValueError, struct.error, AttributeError, TypeError):
        return None  # let trimesh report the corrupt file
    todo = [p for p in prims if "material" not in p and "TEXCOORD_0" in p.get("attributes", {})]
    if not todo:
        return None
    doc.setdefault("materials", []).append({"name": "mitexture_default"})
    for p in todo:
        p["material"] = len(doc["materials"]) - 1
    text = json.dumps(doc).encode()
    if not glb:
        return text, "gltf"
    text += b" " * (-len(text) % 4)  # GLB chunks are 4-byte aligned; JSON pads with spaces
    rest = raw[20 + json_len :]
    body = struct.pack("<I", len(text)) + b"JSON" + text + rest
    return raw[:8] + struct.pack("<I", 12 + len(body)) + body, "glb"


def _read_parts(path: Path) -> list[_Part]:
    import io

    import trimesh

    try:
        # process=False keeps vertex order and the uv-seam vertex splits (merging would weld
        # them and lose the seams).
        patched = (
            _gltf_with_default_material(path) if path.suffix.lower() in (".gltf", ".glb") else None
        )
        if patched is None:
            loaded = trimesh.load(str(path), process=False)
        else:
            # External buffers/images of a .gltf resolve relative to the original folder.
            resolver = trimesh.resolvers.FilePathResolver(str(path))
            loaded = trimesh.load(
                io.BytesIO(patched[0]), file_type=patched[1], resolver=resolver, process=False
            )
    except Exception as exc:  # trimesh raises anything from KeyError to ModuleNotFoundError
        msg = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise MitextureError(f"unreadable or corrupt mesh file ({msg}): {path}") from None

    if isinstance(loaded, trimesh.Scene):
        instances = []
        # We merge ourselves rather than scene.to_geometry(): that pads missing uvs with
        # zeros, which would hide partial uv coverage (teddy.obj) from the check below.
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            instances.append((loaded.geometry[geom_name], np.asarray(transform, np.float64)))
    else:
        instances = [(loaded, np.eye(4))]

    parts = []
    for geom, transform in instances:
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue  # point clouds, paths: nothing to texture
        v = np.asarray(geom.vertices, dtype=np.float64)
        f = np.asarray(geom.faces, dtype=np.int64)
        uv = getattr(geom.visual, "uv", None)
        uv = np.asarray(uv, dtype=np.float64) if uv is not None and len(uv) == len(v) else None
        # trimesh keeps normals read from the file in its cache; reading .vertex_normals would
        # compute (angle-weighted) ones when absent, so we look at the cache directly.
        n = geom._cache.cache.get("vertex_normals")
        n = np.asarray(n, dtype=np.float64) if n is not None and np.shape(n) == v.shape else None
        if not np.allclose(transform, np.eye(4)):
            linear = transform[:3, :3]
            v = v @ linear.T + transform[:3, 3]
            if n is not None:  # normals transform with the inverse transpose
                n = n @ np.linalg.inv(linear)
            if np.linalg.det(linear) < 0:  # a mirror flips winding: flip it back
                f = f[:, ::-1]
        parts.append(_Part(v, f, uv, n))
    return parts


def _drop_degenerate(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int]:
    """Faces with repeated indices or (numerically) zero area removed; returns (faces, n_dropped)."""
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    # 1e-7 relative is float32's resolution: smaller triangles collapse once vertices are cast.
    tiny = np.linalg.norm(cross, axis=1) <= (1e-7 * diag) ** 2
    keep = ~(repeated | tiny)
    return f[keep], int((~keep).sum())


def _uv_problem(uv: np.ndarray, faces: np.ndarray) -> str | None:
    """Why a complete uv set is unusable for a texture atlas, or None if it is fine."""
    if not np.all(np.isfinite(uv)):
        return "non-finite uvs"
    used = uv[np.unique(faces)]
    lo, hi = used.min(0), used.max(0)
    if np.any(lo < -_UV_RANGE_SLACK) or np.any(hi > 1 + _UV_RANGE_SLACK):
        return f"uvs span [{lo.min():.3g}, {hi.max():.3g}], outside [0, 1] (tiling layout)"
    t = uv[faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])  # np.cross on 2-vectors is deprecated
    collapsed = float(np.mean(area <= 1e-12))
    if collapsed > _UV_MAX_COLLAPSED_FRACTION:
        return f"{collapsed:.0%} of faces have zero uv area"
    return None


# --------------------------------------------------------------------------------------------
# xatlas
# --------------------------------------------------------------------------------------------


def _xatlas_version() -> str:
    try:
        return importlib.metadata.version("xatlas")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def generate_uv_atlas(
    vertices: np.ndarray, faces: np.ndarray, *, cache_dir: PathLike | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parametrise a mesh with xatlas: returns (vmapping (V',), faces (F, 3), uv (V', 2)).

    New vertex i is a copy of input vertex ``vmapping[i]`` (vertices are split at chart
    seams). uv lie in [0, 1], charts separated by padding. The result is cached under
    ``<cache_dir>/uv/<hash>.npz`` keyed by (vertices, faces, xatlas version, options); the
    default ``cache_dir`` is :func:`default_cache_dir`. Cache failures only cost time.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.uint32)
    h = hashlib.sha1()
    for part in (
        v.tobytes(),
        f.tobytes(),
        _xatlas_version().encode(),
        _ATLAS_CACHE_VERSION.encode(),
    ):
        h.update(part)
        h.update(b"\0")
    cache_file = Path(cache_dir or default_cache_dir()) / "uv" / f"{h.hexdigest()}.npz"

    if cache_file.is_file():
        try:
            with np.load(cache_file) as z:
                vmap, idx, uv = z["vmapping"], z["faces"], z["uv"]
            if idx.shape == f.shape and vmap.max() < len(v):
                log.debug("uv atlas cache hit: %s", cache_file)
                return vmap.astype(np.int64), idx.astype(np.int64), uv.astype(np.float32)
        except Exception as exc:  # a corrupt cache file is recomputed, never fatal
            log.warning("ignoring unreadable uv cache %s (%s)", cache_file, exc)

    if len(f) <= _UNWRAP_IN_PROCESS_FACES:
        vmap, idx, uv = _xatlas(v, f)
    else:
        vmap, idx, uv = _xatlas_in_child(v, f)

    try:
        cache_file.parent.mkdir(parents=True, exist_ok=True)
        # np.savez would append .npz to a name without it; keep the suffix on the temp name.
        tmp = cache_file.with_name(f".{cache_file.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, vmapping=vmap.astype(np.uint32), faces=idx.astype(np.uint32), uv=uv)
        os.replace(tmp, cache_file)
    except OSError as exc:
        log.warning("could not write uv cache %s (%s)", cache_file, exc)
    return vmap, idx, uv


_UNWRAP_IN_PROCESS_FACES = 20_000
"""Up to this many faces xatlas runs in-process (well under a second); larger meshes unwrap
in a child process: a progress line with the time spent, Ctrl-C stops it at once, and a
crash inside xatlas (it segfaults on some meshes) becomes a one-line error."""


def _xatlas(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(v, f)
    pack = xatlas.PackOptions()
    pack.resolution = _ATLAS_RESOLUTION
    pack.padding = _ATLAS_PADDING
    atlas.generate(xatlas.ChartOptions(), pack)
    vmap, idx, uv = atlas[0]
    return np.asarray(vmap, np.int64), np.asarray(idx, np.int64), np.asarray(uv, np.float32)


def _xatlas_child(src: str, dst: str) -> None:
    """The child process's job: unwrap the mesh in ``src``, write the atlas to ``dst``."""
    with np.load(src) as z:
        vmap, idx, uv = _xatlas(z["v"], z["f"])
    np.savez(dst, vmapping=vmap, faces=idx, uv=uv)


def _xatlas_in_child(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import multiprocessing as mp
    import tempfile
    import time

    from tqdm import tqdm

    with tempfile.TemporaryDirectory(prefix="mitexture-uv-") as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        np.savez(src, v=v, f=f)
        proc = mp.get_context("spawn").Process(target=_xatlas_child, args=(src, dst), daemon=True)
        proc.start()
        t0 = time.perf_counter()
        bar = tqdm(
            desc=f"generating uvs for {len(f):,} faces (xatlas)",
            bar_format="{desc}: {elapsed}",
            dynamic_ncols=True,
        )
        try:
            while proc.is_alive():
                proc.join(0.5)
                bar.refresh()
        finally:
            bar.close()
            if proc.is_alive():  # Ctrl-C: the unwrap stops with us
                proc.kill()
                proc.join()
        if proc.exitcode != 0 or not os.path.isfile(dst):
            how = (
                f"signal {-proc.exitcode}" if (proc.exitcode or 0) < 0 else f"exit {proc.exitcode}"
            )
            raise MitextureError(
                f"xatlas failed ({how}) generating uvs for a mesh of {len(f):,} faces after "
                f"{time.perf_counter() - t0:.0f} s: give the mesh uvs of its own (e.g. Blender's "
                "Smart UV Project) or decimate it"
            )
        with np.load(dst) as z:
            return z["vmapping"].astype(np.int64), z["faces"].astype(np.int64), z["uv"]


# --------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------


def _note(notes: list[str], msg: str, *, warn: bool = False) -> None:
    notes.append(msg)
    if warn:
        warnings.warn(msg, stacklevel=3)
    else:
        log.info(msg)


def load_mesh(
    path: PathLike, *, cache_dir: PathLike | None = None, uv_mode: UVMode = "auto"
) -> MeshData:
    """Load a mesh file (OBJ, PLY, glTF/GLB, OFF, STL) as a Mitsuba-ready :class:`MeshData`.

    Scene nodes are merged with their transforms, in the file's own coordinates. ``uv_mode``:
    'auto' keeps the file's uvs if every face has usable ones and otherwise builds an xatlas
    atlas (cached under ``cache_dir``, default :func:`default_cache_dir`); 'keep' keeps
    complete file uvs even if they tile or collapse; 'generate' always builds an atlas.
    Vertex normals come from the file when present, else area-weighted. Raises
    MitextureError for missing/unreadable files, no faces, non-finite vertices, or only
    degenerate faces.
    """
    path = Path(path)
    if uv_mode not in ("auto", "keep", "generate"):
        raise MitextureError(f"uv_mode must be 'auto', 'keep' or 'generate', not {uv_mode!r}")
    if not path.exists():
        raise MitextureError(f"mesh file not found: {path}")
    if not path.is_file():
        raise MitextureError(f"mesh path is not a file: {path}")
    if path.suffix.lower() not in SUPPORTED_EXTENSIONS:
        raise MitextureError(
            f"unsupported mesh format {path.suffix!r} (use {', '.join(SUPPORTED_EXTENSIONS)}): {path}"
        )

    parts = _read_parts(path)
    if not parts:
        raise MitextureError(f"mesh has no faces (empty file or point cloud): {path}")
    notes: list[str] = []

    # Merge parts into one indexed mesh.
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + off for p, off in zip(parts, offsets[:-1], strict=True)])
    if not np.all(np.isfinite(vertices)):
        bad = int((~np.isfinite(vertices).all(1)).sum())
        raise MitextureError(f"mesh has {bad} vertices with NaN/inf coordinates: {path}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MitextureError(f"corrupt mesh (face index out of range): {path}")

    faces, n_bad = _drop_degenerate(vertices, faces)
    if len(faces) == 0:
        raise MitextureError(f"mesh has only degenerate faces (zero area): {path}")
    if n_bad:
        _note(
            notes, f"dropped {n_bad} degenerate faces (zero area or repeated vertices)", warn=True
        )

    # Normals: the file's where every part has them (normalised, broken ones recomputed).
    computed = compute_vertex_normals(vertices, faces)
    if all(p.normals is not None for p in parts):
        normals = np.concatenate([p.normals for p in parts])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        ok = np.isfinite(length[:, 0]) & (length[:, 0] > 1e-12)
        normals = np.where(ok[:, None], normals / np.where(ok[:, None], length, 1), computed)
        if not ok.all():
            _note(notes, f"recomputed {int((~ok).sum())} zero/NaN vertex normals from the file")
    else:
        normals = computed
        if any(p.normals is not None for p in parts):
            _note(notes, "some parts lacked vertex normals: computed area-weighted normals for all")
        else:
            _note(notes, "no vertex normals in file: computed area-weighted normals")

    # UVs: decide whether the file's are usable.
    reason = None
    if uv_mode == "generate":
        reason = "uv_mode='generate'"
    elif all(p.uv is None for p in parts):
        reason = "no uvs in file"
    elif any(p.uv is None for p in parts):
        n_missing = sum(len(p.faces) for p in parts if p.uv is None)
        reason = f"partial uvs ({n_missing} of {sum(len(p.faces) for p in parts)} faces lack them)"
    else:
        uv_file = np.concatenate([p.uv for p in parts])
        if uv_mode == "auto":
            reason = _uv_problem(uv_file, faces)
        elif not np.all(np.isfinite(uv_file)):
            raise MitextureError(f"mesh has non-finite uvs (uv_mode='keep'): {path}")

    if reason is None:
        # trimesh's uvs have the origin bottom-left (OBJ rule); Mitsuba looks up (0,0) top-left.
        uv = np.stack([uv_file[:, 0], 1.0 - uv_file[:, 1]], axis=1)
    else:
        # Weld the copies made at the old uv seams (same position and normal) so xatlas sees
        # one connected surface and is free to choose its own seams.
        # Both in the unit sphere: float32 then resolves any mesh alike, whatever its scale
        # or offset (a georeferenced scan at 4.5e6 m would otherwise weld at 0.5 m steps).
        center, scale = _frame(vertices, faces)
        unit = ((vertices - center) * (_UNWRAP_RADIUS * scale)).astype(np.float32)
        key = np.concatenate([unit, normals.astype(np.float32)], axis=1)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        weld_f = inverse.reshape(-1)[faces]
        _warn_big_unwrap(len(weld_f), path, notes)
        vmap, faces, uv = generate_uv_atlas(unit[first], weld_f, cache_dir=cache_dir)
        vertices = vertices[first][vmap]
        normals = normals[first][vmap]
        _note(notes, f"generated a uv atlas with xatlas ({reason})")

    # float64: the input's own coordinates kept exactly; the renderer works in a unit frame
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    uv = np.ascontiguousarray(uv, dtype=np.float32)
    normals = np.ascontiguousarray(normals, dtype=np.float32)
    key = hashlib.sha1(vertices.tobytes() + faces.tobytes() + uv.tobytes()).hexdigest()
    return MeshData(
        vertices=vertices,
        faces=faces,
        uv=uv,
        normals=normals,
        source=str(path),
        key=key,
        notes=notes,
    )
