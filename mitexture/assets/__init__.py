"""Inputs: meshes (trimesh, xatlas for missing UVs), images and masks, envmaps, calibrated views.

Contracts shared by every other package:

* ``MeshData.uv`` follows Mitsuba's lookup rule: uv (0, 0) is the top-left texel, row 0 of the
  texture array. (trimesh stores OBJ-style uvs with the origin bottom-left; loaders flip v.)
* Texture maps are numpy/torch arrays (H, W, C) whose row 0 is the top of the image.
* Vertices stay in the input's own coordinates; any normalisation is a separate transform.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MeshData:
    """A triangle mesh ready for Mitsuba: one uv and one normal per vertex (seams split)."""

    vertices: np.ndarray
    """(V, 3) float64, the input's own coordinates (multi-node scenes already merged): kept
    exact for meshes far from the origin or at any scale; the renderer works in a unit frame
    (``assets.mesh.normalization``)."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices."""
    uv: np.ndarray
    """(V, 2) float32 texture coordinates, (0, 0) = top-left texel (Mitsuba's lookup rule)."""
    normals: np.ndarray
    """(V, 3) float32 unit vertex normals."""
    source: str = ""
    """Path the mesh was read from ('' for generated meshes)."""
    key: str = ""
    """Content hash of the geometry (used for caches and checkpoints)."""
    notes: list[str] = field(default_factory=list)
    """Warnings collected while loading (dropped faces, generated uvs, ...)."""

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (min, max)."""
        return self.vertices.min(0), self.vertices.max(0)

    @property
    def center(self) -> np.ndarray:
        """Centre of the bounding box."""
        lo, hi = self.bbox
        return (lo + hi) / 2

    @property
    def radius(self) -> float:
        """Radius of the bounding sphere around the bbox centre."""
        return float(np.linalg.norm(self.vertices - self.center, axis=1).max())
