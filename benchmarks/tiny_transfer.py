"""The tiny backend on the shared photo sets: appearance ratios and times (issue 5's bar).

For every photo set in ``shared/data/photos`` and each of two shared meshes, runs
``mitexture transfer`` with the defaults (the tiny backend, the studio envmap; the prior is
trained once per photo set and cached), then scores the result with
``mitexture.evaluate.suite.evaluate_run`` as ``mitexture evaluate`` does (256 px, 64 spp): colour
and patch SWD as ratios to the mean-colour texture (< 1 is better), next to the naive
block-copy baseline, and the luminance / chroma detail ratios to the photos (1 = the photos'
own fine detail; chroma far above luminance = colour grain). Writes a markdown table and a
contact sheet (photo, then the 4 standard views, per row).

    .venv/bin/python benchmarks/tiny_transfer.py [--sets a,b] [--meshes teddy,spot]
        [--work DIR] [--config configs/tiny_sds.yaml] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MESHES = {
    "teddy": DATA / "meshes" / "teddy" / "teddy.obj",
    "spot": DATA / "meshes" / "spot" / "spot.obj",
    "animal": DATA / "meshes" / "animal" / "animal.obj",
    "teapot": DATA / "meshes" / "teapot_newell" / "teapot.obj",
    "evo_bowl": DATA / "meshes" / "evo_bowl" / "evo_bowl.gltf",
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="", help="photo sets (default: all)")
    ap.add_argument("--meshes", default="teddy,spot")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "mitexture_tiny_bench"))
    ap.add_argument("--config", default=None, help="a preset, e.g. configs/tiny_sds.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    import numpy as np
    from PIL import Image

    from mitexture.config import load_transfer_config
    from mitexture.evaluate.suite import evaluate_run
    from mitexture.pipeline.transfer import run_transfer

    root = DATA / "photos"
    if not root.is_dir():
        print(f"skipped: {root} not found")
        return 0
    sets = [s for s in args.sets.split(",") if s] or sorted(
        p.name for p in root.iterdir() if p.is_dir()
    )
    meshes = [m for m in args.meshes.split(",") if m]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows, sheet_rows = [], []
    for s in sets:
        for m in meshes:
            out = work / f"{s}__{m}"
            cfg = load_transfer_config(args.config, list(args.set))
            t0 = time.perf_counter()
            metrics = run_transfer(
                root / s, MESHES[m], None, out, cfg, overwrite=True, progress=False
            )
            wall = time.perf_counter() - t0
            ev = evaluate_run(out, root / s, clip=None, res=256, spp=64)["appearance"]
            bc = ev["baseline_block_copy"]
            rows.append(
                {
                    "set": s,
                    "mesh": m,
                    "colour_ratio": ev["colour_ratio"],
                    "patch_ratio": ev["patch_ratio"],
                    "block_colour_ratio": bc["colour_ratio"],
                    "block_patch_ratio": bc["patch_ratio"],
                    "luminance_detail_ratio": ev["luminance_detail_ratio"],
                    "chroma_detail_ratio": ev["chroma_detail_ratio"],
                    "block_chroma_detail_ratio": bc["chroma_detail_ratio"],
                    "minutes": wall / 60,
                    "prior_cached": metrics["personalize"]["cached"],
                    "prior_s": metrics["timings"]["personalize_s"],
                    "distil_s": metrics["timings"]["optimize_s"],
                }
            )
            print(json.dumps(rows[-1]), flush=True)
            photo = Image.open(sorted((root / s).glob("*.jpg"))[0]).convert("RGB")
            photo = photo.resize((192, 192))
            views = [
                Image.open(out / "renders" / f"{v}.png").convert("RGB").resize((192, 192))
                for v in ("left_front", "right_front", "left_back", "right_back")
            ]
            sheet_rows.append([photo, *views])
    (work / "results.json").write_text(json.dumps(rows, indent=1))
    print("\n| photos | mesh | colour ratio | patch ratio | luminance detail | chroma detail "
          "| block-copy colour / patch | minutes | prior s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['set']} | {r['mesh']} | {r['colour_ratio']:.2f} | {r['patch_ratio']:.2f} | "
            f"{r['luminance_detail_ratio']:.2f} | {r['chroma_detail_ratio']:.2f} | "
            f"{r['block_colour_ratio']:.2f} / {r['block_patch_ratio']:.2f} | "
            f"{r['minutes']:.1f}{' (prior cached)' if r['prior_cached'] else ''} | "
            f"{r['prior_s']:.0f} |"
        )
    keys = ("colour_ratio", "patch_ratio", "luminance_detail_ratio", "chroma_detail_ratio")
    c = np.mean([[r[k] for k in keys] for r in rows], 0)
    print(
        f"mean: colour {c[0]:.2f}, patch {c[1]:.2f}, luminance detail {c[2]:.2f}, "
        f"chroma detail {c[3]:.2f}"
    )
    sheet = Image.new("RGB", (5 * 196, len(sheet_rows) * 196), "white")
    for i, row in enumerate(sheet_rows):
        for j, im in enumerate(row):
            sheet.paste(im, (j * 196 + 2, i * 196 + 2))
    sheet.save(work / "contact_sheet.png")
    print(f"contact sheet: {work / 'contact_sheet.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
