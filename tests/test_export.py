"""Export: texture files, GLB, OBJ+MTL, Mitsuba scene.xml + PLY, export_all's folder layout."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mitexture import scenes
from mitexture.assets import MeshData
from mitexture.assets.images import load_exr, save_exr
from mitexture.errors import MitextureError
from mitexture.export import export_all, read_textures, write_glb, write_obj, write_textures
from mitexture.export.mitsuba_xml import look_at, write_ply, write_scene_xml

SPOT = scenes.mesh("spot")


def quad() -> MeshData:
    """Unit quad facing +z; uv (0, 0) (top-left texel) at world (0, 1, 0), u along +x."""
    v = np.array([[0, 1, 0], [1, 1, 0], [1, 0, 0], [0, 0, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    f = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    return MeshData(v, f, uv, np.tile(np.float32([0, 0, 1]), (4, 1)))


def load_spot() -> MeshData:
    import trimesh

    m = trimesh.load(SPOT, process=False)
    uv = np.asarray(m.visual.uv, np.float32).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    return MeshData(
        np.asarray(m.vertices, np.float32),
        np.asarray(m.faces, np.int32),
        uv,
        np.asarray(m.vertex_normals, np.float32),
    )


QUADRANTS = {  # (top/bottom, left/right) in texture rows/cols -> linear colour
    (0, 0): (1.0, 0.0, 0.0),
    (0, 1): (0.0, 1.0, 0.0),
    (1, 0): (0.0, 0.0, 1.0),
    (1, 1): (1.0, 1.0, 1.0),
}


def quadrant_albedo(t: int = 8) -> np.ndarray:
    a = np.zeros((t, t, 3), np.float32)
    h = t // 2
    for (r, c), col in QUADRANTS.items():
        a[r * h : (r + 1) * h, c * h : (c + 1) * h] = col
    return a


def block_maps(t: int = 64, block: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    """Maps made of constant blocks with random values (robust to sampling-rule rounding)."""
    rng = np.random.default_rng(seed)
    nb = t // block

    def blocks(c: int) -> np.ndarray:
        return np.kron(rng.random((nb, nb, c)), np.ones((block, block, 1))).astype(np.float32)

    return {"albedo": blocks(3), "roughness": blocks(1), "metallic": blocks(1)}


def srgb8(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return np.round(255 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055))


# ----------------------------------------------------------------------------- textures


def test_textures_png_encoding_and_exr_roundtrip(tmp_path):
    t = 4
    maps = {
        "albedo": np.full((t, t, 3), 0.5, np.float32),
        "roughness": np.full((t, t, 1), 0.5, np.float32),
        "metallic": np.full((t, t), 1.5, np.float32),  # out of range, 2D
    }
    maps["albedo"][0, 0] = [2.0, -1.0, 0.0]
    paths = write_textures(tmp_path, maps)
    assert sorted(paths) == sorted(f"{k}.{e}" for k in maps for e in ("png", "exr"))
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind
    alb = np.asarray(Image.open(tmp_path / "albedo.png"))
    assert alb.dtype == np.uint8 and alb.shape == (t, t, 3)
    assert alb[1, 1].tolist() == [188, 188, 188]  # sRGB(0.5) = 0.735, not 128
    assert alb[0, 0].tolist() == [255, 0, 0]  # clipped
    r = np.asarray(Image.open(tmp_path / "roughness.png"))
    assert r.shape == (t, t) and (r == 128).all()  # linear, grayscale
    assert (np.asarray(Image.open(tmp_path / "metallic.png")) == 255).all()
    back = read_textures(tmp_path)
    np.testing.assert_array_equal(back["albedo"], maps["albedo"])  # EXR keeps values unclipped
    np.testing.assert_array_equal(back["metallic"], maps["metallic"][:, :, None])
    assert back["roughness"].shape == (t, t, 1) and back["roughness"].dtype == np.float32


def test_read_textures_falls_back_to_png(tmp_path):
    maps = block_maps(16, 4)
    write_textures(tmp_path, maps)
    (tmp_path / "albedo.exr").unlink()
    (tmp_path / "roughness.exr").unlink()
    back = read_textures(tmp_path)
    np.testing.assert_allclose(back["albedo"], maps["albedo"], atol=0.01)  # sRGB decoded
    np.testing.assert_allclose(back["roughness"], maps["roughness"], atol=0.5 / 255 + 1e-6)
    np.testing.assert_array_equal(back["metallic"], maps["metallic"])  # still from EXR
    with pytest.raises(MitextureError):
        read_textures(tmp_path / "nothing")


# ----------------------------------------------------------------------------- glTF


def _glb_json(path: Path) -> dict:
    data = path.read_bytes()
    magic, version, length = struct.unpack("<III", data[:12])
    assert magic == 0x46546C67 and version == 2 and length == len(data)
    jlen, jtype = struct.unpack("<II", data[12:20])
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    blen, btype = struct.unpack("<II", data[20 + jlen : 28 + jlen])
    assert btype == 0x004E4942 and blen % 4 == 0 and 28 + jlen + blen == len(data)
    return json.loads(data[20 : 20 + jlen])


def test_glb_trimesh_roundtrip_uv_and_channels(tmp_path):
    import trimesh

    mesh = load_spot()
    maps = block_maps()
    path = write_glb(tmp_path / "model.glb", mesh, maps)
    gltf = _glb_json(path)
    pbr = gltf["materials"][0]["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 1.0 and pbr["roughnessFactor"] == 1.0
    assert pbr["baseColorFactor"] == [1.0, 1.0, 1.0, 1.0]
    assert gltf["materials"][0]["doubleSided"] is True  # as the renderer that made the maps
    assert gltf["accessors"][0]["min"] == np.asarray(mesh.vertices.min(0), float).tolist()

    scene = trimesh.load(path)
    (g,) = scene.geometry.values()
    np.testing.assert_array_equal(g.vertices, mesh.vertices)  # input coordinates, same order
    np.testing.assert_array_equal(g.faces, mesh.faces)
    np.testing.assert_allclose(
        g.vertex_normals,
        mesh.normals / np.linalg.norm(mesh.normals, axis=1, keepdims=True),
        atol=1e-5,
    )
    # trimesh flips glTF's top-left v into its OBJ-style bottom-left convention on import.
    np.testing.assert_allclose(g.visual.uv[:, 0], mesh.uv[:, 0], atol=1e-7)
    np.testing.assert_allclose(g.visual.uv[:, 1], 1 - mesh.uv[:, 1], atol=1e-6)

    mat = g.visual.material
    base = np.asarray(mat.baseColorTexture.convert("RGB"))
    mr = np.asarray(mat.metallicRoughnessTexture.convert("RGB"))
    t = maps["albedo"].shape[0]
    # End to end: the texel trimesh samples at each vertex uv (its own OBJ-style rule) is the
    # albedo texel under that vertex's MeshData uv -- only for vertices well inside a block.
    sampled = trimesh.visual.uv_to_color(g.visual.uv, mat.baseColorTexture)[:, :3]
    i = np.floor(mesh.uv[:, 1] * t).astype(int)
    j = np.floor(mesh.uv[:, 0] * t).astype(int)
    inner = lambda x: (x * t % 8 > 1.5) & (x * t % 8 < 6.5)  # noqa: E731
    ok = inner(mesh.uv[:, 0]) & inner(mesh.uv[:, 1]) & (mesh.uv >= 0).all(1) & (mesh.uv < 1).all(1)
    assert ok.sum() > 500
    np.testing.assert_array_equal(sampled[ok], srgb8(maps["albedo"][i[ok], j[ok]]))
    # Channel rule: baseColor sRGB; metallicRoughness linear with roughness in G, metallic in B.
    np.testing.assert_array_equal(base, srgb8(maps["albedo"]))
    assert (mr[:, :, 0] == 255).all()
    np.testing.assert_array_equal(mr[:, :, 1], np.round(maps["roughness"][:, :, 0] * 255))
    np.testing.assert_array_equal(mr[:, :, 2], np.round(maps["metallic"][:, :, 0] * 255))


def test_glb_albedo_only_is_dielectric(tmp_path):
    import trimesh

    path = write_glb(tmp_path / "a.glb", quad(), {"albedo": quadrant_albedo()})
    pbr = _glb_json(path)["materials"][0]["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 0.0 and "metallicRoughnessTexture" not in pbr
    assert len(trimesh.load(path).geometry) == 1
    with pytest.raises(MitextureError):
        write_glb(tmp_path / "b.glb", quad(), {"roughness": np.ones((4, 4, 1), np.float32)})


# ----------------------------------------------------------------------------- OBJ


def _obj_lists(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The v/vt/vn lists of an OBJ and its faces as (F, 3 corners, 3 indices) zero-based."""
    lists: dict[str, list] = {"v": [], "vt": [], "vn": []}
    faces = []
    for line in path.read_text().splitlines():
        tag, *rest = line.split() or [""]
        if tag in lists:
            lists[tag].append([float(x) for x in rest])
        elif tag == "f":
            faces.append([[int(i) - 1 for i in corner.split("/")] for corner in rest])
    return {k: np.array(v) for k, v in lists.items()}, np.array(faces)


def test_obj_roundtrip(tmp_path):
    mesh = load_spot()
    maps = block_maps(32, 4)
    write_obj(tmp_path, mesh, maps)
    mtl = (tmp_path / "model.mtl").read_text()
    for line in (
        "Kd 1 1 1",
        "map_Kd textures/albedo.png",
        "map_Pr textures/roughness.png",
        "map_Pm textures/metallic.png",
    ):
        assert line in mtl.splitlines()
    for name in ("albedo", "roughness", "metallic"):
        assert (tmp_path / "textures" / f"{name}.png").exists()
    lists, faces = _obj_lists(tmp_path / "model.obj")
    # every face corner: its position, uv (OBJ: bottom-left) and normal, as MeshData has them
    corners = mesh.faces.reshape(-1)
    f = faces.reshape(-1, 3)
    np.testing.assert_array_equal(lists["v"][f[:, 0]].astype(np.float32), mesh.vertices[corners])
    np.testing.assert_allclose(lists["vt"][f[:, 1], 0], mesh.uv[corners, 0], atol=1e-7)
    np.testing.assert_allclose(1 - lists["vt"][f[:, 1], 1], mesh.uv[corners, 1], atol=1e-6)
    np.testing.assert_allclose(lists["vn"][f[:, 2]], mesh.normals[corners], atol=1e-6)
    # trimesh (which splits the corners back into vertices) reads the same mesh and albedo
    import trimesh

    m = trimesh.load(tmp_path / "model.obj", process=False)
    assert len(m.faces) == len(mesh.faces)
    np.testing.assert_allclose(m.vertices[m.faces], mesh.vertices[mesh.faces], atol=1e-6)
    img = np.asarray(m.visual.material.image.convert("RGB"))
    np.testing.assert_array_equal(img, srgb8(maps["albedo"]))


def test_obj_keeps_a_closed_mesh_closed(tmp_path):
    """Positions are written once, uvs separately: Spot (split at its uv seams in MeshData)
    comes out as one closed part, as Blender's importer sees it (edges by position index)."""
    mesh = load_spot()
    write_obj(tmp_path, mesh, block_maps(16, 4))
    lists, faces = _obj_lists(tmp_path / "model.obj")
    assert len(lists["v"]) == len(np.unique(mesh.vertices, axis=0)) == 2930
    assert len(lists["vt"]) == len(mesh.vertices) > len(lists["v"])
    tri = faces[:, :, 0]
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)  # no open edge, none shared by three faces
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = len(lists["v"])
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    assert connected_components(graph, directed=False)[0] == 1


def test_mtl_matches_the_principled_bsdf_and_warns_about_blender(tmp_path):
    from mitexture.export.obj import phong_exponent

    write_obj(tmp_path, quad(), block_maps(8, 2))
    mtl = (tmp_path / "model.mtl").read_text()
    lines = mtl.splitlines()
    # Blender turns the mean of Ks into Specular IOR Level: 0.5 is Mitsuba's default specular
    assert "Ks 0.5 0.5 0.5" in lines and "Pr 1" in lines and "Pm 1" in lines
    comments = " ".join(line for line in lines if line.startswith("#"))
    assert "Non-Color" in comments and "model.glb" in comments and "three.js" in comments
    assert all(line.startswith("#") for line in lines[: lines.index("newmtl mitexture")])
    rough = read_textures(tmp_path / "textures")["roughness"].mean()
    ns = float(next(line for line in lines if line.startswith("Ns ")).split()[1])
    assert ns == pytest.approx(phong_exponent(rough), rel=1e-3)
    assert phong_exponent(0.0) == 1000 and phong_exponent(1.0) == 0


# ----------------------------------------------------------------------------- Mitsuba


def test_ply_header_and_payload(tmp_path):
    mesh = quad()
    path = write_ply(tmp_path / "m.ply", mesh)
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    assert b"property float u\nproperty float v\n" in head
    vert = np.frombuffer(body[: 4 * 8 * 4], "<f4").reshape(4, 8)
    np.testing.assert_array_equal(vert[:, 6:], mesh.uv)  # MeshData uv unchanged (no flip)
    assert len(body) == 4 * 8 * 4 + 2 * (1 + 12)


@pytest.fixture(scope="module")
def mi():
    mitsuba = pytest.importorskip("mitsuba")
    if "llvm_ad_rgb" not in mitsuba.variants():
        pytest.skip("mitsuba llvm_ad_rgb variant unavailable (prb needs a JIT variant)")
    mitsuba.set_variant("llvm_ad_rgb")
    return mitsuba


def _render(mi, scene_path: Path) -> np.ndarray:
    scene = mi.load_file(str(scene_path))
    sensor = mi.load_dict(
        {
            "type": "perspective",
            "fov": 30.0,
            "to_world": mi.ScalarTransform4f(look_at([0.5, 0.5, 3.0], [0.5, 0.5, 0.0])),
            "film": {"type": "hdrfilm", "width": 16, "height": 16, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": 8},
        }
    )
    return np.array(mi.render(scene, sensor=sensor, spp=8))


def _assert_quadrants(img: np.ndarray) -> None:
    """Image top-left shows texture top-left etc. (catches flipped u or v). Compares the hue
    (pixel / its max channel): specular highlights add a little white on top of the albedo."""
    for (r, c), col in QUADRANTS.items():
        px = img[4 + 7 * r, 4 + 7 * c]
        assert px.max() > 0.3, f"quadrant {(r, c)} is dark: {px}"
        np.testing.assert_allclose(px / px.max(), col, atol=0.15, err_msg=f"quadrant {(r, c)}")


def test_scene_xml_loads_and_renders_with_right_uv_and_linear_textures(tmp_path, mi):
    maps = {
        "albedo": quadrant_albedo(),
        "roughness": np.ones((8, 8, 1), np.float32),
        "metallic": np.zeros((8, 8, 1), np.float32),
    }
    maps["albedo"][0, 0] = [0.2, 0.2, 0.2]  # a mid value: sRGB-decoding it would change it
    env = save_exr(tmp_path / "env.exr", np.ones((8, 16, 3), np.float32))
    out = tmp_path / "result"
    export_all(out, quad(), maps, envmap_path=env, formats=("mitsuba",))
    scene = mi.load_file(str(out / "scene.xml"))
    params = mi.traverse(scene)
    # Linear EXR reaches the BSDF untouched (no gamma), one channel for roughness.
    np.testing.assert_allclose(
        np.array(params["mesh.bsdf.brdf_0.base_color.data"]), maps["albedo"], atol=1e-6
    )
    assert np.array(params["mesh.bsdf.brdf_0.roughness.data"]).shape == (8, 8, 1)
    assert np.array(params["envmap.data"]).shape[:2] == (8, 18)  # loaded (+2 wrap columns)
    _assert_quadrants(_render(mi, out / "scene.xml"))
    # The scene's own sensor renders too (front view framing the mesh).
    img = np.array(mi.render(scene, spp=1))
    assert img.shape == (512, 512, 4) and np.isfinite(img).all()
    assert img[256, 256, 3] == 1.0 and img[2, 2, 3] == 0.0  # mesh framed, background around


def test_scene_xml_with_obj_mesh_has_same_orientation(tmp_path, mi):
    """The OBJ we write (bottom-left vt) read by Mitsuba's OBJ loader gives the same image."""
    write_obj(tmp_path, quad(), {"albedo": quadrant_albedo()})
    save_exr(tmp_path / "textures" / "albedo.exr", quadrant_albedo())
    write_scene_xml(tmp_path / "scene.xml", "model.obj", {"albedo": "textures/albedo.exr"})
    _assert_quadrants(_render(mi, tmp_path / "scene.xml"))


# ----------------------------------------------------------------------------- export_all


def test_export_all_layout_and_dilation(tmp_path):
    import trimesh

    mesh = quad()
    mesh.uv = mesh.uv * 0.5  # the chart covers only the top-left quarter of the map
    cov = np.zeros((16, 16), bool)
    cov[:8, :8] = True
    maps = {
        k: np.where(cov[:, :, None], v, np.nan).astype(np.float32)
        for k, v in block_maps(16, 4).items()
    }
    paths = export_all(tmp_path, mesh, maps, dilate_coverage=cov)
    names = {p.relative_to(tmp_path).as_posix() for p in paths}
    expected = {
        f"textures/{k}.{e}" for k in ("albedo", "roughness", "metallic") for e in ("png", "exr")
    }
    expected |= {"model.glb", "model.obj", "model.mtl", "mesh.ply", "scene.xml"}
    assert names == expected and all(p.exists() for p in paths)
    back = read_textures(tmp_path / "textures")
    for k, v in maps.items():
        assert np.isfinite(back[k]).all()  # no unwritten texel survives
        np.testing.assert_array_equal(back[k][cov], v[cov])
        np.testing.assert_array_equal(back[k][12, 3], v[7, 3])  # nearest chart texel
    assert len(trimesh.load(tmp_path / "model.glb").geometry) == 1
    xml = (tmp_path / "scene.xml").read_text()
    assert 'type="constant"' in xml and 'value="mesh.ply"' in xml
    assert load_exr(tmp_path / "textures" / "roughness.exr").shape == (16, 16, 1)


def test_export_all_rejects_bad_input(tmp_path):
    maps = {"albedo": quadrant_albedo()}
    with pytest.raises(MitextureError):
        export_all(tmp_path, quad(), maps, formats=("fbx",))
    with pytest.raises(MitextureError):
        export_all(tmp_path, quad(), maps, dilate_coverage=np.ones((4, 4), bool))
    with pytest.raises(MitextureError):
        export_all(tmp_path, quad(), {"albedo": np.zeros((4, 4, 2), np.float32)})


def test_spot_export_renders_like_the_original_asset(tmp_path, mi):
    """Spot's own texture through our PLY + EXR path vs Mitsuba reading spot.obj + its PNG."""
    mesh = load_spot()
    png = SPOT.with_name("spot_texture.png")
    srgb = np.asarray(Image.open(png).convert("RGB"), np.float32) / 255
    albedo = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    export_all(tmp_path, mesh, {"albedo": albedo.astype(np.float32)}, formats=("mitsuba",))
    ours = mi.load_file(str(tmp_path / "scene.xml"))
    ref = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "prb", "max_depth": 3, "hide_emitters": True},
            "light": {"type": "constant"},
            "mesh": {
                "type": "obj",
                "filename": str(SPOT),
                "bsdf": {
                    "type": "principled",
                    "base_color": {"type": "bitmap", "filename": str(png)},
                },
            },
        }
    )
    sensor = mi.load_dict(
        {
            "type": "perspective",
            "fov": 40.0,
            "to_world": mi.ScalarTransform4f(look_at([1.2, 0.5, 2.0], [0.0, 0.0, 0.0])),
            "film": {"type": "hdrfilm", "width": 48, "height": 48, "pixel_format": "rgb"},
        }
    )
    a = np.array(mi.render(ours, sensor=sensor, spp=32, seed=0))
    b = np.array(mi.render(ref, sensor=sensor, spp=32, seed=0))
    assert np.abs(a - b).mean() < 0.02, np.abs(a - b).mean()
    # Sanity: a v-flipped texture gives a clearly different image.
    export_all(tmp_path / "flip", mesh, {"albedo": albedo[::-1].copy()}, formats=("mitsuba",))
    c = np.array(
        mi.render(mi.load_file(str(tmp_path / "flip" / "scene.xml")), sensor=sensor, spp=32, seed=0)
    )
    assert np.abs(c - b).mean() > 5 * np.abs(a - b).mean()


def test_scene_xml_renders_as_the_runs_renderer(tmp_path, mi):
    """scene.xml reproduces the run: its envmap is turned about +Y as the Renderer turns it
    (envmap.rotation_deg) and its integrator stops at the run's render.max_depth. A bowl (a
    sphere with the cap facing the camera cut off) lit by one bright spot makes both show:
    the spot's azimuth moves the highlights, the bowl's inside reflects light onto itself."""
    import dataclasses

    from conftest import constant_maps, uv_sphere

    from mitexture.export.mitsuba_xml import default_camera
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import Camera

    sphere = uv_sphere()
    keep = sphere.vertices[sphere.faces].mean(1)[:, 2] < 0.5
    bowl = dataclasses.replace(sphere, faces=sphere.faces[keep])
    env = np.full((32, 64, 3), 0.05, np.float32)
    env[6:12, 40:46] = [60.0, 50.0, 40.0]  # a bright spot: rotation matters
    env_path = save_exr(tmp_path / "env.exr", env)
    maps = constant_maps(16, albedo=0.8, roughness=0.5)
    camera = Camera(default_camera(bowl), 40.0, 48, 48)  # the exported scene's own view
    renderer = Renderer(bowl, env, texture_res=16, envmap_rotation_deg=70.0, max_depth=2)
    run = renderer.render(maps, camera, spp=256, seed=0).numpy()
    inside = run[..., 3] > 0.999  # the object, not its fringe
    assert inside.mean() > 0.3
    sensor = mi.load_dict(
        {
            "type": "perspective",
            "fov": camera.fov_x_deg,
            "fov_axis": "x",
            "to_world": mi.ScalarTransform4f(camera.to_world),
            "film": {
                "type": "hdrfilm",
                "width": camera.width,
                "height": camera.height,
                "pixel_format": "rgba",
                "rfilter": {"type": "box"},  # the Renderer's filter
            },
        }
    )

    def difference(**export_args) -> float:
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        export_all(out, bowl, maps, envmap_path=env_path, formats=("mitsuba",), **export_args)
        img = np.array(mi.render(mi.load_file(str(out / "scene.xml")), sensor=sensor, spp=256))
        # the envmap lights the object but is hidden behind it, as in the run's renders
        assert np.abs(img[..., :3][run[..., 3] == 0]).max() == 0
        rgb, ref = img[..., :3][inside], run[..., :3][inside]
        return float(np.abs(rgb - ref).mean() / ref.mean())

    same = difference(envmap_rotation_deg=70.0, max_depth=2)
    assert same < 0.12, same  # Monte Carlo noise at 256 spp: ~0.055
    # what scene.xml held before: no rotation and max_depth 3; and each half of the fix alone
    for broken in ({"max_depth": 3}, {"envmap_rotation_deg": 70.0, "max_depth": 3}, {}):
        d = difference(**broken)
        assert d > 0.3 and d > 4 * same, (broken, d, same)
