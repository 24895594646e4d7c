"""The whole evaluation of one result: appearance, CLIP similarity and relighting.

``evaluate_run`` is the one evaluation of a result folder: ``mitexture evaluate``, the sweep
and the demo call it. It renders through the result's own renderer
(:meth:`~mitexture.pipeline.result.Result.renderer`: the run's path depth, filter, variant,
envmap scale and rotation), so a result is scored as it was made. For the run's own envmap
and for every extra envmap it renders the 4 standard views once, and scores those same
renders with the offline appearance metric (``appearance``) and, when a CLIP model is at hand,
with the paper's CLIP image-feature similarity (``clip``). Under an extra envmap the photos
stay the reference (they were taken under their own light), and the appearance ratios
divide by baselines rendered under that same envmap, so the lighting change largely cancels
out of them.

Every input (result folder, photos, envmaps, the CLIP model when one is asked for) is loaded
and checked before the first render, so a bad one fails in seconds with one line.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from ..errors import MitextureError
from .clip import DEFAULT_CLIP, ClipEmbedder, clip_on_disk, how_to_get, load_clip

__all__ = ["DEFAULT_CLIP", "evaluate_run", "flat_scores", "view_names"]

_OFF = ("", "none", "off", "false", "no")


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
        if path.stem in seen:
            raise MitextureError(
                f"envmaps {seen[path.stem]} and {path} share the name {path.stem!r}, which "
                "keys their scores: rename one"
            )
        seen[path.stem] = path
        out.append((path.stem, path, load_envmap(path)))
    return out


def evaluate_run(
    result_dir,
    images_dir,
    *,
    masks_dir=None,
    envmaps=(),
    clip="auto",
    res: int = 256,
    spp: int = 64,
    progress: bool = False,
) -> dict:
    """Evaluate the result folder ``result_dir`` against the photos in ``images_dir``.

    ``masks_dir``: the photos' masks when they have no alpha (as ``load_photos`` takes them).
    ``envmaps``: extra envmaps (.hdr / .exr) to relight and score the result under, used as
    given (scale 1, no rotation); the run's own envmap (``RESULT/envmap.*``, with the run's
    scale and rotation) is always scored. ``clip``: "auto" uses ``DEFAULT_CLIP`` when its
    weights are already on disk (HF cache) and skips CLIP with a note otherwise; None or
    "none" skips it; any other string (hub id or folder) is required, and missing weights
    raise MitextureError. ``res`` / ``spp``: the standard views' size and samples.

    Returns ``{"appearance": the appearance scores under the own envmap (the keys of
    ``evaluate_appearance``, plus ``result``, ``images`` and ``envmap`` paths), "clip": {"model",
    "similarity", "per_view": {view: cos}, ...} or None, "notes": [str], "relight":
    {envmap stem: {"envmap": path, "appearance": {...}, "clip": {...} or None}}}``.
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
    extra = _relight_envmaps(envmaps)
    emb = _clip_model(clip, notes)

    bar = tqdm(total=1 + len(extra), desc="evaluate", unit="envmap", disable=not progress)
    tex_res = maps["albedo"].shape[:2]
    scorer = AppearanceScorer(
        result.mesh,
        photos,
        own_env,
        texture_res=tex_res,
        renderer=result.renderer(own_env, texture_res=tex_res),
    )

    def score(envmap_path: Path) -> tuple[dict, dict | None]:
        t0 = time.perf_counter()
        views = scorer.render(maps, res=res, spp=spp)  # once, for both metrics
        app = scorer.score(maps, res=res, spp=spp, views=views)
        app["seconds"] = time.perf_counter() - t0
        app.update(result=str(result_dir), images=str(images_dir), envmap=str(envmap_path))
        clip_scores = _clip_scores(emb, photos, views)
        bar.update()
        return app, clip_scores

    appearance, clip_own = score(own)
    relight = {}
    for key, path, env in extra:
        scorer.set_envmap(env, scale=1.0, rotation_deg=0.0)  # as `mitexture relight` does
        app, clip_scores = score(path)
        relight[key] = {"envmap": str(path), "appearance": app, "clip": clip_scores}
    bar.close()
    return {"appearance": appearance, "clip": clip_own, "notes": notes, "relight": relight}


_DETAIL_KEYS = ("luminance_detail_ratio", "chroma_detail_ratio")
_APPEARANCE_KEYS = ("colour_ratio", "patch_ratio", *_DETAIL_KEYS, "colour_swd", "patch_swd")
_RELIGHT_KEYS = ("colour_ratio", "patch_ratio")


def flat_scores(ev: dict) -> dict[str, float]:
    """The numeric columns of one evaluation (``evaluate_run``'s dict) for a CSV row.

    ``colour_ratio``, ``patch_ratio``, ``luminance_detail_ratio``, ``chroma_detail_ratio``,
    ``colour_swd``, ``patch_swd``, ``block_colour_ratio`` and ``block_patch_ratio`` (the
    block-copy baseline's ratios), those present;
    ``clip_similarity`` when CLIP ran; per relight envmap ``<stem>.colour_ratio``,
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
    for stem, r in (ev.get("relight") or {}).items():
        rapp = r.get("appearance") or {}
        for k in _RELIGHT_KEYS:
            if k in rapp:
                out[f"{stem}.{k}"] = float(rapp[k])
        if r.get("clip"):
            out[f"{stem}.clip_similarity"] = float(r["clip"]["similarity"])
    return out
