"""Automatic foreground masks for casual photos (real backgrounds, no alpha, no mask files).

The photos of ``mitexture transfer`` are usually 3-5 phone shots of an object in the wild. When
they have no alpha channel and no ``--masks DIR``, the foreground is found here, offline:

* :func:`rembg_mask` when the optional ``rembg`` package *and* one of its model files are
  already on disk (``$U2NET_HOME`` or ``~/.u2net/*.onnx``); nothing is ever downloaded.
* :func:`auto_mask` otherwise: GrabCut seeded with a definite-background border band and a
  probable-foreground centre, morphological clean-up, one connected component (the largest,
  weighted towards the centre) with its holes filled, re-cut along its edge, upsampled and
  feathered by about a pixel.

:func:`mask_problems` flags masks that look wrong (empty, tiny, touching most of the border,
covering almost everything) and :func:`write_mask_report` writes the masks and a contact sheet
so a user can check them before a long run.

This module knows masks, not photo folders: :mod:`mitexture.assets.photos` uses it, never the
other way round (:func:`write_mask_report` takes anything with ``paths``, ``images`` and
``masks``, such as its ``Photos``).

OpenCV (``cv2``) is imported inside the functions: ``import mitexture`` stays fast.

Tuning, on the 27 shared casual photos (DreamBooth sets backpack, bear_plushie, berry_bowl,
colorful_sneaker, teapot; judged by eye on overlay sheets, no ground truth):

* Seeding: a 2 % definite-background frame and a probable-foreground box x 0.25-0.75,
  y 0.2-0.85 (objects sit a little low). A smaller box (0.35-0.65) lost half of the shaded
  backpack and the bear's ice pack; a wide one (0.1-0.9) pulled in hair, a bench, a brick wall
  and the teapots' tables. Both stay as fallbacks for a tiny/empty/border-filling mask.
* One component, the largest weighted towards the centre (:func:`_clean`): the plain largest
  picked a strip of lawn between bench slats (colorful_sneaker/03) and a lit table edge
  (teapot/03) over the object.
* 384 px for the seeded cut, refined along its edge at 512 px: 256 px lost the shaded lower
  half of backpack/03, a full cut at 512 px cost 1-8 s a photo.
* Known misses: a white bowl on white cloth (berry_bowl: the cut follows the bowl's grid lines,
  half the bowl is lost; 03, cut by the frame, keeps only the berries), and supports of similar
  colour join the object (teapot stands and plates, the brick wall behind bear_plushie/04, the
  person's back and jeans under the worn backpack). :func:`mask_problems` does not catch these:
  check ``photos_masked.png`` and pass corrected masks with ``--masks``.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ..errors import one_line

__all__ = [
    "MaskedPhotos",
    "Seeding",
    "SEEDINGS",
    "auto_mask",
    "mask_problems",
    "mask_sheet",
    "looks_inverted",
    "rembg_mask",
    "write_mask_report",
]

WORK_SIZE = 512
"""The mask's edge is cut with the longest side at this many pixels (the seeded GrabCut runs
at :data:`COARSE` of it); the full-size mask is upsampled from there."""

COARSE = 0.75
"""The seeded GrabCut runs at this fraction of ``work_size`` (384 px): its max-flow dominates
the cost (a full GrabCut at 512 px took 1-8 s a photo, at 384 px 0.6-2.8 s). At 256 px the
cut was cheaper still but lost the shaded half of the forest backpack (backpack/03)."""

TINY_FRACTION = 0.02
BORDER_FRACTION = 0.5
FULL_FRACTION = 0.9


@dataclass(frozen=True)
class Seeding:
    """How GrabCut's initial labels are laid out, as fractions of the (reduced) image.

    ``band``: width of the definite-background frame, as a fraction of the shorter side.
    ``centre``: (x0, y0, x1, y1) of the probable-foreground box; the rest is probable
    background. GrabCut may relabel every probable pixel; the layout only sets the first
    colour models, so it needs to be right on average, not exact.
    """

    band: float
    centre: tuple[float, float, float, float]
    iterations: int = 5


SEEDINGS: tuple[Seeding, ...] = (
    # casual object photos are framed around the object, slightly below the middle
    Seeding(band=0.02, centre=(0.25, 0.2, 0.75, 0.85)),
    # a smaller core for small objects in busy scenes
    Seeding(band=0.02, centre=(0.35, 0.35, 0.65, 0.7)),
    # a wide box for objects that fill the frame
    Seeding(band=0.02, centre=(0.1, 0.08, 0.9, 0.95)),
)  # tuned on the shared photos: see the module docstring
"""Tried in order; the first mask without :func:`mask_problems` wins, else the one with the
fewest (ties: the earlier seeding)."""


# --------------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------------


def looks_inverted(mask: np.ndarray) -> bool:
    """A mask whose foreground runs round nearly all of the image border and covers most of
    it: the background was marked white (a photo of an object never has it everywhere at
    its edges)."""
    fg = np.asarray(mask) > 0.5
    if fg.ndim != 2 or fg.size == 0:
        return False
    border = np.concatenate([fg[0], fg[-1], fg[1:-1, 0], fg[1:-1, -1]])
    return float(border.mean()) > 0.97 and float(fg.mean()) > 0.5


def mask_problems(mask: np.ndarray) -> list[str]:
    """Warnings (one short sentence each) for a mask that looks wrong; ``[]`` for a good one.

    Flags an empty mask, a tiny one (< 2 % of the image), one that touches most of the image
    border (> 50 % of the border pixels: the background was probably selected) and one that
    covers almost everything (> 90 %). ``mask`` is (H, W) in [0, 1]; > 0.5 is foreground.
    """
    fg = np.asarray(mask) > 0.5
    if fg.ndim != 2 or fg.size == 0:
        return [f"mask has shape {np.shape(mask)}, expected (H, W)"]
    frac = float(fg.mean())
    if not fg.any():
        return ["mask is empty"]
    out = []
    if frac < TINY_FRACTION:
        out.append(f"mask is tiny ({frac:.1%} of the image < {TINY_FRACTION:.0%})")
    border = np.concatenate([fg[0], fg[-1], fg[1:-1, 0], fg[1:-1, -1]])
    touch = float(border.mean())
    if touch > BORDER_FRACTION:
        out.append(
            f"mask touches {touch:.0%} of the image border (> {BORDER_FRACTION:.0%}): "
            "the background may be selected"
        )
    if frac > FULL_FRACTION:
        out.append(f"mask covers {frac:.0%} of the image (> {FULL_FRACTION:.0%})")
    return out


# --------------------------------------------------------------------------------------------
# GrabCut
# --------------------------------------------------------------------------------------------


def _to_u8(image_srgb: np.ndarray) -> np.ndarray:
    img = np.asarray(image_srgb, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {img.shape}")
    img = np.nan_to_num(img[..., :3], nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)


def _seed_labels(h: int, w: int, s: Seeding) -> np.ndarray:
    import cv2

    labels = np.full((h, w), cv2.GC_PR_BGD, np.uint8)
    x0, y0, x1, y1 = s.centre
    labels[
        int(y0 * h) : max(int(y1 * h), int(y0 * h) + 1),
        int(x0 * w) : max(int(x1 * w), int(x0 * w) + 1),
    ] = cv2.GC_PR_FGD
    b = max(1, round(s.band * min(h, w)))
    labels[:b] = labels[-b:] = cv2.GC_BGD
    labels[:, :b] = labels[:, -b:] = cv2.GC_BGD
    return labels


CENTRE = (0.5, 0.55)
"""Where casual photos put the object (x, y as fractions): slightly below the middle."""
CENTRE_SIGMA = 0.3
"""Width of the centre weighting used to pick one component, as a fraction of the size."""


def _centre_weight(h: int, w: int) -> np.ndarray:
    y = (np.arange(h, dtype=np.float32)[:, None] + 0.5) / h - CENTRE[1]
    x = (np.arange(w, dtype=np.float32)[None, :] + 0.5) / w - CENTRE[0]
    return np.exp(-(x * x + y * y) / (2 * CENTRE_SIGMA**2))


def _clean(fg: np.ndarray) -> np.ndarray:
    """Open (drop speckles), close (bridge cracks), keep one component, fill its holes.

    The component kept is the largest counted with a soft centre weight: with the plain
    largest, a strip of lawn between bench slats or a lit table edge (as large as the object,
    far from the middle) beat the sneaker / teapot they framed on the shared photos.
    """
    import cv2

    h, w = fg.shape
    k = max(3, round(min(h, w) / 100) | 1)  # ~5 px at 512: thin background threads go
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    m = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, kernel)
    n, lab = cv2.connectedComponents(m, connectivity=8)
    if n <= 1:
        return np.zeros((h, w), bool)
    score = np.bincount(lab.ravel(), weights=_centre_weight(h, w).ravel(), minlength=n)
    m = lab == 1 + int(np.argmax(score[1:]))
    # holes: background components that do not reach the border (labels on a padded copy so
    # every border-touching piece joins one outside component)
    pad = np.pad(~m, 1, constant_values=True).astype(np.uint8)
    _, blab = cv2.connectedComponents(pad, connectivity=4)
    return (blab[1:-1, 1:-1] != blab[0, 0]) | m


def _run_grabcut(img: np.ndarray, labels: np.ndarray, iterations: int) -> np.ndarray | None:
    """cv2.grabCut from a label map; the foreground (bool), None if it cannot fit models."""
    import cv2

    bgd = np.zeros((1, 65), np.float64)
    fgd = np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(img, labels, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:  # a flat image (or an empty label class) has no colour model to fit
        return None
    return (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)


def _coarse(small_bgr: np.ndarray, s: Seeding) -> np.ndarray:
    """GrabCut from the seeding on the coarse image, then cleaned up (bool mask)."""
    h, w = small_bgr.shape[:2]
    fg = _run_grabcut(small_bgr, _seed_labels(h, w, s), s.iterations)
    if fg is None:
        return np.zeros((h, w), bool)
    # the definite-background band is a seed, not an observation: an object that reaches it
    # (a strap, a plate cut by the frame) is continued to the image edge, which also lets
    # mask_problems see masks that run into the border
    b = max(1, round(s.band * min(h, w)))
    if 2 * b < min(h, w):
        fg[:b] = fg[b]
        fg[-b:] = fg[-b - 1]
        fg[:, :b] = fg[:, b : b + 1]
        fg[:, -b:] = fg[:, -b - 1 : -b]
    return _clean(fg)


def _refine(work_bgr: np.ndarray, coarse: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Re-cut at the working size in a narrow band around the coarse edge (bool mask).

    Inside the eroded coarse mask is definite foreground, outside the dilated one definite
    background, so the max-flow only works along the edge: ``work_size`` edges for a
    fraction of the cost of a full cut at that size.
    """
    import cv2

    h, w = work_bgr.shape[:2]
    up = cv2.resize(coarse.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
    if not up.any():
        return up
    r = max(2, round(min(h, w) / 80))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    u8 = up.astype(np.uint8)
    inner = cv2.erode(u8, kernel).astype(bool)
    outer = cv2.dilate(u8, kernel).astype(bool)
    labels = np.where(up, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    labels[inner] = cv2.GC_FGD
    labels[~outer] = cv2.GC_BGD
    fg = _run_grabcut(work_bgr, labels, iterations)
    if fg is None:
        return up
    return _clean(fg)


def _upsample(fg_small: np.ndarray, h: int, w: int, feather_px: float) -> np.ndarray:
    """Bilinear upsampling of the binary mask, re-thresholded (smooth edges, no staircase),
    then a Gaussian of ``feather_px`` so the over-white composite has no jagged seam."""
    import cv2

    m = cv2.resize(fg_small.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    m = (m > 0.5).astype(np.float32)
    if feather_px > 0:
        m = cv2.GaussianBlur(m, (0, 0), sigmaX=feather_px, sigmaY=feather_px)
    return np.clip(m, 0.0, 1.0).astype(np.float32)


def _resize_longest(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    scale = size / max(h, w)
    if scale >= 1:
        return img
    sh, sw = max(8, round(h * scale)), max(8, round(w * scale))
    return cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)


def auto_mask(
    image_srgb: np.ndarray,
    *,
    work_size: int = WORK_SIZE,
    seedings: Sequence[Seeding] = SEEDINGS,
    feather_px: float = 1.0,
) -> np.ndarray:
    """Foreground mask of a casual photo: (H, W, 3) sRGB float in [0, 1] -> (H, W) float32.

    GrabCut at :data:`COARSE` x ``work_size`` on the longest side, seeded by each of ``seedings`` in
    turn until one gives a mask without :func:`mask_problems` (else the one with the fewest),
    cleaned up (open/close, one component - the largest, weighted towards the centre - with
    its holes filled), re-cut along its edge at ``work_size``, then upsampled to the full size
    with a ``feather_px`` Gaussian edge. Deterministic (OpenCV's RNG is reseeded). All zeros
    if no foreground was found.
    """
    import cv2

    img = _to_u8(image_srgb)
    h, w = img.shape[:2]
    work = np.ascontiguousarray(_resize_longest(img, work_size)[..., ::-1])  # GrabCut: BGR
    coarse_img = np.ascontiguousarray(_resize_longest(work, max(8, round(work_size * COARSE))))
    cv2.setRNGSeed(0)  # GrabCut's GMM initialisation (k-means) draws from OpenCV's RNG
    best, best_n = None, None
    for s in seedings:
        fg = _coarse(coarse_img, s)
        n = len(mask_problems(fg))
        if best is None or n < best_n:
            best, best_n = fg, n
        if n == 0:
            break
    if best is None or not best.any():
        return np.zeros((h, w), np.float32)
    return _upsample(_refine(work, best), h, w, feather_px)


# --------------------------------------------------------------------------------------------
# rembg (optional, never downloads)
# --------------------------------------------------------------------------------------------

# rembg's model names, best general-purpose first (file name = <name>.onnx)
_REMBG_MODELS = ("isnet-general-use", "u2net", "silueta", "u2netp")


def _rembg_model() -> str | None:
    import importlib.util

    if importlib.util.find_spec("rembg") is None:
        return None
    home = Path(os.environ.get("U2NET_HOME", Path.home() / ".u2net")).expanduser()
    on_disk = {p.stem for p in home.glob("*.onnx")} if home.is_dir() else set()
    return next((name for name in _REMBG_MODELS if name in on_disk), None)


@functools.lru_cache(maxsize=2)
def _rembg_session(model: str):
    from rembg import new_session  # only reached when the model file is on disk

    return new_session(model)


def _rembg_failed(model: str, what: str) -> None:
    warnings.warn(f"rembg ({model}) failed, using GrabCut instead: {what}", RuntimeWarning, 3)


def rembg_mask(image_srgb: np.ndarray) -> np.ndarray | None:
    """(H, W) float32 mask from ``rembg`` if it is installed and a model file is already on
    disk (``$U2NET_HOME`` or ``~/.u2net``); ``None`` otherwise, so the caller falls back to
    :func:`auto_mask`. rembg is not a dependency and never downloads here.

    A rembg that is there but fails (at import, loading its model or on the photo) or returns
    a mask of another size also gives ``None``, after a one-line ``RuntimeWarning`` that says
    so: an optional extra must never break loading the photos, nor fail unseen.
    """
    model = _rembg_model()
    if model is None:
        return None
    u8 = _to_u8(image_srgb)
    try:
        from PIL import Image
        from rembg import remove

        # one session per model for all the photos (loading the ONNX model is the slow part)
        out = remove(Image.fromarray(u8), session=_rembg_session(model), only_mask=True)
        m = np.asarray(out, dtype=np.float32)
    except Exception as exc:
        _rembg_failed(model, one_line(exc))
        return None
    if m.ndim == 3:
        m = m[..., -1]
    if m.shape != u8.shape[:2]:
        _rembg_failed(model, f"its mask is {m.shape[::-1]} for a {u8.shape[1::-1]} photo")
        return None
    return np.clip(m / 255.0, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


class MaskedPhotos(Protocol):
    """What :func:`write_mask_report` reads: a file path, an sRGB image and a mask per photo
    (:class:`mitexture.assets.photos.Photos` is one)."""

    paths: Sequence[Path]
    images: Sequence[np.ndarray]
    masks: Sequence[np.ndarray]


def mask_sheet(
    images: Sequence[np.ndarray], masks: Sequence[np.ndarray], *, tile: int = 192, cols: int = 4
) -> np.ndarray:
    """(H, W, 3) sRGB float sheet: for every photo its over-white composite beside its mask,
    each fitted on a white ``tile`` square, ``cols`` pairs a row on a grey ground.

    ``images`` are sRGB (H, W, 3) floats (already over white, or raw: they are composited
    again with the mask, which changes nothing for an over-white image).
    """
    from ..display import contact_sheet, grid

    pairs = []
    for im, m in zip(images, masks, strict=True):
        a = np.clip(np.asarray(m, np.float32), 0.0, 1.0)[..., None]
        comp = np.asarray(im, np.float32)[..., :3] * a + (1.0 - a)
        pairs.append(contact_sheet([[comp, a]], cell=tile, pad=4, margin=0))
    if not pairs:
        return np.ones((tile, tile, 3), np.float32)
    return contact_sheet(grid(pairs, cols), pad=12, margin=0, background=0.85)


def write_mask_report(out_dir, photos: MaskedPhotos, *, tile: int = 192) -> Path:
    """Write ``out_dir/masks/<stem>.png`` (8-bit, white = foreground) for every photo and the
    contact sheet ``out_dir/photos_masked.png`` (:func:`mask_sheet`); every file is written
    atomically. Returns the sheet's path. The mask files can be fixed by hand and passed back
    with ``--masks``."""
    from ..display import save_picture
    from .images import save_png

    out_dir = Path(out_dir)
    for p, m in zip(photos.paths, photos.masks, strict=True):
        # masks are data: stored as-is (no sRGB encode), as load_photos reads them back
        save_png(out_dir / "masks" / f"{Path(p).stem}.png", np.asarray(m, np.float32), srgb=False)
    return save_picture(
        out_dir / "photos_masked.png", mask_sheet(photos.images, photos.masks, tile=tile)
    )
