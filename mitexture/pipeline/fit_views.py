"""What fit's step keeps of its views between steps: the training views' order and the
progress-bar loss (:class:`~mitexture.pipeline.fit_drjit.FitObjective`'s base; the
Trainer's phases without importing Dr.Jit), and the views resampled to a render's size
(:func:`resample_targets`: the run's, and each stage's of ``render.res_start``)."""

from __future__ import annotations

import math

import numpy as np


class FitViews:
    """Base of fit's objective for the :class:`~mitexture.pipeline.trainer.Trainer`: each
    step renders ``optim.batch`` training views in an order that is a function of
    (seed, step), so a resumed run continues identically."""

    phases = ("texture", "render", "backward")
    watch = ("loss",)

    def __init__(self, cfg, renderer, texture, cameras):
        self.cfg, self.renderer, self.texture = cfg, renderer, texture
        self.cameras = cameras
        oc = cfg.optim
        n = len(cameras)
        rng = np.random.default_rng(cfg.seed)
        self.order = np.concatenate(
            [rng.permutation(n) for _ in range(math.ceil(oc.steps * oc.batch / n) + 1)]
        )
        self._loss_ema = None

    def view_at(self, step: int, b: int) -> tuple[int, int]:
        """(view index, Monte Carlo seed) of the ``b``-th render of ``step``."""
        k = step * self.cfg.optim.batch + b
        return int(self.order[k]), self.cfg.seed * 1_000_003 + k

    def postfix(self, record: dict) -> dict:
        loss = record["loss"]
        self._loss_ema = loss if self._loss_ema is None else 0.95 * self._loss_ema + 0.05 * loss
        return {"loss": f"{self._loss_ema:.4f}"}


def resample_targets(targets, width: int):
    """Resize (N, H, W, C) premultiplied images to ``width`` pixels wide (aspect kept): the
    four channels of :func:`premultiplied_targets`, or its seven with the clipped coverage.

    Area averaging when shrinking is exact for premultiplied colour and coverage, so the
    targets stay comparable to box-filtered renders. The clipped coverage is resampled with
    the same (non-negative) weights: a pixel that mixes clipped and unclipped ones keeps a
    clipped coverage above 0, and its colour is a lower bound of the true mix (a mean of
    lower bounds and exact values is a lower bound of the true mean).
    """
    import torch.nn.functional as F

    n, h, w, _ = targets.shape
    if w == width:
        return targets
    height = max(1, round(h * width / w))
    x = targets.permute(0, 3, 1, 2)
    if width < w:
        x = F.interpolate(x, size=(height, width), mode="area")
    else:
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
    return x.permute(0, 2, 3, 1).contiguous()
