"""Interactive looks at a finished result: render it on demand under any envmap and rotation.

``relight`` writes files for a fixed list of envmaps; a notebook slider needs one image at a
time, fast. :class:`ResultPreview` loads a result folder once and keeps one
:class:`~mitexture.render.bridge.Renderer`: a new envmap, rotation or scale only updates scene
parameters (no rebuild), so after the first render (kernel compilation) each image costs one
Monte Carlo render. :func:`render_result` is the one-call form for scripts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import MitextureError
from .result import load_result

__all__ = ["ResultPreview", "envmap_choices", "own_envmap", "render_result"]

ENVMAP_EXTS = (".hdr", ".exr")

EnvmapLike = str | Path | np.ndarray | None
"""An envmap for :meth:`ResultPreview.render`: a .hdr/.exr path, a linear (H, W, 3) array,
or None for the result's own copy."""


def own_envmap(result_dir: str | Path) -> Path:
    """The envmap a result folder carries (``envmap.hdr`` or ``envmap.exr``)."""
    return load_result(result_dir).envmap_path


class ResultPreview:
    """A result folder (from ``transfer`` or ``fit``) loaded once and rendered on demand."""

    def __init__(self, result_dir: str | Path, *, variant: str | None = None):
        """``variant`` defaults to the run's ``render.variant``."""
        self.result_dir = Path(result_dir)
        self.result = load_result(self.result_dir)
        self.mesh, self.maps = self.result.mesh, self.result.maps()
        self.variant = variant or self.result.config.render.variant
        self.default_scale = float(self.result.config.envmap.scale)
        self._envmaps: dict[str, np.ndarray] = {}
        self._renderer = None
        self._current_env: np.ndarray | None = None  # the image the renderer holds now

    # -- envmaps ---------------------------------------------------------------------------
    def _envmap(self, envmap: EnvmapLike) -> np.ndarray:
        """The linear (H, W, 3) array of ``envmap``; files are read once and kept, so the
        same file gives the same array object."""
        from ..assets.envmap import load_envmap

        if isinstance(envmap, np.ndarray):
            return envmap
        path = self.result.envmap_path if envmap is None else Path(envmap)
        key = str(path.resolve())
        if key not in self._envmaps:
            self._envmaps[key] = load_envmap(path)
        return self._envmaps[key]

    def _renderer_for(self, envmap: EnvmapLike, scale: float, rotation_deg: float):
        env = self._envmap(envmap)
        if self._renderer is None:
            self._renderer = self.result.renderer(
                env, texture_res=tuple(self.maps["albedo"].shape[:2]), variant=self.variant
            )
            self._renderer.set_envmap(scale=scale, rotation_deg=rotation_deg)
        else:
            # the image is uploaded (and its sampling distribution rebuilt) only when the
            # envmap is another one; scale and rotation are cheap parameter updates. Holding
            # the array keeps the identity test sound (no recycled object ids).
            new_image = env if env is not self._current_env else None
            self._renderer.set_envmap(new_image, scale=scale, rotation_deg=rotation_deg)
        self._current_env = env
        return self._renderer

    # -- rendering -------------------------------------------------------------------------
    def camera(self, view: str | float = "left_front", *, res: int = 256, elevation_deg=15.0):
        """The camera of ``view``: a standard view's name (left_front, right_front, left_back,
        right_back) or an azimuth in degrees on the same orbit (0 = looking at the front)."""
        from ..render.camera import STANDARD_VIEWS, framing_distance, orbit_camera

        if isinstance(view, str):
            if view not in STANDARD_VIEWS:
                raise MitextureError(
                    f"unknown view {view!r} (use {', '.join(STANDARD_VIEWS)} or an azimuth)"
                )
            azimuth = STANDARD_VIEWS[view]
        else:
            azimuth = float(view)
        dist = framing_distance(self.mesh.radius, 40.0)
        return orbit_camera(azimuth, elevation_deg, dist, self.mesh.center, 40.0, int(res))

    def render_linear(
        self,
        envmap: EnvmapLike = None,
        *,
        rotation_deg: float = 0.0,
        scale: float | None = None,
        res: int = 256,
        spp: int = 16,
        view: str | float = "left_front",
        seed: int = 3,
    ) -> np.ndarray:
        """Premultiplied linear RGBA (res, res, 4) float32 render (see :meth:`render`)."""
        scale = self.default_scale if scale is None else float(scale)
        r = self._renderer_for(envmap, scale, float(rotation_deg))
        return r.render_image(self.maps, self.camera(view, res=res), spp=int(spp), seed=int(seed))

    def render(
        self,
        envmap: EnvmapLike = None,
        *,
        rotation_deg: float = 0.0,
        scale: float | None = None,
        res: int = 256,
        spp: int = 16,
        view: str | float = "left_front",
        seed: int = 3,
    ) -> np.ndarray:
        """The result rendered under ``envmap`` (default: its own) rotated by
        ``rotation_deg`` about +Y and scaled by ``scale`` (default: the run's
        ``envmap.scale``), seen from ``view`` (see :meth:`camera`): a (res, res, 3) uint8
        sRGB image over white, as ``relight`` writes them."""
        from ..display import to_display, to_uint8

        rgba = self.render_linear(
            envmap,
            rotation_deg=rotation_deg,
            scale=scale,
            res=res,
            spp=spp,
            view=view,
            seed=seed,
        )
        return to_uint8(to_display(rgba))


_PREVIEWS: dict[tuple, ResultPreview] = {}


def render_result(
    result_dir: str | Path,
    envmap: EnvmapLike = None,
    rotation_deg: float = 0.0,
    scale: float | None = None,
    res: int = 256,
    spp: int = 16,
    view: str | float = "left_front",
) -> np.ndarray:
    """One render of a result folder as (res, res, 3) uint8 sRGB over white
    (:meth:`ResultPreview.render`). The loaded result and its renderer are kept between
    calls, so a loop over rotations or envmaps pays the set-up once; a result folder written
    again (a newer ``metrics.json``) is loaded anew."""
    result_dir = Path(result_dir).resolve()
    metrics = result_dir / "metrics.json"
    stamp = metrics.stat().st_mtime_ns if metrics.is_file() else None
    key = (str(result_dir), stamp)
    if key not in _PREVIEWS:
        for old in [k for k in _PREVIEWS if k[0] == key[0]]:
            del _PREVIEWS[old]
        _PREVIEWS[key] = ResultPreview(result_dir)
    return _PREVIEWS[key].render(
        envmap, rotation_deg=rotation_deg, scale=scale, res=res, spp=spp, view=view
    )


def envmap_choices(
    result_dir: str | Path, hdri_dirs: list[str | Path] | tuple = (), *, normalize: bool = True
) -> dict[str, Path | np.ndarray]:
    """Named envmaps to relight a result with: the run's own (as the run used it), the
    built-in studio light, the demo's procedural sky (a small sun 40 degrees up: rotating it
    visibly moves the shading), then every .hdr/.exr in those of ``hdri_dirs`` that exist
    (by file stem).

    With ``normalize`` every choice but the run's own is scaled to mean luminance 1 (the
    studio light's level, transfer's default lighting): HDRIs differ in exposure by orders of
    magnitude, and a dropdown that jumps from black to blown-out compares nothing.
    """
    from ..assets.envmap import load_envmap, normalize_envmap, studio_envmap
    from ..assets.sky import procedural_sky

    choices: dict[str, Path | np.ndarray] = {}
    try:
        choices["the run's own"] = own_envmap(result_dir)
    except MitextureError:
        pass  # a checkpoint-only folder: the other choices still work
    others: dict[str, Path | np.ndarray] = {
        "studio (built-in)": studio_envmap(256),
        "sky (demo)": procedural_sky(256),
    }
    for folder in hdri_dirs:
        folder = Path(folder)
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                if p.suffix.lower() in ENVMAP_EXTS:
                    others[p.stem] = p
    for name, env in others.items():
        if normalize:
            env = normalize_envmap(env if isinstance(env, np.ndarray) else load_envmap(env))
        choices[name] = env
    return choices
