"""Ground truth for the fit benchmarks, made the way photos are made, and not by mitexture.

A case is a mesh with known maps rendered by Mitsuba's own plugins, set up here and nowhere
else (none of mitexture's code renders, loads or writes it), so that the fit's modelling
choices are absent from it:

* the ``path`` integrator with interreflection (``max_depth`` 3 = one bounce by default), the
  mesh file's own smooth normals, 256 spp, a box pixel filter;
* the albedo at its source's own resolution (spot: its 1024^2 file; a mesh without a texture:
  a procedural albedo painted in uv space at 2048^2 with detail finer than 1024^2 texels), a
  uv-striped roughness (0.25 / 0.80, 8 stripes along u, as the held-out protocol) and zero
  metallic;
* every envmap exposed as a camera would expose it: scaled so that the object's brightest
  0.5 % of pixels (the largest channel, in a quick 128 px pre-render of those views) read 0.9;
* the training views as 8-bit sRGB PNGs with straight alpha (colour un-premultiplied, like a
  photo with its mask) in a ``transforms.json`` folder that ``mitexture fit --views`` reads,
  and the exposed envmap they were made under as EXR (what the fit is given);
* a few unseen views under another (also exposed) envmap, kept in linear float: the relit
  ground truth, with the case's noise floor (the same views rendered with other seeds), a
  mean-albedo baseline and the ceilings (the maps area-averaged to 512^2 and 1024^2 texels).

Cases are cached on disk, keyed by their inputs (file contents, settings and this module's
version), so reruns with other fit settings reuse them. :func:`score_result` relights a fit's
``model.glb`` (read by this module, as any glTF reader would) with the same renderer.

Conventions (those of the held-out protocol): world Y-up; envmaps in Mitsuba's default
mapping; cameras as transforms.json (OpenGL camera frame); uv (0, 0) = the texture's top-left
texel (an OBJ's v is flipped on read and on write; glTF's is already so).
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import re
import shutil
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Maps",
    "Surface",
    "case_key",
    "ensure_case",
    "exposure_scale",
    "load_envmap",
    "make_case",
    "procedural_albedo",
    "read_glb_result",
    "read_surface",
    "render",
    "roughness_scores",
    "score_result",
    "striped_roughness",
    "write_obj",
    "write_views",
]

FOV_X_DEG = 40.0
VIEW_RES = 256
TRAIN_VIEWS = 24  # 12 at 5 degrees of elevation, 12 at 40 (offset 15 degrees in azimuth)
NOVEL_VIEWS = 4  # at 25 degrees, between the training azimuths
ROUGH_RES = 512
GT_VERSION = 1
"""Part of every case's key: bump it when a change here changes what a case holds (its
renders, maps, envmaps or numbers), so that cached cases are made again."""
PASS_SPP = 64  # samples per render pass: bounds the wavefront's memory at any spp
_OPENGL_TO_MITSUBA = np.diag([-1.0, 1.0, -1.0, 1.0])  # camera x and z flipped; its own inverse


# ------------------------------------------------------------------------------ mitsuba
def _mitsuba():
    """Mitsuba in ``llvm_ad_rgb`` (unless a variant is already set), with an LLVM >= 19."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        found = []
        for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib"):
            for p in glob.glob(os.path.join(d, "libLLVM*.so*")):
                m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(p))
                if m and int(m.group(1)) >= 19:
                    found.append((int(m.group(1)), p))
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = max(found)[1]
    import mitsuba as mi

    if mi.variant() is None:
        mi.set_variant("llvm_ad_rgb")
    return mi


# ------------------------------------------------------------------------------ colour
def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


def over_white(rgb_premult: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """A render (linear, premultiplied by its coverage) as an sRGB image over white."""
    a = alpha[..., None]
    straight = np.where(a > 1e-6, rgb_premult / np.maximum(a, 1e-6), 0.0)
    return linear_to_srgb(straight) * a + (1.0 - a)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[np.asarray(mask, bool)] ** 2
    mse = float(d.mean())
    return 99.0 if mse == 0 else 10.0 * math.log10(1.0 / mse)


# ------------------------------------------------------------------------------ meshes
@dataclass
class Surface:
    """A triangle mesh with one uv and one normal per vertex (uv (0, 0) = top-left)."""

    V: np.ndarray  # (n, 3) float64 positions
    F: np.ndarray  # (m, 3) int64 triangles
    UV: np.ndarray | None  # (n, 2) float64, or None: the file has none
    N: np.ndarray  # (n, 3) float64 unit shading normals


def _smooth_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, shared by the vertices at one position (no seams)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    _, group = np.unique(V, axis=0, return_inverse=True)
    group = group.reshape(-1)
    acc = np.zeros((group.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, group[F[:, k]], fn)
    n = acc[group]
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _read_obj(path: Path) -> Surface:
    vs, vts, vns, corners = [], [], [], []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            vs.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vts.append([float(x) for x in parts[1:3]])
        elif parts[0] == "vn":
            vns.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            poly = []
            for tok in parts[1:]:
                idx = (tok.split("/") + ["", ""])[:3]
                counts = (len(vs), len(vts), len(vns))
                poly.append(
                    tuple(
                        (int(s) - 1 if int(s) > 0 else c + int(s)) if s else -1
                        for s, c in zip(idx, counts, strict=True)
                    )
                )
            corners += [(poly[0], poly[i], poly[i + 1]) for i in range(1, len(poly) - 1)]
    if not corners:
        raise ValueError(f"{path}: no faces")
    keys = np.array([c for tri in corners for c in tri], np.int64)  # (3m, 3) v/vt/vn indices
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    V = np.asarray(vs, np.float64)[uniq[:, 0]]
    F = inv.reshape(-1, 3)
    has_uv = bool(vts) and (uniq[:, 1] >= 0).all()
    UV = None
    if has_uv:
        UV = np.asarray(vts, np.float64)[uniq[:, 1]]
        UV[:, 1] = 1.0 - UV[:, 1]  # OBJ's v runs up from the bottom row
    if vns and (uniq[:, 2] >= 0).all():
        N = np.asarray(vns, np.float64)[uniq[:, 2]]
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-30)
    else:
        N = _smooth_normals(V, F)
    return Surface(V, F, UV, N)


_GL_COMPONENTS = {5120: "b", 5121: "B", 5122: "h", 5123: "H", 5125: "I", 5126: "f"}
_GL_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _gltf_document(path: Path) -> tuple[dict, list[bytes]]:
    raw = path.read_bytes()
    if raw[:4] == b"glTF":  # GLB: header, a JSON chunk, then (optionally) one BIN chunk
        (jlen,) = struct.unpack("<I", raw[12:16])
        doc = json.loads(raw[20 : 20 + jlen])
        rest = raw[20 + jlen :]
        bins = [rest[8 : 8 + struct.unpack("<I", rest[:4])[0]]] if len(rest) >= 8 else []
        buffers = [bins[0] if "uri" not in b else (path.parent / b["uri"]).read_bytes()
                   for b in doc.get("buffers", [])]  # fmt: skip
        return doc, buffers
    doc = json.loads(raw)
    buffers = []
    for b in doc.get("buffers", []):
        uri = b["uri"]
        if uri.startswith("data:"):
            import base64

            buffers.append(base64.b64decode(uri.split(",", 1)[1]))
        else:
            buffers.append((path.parent / uri).read_bytes())
    return doc, buffers


def _accessor(doc: dict, buffers: list[bytes], i: int) -> np.ndarray:
    acc = doc["accessors"][i]
    if "sparse" in acc or "bufferView" not in acc:
        raise ValueError("sparse or buffer-less glTF accessors are not supported")
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype("<" + _GL_COMPONENTS[acc["componentType"]])
    width = _GL_WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride") or dtype.itemsize * width
    buf = buffers[view["buffer"]]
    n = acc["count"]
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(buf, np.uint8, count=len(buf) - start, offset=start),
        shape=(n, dtype.itemsize * width),
        strides=(stride, 1),
    )
    out = np.ascontiguousarray(rows).view(dtype).reshape(n, width).astype(np.float64)
    if acc.get("normalized"):
        out /= float(np.iinfo(dtype).max)
    return out


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], np.float64).reshape(4, 4).T  # column-major
    m = np.eye(4)
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, :3] *= np.asarray(node.get("scale", [1, 1, 1]), np.float64)[None, :]
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def _read_gltf(path: Path) -> tuple[Surface, dict, list[bytes], list[int]]:
    """The scene's triangles merged in world coordinates; also the document, its buffers and
    each merged primitive's material index (for :func:`read_glb_result`)."""
    doc, buffers = _gltf_document(path)
    parts, materials = [], []

    def visit(ni: int, parent: np.ndarray) -> None:
        node = doc["nodes"][ni]
        m = parent @ _node_matrix(node)
        if "mesh" in node:
            for prim in doc["meshes"][node["mesh"]]["primitives"]:
                if prim.get("mode", 4) != 4:
                    continue  # lines and points: nothing to texture
                at = prim["attributes"]
                V = _accessor(doc, buffers, at["POSITION"])
                F = (
                    _accessor(doc, buffers, prim["indices"]).astype(np.int64).reshape(-1, 3)
                    if "indices" in prim
                    else np.arange(len(V)).reshape(-1, 3)
                )
                UV = _accessor(doc, buffers, at["TEXCOORD_0"]) if "TEXCOORD_0" in at else None
                N = _accessor(doc, buffers, at["NORMAL"]) if "NORMAL" in at else None
                V = V @ m[:3, :3].T + m[:3, 3]
                if N is not None:
                    N = N @ np.linalg.inv(m[:3, :3])  # normals: the inverse transpose
                if np.linalg.det(m[:3, :3]) < 0:
                    F = F[:, ::-1]
                parts.append((V, F, UV, N))
                materials.append(prim.get("material", -1))
        for c in node.get("children", []):
            visit(c, m)

    scene = doc.get("scenes", [{"nodes": list(range(len(doc.get("nodes", []))))}])[
        doc.get("scene", 0)
    ]
    for ni in scene["nodes"]:
        visit(ni, np.eye(4))
    if not parts:
        raise ValueError(f"{path}: no triangles")
    offset, Fs = 0, []
    for V, F, _, _ in parts:
        Fs.append(F + offset)
        offset += len(V)
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate(Fs)
    UV = np.concatenate([p[2] for p in parts]) if all(p[2] is not None for p in parts) else None
    if all(p[3] is not None for p in parts):
        N = np.concatenate([p[3] for p in parts])
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-30)
    else:
        N = _smooth_normals(V, F)
    return Surface(V, F, UV, N), doc, buffers, materials


def read_surface(path: str | Path) -> Surface:
    """An OBJ or glTF/GLB mesh with its file's uvs (None if absent) and normals (computed,
    area-weighted and seam-free, if absent)."""
    path = Path(path)
    if path.suffix.lower() == ".obj":
        return _read_obj(path)
    if path.suffix.lower() in (".gltf", ".glb"):
        return _read_gltf(path)[0]
    raise ValueError(f"{path}: only .obj, .gltf and .glb meshes are read here")


def uvs_usable(s: Surface) -> bool:
    """Whether the file's uvs map into one texture (not tiling, not collapsed)."""
    if s.UV is None or s.UV.min() < -0.1 or s.UV.max() > 1.1:
        return False
    t = s.UV[s.F]
    area = np.abs(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))
    return float((area < 1e-12).mean()) <= 0.05


def uv_atlas(s: Surface, resolution: int = 2048, padding: int = 4) -> Surface:
    """The mesh cut into charts by xatlas (welded by position first, so charts follow the
    geometry, not the file's seams); normals carried over from the file."""
    import xatlas

    _, first, inv = np.unique(s.V, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    Vw, Fw = s.V[first], inv[s.F]
    c = (Vw.min(0) + Vw.max(0)) / 2
    r = float(np.linalg.norm(Vw - c, axis=1).max())
    atlas = xatlas.Atlas()  # its tolerances are absolute: unwrap at radius 100
    atlas.add_mesh(((Vw - c) * (100.0 / r)).astype(np.float32), Fw.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution, pack.padding = resolution, padding
    atlas.generate(xatlas.ChartOptions(), pack)
    vmap, faces, uv = atlas[0]
    normals = np.zeros((len(Vw), 3))
    np.add.at(normals, inv, s.N)  # the file's normals of the copies at one position
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
    return Surface(Vw[vmap], faces.astype(np.int64), uv.astype(np.float64), normals[vmap])


def write_obj(path: Path, s: Surface) -> Path:
    """``v / vt / vn`` with one index per vertex (vt stored OBJ-style, v flipped)."""
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in s.V]
    lines += [f"vt {u:.9g} {1.0 - v:.9g}" for u, v in s.UV]
    lines += [f"vn {x:.7g} {y:.7g} {z:.7g}" for x, y, z in s.N]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in f) for f in s.F]
    path.write_text("\n".join(lines) + "\n")
    return path


def uv_chart_mask(UV: np.ndarray, F: np.ndarray, n: int) -> np.ndarray:
    """(n, n) bool: texels whose centre lies inside one of the mesh's uv triangles."""
    import cv2

    mask = np.zeros((n, n), np.uint8)
    # texel (i, j) has its centre at uv ((j + 0.5) / n, (i + 0.5) / n); 4 bits of sub-texel
    pts = np.round((UV[F] * n - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(mask, list(pts), 1, lineType=cv2.LINE_8, shift=4)
    return mask > 0


# ------------------------------------------------------------------------------ maps
@dataclass
class Maps:
    """Linear material maps: albedo (H, W, 3), roughness and metallic (h, w, 1)."""

    albedo: np.ndarray
    roughness: np.ndarray
    metallic: np.ndarray


def striped_roughness(n: int = ROUGH_RES) -> np.ndarray:
    """0.25 / 0.80 in 8 stripes along u (the held-out protocol's roughness)."""
    u = (np.arange(n) + 0.5) / n
    row = 0.25 + 0.55 * (np.floor(u * 8) % 2)
    return np.broadcast_to(row[None, :, None], (n, n, 1)).astype(np.float32).copy()


def procedural_albedo(res: int = 2048, seed: int = 0) -> np.ndarray:
    """A painted albedo (linear) with detail at every scale down to one texel of ``res``.

    Four colour regions with sharp borders (from a smooth noise's level sets), a slower
    shading variation inside them, thin dark contour lines about 1.5 texels wide, and a
    per-texel grain of a few percent: what a 1024^2 texture cannot hold is the lines and the
    grain (and the borders' last texel).
    """
    import cv2

    rng = np.random.default_rng(seed)

    def smooth(cells: int) -> np.ndarray:
        g = rng.random((cells, cells)).astype(np.float32)
        return cv2.resize(g, (res, res), interpolation=cv2.INTER_CUBIC)

    t = 0.55 * smooth(5) + 0.3 * smooth(13) + 0.15 * smooth(40)
    palette = np.array(
        [[0.50, 0.10, 0.04], [0.62, 0.47, 0.22], [0.05, 0.20, 0.26], [0.30, 0.30, 0.28]],
        np.float32,
    )
    region = np.digitize(t, np.quantile(t, [0.3, 0.55, 0.8]))
    albedo = palette[region]
    albedo = cv2.GaussianBlur(albedo, (0, 0), 0.6)  # borders: sharp, not aliased
    albedo *= (0.8 + 0.4 * smooth(24))[..., None]
    s = smooth(9) * 14.0  # contour lines where s crosses an integer
    gy, gx = np.gradient(s)
    dist = np.abs(s - np.round(s)) / np.maximum(np.hypot(gx, gy), 1e-6)  # in texels
    line = np.clip(1.5 - dist, 0.0, 1.0)  # ~1.5 texels wide, antialiased
    albedo *= (1.0 - 0.7 * line)[..., None]
    grain = cv2.GaussianBlur(rng.standard_normal((res, res)).astype(np.float32), (0, 0), 0.5)
    albedo *= np.exp(0.15 * grain)[..., None]
    return np.clip(albedo, 0.02, 0.9).astype(np.float32)


def load_albedo_file(path: str | Path) -> np.ndarray:
    """An 8- or 16-bit sRGB image as linear float RGB at its own resolution."""
    from PIL import Image

    a = np.asarray(Image.open(path))
    scale = 65535.0 if a.dtype == np.uint16 else 255.0
    return srgb_to_linear(a[..., :3].astype(np.float32) / scale)


def area_resize(a: np.ndarray, n: int) -> np.ndarray:
    import cv2

    out = cv2.resize(a, (n, n), interpolation=cv2.INTER_AREA)
    return out.reshape(n, n, a.shape[-1]).astype(np.float32)


# ------------------------------------------------------------------------------ envmaps
def load_envmap(path: str | Path) -> np.ndarray:
    """An equirectangular .hdr / .exr as linear float32 RGB (H, W, 3)."""
    mi = _mitsuba()
    b = mi.Bitmap(str(path)).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, False)
    return np.array(b, dtype=np.float32)


def save_exr(path: Path, a: np.ndarray) -> Path:
    mi = _mitsuba()
    mi.Bitmap(np.ascontiguousarray(a, np.float32)).write(str(path))
    return path


# ------------------------------------------------------------------------------ cameras
def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world in the OpenGL camera frame (x right, y up, looking down -z)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(right, fwd), -fwd, eye
    return m


def ring(n: int, dist: float, elevation_deg: float, azimuth0_deg: float, center) -> list:
    out = []
    el = math.radians(elevation_deg)
    for i in range(n):
        az = math.radians(azimuth0_deg + 360.0 * i / n)
        d = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
        out.append(look_at(np.asarray(center) + dist * d, center))
    return out


def case_cameras(s: Surface) -> tuple[list, list, float]:
    """(24 training c2w, 4 unseen c2w, distance): the bounding sphere spans 95 % of the width."""
    used = s.V[np.unique(s.F)]
    c = (used.min(0) + used.max(0)) / 2
    r = float(np.linalg.norm(used - c, axis=1).max())
    dist = r / math.sin(math.radians(FOV_X_DEG / 2)) * 1.05
    train = ring(12, dist, 5.0, 0.0, c) + ring(12, dist, 40.0, 15.0, c)
    return train, ring(NOVEL_VIEWS, dist, 25.0, 22.5, c), dist


# ------------------------------------------------------------------------------ rendering
def _bitmap(a: np.ndarray) -> dict:
    mi = _mitsuba()
    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(a, np.float32)),
        "raw": True,
        "filter_type": "bilinear",
        "wrap_mode": "clamp",
    }


def _scene(s: Surface, maps: Maps, env: np.ndarray, max_depth: int):
    mi = _mitsuba()
    if s.UV is None:
        raise ValueError("the surface has no uvs to texture")
    bsdf = mi.load_dict(
        {
            "type": "twosided",  # an open mesh (a bowl's rim) is not black from behind
            "bsdf": {
                "type": "principled",
                "base_color": _bitmap(maps.albedo),
                "roughness": _bitmap(maps.roughness),
                "metallic": _bitmap(maps.metallic),
            },
        }
    )
    props = mi.Properties()
    props["bsdf"] = bsdf
    mesh = mi.Mesh(
        "object", len(s.V), len(s.F), props=props, has_vertex_normals=True,
        has_vertex_texcoords=True,
    )  # fmt: skip
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(np.asarray(s.V, np.float32).ravel())
    p["vertex_normals"] = mi.Float(np.asarray(s.N, np.float32).ravel())
    p["vertex_texcoords"] = mi.Float(np.asarray(s.UV, np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(s.F, np.uint32).ravel())
    p.update()
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": max_depth, "hide_emitters": True},
            "light": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env))},
            "object": mesh,
        }
    )


def render(
    s: Surface,
    maps: Maps,
    env: np.ndarray,
    c2ws: list,
    *,
    res: int = VIEW_RES,
    spp: int = 256,
    max_depth: int = 3,
    seed: int = 0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(rgb linear, premultiplied by coverage (res, res, 3), alpha (res, res))] per camera.

    Seeds are distinct per (seed, view, pass), so two calls with different ``seed`` give
    independent noise.
    """
    import drjit as dr

    mi = _mitsuba()
    scene = _scene(s, maps, env, max_depth)
    sensor = mi.load_dict(
        {
            "type": "perspective",
            "fov": FOV_X_DEG,
            "fov_axis": "x",
            "film": {
                "type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgba",
                "rfilter": {"type": "box"},
            },
            "sampler": {"type": "independent", "sample_count": min(spp, PASS_SPP)},
        }
    )  # fmt: skip
    sp = mi.traverse(sensor)
    out = []
    passes = [min(PASS_SPP, spp - k) for k in range(0, spp, PASS_SPP)]
    for i, c2w in enumerate(c2ws):
        sp["to_world"] = mi.ScalarTransform4f(np.asarray(c2w, np.float64) @ _OPENGL_TO_MITSUBA)
        sp.update()
        acc = np.zeros((res, res, 4), np.float64)
        for k, n in enumerate(passes):
            key = (seed * 1_000_003 + i * 1009 + k) % (2**31)
            img = mi.render(scene, sensor=sensor, spp=n, seed=dr.opaque(mi.UInt32, key))
            acc += np.array(img, np.float64) * n
        acc /= spp
        out.append((acc[..., :3].astype(np.float32), acc[..., 3].astype(np.float32)))
    return out


def exposure_scale(s: Surface, maps: Maps, env: np.ndarray, c2ws: list, max_depth: int) -> float:
    """The factor on ``env`` that puts the object's brightest 0.5 % of pixels (their largest
    channel, straight colour) at 0.9, from a 128 px / 32 spp pre-render of ``c2ws``."""
    pre = render(s, maps, env, c2ws, res=128, spp=32, max_depth=max_depth, seed=9)
    vals = np.concatenate(
        [(rgb.max(-1) / np.maximum(a, 1e-6))[a > 0.5] for rgb, a in pre]
    )  # fmt: skip
    return 0.9 / float(np.percentile(vals, 99.5))


# ------------------------------------------------------------------------------ views
def write_views(folder: Path, c2ws: list, images: list) -> Path:
    """``folder/transforms.json`` + ``images/NNN.png`` (8-bit sRGB, straight alpha)."""
    from PIL import Image

    (folder / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i, (c2w, (rgb, a)) in enumerate(zip(c2ws, images, strict=True)):
        straight = np.where(a[..., None] > 1e-6, rgb / np.maximum(a[..., None], 1e-6), 0.0)
        rgba = np.concatenate([linear_to_srgb(straight), np.clip(a, 0, 1)[..., None]], -1)
        name = f"images/{i:03d}.png"
        Image.fromarray((rgba * 255.0 + 0.5).astype(np.uint8), "RGBA").save(folder / name)
        frames.append({"file_path": name, "transform_matrix": np.asarray(c2w).tolist()})
    h, w = images[0][1].shape
    meta = {"camera_angle_x": math.radians(FOV_X_DEG), "w": w, "h": h, "frames": frames}
    (folder / "transforms.json").write_text(json.dumps(meta, indent=1))
    return folder


def read_view_png(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A written view as (sRGB straight colour (H, W, 3), alpha (H, W)) in [0, 1]."""
    from PIL import Image

    a = np.asarray(Image.open(path).convert("RGBA"), np.float32) / 255.0
    return a[..., :3], a[..., 3]


# ------------------------------------------------------------------------------ cases
def _digest_files(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(Path(p).name.encode())
        h.update(Path(p).read_bytes())
    return h.hexdigest()


def _mesh_files(mesh: Path) -> list[Path]:
    files = [mesh]
    if mesh.suffix.lower() == ".gltf":  # its external buffers are part of the mesh
        doc = json.loads(mesh.read_text())
        files += [mesh.parent / b["uri"] for b in doc.get("buffers", [])
                  if not b.get("uri", "data:").startswith("data:")]  # fmt: skip
    return files


def case_key(mesh: Path, albedo: str, train_env: Path, relight_env: Path, **settings) -> str:
    """A short hash of everything a case depends on: its files' contents, its settings and
    :data:`GT_VERSION`."""
    h = hashlib.sha256()
    h.update(_digest_files(_mesh_files(mesh)).encode())
    h.update((_digest_files([albedo]) if Path(albedo).is_file() else albedo).encode())
    h.update(_digest_files([train_env, relight_env]).encode())
    h.update(json.dumps(settings, sort_keys=True).encode())
    h.update(f"ground truth v{GT_VERSION}".encode())
    return h.hexdigest()[:12]


def _albedo(spec: str) -> np.ndarray:
    """``procedural:RES:SEED`` or an image file."""
    if spec.startswith("procedural"):
        _, res, seed = (spec.split(":") + ["2048", "0"])[:3]
        return procedural_albedo(int(res), int(seed))
    return load_albedo_file(spec)


def make_case(
    out: Path,
    mesh: Path,
    albedo: str,
    train_env: Path,
    relight_env: Path,
    *,
    max_depth: int = 3,
    spp: int = 256,
    log=print,
) -> dict:
    """Render one case into ``out`` (see the module docstring); returns its case.json."""
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    src = read_surface(mesh)
    if uvs_usable(src):
        s, fit_mesh = src, None
    else:  # tiling or absent uvs: the case's own atlas, given to the fit as an OBJ
        s = uv_atlas(src)
        fit_mesh = write_obj(out / "mesh.obj", s).name
    maps = Maps(_albedo(albedo), striped_roughness(), np.zeros((4, 4, 1), np.float32))
    np.save(out / "gt_roughness.npy", maps.roughness)
    from PIL import Image

    Image.fromarray((linear_to_srgb(maps.albedo) * 255 + 0.5).astype(np.uint8)).save(
        out / "gt_albedo.png"
    )
    train, novel, dist = case_cameras(s)
    k_train = exposure_scale(s, maps, load_envmap(train_env), train[::3], max_depth)
    k_novel = exposure_scale(s, maps, load_envmap(relight_env), novel, max_depth)
    env_train = (load_envmap(train_env) * k_train).astype(np.float32)
    env_novel = (load_envmap(relight_env) * k_novel).astype(np.float32)
    save_exr(out / "train_envmap.exr", env_train)
    save_exr(out / "novel_envmap.exr", env_novel)
    log(f"  exposure: train x{k_train:.4g}, relight x{k_novel:.4g}")
    t1 = time.perf_counter()
    views = render(s, maps, env_train, train, spp=spp, max_depth=max_depth, seed=1)
    clipped = float(
        np.mean(
            np.concatenate(
                [(rgb / np.maximum(a, 1e-6)[..., None]).max(-1)[a > 0.5] >= 1.0 for rgb, a in views]
            )
        )  # fmt: skip
    )
    write_views(out / "views", train, views)
    log(f"  {len(train)} views rendered in {time.perf_counter() - t1:.0f} s "
        f"({100 * clipped:.2f} % of object pixels clip)")  # fmt: skip
    t1 = time.perf_counter()
    gt = render(s, maps, env_novel, novel, spp=spp, max_depth=max_depth, seed=100)
    np.savez_compressed(
        out / "gt_novel.npz",
        c2w=np.stack(novel),
        rgb=np.stack([g[0] for g in gt]),
        alpha=np.stack([g[1] for g in gt]),
    )

    def score(renders):
        return [psnr(over_white(*r), over_white(*g), g[1] > 0.5)
                for r, g in zip(renders, gt, strict=True)]  # fmt: skip

    chart = uv_chart_mask(s.UV, s.F, maps.albedo.shape[0])
    floors = {
        "noise_floor": score(render(s, maps, env_novel, novel, spp=spp, max_depth=max_depth,
                                    seed=200)),
        "mean_albedo": score(render(
            s, Maps(np.broadcast_to(maps.albedo[chart].mean(0), (4, 4, 3)).copy(),
                    np.full((4, 4, 1), 0.5, np.float32), maps.metallic),
            env_novel, novel, spp=spp, max_depth=max_depth, seed=300)),
    }  # fmt: skip
    for n in (512, 1024):
        low = Maps(area_resize(maps.albedo, n), area_resize(maps.roughness, n), maps.metallic)
        floors[f"ceiling_{n}"] = score(
            render(s, low, env_novel, novel, spp=spp, max_depth=max_depth, seed=400 + n)
        )
    log(
        f"  relit ground truth, noise floor, baseline and ceilings ({5 * len(novel)} views) in "
        f"{time.perf_counter() - t1:.0f} s: floor {np.mean(floors['noise_floor']):.2f} dB, "
        f"ceilings {np.mean(floors['ceiling_512']):.2f} / {np.mean(floors['ceiling_1024']):.2f}"
    )
    case = {
        "mesh": str(mesh),
        "albedo": albedo,
        "albedo_res": int(maps.albedo.shape[0]),
        "train_env": str(train_env),
        "relight_env": str(relight_env),
        "fit_mesh": fit_mesh,
        "max_depth": max_depth,
        "spp": spp,
        "fov_x_deg": FOV_X_DEG,
        "res": VIEW_RES,
        "distance": dist,
        "exposure": {"train": k_train, "relight": k_novel},
        "clipped_fraction": clipped,
        "db": {k: float(np.mean(v)) for k, v in floors.items()},
        "db_per_view": {k: [round(x, 3) for x in v] for k, v in floors.items()},
        "render_s": time.perf_counter() - t0,
    }
    (out / "case.json").write_text(json.dumps(case, indent=1))
    return case


def ensure_case(root: Path, name: str, mesh: Path, albedo: str, train_env: Path,
                relight_env: Path, *, max_depth: int = 3, spp: int = 256, log=print) -> Path:  # fmt: skip
    """The cached case folder ``root/NAME__KEY``, rendered first if absent."""
    key = case_key(mesh, albedo, train_env, relight_env, max_depth=max_depth, spp=spp)
    folder = root / f"{name}__{key}"
    if (folder / "case.json").is_file():
        return folder
    log(f"rendering the ground truth of {name} into {folder} ...")
    tmp = root / f".{name}__{key}.{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        make_case(tmp, mesh, albedo, train_env, relight_env, max_depth=max_depth, spp=spp, log=log)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if (folder / "case.json").is_file():  # another process finished it meanwhile
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        shutil.rmtree(folder, ignore_errors=True)
        tmp.rename(folder)
    return folder


# ------------------------------------------------------------------------------ scoring
def _image_of(doc: dict, buffers: list[bytes], base: Path, tex: dict | None) -> np.ndarray | None:
    if tex is None:
        return None
    import io

    from PIL import Image

    img = doc["images"][doc["textures"][tex["index"]]["source"]]
    if "bufferView" in img:
        v = doc["bufferViews"][img["bufferView"]]
        off = v.get("byteOffset", 0)
        data = buffers[v["buffer"]][off : off + v["byteLength"]]
    else:
        data = (base / img["uri"]).read_bytes()
    a = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), np.float32) / 255.0
    return a


def read_glb_result(path: str | Path) -> tuple[Surface, Maps]:
    """A glTF/GLB with one pbrMetallicRoughness material, read as any glTF viewer would:
    base colour sRGB, roughness in the green and metallic in the blue channel, times their
    factors."""
    path = Path(path)
    s, doc, buffers, mats = _read_gltf(path)
    if len(set(mats)) != 1 or mats[0] < 0:
        raise ValueError(f"{path}: expected one material, found {sorted(set(mats))}")
    pbr = doc["materials"][mats[0]].get("pbrMetallicRoughness", {})
    bc = _image_of(doc, buffers, path.parent, pbr.get("baseColorTexture"))
    factor = np.asarray(pbr.get("baseColorFactor", [1, 1, 1, 1]), np.float32)[:3]
    albedo = (srgb_to_linear(bc) if bc is not None else np.ones((4, 4, 3), np.float32)) * factor
    mr = _image_of(doc, buffers, path.parent, pbr.get("metallicRoughnessTexture"))
    mr = mr if mr is not None else np.ones((4, 4, 3), np.float32)
    rough = mr[..., 1:2] * float(pbr.get("roughnessFactor", 1.0))
    metal = mr[..., 2:3] * float(pbr.get("metallicFactor", 1.0))
    return s, Maps(albedo.astype(np.float32), rough, metal)


def roughness_scores(gt_surface: Surface, gt_rough: np.ndarray, fit: Surface,
                     fit_maps: Maps) -> dict:  # fmt: skip
    """Roughness MAE over the uv charts' texels against the ground truth (at its 512^2), the
    same for a constant map at the fit's median, and the mean metallic there; as the held-out
    protocol scores them. Needs the fit's uv layout to be the case's: ``layout_iou`` says how
    well the two meshes' charts coincide (the scores are None below 0.98)."""
    n = gt_rough.shape[0]
    m = uv_chart_mask(gt_surface.UV, gt_surface.F, n)
    mf = uv_chart_mask(fit.UV, fit.F, n)
    iou = float((m & mf).sum() / max((m | mf).sum(), 1))
    out = {"layout_iou": iou, "roughness_mae": None, "roughness_mae_constant": None,
           "metallic_mean": None}  # fmt: skip
    if iou < 0.98:
        return out
    g = gt_rough[..., 0]
    r = area_resize(fit_maps.roughness, n)[..., 0]
    out["roughness_mae"] = float(np.abs(r - g)[m].mean())
    out["roughness_mae_constant"] = float(np.abs(np.median(r[m]) - g)[m].mean())
    out["metallic_mean"] = float(area_resize(fit_maps.metallic, n)[..., 0][m].mean())
    return out


def score_result(
    case_dir: Path,
    result_dir: Path,
    *,
    mesh: Path | None = None,
    train_views: int = 4,
    sheet: Path | None = None,
) -> dict:
    """Relit PSNR at the unseen views under the relight envmap, train PSNR at
    ``train_views`` of the training cameras (against the 8-bit views the fit was given),
    roughness and metallic scores: the fit's ``model.glb`` rendered by :func:`render`.
    ``mesh``: the case's source mesh file (default: the path its case.json names). Renders
    at the case's own samples per pixel, so their noise is the noise floor's. ``sheet``: write
    a PNG there, the relit ground truth above the fit's relit renders."""
    case = json.loads((case_dir / "case.json").read_text())
    md, spp = case["max_depth"], case["spp"]
    fit_s, fit_maps = read_glb_result(result_dir / "model.glb")
    gt = np.load(case_dir / "gt_novel.npz")
    relit = render(fit_s, fit_maps, load_envmap(case_dir / "novel_envmap.exr"), list(gt["c2w"]),
                   spp=spp, max_depth=md, seed=7)  # fmt: skip
    per_view = [psnr(over_white(*r), over_white(g, a), a > 0.5)
                for r, g, a in zip(relit, gt["rgb"], gt["alpha"], strict=True)]  # fmt: skip
    if sheet is not None:
        from PIL import Image

        truth = [over_white(g, a) for g, a in zip(gt["rgb"], gt["alpha"], strict=True)]
        rows = [np.concatenate(truth, 1), np.concatenate([over_white(*r) for r in relit], 1)]
        Image.fromarray((np.concatenate(rows, 0) * 255 + 0.5).astype(np.uint8)).save(sheet)
    meta = json.loads((case_dir / "views" / "transforms.json").read_text())
    picks = np.linspace(0, len(meta["frames"]) - 1, train_views).round().astype(int)
    frames = [meta["frames"][i] for i in picks]
    train = render(fit_s, fit_maps, load_envmap(case_dir / "train_envmap.exr"),
                   [np.asarray(f["transform_matrix"]) for f in frames], spp=spp, max_depth=md,
                   seed=17)  # fmt: skip
    train_db = []
    for (rgb, a), f in zip(train, frames, strict=True):
        photo, pa = read_view_png(case_dir / "views" / f["file_path"])
        train_db.append(psnr(over_white(rgb, a), photo * pa[..., None] + 1 - pa[..., None],
                             pa > 0.5))  # fmt: skip
    src = case_dir / case["fit_mesh"] if case["fit_mesh"] else Path(mesh or case["mesh"])
    gt_s = read_surface(src)
    rs = roughness_scores(gt_s, np.load(case_dir / "gt_roughness.npy"), fit_s, fit_maps)
    return {
        "relit_db": float(np.mean(per_view)),
        "relit_per_view": [round(p, 3) for p in per_view],
        "train_db": float(np.mean(train_db)),
        **rs,
    }


def add_sun(
    env: np.ndarray,
    *,
    elevation_deg: float = 40.0,
    column: float = 0.3,
    radius_deg: float = 0.5,
    fraction: float = 0.7,
    sub: int = 8,
) -> np.ndarray:
    """``env`` with a sun disc added that holds ``fraction`` of the total power (solid-angle
    weighted luminance), a clear day's proportions; centred ``elevation_deg`` above the
    horizon at ``column`` (0-1) of the image, each pixel's share of the disc supersampled."""
    H, W, _ = env.shape
    lum = env @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    pix_sr = (np.pi / H) * (2 * np.pi / W) * np.sin((np.arange(H) + 0.5) / H * np.pi)
    sky = float((lum * pix_sr[:, None]).sum())
    th0, ph0 = math.radians(90.0 - elevation_deg), 2 * np.pi * column
    c0 = np.array([math.sin(th0) * math.cos(ph0), math.cos(th0), math.sin(th0) * math.sin(ph0)])
    # pixels within a few radii of the centre, supersampled sub x sub
    span = math.radians(radius_deg) * 3
    rows = np.arange(
        max(0, int((th0 - span) / np.pi * H)), min(H, int((th0 + span) / np.pi * H) + 1)
    )
    cover = np.zeros((H, W))
    o = (np.arange(sub) + 0.5) / sub
    for i in rows:
        th = (i + o) / H * np.pi
        ph = (np.arange(W)[:, None] + o[None, :]) / W * 2 * np.pi  # (W, sub)
        d = np.stack(np.broadcast_arrays(
            np.sin(th)[None, None, :] * np.cos(ph)[..., None], np.cos(th)[None, None, :],
            np.sin(th)[None, None, :] * np.sin(ph)[..., None]), -1)  # fmt: skip
        inside = (d @ c0) >= math.cos(math.radians(radius_deg))
        cover[i] = inside.mean(axis=(1, 2))
    sun_sr = float((cover * pix_sr[:, None]).sum())
    radiance = fraction / (1 - fraction) * sky / sun_sr  # luminance of the white disc
    return (env + (radiance * cover)[..., None].astype(np.float32)).astype(np.float32)
