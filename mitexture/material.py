"""The material schema: the PBR maps that every texture, renderer, export and metric shares.

A result's surface is Mitsuba's ``principled`` BSDF driven by three maps. In memory each map
is a float32 (H, W, C) array or tensor, row 0 = top, every value LINEAR:

==========  ========  ==================  =====================  ==================
map         channels  packed channels     8-bit files            principled BSDF
==========  ========  ==================  =====================  ==================
albedo      3         0:3 (RGB)           sRGB-encoded           ``base_color``
roughness   1         3:4                 linear (grayscale)     ``roughness``
metallic    1         4:5                 linear (grayscale)     ``metallic``
==========  ========  ==================  =====================  ==================

The texture parameterisations hold the three stacked in :data:`MAPS` order as one packed
(:data:`PACKED_CHANNELS`, H, W) tensor, sliced by :data:`SLICES`. This module owns that
schema alone; it imports nothing (no numpy, torch or mitsuba), so any module can use it.
"""

from __future__ import annotations

MAPS = ("albedo", "roughness", "metallic")
"""The maps of a material, in the order they are stacked, rendered and written."""

CHANNELS = {"albedo": 3, "roughness": 1, "metallic": 1}
"""Channels of each map: albedo is RGB, roughness and metallic are scalars."""


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for name in MAPS:
        out[name] = slice(start, start + CHANNELS[name])
        start += CHANNELS[name]
    return out


SLICES = _slices()
"""Each map's channels in the packed tensor: albedo 0:3, roughness 3:4, metallic 4:5."""

PACKED_CHANNELS = sum(CHANNELS.values())
"""Channels of the packed tensor (5)."""

SRGB_MAPS = frozenset({"albedo"})
"""Maps whose 8-bit files are sRGB-encoded (colours); every other map is stored linear."""

BSDF_PARAM = {"albedo": "base_color", "roughness": "roughness", "metallic": "metallic"}
"""The principled BSDF parameter that each map drives."""
