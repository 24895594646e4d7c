"""mitexture.display: renders to pictures (to_display, to_uint8, PNG) and the one contact sheet."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from PIL import Image

from mitexture.display import (
    contact_sheet,
    grid,
    save_picture,
    save_render_png,
    to_display,
    to_uint8,
)


def solid(h: int, w: int, colour) -> np.ndarray:
    return np.broadcast_to(np.asarray(colour, np.float32), (h, w, 3)).copy()


RED, GREEN, BLUE, BLACK = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)


def test_to_display_follows_the_display_rule():
    from mitexture.assets.images import linear_to_srgb

    rgba = np.array([[[0.1, 0.2, 0.3, 0.5], [0.0, 0.0, 0.0, 0.0], [2.0, 0.5, -1.0, 1.0]]])
    out = to_display(rgba)  # premultiplied: un-premultiply, clip, encode, over white
    np.testing.assert_allclose(out[0, 0], linear_to_srgb(np.array([0.2, 0.4, 0.6])) * 0.5 + 0.5)
    np.testing.assert_allclose(out[0, 1], 1.0)
    np.testing.assert_allclose(out[0, 2], [1.0, linear_to_srgb(np.array(0.5)), 0.0])
    straight = to_display(rgba, premultiplied=False)
    np.testing.assert_allclose(
        straight[0, 0], linear_to_srgb(np.array([0.1, 0.2, 0.3])) * 0.5 + 0.5, rtol=1e-6
    )
    np.testing.assert_allclose(to_display(rgba, background=0.0)[0, 1], 0.0)
    np.testing.assert_allclose(
        to_display(rgba[..., :3])[0, 0], linear_to_srgb(rgba[0, 0, :3]), rtol=1e-6
    )


def test_to_uint8():
    x = np.array([-0.5, 0.0, 0.5, 1.0, 2.0, np.nan], np.float32)
    assert list(to_uint8(x)) == [0, 0, 128, 255, 255, 0]
    u = np.arange(5, dtype=np.uint8)
    assert to_uint8(u) is u


def test_grid():
    assert grid(range(5)) == [[0, 1, 2], [3, 4]]  # ceil(sqrt(5)) = 3 a row
    assert grid(range(5), 2) == [[0, 1], [2, 3], [4]]
    assert grid([], 3) == []


def test_sheet_layout_padding_and_ragged_rows():
    a, b, c = solid(3, 5, RED), solid(3, 5, GREEN), solid(3, 5, BLUE)
    sheet = contact_sheet([[a, b], [c]], pad=4, background=(0.5, 0.5, 0.5), fill=BLACK)
    assert sheet.shape == (4 + 3 + 4 + 3 + 4, 4 + 5 + 4 + 5 + 4, 3) and sheet.dtype == np.float32
    np.testing.assert_array_equal(sheet[4:7, 4:9], a)
    np.testing.assert_array_equal(sheet[4:7, 13:18], b)
    np.testing.assert_array_equal(sheet[11:14, 4:9], c)
    np.testing.assert_array_equal(sheet[11:14, 13:18], solid(3, 5, BLACK))  # missing: fill
    np.testing.assert_array_equal(sheet[:4], 0.5)  # the margin
    np.testing.assert_array_equal(sheet[:, 9:13], 0.5)  # the gap between the columns
    np.testing.assert_array_equal(sheet[7:11], 0.5)  # and between the rows
    # margin apart from the gaps; None is an empty cell (as large as the largest)
    sheet = contact_sheet([[a, None, b]], pad=2, margin=0)
    assert sheet.shape == (3, 5 + 2 + 5 + 2 + 5, 3)
    np.testing.assert_array_equal(sheet[:, 7:12], 1.0)
    np.testing.assert_array_equal(sheet[:, 14:], b)


def test_sheet_of_mixed_sizes_centres_without_scaling():
    tall, wide = solid(6, 2, RED), solid(2, 8, BLUE)
    sheet = contact_sheet([[tall, wide], [wide, tall]], pad=0, fill=BLACK)
    # rows as tall as their tallest image, columns as wide as their widest
    assert sheet.shape == (6 + 6, 8 + 8, 3)
    np.testing.assert_array_equal(sheet[0:6, 3:5], tall)  # centred in its 6 x 8 cell
    np.testing.assert_array_equal(sheet[0:6, 0:3], 0.0)
    np.testing.assert_array_equal(sheet[2:4, 8:16], wide)
    np.testing.assert_array_equal(sheet[0:2, 8:16], 0.0)
    np.testing.assert_array_equal(sheet[8:10, 0:8], wide)
    np.testing.assert_array_equal(sheet[6:12, 11:13], tall)


def test_sheet_cells_fit_images_keeping_their_aspect():
    wide = solid(10, 40, RED)  # 4:1 into 16 x 16: 16 x 4 in the middle
    small = np.full((4, 4), 0.25, np.float32)  # grey, enlarged to fill the cell
    u8 = np.full((32, 32, 3), 255, np.uint8)
    u8[..., 1:] = 0
    sheet = contact_sheet([[wide, small, u8]], cell=16, pad=0, fill=BLACK)
    assert sheet.shape == (16, 48, 3)
    np.testing.assert_allclose(sheet[6:10, 0:16], solid(4, 16, RED))
    np.testing.assert_array_equal(sheet[0:6, 0:16], 0.0)
    np.testing.assert_array_equal(sheet[10:, 0:16], 0.0)
    np.testing.assert_allclose(sheet[:, 16:32], 0.25)
    np.testing.assert_allclose(sheet[:, 32:48], solid(16, 16, RED))  # uint8 read as k / 255
    rect = contact_sheet([[solid(10, 10, GREEN)]], cell=(8, 16), pad=0, fill=BLACK)
    assert rect.shape == (8, 16, 3)
    np.testing.assert_allclose(rect[:, 4:12], solid(8, 8, GREEN))


def test_sheet_labels_and_row_colours():
    img = solid(20, 20, BLUE)
    pink = (1.0, 0.8, 0.8)
    sheet = contact_sheet(
        [[img, None], [img]],
        pad=2,
        margin=1,
        row_labels=["first", "second\nrow " + "x" * 80],
        label_width=40,
        row_colours=[None, pink],
    )
    assert sheet.shape == (1 + 20 + 2 + 20 + 1, 1 + 40 + 2 + 20 + 2 + 20 + 1, 3)
    first, second = sheet[1:21, 1:41], sheet[23:43, 1:41]
    assert (first.sum(-1) < 1.0).any() and (first == 1.0).mean() > 0.6  # black text on white
    assert (second.sum(-1) < 1.0).any()
    np.testing.assert_allclose(second[-1, -1], pink, atol=1 / 255)  # label cell tinted
    np.testing.assert_array_equal(sheet[1:21, 43:63], img)
    np.testing.assert_array_equal(sheet[23:43, 43:63], img)
    np.testing.assert_array_equal(sheet[1:21, 65:85], 1.0)  # empty cell, plain row: fill
    np.testing.assert_allclose(sheet[23:43, 65:85], solid(20, 20, pink))  # tinted row
    np.testing.assert_allclose(sheet[30, 63:65], [pink, pink])  # its gaps too
    np.testing.assert_array_equal(sheet[0], 1.0)  # the margin is not
    np.testing.assert_array_equal(sheet[21:23], 1.0)
    # a long label is cut at its cell: nothing drawn over the image beside it
    np.testing.assert_array_equal(sheet[23:43, 41:43], solid(20, 2, pink))
    # default label width: the widest text
    auto = contact_sheet([[img]], pad=0, row_labels=["a label"])
    assert 20 + 20 < auto.shape[1] < 20 + 80
    with pytest.raises(ValueError, match="row labels"):
        contact_sheet([[img]], row_labels=["a", "b"])


def test_empty_sheet():
    sheet = contact_sheet([], pad=3)
    assert sheet.ndim == 3 and sheet.shape[2] == 3 and np.all(sheet == 1.0)


def test_pictures_are_written_atomically_with_ordinary_modes(tmp_path):
    from mitexture.files import default_mode

    rgba = np.zeros((4, 6, 4), np.float32)
    rgba[1:3, 2:4] = [0.25, 0.5, 1.0, 1.0]
    path = save_render_png(tmp_path / "renders" / "view.png", rgba)
    back = np.asarray(Image.open(path))
    assert back.shape == (4, 6, 3)
    np.testing.assert_array_equal(back, to_uint8(to_display(rgba)))
    assert back[0, 0].tolist() == [255, 255, 255]  # background: white
    pic = save_picture(tmp_path / "sheet.png", contact_sheet([[solid(2, 2, RED)]], pad=1))
    assert np.asarray(Image.open(pic))[1, 1].tolist() == [255, 0, 0]
    for p in (path, pic):
        assert stat.S_IMODE(os.stat(p).st_mode) == default_mode()
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]
