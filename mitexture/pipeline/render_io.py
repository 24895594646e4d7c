"""Turning linear renders into pictures: sRGB over white, contact sheets."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def to_display(rgba: np.ndarray, background: float = 1.0) -> np.ndarray:
    """Premultiplied linear RGBA -> sRGB RGB in [0, 1] composited over ``background``.

    Follows DESIGN.md: un-premultiply, clip to [0, 1], sRGB-encode, composite with alpha.
    """
    from ..assets.images import linear_to_srgb

    a = np.clip(rgba[..., 3:4], 0, 1)
    rgb = np.clip(rgba[..., :3] / np.maximum(a, 1e-6), 0, 1)
    return linear_to_srgb(rgb) * a + background * (1 - a)


def save_render_png(path: Path, rgba: np.ndarray) -> None:
    """Save a render as an 8-bit sRGB PNG over white (atomically)."""
    from ..assets.images import save_png

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_png(path, np.clip(to_display(rgba), 0, 1), srgb=False)  # already sRGB-encoded


def contact_sheet(rows: list[list[np.ndarray]], pad: int = 4) -> np.ndarray:
    """Grid of equally sized display images (sRGB, [0, 1]) with white padding."""
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    sheet = np.ones((len(rows) * (h + pad) + pad, ncol * (w + pad) + pad, 3), np.float32)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            sheet[y : y + h, x : x + w] = im[..., :3]
    return sheet
