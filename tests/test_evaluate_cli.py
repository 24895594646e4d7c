"""``mitexture evaluate`` and ``evaluate_run``: appearance + CLIP + relighting on a tiny fitted
result, with a tiny random CLIP; offline (HF_HUB_OFFLINE=1, an empty HF cache)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from mitexture import scenes
from mitexture.cli import main
from mitexture.evaluate.suite import DEFAULT_CLIP, evaluate_run, flat_scores

RES, SPP = 64, 4
VIEWS = ["left_front", "right_front", "left_back", "right_back"]
DETAIL = ("luminance_detail_ratio", "chroma_detail_ratio")
SKY = scenes.ROOT / scenes.ENVMAPS["mud_road_puresky"]
"""The default relight envmap of a result not lit by that sky."""


# no hub, and an empty cache so the user's own HF cache cannot leak into a test
pytestmark = pytest.mark.usefixtures("hub_offline")


@pytest.fixture(scope="module")
def fitted(fit_sample, fitted_result, tmp_path_factory):
    """A tiny fitted result of the module's own, its views (RGBA PNGs: the photos), a dim
    and a bright copy of its envmap and a tiny random CLIP folder."""
    from mitexture.assets.envmap import load_envmap, save_envmap_exr
    from mitexture.testing.random_clip import save_random_clip

    root = tmp_path_factory.mktemp("evaluate_cli")
    out = root / "result"
    shutil.copytree(fitted_result, out)
    sample = fit_sample
    env = load_envmap(sample["envmap"])
    save_envmap_exr(root / "dim.exr", env * 0.25)
    save_envmap_exr(root / "bright.exr", env * 3.0)
    return {
        "result": out,
        "photos": sample["views"],
        "dim": root / "dim.exr",
        "bright": root / "bright.exr",
        "clip": save_random_clip(root / "clip"),
    }


def _fake_cache_repo(hub: Path, repo_id: str, source: Path) -> None:
    """``source`` as ``snapshot_download`` leaves a repo in the cache: content-addressed blobs,
    a snapshot of relative symlinks to them, refs/main naming the commit."""
    commit = "fedcba9876543210fedcba9876543210fedcba98"
    repo = hub / ("models--" + repo_id.replace("/", "--"))
    for f in sorted(p for p in source.rglob("*") if p.is_file()):
        data = f.read_bytes()
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        blob.write_bytes(data)
        link = repo / "snapshots" / commit / f.relative_to(source)
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(blob, link.parent), link)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(commit)


def _copy_result(fitted, tmp_path):
    dst = tmp_path / "result"
    shutil.copytree(fitted["result"], dst)
    return dst


def _cli(fitted, result, *extra):
    argv = ["evaluate", str(result), "--images", str(fitted["photos"])]
    argv += ["--res", str(RES), "--spp", str(SPP), *map(str, extra)]
    return main(argv)


def test_evaluate_cli_end_to_end(fitted, tmp_path, capsys):
    result = _copy_result(fitted, tmp_path)
    rc = _cli(fitted, result, "--envmap", fitted["dim"], "--envmap", fitted["bright"], "--clip",
              fitted["clip"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    # the run's own envmap, the default relight envmap (the bundled sky), the extra ones
    for row in ("envmap.exr (own)", f"{SKY.name} (relit)", "dim.exr", "bright.exr"):
        assert row in printed
    assert "detail" in printed.splitlines()[1]  # the table's head
    ev = json.loads((result / "evaluation.json").read_text())  # the default --out
    assert set(ev) == {"appearance", "clip", "relit", "notes", "relight"}
    assert ev["notes"] == []
    app = ev["appearance"]
    assert app["envmap"].endswith("envmap.exr") and app["n_photos"] == 3 and app["res"] == RES
    for key in ("colour_swd", "patch_swd", "colour_ratio", "patch_ratio", "exposure"):
        assert np.isfinite(app[key]) and app[key] > 0, key
    assert app["exposure_matched"] and app["baseline_mean_colour"]["exposure"] > 0
    # the detail ratios are the renders' mean |Laplacian| over the photos', as printed
    for k in ("luminance", "chroma"):
        ratio = app["detail"][k] / app["photo_detail"][k]
        assert app[f"{k}_detail_ratio"] == pytest.approx(ratio) and ratio > 0
    det = f"{app['luminance_detail_ratio']:.2f} / {app['chroma_detail_ratio']:.2f}"
    assert det in next(line for line in printed.splitlines() if "(own)" in line)
    assert set(ev["clip"]["per_view"]) == set(VIEWS)
    assert -1.0 <= ev["clip"]["similarity"] <= 1.0
    assert ev["clip"]["similarity"] == pytest.approx(np.mean(list(ev["clip"]["per_view"].values())))

    relit = ev["relit"]
    assert relit["envmap"] == str(SKY) and relit["appearance"]["envmap"] == str(SKY)
    assert set(relit["clip"]["per_view"]) == set(VIEWS)
    # another light: other views, other numbers
    for key in ("colour_swd", "patch_swd", "colour_ratio", "patch_ratio", "exposure"):
        assert np.isfinite(relit["appearance"][key]), key
        assert abs(relit["appearance"][key] - app[key]) > 1e-4, key

    assert set(ev["relight"]) == {"dim", "bright"}
    for stem in ("dim", "bright"):
        r = ev["relight"][stem]
        assert r["envmap"] == str(fitted[stem]) and r["appearance"]["envmap"] == str(fitted[stem])
        assert np.isfinite(r["appearance"]["colour_ratio"]) and r["clip"]["model"]
        assert set(r["clip"]["per_view"]) == set(VIEWS)
    # the run's own light x0.25 and x3: every texture's renders are exposed to the photos,
    # so the light's brightness moves the exposure factor (12x between them), not the scores
    dim, bright = ev["relight"]["dim"]["appearance"], ev["relight"]["bright"]["appearance"]
    assert dim["exposure"] == pytest.approx(12 * bright["exposure"], rel=1e-4)
    assert dim["exposure"] == pytest.approx(4 * app["exposure"], rel=1e-4)
    keys = ("colour_swd", "patch_swd", "colour_ratio", "patch_ratio", *DETAIL)
    for key in keys:
        assert dim[key] == pytest.approx(app[key], rel=1e-3, abs=1e-6), key
        assert bright[key] == pytest.approx(app[key], rel=1e-3, abs=1e-6), key
    assert ev["relight"]["dim"]["clip"]["similarity"] == pytest.approx(
        ev["clip"]["similarity"], abs=1e-4
    )

    flat = flat_scores(ev)
    assert set(flat) == {
        "colour_ratio", "patch_ratio", "luminance_detail_ratio", "chroma_detail_ratio",
        "colour_swd", "patch_swd", "block_colour_ratio",
        "block_patch_ratio", "clip_similarity", "relit.colour_ratio", "relit.patch_ratio",
        "relit.luminance_detail_ratio", "relit.chroma_detail_ratio", "relit.clip_similarity",
        "dim.colour_ratio", "dim.patch_ratio",
        "dim.clip_similarity", "bright.colour_ratio", "bright.patch_ratio",
        "bright.clip_similarity",
    }  # fmt: skip
    assert flat["relit.patch_ratio"] == relit["appearance"]["patch_ratio"]
    assert flat["relit.clip_similarity"] == relit["clip"]["similarity"]
    assert flat["bright.colour_ratio"] == bright["colour_ratio"]
    assert flat["clip_similarity"] == ev["clip"]["similarity"]
    assert flat["block_patch_ratio"] == app["baseline_block_copy"]["patch_ratio"]
    assert all(isinstance(v, float) for v in flat.values())


def test_default_clip_without_weights_is_a_note(fitted, tmp_path, capsys):
    out = tmp_path / "scores" / "eval.json"
    assert _cli(fitted, fitted["result"], "--out", out) == 0
    printed = capsys.readouterr().out
    assert f"CLIP skipped: no weights for {DEFAULT_CLIP} on disk" in printed
    assert "--clip DIR" in printed and f"hf download {DEFAULT_CLIP}" in printed
    ev = json.loads(out.read_text())
    assert ev["clip"] is None and ev["relight"] == {}
    assert len(ev["notes"]) == 1 and "CLIP skipped" in ev["notes"][0]
    assert "clip_similarity" not in flat_scores(ev)


@pytest.mark.parametrize(
    "case,message",
    [
        ("clip_folder", "CLIP folder"),
        ("clip_hub", f"hf download {DEFAULT_CLIP}"),
        ("result", "result folder not found"),
        ("images", "photo folder not found"),
        ("envmap", "corrupt.exr"),
        ("envmap_missing", "envmap file not found"),
        ("envmap_same_name", "share the name"),
        ("relight_missing", "relight envmap: envmap file not found"),
        ("relight_corrupt", "relight envmap: "),
    ],
)
def test_bad_inputs_are_one_line_and_write_nothing(fitted, tmp_path, capsys, case, message):
    result = _copy_result(fitted, tmp_path)
    extra: list = []
    if case == "clip_folder":
        extra = ["--clip", tmp_path / "no-clip-here"]
    elif case == "clip_hub":
        extra = ["--clip", DEFAULT_CLIP]  # asked for by name: required, not in the cache
    elif case == "result":
        result = tmp_path / "no-result"
    elif case == "images":
        extra = ["--clip", "none"]
        fitted = {**fitted, "photos": tmp_path / "no-photos"}
    elif case == "envmap":
        bad = tmp_path / "corrupt.exr"
        bad.write_bytes(b"this is not an OpenEXR file")
        extra = ["--envmap", bad]
    elif case == "envmap_missing":
        extra = ["--envmap", tmp_path / "absent.hdr"]
    elif case == "envmap_same_name":
        other = tmp_path / "other" / "dim.exr"
        other.parent.mkdir()
        shutil.copy(fitted["dim"], other)
        extra = ["--envmap", fitted["dim"], "--envmap", other]
    elif case == "relight_missing":
        extra = ["--relight-envmap", tmp_path / "absent.exr"]
    elif case == "relight_corrupt":
        bad = tmp_path / "corrupt.hdr"
        bad.write_bytes(b"#?RADIANCE\nthis is not a picture")
        extra = ["--relight-envmap", bad]
    assert _cli(fitted, result, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mitexture: error:") and "\n" not in err and message in err, err
    assert not (result / "evaluation.json").exists()
    assert not (result / "evaluation_views").exists()


def test_relight_envmap_named_or_off(fitted, tmp_path, capsys):
    """--relight-envmap FILE is scored under "relit"; none skips it with a note."""
    result = _copy_result(fitted, tmp_path)
    assert _cli(fitted, result, "--relight-envmap", fitted["bright"], "--clip", "none") == 0
    assert "bright.exr (relit)" in capsys.readouterr().out
    ev = json.loads((result / "evaluation.json").read_text())
    assert ev["relit"]["envmap"] == str(fitted["bright"]) and ev["relight"] == {}
    # the scored views, exposed as the metric saw them, are written beside the JSON
    for label, a in (("own", ev["appearance"]), ("relit", ev["relit"]["appearance"])):
        want = [str(result / "evaluation_views" / label / f"{v}.png") for v in VIEWS]
        assert a["views"] == want and all(Path(p).is_file() for p in want)

    out = tmp_path / "off.json"
    assert _cli(fitted, result, "--relight-envmap", "none", "--clip", "none", "--out", out) == 0
    assert "(relit)" not in capsys.readouterr().out
    ev = json.loads(out.read_text())
    assert ev["relit"] is None and "relit" not in " ".join(flat_scores(ev))
    assert any("relight envmap none" in n for n in ev["notes"])
    assert (tmp_path / "off_views" / "own" / "left_front.png").is_file()


def test_default_relight_envmap_is_the_light_the_run_did_not_use():
    from mitexture.assets.envmap import load_envmap, studio_envmap
    from mitexture.evaluate.suite import default_relight_envmap

    studio = scenes.ROOT / scenes.ENVMAPS["studio_small_03"]
    sky = load_envmap(SKY)
    assert default_relight_envmap(studio_envmap()) == SKY
    assert default_relight_envmap(load_envmap(studio)) == SKY
    # the sky itself, at another resolution and brightness (a 1k original, a scaled copy)
    assert default_relight_envmap(sky) == studio
    assert default_relight_envmap(np.repeat(np.repeat(sky, 2, 0), 2, 1) * 3.0) == studio


def test_evaluate_run_renders_each_envmap_once(fitted, monkeypatch, tmp_path):
    """One set of views per envmap serves both metrics; clip="auto" finds a cached model."""
    from mitexture.evaluate.appearance import AppearanceScorer

    hub = tmp_path / "hub"
    _fake_cache_repo(hub, DEFAULT_CLIP, fitted["clip"])
    monkeypatch.setenv("HF_HUB_CACHE", str(hub))
    calls = []
    render = AppearanceScorer.render_exposed

    def counting(self, maps, **kw):
        calls.append(maps)
        return render(self, maps, **kw)

    monkeypatch.setattr(AppearanceScorer, "render_exposed", counting)
    ev = evaluate_run(
        fitted["result"], fitted["photos"], envmaps=[fitted["dim"]], clip="auto", res=RES, spp=SPP
    )
    # per envmap (own, relit, dim): the result once, the mean-colour and block-copy
    # baselines once each
    assert len(calls) == 3 * 3
    assert ev["clip"]["model"] == DEFAULT_CLIP and ev["relight"]["dim"]["clip"]["model"]
    assert ev["relit"]["clip"]["model"] == DEFAULT_CLIP
    assert ev["notes"] == []

    off = evaluate_run(fitted["result"], fitted["photos"], clip="none", res=RES, spp=SPP)
    assert off["clip"] is None and "turned off" in off["notes"][0]
    # the same renders and seeds: the appearance scores do not depend on CLIP
    assert off["appearance"]["colour_swd"] == ev["appearance"]["colour_swd"]


def test_flat_scores_maps_the_keys():
    ev = {
        "appearance": {"colour_swd": 0.1, "patch_swd": 0.2, "n_photos": 3, "res": 64},
        "clip": None,
        "notes": [],
        "relight": {
            "sky": {"envmap": "sky.hdr", "appearance": {"colour_ratio": 0.5}, "clip": None}
        },
    }
    # without baselines there are no ratios; without CLIP no similarity
    assert flat_scores(ev) == {"colour_swd": 0.1, "patch_swd": 0.2, "sky.colour_ratio": 0.5}
    ev["appearance"].update(
        colour_ratio=0.4,
        patch_ratio=0.6,
        baseline_block_copy={"colour_ratio": 0.3, "patch_ratio": 0.9, "colour_swd": 1.0},
    )
    ev["clip"] = {"model": "m", "similarity": 0.8, "per_view": {}}
    ev["relight"]["sky"]["clip"] = {"model": "m", "similarity": 0.7, "per_view": {}}
    ev["relit"] = {
        "envmap": "studio.hdr",
        "appearance": {"colour_ratio": 0.45, "patch_ratio": 0.55, "chroma_detail_ratio": 1.2},
        "clip": None,
    }
    assert flat_scores(ev) == {
        "relit.colour_ratio": 0.45,
        "relit.patch_ratio": 0.55,
        "relit.chroma_detail_ratio": 1.2,
        "colour_ratio": 0.4,
        "patch_ratio": 0.6,
        "colour_swd": 0.1,
        "patch_swd": 0.2,
        "block_colour_ratio": 0.3,
        "block_patch_ratio": 0.9,
        "clip_similarity": 0.8,
        "sky.colour_ratio": 0.5,
        "sky.clip_similarity": 0.7,
    }


def test_report_shows_the_scores_and_views_under_both_lights(fitted, tmp_path):
    """report.html from an evaluation: a row and a table per light (own, relit) with the
    evaluation's numbers, and the 4 scored views of each."""
    import re

    from mitexture.pipeline.report import write_report

    out = tmp_path / "page"
    result = Path(shutil.copytree(fitted["result"], out / "result"))
    photos = Path(shutil.copytree(fitted["photos"], out / "photos"))
    ev = evaluate_run(
        result, photos, relight_envmap=fitted["bright"], clip=None, res=RES, spp=SPP,
        views_dir=result / "evaluation_views",
    )  # fmt: skip
    # a fit's result (the fixture): its curve has no distillation columns, its timings do
    metrics = {"timings": json.loads((result / "metrics.json").read_text())["timings"]}
    page = write_report(out, result, photos, None, metrics, ev).read_text()
    srcs = re.findall(r'src="([^"]+)"', page)
    for src in srcs:
        assert (out / src).is_file(), src
    for label in ("own", "relit"):
        assert sum(s.startswith(f"result/evaluation_views/{label}/") for s in srcs) == 4, label
    assert page.count("<tr class='light'>") == 2 and "exposed to the photos" in page
    assert "envmap.exr (the run&#x27;s envmap)" in page and "bright.exr (relit)" in page
    for a in (ev["appearance"], ev["relit"]["appearance"]):
        for key in ("colour_ratio", "patch_ratio"):
            assert f"<td>{a[key]:.3f}</td>" in page, key
        assert f"<td>x{a['exposure']:.3f}</td>" in page
    # the appearance scores alone (an older caller) still give the table of the own light
    alone = write_report(out, result, photos, None, metrics, ev["appearance"]).read_text()
    assert alone.count("<tr class='light'>") == 1 and "(relit)" not in alone
