"""The bundled sample, ``scenes/``: every file credited, small, and usable as the project uses
it (photos, meshes, envmaps, the set-ups' Mitsuba scenes, a calibrated view set for fit)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

from mitexture import scenes
from mitexture.errors import MitextureError

REPO = Path(__file__).resolve().parents[1]
FILES = sorted(p for p in scenes.ROOT.rglob("*") if p.is_file())


def _make_scenes():
    spec = importlib.util.spec_from_file_location(
        "make_scenes", REPO / "scripts" / "make_scenes.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_file_is_credited_in_the_readme():
    readme = (scenes.ROOT / "README.md").read_text()
    named = set(re.findall(r"`([^`\s]+)`", readme))
    for p in FILES:
        rel = p.relative_to(scenes.ROOT).as_posix()
        assert rel in named or p.name == "README.md", f"scenes/{rel} is not in scenes/README.md"
    # and each section says whose it is and under which licence
    for text in ("CC-BY-4.0", "Nataniel Ruiz", "CC0", "BSD-3-Clause", "Keenan Crane", "Poly Haven"):
        assert text in readme
    # every mesh and envmap row ends in an explicit licence (photos and set-ups: their section)
    licences = ("CC0 1.0", "BSD-3-Clause", "MIT")
    tables = ("| `meshes/", "| `envmaps/")
    rows = [ln for ln in readme.splitlines() if ln.startswith(tables)]
    in_tables = [p for p in FILES if p.relative_to(scenes.ROOT).parts[0] in ("meshes", "envmaps")]
    assert len(rows) == len(in_tables)
    for row in rows:
        assert any(lic in row.rstrip(" |").rsplit("|", 1)[-1] for lic in licences), row


def test_size_and_contents():
    total = sum(p.stat().st_size for p in FILES)
    assert total <= 10_000_000, f"scenes/ holds {total / 1e6:.1f} MB (bar: 10 MB)"
    assert set(scenes.PHOTO_SETS) == {p.name for p in (scenes.ROOT / "photos").iterdir()}
    for name in (*scenes.MESHES, *scenes.ENVMAPS):
        assert (scenes.mesh(name) if name in scenes.MESHES else scenes.envmap(name)).is_file()


@pytest.mark.parametrize("name", scenes.PHOTO_SETS)
def test_photo_sets_are_real_downscaled_photos(name):
    from PIL import Image

    files = sorted(scenes.photos(name).iterdir())
    assert len(files) == 5
    for f in files:
        with Image.open(f) as im:
            assert im.format == "JPEG" and im.mode == "RGB"
            assert 512 <= max(im.size) <= 768, (f, im.size)


def test_meshes_are_what_the_readme_says():
    from mitexture.assets.mesh import load_mesh

    spot = load_mesh(scenes.mesh("spot"))
    assert len(spot.faces) == 5856 and spot.notes == []  # its own UVs and normals
    pitcher = load_mesh(scenes.mesh("pitcher"))
    assert len(pitcher.faces) == 6080
    assert any("no vertex normals" in n for n in pitcher.notes)
    assert any("xatlas" in n and "no uvs" in n for n in pitcher.notes)
    bowl = load_mesh(scenes.mesh("evo_bowl"))
    assert len(bowl.faces) == 7910 and np.ptp(bowl.vertices[:, 0]) == pytest.approx(0.147, 0.01)


def test_pitcher_is_what_make_scenes_writes_and_is_open_in_three_parts():
    """The committed pitcher is the script's output (no source file behind it), and it keeps
    the shape it is there for: no UVs or normals, three separate parts, open edges, each part
    wound consistently (smooth normals) and the body's outwards."""
    import trimesh

    text = scenes.mesh("pitcher").read_text()
    assert text == _make_scenes().pitcher_obj(), "run scripts/make_scenes.py"
    assert "\nvt " not in text and "\nvn " not in text  # no UVs, no normals
    m = trimesh.load(scenes.mesh("pitcher"), process=False, force="mesh")
    parts = trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(m.faces)))
    assert sorted(len(p) for p in parts) == [640, 768, 4672]  # spout, handle, body
    _, uses = np.unique(np.sort(m.edges, axis=1), axis=0, return_counts=True)
    # open: the mouth's rim (64 edges), the handle's and the spout's ends (2 x 12, 2 x 16)
    assert (uses == 1).sum() == 64 + 24 + 32 and uses.max() == 2
    assert np.all(m.area_faces > 1e-4)  # nothing the loader would drop as degenerate
    for p in parts:
        assert m.submesh([p], append=True).is_winding_consistent
    body = max(parts, key=len)
    n, c = m.face_normals[body], m.triangles_center[body]
    side = np.abs(n[:, 1]) < 0.9
    assert np.all(np.einsum("ij,ij->i", n[side][:, [0, 2]], c[side][:, [0, 2]]) > 0)
    assert np.all(n[~side][:, 1] < 0)  # the base faces down


def test_names_are_checked():
    with pytest.raises(MitextureError, match="no bundled photo set 'cat'"):
        scenes.photos("cat")
    with pytest.raises(MitextureError, match="no bundled mesh"):
        scenes.mesh("teddy")
    with pytest.raises(MitextureError, match="no standard set-up"):
        scenes.setup("nope")
    with pytest.raises(MitextureError, match="bundled sample file missing"):
        scenes.path("photos/missing.jpg")


def test_envmaps_are_rewritten_byte_for_byte(tmp_path):
    """The committed .hdr files are what scripts/make_scenes.py writes for their own pixels:
    decoding and re-encoding one gives the same bytes (and the decoder reads the encoder's
    RLE exactly)."""
    from mitexture.assets.envmap import load_envmap

    make = _make_scenes()
    for name in scenes.ENVMAPS:
        src = scenes.envmap(name)
        env = load_envmap(src)
        make.save_hdr(tmp_path / "again.hdr", env)
        assert (tmp_path / "again.hdr").read_bytes() == src.read_bytes(), name
        assert np.array_equal(load_envmap(tmp_path / "again.hdr"), env)


@pytest.mark.parametrize("name", list(scenes.SETUPS))
def test_setup_xml_is_current_and_renders_as_the_project_does(name, tmp_path):
    """``mi.load_file("scenes/<setup>.xml")`` renders what the project's renderer renders of
    the set-up (same camera, material, light, hidden background), to Monte Carlo noise."""
    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.render import init
    from mitexture.render.bridge import Renderer

    s = scenes.setup(name)
    committed = scenes.ROOT / f"{name}.xml"
    written = scenes.write_setup_xml(s, tmp_path)
    assert written.read_text() == committed.read_text(), "run scripts/make_scenes.py"

    mi = init("llvm_ad_rgb")
    spp = 16
    xml = np.array(mi.render(mi.load_file(str(committed)), spp=spp, seed=0))
    maps = scenes.setup_maps(s)
    env = load_envmap(scenes.envmap(s.envmap))
    r = Renderer(
        load_mesh(scenes.mesh(s.mesh)),
        env,
        texture_res=maps["albedo"].shape[:2],
        envmap_scale=s.envmap_scale,
    )
    ours = r.render_image(maps, scenes.setup_camera(s), spp=spp, seed=1)
    assert xml.shape == ours.shape == (scenes.XML_RES, scenes.XML_RES, 4)
    assert np.abs(xml[..., 3] - ours[..., 3]).mean() < 0.005  # the same silhouette
    assert np.all(xml[..., :3][xml[..., 3] == 0] == 0)  # the envmap is not seen behind it

    def blocks(img):  # 16 px blocks of premultiplied colour: noise averages out
        return img[..., :3].reshape(16, 16, 16, 16, 3).mean((1, 3))

    a, b = blocks(xml), blocks(ours)
    lit = b.mean(-1) > 0.05 * b.mean(-1).max()
    err = np.abs(a - b)[lit].mean() / b[lit].mean()
    again = blocks(r.render_image(maps, scenes.setup_camera(s), spp=spp, seed=2))
    noise = np.abs(again - b)[lit].mean() / b[lit].mean()
    print(f"{name}: xml vs renderer {err:.4f}, renderer vs itself {noise:.4f}")
    # measured: 0.014 / 0.013 (spot_sky), 0.027 / 0.028 (spot_studio), 0.044 / 0.033 (pitcher)
    assert err < 2 * noise + 0.01 and err < 0.1


def test_fit_views_are_calibrated_views_of_the_setup(tmp_path):
    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.mesh import load_mesh
    from mitexture.assets.views import load_views
    from mitexture.render.bridge import Renderer
    from mitexture.render.camera import Camera

    folder = scenes.write_fit_views(tmp_path / "views", n_views=3, res=32, spp=8)
    views = load_views(folder)
    assert views.images.shape == (3, 32, 32, 4)
    fg = views.images[..., 3] > 0.5
    assert np.all(fg.mean((1, 2)) > 0.1) and views.images[..., 3][:, 0].max() < 0.05
    # the first view re-rendered from its transforms.json pose shows the same object
    s = scenes.setup("spot_sky")
    maps = scenes.setup_maps(s, 256)
    r = Renderer(
        load_mesh(scenes.mesh("spot")), load_envmap(scenes.envmap(s.envmap)), texture_res=256
    )
    cam = Camera(views.to_world[0], views.fov_x_deg, 32, 32)
    again = r.render_image(maps, cam, spp=8, seed=5)
    assert np.abs((again[..., 3] > 0.5) ^ fg[0]).mean() < 0.03
