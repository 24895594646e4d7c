"""``fit``'s step on Dr.Jit's side of the bridge: the photometric loss and material priors
as Dr.Jit expressions, for the :class:`~mitexture.texture.drjit_bitmap.DrJitBitmapTexture`.

The same loss as :func:`mitexture.pipeline.fit.photometric_loss` (value and gradient), so
the step's render, loss, adjoint and Adam update are all Dr.Jit kernels. Call after
``mitexture.render.init()``.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .fit_views import FitViews

_SRGB_T = 0.0031308


def _srgb_slope(x: np.ndarray, floor: float = 0.02) -> np.ndarray:
    """d sRGB(x) / dx at ``max(x, floor)`` (:func:`mitexture.pipeline.fit.srgb_slope`)."""
    x = np.maximum(x, floor)
    return np.where(x <= _SRGB_T, 12.92, (1.055 / 2.4) * x ** (1.0 / 2.4 - 1.0)).astype(np.float32)


def _linear_to_srgb(x):
    """Differentiable sRGB encoding of a Dr.Jit array (input clamped to >= 0; finite slope)."""
    x = dr.maximum(x, 0.0)
    high = 1.055 * dr.power(dr.maximum(x, _SRGB_T), 1.0 / 2.4) - 0.055
    return dr.select(x <= _SRGB_T, x * 12.92, high)


class PhotometricTarget:
    """One premultiplied linear (H, W, 4) view as the flat Dr.Jit arrays the loss reads."""

    def __init__(self, image: np.ndarray):
        img = np.ascontiguousarray(image, np.float32)
        self.shape = img.shape
        self.value = mi.Float(img.ravel())
        slope = _srgb_slope(img)
        slope[..., 3] = 0.0  # the loss is over colour; coverage only decides where
        self.slope = mi.Float(slope.ravel())
        covered = np.repeat(img[..., 3:4] > 0, 4, axis=-1)
        covered[..., 3] = False
        self.covered = mi.Bool(covered.ravel())
        self.colour = mi.Bool(np.tile(np.array([1, 1, 1, 0], bool), img.shape[0] * img.shape[1]))


def photometric_loss(render, target: PhotometricTarget, kind: str = "srgb_mse"):
    """:func:`mitexture.pipeline.fit.photometric_loss` on a Dr.Jit (H, W, 4) render: over
    the union of the render's and the target's coverage, a 1-element ``mi.Float``."""
    x = render.array
    n = dr.width(x)
    if n != dr.width(target.value):
        raise ValueError(f"render {tuple(render.shape)} and target {target.shape} differ")
    alpha = dr.gather(mi.Float, dr.detach(x), (dr.arange(mi.UInt32, n) // 4) * 4 + 3)
    mask = target.colour & ((alpha > 0) | target.covered)
    if kind == "srgb_mse":
        err = dr.square(target.slope * (x - target.value))
    else:
        diff = _linear_to_srgb(x) - _linear_to_srgb(target.value)
        err = dr.abs(diff) if kind == "l1" else dr.square(diff)
    count = dr.maximum(dr.sum(dr.select(mask, 1.0, 0.0)), 1.0)
    return dr.sum(dr.select(mask, err, 0.0)) / count


def material_priors(maps: dict, res: int, oc):
    """``optim``'s TV priors on roughness and metallic and its metallic prior, for maps at
    their native size (``DrJitBitmapTexture.maps``), valued as on the written ``res``^2 maps
    (:class:`mitexture.pipeline.fit.FitObjective`'s priors): a 1-element ``mi.Float``.

    TV of the bilinear upsampling of an n^2 map is TV(n^2) * n / res where the map is smooth
    (exact along a row, where the upsampling is piecewise linear); the finer the content, the
    more the upsampling's blend of rows cancels, so the native prior is 1.0x (smooth content)
    to 1.9x (texel noise) the written map's (1.16x on content twice the native texel), a prior against exactly the noise TV is there for
    (measured: tests/test_drjit_texture.py). A doubling with clamped edges keeps a map's
    mean, so the metallic prior is exact."""
    from ..texture.drjit_ops import total_variation

    loss = mi.Float(0.0)
    for name, weight in (("roughness", oc.tv_roughness), ("metallic", oc.tv_metallic)):
        if weight > 0:
            n = maps[name].shape[0]
            loss += (weight * n / res) * total_variation(maps[name].array, n, n)
    if oc.metallic_prior > 0:
        loss += oc.metallic_prior * dr.mean(maps["metallic"].array)
    return loss


class DrJitFitObjective(FitViews):
    """:class:`~mitexture.pipeline.fit.FitObjective` with the Dr.Jit texture: the same
    views in the same order, the same loss and priors, Dr.Jit's AD for the backward.
    ``targets``: premultiplied (N, H, W, 4) views (torch or numpy)."""

    def __init__(self, cfg, renderer, texture, cameras, targets):
        from ..tensors import to_numpy

        super().__init__(cfg, renderer, texture, cameras)
        self.views = [PhotometricTarget(im) for im in np.asarray(to_numpy(targets))]

    def view_loss(self, maps: dict, i: int, seed: int):
        """The loss of training view ``i`` under ``maps`` (``DrJitBitmapTexture.maps()``),
        its render drawn with ``seed``: the photometric loss plus the material priors."""
        oc, res = self.cfg.optim, self.texture.res
        rc = self.cfg.render
        img = self.renderer.render_drjit(
            maps, self.cameras[i], spp=rc.spp, seed=seed, spp_grad=rc.adjoint_spp
        )
        loss = photometric_loss(img, self.views[i], oc.loss)
        return loss + material_priors(maps, res, oc)

    def compute(self, step: int, timings) -> dict:
        oc = self.cfg.optim
        losses = []
        for b in range(oc.batch):
            i, seed = self.view_at(step, b)
            with timings.phase("texture"):
                maps = self.texture.maps()
                dr.eval(maps)
            with timings.phase("render"):
                loss = self.view_loss(maps, i, seed)
                dr.schedule(loss)  # evaluated with the adjoint's first kernel
            with timings.phase("backward"):
                dr.backward(loss / oc.batch)
                self.texture.backward()
            losses.append(loss)
        # Read only now, when every kernel of the step is launched: reading a loss waits for
        # its kernels, and read before dr.backward it kept Python from tracing the adjoint
        # pass while the primal ran (15-20 ms of a 130 ms step at 256 px, benchmarks/README.md)
        with timings.phase("backward"):
            total = sum(float(loss[0]) for loss in losses) / oc.batch
        return {"step": step, "loss": total}
