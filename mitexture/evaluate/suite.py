"""The whole evaluation of one result: appearance, CLIP similarity and relighting.

``evaluate_run`` is the one evaluation of a result folder: ``mitexture evaluate``, the sweep
and the demo call it. It renders through the result's own renderer
(:meth:`~mitexture.pipeline.result.Result.renderer`: the run's path depth, filter, variant,
envmap scale and rotation), so a result is scored as it was made. For the run's own envmap,
for the **relight envmap** and for every extra envmap it renders the 4 standard views once,
exposed to the photos (``appearance``: each texture's linear renders scaled to the photos'
median luminance, so an envmap's absolute brightness does not enter the score), and scores
those same renders with the offline appearance metric and, when a CLIP model is at hand,
with the paper's CLIP image-feature similarity (``clip``). Under another envmap the photos
stay the reference (they were taken under their own light), and the appearance ratios
divide by baselines rendered under that same envmap.

The relight envmap is the one light every result is also scored under, so that a texture
that only works under the light it was made under shows (its scores go in ``relit``): a
named file, or by default the bundled soft sky (``scenes/envmaps/mud_road_puresky.hdr``),
or the bundled studio when the run was lit by that sky itself.

Every input (result folder, photos, envmaps, the CLIP model when one is asked for) is loaded
and checked before the first render, so a bad one fails in seconds with one line.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..errors import MitextureError
from .clip import DEFAULT_CLIP, ClipEmbedder, clip_on_disk, how_to_get, load_clip

__all__ = [
    "DEFAULT_CLIP",
    "RELIT",
    "default_relight_envmap",
    "evaluate_run",
    "flat_scores",
    "view_names",
]

_OFF = ("", "none", "off", "false", "no")
RELIT = "relit"
"""The key of the relight envmap's scores (in the evaluation and ``relit.*`` in flat scores)."""
RELIGHT_SKY = "mud_road_puresky"
RELIGHT_ELSE = "studio_small_03"
"""The bundled envmaps (:data:`mitexture.scenes.ENVMAPS`) a result is relit under by default:
the soft sky, or the studio for a run lit by the sky."""


def view_names() -> list[str]:
    """The standard views' names, in the order renders and per-view scores use."""
    from ..render.camera import STANDARD_VIEWS

    return list(STANDARD_VIEWS)


def _clip_model(clip, notes: list[str]) -> ClipEmbedder | None:
    """The CLIP to use for ``clip`` ("auto", None / "none", a hub id or folder, or a loaded
    ``ClipEmbedder``), or None with a note saying why CLIP is skipped."""
    if isinstance(clip, ClipEmbedder):
        return clip
    if clip is None or str(clip).strip().lower() in _OFF:
        notes.append("CLIP skipped: turned off (clip none)")
        return None
    spec = str(clip).strip()
    if spec.lower() == "auto":
        # only weights already on this machine: an evaluation never waits on a download
        folder = clip_on_disk(DEFAULT_CLIP)
        if folder is None:
            notes.append(
                f"CLIP skipped: no weights for {DEFAULT_CLIP} on disk; {how_to_get(DEFAULT_CLIP)}"
            )
            return None
        try:
            return load_clip(DEFAULT_CLIP, download=False)  # named by its hub id in reports
        except MitextureError as exc:  # a damaged cache should not fail the other metrics
            notes.append(f"CLIP skipped: {exc}")
            return None
    return load_clip(spec)  # asked for by name: missing weights are an error


def _clip_scores(emb: ClipEmbedder | None, photos, views) -> dict | None:
    from .clip import clip_similarity

    if emb is None:
        return None
    t0 = time.perf_counter()
    sim = clip_similarity(photos, views, emb)
    return {
        "model": emb.name,
        "folder": str(emb.folder),
        "similarity": sim["similarity"],
        "per_view": dict(zip(view_names(), sim["per_view"], strict=True)),
        "per_photo": sim["per_photo"],
        "seconds": time.perf_counter() - t0,
    }


def _relight_envmaps(envmaps) -> list[tuple[str, Path, Any]]:
    """(key, path, array) for each extra envmap, all loaded (and so checked) up front."""
    from ..assets.envmap import load_envmap

    out: list[tuple[str, Path, Any]] = []
    seen: dict[str, Path] = {}
    for e in envmaps:
        path = Path(e)
        if path.stem == RELIT:
            raise MitextureError(
                f"envmap {path}: the name {RELIT!r} keys the relight envmap's scores: rename "
                "the file (or pass it as --relight-envmap)"
            )
        if path.stem in seen:
            raise MitextureError(
                f"envmaps {seen[path.stem]} and {path} share the name {path.stem!r}, which "
                "keys their scores: rename one"
            )
        seen[path.stem] = path
        out.append((path.stem, path, load_envmap(path)))
    return out


def _coarse_light(env, h: int = 8, w: int = 16):
    """An envmap averaged onto an h x w grid and divided by its mean: its light's shape,
    whatever its resolution or brightness."""
    import numpy as np

    env = np.asarray(env, np.float64)[..., :3]
    rows = (np.arange(h) * env.shape[0]) // h
    cols = (np.arange(w) * env.shape[1]) // w
    sums = np.add.reduceat(np.add.reduceat(env, rows, axis=0), cols, axis=1)
    counts = np.outer(np.diff([*rows, env.shape[0]]), np.diff([*cols, env.shape[1]]))
    grid = sums / counts[..., None]
    return grid / max(float(grid.mean()), 1e-12)


def same_light(a, b, tol: float = 0.05) -> bool:
    """Whether envmaps ``a`` and ``b`` are one light up to resolution and brightness (mean
    absolute difference of their normalised 8 x 16 averages below ``tol``)."""
    import numpy as np

    return float(np.mean(np.abs(_coarse_light(a) - _coarse_light(b)))) < tol


def default_relight_envmap(own_envmap) -> Path | None:
    """The bundled envmap a result lit by ``own_envmap`` (H, W, 3) is relit under when none
    is named: the soft sky (:data:`RELIGHT_SKY`), or the studio (:data:`RELIGHT_ELSE`) when
    the run's light is that sky (at any resolution or brightness). None when the bundled
    ``scenes/`` folder is absent (it ships with a clone, not with a wheel)."""
    from ..assets.envmap import load_envmap
    from ..scenes import ENVMAPS, ROOT

    sky, other = ROOT / ENVMAPS[RELIGHT_SKY], ROOT / ENVMAPS[RELIGHT_ELSE]
    if not (sky.is_file() and other.is_file()):
        return None
    return other if same_light(own_envmap, load_envmap(sky)) else sky


def _relit_envmap(spec, own_env, notes: list[str]) -> tuple[Path, Any] | None:
    """(path, array) of the relight envmap ``spec`` ("auto", None / "none", or a file),
    loaded and so checked up front; None, with a note saying why, when there is none."""
    from ..assets.envmap import load_envmap

    if spec is None or str(spec).strip().lower() in _OFF:
        notes.append("relit scores skipped: turned off (relight envmap none)")
        return None
    if str(spec).strip().lower() == "auto":
        path = default_relight_envmap(own_env)
        if path is None:
            notes.append(
                "relit scores skipped: no bundled envmap (scenes/ ships with a clone of the "
                "repository); pass --relight-envmap FILE"
            )
            return None
    else:
        path = Path(spec)
    try:
        return path, load_envmap(path)
    except MitextureError as exc:
        raise MitextureError(f"relight envmap: {exc}") from None


def _write_views(views_dir: Path, label: str, views) -> list[str]:
    """Save the scored (exposed) views as ``views_dir/label/<view>.png``; their paths."""
    from ..display import save_picture

    return [
        str(save_picture(Path(views_dir) / label / f"{name}.png", image))
        for name, (image, _) in zip(view_names(), views, strict=True)
    ]


def evaluate_run(
    result_dir,
    images_dir,
    *,
    masks_dir=None,
    envmaps=(),
    relight_envmap="auto",
    clip="auto",
    res: int = 256,
    spp: int = 64,
    views_dir=None,
    progress: bool = False,
) -> dict:
    """Evaluate the result folder ``result_dir`` against the photos in ``images_dir``.

    ``masks_dir``: the photos' masks when they have no alpha (as ``load_photos`` takes them).
    The run's own envmap (``RESULT/envmap.*``, with the run's scale and rotation) is always
    scored. ``relight_envmap``: the second light every result is scored under (scale 1, no
    rotation; its brightness does not matter, the views are exposed to the photos): a file,
    "auto" (:func:`default_relight_envmap`; a note when there is none) or None / "none".
    ``envmaps``: more envmaps (.hdr / .exr) to relight and score the result under, keyed by
    file stem. ``clip``: "auto" uses ``DEFAULT_CLIP`` when its weights are already on disk
    (HF cache) and skips CLIP with a note otherwise; None or "none" skips it; any other
    string (hub id or folder) is required, and missing weights raise MitextureError.
    ``res`` / ``spp``: the standard views' size and samples. ``views_dir``: when given, the
    scored views (exposed, as the metrics saw them) are written there once everything is
    scored, as ``own/``, ``relit/`` and ``relight/<stem>/`` ``<view>.png``, and each
    appearance dict lists its files under ``views``.

    Returns ``{"appearance": the appearance scores under the own envmap (the keys of
    ``evaluate_appearance``, plus ``result``, ``images`` and ``envmap`` paths and
    ``envmap_source``, the file the run was given), "clip": {"model",
    "similarity", "per_view": {view: cos}, ...} or None, "relit": {"envmap": path,
    "appearance": {...}, "clip": {...} or None} or None, "relight": {envmap stem: the same},
    "notes": [str]}``.
    """
    from tqdm import tqdm

    from ..assets.envmap import load_envmap
    from ..assets.photos import load_photos
    from ..pipeline.result import load_result
    from .appearance import AppearanceScorer

    result_dir = Path(result_dir)
    notes: list[str] = []
    result = load_result(result_dir)
    maps = result.maps()
    own = result.envmap_path
    own_env = load_envmap(own)
    photos = load_photos(images_dir, masks_dir)
    notes.extend(f"mask: {w}" for w in photos.warnings)
    relit_env = _relit_envmap(relight_envmap, own_env, notes)
    extra = _relight_envmaps(envmaps)
    emb = _clip_model(clip, notes)

    n_envmaps = 1 + (relit_env is not None) + len(extra)
    bar = tqdm(total=n_envmaps, desc="evaluate", unit="envmap", disable=not progress)
    tex_res = maps["albedo"].shape[:2]
    scorer = AppearanceScorer(
        result.mesh,
        photos,
        own_env,
        texture_res=tex_res,
        renderer=result.renderer(own_env, texture_res=tex_res),
    )

    scored: list[tuple[str, dict, list]] = []  # (views label, appearance, views)

    def score(envmap_path: Path, label: str) -> tuple[dict, dict | None]:
        t0 = time.perf_counter()
        # once, exposed to the photos, for both metrics
        views, k = scorer.render_exposed(maps, res=res, spp=spp)
        app = scorer.score(maps, res=res, spp=spp, views=views, exposure=k)
        app["seconds"] = time.perf_counter() - t0
        app.update(result=str(result_dir), images=str(images_dir), envmap=str(envmap_path))
        clip_scores = _clip_scores(emb, photos, views)
        scored.append((label, app, views))
        bar.update()
        return app, clip_scores

    def relit_under(path: Path, env, label: str) -> dict:
        scorer.set_envmap(env, scale=1.0, rotation_deg=0.0)  # as `mitexture relight` does
        app, clip_scores = score(path, label)
        return {"envmap": str(path), "appearance": app, "clip": clip_scores}

    appearance, clip_own = score(own, "own")
    # the file the run was given (the result keeps a copy named envmap.*): reports name it
    appearance["envmap_source"] = str(result.inputs.get("envmap") or own)
    relit = relit_under(*relit_env, RELIT) if relit_env is not None else None
    relight = {key: relit_under(path, env, f"relight/{key}") for key, path, env in extra}
    bar.close()
    if views_dir is not None:  # only once every envmap is scored: a failure writes nothing
        for label, app, views in scored:
            app["views"] = _write_views(Path(views_dir), label, views)
    return {
        "appearance": appearance,
        "clip": clip_own,
        RELIT: relit,
        "relight": relight,
        "notes": notes,
    }


_DETAIL_KEYS = ("luminance_detail_ratio", "chroma_detail_ratio")
_APPEARANCE_KEYS = ("colour_ratio", "patch_ratio", *_DETAIL_KEYS, "colour_swd", "patch_swd")
_RELIGHT_KEYS = ("colour_ratio", "patch_ratio")
_RELIT_KEYS = (*_RELIGHT_KEYS, *_DETAIL_KEYS)


def flat_scores(ev: dict) -> dict[str, float]:
    """The numeric columns of one evaluation (``evaluate_run``'s dict) for a CSV row.

    Under the run's own envmap: ``colour_ratio``, ``patch_ratio``, ``luminance_detail_ratio``,
    ``chroma_detail_ratio``, ``colour_swd``, ``patch_swd``, ``block_colour_ratio`` and
    ``block_patch_ratio`` (the block-copy baseline's ratios), those present;
    ``clip_similarity`` when CLIP ran. Under the relight envmap: ``relit.colour_ratio``,
    ``relit.patch_ratio``, ``relit.luminance_detail_ratio``, ``relit.chroma_detail_ratio``
    and ``relit.clip_similarity`` (when CLIP ran). Per extra envmap ``<stem>.colour_ratio``,
    ``<stem>.patch_ratio`` and ``<stem>.clip_similarity`` (when CLIP ran).
    """
    out: dict[str, float] = {}
    app = ev.get("appearance") or {}
    for k in _APPEARANCE_KEYS:
        if k in app:
            out[k] = float(app[k])
    block = app.get("baseline_block_copy") or {}
    for k in _RELIGHT_KEYS:
        if k in block:
            out[f"block_{k}"] = float(block[k])
    if ev.get("clip"):
        out["clip_similarity"] = float(ev["clip"]["similarity"])
    relit = ev.get(RELIT) or {}
    for k in _RELIT_KEYS:
        if k in (relit.get("appearance") or {}):
            out[f"{RELIT}.{k}"] = float(relit["appearance"][k])
    if relit.get("clip"):
        out[f"{RELIT}.clip_similarity"] = float(relit["clip"]["similarity"])
    for stem, r in (ev.get("relight") or {}).items():
        rapp = r.get("appearance") or {}
        for k in _RELIGHT_KEYS:
            if k in rapp:
                out[f"{stem}.{k}"] = float(rapp[k])
        if r.get("clip"):
            out[f"{stem}.clip_similarity"] = float(r["clip"]["similarity"])
    return out
