"""A self-contained HTML page about one transfer: inputs, masks, results, relighting, curves.

Images are referenced by relative paths inside the output folder, the curve is inline SVG:
the page opens offline, straight from disk.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from ..material import MAPS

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


def _cell(x, digits: int = 3) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and np.isfinite(x) else "-"


def _lights(evaluation: dict) -> list[tuple[str, str, dict]]:
    """(heading, envmap file name, appearance scores) of each envmap an evaluation scored:
    the run's own, the relight envmap, then any others."""
    app = evaluation.get("appearance") or {}
    own = Path(app.get("envmap_source") or app.get("envmap", "")).name
    out = [("the run's envmap", own, app)] if app else []
    relit = evaluation.get("relit")
    if relit and relit.get("appearance"):
        out.append(("relit", Path(relit["envmap"]).name, relit["appearance"]))
    for stem, r in (evaluation.get("relight") or {}).items():
        if r.get("appearance"):
            out.append((f"also relit ({stem})", Path(r["envmap"]).name, r["appearance"]))
    return out


def _summary_table(lights) -> list[str]:
    """One row per envmap: the result's ratios, the block copy's, the exposure."""
    out = [
        "<table><tr><th>envmap</th><th>colour ratio</th><th>patch ratio</th>"
        "<th>luminance detail</th><th>chroma detail</th><th>block copy: colour</th>"
        "<th>block copy: patch</th><th>exposure</th></tr>"
    ]
    for head, name, a in lights:
        b = a.get("baseline_block_copy") or {}
        out.append(
            f"<tr class='light'><td style='text-align:left'>{html.escape(name)} "
            f"({html.escape(head)})</td><td>{_cell(a.get('colour_ratio'))}</td>"
            f"<td>{_cell(a.get('patch_ratio'))}</td>"
            f"<td>{_cell(a.get('luminance_detail_ratio'), 2)}</td>"
            f"<td>{_cell(a.get('chroma_detail_ratio'), 2)}</td>"
            f"<td>{_cell(b.get('colour_ratio'))}</td><td>{_cell(b.get('patch_ratio'))}</td>"
            f"<td>x{_cell(a.get('exposure'), 3)}</td></tr>"
        )
    out.append("</table>")
    return out


def _scores_table(scores: dict) -> list[str]:
    """The appearance metric under one envmap: the result against both baselines, as SWDs
    and as ratios."""
    mc = scores.get("baseline_mean_colour", {})
    bc = scores.get("baseline_block_copy", {})
    rows = [
        ("result", scores, scores.get("colour_ratio"), scores.get("patch_ratio")),
        ("mean-colour texture (baseline)", mc, 1.0 if mc else None, 1.0 if mc else None),
        ("block copy of a photo (baseline)", bc, bc.get("colour_ratio"), bc.get("patch_ratio")),
    ]
    out = [
        "<table><tr><th></th><th>colour SWD</th><th>patch SWD</th><th>colour ratio</th>"
        "<th>patch ratio</th><th>luminance detail</th><th>chroma detail</th>"
        "<th>exposure</th></tr>"
    ]
    for name, d, cr, pr in rows:
        if not d:
            continue
        out.append(
            f"<tr><td style='text-align:left'>{html.escape(name)}</td>"
            f"<td>{_cell(d.get('colour_swd'))}</td><td>{_cell(d.get('patch_swd'))}</td>"
            f"<td>{_cell(cr)}</td><td>{_cell(pr)}</td>"
            f"<td>{_cell(d.get('luminance_detail_ratio'))}</td>"
            f"<td>{_cell(d.get('chroma_detail_ratio'))}</td>"
            f"<td>x{_cell(d.get('exposure'))}</td></tr>"
        )
    out.append("</table>")
    return out


def _evaluation_section(evaluation: dict, out: Path) -> list[str]:
    """The appearance metric under every envmap scored: a summary, each envmap's table
    against the baselines and the very views it scored (when they were written)."""
    if "appearance" not in evaluation:  # the appearance scores alone
        evaluation = {"appearance": evaluation}
    lights = _lights(evaluation)
    if not lights:
        return []
    parts = [
        "<h2>Appearance metric</h2><p>The 4 standard views under each envmap, <b>exposed to "
        "the photos</b>: every texture's linear renders (the result's and each baseline's) "
        "are scaled so that their median object luminance is the photos' (the factor is "
        "the table's <i>exposure</i>), then clipped and composited over white, so an "
        "envmap's brightness does not enter the score. Sliced Wasserstein distances (SWD) "
        "between the photos' and the views' foreground colours and 7x7 patches, and the "
        "same as ratios to the mean-colour texture's (&lt; 1 is better than painting the "
        "object one colour). A method should beat both baselines on both ratios, under the "
        "run's envmap and <b>relit</b>, under a light the texture was not made under. "
        "Detail: the views' mean |Laplacian| of luminance and of opponent chroma over the "
        "photos' (1 = the photos' own fine detail; a chroma ratio far above the luminance "
        "one is colour grain the photos do not have; below 1, blur).</p>",
    ]
    parts += _summary_table(lights)
    for head, name, a in lights:
        parts.append(f"<h3>{html.escape(name)} ({html.escape(head)})</h3>")
        parts += _scores_table(a)
        views = [Path(v) for v in a.get("views") or []]
        shown = [v for v in views if v.is_file() and v.resolve().is_relative_to(out.resolve())]
        if shown:
            parts.append("".join(_img(v.resolve(), out.resolve(), 200, v.stem) for v in shown))
    return parts


def write_report(
    out: Path,
    result: Path,
    photos_dir: Path,
    relight_dir: Path | None,
    metrics: dict,
    evaluation: dict | None = None,
    *,
    extra_timings: dict | None = None,
    about: dict | None = None,
    credit: str | None = None,
) -> Path:
    """Write ``out/report.html`` for the transfer in ``result`` (paths inside ``out``).

    ``evaluation``: :func:`~mitexture.evaluate.suite.evaluate_run`'s dict (the appearance
    metric under the run's envmap and relit; the scored views shown when it wrote them
    inside ``out``), or its ``appearance`` scores alone. ``extra_timings``: more ``name_s`` seconds for the timings table (relight, evaluation);
    ``about``: what went in (name -> text), listed at the top; ``credit``: the photos'
    attribution, shown under them (CC BY photos must carry it wherever they are shown)."""
    from ..assets.photos import image_files

    out, result = Path(out), Path(result)
    photos = image_files(Path(photos_dir))
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>mitexture demo</title>",
        "<style>body{font-family:sans-serif;margin:24px;max-width:1100px}"
        "figure{display:inline-block;margin:4px;text-align:center}"
        "figcaption{font-size:12px;color:#555}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px;text-align:right}</style>",
        "</head><body><h1>mitexture: texture transfer demo</h1>",
        "<p>Casual photos of an object are transferred onto a different mesh with the default "
        "<b>tiny</b> backend: a small denoiser trained from scratch on the photos, "
        "score-distilled into the mesh's albedo, roughness and metallic maps (PGSD). No "
        "pretrained weights are involved.</p>",
    ]
    if about:
        parts.append("<table>")
        parts += [
            f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
            f"<td style='text-align:left'>{html.escape(str(v))}</td></tr>"
            for k, v in about.items()
        ]
        parts.append("</table>")
    parts += ["<h2>Inputs</h2>", "".join(_img(p, out, 160, p.name) for p in photos)]
    if credit:
        parts.append(f"<p class='credit' style='font-size:12px'>{html.escape(credit)}</p>")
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
    maps = [result / "textures" / f"{k}.png" for k in MAPS]
    if any(m.is_file() for m in maps):
        parts += [
            "<h3>Texture maps</h3>",
            "".join(_img(m, out, 256, m.stem) for m in maps if m.is_file()),
        ]
    if relight_dir is not None and Path(relight_dir).is_dir():
        relight_dir = Path(relight_dir)
        parts.append("<h2>Relit under a second envmap</h2>")
        # each envmap's views in the standard order, then any others (relight --views N)
        order = {v: i for i, v in enumerate(VIEWS)}
        imgs = sorted(
            (p for p in relight_dir.rglob("*.png") if "contact" not in p.name),
            key=lambda p: (p.parent.as_posix(), order.get(p.stem, len(order)), p.stem),
        )
        for folder in dict.fromkeys(p.parent for p in imgs):
            parts.append(f"<h3>{html.escape(folder.name)}</h3>")
            parts.append("".join(_img(p, out, 240, p.stem) for p in imgs if p.parent == folder))
        gif = relight_dir / "turntable.gif"
        if gif.is_file():
            parts += ["<h3>Turntable</h3>", _img(gif, out, 320)]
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
    if evaluation:
        parts += _evaluation_section(evaluation, out)
    t = {**metrics.get("timings", {}), **(extra_timings or {})}
    rows = "".join(
        f"<tr><td style='text-align:left'>{html.escape(k)}</td><td>{v:.1f}</td></tr>"
        for k, v in t.items()
        if isinstance(v, (int, float)) and k.endswith("_s")
    )
    parts += ["<h2>Timings (seconds)</h2><table>", rows, "</table></body></html>"]
    path = out / "report.html"
    from ..files import write_bytes

    write_bytes(path, "\n".join(parts).encode())
    return path
