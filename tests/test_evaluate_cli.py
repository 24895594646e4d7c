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

from mitexture.cli import main
from mitexture.evaluate.suite import DEFAULT_CLIP, evaluate_run, flat_scores

RES, SPP = 64, 4
VIEWS = ["left_front", "right_front", "left_back", "right_back"]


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
    for row in ("envmap.exr (own)", "dim.exr", "bright.exr"):
        assert row in printed
    assert "detail" in printed.splitlines()[1]  # the table's head
    ev = json.loads((result / "evaluation.json").read_text())  # the default --out
    assert set(ev) == {"appearance", "clip", "notes", "relight"}
    assert ev["notes"] == []
    app = ev["appearance"]
    assert app["envmap"].endswith("envmap.exr") and app["n_photos"] == 3 and app["res"] == RES
    for key in ("colour_swd", "patch_swd", "colour_ratio", "patch_ratio"):
        assert np.isfinite(app[key]) and app[key] > 0, key
    # the detail ratios are the renders' mean |Laplacian| over the photos', as printed
    for k in ("luminance", "chroma"):
        ratio = app["detail"][k] / app["photo_detail"][k]
        assert app[f"{k}_detail_ratio"] == pytest.approx(ratio) and ratio > 0
    det = f"{app['luminance_detail_ratio']:.2f} / {app['chroma_detail_ratio']:.2f}"
    assert det in next(line for line in printed.splitlines() if "(own)" in line)
    assert set(ev["clip"]["per_view"]) == set(VIEWS)
    assert -1.0 <= ev["clip"]["similarity"] <= 1.0
    assert ev["clip"]["similarity"] == pytest.approx(np.mean(list(ev["clip"]["per_view"].values())))

    assert set(ev["relight"]) == {"dim", "bright"}
    for stem in ("dim", "bright"):
        r = ev["relight"][stem]
        assert r["envmap"] == str(fitted[stem]) and r["appearance"]["envmap"] == str(fitted[stem])
        assert np.isfinite(r["appearance"]["colour_ratio"]) and r["clip"]["model"]
        assert set(r["clip"]["per_view"]) == set(VIEWS)
    # a 12x brighter light renders a different object: every number moves
    dim, bright = ev["relight"]["dim"], ev["relight"]["bright"]
    for key in ("colour_swd", "patch_swd", "colour_ratio"):
        assert abs(dim["appearance"][key] - bright["appearance"][key]) > 1e-3, key
        assert abs(dim["appearance"][key] - app[key]) > 1e-3, key
    assert dim["clip"]["similarity"] != bright["clip"]["similarity"]
    # the photos are scored under their own light: the relit renders match them worse
    assert bright["appearance"]["colour_swd"] > app["colour_swd"]

    flat = flat_scores(ev)
    assert set(flat) == {
        "colour_ratio", "patch_ratio", "luminance_detail_ratio", "chroma_detail_ratio",
        "colour_swd", "patch_swd", "block_colour_ratio",
        "block_patch_ratio", "clip_similarity", "dim.colour_ratio", "dim.patch_ratio",
        "dim.clip_similarity", "bright.colour_ratio", "bright.patch_ratio",
        "bright.clip_similarity",
    }  # fmt: skip
    assert flat["bright.colour_ratio"] == bright["appearance"]["colour_ratio"]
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
    assert _cli(fitted, result, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mitexture: error:") and "\n" not in err and message in err, err
    assert not (result / "evaluation.json").exists()


def test_evaluate_run_renders_each_envmap_once(fitted, monkeypatch, tmp_path):
    """One set of views per envmap serves both metrics; clip="auto" finds a cached model."""
    from mitexture.evaluate.appearance import AppearanceScorer

    hub = tmp_path / "hub"
    _fake_cache_repo(hub, DEFAULT_CLIP, fitted["clip"])
    monkeypatch.setenv("HF_HUB_CACHE", str(hub))
    calls = []
    render = AppearanceScorer.render

    def counting(self, maps, **kw):
        calls.append(maps)
        return render(self, maps, **kw)

    monkeypatch.setattr(AppearanceScorer, "render", counting)
    ev = evaluate_run(
        fitted["result"], fitted["photos"], envmaps=[fitted["dim"]], clip="auto", res=RES, spp=SPP
    )
    # per envmap: the result once, the mean-colour and block-copy baselines once each
    assert len(calls) == 2 * 3
    assert ev["clip"]["model"] == DEFAULT_CLIP and ev["relight"]["dim"]["clip"]["model"]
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
    assert flat_scores(ev) == {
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
