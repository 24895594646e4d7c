"""A sweep's summaries: ``results.csv`` (one row per run), ``results.md`` (mean per preset,
as the paper's tables), ``contact_sheet.png`` (a photo and the 4 standard views per run)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ..files import write_bytes

FIXED = [
    "run_id",
    "photos",
    "mesh",
    "envmap",
    "preset",
    "seed",
    "status",
    "error",
    "seconds",
    "out",
]
"""The columns every results.csv starts with; the metric columns follow."""

METRIC_ORDER = [
    "colour_ratio",
    "patch_ratio",
    "clip_similarity",
    "colour_swd",
    "patch_swd",
    "block_colour_ratio",
    "block_patch_ratio",
]
VIEWS = ("left_front", "right_front", "left_back", "right_back")


def metric_columns(records: list[dict]) -> list[str]:
    """The metric columns present in any record: the main ones first, then the relit ones
    (``<envmap>.<metric>``) sorted."""
    keys = set()
    for r in records:
        keys.update((r.get("scores") or {}).keys())
    main = [k for k in METRIC_ORDER if k in keys]
    return main + sorted(keys - set(main))


def write_results_csv(path: Path, records: list[dict]) -> list[str]:
    """results.csv, atomically; returns its header."""
    cols = FIXED + metric_columns(records)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in records:
        scores = r.get("scores") or {}
        row = []
        for c in cols:
            v = scores.get(c) if c not in FIXED else r.get(c, "")
            if isinstance(v, float):
                v = f"{v:.6g}"
            row.append("" if v is None else v)
        w.writerow(row)
    write_bytes(Path(path), buf.getvalue().encode())
    return cols


def _fmt(values: list[float]) -> str:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "-"
    if len(v) == 1:
        return f"{v[0]:.3f}"
    return f"{np.mean(v):.3f} ± {np.std(v):.3f}"


def summary_markdown(records: list[dict], title: str = "Sweep results") -> str:
    """The mean (± std over runs) of every metric per preset, then one line per run."""
    cols = [c for c in metric_columns(records) if "." not in c]
    relit = [c for c in metric_columns(records) if "." in c]
    presets = list(dict.fromkeys(r["preset"] for r in records))
    lines = [f"# {title}", ""]
    n_fail = sum(r.get("status") != "done" for r in records)
    lines.append(
        f"{len(records)} runs, {len(records) - n_fail} done, {n_fail} failed. Ratios are to a "
        "texture of the photos' mean colour (lower is better); CLIP is the mean cosine "
        "similarity of photos and views (higher is better)."
    )
    lines += ["", "| preset | runs | failed | " + " | ".join(cols) + " | minutes |"]
    lines.append("|---" * (len(cols) + 4) + "|")
    for p in presets:
        rs = [r for r in records if r["preset"] == p]
        ok = [r for r in rs if r.get("status") == "done"]
        cells = [_fmt([(r.get("scores") or {}).get(c) for r in ok]) for c in cols]
        mins = _fmt([r.get("seconds", 0.0) / 60 for r in ok])
        lines.append(
            f"| {p} | {len(rs)} | {len(rs) - len(ok)} | " + " | ".join(cells) + f" | {mins} |"
        )
    if relit:
        lines += ["", "Relit (the same results under other envmaps):", ""]
        lines.append("| preset | " + " | ".join(relit) + " |")
        lines.append("|---" * (len(relit) + 1) + "|")
        for p in presets:
            ok = [r for r in records if r["preset"] == p and r.get("status") == "done"]
            cells = [_fmt([(r.get("scores") or {}).get(c) for r in ok]) for c in relit]
            lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines += ["", "## Runs", "", "| run | status | colour | patch | minutes | error |"]
    lines.append("|---|---|---|---|---|---|")
    for r in records:
        s = r.get("scores") or {}

        def g(k, s=s):
            return f"{s[k]:.3f}" if isinstance(s.get(k), (int, float)) else "-"

        err = (r.get("error") or "").replace("|", "/")
        lines.append(
            f"| {r['run_id']} | {r.get('status')} | {g('colour_ratio')} | {g('patch_ratio')} | "
            f"{r.get('seconds', 0.0) / 60:.1f} | {err} |"
        )
    return "\n".join(lines) + "\n"


def _tile(path: Path | None, size: int):
    from PIL import Image

    if path is not None and path.is_file():
        try:
            im = Image.open(path)
            if im.mode == "RGBA":  # over white, as the metric sees it
                bg = Image.new("RGB", im.size, "white")
                bg.paste(im, mask=im.split()[3])
                im = bg
            return _square(im.convert("RGB"), size)
        except OSError:
            pass
    return None


def contact_sheet(records: list[dict], path: Path, size: int = 128) -> Path:
    """One row per run: its first photo, then the 4 standard views; a failed run's row is
    red with its error, so a grid of hundreds of runs can be scanned at a glance."""
    from PIL import Image, ImageDraw

    label_w = 2 * size
    sheet = Image.new("RGB", (label_w + 5 * size, max(1, len(records)) * size), "white")
    draw = ImageDraw.Draw(sheet)
    for i, r in enumerate(records):
        y = i * size
        text = [r["run_id"], r.get("status", "")]
        s = r.get("scores") or {}
        if isinstance(s.get("colour_ratio"), (int, float)):
            text.append(f"colour {s['colour_ratio']:.2f} patch {s.get('patch_ratio', 0):.2f}")
        if r.get("status") != "done":
            draw.rectangle([0, y, label_w + 5 * size - 1, y + size - 1], fill=(255, 225, 225))
            text.append((r.get("error") or "")[:60])
        draw.multiline_text((4, y + 4), "\n".join(text), fill="black")
        out = Path(r.get("out") or "")
        tiles = [_first_photo(r, size)] + [_tile(out / "renders" / f"{v}.png", size) for v in VIEWS]
        for j, t in enumerate(tiles):
            if t is not None:
                sheet.paste(t, (label_w + j * size, y))
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    write_bytes(Path(path), buf.getvalue())
    return Path(path)


def _first_photo(record: dict, size: int = 128):
    """The run's first photo over white, masked with the mask transfer used (written to
    ``inputs/masks/00.png``)."""
    from PIL import Image

    from ..assets.photos import _images_in  # the order load_photos numbers the masks in

    folder = Path(record.get("photos_dir") or "")
    photos = _images_in(folder) if folder.is_dir() else []
    if not photos:
        return None
    try:
        im = Image.open(photos[0]).convert("RGB")
        mask_path = Path(record.get("out") or "") / "inputs" / "masks" / "00.png"
        if mask_path.is_file():
            mask = Image.open(mask_path).convert("L").resize(im.size)
            im = Image.composite(im, Image.new("RGB", im.size, "white"), mask)
        return _square(im, size)
    except OSError:
        return None


def _square(im, size: int):
    """``im`` scaled to fit a white ``size`` square, its aspect kept (photos are rarely
    square; squashing them would misrepresent the input)."""
    from PIL import ImageOps

    return ImageOps.pad(im, (size, size), color="white")


def collect(sweep_dir: Path, records: list[dict]) -> dict[str, Path]:
    """Write results.csv, results.md and contact_sheet.png of ``records`` into the sweep
    folder (each atomically: a reader never sees half a file)."""
    sweep_dir = Path(sweep_dir)
    write_results_csv(sweep_dir / "results.csv", records)
    write_bytes(sweep_dir / "results.md", summary_markdown(records).encode())
    contact_sheet(records, sweep_dir / "contact_sheet.png")
    return {
        "csv": sweep_dir / "results.csv",
        "md": sweep_dir / "results.md",
        "sheet": sweep_dir / "contact_sheet.png",
    }
