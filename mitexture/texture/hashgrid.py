"""Neural BRDF field: multi-resolution hash encoding + a small MLP, baked into UV maps.

TextureDreamer optimises the texture as a field f(x): R^3 -> (albedo, roughness, metallic) on
surface points and bakes it into bitmaps at the end. Here the field is evaluated at the 3D
point behind every texel the renderer can read (``texture.dilate.chart_mask``), so it yields
ordinary maps and every renderer, export and relight path works unchanged.

The points behind the texels never move during an optimisation, so the hash encoding is a
*fixed* sparse linear map of the hash table: enc = A @ table, with 2^3 trilinear weights per
level and point. ``HashGridTexture`` builds A (and its transpose) once, as CSR matrices, and the
forward and backward passes are two sparse products (MKL on CPU) -- at 1024^2 about 0.3 s
together, against 0.75 s + 5.8 s to gather the table and scatter-add its gradient every step
(measurements in benchmarks/README.md).

Encoding conventions (as in instant-ngp): level l has scale s_l = base * b^l - 1, a point x in
[0, 1]^3 sits at x * s_l + 0.5 in grid units, the grid has R_l = ceil(s_l) + 2 vertices per
axis (every corner of every cell such a point can fall in), stored densely when R_l^3 fits
the table and hashed otherwise (spatial hash with the primes 1, 2654435761, 805459861,
xor-combined, modulo the table size).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..assets import MeshData
from ..errors import MitextureError
from ..material import MAPS, PACKED_CHANNELS, SLICES
from ..tensors import to_numpy
from .bitmap import PackedTexture

_PRIMES = (1, 2654435761, 805459861)
# corner offsets of a grid cell, corner c = (c & 1, c >> 1 & 1, c >> 2 & 1)
_CORNERS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.int64)
# points per chunk when building the sparse map (bounds the int64 temporaries)
_CHUNK = 1 << 18


class HashGridLayout:
    """Level resolutions, table offsets and the point -> (table rows, weights) map."""

    def __init__(
        self,
        levels: int = 16,
        features: int = 2,
        log2_table: int = 19,
        base_res: int = 16,
        per_level_scale: float = 1.447,
    ):
        self.levels, self.features = int(levels), int(features)
        self.table_size = 1 << int(log2_table)
        self.base_res, self.per_level_scale = int(base_res), float(per_level_scale)
        self.scales, self.grid_res, self.dense, offsets = [], [], [], [0]
        for lvl in range(self.levels):
            s = self.base_res * self.per_level_scale**lvl - 1.0
            r = math.ceil(s) + 2  # corners of points at x * s + 0.5, x in [0, 1]
            dense = r**3 <= self.table_size
            self.scales.append(s)
            self.grid_res.append(r)
            self.dense.append(dense)
            offsets.append(offsets[-1] + (r**3 if dense else self.table_size))
        self.offsets = offsets
        self.n_entries = offsets[-1]

    @property
    def n_outputs(self) -> int:
        """Width of the encoding (levels x features)."""
        return self.levels * self.features

    def corners(self, x) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (N, L, 8) int64 and trilinear weights (N, L, 8) float32 of points (N, 3)."""
        x = torch.as_tensor(np.asarray(x), dtype=torch.float64)
        n = len(x)
        corners = torch.from_numpy(_CORNERS)
        rows = torch.empty((n, self.levels, 8), dtype=torch.int64)
        weights = torch.empty((n, self.levels, 8), dtype=torch.float32)
        for lvl in range(self.levels):
            pos = x * self.scales[lvl] + 0.5
            cell = torch.floor(pos)
            q = cell.long()[:, None, :] + corners[None]  # (N, 8, 3)
            r = self.grid_res[lvl]
            if self.dense[lvl]:
                q = q.clamp_(0, r - 1)
                idx = q[..., 0] + r * (q[..., 1] + r * q[..., 2])
            else:
                # uint32 arithmetic as in instant-ngp: products wrap modulo 2^32
                h = (q[..., 0] * _PRIMES[0]) ^ (q[..., 1] * _PRIMES[1]) ^ (q[..., 2] * _PRIMES[2])
                idx = (h & 0xFFFFFFFF) % self.table_size
            rows[:, lvl] = idx + self.offsets[lvl]
            f = (pos - cell).float()
            pair = torch.stack([1.0 - f, f], -1)  # (N, 3, 2): weight of the lower/upper vertex
            weights[:, lvl] = (
                pair[:, 0, corners[:, 0]] * pair[:, 1, corners[:, 1]] * pair[:, 2, corners[:, 2]]
            )
        return rows, weights

    def sparse_map(self, x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """CSR matrices (A, A^T): A is (L * N, n_entries), row l * N + n encodes point n at
        level l. Level-major rows keep each level's table range and gradient rows together:
        both products run 2x faster than with the rows of a point adjacent."""
        n, lv = len(x), self.levels
        nnz = n * lv * 8
        if nnz >= 2**31:
            raise MitextureError(
                f"hash-grid field: {n} texels x {lv} levels is too many for one "
                "sparse map; lower texture.res or hashgrid.levels"
            )
        cols = torch.empty((lv, n, 8), dtype=torch.int32)
        vals = torch.empty((lv, n, 8), dtype=torch.float32)
        for s in range(0, n, _CHUNK):
            rows, w = self.corners(x[s : s + _CHUNK])
            cols[:, s : s + len(rows)] = rows.permute(1, 0, 2).int()
            vals[:, s : s + len(rows)] = w.permute(1, 0, 2)
        crow = torch.arange(0, nnz + 1, 8, dtype=torch.int32)
        a = _csr(crow, cols.view(-1), vals.view(-1), (lv * n, self.n_entries))
        # A^T by sorting each level's entries on their table row (levels occupy consecutive
        # table ranges, so the per-level orders concatenate into the global one; torch's own
        # CSR transpose is ~7x slower, and products with the CSC view it offers ~30x slower)
        t_cols, t_vals = [], []
        for lvl in range(lv):
            order = torch.sort(cols[lvl].view(-1), stable=True)[1]
            t_cols.append((order // 8 + lvl * n).int())  # the A row of each entry
            t_vals.append(vals[lvl].view(-1)[order])
        counts = torch.bincount(cols.view(-1), minlength=self.n_entries)
        t_crow = torch.zeros(self.n_entries + 1, dtype=torch.int64)
        torch.cumsum(counts, 0, out=t_crow[1:])
        at = _csr(t_crow.int(), torch.cat(t_cols), torch.cat(t_vals), (self.n_entries, lv * n))
        return a, at


def _csr(crow, cols, vals, size) -> torch.Tensor:
    import warnings

    with warnings.catch_warnings():  # "sparse CSR support is in beta": it is what we measured
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, cols, vals, size)


# rows per MLP chunk: keeps every (rows, hidden) temporary in cache; the MLP over all texels at
# once is bound by memory traffic (the ReLU backward alone took 40% of it)
_MLP_ROWS = 8192


def _rows(x: torch.Tensor, s: int) -> torch.Tensor:
    """Rows s .. s + _MLP_ROWS of an (N, C) or level-major (L, N, F) input, as (rows, C)."""
    if x.dim() == 2:
        return x[s : s + _MLP_ROWS]
    c = x[:, s : s + _MLP_ROWS]
    return c.transpose(0, 1).reshape(c.shape[1], -1)


class _ChunkedMLP(torch.autograd.Function):
    """lo + (hi - lo) * sigmoid(MLP(x)) (ReLU hidden layers), evaluated chunk by chunk.

    Only the input and the parameters are kept for the backward pass, which recomputes each
    chunk's activations: cheaper than storing (N, hidden) tensors and streaming them back.
    ``x`` is (N, C), or level-major (L, N, F) as the sparse encoding produces it (each chunk
    is transposed to (rows, L * F) while it is in cache).
    """

    @staticmethod
    def forward(ctx, x, lo, hi, *params):
        ctx.save_for_backward(x, lo, hi, *params)
        n = x.shape[-2] if x.dim() == 3 else len(x)
        out = torch.empty(n, params[-1].shape[0], dtype=x.dtype)
        ws, bs = params[0::2], params[1::2]
        with torch.no_grad():
            for s in range(0, n, _MLP_ROWS):
                a = _rows(x, s)
                for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
                    a = torch.addmm(b, a, w.t())
                    if i < len(ws) - 1:
                        a.clamp_(min=0.0)
                out[s : s + _MLP_ROWS] = torch.addcmul(lo, hi - lo, torch.sigmoid(a))
        return out

    @staticmethod
    def backward(ctx, grad):
        x, lo, hi, *params = ctx.saved_tensors
        ws, bs = params[0::2], params[1::2]
        gws = [torch.zeros_like(w) for w in ws]
        gbs = [torch.zeros_like(b) for b in bs]
        gx = torch.empty_like(x) if ctx.needs_input_grad[0] else None
        n = x.shape[-2] if x.dim() == 3 else len(x)
        for s in range(0, n, _MLP_ROWS):
            acts = [_rows(x, s)]
            for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
                z = torch.addmm(b, acts[-1], w.t())
                acts.append(z.clamp_(min=0.0) if i < len(ws) - 1 else z)
            sig = torch.sigmoid(acts[-1])
            g = grad[s : s + _MLP_ROWS] * (hi - lo) * sig * (1.0 - sig)
            for i in reversed(range(len(ws))):
                gws[i].addmm_(g.t(), acts[i])
                gbs[i].add_(g.sum(0))
                if i > 0:
                    g = (g @ ws[i]).mul_(acts[i] > 0)
                elif gx is not None:
                    gi = g @ ws[0]
                    if x.dim() == 3:
                        gx[:, s : s + _MLP_ROWS] = gi.view(len(gi), x.shape[0], -1).transpose(0, 1)
                    else:
                        gx[s : s + _MLP_ROWS] = gi
        out = [gx, None, None]
        for gw, gb in zip(gws, gbs, strict=True):
            out += [gw, gb]
        return tuple(out)


class _SparseEncode(torch.autograd.Function):
    """enc = A @ table with the gradient A^T @ grad (A fixed)."""

    @staticmethod
    def forward(ctx, table, a, at):
        ctx.at = at
        return a @ table

    @staticmethod
    def backward(ctx, grad):
        return ctx.at @ grad.contiguous(), None, None


def normalize_points(points: np.ndarray, bbox_min: np.ndarray, bbox_max: np.ndarray) -> np.ndarray:
    """Map points into [0, 1]^3 by the mesh's bounding box, isotropically (cubic cells).

    The box is centred and scaled by its longest side (plus 2% margin so no point lands on
    the grid's last vertex), so the encoding's cells are cubes in object space whatever the
    mesh's aspect ratio.
    """
    lo, hi = np.asarray(bbox_min, np.float64), np.asarray(bbox_max, np.float64)
    extent = max(float((hi - lo).max()), 1e-12) * 1.02
    return (np.asarray(points, np.float64) - (lo + hi) / 2) / extent + 0.5


def _logit(p: float) -> float:
    # a sigmoid started at 0.001 barely moves; 0.02 is "off" yet still trainable
    p = min(max(p, 0.02), 0.98)
    return math.log(p / (1 - p))


class HashGridTexture(PackedTexture):
    """Albedo/roughness/metallic maps produced by a hash-grid field at the texels' 3D points.

    The same interface as ``BitmapTexture`` (``packed``, ``maps``, ``maps_numpy``, ``bake``;
    here ``bake(res)`` queries the field at the texels of any resolution), with
    ``param_groups`` giving the paper's two learning rates (encoding, MLP). Its albedo
    starts at ``init_albedo`` everywhere (:meth:`init_albedo` leaves it there).
    """

    def __init__(
        self,
        mesh: MeshData,
        res: int = 1024,
        *,
        levels: int = 16,
        features: int = 2,
        log2_table: int = 19,
        base_res: int = 16,
        per_level_scale: float = 1.447,
        hidden: int = 64,
        hidden_layers: int = 1,
        init_albedo: float = 0.5,
        init_roughness: float = 0.5,
        init_metallic: float = 0.0,
        roughness_range: tuple[float, float] = (0.05, 1.0),
        seed: int = 0,
        device: str = "cpu",
    ):
        super().__init__()
        self.res = int(res)
        self.layout = HashGridLayout(levels, features, log2_table, base_res, per_level_scale)
        v = np.asarray(mesh.vertices, np.float64)[np.unique(np.asarray(mesh.faces))]
        self.bbox = (v.min(0), v.max(0))
        self._mesh = mesh
        gen = torch.Generator().manual_seed(int(seed))
        # instant-ngp's initialisation: a table of near-zero features
        self.table = torch.nn.Parameter(
            (torch.rand(self.layout.n_entries, features, generator=gen) * 2 - 1) * 1e-4
        )
        dims = [self.layout.n_outputs] + [int(hidden)] * int(hidden_layers) + [PACKED_CHANNELS]
        layers: list[torch.nn.Module] = []
        for i in range(len(dims) - 1):
            lin = torch.nn.Linear(dims[i], dims[i + 1])
            bound = 1.0 / math.sqrt(dims[i])
            with torch.no_grad():
                lin.weight.uniform_(-bound, bound, generator=gen)
                lin.bias.uniform_(-bound, bound, generator=gen)
            layers += [lin, torch.nn.ReLU()]
        self.mlp = torch.nn.Sequential(*layers[:-1])
        lo_r, hi_r = roughness_range
        self.register_buffer("lo", torch.tensor([0.0, 0.0, 0.0, lo_r, 0.0]))
        self.register_buffer("hi", torch.tensor([1.0, 1.0, 1.0, hi_r, 1.0]))
        init = [init_albedo] * 3 + [(init_roughness - lo_r) / (hi_r - lo_r), init_metallic]
        with torch.no_grad():  # start at the initial values everywhere (features are ~0)
            out0 = self.mlp(torch.zeros(1, self.layout.n_outputs))[0]
            self.mlp[-1].bias += torch.tensor([_logit(p) for p in init]) - out0
        self.register_buffer(
            "background", torch.tensor([init_albedo] * 3 + [init_roughness, init_metallic])
        )
        self._sparse = None  # (texel ids, A, A^T), built on first use: ~10 s at 1024^2
        self.to(device)

    def param_groups(self, optim, hashgrid=None) -> list[dict]:
        """Adam's groups with the paper's separate rates for the table and the MLP
        (``hashgrid.lr_encoding``, ``hashgrid.lr_mlp``; ``optim``'s rate is not used)."""
        if hashgrid is None:
            raise MitextureError("a hash-grid texture needs the hashgrid configuration")
        enc, mlp = hashgrid.lr_encoding, hashgrid.lr_mlp
        return [
            {"params": [self.table], "lr": enc, "base_lr": enc},
            {"params": list(self.mlp.parameters()), "lr": mlp, "base_lr": mlp},
        ]

    def _decode(self, enc: torch.Tensor) -> torch.Tensor:
        """(N, L*F) encoding -> (N, 5) values in range."""
        params = [t for lin in self.mlp[0::2] for t in (lin.weight, lin.bias)]
        return _ChunkedMLP.apply(enc, self.lo, self.hi, *params)

    def field(self, points: np.ndarray) -> torch.Tensor:
        """Field values (N, 5) at object-space ``points`` (N, 3), differentiable in the
        parameters (gathers the table directly; for one-off queries such as baking)."""
        x = normalize_points(points, *self.bbox)
        out = []
        for s in range(0, len(x), _CHUNK):
            rows, w = self.layout.corners(x[s : s + _CHUNK])
            rows, w = rows.to(self.table.device), w.to(self.table.device)
            g = self.table[rows.reshape(-1)].view(*rows.shape, -1)
            enc = (g * w[..., None]).sum(2).flatten(1)
            out.append(self._decode(enc))
        return torch.cat(out) if out else torch.zeros(0, PACKED_CHANNELS, device=self.table.device)

    def _sparse_map(self):
        """The texels the renderer can read and the encoding's sparse map at their points."""
        if self._sparse is None:
            from .bake import bake_texels
            from .dilate import chart_mask

            readable = chart_mask(self._mesh, self.res).ravel()
            bake = bake_texels(self._mesh, self.res)
            pts = normalize_points(bake.position.reshape(-1, 3)[readable], *self.bbox)
            texels = torch.from_numpy(np.flatnonzero(readable))
            dev = self.table.device
            self._sparse = tuple(t.to(dev) for t in (texels, *self.layout.sparse_map(pts)))
        return self._sparse

    def packed(self) -> torch.Tensor:
        """(5, res, res) maps: the field at every readable texel, the initial values elsewhere."""
        texels, a, at = self._sparse_map()
        enc = _SparseEncode.apply(self.table, a, at).view(self.layout.levels, len(texels), -1)
        vals = self._decode(enc)
        full = self.background[:, None].expand(PACKED_CHANNELS, self.res * self.res)
        full = full.index_put((torch.arange(PACKED_CHANNELS)[:, None], texels[None]), vals.t())
        return full.view(PACKED_CHANNELS, self.res, self.res)

    @torch.no_grad()
    def bake(self, res: int | None = None) -> dict[str, np.ndarray]:
        """Query the field at every texel's 3D point of a ``res`` map.

        Every texel gets a value (texels outside the uv charts take their nearest chart
        texel's point, as in ``bake_texels``), so the maps need no further dilation. At the
        training resolution these are exactly the values the renders saw.
        """
        from .bake import bake_texels, nearest_covered_index

        res = int(res or self.res)
        if res == self.res:
            # the readable texels were evaluated already; every other texel's point is that
            # of its nearest covered texel, whose value it takes
            cov = bake_texels(self._mesh, res).coverage
            index = torch.from_numpy(nearest_covered_index(cov)).to(self.table.device)
            vals = to_numpy(self.packed().reshape(PACKED_CHANNELS, -1)[:, index].permute(1, 2, 0))
        else:
            tb = bake_texels(self._mesh, res)
            vals = to_numpy(self.field(tb.position.reshape(-1, 3))).reshape(
                res, res, PACKED_CHANNELS
            )
        return {k: np.ascontiguousarray(vals[..., SLICES[k]], np.float32) for k in MAPS}


def field_smoothness(albedo: np.ndarray, coverage: np.ndarray) -> float:
    """Mean absolute difference between neighbouring covered texels of an albedo map.

    The total variation per texel pair, counted only where both texels lie in a uv chart (chart
    borders and padding are not texture detail).
    """
    a = np.asarray(albedo, np.float64)
    c = np.asarray(coverage, bool)
    dv = np.abs(a[1:] - a[:-1]).mean(-1)[c[1:] & c[:-1]]
    dh = np.abs(a[:, 1:] - a[:, :-1]).mean(-1)[c[:, 1:] & c[:, :-1]]
    n = dv.size + dh.size
    return float((dv.sum() + dh.sum()) / n) if n else 0.0


__all__ = ["HashGridLayout", "HashGridTexture", "field_smoothness", "normalize_points"]
