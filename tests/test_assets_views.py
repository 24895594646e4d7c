"""View folders (transforms.json): frame conversion, round trip, every malformed input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mitexture.assets.images import save_png
from mitexture.assets.views import GL_TO_MITSUBA, load_views, save_views
from mitexture.errors import MitextureError


def mitsuba_look_at(origin, target, up) -> np.ndarray:
    """numpy copy of mi.ScalarTransform4f.look_at (columns: left, up, forward, origin)."""
    origin, target, up = (np.asarray(a, np.float64) for a in (origin, target, up))
    d = target - origin
    d /= np.linalg.norm(d)
    left = np.cross(up, d)
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, origin
    return m


def gl_look_at(origin, target, up) -> np.ndarray:
    """OpenGL camera-to-world: x right, y up, camera looks down -z."""
    origin, target, up = (np.asarray(a, np.float64) for a in (origin, target, up))
    back = origin - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(back, right), back, origin
    return m


def _images(n=3, h=6, w=8, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.random((n, h, w, 4)).astype(np.float32)
    img[..., 3] = (rng.random((n, h, w)) > 0.5).astype(np.float32)
    return img


def _poses(n=3):
    return np.stack(
        [
            mitsuba_look_at([3 * math.sin(a), 1.0, 3 * math.cos(a)], [0, 0, 0], [0, 1, 0])
            for a in np.linspace(0, 2 * math.pi, n, endpoint=False)
        ]
    )


def _write_folder(folder, frames, *, fov=0.69, image_size=(6, 8)):
    folder.mkdir(parents=True, exist_ok=True)
    save_png(folder / "a.png", np.full(image_size + (3,), 0.5, np.float32))
    meta = {"frames": frames}
    if fov is not None:
        meta["camera_angle_x"] = fov
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder


# ------------------------------------------------------------------------------ conventions


def test_camera_on_plus_z_looks_down_minus_z(tmp_path):
    c2w_gl = np.eye(4)
    c2w_gl[2, 3] = 4.0  # OpenGL camera at +z with identity rotation looks at the origin
    folder = _write_folder(
        tmp_path / "v", [{"file_path": "a.png", "transform_matrix": c2w_gl.tolist()}]
    )
    views = load_views(folder)
    to_world = views.to_world[0]
    assert np.allclose(to_world[:3, 2], [0, 0, -1])  # Mitsuba forward
    assert np.allclose(to_world[:3, 1], [0, 1, 0])  # up unchanged
    assert np.allclose(to_world[:3, 3], [0, 0, 4])  # position unchanged
    assert np.allclose(to_world, mitsuba_look_at([0, 0, 4], [0, 0, 0], [0, 1, 0]))
    assert views.fov_x_deg == pytest.approx(math.degrees(0.69))


def test_gl_look_at_converts_to_mitsuba_look_at(tmp_path):
    rng = np.random.default_rng(4)
    frames, expected = [], []
    for _ in range(5):
        origin = rng.normal(size=3) * 3
        target = rng.normal(size=3) * 0.3
        frames.append(
            {"file_path": "a", "transform_matrix": gl_look_at(origin, target, [0, 1, 0]).tolist()}
        )
        expected.append(mitsuba_look_at(origin, target, [0, 1, 0]))
    views = load_views(_write_folder(tmp_path / "v", frames))  # 'a' resolves to a.png
    assert np.allclose(views.to_world, np.stack(expected), atol=1e-12)
    assert views.to_world.dtype == np.float64
    assert views.names == ["a"] * 5


@pytest.mark.parametrize("fmt", ["exr", "png"])
def test_round_trip(tmp_path, fmt):
    images, poses = _images(), _poses()
    folder = save_views(tmp_path / "ds", images, poses, 40.0, fmt=fmt, names=["x", "y", "z"])
    views = load_views(folder)
    assert views.images.shape == images.shape and views.images.dtype == np.float32
    assert views.names == ["x", "y", "z"]
    assert views.fov_x_deg == pytest.approx(40.0)
    assert np.allclose(views.to_world, poses, atol=1e-12)
    if fmt == "exr":
        assert np.array_equal(views.images, images)
    else:  # 8-bit sRGB quantisation: half a step in the encoded domain
        from mitexture.assets.images import linear_to_srgb

        err = np.abs(linear_to_srgb(views.images[..., :3]) - linear_to_srgb(images[..., :3]))
        assert err.max() <= 0.5 / 255 + 1e-6
        assert np.array_equal(views.images[..., 3], images[..., 3])
    # On disk the matrices are OpenGL camera-to-world.
    meta = json.loads((folder / "transforms.json").read_text())
    assert meta["camera_angle_x"] == pytest.approx(math.radians(40.0))
    gl = np.array(meta["frames"][1]["transform_matrix"])
    assert np.allclose(gl, poses[1] @ GL_TO_MITSUBA)
    assert np.allclose(gl[:3, 2], -poses[1][:3, 2])  # GL +z points backwards
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no temp files left


def test_nerfstudio_focal_length_fallback(tmp_path):
    folder = _write_folder(
        tmp_path / "v", [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}], fov=None
    )
    meta = json.loads((folder / "transforms.json").read_text())
    meta.update(fl_x=4.0, w=8)  # tan(fov/2) = 4 / 4 -> 90 degrees
    (folder / "transforms.json").write_text(json.dumps(meta))
    assert load_views(folder).fov_x_deg == pytest.approx(90.0)


# ------------------------------------------------------------------------------ errors

I4 = np.eye(4).tolist()


def _raises(folder, pattern):
    with pytest.raises(MitextureError, match=pattern) as e:
        load_views(folder)
    assert "\n" not in str(e.value)


def test_missing_folder_and_json(tmp_path):
    _raises(tmp_path / "nope", "view folder not found")
    (tmp_path / "empty").mkdir()
    _raises(tmp_path / "empty", "transforms.json not found")


def test_invalid_json(tmp_path):
    folder = _write_folder(tmp_path / "v", [{"file_path": "a.png", "transform_matrix": I4}])
    text = (folder / "transforms.json").read_text()
    (folder / "transforms.json").write_text(text[: len(text) // 2])
    _raises(folder, r"invalid JSON.*transforms.json")


def test_no_frames_and_missing_fov(tmp_path):
    _raises(_write_folder(tmp_path / "a", []), "no frames")
    _raises(
        _write_folder(tmp_path / "b", [{"file_path": "a.png", "transform_matrix": I4}], fov=None),
        "missing camera_angle_x",
    )
    _raises(
        _write_folder(tmp_path / "c", [{"file_path": "a.png", "transform_matrix": I4}], fov=4.0),
        "not in \\(0, pi\\)",
    )


def test_bad_matrices(tmp_path):
    ok = {"file_path": "a.png", "transform_matrix": I4}
    _raises(
        _write_folder(tmp_path / "a", [ok, {"file_path": "a.png"}]),
        "missing transform_matrix in frame 1",
    )
    _raises(
        _write_folder(tmp_path / "b", [ok, ok, {"file_path": "a.png", "transform_matrix": I4[:3]}]),
        "shape \\(3, 4\\).*frame 2",
    )
    nan = [row[:] for row in I4]
    nan[0][3] = float("nan")  # json.dumps writes NaN, json.loads reads it back
    _raises(
        _write_folder(tmp_path / "c", [{"file_path": "a.png", "transform_matrix": nan}]),
        "NaN.*frame 0",
    )
    _raises(
        _write_folder(
            tmp_path / "d", [{"file_path": "a.png", "transform_matrix": [["x"] * 4] * 4}]
        ),
        "not numeric.*frame 0",
    )


def test_missing_corrupt_and_mismatched_images(tmp_path):
    _raises(
        _write_folder(tmp_path / "a", [{"file_path": "gone", "transform_matrix": I4}]),
        "'gone' not found.*frame 0",
    )
    folder = _write_folder(
        tmp_path / "b",
        [
            {"file_path": "a.png", "transform_matrix": I4},
            {"file_path": "bad.png", "transform_matrix": I4},
        ],
    )
    (folder / "bad.png").write_text("not a png")
    _raises(folder, "not an image.*bad.png.*frame 1")
    folder = _write_folder(
        tmp_path / "c",
        [
            {"file_path": "a.png", "transform_matrix": I4},
            {"file_path": "big.png", "transform_matrix": I4},
        ],
    )
    save_png(folder / "big.png", np.zeros((7, 8, 3), np.float32))
    _raises(folder, "size 8x7 differs.*big.png.*frame 1")


def test_save_views_rejects_bad_input(tmp_path):
    with pytest.raises(MitextureError, match="to_world must be"):
        save_views(tmp_path / "x", _images(2), _poses(3), 40.0)
    with pytest.raises(MitextureError, match="fov_x_deg"):
        save_views(tmp_path / "x", _images(3), _poses(3), 0.0)
    with pytest.raises(MitextureError, match="images must be"):
        save_views(tmp_path / "x", _images(3)[0], _poses(3), 40.0)
