"""Dr.Jit operations on flat (H, W, C) texel arrays, with hand-written adjoints.

The bitmap pyramid of ``fit`` lives in Dr.Jit (:mod:`~mitexture.texture.drjit_bitmap`), so
its passes are Dr.Jit kernels like Mitsuba's own. Dr.Jit differentiates a ``gather`` by an
atomic ``scatter_add`` into the source, which for a 2x bilinear upsampling means four
contended atomics per fine texel: 112 ms per backward pass of a 5-level 1024^2 pyramid on 2
cores, against 5 ms for :func:`resize_adjoint`, itself gathers (each coarse texel reads the
fine texels it fed). Call these after ``mitexture.render.init()``.

Every function takes and returns a flat ``mi.Float`` holding an (H, W, C) array in row-major
order, the layout of Mitsuba's bitmap ``data`` tensors.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..assets.images import _SRGB_DECODE_T, _SRGB_ENCODE_T


def linear_to_srgb(x):
    """Differentiable sRGB encoding of a Dr.Jit array (input clamped to >= 0; finite slope)."""
    x = dr.maximum(x, 0.0)
    high = 1.055 * dr.power(dr.maximum(x, _SRGB_ENCODE_T), 1.0 / 2.4) - 0.055
    return dr.select(x <= _SRGB_ENCODE_T, x * 12.92, high)


def srgb_to_linear(s):
    """Linear values of sRGB-encoded ``s`` in [0, 1] (the exact piecewise curve)."""
    high = dr.power((dr.maximum(s, _SRGB_DECODE_T) + 0.055) / 1.055, 2.4)
    return dr.select(s <= _SRGB_DECODE_T, s / 12.92, high)


def srgb_to_linear_slope(s):
    """d :func:`srgb_to_linear` / d ``s`` (the linear toe's 1 / 12.92 at and below its end)."""
    high = (2.4 / 1.055) * dr.power((dr.maximum(s, _SRGB_DECODE_T) + 0.055) / 1.055, 1.4)
    return dr.select(s <= _SRGB_DECODE_T, 1.0 / 12.92, high)


def _taps(p, n: int):
    """The two source rows (or columns) and the weight of the second for output row ``p``
    of a 2x bilinear upsampling of ``n`` rows (align_corners=False, edges clamped)."""
    j = p >> 1
    odd = (p & 1) == 1
    p0 = dr.select(odd, j, dr.maximum(j, 1) - 1)
    p1 = dr.minimum(dr.select(odd, j + 1, j), n - 1)
    return p0, p1, dr.select(odd, 0.25, 0.75)


def _bilinear(x, w: int, c: int, ch, rows, cols):
    """Bilinear reads of an (h, w, c) array: ``rows`` = (y0, y1, weight of y1), ``cols``
    likewise, ``ch`` the channel of each output element."""
    (y0, y1, fy), (x0, x1, fx) = rows, cols
    r0, r1 = y0 * (w * c) + ch, y1 * (w * c) + ch
    a = dr.gather(mi.Float, x, r0 + x0 * c)
    b = dr.gather(mi.Float, x, r0 + x1 * c)
    top = dr.fma(fx, b - a, a)
    a = dr.gather(mi.Float, x, r1 + x0 * c)
    b = dr.gather(mi.Float, x, r1 + x1 * c)
    return dr.fma(fy, dr.fma(fx, b - a, a) - top, top)


def _upsample2_primal(x, h: int, w: int, c: int):
    if w % 4 == 0 and c <= 4:
        return _upsample2_packets(x, h, w, c)
    return _upsample2_elements(x, h, w, c)


def _upsample2_elements(x, h: int, w: int, c: int):
    """The 2x upsampling with one lane per output element (any ``w`` and ``c``)."""
    idx = dr.arange(mi.UInt32, 4 * h * w * c)
    t = idx // c
    return _bilinear(x, w, c, idx % c, _taps(t // (2 * w), h), _taps(t % (2 * w), w))


def _packet_span(x, base, n: int):
    """Per lane, the floats of packets ``base - 1 .. base + n`` of ``x`` (packets of 4
    floats, aligned), indices clamped into the array: the caller replaces what a clamped
    read or a read across a row's end brings by its edge texel."""
    last = dr.width(x) // 4 - 1
    vals = []
    for k in range(-1, n + 1):
        vals.extend(dr.gather(mi.Array4f, x, mi.UInt32(dr.clip(base + k, 0, last))))
    return vals


def _upsample2_packets(x, h: int, w: int, c: int):
    """:func:`_upsample2_primal` with packet loads and stores (``w % 4 == 0``, ``c <= 4``).

    One lane per fine row and block of 4 coarse texels reads the two source rows' texels
    4m-1 .. 4m+4 as c+2 aligned packets of 4 floats each and writes its 8 fine texels with
    one scatter, where :func:`_upsample2_elements` does 4 scalar gathers per output element
    (most of its time: 23 ms against 5.4 ms for a 1024^2 x 3 source on 2 cores, measured).
    The same taps, weights and order of operations: the result is bit for bit the same."""
    nb = w // 4
    row = w * c // 4  # packets per source row
    lane = dr.arange(mi.UInt32, 2 * h * nb)
    fine_row = lane // nb
    m = lane - fine_row * nb
    y0, y1, fy = _taps(fine_row, h)
    first, last = m == 0, m == nb - 1
    # floats 4cm-4 .. 4cm+4c+3 of both source rows; texels -1 and 4 of the block are replaced
    # below by the edge texel where they lie past the row (clamped edges, as _taps clamps)
    rows = [_packet_span(x, mi.Int32(y * row + m * c), c) for y in (y0, y1)]
    outs = []
    for fine in range(8):  # fine texel 8m + fine reads block texels t0, t1 (-1 .. 4)
        j = fine >> 1
        t0, t1, fx = (j, j + 1, 0.25) if fine & 1 else (j - 1, j, 0.75)
        for ch in range(c):
            interp = []
            for vals in rows:
                a, b = vals[4 + t0 * c + ch], vals[4 + t1 * c + ch]
                if t0 == -1:
                    a = dr.select(first, b, a)
                if t1 == 4:
                    b = dr.select(last, a, b)
                interp.append(dr.fma(fx, b - a, a))
            top, bottom = interp
            outs.append(dr.fma(fy, bottom - top, top))
    out = dr.empty(mi.Float, 4 * h * w * c)
    # one scatter of the lane's 8c floats: scatters into a target with pending writes each
    # flush them, so one per packet would make one kernel per packet (measured)
    dr.scatter(out, mi.ArrayXf(outs), lane)
    return out


# the transpose of one axis of the 2x upsampling: coarse k receives 1/4, 3/4, 3/4, 1/4 of fine
# rows 2k-1 .. 2k+2; clamping those indices adds the edge rows' full weight to the edge texel
_ADJOINT_TAPS = ((-1, 0.25), (0, 0.75), (1, 0.75), (2, 0.25))


def _upsample2_adjoint(g, h: int, w: int, c: int):
    if w % 4 == 0 and c <= 4:
        return _upsample2_adjoint_packets(g, h, w, c)
    return _upsample2_adjoint_elements(g, h, w, c)


def _upsample2_adjoint_packets(g, h: int, w: int, c: int):
    """:func:`_upsample2_adjoint_elements` with packet loads and stores (``w % 4 == 0``,
    ``c <= 4``), bit for bit: the same taps, clamped the same way, accumulated in the same
    order. Columns: one lane per fine row and block of 4 coarse texels reads fine texels
    8m-1 .. 8m+8 as 2c+2 aligned packets; rows: one lane per coarse row and packet of 4
    floats reads the 4 fine rows' packets."""
    nb = w // 4
    # columns: (2h, 2w, c) -> (2h, w, c)
    lane = dr.arange(mi.UInt32, 2 * h * nb)
    y = lane // nb
    m = lane - y * nb
    first, last = m == 0, m == nb - 1
    # floats 8cm-4 .. 8cm+8c+3 of fine row y (2wc / 4 packets a row)
    vals = _packet_span(g, mi.Int32(y * (2 * w * c // 4) + m * (2 * c)), 2 * c)

    def fine(t, ch):  # fine texel 8m + t (t = -1 .. 8) of the lane's row, clamped at the edges
        v = vals[4 + t * c + ch]
        if t == -1:
            v = dr.select(first, vals[4 + ch], v)
        if t == 8:
            v = dr.select(last, vals[4 + 7 * c + ch], v)
        return v

    outs = []
    for j in range(4):  # coarse texel 4m + j gathers fine texels 2j-1 .. 2j+2
        for ch in range(c):
            s = mi.Float(0.0)
            for off, wt in _ADJOINT_TAPS:
                s = dr.fma(wt, fine(2 * j + off, ch), s)
            outs.append(s)
    cols = dr.empty(mi.Float, 2 * h * w * c)
    dr.scatter(cols, mi.ArrayXf(outs), lane)
    # rows: (2h, w, c) -> (h, w, c)
    row = w * c // 4  # packets per coarse row
    lane = dr.arange(mi.UInt32, h * row)
    k = lane // row
    r = lane - k * row
    acc = [mi.Float(0.0)] * 4
    for off, wt in _ADJOINT_TAPS:
        src = mi.UInt32(dr.clip(2 * mi.Int32(k) + off, 0, 2 * h - 1))
        for i, v in enumerate(dr.gather(mi.Array4f, cols, src * row + r)):
            acc[i] = dr.fma(wt, v, acc[i])
    out = dr.empty(mi.Float, h * w * c)
    dr.scatter(out, mi.Array4f(*acc), lane)
    return out


def _upsample2_adjoint_elements(g, h: int, w: int, c: int):
    """The transpose of the 2x upsampling, one lane per output element (any ``w``, ``c``)."""
    # columns: (2h, 2w, c) -> (2h, w, c)
    idx = dr.arange(mi.UInt32, 2 * h * w * c)
    ch = idx % c
    t = idx // c
    k = mi.Int32(t % w)
    base = (t // w) * (2 * w * c) + ch
    s = dr.zeros(mi.Float, 2 * h * w * c)
    for off, wt in _ADJOINT_TAPS:
        col = mi.UInt32(dr.clip(2 * k + off, 0, 2 * w - 1))
        s = dr.fma(wt, dr.gather(mi.Float, g, base + col * c), s)
    dr.eval(s)  # the rows pass gathers from it: one kernel per pass, not 4x recomputation
    # rows: (2h, w, c) -> (h, w, c)
    rest = w * c
    idx = dr.arange(mi.UInt32, h * rest)
    k = idx // rest
    r = idx - k * rest
    out = dr.zeros(mi.Float, h * rest)
    for off, wt in _ADJOINT_TAPS:
        row = mi.UInt32(dr.clip(2 * mi.Int32(k) + off, 0, 2 * h - 1))
        out = dr.fma(wt, dr.gather(mi.Float, s, row * rest + r), out)
    return out


def resize_bilinear(x, src: tuple[int, int], dst: tuple[int, int], c: int):
    """(h, w, c) -> (H, W, c) bilinear like torch's ``interpolate(size=(H, W),
    align_corners=False)``, for any sizes (exact doublings take a cheaper path). Not
    differentiated by Dr.Jit: :func:`resize_adjoint` is its backward pass."""
    (h, w), (hh, ww) = src, dst
    if (hh, ww) == (h, w):
        return x
    if (hh, ww) == (2 * h, 2 * w):
        return _upsample2_primal(x, h, w, c)
    idx = dr.arange(mi.UInt32, hh * ww * c)
    ch = idx % c
    t = idx // c

    def taps(p, n_in, n_out):
        s = dr.maximum((mi.Float(p) + 0.5) * (n_in / n_out) - 0.5, 0.0)
        p0 = mi.UInt32(s)
        return p0, dr.minimum(p0 + 1, n_in - 1), s - mi.Float(p0)

    return _bilinear(x, w, c, ch, taps(t // ww, h, hh), taps(t % ww, w, ww))


def resize_adjoint(g, src: tuple[int, int], dst: tuple[int, int], c: int):
    """The transpose of :func:`resize_bilinear` (``src`` -> ``dst``): (H, W, c) gradients of
    its output -> (h, w, c) gradients of its input. Doublings are gathers; other ratios
    (textures whose size is not a power of two) go through Dr.Jit's AD of the gathers
    (correct, with the atomic adjoint)."""
    (h, w), (hh, ww) = src, dst
    if (hh, ww) == (h, w):
        return g
    if (hh, ww) == (2 * h, 2 * w):
        return _upsample2_adjoint(g, h, w, c)
    x = dr.zeros(mi.Float, h * w * c)
    dr.enable_grad(x)
    dr.backward(dr.sum(resize_bilinear(x, src, dst, c) * dr.detach(g)))
    return dr.grad(x)


class _TotalVariation(dr.CustomOp):
    """Value and gradient in one pass: the gradient field (a function of the map alone)
    is computed with the value and scaled in the backward pass."""

    def eval(self, x, h, w):
        x = dr.detach(x)
        idx = dr.arange(mi.UInt32, h * w)
        i, j = idx // w, idx % w
        ny, nx = max((h - 1) * w, 1), max(h * (w - 1), 1)

        def diff(valid, n_idx):
            # x[neighbour] - x where the neighbour exists, else 0
            return dr.select(valid, dr.gather(mi.Float, x, n_idx, valid) - x, 0.0)

        down, right = diff(i + 1 < h, idx + w), diff(j + 1 < w, idx + 1)
        up, left = diff(i > 0, idx - w), diff(j > 0, idx - 1)
        # d|x_n - x| / dx = -sign(x_n - x) (0 at 0, as torch's abs), summed over the pairs
        # the texel is in
        sy = dr.select(down != 0, dr.sign(down), 0.0) + dr.select(up != 0, dr.sign(up), 0.0)
        sx = dr.select(right != 0, dr.sign(right), 0.0) + dr.select(left != 0, dr.sign(left), 0.0)
        self.g = -(sy / ny + sx / nx)
        value = dr.sum(dr.abs(down)) / ny + dr.sum(dr.abs(right)) / nx
        dr.eval(self.g, value)
        return value

    def backward(self):
        self.set_grad_in("x", self.grad_out() * self.g)

    def name(self):
        return "total_variation"


def total_variation(x, h: int, w: int):
    """Mean absolute difference between vertical plus between horizontal neighbours of an
    (h, w) single-channel map (:func:`mitexture.texture.bitmap.total_variation`), as a
    1-element ``mi.Float``; its adjoint is computed with gathers."""
    return dr.custom(_TotalVariation, x, h, w)
