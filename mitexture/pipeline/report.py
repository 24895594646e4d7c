"""A self-contained HTML page about one transfer: inputs, masks, results, relighting, curves.

Images are referenced by relative paths inside the output folder, the curve is inline SVG:
the page opens offline, straight from disk.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

VIEWS = ("left_front", "right_front", "left_back", "right_back")


def _svg_curve(values, *, width=520, height=160, label="", color="#1f77b4") -> str:
    """A polyline of ``values`` (smoothed with a running mean) as an inline SVG."""
    # NaN is written to JSON as null: both mean "no value at this step"
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if v.size < 2:
        return "<p>(no curve)</p>"
    k = max(1, v.size // 50)
    smooth = np.convolve(v, np.ones(k) / k, mode="valid")
    lo, hi = float(smooth.min()), float(smooth.max())
    span = hi - lo or 1.0
    xs = np.linspace(40, width - 10, smooth.size)
    ys = height - 20 - (smooth - lo) / span * (height - 40)
    pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs, ys, strict=True))
    return (
        f'<svg width="{width}" height="{height}" xmlns="http://www.w3.org/2000/svg">'
        f'<rect width="100%" height="100%" fill="#fafafa" stroke="#ddd"/>'
        f'<polyline fill="none" stroke="{color}" stroke-width="1.5" points="{pts}"/>'
        f'<text x="4" y="14" font-size="11">{html.escape(label)} (max {hi:.3g})</text>'
        f'<text x="4" y="{height - 6}" font-size="11">min {lo:.3g}, {v.size} steps</text>'
        "</svg>"
    )


def _img(src: Path, base: Path, width: int = 192, title: str = "") -> str:
    rel = Path(src).relative_to(base).as_posix()
    cap = f"<figcaption>{html.escape(title)}</figcaption>" if title else ""
    return f'<figure><img src="{html.escape(rel)}" width="{width}">{cap}</figure>'


def write_report(
    out: Path,
    result: Path,
    photos_dir: Path,
    relight_dir: Path | None,
    metrics: dict,
    scores: dict | None = None,
) -> Path:
    """Write ``out/report.html`` for the transfer in ``result`` (paths inside ``out``)."""
    out, result = Path(out), Path(result)
    photos = sorted(p for p in Path(photos_dir).glob("*.png"))
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>mitexture demo</title>",
        "<style>body{font-family:sans-serif;margin:24px;max-width:1100px}"
        "figure{display:inline-block;margin:4px;text-align:center}"
        "figcaption{font-size:12px;color:#555}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px;text-align:right}</style>",
        "</head><body><h1>mitexture: texture transfer demo</h1>",
        "<p>Photos of a procedurally textured vase (rendered by mitexture) are transferred onto "
        "a different mesh with the default <b>tiny</b> backend: a small denoiser trained on "
        "the photos, score-distilled into the texture (PGSD).</p>",
        "<h2>Inputs</h2>",
        "".join(_img(p, out, 160, p.name) for p in photos),
    ]
    sheet = result / "inputs" / "photos_masked.png"
    if sheet.is_file():
        parts += ["<h3>Photos with their masks, as used</h3>", _img(sheet, out, 800)]
    parts.append("<h2>Result (the 4 standard views, the run's envmap)</h2>")
    parts.append(
        "".join(
            _img(result / "renders" / f"{v}.png", out, 240, v)
            for v in VIEWS
            if (result / "renders" / f"{v}.png").is_file()
        )
    )
    albedo = result / "textures" / "albedo.png"
    if albedo.is_file():
        parts += ["<h3>Albedo map</h3>", _img(albedo, out, 256)]
    if relight_dir is not None and Path(relight_dir).is_dir():
        parts.append("<h2>Relit under a second envmap</h2>")
        imgs = sorted(Path(relight_dir).rglob("*.png"))
        parts.append("".join(_img(p, out, 240, p.stem) for p in imgs if "contact" not in p.name))
    curve = metrics.get("curve", [])
    parts += [
        "<h2>Distillation</h2>",
        _svg_curve([c["grad_norm"] for c in curve], label="|PGSD gradient|"),
        _svg_curve([c["loss_phi"] for c in curve], label="eps_phi denoising loss", color="#d62728"),
        _svg_curve(
            [c.get("colour_err", float("nan")) for c in curve],
            label="|mean render colour - mean photo colour| (sRGB)",
            color="#2ca02c",
        ),
    ]
    if scores:
        parts += [
            "<h2>Appearance metric</h2><p>Sliced Wasserstein distances to the photos as "
            "ratios to a texture of the photos' mean colour (&lt; 1 is better).</p><table>",
            "<tr><th></th><th>colour ratio</th><th>patch ratio</th></tr>",
            f"<tr><td>result</td><td>{scores['colour_ratio']:.3f}</td>"
            f"<td>{scores['patch_ratio']:.3f}</td></tr>",
        ]
        bc = scores.get("baseline_block_copy")
        if bc:
            parts.append(
                f"<tr><td>block copy of a photo</td><td>{bc['colour_ratio']:.3f}</td>"
                f"<td>{bc['patch_ratio']:.3f}</td></tr>"
            )
        parts.append("</table>")
    t = metrics.get("timings", {})
    rows = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{v:.1f}</td></tr>"
        for k, v in t.items()
        if isinstance(v, (int, float)) and k.endswith("_s")
    )
    parts += ["<h2>Timings (seconds)</h2><table>", rows, "</table></body></html>"]
    path = out / "report.html"
    from ..files import write_bytes

    write_bytes(path, "\n".join(parts).encode())
    return path
