"""Prompts: the DreamBooth instance prompt and DreamFusion's view-dependent suffixes."""

from __future__ import annotations

VIEWS = ("front", "side", "back", "overhead")


def instance_prompt(template: str, token: str, class_word: str) -> str:
    """``template`` with {token} and {class_word} filled in."""
    return template.format(token=token, class_word=class_word).strip()


def view_name(azimuth_deg: float, elevation_deg: float) -> str:
    """front / side / back / overhead for a camera at (azimuth, elevation); azimuth 0 faces
    the front (+Z). Thresholds as in DreamFusion: overhead above 60 deg, front within
    45 deg of 0, back within 45 deg of 180."""
    if elevation_deg > 60.0:
        return "overhead"
    az = (azimuth_deg + 180.0) % 360.0 - 180.0
    if abs(az) <= 45.0:
        return "front"
    if abs(az) >= 135.0:
        return "back"
    return "side"


def view_prompt(prompt: str, view: str) -> str:
    """``prompt, <view> view``."""
    return f"{prompt}, {view} view"
