"""CLIP image-feature similarity between an object's photos and a result's renders.

The paper's metric: the mean cosine similarity between the CLIP image embedding of every
reference photo and of each of the 4 standard views, all over white backgrounds. Here both
sides are framed the same way before CLIP sees them: cropped to their foreground with
``appearance.foreground_crop``, centred on a white square whose side is CLIP's input size
(the object's longest side filling ``1 - 2 * FRAME_MARGIN`` of it), so neither the photos'
camera distance nor the render's framing enters the score.

A model is a hub id (found in the Hugging Face cache, downloaded when allowed) or a local
folder holding ``config.json`` and ``model.safetensors`` (or ``pytorch_model.bin``) of a
``CLIPModel`` or a ``CLIPVisionModelWithProjection``, plus, optionally, the
``preprocessor_config.json`` its hub repo carries. The preprocessing (resize of the shortest
side, centre crop, rescale, normalisation) follows that file, or CLIP's defaults without it,
and is done here with PIL and numpy: transformers' default image processor needs torchvision,
which does not import beside the CPU torch build (pyproject: no torchvision). It reproduces
``CLIPImageProcessor`` on 8-bit images (tested).

The tests run this code on a tiny random CLIP saved in the hub's layout
(:mod:`mitexture.testing.random_clip`). transformers and torch load only inside the functions.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MitextureError
from ..hub import (
    DamagedCacheError,
    cached_snapshot,
    looks_like_path,
    snapshot,
    unreadable_message,
)
from ..tensors import to_numpy
from .appearance import foreground_crop

DEFAULT_CLIP = "openai/clip-vit-base-patch32"
"""The CLIP the paper's metric uses by default (ViT-B/32, 224 px input, 512-d embedding)."""
CLIP_PATTERNS = ["config.json", "preprocessor_config.json", "model.safetensors"]
"""What a hub download fetches: the hub repos also hold TF, Flax and .bin copies."""
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
FRAME_MARGIN = 0.05
"""White border on each side of the framed object, as a fraction of CLIP's input size."""
_BICUBIC = 3  # PIL's code, what CLIP's preprocessor_config.json names as "resample"


def how_to_get(spec: str = DEFAULT_CLIP) -> str:
    """The hint a message about missing CLIP weights ends with."""
    return (
        f"pass --clip DIR (a folder with config.json and model.safetensors) or download it "
        f"with `hf download {spec}`"
    )


# --------------------------------------------------------------------------- finding weights
def _check_folder(folder: Path, spec: str) -> Path:
    if not folder.is_dir():
        raise MitextureError(f"CLIP weights '{spec}' is a file, not a model folder")
    if not (folder / "config.json").is_file():
        raise MitextureError(f"CLIP folder '{spec}' holds no config.json: {how_to_get()}")
    if not any((folder / w).is_file() for w in WEIGHT_FILES):
        raise MitextureError(
            f"CLIP folder '{spec}' holds no weights ({' or '.join(WEIGHT_FILES)}): {how_to_get()}"
        )
    return folder.resolve()


CLIP_REQUIRED = ("config.json", WEIGHT_FILES)
"""What a usable CLIP folder holds: a config and one of the weight files."""


def clip_on_disk(spec: str = DEFAULT_CLIP) -> Path | None:
    """The folder of ``spec`` (a local folder, or a hub id in the HF cache) when its weights
    are already on this machine, else None. Never touches the network. A damaged copy in the
    HF cache counts as on disk (its cache folder is returned): loading it then says what is
    wrong, where "not on disk" would send the user to download what they have."""
    spec = str(spec).strip()
    local = Path(spec).expanduser()
    if local.exists():
        try:
            return _check_folder(local, spec)
        except MitextureError:
            return None
    if not spec or looks_like_path(spec):
        return None
    try:
        return cached_snapshot(spec, CLIP_PATTERNS, CLIP_REQUIRED)
    except DamagedCacheError as exc:  # there, but broken: loading it says so
        return exc.repo_dir


def resolve_clip(spec: str, *, download: bool = True) -> Path:
    """The local folder holding the CLIP model ``spec`` (a folder, or a hub id).

    A hub id comes from the HF cache (``HF_HUB_CACHE`` / ``HF_HOME``) and, with
    ``download`` and unless ``HF_HUB_OFFLINE`` is set or the hub is unreachable, is
    downloaded (``CLIP_PATTERNS`` only). Raises MitextureError in one line that says how to
    provide the weights.
    """
    spec = str(spec).strip()
    if not spec:
        raise MitextureError("no CLIP model given")
    local = Path(spec).expanduser()
    if local.exists():
        return _check_folder(local, spec)
    if looks_like_path(spec):
        raise MitextureError(f"CLIP folder '{spec}' does not exist: {how_to_get()}")
    if not download:
        cached = cached_snapshot(spec, CLIP_PATTERNS, CLIP_REQUIRED)  # damaged: one line
        if cached is None:
            raise MitextureError(f"no weights for {spec} on disk: {how_to_get(spec)}")
        return cached
    # the SD loader's cache-then-hub logic (offline flag, a bounded reachability probe,
    # one-line messages), asked for CLIP's files
    return snapshot(spec, CLIP_PATTERNS, CLIP_REQUIRED, "CLIP weights", "--clip DIR")


# --------------------------------------------------------------------------- preprocessing
def _size_dict(value, default: int) -> dict:
    """A ``size`` / ``crop_size`` entry in either config spelling (an int, or a dict)."""
    if value is None:
        return {"shortest_edge": default}
    if isinstance(value, (int, float)):
        return {"shortest_edge": int(value)}
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return {"height": int(value[0]), "width": int(value[1])}
    return {k: int(v) for k, v in dict(value).items() if v is not None}


@dataclass(frozen=True)
class ClipPreprocess:
    """CLIP's image preprocessing, as ``preprocessor_config.json`` describes it."""

    size: dict
    """{"shortest_edge": S} (aspect kept) or {"height": H, "width": W}."""
    crop: tuple[int, int]
    """(height, width) of the centre crop, the model's input."""
    mean: tuple[float, float, float] = CLIP_MEAN
    std: tuple[float, float, float] = CLIP_STD
    resample: int = _BICUBIC
    rescale_factor: float = 1.0 / 255.0
    do_resize: bool = True
    do_center_crop: bool = True
    do_rescale: bool = True
    do_normalize: bool = True

    @classmethod
    def from_config(cls, cfg: dict | None, image_size: int = 224) -> ClipPreprocess:
        """From a ``preprocessor_config.json`` dict; missing keys take CLIP's defaults, with
        ``image_size`` (the vision model's) as the resize and crop size."""
        cfg = dict(cfg or {})
        size = _size_dict(cfg.get("size"), image_size)
        crop = _size_dict(cfg.get("crop_size"), image_size)
        if "shortest_edge" in crop:
            crop = {"height": crop["shortest_edge"], "width": crop["shortest_edge"]}
        return cls(
            size=size,
            crop=(int(crop["height"]), int(crop["width"])),
            mean=tuple(float(v) for v in cfg.get("image_mean", CLIP_MEAN)),
            std=tuple(float(v) for v in cfg.get("image_std", CLIP_STD)),
            resample=int(cfg.get("resample", _BICUBIC)),
            rescale_factor=float(cfg.get("rescale_factor", 1.0 / 255.0)),
            do_resize=bool(cfg.get("do_resize", True)),
            do_center_crop=bool(cfg.get("do_center_crop", True)),
            do_rescale=bool(cfg.get("do_rescale", True)),
            do_normalize=bool(cfg.get("do_normalize", True)),
        )

    @property
    def input_size(self) -> int:
        """Side of the square that frames an object for this model (the crop's longer side)."""
        return max(self.crop)

    def _resized_shape(self, h: int, w: int) -> tuple[int, int]:
        if "shortest_edge" in self.size:
            # as transformers (and torchvision's Resize) do it: the long side truncated
            s = self.size["shortest_edge"]
            if w <= h:
                return int(s * h / w), s
            return s, int(s * w / h)
        return self.size["height"], self.size["width"]

    def __call__(self, image) -> np.ndarray:
        """(3, H, W) float32 model input from an RGB image (H, W, 3), uint8 or float in
        [0, 1] (quantised to 8 bits first, as an image file would be)."""
        from PIL import Image

        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3:
            raise MitextureError(f"CLIP takes RGB images (H, W, 3), got shape {img.shape}")
        if img.dtype != np.uint8:
            img = np.round(np.clip(img.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)
        if self.do_resize:
            h, w = self._resized_shape(*img.shape[:2])
            if (h, w) != img.shape[:2]:
                pil = Image.fromarray(img, "RGB")
                img = np.asarray(pil.resize((w, h), resample=self.resample))
        if self.do_center_crop:
            img = _centre_crop(img, *self.crop)
        x = img.astype(np.float64)
        if self.do_rescale:
            x = x * self.rescale_factor
        x = x.astype(np.float32)
        if self.do_normalize:
            x = (x - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)
        return np.ascontiguousarray(x.transpose(2, 0, 1), np.float32)


def _centre_crop(img: np.ndarray, ch: int, cw: int) -> np.ndarray:
    """transformers' centre crop: offsets rounded down, zero padding when the image is smaller."""
    h, w = img.shape[:2]
    if h < ch or w < cw:
        nh, nw = max(h, ch), max(w, cw)
        padded = np.zeros((nh, nw, img.shape[2]), img.dtype)
        top, left = -(-(nh - h) // 2), -(-(nw - w) // 2)
        padded[top : top + h, left : left + w] = img
        img, h, w = padded, nh, nw
    top, left = (h - ch) // 2, (w - cw) // 2
    return img[top : top + ch, left : left + cw]


def frame_for_clip(
    image: np.ndarray, mask: np.ndarray, size: int = 224, margin: float = FRAME_MARGIN
) -> np.ndarray:
    """(size, size, 3) float32: ``image`` (sRGB (H, W, 3)) composited over white with
    ``mask`` (H, W) in [0, 1], cropped to the foreground and resized with ``foreground_crop``
    so that its longest side is ``size * (1 - 2 * margin)``, centred on a white square."""
    image, mask = np.asarray(image, np.float32)[..., :3], np.asarray(mask, np.float32)
    if image.ndim != 3 or mask.shape != image.shape[:2]:
        raise MitextureError(f"image {image.shape} and mask {mask.shape} do not match")
    # over white first, whatever the background was: foreground_crop un-composites the
    # silhouette's fringe assuming a white one (a no-op for load_photos' images and renders)
    a = np.clip(mask, 0.0, 1.0)[..., None]
    image = image * a + (1.0 - a)
    inner = max(1, round(size * (1.0 - 2.0 * margin)))
    img, fg = foreground_crop(image, mask, inner)
    h, w = fg.shape
    canvas = np.ones((size, size, 3), np.float32)
    top, left = (size - h) // 2, (size - w) // 2
    canvas[top : top + h, left : left + w] = np.where(fg[..., None] > 0.5, img, 1.0)
    return canvas


# --------------------------------------------------------------------------- the model
class ClipEmbedder:
    """A CLIP image tower (vision transformer + projection) and its preprocessing."""

    def __init__(self, folder: Path, vision, projection, preprocess: ClipPreprocess, name: str):
        self.folder = Path(folder)
        self.vision = vision
        self.projection = projection
        self.preprocess = preprocess
        self.name = name
        """What the user named (hub id or folder), as reports show it."""

    @property
    def embed_dim(self) -> int:
        return int(self.projection.out_features)

    def embed(self, images: Sequence[np.ndarray], batch_size: int = 16) -> np.ndarray:
        """(N, D) float64 unit-length image embeddings of RGB images (H, W, 3), uint8 or
        float in [0, 1], taken as they are (no framing)."""
        import torch

        images = list(images)
        if not images:
            raise MitextureError("no images to embed")
        x = np.stack([self.preprocess(im) for im in images])
        feats = []
        with torch.no_grad():
            for i in range(0, len(x), batch_size):
                pixels = torch.from_numpy(x[i : i + batch_size])
                pooled = self.vision(pixel_values=pixels).pooler_output
                feats.append(to_numpy(self.projection(pooled), np.float64))
        f = np.concatenate(feats)
        return f / np.linalg.norm(f, axis=1, keepdims=True)

    def frame(self, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``frame_for_clip`` at this model's input size."""
        return frame_for_clip(image, mask, self.preprocess.input_size)

    def rgb_images(self, items) -> list[np.ndarray]:
        """``items`` as RGB images: a ``Photos`` object or (image, mask) pairs are framed over
        white (``frame``); plain (H, W, 3) arrays are used as given."""
        if hasattr(items, "images") and hasattr(items, "masks"):
            items = list(zip(items.images, items.masks, strict=True))
        out = []
        for it in items:
            if isinstance(it, (tuple, list)) and len(it) == 2:
                out.append(self.frame(*it))
            else:
                out.append(np.asarray(it))
        return out


_LOADED: dict[tuple, ClipEmbedder] = {}


def load_clip(spec: str | os.PathLike = DEFAULT_CLIP, *, download: bool = True) -> ClipEmbedder:
    """The CLIP image tower of ``spec`` (hub id or folder, see ``resolve_clip``), on the CPU
    in float32, frozen. Loaded models are kept for the process (a sweep evaluates many runs
    with one model); a changed weights file loads anew. One-line MitextureError on failure."""
    from ..guidance.models import quiet_libraries

    name = str(spec)
    folder = resolve_clip(name, download=download)
    weights = next(folder / w for w in WEIGHT_FILES if (folder / w).is_file())
    key = (str(folder), weights.stat().st_mtime_ns, weights.stat().st_size)
    if key in _LOADED:
        emb = copy.copy(_LOADED[key])  # the same modules, under the name asked for
        emb.name = name
        return emb
    try:
        cfg = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise MitextureError(unreadable_message("the CLIP config", folder, exc)) from None
    model_type = cfg.get("model_type")
    if model_type == "clip":
        from transformers import CLIPModel as cls

        image_size = (cfg.get("vision_config") or {}).get("image_size", 224)
    elif model_type == "clip_vision_model":
        from transformers import CLIPVisionModelWithProjection as cls

        image_size = cfg.get("image_size", 224)
    else:
        raise MitextureError(
            f"'{name}' is not a CLIP model (config.json says model_type {model_type!r}, "
            "expected 'clip' or 'clip_vision_model')"
        )
    try:
        with quiet_libraries():
            model = cls.from_pretrained(folder)
    except Exception as exc:
        raise MitextureError(unreadable_message(f"CLIP '{name}'", folder, exc)) from None
    model = model.float().eval().requires_grad_(False)
    pre_path = folder / "preprocessor_config.json"
    try:
        pre_cfg = json.loads(pre_path.read_text()) if pre_path.is_file() else None
    except (OSError, ValueError) as exc:
        raise MitextureError(
            unreadable_message("the CLIP preprocessor config", folder, exc)
        ) from None
    preprocess = ClipPreprocess.from_config(pre_cfg, int(image_size))
    # only the image tower is kept: a CLIPModel's text half is never used here
    emb = ClipEmbedder(folder, model.vision_model, model.visual_projection, preprocess, name)
    _LOADED[key] = emb
    return emb


def clip_similarity(photos, views, model: ClipEmbedder | str | os.PathLike) -> dict[str, Any]:
    """CLIP image-feature similarity between two image sets, as in the paper.

    ``photos`` and ``views``: RGB images (H, W, 3; float in [0, 1] or uint8), used as given,
    or ``Photos`` / (image, mask) pairs, framed over white first (``frame_for_clip``).
    ``model``: a loaded ``ClipEmbedder`` or what ``load_clip`` takes. Returns
    ``similarity`` (the mean cosine similarity over every photo x view pair), ``per_view``
    (each view's mean over the photos, in the order given) and ``per_photo``.
    """
    emb = model if isinstance(model, ClipEmbedder) else load_clip(model)
    p = emb.embed(emb.rgb_images(photos))
    v = emb.embed(emb.rgb_images(views))
    cos = p @ v.T  # unit rows: the cosine matrix (photos x views)
    return {
        "similarity": float(cos.mean()),
        "per_view": [float(c) for c in cos.mean(0)],
        "per_photo": [float(c) for c in cos.mean(1)],
    }
