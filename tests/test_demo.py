"""The procedural sample (vase, its PBR maps, the HDR sky; test data) and ``mitexture demo``
(the bundled real photos onto a bundled mesh) at a small size."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mitexture.assets import sky as S
from mitexture.testing import procedural


@pytest.fixture(scope="module")
def vase():
    return procedural.procedural_mesh()


@pytest.fixture(scope="module")
def small_sample(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo_sample")
    return procedural.write_sample(folder, n_views=3, res=32, texture_res=64, spp=16, sky_width=64)


def test_mesh_is_a_closed_unit_sized_y_up_vase(vase):
    md = procedural.to_meshdata(vase)
    assert 2000 <= len(md.faces) <= 10000
    lo, hi = md.bbox
    size = hi - lo
    assert np.argmax(size) == 1 and 0.9 < size[1] < 1.1  # Y-up, about unit height
    assert np.allclose(md.center[[0, 2]], 0, atol=1e-4)
    assert md.vertices.dtype == np.float32 and md.faces.dtype == np.int32
    # every vertex is used and no triangle is degenerate (load_mesh would drop those)
    assert np.array_equal(np.unique(md.faces), np.arange(len(md.vertices)))
    tri = md.vertices[md.faces].astype(np.float64)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.linalg.norm(cross, axis=1).min() > 1e-8
    # welded at the seam and poles it is a closed, consistently wound, positive-volume solid
    welded = vase.copy()
    welded.merge_vertices(merge_tex=True, merge_norm=True)
    assert welded.is_watertight and welded.is_winding_consistent
    assert welded.volume > 0.1  # > 0: faces wind outwards


def test_normals_are_unit_smooth_and_outward(vase):
    md = procedural.to_meshdata(vase)
    assert np.allclose(np.linalg.norm(md.normals, axis=1), 1, atol=1e-5)
    tri = md.vertices[md.faces].astype(np.float64)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    vert_n = md.normals[md.faces].mean(1)
    assert np.all(np.sum(face_n * vert_n, axis=1) > 0.5)  # smooth normals agree with winding
    # on the body's widest ring the normals point away from the axis
    ring = np.abs(md.vertices[:, 1] + 0.05) < 0.03
    radial = md.vertices[ring] * np.array([1, 0, 1])
    assert np.all(np.sum(radial * md.normals[ring], axis=1) > 0)


def test_uvs_cover_every_vertex_and_flip_v_for_meshdata(vase):
    md = procedural.to_meshdata(vase)
    uv_obj = np.asarray(vase.visual.uv)
    assert uv_obj.shape == (len(vase.vertices), 2) and np.all(np.isfinite(uv_obj))
    assert uv_obj.min() >= 0 and uv_obj.max() <= 1
    assert np.allclose(md.uv[:, 0], uv_obj[:, 0]) and np.allclose(md.uv[:, 1], 1 - uv_obj[:, 1])
    # Mitsuba rule: v = 0 (row 0 of the maps) is the top of the vase
    on_axis = np.linalg.norm(md.vertices[:, [0, 2]], axis=1) < 1e-6  # the two poles
    assert np.all(md.uv[on_axis & (md.vertices[:, 1] > 0), 1] < 0.01)
    assert np.all(md.uv[on_axis & (md.vertices[:, 1] < 0), 1] > 0.99)
    # the seam is split: u = 0 and u = 1 copies sit at the same points
    seam0 = md.vertices[np.isclose(md.uv[:, 0], 0)]
    seam1 = md.vertices[np.isclose(md.uv[:, 0], 1)]
    assert len(seam0) == len(seam1) > 10
    assert np.allclose(np.sort(seam0[:, 1]), np.sort(seam1[:, 1]), atol=1e-6)
    # u = 0.5 faces +Z; u grows towards +X (texture not mirrored when seen from outside)
    front = md.vertices[np.isclose(md.uv[:, 0], 0.5) & (md.vertices[:, 1] > -0.4)]
    assert np.all(front[:, 2] > 0)
    quarter = md.vertices[np.isclose(md.uv[:, 0], 0.75) & (md.vertices[:, 1] > -0.4)]
    assert np.all(quarter[:, 0] > 0)


def test_maps_are_a_recognisable_pbr_pattern():
    maps = procedural.procedural_maps(128)
    assert maps["albedo"].shape == (128, 128, 3)
    assert maps["roughness"].shape == maps["metallic"].shape == (128, 128, 1)
    for name, m in maps.items():
        assert m.dtype == np.float32 and m.min() >= 0 and m.max() <= 1, name
    albedo = maps["albedo"]
    saturation = (albedo.max(-1) - albedo.min(-1)) / np.maximum(albedo.max(-1), 1e-6)
    assert saturation.mean() > 0.5
    assert len(np.unique(np.round(albedo.reshape(-1, 3), 2), axis=0)) > 5
    rough = maps["roughness"][..., 0]
    assert (rough < 0.25).mean() > 0.1 and (rough > 0.75).mean() > 0.1  # glossy and matte
    metal = maps["metallic"][..., 0]
    assert 0.02 < (metal > 0.99).mean() < 0.3 and (metal < 0.01).mean() > 0.6
    # periodic across the uv seam, with soft (anti-aliased) edges rather than a 0/1 mask
    for m in maps.values():
        assert np.abs(m[:, 0] - m[:, -1]).max() < 0.35
    assert ((metal > 0.01) & (metal < 0.99)).any()


def test_sky_orientation_sun_and_ground():
    sky = S.procedural_sky(128)
    assert sky.shape == (64, 128, 3) and sky.dtype == np.float32 and sky.min() >= 0
    lum = sky @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    row, col = np.unravel_index(np.argmax(lum), lum.shape)
    assert row < 32 and 50 < lum[row, col] < 250  # a bright sun in the upper half
    assert lum[-4:].mean() < lum[:4].mean()  # ground darker than the zenith
    assert sky[:4, :, 2].mean() > sky[:4, :, 0].mean()  # blue sky
    # Mitsuba's mapping: u = atan2(x, -z) / 2 pi, v = acos(y) / pi
    d = S.SUN_DIRECTION
    u = (np.arctan2(d[0], -d[2]) / (2 * np.pi)) % 1
    v = np.arccos(d[1]) / np.pi
    assert abs(col - u * 128) <= 2 and abs(row - v * 64) <= 2
    assert np.array_equal(sky, S.procedural_sky(128))  # deterministic


def test_sky_sun_seen_by_mitsuba_in_its_direction():
    from mitexture.render import init

    mi = init("llvm_ad_rgb")
    sky = S.procedural_sky(128)
    env = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(sky)})
    si = mi.SurfaceInteraction3f()
    values = []
    for d in (S.SUN_DIRECTION, -S.SUN_DIRECTION):
        si.wi = mi.Vector3f(*(-float(x) for x in d))  # a ray escaping along d has wi = -d
        values.append(float(np.asarray(env.eval(si))[1].item()))
    assert values[0] > 50 and values[1] < 1


def test_write_sample_files_and_views(small_sample):
    import trimesh

    from mitexture.assets.envmap import load_envmap
    from mitexture.assets.images import load_exr
    from mitexture.assets.mesh import load_mesh
    from mitexture.assets.views import load_views

    s = small_sample
    for key in ("mesh", "envmap", "views", "sheet"):
        assert s[key].exists(), key
    assert (s["views"] / "transforms.json").is_file()
    assert np.allclose(load_envmap(s["envmap"]), S.procedural_sky(64))
    for name, path in s["ground_truth"].items():
        assert np.allclose(load_exr(path)[..., : s["maps"][name].shape[-1]], s["maps"][name])
        assert path.with_suffix(".png").is_file()

    views = load_views(s["views"])
    assert views.images.shape == (3, 32, 32, 4)
    alpha = views.images[..., 3]
    assert np.all((alpha > 0.5).mean((1, 2)) > 0.1) and np.all((alpha > 0.5).mean((1, 2)) < 0.8)
    assert alpha[:, 0].max() < 0.05 and alpha[:, -1].max() < 0.05  # the vase is framed
    # the albedo pattern shows: the foreground is coloured, not grey
    fg = views.images[..., :3][alpha > 0.9]
    mean = fg.mean(0)
    assert (mean.max() - mean.min()) / mean.max() > 0.2
    assert fg.std(0).mean() > 0.03  # and varies (bands, dots), not one flat colour

    md = procedural.to_meshdata(procedural.procedural_mesh())
    tm = trimesh.load(str(s["mesh"]), process=False)
    assert len(tm.vertices) == len(md.vertices) and len(tm.faces) == len(md.faces)
    uv = np.asarray(tm.visual.uv)
    assert np.allclose(np.stack([uv[:, 0], 1 - uv[:, 1]], 1), md.uv, atol=1e-5)
    loaded = load_mesh(s["mesh"])  # the project's loader keeps the file's uvs (no atlas)
    assert not any("xatlas" in n for n in loaded.notes)
    assert np.allclose(loaded.uv, md.uv, atol=1e-5)


def test_views_sheet_grid(small_sample):
    from PIL import Image

    from mitexture.assets.views import load_views
    from mitexture.display import to_display, to_uint8

    sheet = np.asarray(Image.open(small_sample["sheet"]))
    assert sheet.shape == (2 * 34 + 2, 2 * 34 + 2, 3)  # 3 views -> 2 x 2 grid, 2 px padding
    assert np.all(sheet[:2] == 200) and np.all(sheet[:, 34:36] == 200)  # grey padding
    assert np.all(sheet[36:68, 36:68] == 200)  # the missing fourth view
    # the views in reading order, each over white by docs/conventions.md's display rule
    views = load_views(small_sample["views"]).images
    for view, (y, x) in zip(views, ((2, 2), (2, 36), (36, 2)), strict=True):
        want = to_uint8(to_display(view, premultiplied=False)).astype(int)
        assert np.abs(sheet[y : y + 32, x : x + 32].astype(int) - want).max() <= 1


@pytest.mark.e2e
def test_transfer_demo_sample_and_report(tmp_path, monkeypatch):
    """The demo's pieces at a small size: the sample, a transfer with the tiny backend, a
    relight, the offline report (every image it references exists)."""
    import re

    from mitexture.config import load_transfer_config
    from mitexture.pipeline.relight import relight
    from mitexture.pipeline.report import write_report
    from mitexture.pipeline.transfer import run_transfer

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    sample = procedural.write_transfer_sample(
        tmp_path / "inputs", n_photos=3, res=64, texture_res=64, spp=8, sky_width=32
    )
    assert len(list(sample["photos"].glob("*.png"))) == 3
    cfg = load_transfer_config(None, list(SMALL))
    res = tmp_path / "result"
    metrics = run_transfer(
        sample["photos"], sample["mesh"], sample["envmap"], res, cfg, progress=False
    )
    assert (res / "inputs" / "photos_masked.png").is_file()
    relit = relight(res, [sample["relight_envmap"]], res=32, spp=4, progress=False)
    report = write_report(tmp_path, res, sample["photos"], relit, metrics, None)
    page = report.read_text()
    srcs = re.findall(r'src="([^"]+)"', page)
    assert len(srcs) >= 3 + 4 + 1
    for s in srcs:
        assert (tmp_path / s).is_file(), s
    assert "<svg" in page and "Timings" in page
    assert page.count("<svg") == 3 and "mean render colour" in page
    # metrics read back from JSON carry null where a value was NaN (SDS has no eps_phi loss)
    back = json.loads((res / "metrics.json").read_text())
    for c in back["curve"][:1]:
        c["loss_phi"] = c["colour_err"] = None
    page = write_report(tmp_path, res, sample["photos"], relit, back, None).read_text()
    assert page.count("<polyline") == 3


SMALL = (
    "optim.steps=3",
    "render.res=48",
    "texture.res=32",
    "texture.levels=2",
    "tiny.size=16",
    "tiny.channels=[8, 16]",
    "tiny.steps=4",
    "tiny.photo_res=40",
    "render.views_res=48",
    "render.views_spp=4",
)


@pytest.mark.e2e
def test_demo_runs_the_bundled_photos_and_writes_the_report(tmp_path, monkeypatch):
    """``mitexture demo``'s run at a small size: the real photos land in OUT/inputs/photos,
    the report shows photos, masks, the 4 views, relit views, the turntable GIF, curves, the
    metric with both baselines and timings; a rerun replaces the demo's own files only."""
    import dataclasses
    import re

    from mitexture import scenes
    from mitexture.errors import MitextureError
    from mitexture.pipeline.demo import DEMO, run_demo

    monkeypatch.setenv("MITEXTURE_CACHE", str(tmp_path / "cache"))
    settings = dataclasses.replace(
        DEMO,
        overrides=SMALL,
        turntable=3,
        relight_res=32,
        relight_spp=4,
        eval_res=64,
        eval_spp=4,
    )
    out = tmp_path / "demo"
    done = run_demo(out, settings, progress=False)
    photos = sorted(p.name for p in (out / "inputs" / "photos").iterdir())
    assert photos == sorted(p.name for p in scenes.photos(DEMO.photos).iterdir())
    assert all(p.endswith(".jpg") for p in photos)  # the real photos, not renders
    assert (out / "result" / "metrics.json").is_file()
    relit = out / "result" / "relight"
    assert (relit / "turntable.gif").is_file()
    assert len(list((relit / "studio_small_03").glob("*.png"))) == 4
    page = done["report"].read_text()
    srcs = re.findall(r'src="([^"]+)"', page)
    for src in srcs:
        assert (out / src).is_file(), src
    assert sum(s.startswith("inputs/photos/") for s in srcs) == 5
    assert "photos by Nataniel Ruiz, CC BY 4.0" in page  # the attribution CC BY asks for
    assert any(s.endswith("photos_masked.png") for s in srcs)
    assert sum("/renders/" in s for s in srcs) == 4
    assert sum("/relight/studio_small_03/" in s for s in srcs) == 4
    assert any(s.endswith("turntable.gif") for s in srcs)
    assert page.count("<svg") == 3
    for row in ("result", "mean-colour texture (baseline)", "block copy of a photo (baseline)"):
        assert f">{row}</td>" in page, row
    # the metric under the run's envmap and relit under the second one, with its views
    assert "mud_road_puresky.hdr (the run&#x27;s envmap)" in page
    assert "studio_small_03.hdr (relit)" in page and page.count("<tr class='light'>") == 2
    for label in ("own", "relit"):
        assert sum(f"/evaluation_views/{label}/" in s for s in srcs) == 4, label
    assert done["evaluation"]["relit"]["envmap"].endswith("studio_small_03.hdr")
    assert "relight_s" in page and "evaluate_s" in page and "personalize_s" in page
    scores = done["scores"]
    assert scores["colour_ratio"] > 0 and scores["baseline_block_copy"]["patch_ratio"] > 0

    # again into the same folder: the demo's own output is replaced, a stranger's refused
    (out / "result" / "relight" / "stale.txt").write_text("x")
    run_demo(out, dataclasses.replace(settings, turntable=0), progress=False)
    assert not (out / "result" / "relight" / "stale.txt").exists()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(MitextureError, match="not a demo's output"):
        run_demo(out, settings, progress=False)
    assert (out / "notes.txt").read_text() == "mine"
