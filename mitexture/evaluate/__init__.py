"""Evaluation of results.

``appearance`` scores how well a textured mesh's renders, exposed to the photos (each
texture's renders scaled to the photos' median luminance), match the object's photos: sliced
Wasserstein distances between their foreground colours and between their 7x7 patches, each
reported as a ratio to a flat mean-colour texture on the same mesh, and the renders' fine
detail (mean |Laplacian| of luminance and of opponent chroma) as a ratio to the photos'
(offline, no learned weights). ``clip`` is the paper's CLIP image-feature similarity (when CLIP
weights exist). ``suite.evaluate_run``, the one evaluation of a result folder, runs both
through the result's own renderer, under the run's envmap and any relighting envmaps, for
``mitexture evaluate``, the sweep and the demo. Importing this package is cheap; torch,
transformers and mitsuba load only when something is rendered or embedded.
"""

from __future__ import annotations

from .appearance import (
    block_copy_maps,
    colour_swd,
    detail,
    detail_sums,
    erode,
    evaluate_appearance,
    exposure_factor,
    extract_patches,
    foreground_crop,
    mean_colour_maps,
    patch_swd,
    photo_luminance,
    render_standard_views,
    sliced_wasserstein,
)

__all__ = [
    "block_copy_maps",
    "colour_swd",
    "detail",
    "detail_sums",
    "erode",
    "evaluate_appearance",
    "exposure_factor",
    "extract_patches",
    "foreground_crop",
    "mean_colour_maps",
    "patch_swd",
    "photo_luminance",
    "render_standard_views",
    "sliced_wasserstein",
]
