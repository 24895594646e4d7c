"""Reference photos for transfer: a folder of images, each with a foreground mask.

The foreground is the mask file of the same stem in ``--masks DIR`` (white = foreground) when
a mask folder is given -- the user asked for it, so it wins over the photo's own alpha --,
else the image's alpha channel, else (``auto=True``, the default) an automatic, offline
segmentation (:mod:`mitexture.assets.masks`: rembg if it and its model are already on disk,
else GrabCut). The background is then composited to white, which is what both the DreamBooth
photos and the white-background renders show.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MitextureError
from . import masks as masking  # the one direction: masks.py knows nothing of photos

log = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff", ".exr")


@dataclass
class Photos:
    """Photos as sRGB-over-white (H, W, 3) float32 arrays in [0, 1] with their masks."""

    images: list[np.ndarray]
    masks: list[np.ndarray]
    paths: list[Path]
    mask_sources: list[str] = field(default_factory=list)
    """Per photo, where its mask came from: "alpha", "file", "rembg" or "grabcut"."""
    warnings: list[str] = field(default_factory=list)
    """Warnings about automatic masks that look wrong ("<photo>: <problem>"), also logged."""

    def __len__(self) -> int:
        return len(self.images)

    def digest(self) -> str:
        """sha256 over every image and mask (the DreamBooth cache key's photo part)."""
        h = hashlib.sha256()
        for im, m in zip(self.images, self.masks, strict=True):
            h.update(np.asarray(im.shape, np.int64).tobytes())
            h.update(np.round(im * 65535).astype(np.uint16).tobytes())
            h.update(np.round(m * 255).astype(np.uint8).tobytes())
        return h.hexdigest()


MIN_PHOTOS = 3
"""Fewer photos than this still run, with a warning: TextureDreamer personalises on 3-5."""


def warn_if_few(photos: Photos) -> None:
    """Log one warning line when ``photos`` holds fewer than :data:`MIN_PHOTOS` photos: a
    prior personalised on one or two views of the object learns little of its other sides."""
    if len(photos) < MIN_PHOTOS:
        where = photos.paths[0].parent if photos.paths else "the photo folder"
        log.warning(
            "mitexture: warning: %d photo%s in %s; personalisation expects %d-5 photos of the "
            "object from different sides (the result will follow the few views it has)",
            len(photos), "" if len(photos) == 1 else "s", where, MIN_PHOTOS,
        )  # fmt: skip


def image_files(folder: Path) -> list[Path]:
    """The image files of ``folder`` in the order ``load_photos`` numbers them (by name)."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)


def load_photos(folder, masks_dir=None, *, require_mask: bool = True, auto: bool = True) -> Photos:
    """Load every image in ``folder`` with its foreground mask.

    The mask is the file of the same stem in ``masks_dir`` when it is given (it wins over the
    photo's alpha: every photo must have one there), else the alpha channel, else (with
    ``auto``) an automatic mask (:func:`~mitexture.assets.masks.rembg_mask` when available,
    else :func:`~mitexture.assets.masks.auto_mask`); ``Photos.mask_sources`` says which, and
    automatic masks that look wrong are logged (one line each) and kept in
    ``Photos.warnings``. With ``auto=False`` a photo without alpha or mask is an error (with
    ``require_mask``) or all foreground (without).

    Raises a one-line error for a missing folder, no images, unreadable files, masks that do
    not exist or do not match their photo's size, an empty foreground, and (with
    ``require_mask`` and not ``auto``) photos that have neither an alpha channel nor a mask.
    """
    from .images import linear_to_srgb, load_image

    folder = Path(folder)
    if not folder.is_dir():
        raise MitextureError(f"photo folder not found: {folder}")
    paths = image_files(folder)
    if not paths:
        raise MitextureError(f"no images in {folder} (expected {', '.join(IMAGE_EXTS)})")
    mdir = Path(masks_dir) if masks_dir else None
    if mdir is not None and not mdir.is_dir():
        raise MitextureError(f"mask folder not found: {mdir}")
    images, masks, sources, warns = [], [], [], []
    for p in paths:
        rgba = load_image(p)
        alpha = rgba[..., 3]
        has_alpha = bool((alpha < 0.999).any())
        if mdir is not None:
            cands = [q for q in image_files(mdir) if q.stem == p.stem]
            if not cands:
                raise MitextureError(f"no mask for {p.name} in {mdir} (expected {p.stem}.png)")
            m = load_image(cands[0])
            # a mask file is data, not colour: undo the sRGB decode of 8-bit files
            mask = linear_to_srgb(m[..., :3]).mean(-1) if cands[0].suffix != ".exr" else m[..., 0]
            if m[..., 3].min() < 0.999:
                mask = mask * m[..., 3]
            if mask.shape != alpha.shape:
                raise MitextureError(
                    f"mask {cands[0].name} is {mask.shape[1]}x{mask.shape[0]}, its photo "
                    f"{p.name} is {alpha.shape[1]}x{alpha.shape[0]}"
                )
            alpha = np.clip(mask, 0.0, 1.0)
            source = "file"
            if masking.looks_inverted(alpha):
                raise MitextureError(
                    f"mask {cands[0]} looks inverted: white must be the object, and here it "
                    "is the photo's whole border; invert the mask"
                )
            for problem in masking.mask_problems(alpha):
                msg = f"{p.name}: mask {cands[0].name}: {problem}"
                warns.append(msg)
                log.warning("mitexture: warning: %s", msg)
        elif has_alpha:
            source = "alpha"
        elif auto:
            srgb = linear_to_srgb(np.clip(rgba[..., :3], 0.0, 1.0))
            alpha = masking.rembg_mask(srgb)
            source = "rembg"
            if alpha is None:
                alpha, source = masking.auto_mask(srgb), "grabcut"
            if (alpha > 0.5).mean() < 1e-3:
                raise MitextureError(
                    f"no foreground found in {p.name} ({source}): give it with --masks DIR"
                )
            for problem in masking.mask_problems(alpha):
                msg = f"{p.name}: automatic mask ({source}): {problem}"
                warns.append(msg)
                log.warning("mitexture: warning: %s", msg)
        elif require_mask:
            raise MitextureError(
                f"photo {p.name} has no alpha channel: give its foreground with --masks DIR"
            )
        else:
            source = "none"  # opted out of masks: the whole image is foreground
        if (alpha > 0.5).mean() < 1e-3:
            raise MitextureError(f"the foreground of {p.name} is empty (check its alpha/mask)")
        srgb = linear_to_srgb(np.clip(rgba[..., :3], 0.0, 1.0))
        over_white = srgb * alpha[..., None] + (1.0 - alpha[..., None])
        images.append(over_white.astype(np.float32))
        masks.append(alpha.astype(np.float32))
        sources.append(source)
    return Photos(images, masks, paths, sources, warns)
