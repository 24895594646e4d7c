"""Mesh loading: uv conventions, scene merging, xatlas atlas + cache, normals, bad input."""

from __future__ import annotations

import base64
import json
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from mitexture import scenes
from mitexture.assets import mesh as mesh_mod
from mitexture.assets.mesh import compute_vertex_normals, load_mesh, normalization
from mitexture.errors import MitextureError


@pytest.fixture
def cache(tmp_path) -> Path:
    return tmp_path / "cache"


def uv_areas(m) -> np.ndarray:
    t = m.uv[m.faces].astype(np.float64)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def assert_full_atlas(m):
    assert m.uv.shape == (len(m.vertices), 2)
    assert m.uv.min() >= 0.0 and m.uv.max() <= 1.0
    assert np.all(uv_areas(m) > 0)  # every face covered, none collapsed
    assert np.isfinite(m.normals).all()
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-5)


QUAD_OBJ = """\
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0.25 0.75
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""


# ------------------------------------------------------------------------------ uv conventions


def test_obj_uv_is_flipped_to_top_left_origin(tmp_path, cache):
    (tmp_path / "q.obj").write_text(QUAD_OBJ)
    m = load_mesh(tmp_path / "q.obj", cache_dir=cache)
    # vt (0, 0) is the OBJ's bottom-left; Mitsuba's (0, 0) is top-left: it must become (0, 1).
    i = int(np.flatnonzero(np.all(m.vertices == [0, 0, 0], axis=1))[0])
    assert np.allclose(m.uv[i], [0, 1])
    j = int(np.flatnonzero(np.all(m.vertices == [0, 1, 0], axis=1))[0])
    assert np.allclose(m.uv[j], [0.25, 0.25])
    assert m.notes == ["no vertex normals in file: computed area-weighted normals"]
    assert not (cache / "uv").exists()  # file uvs kept: xatlas never ran


def _gltf(
    tmp_path: Path, layout: str = "datauri"
) -> tuple[Path, np.ndarray, np.ndarray, list[np.ndarray]]:
    """A glTF with one triangle mesh instanced by two nodes (translation; rotation+scale).

    No material on purpose: trimesh drops the uvs of material-less primitives unless the
    loader patches one in. ``layout``: 'datauri' / 'external' (.gltf + .bin) / 'glb'.
    """
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    tex = np.array([[0.0, 0.0], [1.0, 0.0], [0.25, 0.75]], np.float32)  # glTF: (0,0) top-left
    idx = np.array([0, 1, 2], np.uint16)
    blob = pos.tobytes() + tex.tobytes() + idx.tobytes() + b"\0\0"
    gltf = {
        "asset": {"version": "2.0"},
        "buffers": [
            {
                "byteLength": len(blob),
                "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode(),
            }
        ],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 24},
            {"buffer": 0, "byteOffset": 60, "byteLength": 6},
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 0],
            },
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
        "meshes": [
            {"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2}]}
        ],
        "nodes": [
            {"mesh": 0, "translation": [5.0, 0.0, 0.0]},
            # 90 degrees about +z (quaternion x, y, z, w), then uniform scale 2
            {
                "mesh": 0,
                "rotation": [0.0, 0.0, 0.7071067811865476, 0.7071067811865476],
                "scale": [2.0, 2.0, 2.0],
            },
        ],
        "scenes": [{"nodes": [0, 1]}],
        "scene": 0,
    }
    if layout == "external":
        (tmp_path / "two.bin").write_bytes(blob)
        gltf["buffers"][0]["uri"] = "two.bin"
    if layout == "glb":
        del gltf["buffers"][0]["uri"]
        text = json.dumps(gltf).encode()
        text += b" " * (-len(text) % 4)
        body = (
            struct.pack("<I", len(text))
            + b"JSON"
            + text
            + struct.pack("<I", len(blob))
            + b"BIN\0"
            + blob
        )
        path = tmp_path / "two.glb"
        path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    else:
        path = tmp_path / "two.gltf"
        path.write_text(json.dumps(gltf))
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float64) * 2
    return path, pos, tex, [pos + [5, 0, 0], pos @ rot.T]


@pytest.mark.parametrize("layout", ["datauri", "external", "glb"])
def test_gltf_nodes_merged_with_transforms_and_uv_kept_top_left(tmp_path, cache, layout):
    path, pos, tex, world = _gltf(tmp_path, layout)
    m = load_mesh(path, cache_dir=cache)
    assert m.faces.shape == (2, 3)
    got = sorted(map(tuple, np.round(m.vertices, 5)))
    want = sorted(map(tuple, np.round(np.concatenate(world), 5)))
    assert got == want
    # glTF already uses Mitsuba's top-left rule: the file's texcoords come out unchanged.
    for k, v in enumerate(m.vertices):
        src = [i for i, w in enumerate(np.concatenate(world)) if np.allclose(w, v, atol=1e-5)][0]
        assert np.allclose(m.uv[k], tex[src % 3])
    # Normals follow the transformed triangles (both lie in z = 0, counter-clockwise: +z).
    assert np.allclose(m.normals, [0, 0, 1], atol=1e-6)
    assert not any("xatlas" in n for n in m.notes)


def test_glb_scene_built_by_trimesh_keeps_node_transform(tmp_path, cache):
    trimesh = pytest.importorskip("trimesh")
    box = trimesh.creation.box(extents=[1, 2, 3])
    moved = trimesh.transformations.translation_matrix(
        [3, -1, 2]
    ) @ trimesh.transformations.rotation_matrix(0.7, [0, 1, 0])
    scene = trimesh.Scene()
    scene.add_geometry(box, node_name="moved", transform=moved)
    scene.add_geometry(box, node_name="origin")
    scene.export(tmp_path / "s.glb")
    m = load_mesh(tmp_path / "s.glb", cache_dir=cache)
    expected = np.concatenate([trimesh.transform_points(box.vertices, moved), box.vertices])
    # xatlas splits vertices at its seams: compare the sets of positions, both ways.
    dist = np.linalg.norm(m.vertices[:, None].astype(np.float64) - expected[None], axis=2)
    assert dist.min(1).max() < 1e-5 and dist.min(0).max() < 1e-5
    # Outward normals survive the rotation: normal . (vertex - its box centre) > 0.
    centres = np.where(
        np.linalg.norm(m.vertices - moved[:3, 3], axis=1)[:, None] < 2.5, moved[:3, 3], 0
    )
    assert np.all(np.sum(m.normals * (m.vertices - centres), axis=1) > 0)


def test_evo_bowl_uv_equals_raw_gltf_texcoords(cache):
    gltf_path = scenes.mesh("evo_bowl")
    g = json.loads(gltf_path.read_text())
    acc = g["accessors"][g["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
    view = g["bufferViews"][acc["bufferView"]]
    assert view.get("byteStride", 8) == 8
    buf = (gltf_path.parent / g["buffers"][0]["uri"]).read_bytes()
    offset = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    raw = np.frombuffer(buf, np.float32, acc["count"] * 2, offset).reshape(-1, 2)
    m = load_mesh(gltf_path, cache_dir=cache)
    # trimesh flips v in float32 and we flip back: equal to float32 rounding.
    assert m.uv.shape == raw.shape and np.allclose(m.uv, raw, rtol=0, atol=2e-7)
    assert m.notes == []


# ------------------------------------------------------------------------------ xatlas


def test_pitcher_gets_full_atlas_and_keeps_coordinates(cache):
    path = scenes.mesh("pitcher")
    m = load_mesh(path, cache_dir=cache)
    assert_full_atlas(m)
    assert len(m.faces) == 6080
    assert any("xatlas" in n and "no uvs" in n for n in m.notes)
    raw = np.array(
        [ln.split()[1:4] for ln in path.read_text().splitlines() if ln.startswith("v ")], np.float64
    )
    raw64 = {tuple(r) for r in raw}
    assert m.vertices.dtype == np.float64
    assert all(tuple(v) in raw64 for v in m.vertices)  # split copies only, never moved
    # Copies made at the new seams share one normal (normals computed before splitting).
    _, inverse = np.unique(m.vertices, axis=0, return_inverse=True)
    for g in np.unique(inverse.reshape(-1))[:200]:
        assert np.ptp(m.normals[inverse.reshape(-1) == g], axis=0).max() < 1e-6


def _sphere_obj(path: Path, *, uv_faces: float = 1.0, uv_scale: float = 1.0) -> Path:
    """An icosphere OBJ whose first ``uv_faces`` share of faces has vt (spherical uvs times
    ``uv_scale``, so > 1 tiles) and the rest none, in a second object with its own material,
    as Blender writes a mesh only partly unwrapped."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(s.vertices)
    uv = np.stack([np.arctan2(v[:, 0], v[:, 2]) / (2 * np.pi) + 0.5, v[:, 1] * 0.5 + 0.5], 1)
    lines = [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in uv * uv_scale]
    n_uv = int(round(uv_faces * len(s.faces)))
    for k, (a, b, c) in enumerate(np.asarray(s.faces) + 1):
        if k in (0, n_uv):
            lines += [f"o part{k}", f"usemtl m{k}"]
        lines.append(f"f {a}/{a} {b}/{b} {c}/{c}" if k < n_uv else f"f {a} {b} {c}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_partial_uvs_are_replaced(tmp_path, cache):
    m = load_mesh(_sphere_obj(tmp_path / "partial.obj", uv_faces=1 / 3), cache_dir=cache)
    assert_full_atlas(m)
    assert len(m.faces) == 320
    assert any("partial uvs" in n for n in m.notes)


def test_spot_keeps_file_uvs_and_tiling_uvs_are_replaced(tmp_path, cache):
    spot = load_mesh(scenes.mesh("spot"), cache_dir=cache)
    assert spot.notes == [] and len(spot.faces) == 5856
    assert not (cache / "uv").exists()
    tiling = _sphere_obj(tmp_path / "tiling.obj", uv_scale=4.0)
    m = load_mesh(tiling, cache_dir=cache)
    assert_full_atlas(m)
    assert any("outside [0, 1]" in n for n in m.notes)
    kept = load_mesh(tiling, cache_dir=cache, uv_mode="keep")
    assert kept.uv.max() > 3  # the tiling layout, as the file has it


def test_atlas_cache_is_written_and_hit(tmp_path, cache, monkeypatch):
    xatlas = pytest.importorskip("xatlas")
    (tmp_path / "q.obj").write_text("\n".join(QUAD_OBJ.splitlines()[:4]) + "\nf 1 2 3\nf 1 3 4\n")
    first = load_mesh(tmp_path / "q.obj", cache_dir=cache)
    files = list((cache / "uv").iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"  # and no stray temp files

    def boom(*args, **kwargs):
        raise AssertionError("xatlas ran although the atlas was cached")

    monkeypatch.setattr(xatlas, "Atlas", boom)
    monkeypatch.setattr(xatlas, "parametrize", boom)
    second = load_mesh(tmp_path / "q.obj", cache_dir=cache)
    assert second.key == first.key and np.array_equal(second.uv, first.uv)
    # The default cache location honours $MITEXTURE_CACHE.
    monkeypatch.setenv("MITEXTURE_CACHE", str(cache))
    assert mesh_mod.default_cache_dir() == cache
    assert load_mesh(tmp_path / "q.obj").key == first.key


def test_corrupt_cache_file_is_recomputed(tmp_path, cache):
    (tmp_path / "q.obj").write_text("\n".join(QUAD_OBJ.splitlines()[:4]) + "\nf 1 2 3\nf 1 3 4\n")
    first = load_mesh(tmp_path / "q.obj", cache_dir=cache)
    (cache_file,) = (cache / "uv").iterdir()
    cache_file.write_bytes(b"garbage")
    assert load_mesh(tmp_path / "q.obj", cache_dir=cache).key == first.key


# ------------------------------------------------------------------------------ normals


@pytest.mark.parametrize("ext", ["obj", "ply"])
def test_normals_point_outward_on_a_sphere(tmp_path, cache, ext):
    trimesh = pytest.importorskip("trimesh")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    if ext == "obj":
        sphere.export(tmp_path / "s.obj", include_normals=False)
    else:
        sphere.export(tmp_path / "s.ply")
    m = load_mesh(tmp_path / f"s.{ext}", cache_dir=cache)
    assert len(m.faces) == len(sphere.faces)
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-6)
    cos = np.sum(m.normals * m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True), axis=1)
    assert cos.min() > 0.99


def test_normals_are_area_weighted():
    # Vertex 0 touches a big triangle (normal +z) and a tiny one (normal +x), both with a
    # 90-degree corner there: angle weighting would give (1, 0, 1)/sqrt 2, area weighting ~+z.
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0.1, 0], [0, 0, 0.1]], np.float64)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    n = compute_vertex_normals(v, f)
    assert n[0] @ [0, 0, 1] > 0.9999
    assert np.allclose(n[4], [1, 0, 0])


def test_file_normals_are_used(tmp_path, cache):
    text = QUAD_OBJ.replace("vt 0 0\n", "vn 0 0.6 0.8\nvt 0 0\n").replace(
        "f 1/1 2/2 3/3\nf 1/1 3/3 4/4", "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1"
    )
    (tmp_path / "n.obj").write_text(text)
    m = load_mesh(tmp_path / "n.obj", cache_dir=cache)
    assert np.allclose(m.normals, [0, 0.6, 0.8], atol=1e-6)  # not the geometric +z
    assert m.notes == []


# ------------------------------------------------------------------------------ degenerate faces, key, normalisation


def test_degenerate_faces_are_dropped_with_a_warning(tmp_path, cache):
    text = QUAD_OBJ + "v 2 0 0\nf 1/1 1/1 2/2\nf 1/1 2/2 5/2\n"  # repeated index; collinear
    (tmp_path / "d.obj").write_text(text)
    with pytest.warns(UserWarning, match="dropped 2 degenerate faces"):
        m = load_mesh(tmp_path / "d.obj", cache_dir=cache)
    assert len(m.faces) == 2
    assert any("dropped 2 degenerate faces" in n for n in m.notes)


def test_key_is_a_content_hash(tmp_path, cache):
    (tmp_path / "a.obj").write_text(QUAD_OBJ)
    (tmp_path / "b.obj").write_text(QUAD_OBJ.replace("v 1 1 0", "v 1 1 0.5"))
    a1, a2 = (
        load_mesh(tmp_path / "a.obj", cache_dir=cache),
        load_mesh(tmp_path / "a.obj", cache_dir=cache),
    )
    b = load_mesh(tmp_path / "b.obj", cache_dir=cache)
    assert a1.key == a2.key and len(a1.key) == 40 and a1.key != b.key
    assert a1.vertices.dtype == np.float64 and a1.faces.dtype == np.int32
    assert a1.uv.dtype == np.float32 and a1.normals.dtype == np.float32


def test_normalization_maps_into_unit_sphere(tmp_path, cache):
    import trimesh

    big = trimesh.load(scenes.mesh("spot"), process=False, force="mesh")
    big.vertices = big.vertices * 60.0 + [40.0, -7.0, 3.0]  # ~115 units across, off-centre
    big.export(tmp_path / "big.obj")
    m = load_mesh(tmp_path / "big.obj", cache_dir=cache)
    center, scale = normalization(m)
    x = (m.vertices - center) * scale
    assert np.linalg.norm(x, axis=1).max() == pytest.approx(1.0, abs=1e-6)
    assert np.allclose((x.min(0) + x.max(0)) / 2, 0, atol=1e-6)
    assert m.vertices.max() > 10  # the mesh itself stays in its own coordinates


# ------------------------------------------------------------------------------ errors


def _raises(path, pattern, **kw):
    with pytest.raises(MitextureError, match=pattern) as e, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_mesh(path, **kw)
    assert "\n" not in str(e.value) and Path(path).name in str(e.value)


def test_errors(tmp_path, cache):
    _raises(tmp_path / "missing.obj", "not found")
    (tmp_path / "empty.obj").write_text("# nothing here\n")
    _raises(tmp_path / "empty.obj", "no faces", cache_dir=cache)
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    _raises(tmp_path / "points.obj", "no faces", cache_dir=cache)
    (tmp_path / "broken.glb").write_bytes(b"glTF" + b"\x00\xff" * 50)
    _raises(tmp_path / "broken.glb", "unreadable or corrupt", cache_dir=cache)
    (tmp_path / "broken.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n"
    )
    _raises(tmp_path / "broken.ply", "unreadable or corrupt", cache_dir=cache)
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    _raises(tmp_path / "nan.obj", "NaN/inf", cache_dir=cache)
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 1 2\n")
    _raises(tmp_path / "flat.obj", "only degenerate faces", cache_dir=cache)
    (tmp_path / "mesh.fbx").write_text("x")
    _raises(tmp_path / "mesh.fbx", "unsupported mesh format", cache_dir=cache)
