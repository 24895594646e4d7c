"""Cameras as plain numpy data (no mitsuba import): poses, orbits and the standard views.

Poses are camera-to-world 4x4 matrices in Mitsuba's camera frame (+x left, +y up, looking
down +z). World is Y-up; azimuth 0 puts the camera on the +Z side of the target looking
towards -Z, positive azimuth moves it towards +X, positive elevation moves it up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Camera:
    """A perspective camera: pose, horizontal field of view and image size."""

    to_world: np.ndarray
    """(4, 4) camera-to-world in Mitsuba's frame."""
    fov_x_deg: float = 40.0
    """Horizontal field of view in degrees."""
    width: int = 256
    height: int = 256

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.to_world)[:3, 3]

    def with_size(self, width: int, height: int | None = None) -> Camera:
        """Same pose and fov, another image size."""
        return Camera(self.to_world, self.fov_x_deg, int(width), int(height or width))


def look_at(origin, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world (Mitsuba frame) for a camera at ``origin`` looking at ``target``."""
    origin = np.asarray(origin, np.float64)
    target = np.asarray(target, np.float64)
    up = np.asarray(up, np.float64)
    fwd = target - origin
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)
    if np.linalg.norm(left) < 1e-8:  # looking straight up/down: pick another up
        left = np.cross(np.array([0.0, 0.0, 1.0]), fwd)
    left /= np.linalg.norm(left)
    new_up = np.cross(fwd, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, fwd, origin
    return m


def orbit_camera(
    azimuth_deg: float,
    elevation_deg: float,
    distance: float,
    target=(0.0, 0.0, 0.0),
    fov_x_deg: float = 40.0,
    width: int = 256,
    height: int | None = None,
) -> Camera:
    """A camera on a sphere around ``target`` (angles in degrees, see module docstring)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    target = np.asarray(target, np.float64)
    offset = distance * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    return Camera(look_at(target + offset, target), fov_x_deg, width, height or width)


def framing_distance(radius: float, fov_deg: float, margin: float = 1.1) -> float:
    """Distance at which a sphere of ``radius`` fills the (smaller) field of view."""
    return margin * radius / np.sin(np.radians(fov_deg) / 2)


STANDARD_VIEWS = {
    "left_front": -45.0,
    "right_front": 45.0,
    "left_back": -135.0,
    "right_back": 135.0,
}
"""Azimuths (degrees) of the 4 evaluation views of the paper; 'left' is the viewer's left
when facing the object's front (+Z)."""


def standard_views(
    center, radius: float, *, res: int = 256, fov_deg: float = 40.0, elevation_deg: float = 15.0
) -> dict[str, Camera]:
    """The 4 standard views framing the bounding sphere (center, radius)."""
    dist = framing_distance(radius, fov_deg)
    return {
        name: orbit_camera(az, elevation_deg, dist, center, fov_deg, res)
        for name, az in STANDARD_VIEWS.items()
    }
