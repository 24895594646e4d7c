"""Offline evaluation of results (no learned weights).

``appearance`` scores how well a textured mesh's renders match the object's photos: sliced
Wasserstein distances between their foreground colours and between their 7x7 patches, each
reported as a ratio to a flat mean-colour texture on the same mesh. Importing this package is
cheap; torch and mitsuba load only when something is rendered.
"""

from __future__ import annotations

from .appearance import (
    block_copy_maps,
    colour_swd,
    evaluate_appearance,
    evaluate_result,
    extract_patches,
    foreground_crop,
    mean_colour_maps,
    patch_swd,
    render_standard_views,
    sliced_wasserstein,
)

__all__ = [
    "block_copy_maps",
    "colour_swd",
    "evaluate_appearance",
    "evaluate_result",
    "extract_patches",
    "foreground_crop",
    "mean_colour_maps",
    "patch_swd",
    "render_standard_views",
    "sliced_wasserstein",
]
