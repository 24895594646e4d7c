"""Rendering: Mitsuba's set-up, the scene, cameras and the Renderer.

Mitsuba and Dr.Jit are imported here and, after :func:`init`, by the Dr.Jit side of ``fit``
(``texture.drjit_*``, ``pipeline.fit_drjit``, ``pipeline.drjit_optim``); nothing else does.

``init()`` picks the Mitsuba variant (``llvm_ad_rgb`` by default, ``cuda_ad_rgb`` when asked
for and available) after making sure Dr.Jit will find a usable libLLVM.
"""

from __future__ import annotations

from .camera import Camera, look_at, orbit_camera, standard_views

__all__ = ["Camera", "look_at", "orbit_camera", "standard_views", "init", "cap_threads"]

_variant: str | None = None


def init(variant: str = "llvm_ad_rgb", threads: int = 0):
    """Import mitsuba with ``variant`` and return the module.

    ``threads`` > 0 caps Dr.Jit's pool and torch's intra-op threads together; left
    uncapped the two pools oversubscribe the cores.
    """
    global _variant
    from .. import _llvm
    from ..errors import MitextureError

    _llvm.check(variant)
    import mitsuba as mi

    if _variant != variant:
        if variant not in mi.variants():
            raise MitextureError(
                f"Mitsuba variant {variant!r} is not available (have: {', '.join(mi.variants())})"
            )
        try:
            mi.set_variant(variant)
        except Exception as exc:  # e.g. cuda variant on a machine without a GPU
            raise MitextureError(f"cannot use Mitsuba variant {variant!r}: {exc}") from None
        _variant = variant
    cap_threads(threads)
    return mi


def cap_threads(threads: int) -> None:
    """Cap Dr.Jit's pool and torch's intra-op threads together at ``threads`` (> 0; 0 leaves
    them as they are). Left uncapped the two pools oversubscribe the cores."""
    if threads > 0:
        import drjit as dr
        import torch

        dr.set_thread_count(threads)
        torch.set_num_threads(threads)
