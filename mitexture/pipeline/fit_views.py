"""What fit's step keeps of its views between steps: the training views' order and the
progress-bar loss (:class:`~mitexture.pipeline.fit_drjit.FitObjective`'s base; the
Trainer's phases without importing Dr.Jit)."""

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
