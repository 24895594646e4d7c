"""Turning linear renders and images into pictures: sRGB over a background, 8-bit, contact sheets.

A *display image* here is an sRGB-encoded (H, W, 3) float array in [0, 1] (or uint8, read as
k / 255), what a PNG viewer shows. Renders are linear and premultiplied by coverage;
:func:`to_display` turns one into a display image by docs/conventions.md's rule (un-premultiply, clip to
[0, 1], sRGB-encode, composite over white with the alpha).

:func:`contact_sheet` is the one grid of pictures every sheet of the package is made with: the
relight sheet (rows of envmaps x views), the demo's views, the masks report (photo | mask
pairs) and the sweep's (a label and five tiles per run).

numpy only at import; OpenCV (resizing) and Pillow (labels, PNG) load inside the functions.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "Colour",
    "contact_sheet",
    "grid",
    "save_picture",
    "save_render_png",
    "to_display",
    "to_uint8",
]

Colour = float | tuple[float, float, float]
"""A grey level or an sRGB triple, in [0, 1]."""


def to_display(
    rgba: np.ndarray, background: float = 1.0, *, premultiplied: bool = True
) -> np.ndarray:
    """Linear RGBA -> sRGB RGB in [0, 1] composited over ``background`` (float32).

    Follows docs/conventions.md: un-premultiply (renders are premultiplied by coverage; pass
    ``premultiplied=False`` for straight-alpha images such as loaded RGBA files), clip to
    [0, 1], sRGB-encode, composite with alpha. An RGB input is taken as opaque.
    """
    from .assets.images import linear_to_srgb

    rgba = np.asarray(rgba, np.float32)
    if rgba.shape[-1] == 3:
        return linear_to_srgb(np.clip(rgba, 0, 1))
    a = np.clip(rgba[..., 3:4], 0, 1)
    rgb = rgba[..., :3] / np.maximum(a, 1e-6) if premultiplied else rgba[..., :3]
    return linear_to_srgb(np.clip(rgb, 0, 1)) * a + background * (1 - a)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A display image as uint8 (clipped to [0, 1], rounded); uint8 input is returned as is."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(np.nan_to_num(image, nan=0.0), 0.0, 1.0) * 255).astype(np.uint8)


def save_picture(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write a display image (already sRGB) as an 8-bit PNG, atomically; returns the path."""
    from PIL import Image

    from .files import write_bytes

    buf = io.BytesIO()
    Image.fromarray(to_uint8(_rgb(image))).save(buf, format="PNG")
    return write_bytes(path, buf.getvalue())


def save_render_png(path: str | os.PathLike, rgba: np.ndarray) -> Path:
    """Save a linear premultiplied render as an 8-bit sRGB PNG over white (atomically)."""
    return save_picture(path, to_display(rgba))


# --------------------------------------------------------------------------------------------
# Contact sheets
# --------------------------------------------------------------------------------------------


def grid(images: Sequence, cols: int | None = None) -> list[list]:
    """``images`` in rows of ``cols`` (default: ceil(sqrt(n)), a squarish grid); the last
    row may be shorter (:func:`contact_sheet` fills the gap)."""
    images = list(images)
    cols = max(1, cols or math.ceil(math.sqrt(max(1, len(images)))))
    return [images[i : i + cols] for i in range(0, len(images), cols)]


def _colour(c: Colour) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(c, np.float32), (3,))
    return np.ascontiguousarray(arr)


def _rgb(image: np.ndarray) -> np.ndarray:
    """(H, W), (H, W, 1|2|3|4), float [0, 1] or uint8 -> (H, W, 3) float32 (alpha dropped)."""
    im = np.asarray(image)
    im = im.astype(np.float32) / 255.0 if im.dtype == np.uint8 else im.astype(np.float32)
    if im.ndim == 2:
        im = im[..., None]
    if im.ndim != 3 or im.shape[2] == 0:
        raise ValueError(f"expected an (H, W[, C]) image, got shape {im.shape}")
    if im.shape[2] < 3:  # grey (+ alpha)
        im = np.repeat(im[..., :1], 3, axis=2)
    return im[..., :3]


def _fit(im: np.ndarray, h: int, w: int) -> np.ndarray:
    """``im`` scaled to fit inside h x w, its aspect ratio kept (no-op when it already fits
    one side exactly and the other within)."""
    ih, iw = im.shape[:2]
    if (ih == h and iw <= w) or (iw == w and ih <= h):
        return im
    import cv2

    s = min(h / ih, w / iw)
    nh, nw = min(h, max(1, round(ih * s))), min(w, max(1, round(iw * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    out = cv2.resize(np.ascontiguousarray(im), (nw, nh), interpolation=interp)
    return out.reshape(nh, nw, -1)[..., :3]


def _label(text: str, w: int, h: int, colour: np.ndarray) -> np.ndarray:
    """``text`` (may hold newlines) in black, 4 px from the top-left of a w x h cell."""
    from PIL import Image, ImageDraw

    cell = Image.new("RGB", (w, h), tuple(int(round(255 * float(c))) for c in colour))
    ImageDraw.Draw(cell).multiline_text((4, 4), text, fill="black")
    return np.asarray(cell, np.float32) / 255.0


def _label_width(labels: Sequence[str]) -> int:
    from PIL import Image, ImageDraw

    draw = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    widths = [draw.multiline_textbbox((0, 0), t)[2] for t in labels if t]
    return max(widths, default=0) + 8


def contact_sheet(
    rows: Sequence[Sequence[np.ndarray | None]],
    *,
    cell: int | tuple[int, int] | None = None,
    pad: int = 4,
    margin: int | None = None,
    background: Colour = 1.0,
    fill: Colour = 1.0,
    row_labels: Sequence[str] | None = None,
    label_width: int | None = None,
    row_colours: Sequence[Colour | None] | None = None,
) -> np.ndarray:
    """One picture of ``rows`` of display images: (H, W, 3) float32 sRGB in [0, 1].

    Layout, left to right: ``margin`` (default ``pad``), the label column if any, then the
    columns, ``pad`` pixels apart; top to bottom the same with rows. The gaps are
    ``background``.

    * Cells: with ``cell`` (an int for squares, or (h, w)) every image is scaled to fit its
      cell, aspect ratio kept, and centred on ``fill`` (a non-square photo keeps its shape).
      Without it each row is as tall as its tallest image and each column as wide as its
      widest (a row or column without any image as the largest); a smaller image is centred
      on ``fill``, never scaled.
    * Rows may differ in length; missing cells and ``None`` entries are ``fill``.
    * ``row_labels``: a text (newlines allowed) per row, in black, in a column
      ``label_width`` pixels wide (default: the widest text) before the images; a text
      longer than its cell is cut at its edge.
    * ``row_colours``: per row a colour (or None) painted over its whole band, label cell,
      gaps between its cells and empty cells included (e.g. a failed run's row in red).

    Images are (H, W), (H, W, 1-4) float in [0, 1] or uint8; alpha is ignored (composite
    first, e.g. with :func:`to_display`).
    """
    m = pad if margin is None else margin
    bg, fg = _colour(background), _colour(fill)
    imgs = [[None if im is None else _rgb(im) for im in r] for r in rows]
    nrow, ncol = len(imgs), max((len(r) for r in imgs), default=0)
    if row_labels is not None and len(row_labels) != nrow:
        raise ValueError(f"{len(row_labels)} row labels for {nrow} rows")
    if row_colours is not None and len(row_colours) != nrow:
        raise ValueError(f"{len(row_colours)} row colours for {nrow} rows")
    if cell is not None:
        ch, cw = (cell, cell) if isinstance(cell, int) else cell
        heights, widths = [int(ch)] * nrow, [int(cw)] * ncol
    else:
        heights = [max((im.shape[0] for im in r if im is not None), default=0) for r in imgs]
        widths = [
            max((r[j].shape[1] for r in imgs if j < len(r) and r[j] is not None), default=0)
            for j in range(ncol)
        ]
        # a row or column of empty cells only is as large as the largest one
        heights = [h or max(heights, default=0) for h in heights]
        widths = [w or max(widths, default=0) for w in widths]
    lw = 0
    if row_labels is not None:
        lw = _label_width(row_labels) if label_width is None else int(label_width)
    x0 = m + (lw + pad if row_labels is not None else 0)
    xs = [x0 + sum(widths[:j]) + pad * j for j in range(ncol)]
    ys = [m + sum(heights[:i]) + pad * i for i in range(nrow)]
    width = (xs[-1] + widths[-1] if ncol else m + lw) + m
    height = (ys[-1] + heights[-1] if nrow else m) + m
    sheet = np.empty((max(1, height), max(1, width), 3), np.float32)
    sheet[:] = bg
    for i, r in enumerate(imgs):
        y, h = ys[i], heights[i]
        band = None if row_colours is None or row_colours[i] is None else _colour(row_colours[i])
        if band is not None:
            sheet[y : y + h, m : width - m] = band
        if row_labels is not None and lw > 0 and h > 0:
            sheet[y : y + h, m : m + lw] = _label(
                row_labels[i], lw, h, bg if band is None else band
            )
        for j in range(ncol):
            im = r[j] if j < len(r) else None
            x, w = xs[j], widths[j]
            if im is None:
                if band is None:
                    sheet[y : y + h, x : x + w] = fg
                continue
            sheet[y : y + h, x : x + w] = fg
            im = _fit(im, h, w) if cell is not None else im
            ih, iw = im.shape[:2]
            oy, ox = y + (h - ih) // 2, x + (w - iw) // 2
            sheet[oy : oy + ih, ox : ox + iw] = im
    return sheet
