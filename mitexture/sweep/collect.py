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
    "luminance_detail_ratio",
    "chroma_detail_ratio",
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
        "texture of the photos' mean colour (lower is better), on renders exposed to the "
        "photos; 'relit' is the relight envmap's, a light the texture was not made under; "
        "CLIP is the mean cosine "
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
    lines += ["", "## Runs", ""]
    lines.append(
        "| run | status | colour | patch | lum. detail | chroma detail | relit colour | "
        "relit patch | minutes | error |"
    )
    lines.append("|---" * 10 + "|")
    for r in records:
        s = r.get("scores") or {}

        def g(k, s=s):
            return f"{s[k]:.3f}" if isinstance(s.get(k), (int, float)) else "-"

        err = (r.get("error") or "").replace("|", "/")
        lines.append(
            f"| {r['run_id']} | {r.get('status')} | {g('colour_ratio')} | {g('patch_ratio')} | "
            f"{g('luminance_detail_ratio')} | {g('chroma_detail_ratio')} | "
            f"{g('relit.colour_ratio')} | {g('relit.patch_ratio')} | "
            f"{r.get('seconds', 0.0) / 60:.1f} | {err} |"
        )
    return "\n".join(lines) + "\n"


FAILED_ROW = (1.0, 225 / 255, 225 / 255)
"""The tint of a failed run's row in the contact sheet."""


def _picture(path: Path | None) -> np.ndarray | None:
    """An image file as an sRGB float array over white (as the metric sees it); None when it
    is missing or unreadable."""
    from PIL import Image, ImageOps

    if path is None or not path.is_file():
        return None
    try:
        with Image.open(path) as im:
            rgba = np.asarray(ImageOps.exif_transpose(im).convert("RGBA"), np.float32) / 255.0
    except OSError:
        return None
    a = rgba[..., 3:]
    return rgba[..., :3] * a + (1.0 - a)


def write_contact_sheet(records: list[dict], path: Path, size: int = 128) -> Path:
    """One row per run: a label (run id, status, scores), its first photo, then the 4
    standard views, each fitted on a white ``size`` square (photos keep their aspect); a
    failed run's row is red with its error, so a grid of hundreds of runs can be scanned at a
    glance. Written atomically; returns the path."""
    from ..display import contact_sheet, save_picture

    rows, labels, colours = [], [], []
    for r in records:
        text = [r["run_id"], r.get("status", "")]
        s = r.get("scores") or {}
        if isinstance(s.get("colour_ratio"), (int, float)):
            text.append(f"colour {s['colour_ratio']:.2f} patch {s.get('patch_ratio', 0):.2f}")
        failed = r.get("status") != "done"
        if failed:
            text.append((r.get("error") or "")[:60])
        out = Path(r.get("out") or "")
        rows.append([_first_photo(r)] + [_picture(out / "renders" / f"{v}.png") for v in VIEWS])
        labels.append("\n".join(text))
        colours.append(FAILED_ROW if failed else None)
    sheet = contact_sheet(
        rows,
        cell=size,
        pad=0,
        row_labels=labels,
        label_width=2 * size,
        row_colours=colours,
    )
    return save_picture(path, sheet)


def _first_photo(record: dict) -> np.ndarray | None:
    """The run's first photo over white, masked with the mask transfer used (written to
    ``inputs/masks/00.png``)."""
    import cv2

    from ..assets.photos import image_files  # the order load_photos numbers the masks in

    folder = Path(record.get("photos_dir") or "")
    photos = image_files(folder) if folder.is_dir() else []
    if not photos:
        return None
    im = _picture(photos[0])
    mask = _picture(Path(record.get("out") or "") / "inputs" / "masks" / "00.png")
    if im is None or mask is None:
        return im
    h, w = im.shape[:2]
    m = cv2.resize(np.ascontiguousarray(mask[..., :1]), (w, h), interpolation=cv2.INTER_LINEAR)
    m = m.reshape(h, w, 1)
    return im * m + (1.0 - m)


def collect(sweep_dir: Path, records: list[dict]) -> dict[str, Path]:
    """Write results.csv, results.md and contact_sheet.png of ``records`` into the sweep
    folder (each atomically: a reader never sees half a file)."""
    sweep_dir = Path(sweep_dir)
    write_results_csv(sweep_dir / "results.csv", records)
    write_bytes(sweep_dir / "results.md", summary_markdown(records).encode())
    write_contact_sheet(records, sweep_dir / "contact_sheet.png")
    return {
        "csv": sweep_dir / "results.csv",
        "md": sweep_dir / "results.md",
        "sheet": sweep_dir / "contact_sheet.png",
    }
