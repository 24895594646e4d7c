"""glTF 2.0 binary (.glb) export: one mesh, one pbrMetallicRoughness material, embedded PNGs.

Written by hand (JSON + one BIN chunk) rather than through trimesh's exporter so that every
convention is explicit here and cannot change under us: trimesh flips v on glTF import/export
(it stores OBJ-style uvs internally), may merge or reorder vertices, and re-encodes images.

Conventions (glTF 2.0 spec, section 3.9 materials / 3.8.4 texture coordinates):
* TEXCOORD_0 has its origin at the top-left of the image -- the same rule as MeshData.uv, so
  uvs are written unchanged (no flip).
* baseColorTexture is sRGB-encoded; metallicRoughnessTexture is linear with roughness in G and
  metallic in B. Its R channel is unused by the material; we store R = 255 because tools that
  pack ambient occlusion into R (the ORM convention) then read "not occluded" rather than
  "fully occluded" -- no occlusionTexture is declared.
* baseColorFactor = (1, 1, 1, 1) and metallicFactor = roughnessFactor = 1, so the textures
  hold the final values.
* Vertex positions stay in the mesh's own coordinates; normals are renormalised to unit
  length as the spec requires.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..assets import MeshData
from ..errors import MitextureError
from ..files import write_bytes
from .textures import as_map, png_bytes

_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT = 5126
_UNSIGNED_INT = 5125
_LINEAR = 9729
_LINEAR_MIPMAP_LINEAR = 9987
_REPEAT = 10497
_GLB_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A  # "JSON"
_CHUNK_BIN = 0x004E4942  # "BIN\0"


def pack_metallic_roughness(
    roughness: np.ndarray | None, metallic: np.ndarray | None
) -> np.ndarray:
    """(H, W, 3) linear map with R = 1, G = roughness, B = metallic (glTF's channel rule).

    A missing map is filled with its default (roughness 1, metallic 0); both given maps must
    share one resolution.
    """
    r = None if roughness is None else as_map(roughness, "roughness")[:, :, 0]
    m = None if metallic is None else as_map(metallic, "metallic")[:, :, 0]
    if r is None and m is None:
        raise ValueError("need roughness or metallic to pack")
    if r is not None and m is not None and r.shape != m.shape:
        raise MitextureError(
            f"roughness {r.shape} and metallic {m.shape} maps must share one resolution for glTF"
        )
    shape = (r if r is not None else m).shape
    out = np.empty((*shape, 3), np.float32)
    out[:, :, 0] = 1.0
    out[:, :, 1] = 1.0 if r is None else r
    out[:, :, 2] = 0.0 if m is None else m
    return out


class _Bin:
    """Accumulates the BIN chunk and its bufferViews, 4-byte aligned as the spec requires."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []

    def add(self, payload: bytes, target: int | None = None) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(payload)}
        if target is not None:
            view["target"] = target
        self.data += payload
        self.views.append(view)
        return len(self.views) - 1


def glb_bytes(mesh: MeshData, maps: Mapping[str, np.ndarray], *, name: str = "mitexture") -> bytes:
    """The .glb file content for ``mesh`` textured with ``maps`` (albedo required)."""
    if "albedo" not in maps:
        raise MitextureError("glTF export needs an 'albedo' map")
    v64 = np.asarray(mesh.vertices, np.float64)
    # float32 positions far from the origin lose their detail (a scan georeferenced at
    # 4.5e6 m resolves to 0.5 m): there the positions are relative to the bounding-box
    # centre and the node carries the centre, which glTF's JSON holds in double precision
    offset = np.zeros(3)
    if len(v64):
        lo, hi = v64.min(0), v64.max(0)
        centre = (lo + hi) / 2
        if np.abs(centre).max() > 1e3 * max(float(np.abs(hi - lo).max()), 1e-30):
            offset = centre
    v = np.ascontiguousarray(v64 - offset, np.float32)
    f = np.ascontiguousarray(mesh.faces, np.uint32)
    uv = np.ascontiguousarray(mesh.uv, np.float32)  # glTF and MeshData share the top-left origin
    n = np.asarray(mesh.normals, np.float32)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.ascontiguousarray(
        np.where(length > 1e-12, n / np.maximum(length, 1e-12), [0, 0, 1]), np.float32
    )
    if len(v) == 0 or len(f) == 0:
        raise MitextureError("cannot export an empty mesh to glTF")
    if f.max() >= len(v):
        raise MitextureError("mesh faces index past the vertex array")

    buf = _Bin()
    accessors = []

    def accessor(arr: np.ndarray, kind: str, target: int, ctype: int, minmax: bool = False) -> int:
        acc = {
            "bufferView": buf.add(arr.tobytes(), target),
            "componentType": ctype,
            "count": int(arr.shape[0]) if kind != "SCALAR" else int(arr.size),
            "type": kind,
        }
        if minmax:  # required for POSITION
            acc["min"] = arr.min(0).astype(float).tolist()
            acc["max"] = arr.max(0).astype(float).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    attributes = {
        "POSITION": accessor(v, "VEC3", _ARRAY_BUFFER, _FLOAT, minmax=True),
        "NORMAL": accessor(n, "VEC3", _ARRAY_BUFFER, _FLOAT),
        "TEXCOORD_0": accessor(uv, "VEC2", _ARRAY_BUFFER, _FLOAT),
    }
    indices = accessor(f.reshape(-1), "SCALAR", _ELEMENT_ARRAY_BUFFER, _UNSIGNED_INT)

    images, textures = [], []

    def texture(rgb: np.ndarray, srgb: bool, label: str) -> dict:
        images.append(
            {"bufferView": buf.add(png_bytes(rgb, srgb)), "mimeType": "image/png", "name": label}
        )
        textures.append({"sampler": 0, "source": len(images) - 1, "name": label})
        return {"index": len(textures) - 1, "texCoord": 0}

    pbr: dict = {
        "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
        "baseColorTexture": texture(as_map(maps["albedo"], "albedo"), True, "albedo"),
        "metallicFactor": 1.0,
        "roughnessFactor": 1.0,
    }
    if "roughness" in maps or "metallic" in maps:
        mr = pack_metallic_roughness(maps.get("roughness"), maps.get("metallic"))
        pbr["metallicRoughnessTexture"] = texture(mr, False, "metallicRoughness")
    else:  # glTF defaults would make the surface a rough metal; state a dielectric instead
        pbr["metallicFactor"] = 0.0

    gltf = {
        "asset": {"version": "2.0", "generator": "mitexture"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [
            {"mesh": 0, "name": name} | ({"translation": offset.tolist()} if offset.any() else {})
        ],
        "meshes": [
            {
                "name": name,
                "primitives": [
                    {"attributes": attributes, "indices": indices, "material": 0, "mode": 4}
                ],
            }
        ],
        "materials": [{"name": name, "pbrMetallicRoughness": pbr, "doubleSided": True}],
        "samplers": [
            {
                "magFilter": _LINEAR,
                "minFilter": _LINEAR_MIPMAP_LINEAR,
                "wrapS": _REPEAT,
                "wrapT": _REPEAT,
            }
        ],
        "textures": textures,
        "images": images,
        "accessors": accessors,
        "bufferViews": buf.views,
        "buffers": [{"byteLength": len(buf.data)}],
    }
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)  # JSON chunk is padded with spaces
    bin_ = bytes(buf.data) + b"\0" * (-len(buf.data) % 4)
    total = 12 + 8 + len(js) + 8 + len(bin_)
    return b"".join(
        [
            struct.pack("<III", _GLB_MAGIC, 2, total),
            struct.pack("<II", len(js), _CHUNK_JSON),
            js,
            struct.pack("<II", len(bin_), _CHUNK_BIN),
            bin_,
        ]
    )


def write_glb(
    path: str | os.PathLike,
    mesh: MeshData,
    maps: Mapping[str, np.ndarray],
    *,
    name: str = "mitexture",
) -> Path:
    """Write ``mesh`` with its albedo/roughness/metallic ``maps`` as a glTF 2.0 binary (atomic)."""
    return write_bytes(path, glb_bytes(mesh, maps, name=name))
