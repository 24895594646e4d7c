"""``mitexture evaluate RESULT --images DIR [--relight-envmap E] [--envmap E ...] [--clip MODEL]
[--out FILE]``.

Runs :func:`mitexture.evaluate.suite.evaluate_run`, prints one table row per envmap (the
run's own first, then the relight envmap, then each extra envmap) and writes every number to
a JSON file (``RESULT/evaluation.json`` unless ``--out``), atomically and only once everything
is scored, with the scored views (exposed to the photos) beside it in ``<name>_views/``.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import MitextureError

LEGEND = (
    "every texture's renders are exposed to the photos (scaled to their median luminance), "
    "so an envmap's brightness does not count; 'relit': the relight envmap, a light the "
    "texture was not made under. "
    "ratios: sliced Wasserstein distance to the photos (colours; 7x7 patches) divided by that "
    "of a flat mean-colour texture under the same light: < 1 beats one colour; 'block copy' "
    "tiles blocks of a photo into the texture (a naive copy). "
    "detail: the renders' mean |Laplacian| of luminance / opponent chroma over the photos' "
    "(1 = the photos' fine detail; chroma far above luminance = colour grain). "
    "CLIP: mean cosine similarity of the photos' and the 4 views' CLIP image features."
)


def _out_path(args) -> Path:
    out = Path(args.out) if args.out else Path(args.result) / "evaluation.json"
    if out.is_dir():
        raise MitextureError(f"--out {out} is a folder; give a file name such as {out}/eval.json")
    return out


def views_dir_for(out: Path) -> Path:
    """Where the scored views of the evaluation written to ``out`` go: ``<stem>_views/``
    beside it (``RESULT/evaluation_views/`` for the default)."""
    return out.with_name(f"{out.stem}_views")


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    value = float(value)
    return "nan" if math.isnan(value) else f"{value:.{digits}f}"


def format_table(ev: dict) -> str:
    """The evaluation ``ev`` (``evaluate_run``'s dict) as a small fixed-width text table."""
    app = ev["appearance"]
    own = Path(app.get("envmap_source") or app["envmap"]).name
    rows = [(f"{own} (own)", app, ev.get("clip"))]
    relit = ev.get("relit")
    if relit:
        rows.append((f"{Path(relit['envmap']).name} (relit)", relit["appearance"], relit["clip"]))
    rows += [
        (Path(r["envmap"]).name, r["appearance"], r.get("clip")) for r in ev["relight"].values()
    ]
    width = max(12, *(len(name) for name, _, _ in rows))
    head = (
        f"{'envmap':<{width}}  {'colour':>7} {'patch':>7} {'detail':>13} {'CLIP':>7}   "
        "block copy: colour  patch"
    )
    lines = [head]
    for name, a, c in rows:
        block = a.get("baseline_block_copy") or {}
        det = (
            f"{_fmt(a.get('luminance_detail_ratio'), 2)} / {_fmt(a.get('chroma_detail_ratio'), 2)}"
        )
        lines.append(
            f"{name:<{width}}  {_fmt(a.get('colour_ratio')):>7} {_fmt(a.get('patch_ratio')):>7} "
            f"{det:>13} {_fmt(c['similarity'] if c else None, 4):>7}   "
            f"{'':>11}{_fmt(block.get('colour_ratio')):>7} {_fmt(block.get('patch_ratio')):>6}"
        )
    return "\n".join(lines)


def run_evaluate(args) -> int:
    """The ``evaluate`` command: score ``args.result`` against ``args.images`` (see the
    module docstring); returns the exit status. Any bad input is a one-line MitextureError
    raised before anything is written."""
    from ..files import write_json
    from .suite import evaluate_run

    out = _out_path(args)
    ev = evaluate_run(
        args.result,
        args.images,
        masks_dir=args.masks,
        envmaps=list(args.envmap or []),
        relight_envmap=args.relight_envmap,
        # the CLI's default (no --clip) is the default model when its weights are on disk
        clip="auto" if args.clip is None else args.clip,
        res=args.res,
        spp=args.spp,
        views_dir=views_dir_for(out),
        progress=True,
    )
    app = ev["appearance"]
    print(
        f"{args.result}: {app['n_photos']} photos vs the 4 standard views "
        f"({app['res']} px, {app['spp']} spp)"
    )
    print(format_table(ev))
    if ev.get("clip"):
        print(f"CLIP model: {ev['clip']['model']}")
    print(LEGEND)
    for note in ev["notes"]:
        print(f"note: {note}")
    write_json(out, ev)
    print(f"wrote {out} (the scored views in {views_dir_for(out)})")
    return 0
