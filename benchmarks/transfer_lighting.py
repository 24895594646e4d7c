"""A transferred texture is a material: the same photos and mesh under envmaps of other
brightness and kind, scored alike under one relight envmap.

For one photo set and mesh, runs ``mitexture transfer`` (the defaults; the prior trained once
and cached, it does not depend on the light) under each training light:

* the exposure check: one envmap file scaled x0.25 / x1 / x4 (HDR files come at any
  brightness; ``render.exposure: auto`` should make the three textures the same up to noise);
* lighting kept out of the albedo: a sunlit envmap (mud_road_puresky with a 0.5-degree sun
  disc holding 70 % of the power, as ``fit_grid.py`` makes it), a dim soft sky (mud_road,
  mean luminance 0.37) and a window-lit interior, each scored under the same relight envmap.

Every result is scored as ``mitexture evaluate`` does, exposure-matched to the photos, under
its own envmap and relit under ``--relight`` (colour / patch sliced-Wasserstein ratios to
the photos' mean colour, < 1 is better; luminance / chroma detail ratios to the photos, 1 =
their own detail). Prints a markdown table with each row's distance from the x1 row, and
writes a contact sheet (a photo, then the 4 relit standard views, a row per light).

    .venv/bin/python benchmarks/transfer_lighting.py [--photos bear_plushie] [--mesh animal]
        [--lights x0.25,x1,x4,sun,dim,interior] [--envmap mud_road_puresky_1k.hdr]
        [--relight studio_small_03_1k.hdr] [--work DIR] [--set key=value ...]

Skips with a message when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
MESHES = {
    "teddy": "meshes/teddy/teddy.obj",
    "spot": "meshes/spot/spot.obj",
    "animal": "meshes/animal/animal.obj",
    "evo_bowl": "meshes/evo_bowl/evo_bowl.gltf",
    "teapot_newell": "meshes/teapot_newell/teapot.obj",
}
LIGHTS = {  # name -> (hdri file or None for --envmap, brightness factor, add a sun)
    "x0.25": (None, 0.25, False),
    "x1": (None, 1.0, False),
    "x4": (None, 4.0, False),
    "sun": ("mud_road_puresky_1k.hdr", 1.0, True),
    "dim": ("mud_road_puresky_1k.hdr", 1.0, False),
    "interior": ("st_fagans_interior_1k.hdr", 1.0, False),
}
SCORES = ("colour_ratio", "patch_ratio", "luminance_detail_ratio", "chroma_detail_ratio")
PROTOCOL = ROOT.parent / "shared" / "protocol" / "score_transfer.py"
"""The held-out pairs' scorer (its own renderer, none of mitexture's code), when present."""


def rgba_photos(photos: Path, masks: Path, out: Path) -> Path:
    """The photos as RGBA PNGs (alpha = the run's masks), as the protocol's scorer reads them."""
    import numpy as np
    from PIL import Image

    from mitexture.assets.photos import load_photos

    if out.is_dir():
        return out
    ph = load_photos(photos, masks)
    tmp = out.with_name(out.name + ".part")
    tmp.mkdir(parents=True, exist_ok=True)
    for path, img, m in zip(ph.paths, ph.images, ph.masks, strict=True):
        rgba = np.concatenate([img, m[..., None]], -1)
        Image.fromarray((np.clip(rgba, 0, 1) * 255 + 0.5).astype(np.uint8), "RGBA").save(
            tmp / f"{Path(path).stem}.png"
        )
    tmp.rename(out)
    return out


def protocol_scores(result: Path, rgba: Path, envmap: Path, relight: Path) -> dict:
    """score_transfer.py's scores of ``result`` under its envmap and relit (its own process)."""
    import subprocess

    done = subprocess.run(
        [sys.executable, str(PROTOCOL), str(result), str(rgba), str(envmap), str(relight)],
        capture_output=True, text=True, cwd=PROTOCOL.parent, check=True,
    )  # fmt: skip
    out = json.loads(done.stdout.strip().splitlines()[-1])
    keys = {"ratio_color": "colour", "ratio_patch": "patch", "detail_ratio": "lum_detail",
            "chroma_detail_ratio": "chroma_detail"}  # fmt: skip
    row = {f"p_own_{v}": out[k] for k, v in keys.items()}
    row.update({f"p_relit_{v}": out["relit"][k] for k, v in keys.items()})
    return row


def light_file(name: str, envmap: str, work: Path) -> Path:
    """The training envmap of light ``name`` as an EXR in ``work`` (scaled / with a sun)."""
    import ground_truth as gt

    spec, factor, sun = LIGHTS[name]
    src = DATA / "hdri" / (spec or envmap)
    out = work / "envmaps" / f"{name}.exr"
    if not out.is_file():
        env = gt.load_envmap(src)
        env = gt.add_sun(env) if sun else env
        out.parent.mkdir(parents=True, exist_ok=True)
        gt.save_exr(out, env * factor)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", default="bear_plushie", help="a photo set in shared/data/photos")
    ap.add_argument("--mesh", default="animal", choices=sorted(MESHES))
    ap.add_argument("--lights", default="x0.25,x1,x4,sun,dim,interior")
    ap.add_argument("--envmap", default="mud_road_puresky_1k.hdr", help="the x0.25/x1/x4 file")
    ap.add_argument("--relight", default="studio_small_03_1k.hdr", help="the scoring light")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "mitexture_lighting")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    photos = DATA / "photos" / args.photos
    if not photos.is_dir():
        print(f"skipped: {photos} not found (the shared data is not beside the project)")
        return 0
    lights = [s for s in args.lights.split(",") if s]
    unknown = [s for s in lights if s not in LIGHTS]
    if unknown:
        raise SystemExit(f"unknown lights {unknown} (known: {', '.join(LIGHTS)})")

    import numpy as np
    from PIL import Image

    from mitexture.config import load_transfer_config
    from mitexture.evaluate.suite import evaluate_run
    from mitexture.pipeline.transfer import run_transfer

    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    overrides = [f"personalize.cache_dir={work / 'prior_cache'}", *args.set]
    rows, sheet = [], []
    for name in lights:
        env = light_file(name, args.envmap, work)
        out = work / name
        cfg = load_transfer_config(None, overrides)
        t0 = time.perf_counter()
        metrics = run_transfer(photos, DATA / MESHES[args.mesh], env, out, cfg,
                               overwrite=True, progress=False)  # fmt: skip
        wall = time.perf_counter() - t0
        ev = evaluate_run(out, photos, relight_envmap=DATA / "hdri" / args.relight,
                          clip=None, views_dir=out / "scored")  # fmt: skip
        own, relit = ev["appearance"], ev["relit"]["appearance"]
        alb = np.asarray(Image.open(out / "textures" / "albedo.png").convert("RGB")) / 255.0
        row = {
            "light": name,
            **{f"own_{k}": own[k] for k in SCORES},
            **{f"relit_{k}": relit[k] for k in SCORES},
            "exposure": metrics.get("exposure"),
            "albedo_white_share": float((alb >= 0.97).all(-1).mean()),
            "minutes": wall / 60,
            "prior_cached": metrics["personalize"]["cached"],
        }
        if PROTOCOL.is_file():
            rgba = rgba_photos(photos, out / "inputs" / "masks", work / "rgba_photos")
            row.update(protocol_scores(out, rgba, env, DATA / "hdri" / args.relight))
        rows.append(row)
        print(json.dumps(row), flush=True)
        first = sorted(p for p in photos.iterdir() if p.suffix.lower() in (".jpg", ".png"))[0]
        tiles = [Image.open(first).convert("RGB")]
        tiles += [Image.open(p).convert("RGB") for p in relit["views"]]
        sheet.append([t.resize((192, 192)) for t in tiles])
    (work / "results.json").write_text(json.dumps(rows, indent=1))

    ref = next((r for r in rows if r["light"] == "x1"), rows[0])
    print(f"\n{args.photos} -> {args.mesh}; relit under {args.relight}; "
          f"differences from the {ref['light']} row in brackets")  # fmt: skip
    print("| light | relit colour | relit patch | relit lum. detail | relit chroma detail "
          "| own colour / patch | own chroma detail | white albedo texels | minutes |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        d = {k: r[f"relit_{k}"] - ref[f"relit_{k}"] for k in SCORES}
        print(
            f"| {r['light']} | {r['relit_colour_ratio']:.2f} ({d['colour_ratio']:+.2f}) | "
            f"{r['relit_patch_ratio']:.2f} ({d['patch_ratio']:+.2f}) | "
            f"{r['relit_luminance_detail_ratio']:.2f} | {r['relit_chroma_detail_ratio']:.2f} | "
            f"{r['own_colour_ratio']:.2f} / {r['own_patch_ratio']:.2f} | "
            f"{r['own_chroma_detail_ratio']:.2f} | {100 * r['albedo_white_share']:.0f} % | "
            f"{r['minutes']:.1f} |"
        )
    if all("p_relit_colour" in r for r in rows):
        print(f"\nthe protocol's scorer (score_transfer.py), relit under {args.relight}:")
        print("| light | relit colour | relit patch | relit lum. detail | relit chroma detail "
              "| own colour / patch | own chroma detail |")  # fmt: skip
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['light']} | {r['p_relit_colour']:.2f} | {r['p_relit_patch']:.2f} | "
                f"{r['p_relit_lum_detail']:.2f} | {r['p_relit_chroma_detail']:.2f} | "
                f"{r['p_own_colour']:.2f} / {r['p_own_patch']:.2f} | "
                f"{r['p_own_chroma_detail']:.2f} |"
            )
    im = Image.new("RGB", (5 * 196, len(sheet) * 196), "white")
    for i, tiles in enumerate(sheet):
        for j, t in enumerate(tiles[:5]):
            im.paste(t, (j * 196 + 2, i * 196 + 2))
    im.save(work / "contact_sheet.png")
    print(f"contact sheet: {work / 'contact_sheet.png'} (rows: {', '.join(lights)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
