"""``fit``'s step, on Dr.Jit's side of the bridge: the render, the photometric loss and the
material priors as Dr.Jit expressions, its backward Dr.Jit's AD, for every texture.

A texture whose ``backend`` is ``drjit`` (the bitmap pyramid,
:class:`~mitexture.texture.drjit_bitmap.DrJitBitmapTexture`) hands the step Dr.Jit maps and
takes their gradients back itself (``maps()``, ``backward()``), so the step's render, loss,
adjoint and Adam update are all Dr.Jit kernels. A torch texture (the hash-grid field, the
grey-detail pyramid of ``texture.chroma_skip``, a registered torch module) is brought
across the bridge by :class:`TorchMaps`: its maps enter Dr.Jit through ``dr.wrap``
(zero-copy on the CPU) and the same ``dr.backward`` carries the loss's gradient on into
its torch parameters, which its own torch Adam then steps. Call after
``mitexture.render.init()``.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..assets.images import _SRGB_ENCODE_T as _SRGB_T
from ..texture.drjit_ops import linear_to_srgb
from .fit_views import FitViews


def _srgb_slope(x: np.ndarray, floor: float = 0.02) -> np.ndarray:
    """d sRGB(x) / dx at ``max(x, floor)``: how much a linear error shows once encoded."""
    x = np.maximum(x, floor)
    return np.where(x <= _SRGB_T, 12.92, (1.055 / 2.4) * x ** (1.0 / 2.4 - 1.0)).astype(np.float32)


CLIPPED_MODES = ("lower_bound", "ignore", "target")
"""How the loss reads a clipped target channel (``optim.clipped``): as a lower bound (no
error while the render is at or above it), not at all, or as the value it shows."""


class PhotometricTarget:
    """One premultiplied linear (H, W, 4) view as the flat Dr.Jit arrays the loss reads.

    A (H, W, 7) view (:func:`~mitexture.pipeline.fit.premultiplied_targets` of clipped
    files) carries each colour channel's clipped coverage after the four. A channel with
    clipped coverage above 0 is a lower bound: the file's maximum code says "at least this
    bright", and a pixel that mixes clipped and unclipped area (resampled) is a lower bound
    of the true mix too, however small the clipped share. ``clipped`` (``optim.clipped``,
    :data:`CLIPPED_MODES`): ``lower_bound`` marks those channels in :attr:`lower` for the
    one-sided error; ``ignore`` leaves them out of the loss; ``target`` compares them as
    exact values (the loss of a four-channel view)."""

    def __init__(self, image: np.ndarray, clipped: str = "lower_bound"):
        if clipped not in CLIPPED_MODES:
            raise ValueError(f"clipped must be one of {CLIPPED_MODES}, not {clipped!r}")
        img = np.asarray(image, np.float32)
        if img.ndim != 3 or img.shape[-1] not in (4, 7):
            raise ValueError(f"a target is (H, W, 4) or (H, W, 7), not {img.shape}")
        clip = img[..., 4:]
        img = np.ascontiguousarray(img[..., :4])
        self.shape = img.shape
        self.value = mi.Float(img.ravel())
        slope = _srgb_slope(img)
        slope[..., 3] = 0.0  # the loss is over colour; coverage only decides where
        self.slope = mi.Float(slope.ravel())
        covered = np.repeat(img[..., 3:4] > 0, 4, axis=-1)
        covered[..., 3] = False
        self.covered = mi.Bool(covered.ravel())
        colour = np.tile(np.array([1, 1, 1, 0], bool), img.shape[0] * img.shape[1])
        hit = np.zeros(img.shape, bool)
        if clip.size and clipped != "target":
            hit[..., :3] = clip > 0
        self.lower = None
        """Channels whose error is one-sided (``mi.Bool``), None where there are none: the
        loss is then the same expression as for an unclipped view."""
        if hit.any() and clipped == "lower_bound":
            self.lower = mi.Bool(hit.ravel())
        elif hit.any():  # ignore
            colour &= ~hit.ravel()
        self.colour = mi.Bool(colour)


def photometric_loss(render, target: PhotometricTarget, kind: str = "srgb_mse"):
    """Loss between a premultiplied linear (H, W, 4) Dr.Jit render and its target over the
    union of the render's and the target's coverage (RGB premultiplied by A), a 1-element
    ``mi.Float``.

    * ``srgb_mse`` (default): squared linear error weighted by the sRGB slope at the target,
      i.e. the sRGB-space MSE to first order. Unlike a loss on sRGB-encoded renders, or an L1,
      its gradient is unbiased under Monte Carlo noise (the render enters linearly and
      Mitsuba decorrelates the primal and adjoint samples), so a few spp per step converge
      to the right maps instead of brighter, rougher ones.
    * ``l1``, ``l2``: on sRGB-encoded values (biased by render noise; for comparison).

    A clipped target channel (``target.lower``) is a lower bound, for every kind: its error
    is zero (and so its gradient) while the render is at or above the target, the kind's
    own error below it. It still counts in the mean, so clipping changes no other pixel's
    weight.
    """
    x = render.array
    n = dr.width(x)
    if n != dr.width(target.value):
        raise ValueError(f"render {tuple(render.shape)} and target {target.shape} differ")
    alpha = dr.gather(mi.Float, dr.detach(x), (dr.arange(mi.UInt32, n) // 4) * 4 + 3)
    mask = target.colour & ((alpha > 0) | target.covered)
    if kind == "srgb_mse":
        diff = x - target.value
    else:
        diff = linear_to_srgb(x) - linear_to_srgb(target.value)
    if target.lower is not None:  # above a lower bound is no error (sRGB is monotonic)
        diff = dr.select(target.lower, dr.minimum(diff, 0.0), diff)
    if kind == "srgb_mse":
        err = dr.square(target.slope * diff)
    else:
        err = dr.abs(diff) if kind == "l1" else dr.square(diff)
    count = dr.maximum(dr.sum(dr.select(mask, 1.0, 0.0)), 1.0)
    return dr.sum(dr.select(mask, err, 0.0)) / count


def material_priors(maps: dict, res: int, oc):
    """``optim``'s TV priors on roughness, metallic and (``tv_albedo``) the albedo (the mean
    absolute difference of neighbouring texels, :func:`mitexture.texture.bitmap.
    total_variation`; the albedo's the mean over its channels) and its metallic prior (the
    mean), for maps at their native size (``DrJitBitmapTexture.maps``; a torch texture's are
    at ``res``), valued as on the written ``res``^2 maps: a 1-element
    ``mi.Float``.

    TV of the bilinear upsampling of an n^2 map is TV(n^2) * n / res where the map is smooth
    (exact along a row, where the upsampling is piecewise linear); the finer the content, the
    more the upsampling's blend of rows cancels, so the native prior is 1.0x (smooth content)
    to 1.9x (texel noise) the written map's (1.16x on content twice the native texel), a
    prior against exactly the noise TV is there for (measured: tests/test_drjit_texture.py).
    A doubling with clamped edges keeps a map's mean, so the metallic prior is exact."""
    from ..texture.drjit_ops import total_variation

    loss = mi.Float(0.0)
    for name, weight in (("roughness", oc.tv_roughness), ("metallic", oc.tv_metallic)):
        if weight > 0:
            n = maps[name].shape[0]
            loss += (weight * n / res) * total_variation(maps[name].array, n, n)
    if oc.tv_albedo > 0:  # the mean of R's, G's and B's, as the torch prior of an RGB map
        a = maps["albedo"]
        n = a.shape[0]
        texels = dr.arange(mi.UInt32, n * a.shape[1]) * 3
        for c in range(3):
            channel = dr.gather(mi.Float, a.array, texels + c)
            loss += (oc.tv_albedo * n / res / 3) * total_variation(channel, n, a.shape[1])
    if oc.metallic_prior > 0:
        loss += oc.metallic_prior * dr.mean(maps["metallic"].array)
    return loss


class TorchMaps:
    """A torch texture's maps on Dr.Jit's side of the bridge, with the Dr.Jit texture's
    ``maps()`` / ``backward()``: :meth:`maps` evaluates the texture's torch maps and brings
    them into Dr.Jit through ``dr.wrap`` (zero-copy on the CPU); a ``dr.backward`` through
    them runs the torch backward of the texture, leaving its parameters' ``.grad`` for its
    torch optimiser, so :meth:`backward` has nothing left to do.

    Only maps that depend on the parameters cross inside the wrapped function (its backward
    is ``torch.autograd.backward`` of every float tensor it returns, which must require
    grad); a map that does not, a constant roughness say, is imported as a constant."""

    def __init__(self, texture):
        import torch

        self.texture = texture
        self._torch = torch
        # the wrapped function needs a differentiable Dr.Jit input for Dr.Jit's AD to
        # record it: a zero that nothing reads
        self._anchor = dr.zeros(mi.Float, 1)
        dr.enable_grad(self._anchor)
        self._across = dr.wrap(source="drjit", target="torch")(self._live_maps)
        self._live: dict = {}

    def _live_maps(self, anchor):
        return self._live

    def maps(self) -> dict:
        """The texture's maps as Dr.Jit tensors, their gradients bound for its parameters."""
        torch = self._torch
        maps = {k: v.to(torch.float32).contiguous() for k, v in self.texture.maps().items()}
        self._live = {k: v for k, v in maps.items() if v.requires_grad}
        out = {k: mi.TensorXf(v) for k, v in maps.items() if not v.requires_grad}
        if self._live:
            out.update(self._across(self._anchor))
        self._live = {}  # the wrapped call keeps its outputs for the backward pass
        return {k: out[k] for k in maps}

    def backward(self) -> None:
        """Nothing: ``dr.backward`` already ran the torch backward into the parameters."""


class FitObjective(FitViews):
    """One fit step for the :class:`~mitexture.pipeline.trainer.Trainer`, for every texture:
    render ``optim.batch`` training views with the current maps (``Renderer.render_drjit``),
    the photometric loss plus the material priors in Dr.Jit, ``dr.backward`` per view (one
    view's graph at a time) into the texture's parameters: the Dr.Jit texture's own, a
    torch texture's across the bridge (:class:`TorchMaps`).
    ``targets``: premultiplied (N, H, W, 4) views, or (N, H, W, 7) with their clipped
    coverage (:func:`~mitexture.pipeline.fit.premultiplied_targets`; torch or numpy)."""

    def __init__(self, cfg, renderer, texture, cameras, targets):
        from ..tensors import to_numpy

        super().__init__(cfg, renderer, texture, cameras)
        clipped = cfg.optim.clipped
        images = np.asarray(to_numpy(targets))
        self.views = [PhotometricTarget(im, clipped) for im in images]
        # each stage's image size (render.res_start): its cameras and the views resampled
        self.stage_views = {1.0: (list(cameras), self.views)}
        for scale, _, _ in cfg.render.stages():
            if scale not in self.stage_views:
                self.stage_views[scale] = scaled_views(cameras, images, scale, clipped)
        # where the step's maps come from and their gradients go
        self.source = texture if texture.backend == "drjit" else TorchMaps(texture)

    def view_loss(self, maps: dict, i: int, seed: int, stage: tuple | None = None):
        """The loss of training view ``i`` under ``maps`` (Dr.Jit tensors, as
        ``DrJitBitmapTexture.maps()`` or :meth:`TorchMaps.maps` give them), its render drawn
        with ``seed`` in ``stage`` (image scale, image spp, adjoint spp, as
        ``FitRenderConfig.stages``; None: the last): the photometric loss plus the
        material priors."""
        oc, res = self.cfg.optim, self.texture.res
        scale, spp, spp_grad = stage or self.cfg.render.stages()[-1]
        cameras, views = self.stage_views[scale]
        img = self.renderer.render_drjit(maps, cameras[i], spp=spp, seed=seed, spp_grad=spp_grad)
        loss = photometric_loss(img, views[i], oc.loss)
        return loss + material_priors(maps, res, oc)

    def compute(self, step: int, timings) -> dict:
        oc = self.cfg.optim
        stage = self.cfg.render.stage_at(step, oc.steps)
        losses = []
        for b in range(oc.batch):
            i, seed = self.view_at(step, b)
            with timings.phase("texture"):
                maps = self.source.maps()
                dr.eval(maps)
            with timings.phase("render"):
                loss = self.view_loss(maps, i, seed, stage)
                dr.schedule(loss)  # evaluated with the adjoint's first kernel
            with timings.phase("backward"):
                dr.backward(loss / oc.batch)
                self.source.backward()
            losses.append(loss)
        # Read only now, when every kernel of the step is launched: reading a loss waits for
        # its kernels, and read before dr.backward it kept Python from tracing the adjoint
        # pass while the primal ran (15-20 ms of a 130 ms step at 256 px, benchmarks/README.md)
        with timings.phase("backward"):
            total = sum(float(loss[0]) for loss in losses) / oc.batch
        return {"step": step, "loss": total}


def scaled_views(cameras, images: np.ndarray, scale: float, clipped: str):
    """(cameras, PhotometricTargets) of a stage whose images are ``scale`` times the views'
    width: the same poses at the smaller size, the targets area-averaged to it
    (:func:`~mitexture.pipeline.fit_views.resample_targets`, exact for premultiplied colour,
    coverage and the clipped coverage)."""
    import dataclasses

    import torch

    from ..tensors import to_numpy
    from .fit_views import resample_targets

    width = max(1, round(images.shape[2] * scale))
    small = to_numpy(resample_targets(torch.from_numpy(np.ascontiguousarray(images)), width))
    h, w = small.shape[1:3]
    cams = [dataclasses.replace(c, width=w, height=h) for c in cameras]
    return cams, [PhotometricTarget(im, clipped) for im in small]
