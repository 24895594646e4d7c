"""Calibrated view folders in the NeRF-synthetic / nerfstudio layout.

On disk: ``transforms.json`` with ``camera_angle_x`` (radians, horizontal field of view) and
``frames[].file_path`` (relative to the folder, extension optional) plus
``frames[].transform_matrix`` (camera-to-world, OpenGL camera frame: x right, y up, looking
down -z). In memory (:class:`Views`) poses are Mitsuba ``to_world`` matrices (x left, y up,
looking down +z): ``to_world = c2w_gl @ diag(-1, 1, -1, 1)``; the same matrix converts back.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mitexture.assets.images import load_image_saturation, save_exr, save_png
from mitexture.errors import MitextureError
from mitexture.files import write_json

__all__ = ["GL_TO_MITSUBA", "Views", "load_views", "save_views"]

PathLike = str | os.PathLike

# Flips camera x and z: OpenGL (right, up, -forward) <-> Mitsuba (left, up, forward).
# Its own inverse, so it converts in both directions.
GL_TO_MITSUBA = np.diag([-1.0, 1.0, -1.0, 1.0])

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".hdr")


@dataclass
class Views:
    """Posed photos or renders of one object."""

    images: np.ndarray
    """(N, H, W, 4) float32: linear RGB + straight alpha."""
    to_world: np.ndarray
    """(N, 4, 4) float64 camera-to-world in Mitsuba's camera frame."""
    fov_x_deg: float
    """Horizontal field of view in degrees (shared by all frames)."""
    names: list[str]
    """One name per frame (the image file's stem)."""
    saturated: np.ndarray | None = None
    """(N, H, W, 3) bool: the colour channels whose file stored the maximum code (8-bit 255,
    16-bit 65535), in straight colour: clipped, so only a lower bound on the true value.
    None when no view comes from an integer-coded file (EXR / HDR views are not clipped)."""

    def __len__(self) -> int:
        return len(self.images)


def _resolve_image(folder: Path, file_path: str) -> Path | None:
    """The frame's image: the path as given, else with a known image extension added."""
    base = folder / file_path
    if base.is_file():
        return base
    for suffix in _IMAGE_SUFFIXES:
        for candidate in (Path(f"{base}{suffix}"), Path(f"{base}{suffix.upper()}")):
            if candidate.is_file():
                return candidate
    return None


def _parse_matrix(value: Any, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise MitextureError(f"transform_matrix is not numeric in {where}") from None
    if m.shape != (4, 4):
        raise MitextureError(f"transform_matrix has shape {m.shape}, expected 4x4, in {where}")
    if not np.all(np.isfinite(m)):
        raise MitextureError(f"transform_matrix contains NaN/inf in {where}")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise MitextureError(f"transform_matrix bottom row is not [0, 0, 0, 1] in {where}")
    return m


def _fov_x(meta: dict, json_path: Path) -> float:
    """Horizontal fov in radians: camera_angle_x, else nerfstudio's fl_x and w."""
    if "camera_angle_x" in meta:
        value = meta["camera_angle_x"]
    elif "fl_x" in meta and "w" in meta:
        try:
            value = 2.0 * math.atan(float(meta["w"]) / (2.0 * float(meta["fl_x"])))
        except (TypeError, ValueError, ZeroDivisionError):
            raise MitextureError(f"invalid fl_x / w in {json_path}") from None
    else:
        raise MitextureError(f"missing camera_angle_x in {json_path}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MitextureError(f"camera_angle_x is not a number in {json_path}")
    if not (0.0 < float(value) < math.pi):
        raise MitextureError(f"camera_angle_x {value} is not in (0, pi) radians in {json_path}")
    return float(value)


def load_views(folder: PathLike) -> Views:
    """Read a view folder (transforms.json + images) into :class:`Views`.

    Images load through :func:`~mitexture.assets.images.load_image_saturation` (PNG/JPEG
    decoded from sRGB, EXR linear) and must all have one size; the channels an 8/16-bit file
    stored at its maximum code are recorded in :attr:`Views.saturated`. Raises
    MitextureError naming the file or frame index for any missing or malformed piece.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MitextureError(f"view folder not found: {folder}")
    json_path = folder / "transforms.json"
    if not json_path.is_file():
        raise MitextureError(f"transforms.json not found in view folder: {folder}")
    try:
        meta = json.loads(json_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise MitextureError(
            f"invalid JSON (line {exc.lineno}: {exc.msg}) in {json_path}"
        ) from None
    except UnicodeDecodeError:
        raise MitextureError(f"transforms.json is not UTF-8 text: {json_path}") from None
    if not isinstance(meta, dict):
        raise MitextureError(f"transforms.json must hold a JSON object: {json_path}")
    fov_x = _fov_x(meta, json_path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise MitextureError(f"no frames in {json_path}")

    images, poses, names, saturated = [], [], [], []
    for i, frame in enumerate(frames):
        where = f"frame {i} of {json_path}"
        if not isinstance(frame, dict):
            raise MitextureError(f"{where} is not a JSON object")
        if "transform_matrix" not in frame:
            raise MitextureError(f"missing transform_matrix in {where}")
        c2w_gl = _parse_matrix(frame["transform_matrix"], where)
        file_path = frame.get("file_path")
        if not isinstance(file_path, str) or not file_path:
            raise MitextureError(f"missing file_path in {where}")
        image_path = _resolve_image(folder, file_path)
        if image_path is None:
            raise MitextureError(f"image {file_path!r} not found for {where}")
        try:
            image, sat = load_image_saturation(image_path)
        except MitextureError as exc:
            raise MitextureError(f"{exc} ({where})") from None
        if images and image.shape != images[0].shape:
            raise MitextureError(
                f"image size {image.shape[1]}x{image.shape[0]} differs from frame 0's "
                f"{images[0].shape[1]}x{images[0].shape[0]}: {image_path} ({where})"
            )
        images.append(image)
        saturated.append(sat)
        poses.append(c2w_gl @ GL_TO_MITSUBA)
        names.append(
            Path(file_path).stem
            if Path(file_path).suffix.lower() in _IMAGE_SUFFIXES
            else Path(file_path).name
        )

    if all(sat is None for sat in saturated):
        saturated = None
    else:  # a float view among coded ones: none of its channels is clipped
        saturated = np.stack(
            [
                np.zeros(images[0].shape[:2] + (3,), bool) if sat is None else sat
                for sat in saturated
            ]
        )
    return Views(
        images=np.stack(images).astype(np.float32),
        to_world=np.stack(poses).astype(np.float64),
        fov_x_deg=math.degrees(fov_x),
        names=names,
        saturated=saturated,
    )


def save_views(
    folder: PathLike,
    images: np.ndarray,
    to_world: np.ndarray,
    fov_x_deg: float,
    *,
    fmt: Literal["png", "exr"] = "png",
    names: list[str] | None = None,
    bits: int = 8,
) -> Path:
    """Write a view folder that :func:`load_views` reads back; returns the folder.

    ``images`` (N, H, W, 3|4) linear, ``to_world`` (N, 4, 4) in Mitsuba's camera frame
    (stored converted to OpenGL). PNGs are sRGB-encoded with ``bits`` 8 or 16; EXR is exact.
    Images are written first and transforms.json last, each atomically, so a folder with a
    transforms.json is always complete.
    """
    folder = Path(folder)
    images = np.asarray(images, dtype=np.float32)
    to_world = np.asarray(to_world, dtype=np.float64)
    if images.ndim != 4 or images.shape[-1] not in (3, 4) or len(images) == 0:
        raise MitextureError(f"images must be (N, H, W, 3|4), got {images.shape} for {folder}")
    if to_world.shape != (len(images), 4, 4):
        raise MitextureError(
            f"to_world must be ({len(images)}, 4, 4), got {to_world.shape} for {folder}"
        )
    if not np.all(np.isfinite(to_world)):
        raise MitextureError(f"to_world contains NaN/inf for {folder}")
    if not (0.0 < float(fov_x_deg) < 180.0):
        raise MitextureError(f"fov_x_deg {fov_x_deg} is not in (0, 180) for {folder}")
    if fmt not in ("png", "exr"):
        raise MitextureError(f"view image format must be 'png' or 'exr', not {fmt!r}")
    if names is None:
        names = [f"view_{i:03d}" for i in range(len(images))]
    if len(names) != len(images) or len(set(names)) != len(names):
        raise MitextureError(f"names must be {len(images)} unique strings for {folder}")

    frames = []
    for name, image, pose in zip(names, images, to_world, strict=True):
        file_name = f"{name}.{fmt}"
        if fmt == "png":
            save_png(folder / file_name, image, srgb=True, bits=bits)
        else:
            save_exr(folder / file_name, image)
        frames.append({"file_path": file_name, "transform_matrix": (pose @ GL_TO_MITSUBA).tolist()})
    meta = {"camera_angle_x": math.radians(float(fov_x_deg)), "frames": frames}
    write_json(folder / "transforms.json", meta)
    return folder
