"""Colour calibration of a finished albedo map against the photos' mean colour.

The tiny prior's colour is biased (``optim.colour_anchor`` keeps the mean close during
distillation, not exactly): a per-channel gain on the albedo that makes the mean foreground
colour of renders from the training camera distribution equal the photos' mean removes the
rest of the cast and leaves the pattern as distilled.
"""

from __future__ import annotations

import numpy as np

GAIN_RANGE = (0.5, 2.0)
"""A larger correction means the renders and photos disagree about more than a cast."""


def mean_render_colour(renderer, maps: dict, cameras, *, spp: int, seed: int = 0) -> np.ndarray:
    """Mean sRGB colour of the fully covered pixels of ``maps`` rendered from ``cameras``."""
    from ..guidance.pgsd import srgb_over_white

    total, n = np.zeros(3), 0
    for i, cam in enumerate(cameras):
        rgba = renderer.render(maps, cam, spp=spp, seed=seed + i)
        img = srgb_over_white(rgba)[0].numpy()  # (3, H, W)
        fg = rgba[..., 3].numpy() > 0.99
        total += img[:, fg].sum(1)
        n += int(fg.sum())
    if n == 0:
        raise ValueError("the mesh covers no pixel of the calibration views")
    return total / n


def calibrate_albedo(
    renderer, maps: dict, cameras, target_srgb, *, spp: int, iterations: int = 2
) -> tuple[dict, np.ndarray]:
    """``maps`` with the albedo scaled per channel so the renders' mean colour matches
    ``target_srgb``; (maps, total gain). Shading is close to linear in albedo, so two
    fixed-point iterations of gain = linear(target) / linear(mean) reach it."""
    from ..assets.images import srgb_to_linear

    target = srgb_to_linear(np.clip(np.asarray(target_srgb, np.float64), 0.0, 1.0))
    albedo = np.asarray(maps["albedo"], np.float32)
    gain_total = np.ones(3)
    for _ in range(iterations):
        current = {**maps, "albedo": albedo}
        mean = srgb_to_linear(
            np.clip(mean_render_colour(renderer, current, cameras, spp=spp), 0, 1)
        )
        gain = np.clip(target / np.maximum(mean, 1e-4), *GAIN_RANGE)
        gain = np.clip(gain_total * gain, *GAIN_RANGE) / gain_total  # cap the total
        gain_total *= gain
        albedo = np.clip(albedo * gain.astype(np.float32), 0.0, 1.0)
    return {**maps, "albedo": albedo}, gain_total
