"""The offline appearance metric: how close a result's renders look to the object's photos.

Nothing learned is involved, so the number is cheap, deterministic and comparable across runs:

1. Render the 4 standard views (left/right front/back, elevation 15 deg, fov 40 deg, framing
   the mesh's bounding sphere) under the run's envmap, **exposed to the photos**: the linear
   renders of each texture (the result's, each baseline's) are scaled by one factor, so that
   their median object luminance equals the photos' median foreground luminance (linear
   Rec. 709), then clipped and composited over white, as the photos are. Auto-exposed photos
   fix an albedo only up to a brightness scale, and an envmap's file comes at any exposure:
   without this a dim envmap darkens every render, a sunlit one clips it, and the score
   measures the light's brightness instead of the texture. An envmap x4 (or x0.25) gives the
   same views: the same samples, scaled, then exposed back (the clipping comes after).
2. Crop every image, photos and renders alike, to its foreground and resize it so that the
   foreground's longest side is 128 px: photos taken from any distance and renders of any
   size are compared at one scale.
3. **colour SWD**: sliced Wasserstein distance between all foreground sRGB pixels of the
   photos and of the renders (the palette, regardless of where colours sit);
   **patch SWD**: the same between the 7x7 patches that lie fully inside the foreground
   (stride 2) at the 128 px and 64 px scales, averaged (local texture: stripes, dots, grain).
4. Each is divided by the same metric for a flat texture of the photos' mean foreground
   colour (roughness 0.6, metallic 0) on the same mesh under the same light, exposed to the
   photos in the same way (by its own factor): < 1 is better than painting the object one
   colour, 1 is as good, > 1 worse. A second, naive baseline tiles random 32x32 foreground
   blocks of one photo into the texture (real colours and patterns, no placement, shading
   baked in twice); its ratios tell how far below 1 a method that merely copies the photos
   gets.

5. **detail ratios**: the mean |Laplacian| (4-neighbour) of the renders over that of the
   photos, inside the foreground eroded by 3 px (so no stencil reaches the silhouette), on
   the 128 px crops; for **luminance** (Rec. 709 weights of the sRGB values) and for
   **opponent chroma** (|lap(R - G)| + |lap((R + G) / 2 - B)|). 1 is the photos' own amount
   of fine detail; > 1 is grain the photos do not have (per-texel colour speckle shows as a
   chroma ratio far above the luminance one), < 1 a texture blurrier than the photos.

Distances are in sRGB units of [0, 1] and use the 1-Wasserstein distance of each random
projection. The projections and the subsampling are fixed by ``seed`` and shared by a result
and its baselines, so their ratio does not move with sampling noise.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..assets import MeshData
from ..assets.images import REC709_LUMINANCE
from ..errors import MitextureError
from ..material import MAPS

LONGEST = 128
"""Side (px) that every foreground's longest side is resized to."""
PATCH_SIZE = 7
PATCH_STRIDE = 2
PATCH_SCALES = (128, 64)
MAX_POINTS = 20000
"""Points per set that a sliced Wasserstein distance uses (a fixed random subset beyond)."""
DETAIL_ERODE = 3
"""Pixels of foreground a detail measurement keeps away from the background."""
BASELINE_ROUGHNESS = 0.6
BASELINE_METALLIC = 0.0
EXPOSURE_FLOOR = 1e-8
"""A median object luminance at or below this is a black render: it is left unexposed."""

Pair = tuple[np.ndarray, np.ndarray]
"""(image (H, W, 3) sRGB over white in [0, 1], mask (H, W) in [0, 1], > 0.5 = foreground)."""


# --------------------------------------------------------------------------- distances
def sliced_wasserstein(
    a: np.ndarray,
    b: np.ndarray,
    n_proj: int = 256,
    seed: int = 0,
    max_points: int = MAX_POINTS,
) -> float:
    """Sliced 1-Wasserstein distance between point sets ``a`` (N, D) and ``b`` (M, D).

    The mean over ``n_proj`` random unit directions of the exact 1-Wasserstein distance
    between the two projected empirical distributions (for N != M their quantile functions
    are compared on the union of both sets' quantile levels, which is exact). In 1D it is
    the plain W1 distance (``scipy.stats.wasserstein_distance``). Sets larger than
    ``max_points`` are replaced by a random subset chosen from (seed, set size) alone, so the
    result is deterministic given ``seed`` and symmetric in ``a`` and ``b``. 1D arrays are
    taken as (N, 1).
    """
    a, b = _as_points(a, "a"), _as_points(b, "b")
    if a.shape[1] != b.shape[1]:
        raise MitextureError(f"point sets differ in dimension: {a.shape[1]} vs {b.shape[1]}")
    pa = _sorted_projections(a, n_proj, seed, max_points)
    pb = _sorted_projections(b, n_proj, seed, max_points)
    return _swd_sorted(pa, pb)


def _directions(d: int, n_proj: int, seed: int) -> np.ndarray:
    """(n_proj, d) random unit vectors, a function of (d, n_proj, seed) only."""
    theta = np.random.default_rng(seed).standard_normal((int(n_proj), d))
    return theta / np.linalg.norm(theta, axis=1, keepdims=True)


def _sorted_projections(x: np.ndarray, n_proj: int, seed: int, max_points: int) -> np.ndarray:
    """(n_proj, n) float32: the (subsampled) points projected on each direction, sorted."""
    x = _subsample(x, max_points, seed)
    theta = _directions(x.shape[1], n_proj, seed).astype(np.float32)
    # float32 halves the cost of the product and of the sorts (the sums stay float64);
    # one contiguous row per direction sorts several times faster than strided columns
    proj = theta @ x.astype(np.float32).T
    proj.sort(axis=1)
    return proj


def _swd_sorted(pa: np.ndarray, pb: np.ndarray) -> float:
    """The sliced distance from two sets' sorted projections (same directions)."""
    return float(np.mean(_w1_sorted(pa, pb)))


def _as_points(x, name: str) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise MitextureError(f"point set {name} must be (N, D), got shape {x.shape}")
    if len(x) == 0:
        raise MitextureError(f"point set {name} is empty")
    if not np.isfinite(x).all():
        raise MitextureError(f"point set {name} holds NaN/inf values")
    return x


def _subsample(x: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    n = len(x)
    if n <= max_points:
        return x
    # keyed by (seed, n) only: swapping a and b keeps each set's subset, hence symmetry
    idx = np.random.default_rng([int(seed), n]).choice(n, int(max_points), replace=False)
    return x[np.sort(idx)]


def _w1_sorted(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Per row, W1 between the empirical distributions of sorted rows (P, N) and (P, M)."""
    n, m = pa.shape[1], pb.shape[1]
    if n == m:
        return np.abs(pa - pb).mean(1, dtype=np.float64)
    # both quantile functions are step functions; between consecutive levels of the union
    # of {i/n} and {j/m} each is constant, so W1 = sum of width * |difference| is exact
    levels = np.union1d(np.arange(1, n + 1) / n, np.arange(1, m + 1) / m)
    widths = np.diff(levels, prepend=0.0)
    mid = levels - widths / 2
    ia = np.minimum((mid * n).astype(np.int64), n - 1)
    ib = np.minimum((mid * m).astype(np.int64), m - 1)
    return np.abs(pa[:, ia] - pb[:, ib]) @ widths


# --------------------------------------------------------------------------- image features
def foreground_crop(
    image: np.ndarray, mask: np.ndarray, longest: int = LONGEST
) -> tuple[np.ndarray, np.ndarray]:
    """Crop ``image`` (H, W, 3) and ``mask`` (H, W) to the bounding box of ``mask > 0.5`` and
    resize both so that the box's longest side is ``longest`` px (aspect kept).

    Resizing is antialiased bilinear (area-like when shrinking). The image is taken to be
    composited over white with the mask as alpha (as ``load_photos`` and renders are):
    foreground pixels are un-composited by their resized alpha, so the fringe of the
    silhouette keeps the object's colour. Returns the image clipped to [0, 1] and the resized
    mask re-thresholded to float32 0/1. Raises MitextureError for an empty foreground.
    """
    image, mask = np.asarray(image, np.float32), np.asarray(mask, np.float32)
    if image.ndim != 3 or image.shape[2] < 3 or mask.shape != image.shape[:2]:
        raise MitextureError(
            f"image {image.shape} and mask {mask.shape} must be (H, W, 3) and (H, W)"
        )
    fg = mask > 0.5
    if not fg.any():
        raise MitextureError("the image has an empty foreground (mask > 0.5 nowhere)")
    rows, cols = np.flatnonzero(fg.any(1)), np.flatnonzero(fg.any(0))
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    img, msk = image[y0:y1, x0:x1, :3], np.clip(mask[y0:y1, x0:x1], 0.0, 1.0)
    h, w = msk.shape
    s = longest / max(h, w)
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    if (nh, nw) != (h, w):
        img = np.stack([_resize(img[..., c], nw, nh) for c in range(3)], -1)
        msk = _resize(msk, nw, nh)
    fg = msk > 0.5
    if not fg.any():
        raise MitextureError(f"the foreground vanishes when resized to {longest} px")
    # image = colour * a + (1 - a) holds before and after a (linear) resize, so the
    # silhouette's partly covered pixels can be un-composited: without this, their white
    # share would enter the palette and the patches as a colour the object does not have
    a = np.maximum(msk, 0.5)[..., None]
    img = np.where(fg[..., None], (img - (1.0 - a)) / a, img)
    return np.clip(img, 0.0, 1.0).astype(np.float32), fg.astype(np.float32)


def _resize(channel: np.ndarray, width: int, height: int) -> np.ndarray:
    from PIL import Image

    # PIL's bilinear filter widens its support when shrinking: an antialiased, area-like
    # reduction, and plain bilinear when enlarging (small renders of a small object)
    im = Image.fromarray(np.ascontiguousarray(channel, np.float32))
    return np.asarray(im.resize((width, height), Image.Resampling.BILINEAR), np.float32)


def extract_patches(
    image: np.ndarray, mask: np.ndarray, size: int = PATCH_SIZE, stride: int = PATCH_STRIDE
) -> np.ndarray:
    """(N, size * size * 3) float32: every ``size`` x ``size`` patch of ``image`` whose pixels
    all have ``mask > 0.5``, taken on a grid of top-left corners with step ``stride``.

    Patches touching the background are left out: their white pixels would compare the
    silhouettes, which the meshes fix, instead of the texture.
    """
    from numpy.lib.stride_tricks import sliding_window_view

    image, mask = np.asarray(image, np.float32)[..., :3], np.asarray(mask) > 0.5
    if min(mask.shape) < size:
        return np.zeros((0, size * size * 3), np.float32)
    inside = sliding_window_view(mask, (size, size))[::stride, ::stride].all(axis=(-2, -1))
    windows = sliding_window_view(image, (size, size), axis=(0, 1))[::stride, ::stride]
    patches = windows[inside]  # (N, 3, size, size)
    return np.ascontiguousarray(patches.transpose(0, 2, 3, 1)).reshape(len(patches), -1)


def erode(mask: np.ndarray, r: int = DETAIL_ERODE) -> np.ndarray:
    """``mask > 0.5`` eroded by a (2r+1)^2 square: the pixels whose every neighbour within
    ``r`` px (rows and columns) is foreground; the image border counts as background."""
    from numpy.lib.stride_tricks import sliding_window_view

    fg = np.pad(np.asarray(mask) > 0.5, r, constant_values=False)
    if r == 0:
        return fg
    k = 2 * r + 1
    # separable: a square's erosion is the row erosion of the column erosion
    cols = sliding_window_view(fg, k, axis=0).all(-1)
    return sliding_window_view(cols, k, axis=1).all(-1)


def _laplacian(x: np.ndarray) -> np.ndarray:
    """The 4-neighbour Laplacian of (H, W) ``x`` (edges replicated; the eroded masks it is
    read under keep away from them)."""
    p = np.pad(x, 1, mode="edge")
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4.0 * x


def detail_sums(image: np.ndarray, mask: np.ndarray, erode_px: int = DETAIL_ERODE):
    """(sum of |lap(luminance)|, sum of opponent-chroma |lap|, pixel count) over ``mask``'s
    foreground eroded by ``erode_px`` of one sRGB (H, W, 3) ``image``: the terms of the
    detail measure (module docstring, 5), summed so a set's mean weighs every pixel alike."""
    img = np.asarray(image, np.float64)[..., :3]
    keep = erode(mask, erode_px)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    w = REC709_LUMINANCE
    lum = _laplacian(w[0] * r + w[1] * g + w[2] * b)
    chroma = np.abs(_laplacian(r - g)) + np.abs(_laplacian(0.5 * (r + g) - b))
    return float(np.abs(lum)[keep].sum()), float(chroma[keep].sum()), int(keep.sum())


def detail(pairs: Sequence[Pair], longest: int = LONGEST) -> dict[str, float]:
    """The mean |Laplacian| of luminance and of opponent chroma of a set of (image, mask)
    pairs, each cropped to its foreground at ``longest`` px (``foreground_crop``): {
    ``luminance``, ``chroma``} (nan when no pixel is ``DETAIL_ERODE`` px inside a
    foreground)."""
    return _detail_of([foreground_crop(im, m, longest) for im, m in _pairs(pairs)])


def _detail_of(crops: Sequence[Pair]) -> dict[str, float]:
    sums = np.array([detail_sums(im, m) for im, m in crops], np.float64).sum(0)
    n = sums[2]
    return {
        "luminance": float(sums[0] / n) if n else float("nan"),
        "chroma": float(sums[1] / n) if n else float("nan"),
    }


@dataclass
class _Features:
    """What the metric compares for one set of images, computed once per set."""

    colours: np.ndarray  # (N, 3) foreground sRGB pixels at LONGEST
    patches: dict[int, np.ndarray]  # scale -> (N, size * size * 3)
    detail: dict[str, float]  # mean |Laplacian| of luminance and chroma at LONGEST
    _sorted: dict = field(default_factory=dict)

    def sorted(self, key, n_proj: int, seed: int) -> np.ndarray:
        """Sorted projections of the colours (key "colour") or of the patches at scale
        ``key``, cached: the photos' are reused against every render set."""
        k = (key, int(n_proj), int(seed))
        if k not in self._sorted:
            x = self.colours if key == "colour" else self.patches[key]
            self._sorted[k] = _sorted_projections(
                np.asarray(x, np.float64), n_proj, seed, MAX_POINTS
            )
        return self._sorted[k]


def _pairs(images) -> list[Pair]:
    """A ``Photos`` object or a sequence of (image, mask) pairs, as a list of pairs."""
    if hasattr(images, "images") and hasattr(images, "masks"):
        return list(zip(images.images, images.masks, strict=True))
    pairs = list(images)
    if not pairs:
        raise MitextureError("no images to evaluate")
    return pairs


def _features(
    pairs: Sequence[Pair],
    *,
    longest: int = LONGEST,
    size: int = PATCH_SIZE,
    stride: int = PATCH_STRIDE,
    scales: Sequence[int] = PATCH_SCALES,
    what: str = "images",
) -> _Features:
    crops: dict[int, list[Pair]] = {}
    for s in {longest, *scales}:
        crops[s] = [foreground_crop(im, m, s) for im, m in pairs]
    colours = np.concatenate([im[m > 0.5] for im, m in crops[longest]])
    patches = {}
    for s in scales:
        p = [extract_patches(im, m, size, stride) for im, m in crops[s]]
        patches[s] = np.concatenate(p)
        if len(patches[s]) == 0:
            raise MitextureError(
                f"no {size}x{size} patch lies inside the foreground of the {what} at {s} px"
            )
    return _Features(colours, patches, _detail_of(crops[longest]))


def _swd(fa: _Features, fb: _Features, n_proj: int, seed: int) -> tuple[float, float]:
    """(colour SWD, patch SWD averaged over the scales) between two feature sets."""

    def d(key):
        return _swd_sorted(fa.sorted(key, n_proj, seed), fb.sorted(key, n_proj, seed))

    return d("colour"), float(np.mean([d(s) for s in fa.patches]))


def _detail_ratios(photos: _Features, renders: _Features) -> dict[str, float]:
    """``luminance_detail_ratio`` and ``chroma_detail_ratio``: renders' over photos'."""
    return {
        f"{k}_detail_ratio": _ratio(renders.detail[k], photos.detail[k])
        for k in ("luminance", "chroma")
    }


def colour_swd(
    photos, renders, *, longest: int = LONGEST, n_proj: int = 256, seed: int = 0
) -> float:
    """Sliced Wasserstein distance between the foreground sRGB pixels of two image sets.

    ``photos`` and ``renders``: ``Photos`` or sequences of (image, mask) pairs, uncropped;
    each image is first cropped to its foreground at ``longest`` px (``foreground_crop``).
    """
    fa = _features(_pairs(photos), longest=longest, scales=(), what="photos")
    fb = _features(_pairs(renders), longest=longest, scales=(), what="renders")
    return sliced_wasserstein(fa.colours, fb.colours, n_proj, seed)


def patch_swd(
    photos,
    renders,
    *,
    size: int = PATCH_SIZE,
    stride: int = PATCH_STRIDE,
    scales: Sequence[int] = PATCH_SCALES,
    n_proj: int = 256,
    seed: int = 0,
) -> float:
    """Sliced Wasserstein distance between the ``size`` x ``size`` foreground patches of two
    image sets (``extract_patches``), averaged over the foreground sizes ``scales`` (px).

    Inputs as for ``colour_swd``; raises MitextureError when a set has no patch at a scale.
    """
    kw = dict(longest=max(scales), size=size, stride=stride, scales=scales)
    fa = _features(_pairs(photos), what="photos", **kw)
    fb = _features(_pairs(renders), what="renders", **kw)
    return float(
        np.mean([sliced_wasserstein(fa.patches[s], fb.patches[s], n_proj, seed) for s in scales])
    )


# --------------------------------------------------------------------------- baselines
def _resolution(res) -> tuple[int, int]:
    return (int(res), int(res)) if np.isscalar(res) else (int(res[0]), int(res[1]))


def _flat_maps(albedo_linear: np.ndarray) -> dict[str, np.ndarray]:
    h, w = albedo_linear.shape[:2]
    return {
        "albedo": np.ascontiguousarray(albedo_linear, np.float32),
        "roughness": np.full((h, w, 1), BASELINE_ROUGHNESS, np.float32),
        "metallic": np.full((h, w, 1), BASELINE_METALLIC, np.float32),
    }


def _mean_colour_from(colours: np.ndarray, res) -> dict[str, np.ndarray]:
    from ..assets.images import srgb_to_linear

    h, w = _resolution(res)
    mean = np.asarray(colours, np.float64).mean(0)
    # the photos are sRGB, the albedo map is linear
    albedo = np.broadcast_to(srgb_to_linear(mean).astype(np.float32), (h, w, 3))
    return _flat_maps(albedo)


def mean_colour_maps(photos, res, *, longest: int = LONGEST) -> dict[str, np.ndarray]:
    """Flat maps of resolution ``res`` (int or (H, W)): albedo = the photos' mean foreground
    sRGB colour decoded to linear, roughness 0.6, metallic 0.

    The mean is over the foreground pixels of the ``longest``-px crops, so every photo weighs
    by its foreground's shape, not by its file's resolution.
    """
    feats = _features(_pairs(photos), longest=longest, scales=(), what="photos")
    return _mean_colour_from(feats.colours, res)


def block_copy_maps(photos, res, block: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    """The naive baseline: the whole texture (``res``, int or (H, W)) tiled with random
    ``block`` x ``block`` blocks lying fully inside the foreground of the first photo.

    The photo is first cropped to its foreground with its longest side half the texture's
    (about the share of a uv atlas one side of an object takes), so its patterns land on the
    mesh near their photographed scale. Textures under 4 blocks wide get smaller blocks; a
    photo with no fully foreground block gives the blocks with the most foreground. The sRGB
    blocks become linear albedo; roughness 0.6, metallic 0.
    """
    from ..assets.images import srgb_to_linear

    h, w = _resolution(res)
    image, mask = _pairs(photos)[0]
    b = max(1, min(int(block), min(h, w) // 4))
    img, fg = foreground_crop(image, mask, max(max(h, w) // 2, 2 * b))
    b = min(b, *fg.shape)
    # foreground pixel count of every b x b block, from a summed-area table
    sat = np.pad(np.cumsum(np.cumsum(fg > 0.5, 0), 1), ((1, 0), (1, 0)))
    count = sat[b:, b:] - sat[:-b, b:] - sat[b:, :-b] + sat[:-b, :-b]
    corners = np.argwhere(count == count.max())
    ny, nx = -(-h // b), -(-w // b)
    picks = corners[np.random.default_rng(seed).integers(len(corners), size=ny * nx)]
    blocks = np.stack([img[y : y + b, x : x + b] for y, x in picks]).reshape(ny, nx, b, b, 3)
    tiled = blocks.transpose(0, 2, 1, 3, 4).reshape(ny * b, nx * b, 3)[:h, :w]
    return _flat_maps(srgb_to_linear(tiled))


# --------------------------------------------------------------------------- exposure
def _luminance(rgb: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.float64)[..., :3] @ np.asarray(REC709_LUMINANCE, np.float64)


def photo_luminance(colours: np.ndarray) -> float:
    """The median linear (Rec. 709) luminance of foreground sRGB ``colours`` (N, 3): the
    brightness the photos' auto exposure gave the object, which renders are exposed to."""
    from ..assets.images import srgb_to_linear

    colours = np.asarray(colours, np.float64)
    if colours.ndim != 2 or colours.shape[1] < 3 or len(colours) == 0:
        raise MitextureError(f"expected (N, 3) foreground colours, got shape {colours.shape}")
    return float(np.median(_luminance(srgb_to_linear(colours[:, :3]))))


def exposure_factor(renders: Sequence[np.ndarray], target: float) -> float:
    """The factor that scales linear premultiplied RGBA ``renders`` (H, W, 4) so that the
    median luminance of their object pixels (coverage > 0.5, un-premultiplied), all renders
    together, is ``target``. 1.0 when the object is black (nothing to expose)."""
    lum = []
    for rgba in renders:
        rgba = np.asarray(rgba, np.float32)
        a = rgba[..., 3]
        fg = a > 0.5
        lum.append(_luminance(rgba[fg][:, :3] / a[fg][:, None]))
    lum = np.concatenate(lum) if lum else np.zeros(0)
    if lum.size == 0:
        raise MitextureError("the renders show no foreground to expose")
    median = float(np.median(lum))
    return float(target) / median if median > EXPOSURE_FLOOR else 1.0


def _exposed(rgba: np.ndarray, k: float) -> np.ndarray:
    """A linear premultiplied RGBA render with its colour (not its coverage) scaled by k."""
    out = np.array(rgba, np.float32, copy=True)
    out[..., :3] *= np.float32(k)
    return out


# --------------------------------------------------------------------------- rendering
def _make_renderer(
    mesh, texture_res, envmap, envmap_scale, envmap_rotation_deg, max_depth, variant
):
    from ..config import EnvmapConfig, RenderConfig
    from ..render.bridge import make_renderer

    return make_renderer(
        mesh,
        envmap,
        RenderConfig(max_depth=max_depth, variant=variant),
        EnvmapConfig(scale=envmap_scale, rotation_deg=envmap_rotation_deg),
        texture_res=texture_res,
    )


def _texture_res(maps: dict) -> tuple[int, int]:
    if "albedo" not in maps:
        raise MitextureError("texture maps lack albedo")
    return tuple(np.asarray(maps["albedo"]).shape[:2])


def _render_linear(renderer, mesh: MeshData, maps: dict, res: int, spp: int) -> list:
    """The 4 standard views' linear premultiplied RGBA renders of ``maps``."""
    from ..render.camera import standard_views

    missing = [k for k in MAPS if k not in maps]
    if missing:
        raise MitextureError(f"texture maps lack {', '.join(missing)}")
    maps = {k: maps[k] for k in MAPS}
    out = []
    for i, (name, cam) in enumerate(standard_views(mesh.center, mesh.radius, res=res).items()):
        # a fixed seed per view: a result and its baselines see the same sample pattern
        rgba = renderer.render_image(maps, cam, spp=spp, seed=i)
        if not (rgba[..., 3] > 0.5).any():
            raise MitextureError(f"the {name} render shows no foreground: the mesh is not in view")
        out.append(rgba)
    return out


def _display_pairs(renders: Sequence[np.ndarray], k: float = 1.0) -> list[Pair]:
    """Linear renders exposed by ``k``, clipped, sRGB-encoded over white, with their masks."""
    from ..display import to_display

    return [
        (
            to_display(_exposed(rgba, k) if k != 1.0 else rgba).astype(np.float32),
            np.clip(rgba[..., 3], 0.0, 1.0).astype(np.float32),
        )
        for rgba in renders
    ]


def _render_views(renderer, mesh: MeshData, maps: dict, res: int, spp: int) -> list[Pair]:
    return _display_pairs(_render_linear(renderer, mesh, maps, res, spp))


def render_standard_views(
    mesh: MeshData,
    maps: dict,
    envmap: np.ndarray,
    *,
    envmap_scale: float = 1.0,
    envmap_rotation_deg: float = 0.0,
    res: int = 256,
    spp: int = 64,
    max_depth: int = 2,
    variant: str = "llvm_ad_rgb",
) -> list[Pair]:
    """The 4 standard views of ``mesh`` with ``maps`` (linear albedo, roughness, metallic)
    under ``envmap`` at its given brightness (not exposed to any photos): [(image sRGB over
    white (res, res, 3), mask (res, res))] in the order left_front, right_front, left_back,
    right_back. Raises MitextureError when a view shows no foreground."""
    r = _make_renderer(
        mesh, _texture_res(maps), envmap, envmap_scale, envmap_rotation_deg, max_depth, variant
    )
    return _render_views(r, mesh, maps, res, spp)


# --------------------------------------------------------------------------- the metric
def _ratio(value: float, base: float) -> float:
    return value / base if base > 0 else float("nan")  # a zero baseline: flat-colour photos


class AppearanceScorer:
    """The appearance metric of maps on one mesh against one photo set, under one envmap at a
    time (``set_envmap`` swaps it).

    The photos' features (crops, patches and their sorted projections, their median
    luminance) and the renderer are built once, so scoring a result under several envmaps,
    or several results on the same mesh, pays for them once. ``render`` gives the standard
    views, exposed to the photos, that ``score`` accepts, so other metrics (CLIP) can use the
    very renders the appearance metric scored.
    """

    def __init__(
        self,
        mesh: MeshData,
        photos,
        envmap: np.ndarray,
        *,
        texture_res: int | tuple[int, int],
        envmap_scale: float = 1.0,
        envmap_rotation_deg: float = 0.0,
        max_depth: int = 2,
        variant: str = "llvm_ad_rgb",
        n_proj: int = 256,
        seed: int = 0,
        renderer=None,
        match_exposure: bool = True,
    ):
        """``renderer``: a Renderer of ``mesh`` lit as wanted (e.g. a result's own,
        :meth:`~mitexture.pipeline.result.Result.renderer`); built from ``envmap`` and the
        lighting arguments when None. ``match_exposure``: expose every texture's renders to
        the photos (module docstring, 1); False renders the envmap as given."""
        self.mesh = mesh
        self.pairs = _pairs(photos)
        self.n_proj, self.seed = int(n_proj), int(seed)
        self.match_exposure = bool(match_exposure)
        self._photo_feats = _features(self.pairs, what="photos")
        self.photo_luminance = photo_luminance(self._photo_feats.colours)
        """The photos' median foreground luminance (linear): what renders are exposed to."""
        self.renderer = renderer or _make_renderer(
            mesh,
            _resolution(texture_res),
            envmap,
            envmap_scale,
            envmap_rotation_deg,
            max_depth,
            variant,
        )

    def set_envmap(
        self, envmap: np.ndarray, *, scale: float = 1.0, rotation_deg: float = 0.0
    ) -> None:
        """Light every later render with ``envmap`` (H, W, 3 linear), ``scale`` and a
        rotation about +Y, without rebuilding the scene."""
        self.renderer.set_envmap(np.asarray(envmap, np.float32), scale, rotation_deg)

    def render_exposed(
        self, maps: dict, *, res: int = 256, spp: int = 64
    ) -> tuple[list[Pair], float]:
        """The 4 standard views of ``maps`` under the current envmap, exposed to the photos,
        and the factor their linear renders were scaled by (1.0 when matching is off)."""
        renders = _render_linear(self.renderer, self.mesh, maps, res, spp)
        k = exposure_factor(renders, self.photo_luminance) if self.match_exposure else 1.0
        return _display_pairs(renders, k), k

    def render(self, maps: dict, *, res: int = 256, spp: int = 64) -> list[Pair]:
        """The 4 standard views of ``maps`` under the current envmap, exposed to the photos
        (``render_exposed`` without the factor)."""
        return self.render_exposed(maps, res=res, spp=spp)[0]

    def _score_views(self, views: Sequence[Pair]) -> dict:
        feats = _features(views, what="renders")
        colour, patch = _swd(self._photo_feats, feats, self.n_proj, self.seed)
        return {
            "colour_swd": colour,
            "patch_swd": patch,
            **_detail_ratios(self._photo_feats, feats),
            "detail": feats.detail,
        }

    def _score_baseline(self, maps: dict, res: int, spp: int) -> dict:
        views, k = self.render_exposed(maps, res=res, spp=spp)
        return {**self._score_views(views), "exposure": k}

    def score(
        self,
        maps: dict,
        *,
        res: int = 256,
        spp: int = 64,
        views: Sequence[Pair] | None = None,
        exposure: float | None = None,
        baselines: bool = True,
    ) -> dict:
        """The scores of ``maps`` (keys as ``evaluate_appearance`` returns them).

        ``views``: the standard views of ``maps`` already rendered by ``render_exposed`` at
        ``res`` and ``spp`` under the current envmap, ``exposure`` the factor it gave
        (recorded only); both come from here when ``views`` is None. The baselines are always
        rendered here, at the maps' resolution, with the same seeds and projections, each
        exposed on its own (a flat colour's median is not the result's).
        """
        t0 = time.perf_counter()
        if views is None:
            views, exposure = self.render_exposed(maps, res=res, spp=spp)
        elif len(views) != 4:
            raise MitextureError(f"expected the 4 standard views, got {len(views)} images")
        out: dict = self._score_views(views)
        out["exposure"] = None if exposure is None else float(exposure)
        out["photo_detail"] = dict(self._photo_feats.detail)
        if baselines:
            tex_res = _texture_res(maps)
            mean_maps = _mean_colour_from(self._photo_feats.colours, tex_res)
            mc = self._score_baseline(mean_maps, res, spp)
            block = block_copy_maps(self.pairs, tex_res, seed=self.seed)
            bc = self._score_baseline(block, res, spp)
            for d in (out, bc):
                d["colour_ratio"] = _ratio(d["colour_swd"], mc["colour_swd"])
                d["patch_ratio"] = _ratio(d["patch_swd"], mc["patch_swd"])
            out["baseline_mean_colour"] = mc
            out["baseline_block_copy"] = bc
        out.update(
            exposure_matched=self.match_exposure,
            photo_luminance=self.photo_luminance,
            n_photos=len(self.pairs),
            res=int(res),
            spp=int(spp),
        )
        out["seconds"] = time.perf_counter() - t0
        return out


def evaluate_appearance(
    mesh: MeshData,
    maps: dict,
    photos,
    envmap: np.ndarray,
    *,
    envmap_scale: float = 1.0,
    envmap_rotation_deg: float = 0.0,
    res: int = 256,
    spp: int = 64,
    max_depth: int = 2,
    variant: str = "llvm_ad_rgb",
    baselines: bool = True,
    n_proj: int = 256,
    seed: int = 0,
    views: Sequence[Pair] | None = None,
    match_exposure: bool = True,
) -> dict:
    """Score ``maps`` on ``mesh`` against ``photos`` (``Photos`` or (image, mask) pairs).

    Returns ``colour_swd``, ``patch_swd``, ``luminance_detail_ratio`` and
    ``chroma_detail_ratio`` (the renders' mean |Laplacian| over the photos'; 1 = the photos'
    own fine detail), ``detail`` and ``photo_detail`` (those means) and, with ``baselines``,
    ``colour_ratio`` and ``patch_ratio`` (each divided by the mean-colour baseline's; < 1 is
    better than a flat colour), ``baseline_mean_colour`` {colour_swd, patch_swd, the detail
    ratios, detail, exposure} and ``baseline_block_copy`` (the same plus colour_ratio,
    patch_ratio); ``exposure`` (the factor the linear renders were scaled by to meet the
    photos' median luminance ``photo_luminance``; each baseline has its own) and
    ``exposure_matched``; also ``n_photos``, ``res``, ``spp`` and ``seconds``. The baselines
    use the maps' resolution and the same renderer, seeds and projections as the result.
    ``views``: the result's standard views, when already rendered
    (``AppearanceScorer.render_exposed`` with the same envmap, res and spp;
    ``render_standard_views`` when ``match_exposure`` is False). ``match_exposure``: False
    scores the renders at the envmap's own brightness.
    """
    t0 = time.perf_counter()
    scorer = AppearanceScorer(
        mesh,
        photos,
        envmap,
        texture_res=_texture_res(maps),
        envmap_scale=envmap_scale,
        envmap_rotation_deg=envmap_rotation_deg,
        max_depth=max_depth,
        variant=variant,
        n_proj=n_proj,
        seed=seed,
        match_exposure=match_exposure,
    )
    out = scorer.score(maps, res=res, spp=spp, views=views, baselines=baselines)
    out["seconds"] = time.perf_counter() - t0  # with the scene build and the photos' features
    return out
