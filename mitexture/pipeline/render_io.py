"""Where the pipeline's display helpers used to live: they are :mod:`mitexture.display` now.

A re-export kept while ``fit``, ``relight`` and ``report`` still import from here.
"""

from __future__ import annotations

from ..display import contact_sheet, save_render_png, to_display

__all__ = ["contact_sheet", "save_render_png", "to_display"]
