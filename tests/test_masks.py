"""Automatic foreground masks: GrabCut on synthetic photos, the mask checks, load_photos'
fallback order (--masks, alpha, automatic) and the mask report; the bundled casual photos
(scenes/photos), and all of the shared ones (../shared/data/photos) in the slow set."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import write_photos

from mitexture import scenes
from mitexture.assets import masks as M
from mitexture.assets.photos import load_photos

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "photos"


def synthetic_photo(h=192, w=256, seed=0, centre=(0.5, 0.52)):
    """A textured reddish blob on a textured blue-green gradient (it does not touch the
    border); returns (sRGB image, true mask)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    bg = np.stack(
        [
            0.15 + 0.2 * xx / w,
            0.35 + 0.25 * yy / h + 0.08 * np.sin(xx / 7.0),
            0.55 + 0.15 * np.cos(yy / 11.0),
        ],
        -1,
    )
    cy, cx = centre[0] * h, centre[1] * w
    ang = np.arctan2(yy - cy, xx - cx)
    radius = 0.3 * min(h, w) * (1 + 0.15 * np.sin(3 * ang))  # a lobed blob, not a disc
    truth = np.hypot(yy - cy, xx - cx) < radius
    stripes = 0.5 + 0.5 * np.sin((xx - yy) / 4.0)
    obj = np.stack([0.75 + 0.15 * stripes, 0.25 + 0.2 * stripes, 0.15 + 0.05 * stripes], -1)
    img = np.where(truth[..., None], obj, bg) + rng.normal(0, 0.04, (h, w, 3))
    return np.clip(img, 0, 1).astype(np.float32), truth


def iou(a, b):
    return float((a & b).sum() / max(1, (a | b).sum()))


def save_jpg(path, srgb):
    from PIL import Image

    Image.fromarray(np.round(np.clip(srgb, 0, 1) * 255).astype(np.uint8)).save(path, quality=92)


def test_auto_mask_finds_a_textured_object():
    for seed, centre in ((0, (0.5, 0.52)), (1, (0.45, 0.42))):
        img, truth = synthetic_photo(seed=seed, centre=centre)
        m = M.auto_mask(img)
        assert m.shape == truth.shape and m.dtype == np.float32
        assert 0.0 <= m.min() and m.max() <= 1.0
        assert iou(m > 0.5, truth) > 0.9, (seed, iou(m > 0.5, truth))
        assert M.mask_problems(m) == []
        # the edge is feathered a little, not hard
        assert ((m > 0.02) & (m < 0.98)).any()
    # the reduced working size keeps large photos quick and the result full-size
    big, truth = synthetic_photo(h=700, w=900)
    mb = M.auto_mask(big)
    assert mb.shape == (700, 900) and iou(mb > 0.5, truth) > 0.9


def test_auto_mask_of_a_flat_image_is_empty_not_an_error():
    m = M.auto_mask(np.full((40, 50, 3), 0.5, np.float32))
    assert m.shape == (40, 50)
    assert M.mask_problems(m) == ["mask is empty"]


def test_mask_problems():
    h, w = 100, 120
    assert M.mask_problems(np.zeros((h, w))) == ["mask is empty"]
    tiny = np.zeros((h, w))
    tiny[50:54, 50:54] = 1
    assert any("tiny" in p for p in M.mask_problems(tiny))
    ring = np.zeros((h, w))  # touching the border all round, and only 35 % of the image
    ring[:10] = ring[-10:] = 1
    ring[:, :10] = ring[:, -10:] = 1
    probs = M.mask_problems(ring)
    assert len(probs) == 1 and "border" in probs[0], probs
    full = np.ones((h, w))
    probs = M.mask_problems(full)
    assert any("border" in p for p in probs) and any("covers" in p for p in probs)
    good = np.zeros((h, w))
    good[20:80, 30:90] = 1
    good[80:, 50:60] = 1  # touching the bottom edge a little is fine (an object on a table)
    assert M.mask_problems(good) == []


def test_load_photos_masks_opaque_photos_automatically(tmp_path, caplog):
    d = tmp_path / "casual"
    d.mkdir()
    truths = []
    for i in range(3):
        img, truth = synthetic_photo(seed=i, centre=(0.5 + 0.03 * i, 0.5 - 0.04 * i))
        save_jpg(d / f"{i:02d}.jpg", img)
        truths.append(truth)
    with caplog.at_level(logging.WARNING):
        ph = load_photos(d)
    assert ph.mask_sources == ["grabcut"] * 3
    assert ph.warnings == [] and not caplog.records
    for im, m, truth in zip(ph.images, ph.masks, truths, strict=True):
        assert iou(m > 0.5, truth) > 0.9
        assert np.allclose(im[0, 0], 1.0)  # the background is white
    # the cache key covers the automatic masks
    d2 = tmp_path / "casual2"
    d2.mkdir()
    for i in range(3):
        (d2 / f"{i:02d}.jpg").write_bytes((d / f"{i:02d}.jpg").read_bytes())
    ph2 = load_photos(d2)
    assert ph2.digest() == ph.digest()
    ph2.masks[0] = ph2.masks[0] * 0.5
    assert ph2.digest() != ph.digest()
    # opting out keeps the old error
    from mitexture.errors import MitextureError

    with pytest.raises(MitextureError, match="no alpha channel.*--masks"):
        load_photos(d, auto=False)


def test_bad_automatic_masks_are_reported(tmp_path, caplog, monkeypatch):
    d = tmp_path / "p"
    d.mkdir()
    img, _ = synthetic_photo()
    save_jpg(d / "whole.jpg", img)
    everything = np.ones(img.shape[:2], np.float32)
    monkeypatch.setattr(M, "auto_mask", lambda im, **kw: everything)
    with caplog.at_level(logging.WARNING):
        ph = load_photos(d)
    assert ph.mask_sources == ["grabcut"]
    assert ph.warnings and all(w.startswith("whole.jpg: ") for w in ph.warnings)
    assert len(caplog.records) == len(ph.warnings)
    assert all("\n" not in r.getMessage() and "whole.jpg" in r.getMessage() for r in caplog.records)


def test_rembg_is_used_only_when_present(tmp_path, monkeypatch):
    import importlib.machinery
    import sys
    import types

    monkeypatch.setenv("U2NET_HOME", str(tmp_path / "u2net"))
    img, truth = synthetic_photo(h=40, w=50)
    assert M.rembg_mask(img) is None  # no model file on disk (or no rembg): never downloads

    # a stand-in rembg with its model file on disk is preferred over GrabCut
    from PIL import Image

    calls = []
    fake = types.ModuleType("rembg")
    fake.__spec__ = importlib.machinery.ModuleSpec("rembg", None)
    fake.new_session = lambda name: calls.append(name) or name
    fake.remove = lambda im, session, only_mask: Image.fromarray(truth.astype(np.uint8) * 255)
    monkeypatch.setitem(sys.modules, "rembg", fake)
    M._rembg_session.cache_clear()
    assert M.rembg_mask(img) is None  # rembg importable, but still no model file
    (tmp_path / "u2net").mkdir()
    (tmp_path / "u2net" / "u2net.onnx").write_bytes(b"")
    m = M.rembg_mask(img)
    assert calls == ["u2net"] and np.array_equal(m > 0.5, truth)
    d = tmp_path / "p"
    d.mkdir()
    save_jpg(d / "a.jpg", img)
    assert load_photos(d).mask_sources == ["rembg"]
    M._rembg_session.cache_clear()


def test_alpha_and_mask_files_win_over_auto(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("auto_mask must not run")

    monkeypatch.setattr(M, "auto_mask", boom)
    ph = load_photos(write_photos(tmp_path / "rgba"))
    assert ph.mask_sources == ["alpha"] * 3 and ph.warnings == []
    from mitexture.assets.images import save_png

    d, md = tmp_path / "opaque", tmp_path / "masks"
    d.mkdir()
    md.mkdir()
    img, truth = synthetic_photo(h=48, w=64)
    save_jpg(d / "a.jpg", img)
    save_png(md / "a.png", truth.astype(np.float32), srgb=False)
    ph = load_photos(d, md)
    assert ph.mask_sources == ["file"]
    assert np.array_equal(ph.masks[0] > 0.5, truth)


def test_mask_report(tmp_path):
    from mitexture.assets.images import load_image

    d = tmp_path / "casual"
    d.mkdir()
    for i in range(2):
        save_jpg(d / f"{i:02d}.jpg", synthetic_photo(seed=i)[0])
    ph = load_photos(d)
    sheet = M.write_mask_report(tmp_path / "out", ph)
    assert sheet == tmp_path / "out" / "photos_masked.png" and sheet.is_file()
    for p in ph.paths:
        assert (tmp_path / "out" / "masks" / f"{p.stem}.png").is_file()
    # the mask files read back as --masks give the same masks (to 8 bits)
    ph2 = load_photos(d, tmp_path / "out" / "masks")
    assert ph2.mask_sources == ["file"] * 2
    for a, b in zip(ph.masks, ph2.masks, strict=True):
        assert np.abs(a - b).max() < 1.5 / 255
    assert load_image(sheet).shape[2] == 4
    # no temporary files left behind
    assert not [p for p in (tmp_path / "out").rglob("*") if p.name.endswith(".tmp")]


def _load_reduced(path, size=640):
    """A shared photo at about ``size`` px (JPEG draft decoding: fast), sRGB float."""
    from PIL import Image

    with Image.open(path) as im:
        im.draft("RGB", (size, size))
        im = im.convert("RGB")
        im.thumbnail((size, size))
        return np.asarray(im, np.float32) / 255.0


def _shared_mask(path):
    m = M.auto_mask(_load_reduced(path))
    return float((m > 0.5).mean()), M.mask_problems(m)


def _check_plausible_masks(files: list[Path]) -> None:
    """Every casual photo gets a non-empty mask; >= 80 % do not touch most of the border.
    (auto_mask works at 512 px anyway, so the photos are decoded reduced, for speed; OpenCV
    releases the GIL, so a thread per core shares the ~1 s a photo.)"""
    from concurrent.futures import ThreadPoolExecutor

    assert files
    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        results = dict(zip(files, pool.map(_shared_mask, files), strict=True))
    n_ok = 0
    for s in sorted({f.parent for f in files}):
        mine = [(f, *results[f]) for f in files if f.parent == s]
        flagged = [f.name for f, _, probs in mine if any("border" in p for p in probs)]
        print(f"{s.name}: foreground " + " ".join(f"{x:.2f}" for _, x, _ in mine), flagged or "")
        for f, _, probs in mine:
            assert "mask is empty" not in probs, f
        n_ok += len(mine) - len(flagged)
    assert n_ok >= 0.8 * len(files), (n_ok, len(files))


def test_bundled_photos_get_plausible_masks():
    _check_plausible_masks(sorted(scenes.ROOT.glob("photos/*/*.jpg")))


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.is_dir(), reason="real-data benchmark: needs ../shared/data/photos")
def test_shared_photos_get_plausible_masks():
    """All 27 shared casual photos (5 sets), at full size (decoded reduced)."""
    _check_plausible_masks(sorted(SHARED.glob("*/*.jpg")))


def test_mask_folder_wins_over_alpha_which_wins_over_auto(tmp_path, monkeypatch):
    """The README's order: ``--masks DIR`` (asked for), else the alpha channel, else automatic."""
    from mitexture.assets.images import load_image, save_png

    auto_calls = []
    sentinel = np.zeros((40, 48), np.float32)
    sentinel[10:30, 12:36] = 1.0
    monkeypatch.setattr(M, "auto_mask", lambda im, **kw: auto_calls.append(1) or sentinel)
    rgba = write_photos(tmp_path / "rgba")  # discs on a transparent ground
    md = tmp_path / "masks"
    md.mkdir()
    given = np.zeros((40, 48), np.float32)
    given[:, :20] = 1.0  # the left strip: another shape than the discs' alpha
    for p in sorted(rgba.glob("*.png")):
        save_png(md / p.name, given, srgb=False)

    ph = load_photos(rgba, md)
    assert ph.mask_sources == ["file"] * 3
    for m, im in zip(ph.masks, ph.images, strict=True):
        np.testing.assert_allclose(m, given, atol=1e-6)
        assert not np.allclose(im[20, 2], 1.0)  # transparent in the photo, kept by the mask
        np.testing.assert_allclose(im[20, 30], 1.0)  # opaque in the photo, masked out: white
    ph = load_photos(rgba)
    assert ph.mask_sources == ["alpha"] * 3
    for m, p in zip(ph.masks, ph.paths, strict=True):
        np.testing.assert_allclose(m, load_image(p)[..., 3])
    assert auto_calls == []
    opaque = tmp_path / "opaque"
    opaque.mkdir()
    for p in sorted(rgba.glob("*.png")):
        save_png(opaque / p.name, load_image(p)[..., :3])
    ph = load_photos(opaque)
    assert ph.mask_sources == ["grabcut"] * 3 and len(auto_calls) == 3
    for m in ph.masks:
        np.testing.assert_array_equal(m, sentinel)


@pytest.mark.parametrize("failure", ["import", "session", "inference", "size"])
def test_a_broken_rembg_says_so_in_one_line_then_falls_back(tmp_path, monkeypatch, failure):
    import importlib.machinery
    import sys
    import types

    from PIL import Image

    home = tmp_path / "u2net"
    home.mkdir()
    (home / "u2net.onnx").write_bytes(b"")
    monkeypatch.setenv("U2NET_HOME", str(home))
    fake = types.ModuleType("rembg")
    fake.__spec__ = importlib.machinery.ModuleSpec("rembg", None)

    def new_session(name):
        if failure == "session":
            raise RuntimeError("onnxruntime: cannot load u2net.onnx\n  (a long traceback)")
        return name

    def remove(im, session, only_mask):
        if failure == "inference":
            raise ValueError("input shape mismatch\nmore detail")
        return Image.new("L", (7, 5) if failure == "size" else im.size, 255)

    fake.new_session = new_session
    if failure != "import":  # a broken install: the module is there, its API is not
        fake.remove = remove
    monkeypatch.setitem(sys.modules, "rembg", fake)
    M._rembg_session.cache_clear()
    img, truth = synthetic_photo(h=40, w=50)
    monkeypatch.setattr(M, "auto_mask", lambda im, **kw: truth.astype(np.float32))
    d = tmp_path / "p"
    d.mkdir()
    save_jpg(d / "a.jpg", img)
    with pytest.warns(RuntimeWarning) as caught:
        ph = load_photos(d)
    M._rembg_session.cache_clear()
    assert ph.mask_sources == ["grabcut"]
    assert len(caught) == 1
    msg = str(caught[0].message)
    assert "\n" not in msg and "rembg" in msg and "GrabCut" in msg, msg
    expect = {
        "import": "ImportError: cannot import name 'remove'",
        "session": "RuntimeError: onnxruntime: cannot load u2net.onnx",
        "inference": "ValueError: input shape mismatch",
        "size": "its mask is (7, 5) for a (50, 40) photo",
    }[failure]
    assert expect in msg, msg


def test_mask_sheet_layout():
    """Photo | 4 px | mask pairs on white tiles, 12 px grey between pairs, ``cols`` a row."""
    h, w, tile = 20, 40, 32
    img = np.zeros((h, w, 3), np.float32)
    img[..., 0] = 1.0  # red
    mask = np.zeros((h, w), np.float32)
    mask[:, :20] = 1.0
    sheet = M.mask_sheet([img] * 3, [mask] * 3, tile=tile, cols=2)
    pair = 2 * tile + 4
    assert sheet.shape == (2 * tile + 12, 2 * pair + 12, 3)
    # a 40 x 20 photo on a 32 tile: 32 x 16, centred (8 px white above and below)
    np.testing.assert_allclose(sheet[2, 2], 1.0)
    np.testing.assert_allclose(sheet[16, 4], [1.0, 0.0, 0.0])  # the masked-in red half
    np.testing.assert_allclose(sheet[16, 28], 1.0)  # masked out: white
    np.testing.assert_allclose(sheet[16, tile + 1], 1.0)  # the white gap in the pair
    np.testing.assert_allclose(sheet[16, tile + 4 + 4], 1.0)  # the mask's white half
    np.testing.assert_allclose(sheet[16, tile + 4 + 28], 0.0)  # and its black half
    np.testing.assert_allclose(sheet[16, pair + 6], 0.85)  # grey between pairs
    np.testing.assert_allclose(sheet[tile + 6, 10], 0.85)  # and between rows
    np.testing.assert_allclose(sheet[tile + 12 + 16, pair + 12 + 4], 1.0)  # the missing pair
    np.testing.assert_allclose(sheet[tile + 12 + 16, 4], [1.0, 0.0, 0.0])  # the third photo


def test_fewer_than_three_photos_run_with_one_warning(tmp_path, caplog, monkeypatch):
    """The tiny backend's personalisation on one photo warns in one line naming the folder
    (DreamBooth's calls the same check); on three it does not."""
    from mitexture.config import TinyConfig
    from mitexture.guidance import cache, tiny

    monkeypatch.setattr(cache, "cached_or_trained", lambda *a, **k: "trained")  # no training
    for n, warned in ((3, False), (1, True)):
        caplog.clear()
        photos = load_photos(write_photos(tmp_path / f"p{n}", n=n))
        with caplog.at_level(logging.WARNING):
            assert tiny.personalize_tiny(photos, TinyConfig(), cache=tmp_path) == "trained"
        lines = [r.getMessage() for r in caplog.records if "photo" in r.getMessage()]
        assert len(lines) == int(warned), lines
    assert "1 photo in" in lines[0] and str(tmp_path / "p1") in lines[0]
