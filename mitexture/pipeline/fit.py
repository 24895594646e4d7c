"""``mitexture fit``: recover albedo, roughness and metallic maps from calibrated views.

Photometric multi-view optimisation: each step renders ``optim.batch`` training views with
the current maps (``Renderer.render_drjit``), compares them with the photos in sRGB space
(coverage-premultiplied, so silhouette pixels compare like with like), adds light TV priors
on roughness and metallic, and takes an Adam step on the texture's parameters. The step is
one Dr.Jit objective for every texture (``fit_drjit.FitObjective``); a torch texture's maps
cross the bridge into it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..config import FitConfig
from .fit_views import FitViews, resample_targets
from .run_template import RunTemplate


def premultiplied_targets(images: np.ndarray, saturated: np.ndarray | None = None):
    """(N, H, W, 4) straight-alpha linear images -> torch (N, H, W, 4) premultiplied.

    ``saturated`` ((N, H, W, 3) bool, :attr:`~mitexture.assets.views.Views.saturated`): the
    colour channels the files clipped. Where any covered pixel has one, three channels
    follow the four, (N, H, W, 7): each colour channel's clipped coverage, ``saturated *
    alpha``, premultiplied like the colour so that :func:`resample_targets` mixes it with
    the same weights (its ratio to the coverage is the share of the pixel's covered area
    that was clipped; :class:`~mitexture.pipeline.fit_drjit.PhotometricTarget` reads it).
    Without clipped pixels the targets are the four channels, as before.
    """
    import torch

    t = torch.from_numpy(np.ascontiguousarray(images, np.float32)).clone()
    t[..., :3] *= t[..., 3:4]
    if saturated is None:
        return t
    sat = np.asarray(saturated, bool)
    if sat.shape != t.shape[:-1] + (3,):
        raise ValueError(f"saturated {sat.shape} does not match the images {tuple(t.shape)}")
    clipped = torch.from_numpy(sat.astype(np.float32)) * t[..., 3:4]
    if not bool((clipped > 0).any()):
        return t
    return torch.cat([t, clipped], dim=-1)


def clipped_share(targets) -> float:
    """The share of the covered colour channels of ``targets`` (:func:`premultiplied_targets`,
    resampled or not) that are clipped, in part or whole: 0 for four-channel targets."""
    from ..tensors import to_numpy

    t = np.asarray(to_numpy(targets))
    if t.shape[-1] < 7:
        return 0.0
    covered = t[..., 3] > 0
    return float((t[..., 4:7][covered] > 0).mean()) if covered.any() else 0.0


def fit_textures(renderer, cameras, targets, cfg: FitConfig, *, mesh=None, progress=True):
    """Fit a fresh texture to ``targets`` (premultiplied (N, H, W, 4)) seen from ``cameras``;
    returns the Trainer (its ``final_texture()`` is the result). For scripts and tests; the
    ``fit`` command adds the result folder, checkpoints and resume around the same loop."""
    trainer, objective, _ = make_fit(cfg, renderer, cameras, targets, mesh)
    trainer.run(objective, progress=progress)
    return trainer


def make_fit(cfg: FitConfig, renderer, cameras, targets, mesh=None):
    """(Trainer, objective, texel_lod): a fresh texture for ``cameras``' views (its
    ``detail_skip`` measured from them, see :func:`measured_detail_skip`; ``mesh`` None: the
    renderer's), its Trainer and fit's step for it (:func:`make_objective`)."""
    from ..texture import make_texture

    skip, lod = measured_detail_skip(cfg, mesh if mesh is not None else renderer.mesh, cameras)
    texture = make_texture(cfg, renderer.device, mesh=mesh, detail_skip=skip, backend=BACKEND)
    trainer = make_trainer(cfg, texture)
    return trainer, make_objective(cfg, renderer, texture, cameras, targets), lod


BACKEND = "drjit"
"""The texture backend fit asks for: the bitmap pyramid in Dr.Jit, whose levels, clamp and
Adam stay beside the loss (no torch pass in the step). A kind without a Dr.Jit form (the
hash-grid field, the grey-detail pyramid of ``texture.chroma_skip``) comes as a torch module
and its maps cross the bridge into the same step."""


def make_objective(cfg: FitConfig, renderer, texture, cameras, targets):
    """The fit step for ``texture``, whatever side of the bridge its maps live on (its
    ``backend``, :class:`~mitexture.texture.protocol.Texture`): one Dr.Jit objective,
    :class:`~mitexture.pipeline.fit_drjit.FitObjective`, whose loss reaches a torch
    texture's parameters through ``dr.wrap``."""
    from .fit_drjit import FitObjective

    return FitObjective(cfg, renderer, texture, cameras, targets)


def measured_detail_skip(cfg: FitConfig, mesh, cameras) -> tuple[int | None, float]:
    """``texture.detail_skip`` ``auto`` resolved from the training views' texel footprint
    (:mod:`~mitexture.texture.footprint`): (levels to leave out, measured mip level). None
    and NaN when the configuration names the count itself or uses another texture kind."""
    if cfg.texture.kind != "bitmap" or cfg.texture.detail_skip != "auto":
        return None, float("nan")
    from ..texture.footprint import detail_skip_for, texel_lod

    lod = texel_lod(mesh, cameras, cfg.texture.res)
    return detail_skip_for(lod), lod


def make_trainer(cfg: FitConfig, texture):
    """The Trainer of a fit (its phases, the optim and hashgrid sections)."""
    from .trainer import Trainer

    return Trainer(texture, cfg.optim, hashgrid=cfg.hashgrid, phases=FitViews.phases, name="fit")


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB) of two images in [0, 1], over ``mask`` when given."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        m = np.asarray(mask, bool)
        d = d[m]
    mse = float(d.mean()) if d.size else 0.0
    return float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)


def run_fit(
    views_dir: str | Path,
    mesh_path: str | Path,
    envmap_path: str | Path,
    out: str | Path,
    cfg: FitConfig | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """The whole ``mitexture fit`` command: load inputs, optimise, write the result folder.

    ``cfg`` None: the defaults, or with ``resume`` the run's own configuration (a resumed run
    may change only ``optim.steps``; see :class:`~mitexture.pipeline.run_folder.RunFolder`).
    """
    inputs = {"views": views_dir, "mesh": mesh_path, "envmap": envmap_path}
    run = FitRun(out, cfg, inputs, resume=resume, overwrite=overwrite, progress=progress)
    return run.execute()


class FitRun(RunTemplate):
    """``fit`` in the run template: calibrated views in, their premultiplied targets at
    ``render.res``, the texture's ``detail_skip`` measured from the views (:func:`make_fit`),
    and the training views' PSNR in metrics.json."""

    command = desc = "fit"
    config_type = FitConfig

    def load_inputs(self):
        from ..assets.envmap import load_envmap
        from ..assets.mesh import load_mesh
        from ..assets.views import load_views
        from .run_folder import digest

        self.views = views = load_views(self.inputs["views"])
        mesh = load_mesh(self.inputs["mesh"])
        envmap = load_envmap(self.inputs["envmap"])
        digests = {
            "views": digest(views.images, views.to_world, views.fov_x_deg),
            "mesh": mesh.key,
            "envmap": digest(envmap),
        }
        return mesh, envmap, digests

    def build(self, renderer, mesh):
        from ..render.camera import Camera

        views, cfg = self.views, self.cfg
        targets = premultiplied_targets(views.images, views.saturated)
        self.targets = resample_targets(targets, cfg.render.res)
        h, w = self.targets.shape[1:3]
        self.cameras = [Camera(m, views.fov_x_deg, w, h) for m in views.to_world]
        trainer, objective, self.lod = make_fit(cfg, renderer, self.cameras, self.targets, mesh)
        return trainer, objective

    def metrics(self, renderer, trainer, maps) -> dict:
        from ..tensors import to_numpy

        cameras, spp = self.cameras, max(16, self.cfg.render.spp)
        # how well the maps explain the training views (a few): two independent renders
        # each, so that their Monte Carlo noise is not counted as the maps' error
        train_psnr = []
        for i in np.linspace(0, len(cameras) - 1, min(4, len(cameras))).astype(int):
            pair = [
                renderer.render_image(maps, cameras[i], spp=spp, seed=7 + 2 * i + k) for k in (0, 1)
            ]
            train_psnr.append(psnr_noise_free(*pair, to_numpy(self.targets[i])))
        curve = trainer.curve
        return {
            "final_loss": curve[-1]["loss"] if curve else float("nan"),
            "train_psnr_db": float(np.mean(train_psnr)),
            # e.g. the pyramid's finest level: res / 2**detail_skip
            **trainer.texture.metrics(),
            "texel_lod": self.lod,  # the views' mip level
            "clipped_share": clipped_share(self.targets),  # saturated photo channels
        }


def psnr_noise_free(render_a: np.ndarray, render_b: np.ndarray, target: np.ndarray) -> float:
    """sRGB PSNR over the target's foreground of the noise-free render, estimated from two
    renders with independent samples (premultiplied RGBA).

    A render's squared error is the squared error of its mean plus its Monte Carlo variance,
    which at a fit's spp is the larger part under a few bright lights (st_fagans_interior:
    22 dB at 16 spp, 29 dB at 1024, the same maps). The product of the two renders'
    residuals has the first as its expectation and no variance term. The residuals are
    linear ones weighted by the sRGB slope at the target (the loss's srgb_mse), so that the
    sRGB curve's curvature does not turn noise into error either.
    """
    from .fit_drjit import _srgb_slope

    mask = target[..., 3] > 0.5
    if not mask.any():
        return float("inf")
    t = target[..., :3].astype(np.float64)
    slope = _srgb_slope(np.clip(t, 0, 1))
    res = [slope * (np.minimum(x[..., :3], 1.0) - t) for x in (render_a, render_b)]
    mse = float((res[0] * res[1])[mask].mean())
    return float("inf") if mse <= 0 else 10 * math.log10(1.0 / mse)


def psnr_foreground(render: np.ndarray, target: np.ndarray) -> float:
    """sRGB PSNR over the target's foreground of two premultiplied RGBA images."""
    from ..assets.images import linear_to_srgb

    mask = target[..., 3] > 0.5
    a = linear_to_srgb(np.clip(render[..., :3], 0, 1))
    b = linear_to_srgb(np.clip(target[..., :3], 0, 1))
    return psnr(a, b, mask)
